"""Calibrate the extended plant's unmodelled effects to Table 5.4 (issue 9).

Fits the effect parameters of :class:`pneujax.PlantParams` by gradient descent (optax Adam)
through the closed-loop simulator, so that the thesis' controllers with the thesis' gains
(Tables 5.1, 5.3) give the RMSE the thesis measured on the test bed (Table 5.4).

Loss: the mean over the 12 PID and NPID cells of ``log(RMSE_sim / RMSE_exp)²``. The 6 SMC cells
are held out (evaluated with both readings of Table 5.2, never fitted). The fit runs
``--duration`` s (default 10 s: one period of the slow sines, two square-wave periods) with
``--substeps`` (1) and ``--smoothing`` (0.01) for the gradient; every number reported is the
exact controller over the full 20 s at 2 substeps.

Parameters and their bounds (each mapped from an unbounded θ by a sigmoid box, log-scaled where
the range spans a decade or more). Ranges are docs/thesis_reading.md "Unmodelled effects" ("docs"
below) and the sources it cites, unless marked as chosen here:

================  =====================  ==========================================================
field             range                  source
================  =====================  ==========================================================
Fc                5–30 N                 "Coulomb friction a modest fraction of the ≈ 100 N full
                                         force at 2 bar" (10–20 % of it, Tran & Yanada 2013),
                                         widened to 5–30 N
Fs                1.25–1.5 × Fc          breakaway 25–50 % above running friction
vs                5–20 mm/s (log)        Stribeck velocity, docs
sigma0            1e4–1e6 N/m (log)      bristle stiffness, docs
sigma1            2·0.7·sqrt(σ0 M) − Fv  the usual damping rule (ζ = 0.7, docs), floored at 0; not
                                         free
Fv                60–400 N·s/m (log)     re-fit around App. A's 240 within a plausible range
valve_wn          2π·80–2π·150 rad/s     spool bandwidth 80–150 Hz (proportional valves of this
                                         class; open libraries default to 80 Hz)
valve_zeta        0.7–0.9                spool damping, docs
u_deadband        0–0.5 V                chosen here: an overlap of ≤ 10 % of the ±5 V command
                                         (docs names a dead band, no number; a first fit
                                         with ≤ 0.25 V ended at 0.23 V, at its bound)
delay             1, 2, 3 samples        1–3 samples of transport delay (outer loop, integer)
c_supply          1e-8–1e-7 m³/(s·Pa)    chosen here: a 1/4" line + regulator has a sonic
                  (log)                  conductance of the order of the valve's own at full
                                         opening (4e-8), so 0.25–2.5× it
c_leak            0–3e-11 m³/(s·Pa)      chosen here: ≤ 0.2 l/min (ANR) across the seal at 1 bar
                                         difference, a worn piston seal
c_leak_valve      0–3e-11 m³/(s·Pa)      chosen here: internal leakage of a spool valve in its
                                         centre position, same order as the seal's
y_quantum         1–20 µm (log)          encoder quantum of µm order (docs: not found). The
                                         straight-through rule gives a zero derivative with
                                         respect to the quantum itself, so it stays at its
                                         start, 5 µm: fixed in effect
p_noise           0–1.5 kPa              Festo-class sensor repeatability ±0.3 % FS of 10 bar
                                         = ±3 kPa, read as ±2σ
p_quantum         244 Pa (fixed)         12-bit conversion over 10 bar (1e6/4096 Pa)
================  =====================  ==========================================================

Writes into ``--out`` (default ``results/calibration``): ``fitted_params.py`` (the fitted set as
``PlantParams(...)`` keyword arguments), ``table_5_4.md`` (all 18 cells, experiment vs both
plants, factor-2 counts), ``claims.md`` (chapter 5's qualitative claims, checked on both
plants), ``smc_readings.md`` (the held-out SMC cells with both readings of Table 5.2),
``history.json`` and ``calibration.png``.

Run (from the repository root; ``PYTHONPATH=.`` picks up this checkout's ``pneujax``)::

    PYTHONPATH=. python experiments/calibrate_table_5_4.py --steps 150      # ≈ 10 min, 2 cores
    PYTHONPATH=. python experiments/calibrate_table_5_4.py --steps 3 --duration 2 \
        --eval-duration 4 --delays 2                                        # short check

The delay with the lowest exact 12-cell loss (20 s, 2 substeps) is kept. Adam keeps the lowest
smoothed loss seen (the loss is not monotone at this step size).
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np

FIT_CONTROLLERS = ("pid", "npid")
HELD_OUT = "smc"
FACTOR = 2.0
P_QUANTUM = 1e6 / 4096  # Pa: 12-bit over 10 bar
ZETA_BRISTLE = 0.7  # σ1 = 2 ζ sqrt(σ0 M) − Fv (docs/thesis_reading.md "Unmodelled effects")

# name: (low, high, log-scaled?)
BOUNDS = {
    "Fc": (5.0, 30.0, False),
    "Fs_ratio": (1.25, 1.5, False),
    "vs": (5e-3, 20e-3, True),
    "sigma0": (1e4, 1e6, True),
    "Fv": (60.0, 400.0, True),
    "valve_wn": (2 * math.pi * 80, 2 * math.pi * 150, False),
    "valve_zeta": (0.7, 0.9, False),
    "u_deadband": (0.0, 0.5, False),
    "c_supply": (1e-8, 1e-7, True),
    "c_leak": (0.0, 3e-11, False),
    "c_leak_valve": (0.0, 3e-11, False),
    "y_quantum": (1e-6, 20e-6, True),
    "p_noise": (0.0, 1500.0, False),
}
"""Box of every fitted quantity (see the module docstring for the sources)."""

START = {
    "Fc": 15.0,
    "Fs_ratio": 1.35,
    "vs": 0.01,
    "sigma0": 1e5,
    "Fv": 240.0,
    "valve_wn": 2 * math.pi * 100,
    "valve_zeta": 0.8,
    "u_deadband": 0.05,
    "c_supply": 4e-8,
    "c_leak": 5e-12,
    "c_leak_valve": 5e-12,
    "y_quantum": 5e-6,
    "p_noise": 500.0,
}
"""Start of the fit: mid-range, App. A's Fv."""


