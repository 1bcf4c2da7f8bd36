"""Plant-fit wall time and recovery on a synthetic closed-loop log, and the optimiser comparison.

The log: a PID (thesis gains of y_d1) on a staircase of set points (a new one every 0.4 s), on a
plant with M = 6.5 kg, Fv = 200 N·s/m, c_valve = 0.7e-8 m³/(s·Pa·V) (the default start is
11-20 % off), measured with white noise (2 µm, 300 Pa) and quantisation (5 µm, 244 Pa). The fit
estimates M, Fv, c_valve from ``PlantParams()`` with 0.5 s segments.

Reported: the wall time of ``fit_plant`` on a ``--duration`` (20 s) log, first call (with
compilation) and best of ``--repeats`` warm calls; the recovery error of each field in % and in
standard errors. ``--compare`` also runs every optimiser (scipy's MINPACK LM with the JAX block
Jacobian, optimistix' LM, optax' L-BFGS) on a ``--compare-duration`` (3 s) log: steps, first and
warm wall time and final cost s² for each, same problem, same start.

Run: ``python benchmarks/fit_time.py [--duration 20] [--repeats 2] [--compare]``

Measured (2 CPU cores shared with other jobs, so noisy): 20 s log, 41 segments: 193 s first
call, 52 s warm, 19 Jacobians; M −0.0001 % (−0.16 stderr), Fv +0.0001 % (+1.24), c_valve
−0.0005 % (−0.71). Comparison on 3 s: lm 18 Jacobians, 39 s / 4.5 s; optimistix 33 steps,
188 s / 37 s, same cost; L-BFGS 60 steps, 206 s / 15 s, cost 1.43× higher (not converged).
"""

from __future__ import annotations

import argparse
import time

TRUTH = {"M": 6.5, "Fv": 200.0, "c_valve": 0.7e-8}
FIELDS = ("M", "Fv", "c_valve")


def synthetic_log(duration: float, seed: int = 0):
    import jax
    import jax.numpy as jnp
    import numpy as np

    import pneujax as pj
    from pneujax.logs import Log

    std, qy, qp = (2e-6, 300.0, 300.0), 5e-6, 1e6 / 4096
    levels = np.array([0.30, 0.45, 0.35, 0.55, 0.40, 0.25, 0.50, 0.38])
    n = int(round(duration / pj.TS))
    y_d = levels[(np.arange(n) * pj.TS // 0.4).astype(int) % levels.size]
    ref = pj.Reference.from_samples("staircase", y_d, pj.TS, y0=float(levels[0]))
    key = jax.random.PRNGKey(seed)
    truth = pj.PlantParams(**TRUTH)
    res = pj.simulate("pid", pj.thesis_gains("pid", "yd1"), ref, truth, noise_std=std, key=key)
    noise = np.asarray(jnp.asarray(std) * jax.random.normal(key, (n, 3)))
    meas = [np.asarray(res.y), np.asarray(res.p1), np.asarray(res.p2)]
    q = (qy, qp, qp)
    y, p1, p2 = (q[i] * np.round((meas[i] + noise[:, i]) / q[i]) for i in range(3))
    return Log.from_arrays(np.asarray(res.t), np.asarray(res.u), y, p1, p2, source="synthetic")


def timed_fit(log, solver: str, repeats: int, **kw):
    import pneujax as pj
    from pneujax.fit import fit_plant

    t0 = time.perf_counter()
    res = fit_plant(log, FIELDS, pj.PlantParams(), solver=solver, **kw)
    first = time.perf_counter() - t0
    warm = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fit_plant(log, FIELDS, pj.PlantParams(), solver=solver, **kw)
        warm = min(warm, time.perf_counter() - t0)
    return res, first, warm


def recovery(res) -> str:
    parts = []
    for f in FIELDS:
        v, se, true = res.value(f), res.stderr[f], TRUTH[f]
        se_txt = f"{(v - true) / se:+.2f} stderr (stderr {se / true:.2e} rel.)" if se else "n/i"
        parts.append(f"{f} {v:.6g} ({100 * (v - true) / true:+.4f} %, {se_txt})")
    return "; ".join(parts)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="log length, s")
    parser.add_argument("--repeats", type=int, default=2, help="warm calls (best is reported)")
    parser.add_argument("--compare", action="store_true", help="compare the optimisers")
    parser.add_argument("--compare-duration", type=float, default=3.0)
    parser.add_argument("--compare-steps", type=int, default=200, help="max steps, comparison")
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()  # as the pneujax command does
    print(
        f"device: {jax.devices()[0].device_kind}, x64; timings are wall clock on a shared machine"
    )
    log = synthetic_log(args.duration)
    res, first, warm = timed_fit(log, "lm", args.repeats)
    print(
        f"{args.duration:g} s log ({log.n} samples, {res.segment_starts.size} segments): "
        f"fit {first:.1f} s first call (with compilation), {warm:.1f} s warm; "
        f"{res.iterations} Jacobians, s² = {res.cost:.4f}"
    )
    print("  " + recovery(res))
    if args.compare:
        log = synthetic_log(args.compare_duration)
        print(f"optimisers on a {args.compare_duration:g} s log, same start, same problem:")
        for solver in ("lm", "optimistix", "lbfgs"):
            res, first, warm = timed_fit(log, solver, 1, max_steps=args.compare_steps)
            print(
                f"  {solver:10s}: {res.iterations:4d} steps, first {first:6.1f} s, warm "
                f"{warm:6.2f} s, s² = {res.cost:.6f}, {res.status.name}"
            )
            print("    " + recovery(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
