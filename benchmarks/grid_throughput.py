"""Gain-grid throughput: closed-loop control steps per second, JAX against the same model in numpy.

A *control step* is one 1.5 ms sample of one simulation: the PID (3.1) and the plant over the
sample (ROS2, ``--substeps`` steps, valve law included). The JAX side is the library's grid path,
:func:`pneujax.grid.evaluate_grid` on a PID grid of ``--points`` gain sets (kp × ki × kd around
Table 5.1) × the six trajectories, float64, one chunk, timed best of ``--repeats`` after a
warm-up (compilation excluded). The numpy side is a faithful port of ``pneujax/valve.py``,
``dynamics.py``, ``integrator.py`` (ROS2 W-method with the reservoir limiter and end stops) and
the PID, vectorised over the same ``points × 6`` simulations (one numpy array op per model op),
timed over ``--numpy-duration`` s (its rate does not depend on the horizon). The script checks
that numpy and JAX give the same RMSE (relative difference ≤ 1e-9) on a few points.

In the same run it also measures:

* JAX on several CPU devices (``--xla_force_host_platform_device_count``, one per core, in a
  subprocess: the flag must be set before JAX is imported), the explicit way to use all cores;
* float32 against float64 over a grid of ``--f32-points`` points × 6 trajectories × 20 s;
* how far the JAX rate is from the hardware: XLA's cost analysis of one control step
  (elementwise ops, transcendentals, bytes) at the measured rate, against the cores' vector peak.

``--big``: the peak memory (``ru_maxrss`` of a child process, ``RUSAGE_CHILDREN``) and the time
of a 100,000-point PID grid × 6 trajectories × 20 s run (takes tens of minutes on 2 cores).

Run: ``python benchmarks/grid_throughput.py [--points 1024] [--duration 2] [--repeats 3]``
and once ``python benchmarks/grid_throughput.py --big``.

Measured on a 2-core Xeon (AVX-512, 2.6 GHz), ±30 % between runs: JAX float64 9.5–9.8 M
steps/s on 1 device, 19–20 M on 2 CPU devices, float32 20–24 M on 1 device; numpy 1.7–2.3 M
steps/s; JAX/numpy 8–12× with 2 devices; numpy = JAX to 2e-15 (after the where-based max/min
of pneujax._select; before: 5.2–8.5 M and 9.2–18 M). The XLA option of pneujax._xla makes no
difference here (the batch is large enough that kernel dispatch is negligible).
numpy is not slow here: vectorised over 6,144 simulations it spends 0.5–0.7 ns per element and
array op, so 50× numpy (≈ 100–130 M steps/s) would be 2–3× the cores' vector peak at XLA's
≈ 1,800 elementwise ops per control step. ``--big``: 100,000 points × 6 × 20 s on 2 devices in
817 s (9.8 M steps/s), peak RSS 0.35 GiB.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

import numpy as np

TRAJ = ("yd1", "yd2", "yd3", "yd4", "yd5", "yd6")


def pid_grid(n_points: int) -> dict:
    """A kp × ki × kd grid of exactly ``n_points`` points around Table 5.1 (log spaced).

    The three axis lengths are the factorisation of ``n_points`` closest to a cube (1024 =
    16 × 8 × 8, 100,000 = 50 × 50 × 40); kp 20–400 V/m, ki 0.05–5 V/(m·s), kd 0.01–0.5 V·s/m.
    """
    divs = [d for d in range(1, n_points + 1) if n_points % d == 0]
    shape = min(
        ((n_points // (a * b), b, a) for a in divs for b in divs if (n_points // a) % b == 0),
        key=lambda t: (max(t) / min(t), -t[0]),
    )
    axes = (
        np.geomspace(20.0, 400.0, shape[0]),
        np.geomspace(0.05, 5.0, shape[1]),
        np.geomspace(0.01, 0.5, shape[2]),
    )
    g = np.meshgrid(*axes, indexing="ij")
    return {k: v.reshape(-1) for k, v in zip(("kp", "ki", "kd"), g, strict=True)}


# ------------------------------------------------------------------ numpy port of the model


class NumpyModel:
    """The plant of ``pneujax/{valve,dynamics,integrator}.py`` and the PID, in numpy.

    Every expression follows the JAX code term by term (same order of operations), vectorised
    over a 1-D batch of simulations. ``φ'`` is written out branch by branch, as the JAX code does
    in closed form (:func:`pneujax.valve.conductance_derivatives`).
    """

    GAMMA_ROS2 = 1.0 + 1.0 / math.sqrt(2.0)

    def __init__(self, params):
        for f in params._field_names:
            setattr(self, f, float(getattr(params, f)))
        one_minus_b = 1.0 - self.b
        q0 = (self.b_lam - self.b) / one_minus_b
        psi0 = math.sqrt(1.0 - q0 * q0)
        g = q0 / (one_minus_b * psi0)
        s0 = 1.0 - self.b_lam
        self.lam_c = (g * s0 - psi0) / (s0 * s0)
        self.lam_a = g - 2.0 * self.lam_c * s0
        self.ops = 0  # numpy array operations per control step (counted once)

    def conductance_and_slope(self, r):
        """φ(r) and dφ/dr of ``valve.conductance_function``."""
        b, b_lam = self.b, self.b_lam
        sub = r < b_lam
        r_sub = np.where(sub, r, 0.0)
        one_minus = 1.0 - r_sub
        q = (np.where(r < b, b, np.where(r > b_lam, b_lam, r)) - b) * (1.0 / (1.0 - b))
        psi = np.sqrt(1.0 - q * q)
        choked = r <= b
        num = np.where(choked, 1.0, psi)
        dnum = np.where(choked, 0.0, -q * (1.0 / (1.0 - b)) / psi)
        phi_sub = num / one_minus
        dphi_sub = dnum / one_minus + num / (one_minus * one_minus)
        s = 1.0 - np.where(r < b_lam, b_lam, np.where(r > 1.0, 1.0, r))
        phi = np.where(sub, phi_sub, self.lam_a + self.lam_c * s)
        dphi = np.where(sub, dphi_sub, -self.lam_c)
        return phi, dphi

    def rate_and_slope(self, p_res, p):
        forward = p_res >= p
        p_up = np.where(forward, p_res, p)
        p_down = np.where(forward, p, p_res)
        inv_up = 1.0 / p_up
        r = p_down * inv_up
        dr_dp = np.where(forward, inv_up, -r * inv_up)
        phi, dphi_dr = self.conductance_and_slope(r)
        return phi, dphi_dr * dr_dp

    def valve_ports(self, u):
        u = np.clip(u, -self.u_max, self.u_max)
        positive = u >= 0.0
        res1 = np.where(positive, self.ps, self.patm)
        res2 = np.where(positive, self.patm, self.ps)
        return res1, res2, self.c_valve * np.abs(u)

    def flows_and_slopes(self, p1, p2, ports):
        res1, res2, cond = ports
        k = cond * self.rho0
        phi1, dphi1 = self.rate_and_slope(res1, p1)
        phi2, dphi2 = self.rate_and_slope(res2, p2)
        d1, d2 = res1 - p1, res2 - p2
        return k * phi1 * d1, k * phi2 * d2, k * (dphi1 * d1 - phi1), k * (dphi2 * d2 - phi2)

    def volumes(self, y):
        yc = np.clip(y, 0.0, self.L)
        return self.V10 + self.A1 * yc, self.V20 + self.A2 * (self.L - yc)

    def dynamics(self, y, v, p1, p2, ports):
        mdot1, mdot2, s1, s2 = self.flows_and_slopes(p1, p2, ports)
        V1, V2 = self.volumes(y)
        force = self.A1 * (p1 - self.patm) - self.A2 * (p2 - self.patm)
        acc = (force - self.Fv * v) * (1.0 / self.M)
        at_low = (y <= 0.0) & (v <= 0.0) & (acc < 0.0)
        at_high = (y >= self.L) & (v >= 0.0) & (acc > 0.0)
        acc = np.where(at_low | at_high, 0.0, acc)
        RT = self.R * self.T
        g1 = self.gamma / V1
        g2 = self.gamma / V2
        dp1 = g1 * (mdot1 * RT - p1 * self.A1 * v)
        dp2 = g2 * (mdot2 * RT + p2 * self.A2 * v)
        w1 = g1 * (s1 * RT - self.A1 * v)
        w2 = g2 * (s2 * RT + self.A2 * v)
        return (v, acc, dp1, dp2), (w1, w2)

    def limit_reservoir(self, x_old, x_new, ports, h):
        res1, res2, cond = ports
        V1, V2 = self.volumes(x_old[0])
        v_hi = np.maximum(x_old[1], x_new[1])
        v_lo = np.minimum(x_old[1], x_new[1])
        p1o, p2o, p1, p2 = x_old[2], x_old[3], x_new[2], x_new[3]
        pmax1 = np.maximum(p1o, p1)
        pmax2 = np.maximum(p2o, p2)
        k1 = h * self.gamma * self.A1 * pmax1 / V1
        k2 = h * self.gamma * self.A2 * pmax2 / V2
        lim1 = np.where(
            p1o >= res1,
            np.maximum(p1, res1 - k1 * np.maximum(v_hi, 0.0)),
            np.minimum(p1, res1 + k1 * np.maximum(-v_lo, 0.0)),
        )
        lim2 = np.where(
            p2o >= res2,
            np.maximum(p2, res2 - k2 * np.maximum(-v_lo, 0.0)),
            np.minimum(p2, res2 + k2 * np.maximum(v_hi, 0.0)),
        )
        is_open = cond > 0.0
        return [x_new[0], x_new[1], np.where(is_open, lim1, p1), np.where(is_open, lim2, p2)]

    def ros2_step(self, x, ports, h):
        f0, (w1, w2) = self.dynamics(*x, ports)
        c = self.GAMMA_ROS2 * h
        inv1 = 1.0 / (1.0 - c * np.minimum(w1, 0.0))
        inv2 = 1.0 / (1.0 - c * np.minimum(w2, 0.0))
        k1 = (f0[0], f0[1], f0[2] * inv1, f0[3] * inv2)
        f1 = self.dynamics(*[x[i] + h * k1[i] for i in range(4)], ports)[0]
        k2 = (
            f1[0] - 2.0 * k1[0],
            f1[1] - 2.0 * k1[1],
            (f1[2] - 2.0 * k1[2]) * inv1,
            (f1[3] - 2.0 * k1[3]) * inv2,
        )
        x_new = [x[i] + h * (1.5 * k1[i] + 0.5 * k2[i]) for i in range(4)]
        y, v, p1, p2 = self.limit_reservoir(x, x_new, ports, h)
        low = y <= 0.0
        high = y >= self.L
        v = np.where(low, np.maximum(v, 0.0), np.where(high, np.minimum(v, 0.0), v))
        y = np.clip(y, 0.0, self.L)
        return [y, v, p1, p2]

    def rmse(self, kp, ki, kd, yd, y0, dt, substeps, tau_d=0.0, u_max=5.0):
        """RMSE of the PID loop for ``S`` simulations: gains ``(S,)``, ``yd (n, S)``, ``y0 (S,)``.

        Mirrors ``pneujax._simulate._loop`` (ZOH, freeze on non-finite, NaN RMSE if it failed).
        """
        n, S = yd.shape
        p2_0 = 0.5 * (self.patm + self.ps)
        p1_0 = self.patm + self.A2 / self.A1 * (p2_0 - self.patm)
        x = [y0.copy(), np.zeros(S), np.full(S, p1_0), np.full(S, p2_0)]
        e_prev = x[0] - yd[0]
        integral = np.zeros(S)
        d_prev = np.zeros(S)
        sq = np.zeros(S)
        bad = np.zeros(S, bool)
        h = dt / substeps
        for k in range(n):
            e = x[0] - yd[k]
            d = (tau_d * d_prev + (e - e_prev)) / (tau_d + dt)
            u_raw = -(kp * e + ki * integral + kd * d)
            u = np.clip(u_raw, -u_max, u_max)
            integral_new = integral + dt * e
            ports = self.valve_ports(u)
            xn = x
            for _ in range(substeps):
                xn = self.ros2_step(xn, ports, h)
            finite = np.isfinite(u) & np.isfinite(integral_new) & np.isfinite(d)
            for a in xn:
                finite &= np.isfinite(a)
            now_bad = bad | ~finite
            sq = sq + np.where(bad, 0.0, e * e)
            x = [np.where(now_bad, a, b) for a, b in zip(x, xn, strict=True)]
            integral = np.where(now_bad, integral, integral_new)
            d_prev = np.where(now_bad, d_prev, d)
            e_prev = np.where(now_bad, e_prev, e)
            bad = now_bad
        return np.where(bad, np.nan, np.sqrt(sq / n))


def numpy_inputs(points: dict, duration: float):
    """Gains ``(S,)``, ``yd (n, S)`` and ``y0 (S,)`` for ``points × TRAJ`` (point-major)."""
    import pneujax as pj

    samples, y0s = pj.stack_references(TRAJ, pj.TS, duration)
    samples, y0s = np.asarray(samples), np.asarray(y0s)
    n_t = len(TRAJ)
    gains = {k: np.repeat(v, n_t) for k, v in points.items()}
    traj = np.tile(np.arange(n_t), points["kp"].size)
    return gains, samples[traj, :, 0].T.copy(), y0s[traj]


# ------------------------------------------------------------------ JAX side


def jax_rate(points: dict, duration: float, repeats: int, substeps: int) -> dict:
    import jax

    from pneujax.grid import evaluate_grid

    n_pts = points["kp"].size
    kw = dict(duration=duration, substeps=substeps, chunk_size=n_pts)
    res = evaluate_grid("pid", points, TRAJ, **kw)  # compile + warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = evaluate_grid("pid", points, TRAJ, **kw)
        best = min(best, time.perf_counter() - t0)
    steps = n_pts * len(TRAJ) * res.n_samples
    return {
        "devices": len(jax.devices()),
        "platform": jax.devices()[0].platform,
        "time_s": best,
        "steps": steps,
        "steps_per_s": steps / best,
        "n_samples": res.n_samples,
        "failed": int(res.failed.sum()),
    }


def step_cost(substeps: int, batch: int = 6144) -> dict:
    """XLA cost analysis of one control step (PID + plant) of a batch, per simulation."""
    import jax
    import jax.numpy as jnp

    import pneujax as pj

    ctrl = pj.get_controller("pid")
    params = pj.PlantParams()

    def step(x, cs, g, ref):
        meas = jnp.stack([x[0], x[2], x[3]])
        u, cs = ctrl.step(g, cs, meas, ref, pj.TS, 0.0)
        return pj.advance(x, u, params, pj.TS, substeps), cs

    x = jnp.tile(pj.rest_state(0.38, params)[None], (batch, 1))
    g = pj.PIDGains(*(jnp.full(batch, v) for v in pj.thesis_gains("pid", "yd1")))
    cs = ctrl.init(pj.thesis_gains("pid", "yd1"), jnp.array([0.38, 2e5, 2e5]), jnp.zeros(4), pj.TS)
    cs = jax.tree.map(lambda a: jnp.full(batch, a), cs)
    ref = jnp.zeros((batch, 4))
    comp = jax.jit(jax.vmap(step)).lower(x, cs, g, ref).compile()
    cost = comp.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {
        "flops": float(cost.get("flops", float("nan"))) / batch,
        "transcendentals": float(cost.get("transcendentals", 0.0)) / batch,
        "bytes": float(cost.get("bytes accessed", float("nan"))) / batch,
    }


def cpu_vector_peak() -> tuple[float, str]:
    """Elementwise float64 vector-op peak of this machine's cores, ops/s, and how it is made."""
    flags = ""
    ghz = None
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
        flags = next(line for line in info.splitlines() if line.startswith("flags"))
        mhz = [float(line.split(":")[1]) for line in info.splitlines() if "MHz" in line]
        ghz = max(mhz) / 1e3 if mhz else None
    except (OSError, StopIteration, ValueError):
        pass
    lanes = 8 if "avx512f" in flags else 4 if "avx2" in flags else 2
    cores = os.cpu_count() or 1
    ghz = ghz or 2.5
    peak = cores * ghz * 1e9 * lanes * 2  # 2 vector ALU ports
    how = f"{cores} cores x {ghz:.2f} GHz x {lanes} float64 lanes x 2 vector ports"
    return peak, how