def _logit(q):
    q = min(max(q, 1e-6), 1 - 1e-6)
    return math.log(q / (1 - q))


def theta_from_values(values: dict) -> np.ndarray:
    """Unbounded θ of a dict of values inside :data:`BOUNDS`."""
    out = []
    for name, (lo, hi, log) in BOUNDS.items():
        v = values[name]
        q = (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)) if log else (
            (v - lo) / (hi - lo)
        )  # fmt: skip
        out.append(_logit(q))
    return np.array(out)


def values_from_theta(theta):
    """Sigmoid box: θ (unbounded) → dict of values inside :data:`BOUNDS` (jax or numpy)."""
    import jax

    out = {}
    for i, (name, (lo, hi, log)) in enumerate(BOUNDS.items()):
        q = jax.nn.sigmoid(theta[i])
        if log:
            out[name] = lo * (hi / lo) ** q
        else:
            out[name] = lo + (hi - lo) * q
    return out


def plant_fields(values: dict, delay, M=5.8) -> dict:
    """The :class:`pneujax.PlantParams` keyword arguments of a fitted value set."""
    import jax.numpy as jnp

    sigma1 = jnp.maximum(2 * ZETA_BRISTLE * jnp.sqrt(values["sigma0"] * M) - values["Fv"], 0.0)
    return dict(
        Fc=values["Fc"],
        Fs=values["Fc"] * values["Fs_ratio"],
        vs=values["vs"],
        sigma0=values["sigma0"],
        sigma1=sigma1,
        Fv=values["Fv"],
        valve_wn=values["valve_wn"],
        valve_zeta=values["valve_zeta"],
        u_deadband=values["u_deadband"],
        delay=delay,
        c_supply=values["c_supply"],
        c_leak=values["c_leak"],
        c_leak_valve=values["c_leak_valve"],
        y_quantum=values["y_quantum"],
        p_noise=values["p_noise"],
        p_quantum=P_QUANTUM,
    )


