"""What one step of the tuner's gradient phase costs, against the bare gradient it needs.

Issue 23, item 1. The problem: an extended NPID (the base's 10 gains fixed, as in
``experiments/dimension_scaling.py``), ``npid+pva+coulomb+spline<n - 4>`` with ``--n`` tuned
parameters (80 by default), one trajectory (``--trajectory``, y_d2), ``--duration`` s on the
nominal plant, 1 substep, ``--starts`` members (2). In one process, per optimiser step:

* ``value_and_grad``: the bare ``value_and_grad`` of all members
  (:func:`tuning.objective.value_and_grad_fn`; what a step cannot do without);
* ``update``: the jitted one-step update alone (:func:`tuning.phases.update_fn`: the above,
  Adam, the rollback, the box, the best-so-far);
* ``phase``: the gradient phase's own stepping over ``--steps`` steps from its start, the host
  work included (exact evaluations, the reseed, device transfers, records): ``Gradient.advance``
  where the phase has it (K steps per dispatch), else ``Gradient.step``; ``phase_1``: the same
  with one step per dispatch (``advance(s, 1)``, what the phase did before it had ``advance``);
* ``autotune``: one record of a warm ``tuning.autotune(..., method="gradient")`` of the same
  problem and ``--steps`` (the wall of its gradient records, first to last, per record).

Each is printed with its best time's ratio to the best ``value_and_grad``, and the median over
rounds of its ratio to the same round's ``value_and_grad``; the issue's target is ``autotune``
<= 1.5x. The rows are timed interleaved, one of each per round, best of ``--repeats`` rounds
after a compiling one. Timings on a loaded machine: read the ratios, measured in the same run.

``--budgets 10,20``: the overrun of ``tuning.autotune(..., time_budget=B)`` on the same
problem instead, for each ``B``: a cold call (a fresh process, no persistent compilation cache:
every program compiled in the budget), a count-bounded call that waits for what the cold one
left compiling (``primed``, cap 600 s as a safety stop only), and a warm budgeted call. It
prints each call's wall time, its overrun ``wall − B`` (the target: <= 1 s), the gradient
steps it took, and the programs it compiled (``programs.recording()``) with their seconds; then
the note of each call that could not build everything in time, and, for a fresh process that
makes only the cold call and ends, how long after the call's return the process was gone (what
the budget left building runs on daemon threads: it must not delay the exit).

``--programs``: the programs a default ``tuning.autotune`` builds (the PID's preset: robust,
hybrid, 2 starts, both modes; on y_d1 and y_d3, 0.5 s runs and 2 plants to keep it short), from
``programs.recording()``, with their build seconds.

Run: ``python benchmarks/gradient_step_cost.py [--n 80] [--duration 10] [--steps 30]
[--budgets 10,20 | --programs]``
"""

from __future__ import annotations

import argparse
import json
import time


