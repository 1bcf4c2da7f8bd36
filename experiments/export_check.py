"""The exported C controllers against the simulator over 20 s of every trajectory (issue 24).

For pid, smc, npid, gpi and npid@y8+pva+coulomb+spline60 (the suite's gains: the thesis' of
each trajectory, the extended one on the base's with ±20 % tables, PVA/Coulomb terms and a
random spline), on
``PlantParams.test_bed()`` with its sensor noise, per trajectory and for the float64 and float32
modules:

Arithmetic: by default the simulator runs with XLA's optimiser mostly off
(``JAX_DISABLE_MOST_OPTIMIZATIONS=1``, as the suite), where XLA rounds every product and sum, and
the C is built the same way (``-ffp-contract=off``): like is compared with like.
``--xla-default`` runs XLA at its default level, where it fuses some ``a*b + c`` into FMAs; the
C is then built with ``-ffp-contract=fast -mfma`` (``--no-fma``: without), whose fusion choices
are the compiler's, not XLA's: the high-gain laws amplify the last-bit differences (measured:
GPI yd2 0.046 V unfused C, extended NPID yd4 9e-5 V fused C).

* max |Δu| (V): open loop, the C ``step`` fed the measurements the simulated controller saw;
* the closed-loop RMSE of the C controller with the JAX plant (one sample at a time) and its
  difference from ``simulate``'s (mm).

    python experiments/export_check.py [--trajectories yd1,yd5] [--controllers pid,npid]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", default="yd1,yd2,yd3,yd4,yd5,yd6")
    ap.add_argument("--controllers", default=None, help="default: the suite's five")
    ap.add_argument("--no-fma", action="store_true", help="build without FMA contraction")
    ap.add_argument("--xla-default", action="store_true", help="XLA at its default level")
    args = ap.parse_args()
    if not args.xla_default:  # a script may set it; before JAX starts
        os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    import jax

    jax.config.update("jax_enable_x64", True)
    import pneujax

    pneujax.enable_compiled_cpu_loops()
    sys.path.insert(0, "tests")
    from test_export import NAMES, _gains

    from pneujax import PlantParams, simulate
    from pneujax._simulate import reference_arrays
    from pneujax.export import export_controller
    from pneujax.export._verify import (
        closed_loops,
        compile_module,
        measured_inputs,
        open_loop_commands,
    )

    plant = PlantParams.test_bed()
    trajs = args.trajectories.split(",")
    names = args.controllers.split(",") if args.controllers else NAMES
    from pneujax.export._verify import xla_arithmetic_flags

    print("20 s per trajectory, PlantParams.test_bed() (sensor noise on); RMSE in mm; XLA "
          f"{'default level' if args.xla_default else 'optimiser mostly off'}, C flags "
          f"{[] if args.no_fma else xla_arithmetic_flags()}")  # fmt: skip
    print(f"{'controller':30s} {'traj':5s} {'dtype':8s} {'max|du| V':>10s} {'RMSE sim':>11s} "
          f"{'RMSE C':>11s} {'|diff|':>9s}")  # fmt: skip
    worst = {}
    for name in names:
        gains = {t: _gains(name, t) for t in trajs}
        res = {t: simulate(name, gains[t], t, plant) for t in trajs}
        for dtype in ("float64", "float32"):
            ctrls = [
                compile_module(export_controller(name, gains[t], dtype=dtype),
                               tempfile.mkdtemp(), match_xla=not args.no_fma)
                for t in trajs
            ]  # fmt: skip
            dus = []
            for c, t in zip(ctrls, trajs, strict=True):
                ref = np.asarray(reference_arrays(t)[0])
                u = open_loop_commands(c, measured_inputs(res[t], plant), ref)
                dus.append(np.max(np.abs(u - np.asarray(res[t].u))))
            cls = closed_loops(ctrls, trajs, plant)
            for t, du, cl in zip(trajs, dus, cls, strict=True):
                r = float(res[t].rmse) * 1e3
                diff = abs(cl.rmse * 1e3 - r)
                w = worst.setdefault((name, dtype), [0.0, 0.0])
                w[0], w[1] = max(w[0], du), max(w[1], diff)
                print(f"{name:30s} {t:5s} {dtype:8s} {du:10.3g} {r:11.6f} {cl.rmse * 1e3:11.6f} "
                      f"{diff:9.3g}", flush=True)  # fmt: skip
    print("\nworst over the trajectories: max|du| V, |RMSE diff| mm")
    for (name, dtype), (du, diff) in worst.items():
        print(f"  {name:30s} {dtype:8s} {du:10.3g} {diff:10.3g}")


if __name__ == "__main__":
    main()