def _stacked_gains(controller: str, trajs, dtype, smc_reading: str = "notes"):
    import jax
    import jax.numpy as jnp

    import pneujax as pj

    if controller == "smc":
        gs = [pj.thesis_gains(controller, t, smc_reading=smc_reading) for t in trajs]
    else:
        gs = [pj.thesis_gains(controller, t) for t in trajs]
    return jax.tree.map(lambda *a: jnp.asarray(a, dtype=dtype), *gs)


class Fit:
    """The 12-cell loss and its gradient in θ, for one delay (static structure)."""

    def __init__(self, duration: float, substeps: int, smoothing: float, seed: int):
        import jax
        import jax.numpy as jnp

        import pneujax as pj

        self.trajs = pj.THESIS_TRAJECTORIES
        refs, y0 = pj.stack_references(self.trajs, pj.TS, duration)
        self.refs, self.y0 = refs, y0
        self.target = {
            c: jnp.asarray([pj.THESIS_RMSE_MM[c][t] * 1e-3 for t in self.trajs])
            for c in FIT_CONTROLLERS
        }
        self.gains = {c: _stacked_gains(c, self.trajs, refs.dtype) for c in FIT_CONTROLLERS}
        self.keys = jax.random.split(jax.random.PRNGKey(seed), len(self.trajs))
        self.substeps, self.smoothing = substeps, smoothing
        self._vg = None

    def cell_rmse(self, theta, delay):
        """RMSE (m) of the 12 fitted cells, ``{controller: (6,)}``."""
        import jax

        import pneujax as pj

        params = pj.PlantParams(**plant_fields(values_from_theta(theta), delay))
        out = {}
        for c in FIT_CONTROLLERS:

            def one(g, r, y0, k, c=c):
                return pj.tracking_rmse(
                    c, g, r, y0, params, pj.TS, self.substeps, self.smoothing, key=k
                )

            out[c] = jax.vmap(one)(self.gains[c], self.refs, self.y0, self.keys)
        return out

    def loss(self, theta, delay):
        import jax.numpy as jnp

        r = self.cell_rmse(theta, delay)
        logs = jnp.concatenate([jnp.log(r[c] / self.target[c]) for c in FIT_CONTROLLERS])
        return jnp.mean(logs**2), logs

    def value_and_grad(self, theta, delay: int):
        """``((loss, log ratios), dloss/dθ)``; one compilation for every delay (the delay is a
        traced, integer-valued float leaf)."""
        import jax

        if self._vg is None:
            self._vg = jax.jit(jax.value_and_grad(self.loss, has_aux=True))
        return self._vg(theta, float(delay))