def problem(args):
    """``(controller, fields, trajectories, config)`` of the measured problem (sets x64 and
    the compiled CPU loops, as the CLI does)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import pneujax
    from tuning import TuneConfig

    pneujax.enable_compiled_cpu_loops()
    name = f"npid+pva+coulomb+spline{args.n - 4}"
    fields = ("ff.k_v", "ff.k_a", "ff.k_j", "ff.fc_ff", "ff.spline")
    cfg = TuneConfig(
        method="gradient", n_starts=args.starts, steps=args.steps, duration=args.duration,
        band=100.0, seed=1,
    )  # fmt: skip
    return name, fields, (args.trajectory,), cfg


def one_budget(args) -> None:
    """A cold then a warm budgeted call in this process; one JSON line per call."""
    from pneujax import programs
    from tuning import autotune

    name, fields, trajs, cfg = problem(args)
    for call in ("cold",) if args.exit_after_cold else ("cold", "primed", "warm"):
        # primed: the counts' run, its cap only a safety stop; it waits for what the cold call
        # left compiling, so that the warm call finds every program built
        budget = 600.0 if call == "primed" else args.one_budget
        with programs.recording() as rec:
            t0 = time.perf_counter()
            res = autotune(name, trajs, mode="per_trajectory", config=cfg, fields=fields,
                           time_budget=budget, budget_caps_only=call == "primed")  # fmt: skip
            wall = time.perf_counter() - t0
        built = [r for r in rec.records]
        print(json.dumps({
            "call": call, "budget": budget, "wall": wall, "status": res.status.name,
            "steps": res.steps_done, "programs": len(built),
            "build_s": sum(r.trace_s + r.lower_s + r.compile_s for r in built),
            "names": sorted({r.name for r in built}), "note": res.note,
            "t_return": time.time(),
        }), flush=True)  # fmt: skip


def default_programs() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import tuning
    from pneujax import programs

    with programs.recording() as rec:
        t0 = time.perf_counter()
        res = tuning.autotune("pid", ("yd1", "yd3"), duration=0.5, ensemble=2)
        wall = time.perf_counter() - t0
    print(f"pid preset, yd1+yd3, 0.5 s, 2 plants: {res.steps_done} steps, {res.status.name}")
    for r in rec.records:
        print(f"  {r.name:<28}{r.total_s:>8.1f} s")
    print(programs.summary(wall, rec.records))


def overruns(args) -> None:
    import subprocess
    import sys

    rows, exits = [], []
    for b in [float(x) for x in args.budgets.split(",")]:
        cmd = [sys.executable, __file__, "--one-budget", str(b), "--n", str(args.n),
               "--trajectory", args.trajectory, "--duration", str(args.duration),
               "--starts", str(args.starts), "--steps", str(args.steps)]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        rows += [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        # a process that makes the cold call and ends: does what the budget left building
        # (daemon threads) delay its exit?
        out = subprocess.run([*cmd, "--exit-after-cold"], capture_output=True, text=True,
                             check=True).stdout  # fmt: skip
        t_end = time.time()
        (row,) = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        exits.append((b, row["wall"], t_end - row["t_return"], row["note"]))
    print(f"{'call':<6}{'B s':>6}{'wall s':>9}{'overrun s':>11}{'steps':>7}{'programs':>10}"
          f"{'build s':>9}  status")  # fmt: skip
    for r in rows:
        print(f"{r['call']:<6}{r['budget']:>6g}{r['wall']:>9.2f}{r['wall'] - r['budget']:>11.2f}"
              f"{r['steps']:>7}{r['programs']:>10}{r['build_s']:>9.1f}  {r['status']} "
              f"{r['names']}")  # fmt: skip
    for r in rows:
        if r["note"]:
            print(f"{r['call']} B = {r['budget']:g}: {r['note']}")
    for b, wall, gone, note in exits:
        print(
            f"cold call, then the process ends: B = {b:g}, call {wall:.2f} s, the process "
            f"gone {gone:.2f} s after the call returned ({note or 'everything built'})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=80)
    ap.add_argument("--trajectory", default="yd2")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--starts", type=int, default=2)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the numbers to this file")
    ap.add_argument("--budgets", default=None, help="comma-separated budgets, s (overrun mode)")
    ap.add_argument("--programs", action="store_true", help="a default autotune's programs")
    ap.add_argument("--one-budget", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--exit-after-cold", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.budgets:
        return overruns(args)
    if args.programs:
        return default_programs()

    if args.one_budget is not None:
        return one_budget(args)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tuning import autotune, make_space
    from tuning.objective import Problem, make_layout, value_and_grad_fn
    from tuning.phases import Gradient, init_carry, make_optimizer, update_fn

    name, fields, trajs, cfg = problem(args)
    space = make_space(name, trajs, cfg.band, fields)
    assert space.size == args.n, space.size
    p = Problem.from_config(space, trajs, make_layout(1, args.starts, 0), cfg)

    theta = jnp.asarray(np.tile(p.thesis_theta(), (args.starts, 1)))
    eps = jnp.asarray(0.1)
    vg = value_and_grad_fn(p.spec)
    tx = make_optimizer(cfg.learning_rate)
    upd = update_fn(p.spec, cfg.learning_rate)
    carry = init_carry(tx, theta)
    box = (p.space.log_lo, p.space.log_hi)
    ph = Gradient(p, cfg)
    many = hasattr(ph, "advance")
    kw = dict(mode="per_trajectory", config=cfg, fields=fields)

    def run_phase(limit):
        s, n_dispatch = ph.init(None), 0
        while ph.done(s) < ph.count:
            if many:
                s, _ = ph.advance(s, min(limit or ph.count, ph.count - ph.done(s)))
            else:
                s, _ = ph.step(s)
            n_dispatch += 1
        return n_dispatch

    def timed(fn):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        return time.perf_counter() - t0, out

    def autotune_step():
        res = autotune(name, trajs, **kw)
        sec = [r["seconds"] for r in res.history if r["phase"] == "gradient"]
        # From the end of the first dispatch to the end of the last, per step taken between.
        first = max(i for i, t in enumerate(sec) if t == sec[0])
        return (sec[-1] - sec[0]) / max(len(sec) - 1 - first, 1)

    # Interleaved rounds (one of each per round, best over rounds): a slow spell of a loaded
    # machine hits every row alike. The first round compiles and is dropped.
    best = {k: float("inf") for k in ("value_and_grad", "update", "phase_1", "phase", "autotune")}
    ratios = {k: [] for k in best}  # per round, to that round's value_and_grad
    dispatches = 0
    for r in range(args.repeats + 1):
        t = {  # each the mean of 5 calls, as the phase rows are means over their steps
            "value_and_grad": sum(timed(lambda: vg(theta, eps, p.data))[0] for _ in range(5)) / 5,
            "update": sum(timed(lambda: upd(carry, eps, p.data, box))[0] for _ in range(5)) / 5,
        }
        t0 = time.perf_counter()
        run_phase(1)
        t["phase_1"] = (time.perf_counter() - t0) / ph.count
        t0 = time.perf_counter()
        dispatches = run_phase(None)
        t["phase"] = (time.perf_counter() - t0) / ph.count
        t["autotune"] = autotune_step()
        if r:
            best = {k: min(v, t[k]) for k, v in best.items()}
            for k in ratios:
                ratios[k].append(t[k] / t["value_and_grad"])
    t_vg = best["value_and_grad"]

    rows = best
    if not many:
        del rows["phase_1"]  # the old phase: one step per dispatch is what "phase" measures
    print(f"{name} (n = {space.size}), {args.trajectory}, {args.duration:g} s, "
          f"{args.starts} members, {args.steps} steps; phase in {dispatches} dispatches "
          f"({'advance' if many else 'step'})")  # fmt: skip
    print(f"{'what':<16}{'ms/step':>10}{'x value_and_grad':>18}{'median of rounds':>18}")
    for k, v in rows.items():
        print(f"{k:<16}{1e3 * v:>10.1f}{v / t_vg:>18.2f}{float(np.median(ratios[k])):>18.2f}")
    if args.json:
        out = {k: v for k, v in rows.items()} | {"dispatches": dispatches, "n": space.size}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
