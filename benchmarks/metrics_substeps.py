"""Build and run cost of the forward metrics program: one per substep count, or one for both.

A default robust run needs the forward metrics program (``tuning.metrics[c]``) at 1 substep
(the search's exact evaluations) and at 2 (the report, the validation pick, the held-out
report). It builds one program holding both (:attr:`tuning.objective.Spec.metric_substeps`:
the count an unbatched ``lax.switch`` index, data). This script measures, for one controller at
the default run's shapes (6 trajectories of 20 s, an 8-plant ensemble with its nominal plant,
24 rows a call):

* ``two``: the two one-count programs (trace, lower and XLA seconds each), as the run built
  them before;
* ``one``: the library's program for both counts (``_rows_fn(spec, (1, 2))``), its build
  seconds and its run at each count against the two programs';
* the seconds of one call at 1 and at 2 substeps, i.e. what a search at 2 substeps would pay
  per exact evaluation.

Every number is measured in this process (no persistent cache: the library sets none), best of
``--repeats`` calls after a warm-up.

Usage: python benchmarks/metrics_substeps.py [--controller pid] [--repeats 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np
from _timing import best_time


def timed_build(fn, *args):
    """``(executable, trace s, lower s, XLA s)`` of ``jax.jit(fn)`` at ``args``."""
    t0 = time.perf_counter()
    traced = jax.jit(fn).trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    exe = lowered.compile()
    t3 = time.perf_counter()
    return exe, t1 - t0, t2 - t1, t3 - t2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    import pneujax

    pneujax.enable_compiled_cpu_loops()  # as the commands run
    jax.config.update("jax_enable_x64", True)
    from tuning.objective import ROWS, Problem, _rows_fn, core_spec, make_layout
    from tuning.presets import preset
    from tuning.robust import draw_ensemble, nominal_plant
    from tuning.space import make_space

    trajs = ("yd1", "yd2", "yd3", "yd4", "yd5", "yd6")
    cfg = dataclasses.replace(preset(a.controller), tune_duration=None)
    nominal = nominal_plant()
    ens = draw_ensemble(cfg.ensemble, cfg.ensemble_seed, cfg.uncertainty, nominal)
    space = make_space(a.controller, trajs, cfg.band)
    # One member per trajectory; building it runs the thesis' rows (1 substep) once.
    prob = Problem.from_config(space, trajs, make_layout(6, 1, 0), cfg, nominal, ens)
    spec = core_spec(prob.spec)
    data = prob.metrics_data
    rng = np.random.default_rng(0)
    theta = np.repeat(prob.thesis_theta(), ROWS // 6 + 1, axis=0)[:ROWS]
    theta = theta + 0.05 * rng.standard_normal(theta.shape)
    traj = np.arange(ROWS, dtype=np.int32) % 6
    off = np.zeros(ROWS, bool)
    rows = jax.tree_util.tree_map(lambda b: np.zeros((ROWS,) + b.shape[1:], b.dtype), data[3])
    args = (theta, traj, off, off, rows, data)

    jax.clear_caches()  # the thesis' rows built the program: build afresh below
    fns = {c: _rows_fn(spec, c).jitted for c in ((1,), (2,), (1, 2))}

    builds, exes = {}, {}
    for s in (1, 2):
        exes[s], *builds[s] = timed_build(fns[(s,)], *args, np.int32(0))
    exe_c, *build_c = timed_build(fns[(1, 2)], *args, np.int32(0))
    run = {s: best_time(exes[s], *args, np.int32(0), repeats=a.repeats) for s in (1, 2)}
    run_c = {s: best_time(exe_c, *args, np.int32(s - 1), repeats=a.repeats) for s in (1, 2)}
    same = all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for s in (1, 2)
        for x, y in zip(exes[s](*args, np.int32(0)), exe_c(*args, np.int32(s - 1)), strict=True)
    )

    def show(label, b):
        return f"{label:28s} trace {b[0]:6.2f} s  lower {b[1]:5.2f} s  XLA {b[2]:6.2f} s"

    print(f"controller {a.controller}: {ROWS} rows x (1 + {cfg.ensemble}) plants, 6 x 20 s")
    print(show("metrics @1 substep", builds[1]))
    print(show("metrics @2 substeps", builds[2]))
    two = np.add(builds[1], builds[2])
    print(show("two programs, sum", two))
    print(show("one program, lax.switch", build_c))
    # The one program traces both bodies; their jaxprs may be cached by the two builds before
    # it (its trace_s then near 0): read the XLA ratio, and the build ratio as a lower bound.
    print(f"XLA ratio one/two: {build_c[2] / two[2]:.2f}")
    print(f"build ratio one/two (trace + lower + XLA): {sum(build_c) / sum(two):.2f}")
    print(f"run @1: {run[1]:.2f} s (own) {run_c[1]:.2f} s (one), ratio {run_c[1] / run[1]:.2f}")
    print(f"run @2: {run[2]:.2f} s (own) {run_c[2]:.2f} s (one), ratio {run_c[2] / run[2]:.2f}")
    print(f"a search at 2 substeps pays {run[2] / run[1]:.2f}x per exact evaluation")
    print(f"the one program gives the two programs' outputs bit for bit: {same}")


if __name__ == "__main__":
    main()