def fit_delay(fit: Fit, delay: int, steps: int, lr: float, theta0):
    """Adam in θ for one delay; returns the best (lowest-loss) θ seen and the history."""
    import jax.numpy as jnp
    import optax

    opt = optax.adam(lr)
    theta = jnp.asarray(theta0)
    state = opt.init(theta)
    best = (math.inf, theta)
    hist = []
    t0 = time.perf_counter()
    for k in range(steps + 1):
        (loss, logs), g = fit.value_and_grad(theta, delay)
        loss = float(loss)
        finite = math.isfinite(loss) and bool(jnp.all(jnp.isfinite(g)))
        hist.append({"step": k, "loss": loss, "n_within": int(np.sum(np.abs(logs) <= math.log(2)))})
        if finite and loss < best[0]:
            best = (loss, theta)
        if k == steps:
            break
        if not finite:  # a non-finite member: step back towards the best and halve nothing else
            theta = best[1]
            continue
        upd, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, upd)
        if k % 10 == 0:
            print(
                f"  delay {delay} step {k:3d}: loss {loss:.4f}, {hist[-1]['n_within']}/12 "
                f"({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    return best[1], best[0], hist


# ---------------------------------------------------------------------------------------------
# Evaluation: exact controllers, full duration, traces


def run_cells(params, duration: float, substeps: int, seed: int, smc_reading: str = "notes"):
    """All 18 cells with traces: ``{controller: SimResult of numpy arrays, leading axis 6}``."""
    import jax

    import pneujax as pj

    trajs = pj.THESIS_TRAJECTORIES
    refs, y0 = pj.stack_references(trajs, pj.TS, duration)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(trajs))
    out = {}
    for c in ("pid", "smc", "npid"):
        gains = _stacked_gains(c, trajs, refs.dtype, smc_reading)

        def one(g, r, y, k, c=c):
            return pj.simulate(c, g, (r, y), params, substeps=substeps, key=k)

        res = jax.jit(jax.vmap(one))(gains, refs, y0, keys)
        out[c] = jax.tree.map(np.asarray, res)
    return out


def within(sim_mm, exp_mm):
    return abs(math.log(sim_mm / exp_mm)) <= math.log(FACTOR) if sim_mm > 0 else False


def table_markdown(metrics_by_plant: dict) -> tuple[str, dict]:
    """All 18 cells: experiment vs each plant, with the within-factor-2 counts."""
    import pneujax as pj

    T = pj.THESIS_TRAJECTORIES
    plants = list(metrics_by_plant)
    head = "| controller | trajectory | experiment | " + " | ".join(plants) + " |"
    lines = [
        "Table 5.4, RMSE (5.7) in mm: experiment (thesis) vs simulation with the thesis' gains "
        "(exact controllers, 2 substeps). `*` = within a factor 2 of the experiment.",
        "",
        head,
        "|" + " --- |" * (3 + len(plants)),
    ]
    counts = {p: {"all": 0, "fit": 0, "smc": 0} for p in plants}
    for c in ("pid", "npid", "smc"):
        for t in T:
            exp = pj.THESIS_RMSE_MM[c][t]
            cells = []
            for p in plants:
                sim = metrics_by_plant[p][c][t]["rmse_mm"]
                ok = within(sim, exp)
                counts[p]["all"] += ok
                counts[p]["smc" if c == "smc" else "fit"] += ok
                cells.append(f"{sim:.3f}{' *' if ok else ''}")
            tag = " (held out)" if c == HELD_OUT else ""
            lines.append(f"| {c}{tag} | {t} | {exp:.3f} | " + " | ".join(cells) + " |")
    lines.append("")
    for p in plants:
        n = counts[p]
        lines.append(
            f"* {p}: {n['all']} of 18 within a factor 2 ({n['fit']} of 12 fitted PID/NPID cells, "
            f"{n['smc']} of 6 held-out SMC cells)."
        )
    return "\n".join(lines) + "\n", counts


