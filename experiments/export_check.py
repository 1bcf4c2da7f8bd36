"""The exported C controllers against the simulator over the whole 20 s yd1 run (issue 24).

For pid, smc, npid, gpi and npid@y8+pva+coulomb+spline60 (the suite's gains: thesis' yd1, the
extended one with ±20 % tables, PVA/Coulomb terms and a random spline), on
``PlantParams.test_bed()`` with its sensor noise: the float64 and float32 modules' max |Δu|
(open loop on the measurements the simulated controller saw) and the closed-loop RMSE of the C
controller with the JAX plant against ``simulate``'s.

    python experiments/export_check.py
"""

from __future__ import annotations

import sys
import tempfile

import jax
import numpy as np


def main() -> None:
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, "tests")
    from test_export import NAMES, _gains

    from pneujax import PlantParams, simulate
    from pneujax._simulate import reference_arrays
    from pneujax.export import export_controller
    from pneujax.export._verify import (
        closed_loop,
        compile_module,
        measured_inputs,
        open_loop_commands,
    )

    plant = PlantParams.test_bed()
    ref = np.asarray(reference_arrays("yd1")[0])
    print("yd1, 20 s, PlantParams.test_bed() (sensor noise on)")
    print(f"{'controller':30s} {'dtype':8s} {'max|du| V':>10s} {'RMSE sim mm':>12s} "
          f"{'RMSE C mm':>12s} {'diff mm':>10s}")  # fmt: skip
    for name in NAMES:
        g = _gains(name)
        res = simulate(name, g, "yd1", plant)
        meas = measured_inputs(res, plant)
        for dtype in ("float64", "float32"):
            c = compile_module(export_controller(name, g, dtype=dtype), tempfile.mkdtemp())
            du = np.max(np.abs(open_loop_commands(c, meas, ref) - np.asarray(res.u)))
            cl = closed_loop(c, "yd1", plant)
            r = float(res.rmse) * 1e3
            print(f"{name:30s} {dtype:8s} {du:10.3g} {r:12.6f} {cl.rmse * 1e3:12.6f} "
                  f"{abs(cl.rmse * 1e3 - r):10.3g}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