# ------------------------------------------------------------------ float32 vs float64


def precision(n_points: int, duration: float) -> dict:
    import jax

    from pneujax.grid import evaluate_grid

    pts = pid_grid(n_points)
    r64 = evaluate_grid("pid", pts, TRAJ, duration=duration)
    jax.config.update("jax_enable_x64", False)
    try:
        r32 = evaluate_grid("pid", pts, TRAJ, duration=duration)
    finally:
        jax.config.update("jax_enable_x64", True)
    rel = np.abs(r32.rmse / r64.rmse - 1.0)
    absmm = np.abs(r32.rmse - r64.rmse) * 1e3
    return {
        "dtype": r32.dtype,
        "max_rel": np.nanmax(rel, axis=0).tolist(),
        "median_rel": np.nanmedian(rel, axis=0).tolist(),
        "max_abs_mm": np.nanmax(absmm, axis=0).tolist(),
        "failed64": int(r64.failed.sum()),
        "failed32": int(r32.failed.sum()),
    }


# ------------------------------------------------------------------ 100k grid (peak memory)


def big_child(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    from pneujax.grid import evaluate_grid

    pts = pid_grid(args.big_points)
    t0 = time.perf_counter()

    def report(p):
        if p.chunk % 10 == 0 or p.chunk == p.n_chunks:
            print(
                f"big: chunk {p.chunk}/{p.n_chunks}, {p.done}/{p.n_points} points, "
                f"{p.steps_per_s / 1e6:.2f} M steps/s, {p.wall_s:.0f} s",
                file=sys.stderr,
                flush=True,
            )

    res = evaluate_grid("pid", pts, TRAJ, callback=report)
    out = {
        "points": res.n_points,
        "done": int(res.done.sum()),
        "n_samples": res.n_samples,
        "chunk_size": res.chunk_size,
        "devices": res.n_devices,
        "time_s": time.perf_counter() - t0,
        "failed": int(res.failed.sum()),
        "best_mean_rmse_mm": float(np.nanmin(np.nanmean(res.rmse, axis=1)) * 1e3),
    }
    print(json.dumps(out), flush=True)
    return 0


def run_big(args) -> int:
    cmd = [sys.executable, __file__, "--big-child", "--big-points", str(args.big_points)]
    env = dict(os.environ)
    if args.devices:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    print(f"100k grid: {' '.join(cmd[1:])} (devices={args.devices or 1})", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    rss_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB on Linux
    if proc.returncode != 0:
        print(f"child failed with {proc.returncode}", flush=True)
        return 1
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    steps = out["done"] * len(TRAJ) * out["n_samples"]
    print(
        f"100k grid: {out['done']}/{out['points']} points x {len(TRAJ)} trajectories x "
        f"{out['n_samples']} samples ({out['n_samples'] * 1.5e-3:g} s), float64, "
        f"{out['devices']} device(s), chunk {out['chunk_size']} points\n"
        f"  wall {wall:.0f} s ({out['time_s']:.0f} s in evaluate_grid), "
        f"{steps / out['time_s'] / 1e6:.2f} M steps/s, failed {out['failed']}, "
        f"best mean RMSE {out['best_mean_rmse_mm']:.3f} mm\n"
        f"  peak memory (ru_maxrss of the child): {rss_kib / 2**20:.2f} GiB",
        flush=True,
    )
    return 0


# ------------------------------------------------------------------ main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1024, help="gain sets (default 1024)")
    parser.add_argument("--duration", type=float, default=2.0, help="JAX horizon, s (default 2)")
    parser.add_argument(
        "--numpy-duration",
        type=float,
        default=0.3,
        help="numpy horizon, s (default 0.3; the rate does not depend on it)",
    )
    parser.add_argument("--substeps", type=int, default=2, help="ROS2 substeps (default 2)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--devices",
        type=int,
        default=None,
        help="force this many CPU devices (default: 1 here, and a subprocess with one per core)",
    )
    parser.add_argument(
        "--check-points",
        type=int,
        default=4,
        help="points of the numpy-vs-JAX RMSE check (default 4)",
    )
    parser.add_argument(
        "--f32-points",
        type=int,
        default=64,
        help="points of the float32-vs-float64 grid, 20 s (default 64)",
    )
    parser.add_argument("--jax-only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--big", action="store_true", help="only the peak memory of a 100,000-point x 6 x 20 s grid"
    )
    parser.add_argument("--big-points", type=int, default=100_000)
    parser.add_argument("--big-child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.devices:  # before JAX is imported
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "")
            + f" --xla_force_host_platform_device_count={args.devices}"
        )
    if args.big:
        if args.devices is None:
            args.devices = os.cpu_count() or 1
        return run_big(args)
    if args.big_child:
        return big_child(args)

    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    import pneujax as pj

    points = pid_grid(args.points)
    jx = jax_rate(points, args.duration, args.repeats, args.substeps)
    if args.jax_only:
        print(json.dumps(jx))
        return 0

    n_sims = args.points * len(TRAJ)
    print(
        f"PID grid: {args.points} gain sets x {len(TRAJ)} trajectories = {n_sims} simulations, "
        f"float64, ROS2 {args.substeps} substeps, 1 control step = one 1.5 ms sample"
    )
    print(
        f"JAX   ({jx['devices']} {jx['platform']} device): {args.duration:g} s horizon "
        f"({jx['n_samples']} samples), best {jx['time_s']:.3f} s -> "
        f"{jx['steps_per_s'] / 1e6:.2f} M steps/s"
    )
    multi = None
    cores = os.cpu_count() or 1
    if args.devices is None and cores > 1:
        cmd = [
            sys.executable,
            __file__,
            "--jax-only",
            "--devices",
            str(cores),
            "--points",
            str(args.points),
            "--duration",
            str(args.duration),
            "--repeats",
            str(args.repeats),
            "--substeps",
            str(args.substeps),
        ]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode == 0:
            multi = json.loads(out.stdout.strip().splitlines()[-1])
            print(
                f"JAX   ({multi['devices']} CPU devices, sharded): best {multi['time_s']:.3f} s "
                f"-> {multi['steps_per_s'] / 1e6:.2f} M steps/s"
            )
        else:
            print(f"JAX   ({cores} CPU devices): subprocess failed: {out.stderr[-300:]}")

    # numpy, same simulations
    model = NumpyModel(pj.PlantParams())
    g, yd, y0 = numpy_inputs(points, args.numpy_duration)
    t0 = time.perf_counter()
    rm_np = model.rmse(g["kp"], g["ki"], g["kd"], yd, y0, pj.TS, args.substeps)
    t_np = time.perf_counter() - t0
    np_rate = yd.size / t_np
    print(
        f"numpy (vectorised over {n_sims} simulations): {args.numpy_duration:g} s horizon "
        f"({yd.shape[0]} samples), {t_np:.2f} s -> {np_rate / 1e6:.3f} M steps/s"
    )
    print(f"ratio JAX / numpy: {jx['steps_per_s'] / np_rate:.1f}x (1 device)", end="")
    if multi:
        print(f", {multi['steps_per_s'] / np_rate:.1f}x ({multi['devices']} devices)", end="")
    print("  [targets: >= 10 M steps/s, >= 50x numpy]")

    # numpy == JAX on a few points (same horizon as the numpy timing)
    from pneujax.grid import evaluate_grid

    idx = np.linspace(0, args.points - 1, args.check_points).astype(int)
    few = {k: v[idx] for k, v in points.items()}
    rj = evaluate_grid("pid", few, TRAJ, duration=args.numpy_duration, substeps=args.substeps)
    rn = rm_np.reshape(args.points, len(TRAJ))[idx]
    rel = np.abs(rn / rj.rmse - 1.0)
    print(
        f"numpy vs JAX RMSE ({args.check_points} points x {len(TRAJ)} trajectories, "
        f"{args.numpy_duration:g} s): max relative difference {np.nanmax(rel):.2e} "
        f"({'OK' if np.nanmax(rel) <= 1e-9 else 'MISMATCH'}, tolerance 1e-9)"
    )

    # float32 vs float64
    pr = precision(args.f32_points, 20.0)
    print(f"float32 vs float64 ({args.f32_points} points x 6 trajectories x 20 s), per trajectory:")
    for j, t in enumerate(TRAJ):
        print(
            f"  {t}: max rel {pr['max_rel'][j]:.1e}, median rel {pr['median_rel'][j]:.1e}, "
            f"max abs {pr['max_abs_mm'][j]:.2e} mm"
        )
    print(f"  non-finite runs: float64 {pr['failed64']}, float32 {pr['failed32']}")
    jax.config.update("jax_enable_x64", False)
    try:
        j32 = jax_rate(points, args.duration, args.repeats, args.substeps)
    finally:
        jax.config.update("jax_enable_x64", True)
    print(
        f"  speed, the grid above on 1 device: float32 {j32['steps_per_s'] / 1e6:.2f} M steps/s "
        f"vs float64 {jx['steps_per_s'] / 1e6:.2f} M steps/s"
    )

    # distance from the hardware limit
    cost = step_cost(args.substeps)
    peak, how = cpu_vector_peak()
    ops = cost["flops"] + cost["transcendentals"]
    print(
        f"per control step (XLA cost analysis): {cost['flops']:.0f} elementwise ops + "
        f"{cost['transcendentals']:.0f} transcendentals, {cost['bytes']:.0f} bytes accessed"
    )
    print(
        f"hardware: vector peak ~{peak / 1e9:.0f} G lane-ops/s ({how}) -> at most "
        f"~{peak / ops / 1e6:.0f} M steps/s if every op took one lane of one vector issue slot "
        "(divisions and square roots take several)"
    )
    print(
        f"  1 device: {jx['steps_per_s'] * ops / 1e9:.1f} G ops/s = "
        f"{100 * jx['steps_per_s'] * ops / (peak / cores):.0f}% of one core's peak"
    )
    if multi:
        n = multi["devices"]
        print(
            f"  {n} devices: {multi['steps_per_s'] * ops / 1e9:.1f} G ops/s = "
            f"{100 * multi['steps_per_s'] * ops / (peak * min(n, cores) / cores):.0f}% of "
            f"{min(n, cores)} cores' peak"
        )
    n_ops = model_ops(model, args.substeps)
    print(
        f"numpy: {n_ops} array ops per control step, each over {n_sims} simulations: "
        f"{1e9 / (np_rate * n_ops):.2f} ns per element-op; 50x numpy would be "
        f"{50 * np_rate / 1e6:.0f} M steps/s = {50 * np_rate * ops / peak:.1f}x the vector peak "
        "at XLA's op count"
    )
    return 0


def model_ops(model: NumpyModel, substeps: int) -> int:
    """Count the numpy array operations of one control step (by tracing ufunc calls)."""
    count = [0]

    class Counted(np.ndarray):
        def __array_ufunc__(self, ufunc, method, *inputs, **kw):
            count[0] += 1
            inputs = [np.asarray(i) if isinstance(i, Counted) else i for i in inputs]
            if "out" in kw:
                kw["out"] = tuple(np.asarray(o) for o in kw["out"])
            return np.asarray(getattr(ufunc, method)(*inputs, **kw)).view(Counted)

        def __array_function__(self, func, types, args, kwargs):
            count[0] += 1
            conv = [np.asarray(a) if isinstance(a, Counted) else a for a in args]
            return np.asarray(func(*conv, **kwargs)).view(Counted)

    s = 4
    yd = np.full((1, s), 0.38).view(Counted)
    y0 = np.full(s, 0.38)
    gains = [np.full(s, v).view(Counted) for v in (65.0, 0.5, 0.05)]
    model.rmse(*gains, yd, y0, 1.5e-3, substeps)
    return count[0]


if __name__ == "__main__":
    sys.exit(main())