def claims(m: dict, res: dict, ps: float) -> list[tuple[str, bool, str]]:
    """Chapter 5's qualitative claims on one plant: (claim, holds, numbers)."""
    import pneujax as pj

    T = pj.THESIS_TRAJECTORIES
    out = []
    res_pid = [m["pid"][t]["final_err_mm"] for t in ("yd5", "yd6")]
    res_npid = [m["npid"][t]["final_err_mm"] for t in ("yd5", "yd6")]
    out.append(
        (
            "PID leaves a residual error on the square waves (Coulomb friction)",
            min(res_pid) > 0.5,
            f"median |Δy| at the end of each plateau: PID yd5 {res_pid[0]:.2f}, yd6 "
            f"{res_pid[1]:.2f} mm (NPID {res_npid[0]:.2f}, {res_npid[1]:.2f} mm); "
            "holds if > 0.5 mm",
        )
    )
    du = {c: np.mean([m[c][t]["du_rms"] for t in T]) for c in ("pid", "smc", "npid")}
    out.append(
        (
            "the SMC chatters",
            du["smc"] > 2 * max(du["pid"], du["npid"]),
            "RMS of the sample-to-sample change of u, mean over the 6 trajectories: "
            + ", ".join(f"{c.upper()} {v:.3f} V" for c, v in du.items())
            + "; holds if SMC > 2× the others",
        )
    )
    r = {t: m["pid"][t]["rmse_mm"] for t in T}
    out.append(
        (
            "the PID is better on the fine sines than on the wide ones",
            r["yd3"] < r["yd1"] and r["yd4"] < r["yd2"],
            f"PID yd3 {r['yd3']:.2f} < yd1 {r['yd1']:.2f}, yd4 {r['yd4']:.2f} < yd2 "
            f"{r['yd2']:.2f} mm",
        )
    )
    best = [t for t in T if min(("pid", "smc", "npid"), key=lambda c: m[c][t]["rmse_mm"]) == "npid"]
    out.append(
        (
            "the NPID is best on (at least) 5 of 6 trajectories",
            len(best) >= 5,
            f"NPID lowest RMSE on {len(best)} of 6 ({', '.join(best) or 'none'})",
        )
    )
    pmax = {c: max(float(res[c].p1[i].max()), float(res[c].p2[i].max())) for c, i in
            [(c, T.index("yd5")) for c in ("pid", "smc", "npid")]}  # fmt: skip
    pmax_all = max(
        max(float(res[c].p1.max()), float(res[c].p2.max())) for c in ("pid", "smc", "npid")
    )
    out.append(
        (
            "no chamber reaches p_s, not even on y_d5",
            pmax_all < ps - 1e3,
            "max chamber pressure on yd5: "
            + ", ".join(f"{c.upper()} {v / 1e5:.4f}" for c, v in pmax.items())
            + f" bar; over all 18 runs {pmax_all / 1e5:.4f} bar; p_s = {ps / 1e5:.4f} bar "
            "(holds if every run stays 1 kPa below p_s)",
        )
    )
    return out


def _metrics(res, dt):
    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    import chapter5

    return chapter5.metrics(res, dt)


def format_params(fields: dict) -> str:
    body = ",\n".join(f"    {k}={float(v)!r}" for k, v in fields.items())
    return f"PlantParams(\n{body},\n)"


def plot(path, metrics_by_plant, hist_by_delay):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import pneujax as pj

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.6))
    marks = {"pid": "o", "npid": "s", "smc": "^"}
    colours = dict(zip(metrics_by_plant, ("tab:grey", "tab:red", "tab:blue"), strict=False))
    for p, m in metrics_by_plant.items():
        for c, mk in marks.items():
            x = [pj.THESIS_RMSE_MM[c][t] for t in pj.THESIS_TRAJECTORIES]
            y = [m[c][t]["rmse_mm"] for t in pj.THESIS_TRAJECTORIES]
            ax.scatter(x, y, marker=mk, color=colours[p], label=f"{p}, {c.upper()}",
                       facecolors="none" if c == HELD_OUT else colours[p])  # fmt: skip
    lim = np.array([0.05, 1000.0])
    ax.plot(lim, lim, "k-", lw=0.8)
    ax.fill_between(lim, lim / FACTOR, lim * FACTOR, color="k", alpha=0.08, label="factor 2")
    ax.set(xscale="log", yscale="log", xlim=lim, ylim=lim, xlabel="experiment RMSE (mm)",
           ylabel="simulation RMSE (mm)", title="Table 5.4: simulation vs experiment")  # fmt: skip
    ax.legend(fontsize=7, loc="upper left")
    for d, h in hist_by_delay.items():
        ax2.plot([r["loss"] for r in h], label=f"delay {d}")
    ax2.set(xlabel="Adam step", ylabel="mean log² ratio (12 fitted cells)", yscale="log",
            title="calibration loss (fit duration, smoothed)")  # fmt: skip
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _load(path):
    """A fitted set from a ``fitted_params.py`` written by this script (``--evaluate``)."""
    import pneujax as pj

    text = pathlib.Path(path).read_text()
    fitted = eval(text, {"PlantParams": pj.PlantParams})  # the file this script writes
    fields = {f: getattr(fitted, f) for f in fitted._field_names}
    return fitted, fields, float("nan"), int(fitted.delay), {}, 0.0


