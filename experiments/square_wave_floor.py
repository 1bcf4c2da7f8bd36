"""An estimate of the RMSE floor on the square waves y_d5 and y_d6 (nominal plant model).

From rest (chambers in force balance, p2 at mid pressure) the piston cannot get to a new set
point faster than with the valve fully open towards it, so
``|e(t)| >= max(0, |step| − |y_open(t) − y_start|)`` over each transition, where ``y_open`` is
the open-loop response to ``u = ±u_max``. Summing the squared bound over the transitions of a
20 s run (one every 2.5 s, the first at t = 0) gives the floor printed here.

It is an *estimate*, not a strict bound: at a switch a closed loop is not at rest in that
particular balance (a piston held at an end stop has one chamber at supply; a limit cycle is
moving), and a controller can use that. The thesis' PID and SMC gains do beat it on y_d5
(250.4 and 190.3 mm against 251.7). On y_d6 all three tuned controllers end at 8.55–8.67 mm
against an estimate of 8.48 mm, which is why halving the thesis gains' 11.6–12.6 mm there is out
of reach in this model.

Run: ``python experiments/square_wave_floor.py``
"""

from __future__ import annotations

import numpy as np


def transition_integral(y_from: float, y_to: float, horizon: float = 2.5) -> float:
    """∫ bound(t)² dt (m²·s) over one transition from rest at ``y_from`` towards ``y_to``."""
    from pneujax import TS, PlantParams, open_loop, rest_state

    params = PlantParams()
    n = int(round(horizon / TS))
    u = np.full(n, params.u_max if y_to > y_from else -params.u_max)
    res = open_loop(u, rest_state(y_from, params), params)
    travelled = np.abs(np.asarray(res.y) - y_from)
    bound = np.maximum(0.0, abs(y_to - y_from) - travelled)
    return float(np.sum(bound**2) * TS)


def floor_mm(low: float, high: float, start: float, duration: float = 20.0) -> float:
    up = transition_integral(low, high)
    down = transition_integral(high, low)
    n_switch = int(duration / 2.5)  # high first: low→high at 0, high→low at 2.5, ...
    total = sum(up if k % 2 == 0 else down for k in range(n_switch))
    if start != low:
        raise ValueError("the bound assumes the run starts at the low level")
    return float(np.sqrt(total / duration) * 1e3)


def main() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import simulate, thesis_gains

    print("| trajectory | RMSE floor estimate (mm) | thesis gains in sim (mm): pid / smc / npid |")
    print("|---|---:|---|")
    for name, (low, high) in {"yd5": (0.10, 0.66), "yd6": (0.355, 0.405)}.items():
        floor = floor_mm(low, high, low)
        sims = [
            float(simulate(c, thesis_gains(c, name), name).rmse) * 1e3
            for c in ("pid", "smc", "npid")
        ]
        print(f"| {name} | {floor:.2f} | " + " / ".join(f"{s:.2f}" for s in sims) + " |")


if __name__ == "__main__":
    main()
