"""Chatter of tuned gains vs the penalty weight (chooses ``TuneConfig.chatter_weight``'s default).

For SMC and NPID, per-trajectory tuning with the preset at each weight; prints, per
trajectory, the tuned RMSE / thesis RMSE and the tuned chatter / thesis chatter (RMS of Δu).
The default weight is the smallest one at which no tuned set chatters more than the thesis'.

Run from the repository root: ``PYTHONPATH=. python benchmarks/chatter_weight.py
[--duration 4] [--steps 20] [--weights 0,0.1,0.3,1]``.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import pneujax  # noqa: E402

pneujax.enable_compiled_cpu_loops()  # as the CLI does: each simulation loop one CPU kernel

from tuning import autotune, preset  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--weights", default="0,0.1,0.3,1")
    ap.add_argument("--trajectories", default="yd1,yd2,yd3,yd4,yd5,yd6")
    args = ap.parse_args(argv)
    trajs = args.trajectories.split(",")
    for c in ("smc", "npid"):
        for w in (float(x) for x in args.weights.split(",")):
            t0 = time.perf_counter()
            cfg = preset(c)
            r = autotune(
                c,
                trajs,
                mode="per_trajectory",
                config=cfg,
                steps=args.steps,
                duration=args.duration,
                chatter_weight=w,
            )
            rm = [r.rmse_per_trajectory[t] / r.rmse_thesis[t] for t in trajs]
            ch = [r.chatter_per_trajectory[t] / r.chatter_thesis[t] for t in trajs]
            print(
                f"{c:<5} w={w:<5g} RMSE/thesis "
                + " ".join(f"{x:.2f}" for x in rm)
                + "  chatter/thesis "
                + " ".join(f"{x:.2f}" for x in ch)
                + f"  max chatter ratio {max(ch):.2f}  ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