def _fit_all(args):
    """Adam per delay, then the delay with the lowest exact 12-cell loss."""
    import pneujax as pj

    t0 = time.perf_counter()
    fit = Fit(args.duration, args.substeps, args.smoothing, args.seed)
    theta0 = theta_from_values(START)
    results, hists = {}, {}
    for d in args.delays:
        print(f"fitting delay {d} ({args.steps} Adam steps, {args.duration:g} s runs)")
        theta, loss, hist = fit_delay(fit, d, args.steps, args.lr, theta0)
        results[d], hists[d] = (theta, loss), hist
        print(f"  delay {d}: best fit loss {loss:.4f}")
    t_fit = time.perf_counter() - t0
    evals = {}
    for d, (theta, _) in results.items():
        params = pj.PlantParams(**plant_fields(values_from_theta(theta), float(d)))
        res = run_cells(params, args.eval_duration, 2, args.seed)
        m = {c: _metrics(r, pj.TS) for c, r in res.items()}
        logs = [math.log(m[c][t]["rmse_mm"] / pj.THESIS_RMSE_MM[c][t])
                for c in FIT_CONTROLLERS for t in pj.THESIS_TRAJECTORIES]  # fmt: skip
        evals[d] = (float(np.mean(np.square(logs))), params, res, m)
        print(f"delay {d}: exact 12-cell loss {evals[d][0]:.4f}")
    best_d = min(evals, key=lambda d: evals[d][0])
    exact_loss, fitted, res_fit, m_fit = evals[best_d]
    fields = plant_fields(values_from_theta(results[best_d][0]), float(best_d))
    return fitted, fields, exact_loss, best_d, hists, t_fit, res_fit, m_fit


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/calibration", help="output folder")
    parser.add_argument("--steps", type=int, default=150, help="Adam steps per delay")
    parser.add_argument("--duration", type=float, default=10.0, help="fit run length, s")
    parser.add_argument("--eval-duration", type=float, default=20.0, help="report run length, s")
    parser.add_argument("--delays", type=int, nargs="+", default=[1, 2, 3], help="samples")
    parser.add_argument("--lr", type=float, default=0.15, help="Adam step size in θ")
    parser.add_argument("--substeps", type=int, default=1, help="fit substeps (report: 2)")
    parser.add_argument("--smoothing", type=float, default=0.01, help="fit smoothing")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise key")
    parser.add_argument("--no-plot", action="store_true")
    parser.add_argument(
        "--evaluate", metavar="FILE", help="skip the fit: evaluate a fitted_params.py"
    )
    args = parser.parse_args(argv)
    for name in ("duration", "eval_duration", "lr"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.steps < 0 or args.substeps < 1 or args.smoothing < 0:
        parser.error("--steps must be >= 0, --substeps >= 1, --smoothing >= 0")
    if any(d < 0 or d > 8 for d in args.delays):
        parser.error(f"--delays must lie in 0..8 samples, got {args.delays}")

    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()  # as the CLI does: each simulation loop one CPU kernel
    import pneujax as pj

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    base = pj.PlantParams()
    if args.evaluate:
        fitted, fields, exact_loss, best_d, hists, t_fit = _load(args.evaluate)
        res_fit = run_cells(fitted, args.eval_duration, 2, args.seed)
        m_fit = {c: _metrics(r, pj.TS) for c, r in res_fit.items()}
    else:
        fitted, fields, exact_loss, best_d, hists, t_fit, res_fit, m_fit = _fit_all(args)
    res_base = run_cells(base, args.eval_duration, 2, args.seed)
    m_base = {c: _metrics(r, pj.TS) for c, r in res_base.items()}

    text_params = format_params(fields)
    if not args.evaluate:
        (out / "fitted_params.py").write_text(
            "# Fitted by experiments/calibrate_table_5_4.py "
            f"(delay {best_d}, exact 12-cell loss {exact_loss:.4f}; "
            f"{args.steps} steps, fit {args.duration:g} s, {args.substeps} substep(s))\n"
            + text_params
            + "\n"
        )
    table, counts = table_markdown({"PlantParams()": m_base, "fitted": m_fit})
    (out / "table_5_4.md").write_text(table)

    lines = ["# Chapter 5's claims, checked on both plants", ""]
    for name, m, res in (("PlantParams()", m_base, res_base), ("fitted", m_fit, res_fit)):
        lines.append(f"## {name}")
        for claim, ok, numbers in claims(m, res, float(base.ps)):
            lines.append(f"* **{'holds' if ok else 'fails'}**: {claim}. {numbers}.")
        lines.append("")
    claims_text = "\n".join(lines)
    (out / "claims.md").write_text(claims_text)

    smc_lines = [
        "# Held-out SMC cells on the fitted plant, both readings of Table 5.2",
        "",
        "| reading | " + " | ".join(pj.THESIS_TRAJECTORIES) + " | within ×2 | mean log² |",
        "|" + " --- |" * (3 + len(pj.THESIS_TRAJECTORIES)),
        "| experiment | "
        + " | ".join(f"{pj.THESIS_RMSE_MM['smc'][t]:.3f}" for t in pj.THESIS_TRAJECTORIES)
        + " | | |",
    ]
    smc_scores, smc_runs = {}, {}
    for reading in pj.controllers.SMC_TABLE_READINGS:
        res = run_cells(fitted, args.eval_duration, 2, args.seed, smc_reading=reading)["smc"]
        smc_runs[reading] = res
        r = [1e3 * float(x) for x in res.rmse]
        logs = [math.log(a / pj.THESIS_RMSE_MM["smc"][t])
                for a, t in zip(r, pj.THESIS_TRAJECTORIES, strict=True)]  # fmt: skip
        n = sum(abs(v) <= math.log(FACTOR) for v in logs)
        smc_scores[reading] = (n, float(np.mean(np.square(logs))))
        smc_lines.append(f"| {reading} | " + " | ".join(f"{a:.3f}" for a in r)
                         + f" | {n} of 6 | {smc_scores[reading][1]:.3f} |")  # fmt: skip
    supported = min(smc_scores, key=lambda k: (-smc_scores[k][0], smc_scores[k][1]))
    smc_lines += ["", f"The held-out calibration supports the **{supported}** reading."]
    smc_lines += ["", "Chapter 5's claims on the fitted plant with each reading:", ""]
    for reading, r_smc in smc_runs.items():
        res = {**res_fit, "smc": r_smc}
        m = {c: _metrics(r, pj.TS) for c, r in res.items()}
        for claim, ok, numbers in claims(m, res, float(base.ps)):
            smc_lines.append(f"* {reading}: **{'holds' if ok else 'fails'}**: {claim}. {numbers}.")
    smc_text = "\n".join(smc_lines) + "\n"
    (out / "smc_readings.md").write_text(smc_text)
    if hists:
        (out / "history.json").write_text(json.dumps({str(d): h for d, h in hists.items()}))
    if not args.no_plot:
        plot(out / "calibration.png", {"PlantParams()": m_base, "fitted": m_fit}, hists)

    print(f"\nfitted set (delay {best_d}; fit {t_fit:.0f} s):\n{text_params}\n")
    print(table)
    print(claims_text)
    print(smc_text)
    print(f"wrote {out}/ in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
