"""Cost of one value-and-gradient evaluation of the tuning loss relative to one forward run.

Problem (issue 4): one gain set of each controller, the six thesis trajectories, 20 s each
(13,334 samples), the mean normalised RMSE as loss. Prints, for each controller and gradient
method, the best-of-N wall time and its ratio to the forward evaluation measured in the same run:

* ``reverse-naive``: ``jax.value_and_grad`` through the plain scan;
* ``reverse-ckpt``: the same with the scan body rematerialised (``jax.checkpoint``);
* ``forward``: forward-mode sensitivities (``jax.jacfwd``, one tangent per tuned gain).

Run: ``python benchmarks/gradient_cost.py [--duration 20] [--repeats 3] [--controllers pid,smc]``
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from _timing import best_time


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--controllers", default="pid,smc,npid")
    ap.add_argument("--methods", default="reverse-naive,reverse-ckpt,forward")
    ap.add_argument("--substeps", type=int, default=2, help="integrator steps per sample")
    ap.add_argument(
        "--replicas",
        type=int,
        default=1,
        help="simulate the six trajectories this many times over (4 = the 24 "
        "simulations of one default autotune step)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    from pneujax import PlantParams, thesis_gains
    from pneujax.controllers import get_controller
    from pneujax.references import THESIS_TRAJECTORIES
    from pneujax.simulate import stack_references, tracking_rmse

    params = PlantParams()
    refs, y0 = stack_references(THESIS_TRAJECTORIES, duration=args.duration)
    refs, y0 = jnp.tile(refs, (args.replicas, 1, 1)), jnp.tile(y0, args.replicas)
    n_sim, n = refs.shape[0], refs.shape[1]
    print(
        f"# {n_sim} simulations ({len(THESIS_TRAJECTORIES)} trajectories x {args.replicas}) x "
        f"{args.duration:g} s ({n} samples), float64, {jax.devices()[0].platform}, "
        f"best of {args.repeats}"
    )
    print(f"{'controller':<10} {'method':<14} {'P':>2} {'time s':>9} {'ratio':>7}")
    for name in args.controllers.split(","):
        ctrl = get_controller(name)
        base = [thesis_gains(name, t) for t in THESIS_TRAJECTORIES] * args.replicas
        base = jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs), *base)
        idx = [ctrl.gain_names.index(f) for f in ctrl.tunable]
        theta0 = jnp.log(jnp.asarray([float(base[i][0]) for i in idx]))

        def gains_of(theta):
            leaves = list(base)
            for k, i in enumerate(idx):
                leaves[i] = jnp.full(n_sim, jnp.exp(theta[k]))
            return ctrl.gains_type(*leaves)

        def loss(theta, ckpt=False, name=name):  # ckpt only matters for reverse mode
            r = jax.vmap(
                lambda g, rf, y: tracking_rmse(
                    name, g, rf, y, params, substeps=args.substeps, checkpoint=ckpt
                )
            )(gains_of(theta), refs, y0)
            return jnp.mean(r)

        fwd = jax.jit(loss)
        t_fwd = best_time(fwd, theta0, repeats=args.repeats)
        print(f"{name:<10} {'forward-only':<14} {len(idx):>2} {t_fwd:>9.4f} {1.0:>7.2f}")
        fns = {
            "reverse-naive": jax.jit(jax.value_and_grad(loss)),
            "reverse-ckpt": jax.jit(jax.value_and_grad(lambda th: loss(th, True))),
            "forward": jax.jit(jax.jacfwd(lambda th: (loss(th),) * 2, has_aux=True)),
            "forward-ckpt": jax.jit(jax.jacfwd(lambda th: (loss(th, True),) * 2, has_aux=True)),
        }
        for m in args.methods.split(","):
            t = best_time(fns[m], theta0, repeats=args.repeats)
            print(f"{name:<10} {m:<14} {len(idx):>2} {t:>9.4f} {t / t_fwd:>7.2f}", flush=True)


if __name__ == "__main__":
    main()
