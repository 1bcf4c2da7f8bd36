"""NaN fuzz of issue 11: random tunable gains at 0.01–100× the thesis', RMSE and its gradient.

For each controller, ``n`` gain sets are drawn: the thesis' gains of trajectory ``k mod 6`` with
every tunable gain multiplied by ``10**U(−2, 2)`` (log-uniform, 0.01–100×; seeded). Each set is
simulated on its trajectory with :func:`pneujax.tracking_rmse` and differentiated in the
log-gains (``jax.value_and_grad``), all sets of a controller in one vmapped call. Counted:

* ``nan_rmse``: the RMSE is NaN/inf;
* ``nan_grad``: the RMSE is finite but its gradient is not (the issue's target: 0).

Extended controllers (issue 18: ``gpi``, ``npid+pva+coulomb+spline64``, ``npid@y8s`` ...) are
fuzzed the same way on their tunable leaves (:func:`pneujax.controllers.gain_specs`): log-scaled
leaves (positive gains, schedule knots, element by element) multiplied by ``10**U(−2, 2)``,
linear ones (feedforward gains, spline coefficients) drawn uniformly in their default box.

Run from the repository root: ``PYTHONPATH=. python experiments/nan_fuzz.py [--n 128]
[--duration 20] [--seed 0] [--controllers pid,smc,npid,gpi,npid+pva+coulomb+spline64]``
(the issue's setting: 128 sets per controller, 384 in all, 20 s).
tests/test_reliability.py runs the same fuzz on a 2.5 s horizon.

Measured (seed 0, 1 substep, 2-core CPU shared with other jobs, ~30 s per controller at 20 s):

* before the bounded states (main): NPID 90 of 128 sets with a NaN RMSE on 2 s runs (the issue
  counted 91 at 20 s); SMC 8 sets with a finite RMSE and a NaN gradient at 20 s; PID none;
* with them, 20 s: NaN RMSE 0 / 0 / 0 (PID / SMC / NPID); finite RMSE with a NaN gradient
  0 / 8 / 3;
* with the derivative guard on the scan carry (:mod:`pneujax._guard`, ``grad_guard="reverse"``,
  the default), 20 s: NaN RMSE 0 / 0 / 0, finite RMSE with a NaN gradient **0 / 0 / 0** (384
  sets, 30–50 s per controller on the shared 2-core CPU; guard applied leaf by leaf).
  ``--grad-guard none`` gives the unguarded counts again.

The NaN gradients without the guard are not a NaN in the model: they are an overflow of the true
derivative. These gain sets chatter (the command is saturated on 90–99 % of the samples, the
boundary layer φ is 0.01–0.9× the thesis'), and inside the boundary layer the linearised closed
loop is unstable: on one set the gradient of the RMSE is 1e13 after 0.3 s, 1e33 after 2 s,
1e180 after 7.5 s and overflows (inf − inf = NaN) before 20 s; NPID set 34 of seed 0 (y_d5) is at
1e190 after 1.5 s and NaN by 2.5 s (tests/test_reliability.py). No bound on a controller's state
changes that (the SMC has no integrator). The guard rescales each carry leaf's adjoint to max-abs
1e50 when it grows past that, so these sets now get a finite gradient of ~1e40–1e50: the true
per-sample contributions with those before the blow-up discounted. Below the bound it is the true
gradient (on the thesis' gains, 18 runs of 1 s, bitwise equal to the unguarded one, and the
forward RMSE bitwise the same). Where the two differ
the true derivative was > 1e50 anyway; the tuner still treats a step that makes the loss
non-finite as a rollback (:mod:`tuning.rollback`).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from pneujax import (  # noqa: E402
    PlantParams,  # noqa: E402
    stack_references,
    tracking_rmse,
)
from pneujax.controllers import (  # noqa: E402
    extension_of,
    flatten_gains,
    gain_specs,
    get_controller,
    replace_leaves,
    thesis_gains,
)
from pneujax.references import THESIS_TRAJECTORIES  # noqa: E402


def draw_gains(controller: str, n: int, seed: int, lo: float = 0.01, hi: float = 100.0):
    """``(log_gains (n, P), traj index (n,), base gains batched (n,))`` of ``n`` random sets."""
    ctrl = get_controller(controller)
    rng = np.random.default_rng(seed)
    traj = np.arange(n) % len(THESIS_TRAJECTORIES)
    base = [thesis_gains(ctrl.name, THESIS_TRAJECTORIES[j]) for j in traj]
    thesis = np.log([[float(getattr(b, f)) for f in ctrl.tunable] for b in base])
    factor = rng.uniform(np.log(lo), np.log(hi), size=thesis.shape)
    batched = jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs), *base)
    return thesis + factor, traj, batched


def fuzz_tree(controller: str, n: int, duration: float, seed: int, substeps: int, grad_guard):
    """:func:`fuzz` for a controller with array leaves (extended ones, ``gpi_full``): the leaf
    specs decide how each tunable leaf is drawn (module docstring)."""
    ctrl = get_controller(controller)
    rng = np.random.default_rng(seed)
    traj = np.arange(n) % len(THESIS_TRAJECTORIES)
    # jax arrays: the vmapped runs index them with a traced trajectory index
    refs, y0 = map(jnp.asarray, stack_references(THESIS_TRAJECTORIES, duration=duration))
    params = PlantParams()
    specs = [s for s in gain_specs(ctrl) if s.tunable]
    starts = [thesis_gains(ctrl.name, THESIS_TRAJECTORIES[j]) for j in traj]
    base = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack(xs)), *starts)
    x = {}
    for s in specs:
        start = np.stack([np.asarray(flatten_gains(g)[s.path], float) for g in starts])
        if s.scale == "log":
            x[s.path] = np.log(start) + rng.uniform(np.log(0.01), np.log(100.0), start.shape)
        else:
            x[s.path] = rng.uniform(s.box[0], s.box[1], start.shape)
    scale = {s.path: s.scale for s in specs}

    def one(xi, b, j):
        def rmse(xi):
            leaves = {p: (jnp.exp(v) if scale[p] == "log" else v) for p, v in xi.items()}
            g = replace_leaves(b, leaves)
            return tracking_rmse(
                ctrl, g, refs[j], y0[j], params, substeps=substeps, grad_guard=grad_guard
            )

        return jax.value_and_grad(rmse)(xi)

    xs = {p: jnp.asarray(v) for p, v in x.items()}
    r, g = jax.jit(jax.vmap(one))(xs, base, jnp.asarray(traj))
    r = np.asarray(r)
    finite_g = np.all(
        np.stack([np.all(np.isfinite(np.asarray(v)).reshape(n, -1), axis=1) for v in g.values()]),
        axis=0,
    )
    finite_r = np.isfinite(r)
    counts = {
        "n": n,
        "nan_rmse": int(np.sum(~finite_r)),
        "nan_grad": int(np.sum(finite_r & ~finite_g)),
    }
    return counts, r, g


def fuzz(
    controller: str,
    n: int = 128,
    duration: float = 20.0,
    seed: int = 0,
    substeps: int = 1,
    grad_guard: str = "reverse",
):
    """Counts ``{"nan_rmse", "nan_grad", "n"}`` and the per-set ``(rmse, grad)`` arrays
    (``grad_guard``: the loop's derivative guard, ``"none"`` for the true derivative)."""
    ctrl = get_controller(controller)
    if extension_of(ctrl) is not None or ctrl.name == "gpi_full":
        return fuzz_tree(controller, n, duration, seed, substeps, grad_guard)
    log_g, traj, base = draw_gains(controller, n, seed)
    # jax arrays: the vmapped runs index them with a traced trajectory index
    refs, y0 = map(jnp.asarray, stack_references(THESIS_TRAJECTORIES, duration=duration))
    idx = tuple(ctrl.gain_names.index(f) for f in ctrl.tunable)
    params = PlantParams()

    def one(lg, b, j):
        def rmse(lg):
            leaves = list(b)
            for k, i in enumerate(idx):
                leaves[i] = jnp.exp(lg[k])
            g = ctrl.gains_type(*leaves)
            return tracking_rmse(
                ctrl.name, g, refs[j], y0[j], params, substeps=substeps, grad_guard=grad_guard
            )

        return jax.value_and_grad(rmse)(lg)

    r, g = jax.jit(jax.vmap(one))(jnp.asarray(log_g), base, jnp.asarray(traj))
    r, g = np.asarray(r), np.asarray(g)
    finite_r = np.isfinite(r)
    finite_g = np.all(np.isfinite(g), axis=1)
    counts = {
        "n": n,
        "nan_rmse": int(np.sum(~finite_r)),
        "nan_grad": int(np.sum(finite_r & ~finite_g)),
    }
    return counts, r, g


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=128, help="gain sets per controller (128)")
    ap.add_argument("--duration", type=float, default=20.0, help="run length, s (20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--controllers", default="pid,smc,npid")
    ap.add_argument("--grad-guard", default="reverse", help="reverse (default) or none")
    args = ap.parse_args(argv)
    total = {"n": 0, "nan_rmse": 0, "nan_grad": 0}
    for c in args.controllers.split(","):
        t0 = time.perf_counter()
        counts, _, _ = fuzz(c, args.n, args.duration, args.seed, grad_guard=args.grad_guard)
        for k in total:
            total[k] += counts[k]
        print(
            f"{c:<5} {counts['n']} sets: NaN RMSE {counts['nan_rmse']}, finite RMSE with "
            f"NaN gradient {counts['nan_grad']}  ({time.perf_counter() - t0:.0f} s)"
        )
    print(
        f"all   {total['n']} sets ({args.duration:g} s runs): NaN RMSE {total['nan_rmse']}, "
        f"finite RMSE with NaN gradient {total['nan_grad']}"
    )


if __name__ == "__main__":
    main()
