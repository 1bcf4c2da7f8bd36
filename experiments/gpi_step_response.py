"""Step response of the GPI controller: the ideal chain of the literature, then the pneumatic plant.

1. **Ideal chain** (the design case of Sira-Ramírez et al. 2017 and Gao 2003's bandwidth
   parametrisation): ``y⃛ = b0 u + φ`` with a step of the disturbance ``φ`` at ``t_φ``, sampled at
   1.5 ms, controlled by :data:`pneujax.controllers.GPI` (``m = 2``). With a perfect observer the
   closed loop is ``(s + ω_c)^3``, whose unit step response is
   ``1 − e^{−ω_c t}(1 + ω_c t + (ω_c t)²/2)``: the script prints the largest gap between the
   simulated and that analytic response before the disturbance, and the disturbance's peak error
   and settling after it (the observer's job, bandwidth ω_o). This is the textbook figure
   (step, then load disturbance) re-done with our gains; we have not matched a specific published
   plot point by point.
2. **Pneumatic plant**: the 5 cm step of y_d6 (0.355 → 0.405 m) on ``PlantParams()`` and
   ``PlantParams.test_bed()``, GPI default gains against the thesis' NPID gains.

Run: ``PYTHONPATH=. python experiments/gpi_step_response.py [--out gpi_step_response.png]``.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import pneujax as pj  # noqa: E402
from pneujax.controllers import GPI, GPIGains, thesis_gains  # noqa: E402

DT = pj.TS


def ideal_chain(gains: GPIGains, t_end=0.6, t_phi=0.3, phi=20.0, b_plant=None):
    """Exact ZOH simulation of ``y⃛ = b u + φ`` under the GPI; a unit step of ``y_d`` at 0."""
    b = gains.b0 if b_plant is None else b_plant
    n = int(round(t_end / DT))
    x = np.zeros(3)
    ref = jnp.asarray([1.0, 0.0, 0.0, 0.0])
    step = jax.jit(lambda s, m: GPI.step(gains, s, m, ref, DT, 0.0))
    state = GPI.init(gains, jnp.asarray([0.0, 0.0, 0.0]), ref, DT)
    ys, us = [], []
    for k in range(n):
        u, state = step(state, jnp.asarray([x[0], 0.0, 0.0]))
        u = float(u)
        w = b * u + (phi if k * DT >= t_phi else 0.0)  # jerk held over the sample
        x = np.array(
            [
                x[0] + DT * x[1] + DT**2 / 2 * x[2] + DT**3 / 6 * w,
                x[1] + DT * x[2] + DT**2 / 2 * w,
                x[2] + DT * w,
            ]
        )
        ys.append(x[0])
        us.append(u)
    t = DT * np.arange(1, n + 1)
    return t, np.asarray(ys), np.asarray(us)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="gpi_step_response.png")
    args = ap.parse_args(argv)
    # u_max large: the ideal case is the unsaturated linear design.
    g = GPIGains(omega_c=40.0, omega_o=200.0, b0=230.0, u_max=1e6)
    t, y, u = ideal_chain(g)
    wc = float(g.omega_c)
    analytic = 1 - np.exp(-wc * t) * (1 + wc * t + (wc * t) ** 2 / 2)
    pre = t < 0.3
    print(
        "ideal chain: max |y − analytic (s+ω_c)^3| before the disturbance "
        f"{np.max(np.abs(y - analytic)[pre]):.3e} (unit step)"
    )
    post = ~pre
    print(
        f"  disturbance step φ = 20 m/s³: peak error {np.max(np.abs(y[post] - 1)):.3e}, "
        f"final {abs(y[-1] - 1):.2e}"
    )
    rows = []
    for pname, params in (
        ("PlantParams()", pj.PlantParams()),
        ("test_bed()", pj.PlantParams.test_bed()),
    ):
        for c in ("gpi", "npid"):
            r = pj.simulate(c, thesis_gains(c, "yd6"), "yd6", params, duration=2.5)
            rows.append((pname, c, r))
            print(f"{pname:<14} {c:<5} y_d6 first 2.5 s: RMSE {float(r.rmse_mm):.2f} mm")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(t, y, label="GPI, sampled ideal chain")
    ax[0].plot(t, analytic, "--", label="(s+ω_c)³ analytic")
    ax[0].axvline(0.3, color="grey", lw=0.5)
    ax[0].set(xlabel="t (s)", ylabel="y (-)", title="ω_c = 40, ω_o = 200 1/s; φ step at 0.3 s")
    ax[0].legend()
    for pname, c, r in rows:
        ax[1].plot(np.asarray(r.t), np.asarray(r.y) * 1e3, label=f"{c}, {pname}")
    ax[1].plot(
        np.asarray(rows[0][2].t), np.asarray(rows[0][2].y_d) * 1e3, "k--", lw=0.8, label="y_d6"
    )
    ax[1].set(xlabel="t (s)", ylabel="y (mm)", title="5 cm step of y_d6")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
