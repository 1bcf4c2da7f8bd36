"""Best loss against wall time: gradient, CMA-ES, hybrid, random search and the default tuner.

Issue 11's equal-time comparison. For each controller, objective (nominal plant, and the robust
ensemble of :mod:`tuning.robust`) and seed, every method gets the same wall-clock budget
(``--budget`` seconds per controller, after one warm-up call of each method that fills JAX's
compilation cache, turned on here in a temporary folder), per-trajectory mode, the same box and
the same normalised loss (preset chatter weights included). The score is the exact loss of
the best gains found (mean over trajectories of RMSE/RMSE_thesis + penalty; 1 = the thesis'
gains), recorded against wall time from the method's call.

Random search draws log-uniform points in the box in batches of 8 per trajectory, all evaluated
in one vmapped exact call (:meth:`tuning.objective.Problem.exact_loss`). Caveat: its loss is at
the tuning's integrator substeps (1), the tuners' final losses at their report substeps (2);
the two differ by a few per cent at most on the thesis' runs, not by the factors compared here.
Another caveat for short budgets: a tuner's budget includes its tracing and the reads of the
compilation cache, so a 3 s budget measures start-up more than search.

Prints a table (median and min–max over seeds of the final loss, and the ratio of each method's
median to CMA-ES's) and writes ``tuner_comparison.png`` (median best loss against time) and
``tuner_comparison.csv`` into ``--out``.

Run from the repository root: ``PYTHONPATH=. python experiments/tuner_comparison.py
[--budget 20] [--seeds 5] [--controllers pid,smc,npid] [--duration 20] [--no-robust]``.
A short check: ``--budget 3 --seeds 2 --duration 2 --trajectories yd1,yd3``.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import pneujax  # noqa: E402

pneujax.enable_compiled_cpu_loops()  # as the CLI does: each simulation loop one CPU kernel

from tuning import autotune, make_space, preset  # noqa: E402
from tuning.objective import Problem, make_layout  # noqa: E402
from tuning.robust import (  # noqa: E402
    DEFAULT_ENSEMBLE,
    HELDOUT_SEED_OFFSET,
    draw_ensemble,
    heldout_table,
    nominal_plant,
)

HELDOUT_SIZE = 32
"""Plants in the held-out ensemble of the robust comparison (fresh draws)."""

METHODS = ("default", "gradient", "cmaes", "hybrid", "random")


def _curve_from_history(res):
    """``(seconds, best per-trajectory loss)`` points from a :class:`TuneResult`'s history."""
    n_traj = len(res.trajectories)
    pts = []
    for h in res.history:  # a hybrid's CMA-ES records have one member per trajectory
        best = np.asarray(h["best"], float)
        per, _ = make_layout(n_traj, len(best) // n_traj, 0).best_summary(best)
        pts.append((h["seconds"], per))
    return pts


def _cell_losses(res, cfg):
    """Exact loss of the returned gains on each trajectory (the report's numbers, 2 substeps):
    ``RMSE/RMSE_thesis + w · Δu/Δu_thesis``; with ``w = 0`` it is the RMSE ratio itself."""
    w = cfg.chatter_weight
    vals = []
    for t in res.trajectories:
        loss = res.rmse_per_trajectory[t] / res.rmse_thesis[t]
        if w > 0:
            loss += w * res.chatter_per_trajectory[t] / max(res.chatter_thesis[t], 1e-3)
        vals.append(loss)
    return np.array(vals)


def random_search(controller, trajectories, cfg, budget, seed, ensemble, duration):
    """Random log-uniform search in the box for ``budget`` seconds; ``(curve, cell losses)``."""
    t0 = time.perf_counter()
    n_per = 8
    space = make_space(controller, trajectories, cfg.band)
    p = Problem(
        space,
        trajectories,
        make_layout(len(trajectories), n_per, 0),
        duration=duration,
        substeps=cfg.substeps,
        chatter_weight=cfg.chatter_weight,
        ensemble=ensemble,
        risk_measure=cfg.risk,
        alpha=cfg.cvar_alpha,
    )
    rng = np.random.default_rng(seed)
    best = np.full(len(trajectories), 1.0)  # the thesis' gains are the start
    curve = []
    while time.perf_counter() - t0 < budget:
        theta = rng.uniform(space.log_lo, space.log_hi, (p.layout.n_members, len(space.fields)))
        loss = np.asarray(p.exact_loss(theta))
        loss = np.where(np.isfinite(loss), loss, np.inf)
        for j in range(len(trajectories)):
            best[j] = min(best[j], loss[p.layout.per_trajectory_members(j)].min())
        curve.append((time.perf_counter() - t0, float(np.mean(best))))
    return curve, best.copy()


def run_one(method, controller, trajectories, budget, seed, robust, duration, chatter=None):
    """One timed run: ``(curve, cell losses (T,), per-trajectory gains or None)``."""
    cfg = preset(controller)
    if chatter is not None:
        cfg.chatter_weight = chatter
    ensemble = None
    if robust:  # the default's ensemble (same draws for every method)
        cfg.ensemble = cfg.ensemble or DEFAULT_ENSEMBLE
        ensemble = draw_ensemble(cfg.ensemble, cfg.ensemble_seed, nominal=nominal_plant())
    else:  # the nominal thesis plant, PlantParams()
        cfg.ensemble = 0
    if method == "random":
        curve, cells = random_search(
            controller, trajectories, cfg, budget, seed, ensemble, duration
        )
        return curve, cells, None
    kw = dict(mode="per_trajectory", config=cfg, seed=seed, time_budget=budget, duration=duration)
    if method != "default":
        kw["method"] = method
    if method == "cmaes":  # plain CMA-ES from the thesis' gains, without the random starts
        kw["explore_samples"] = 0
    # The budget decides when each phase stops (steps and generations are only maximums; with
    # a budget the gradient's smoothing schedule follows the clock).
    kw["cma_generations"] = kw["steps"] = 100_000
    kw["schedule"] = "time"  # the gradient phase anneals over its share of the budget
    res = autotune(controller, trajectories, **kw)
    return _curve_from_history(res), _cell_losses(res, cfg), res.per_trajectory


def _geomean(x) -> float:
    return float(np.exp(np.mean(np.log(np.asarray(x, float)))))


def _heldout_p90(controller, gains, trajectories, duration):
    """p90 RMSE (m) of per-trajectory ``gains`` on a held-out ensemble (fresh draws)."""
    cfg = preset(controller)
    held = draw_ensemble(
        HELDOUT_SIZE, cfg.ensemble_seed + HELDOUT_SEED_OFFSET, nominal=nominal_plant()
    )
    rows = heldout_table(controller, {"x": gains}, trajectories, held, duration=duration)
    return np.array([r["p90"] for r in rows])


def cell_table(cells: dict, controllers, objective, methods, trajectories, label) -> list:
    """Print the per-cell ratio of each method's median (over seeds) to CMA-ES's and the issue's
    summary (geometric means, worst cell). ``cells[(c, objective, m)]`` is ``(seeds, T)``."""
    print(f"\n{label}: median over seeds of each method / CMA-ES's, per cell")
    print("| controller | method | " + " | ".join(trajectories) + " | geomean | max |")
    print("|---|---|" + "---:|" * (len(trajectories) + 2))
    summary = []
    for m in methods:
        if m == "cmaes":
            continue
        all_r = []
        for c in controllers:
            key, ref = (c, objective, m), (c, objective, "cmaes")
            if key not in cells or ref not in cells:
                continue
            r = np.median(cells[key], axis=0) / np.median(cells[ref], axis=0)
            all_r.extend(r)
            print(
                f"| {c} | {m} | "
                + " | ".join(f"{x:.3f}" for x in r)
                + f" | {_geomean(r):.3f} | {r.max():.3f} |"
            )
            summary.append((m, c, _geomean(r), float(r.max())))
        if all_r:
            print(
                f"{m}: geomean over {len(all_r)} cells {_geomean(all_r):.3f} (target <= 0.9), "
                f"worst controller geomean "
                f"{max(g for mm, _, g, _ in summary if mm == m):.3f} (target <= 1.0), "
                f"worst cell {max(all_r):.3f} (target <= 1.1)"
            )
    return summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=20.0, help="wall seconds per run (20)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--controllers", default="pid,smc,npid")
    ap.add_argument("--trajectories", default="yd1,yd2,yd3,yd4,yd5,yd6")
    ap.add_argument("--duration", type=float, default=None, help="run length, s (20)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--no-robust", action="store_true", help="nominal objective only")
    ap.add_argument("--robust-only", action="store_true", help="robust objective only")
    ap.add_argument(
        "--chatter-weight",
        default="0",
        help="chatter weight of every method's loss: a number, or 'preset' for each "
        "controller's default (0: the plain RMSE ratio, issue 11's comparison)",
    )
    ap.add_argument("--out", default="results/tuner_comparison")
    args = ap.parse_args(argv)
    chatter = None if args.chatter_weight == "preset" else float(args.chatter_weight)
    cache = tempfile.mkdtemp(prefix="pneujax-jax-cache-")
    jax.config.update("jax_compilation_cache_dir", cache)
    trajs = args.trajectories.split(",")
    methods = args.methods.split(",")
    ctrls = args.controllers.split(",")
    objectives = [] if args.robust_only else ["nominal"]
    objectives += [] if args.no_robust else ["robust"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, curves, cells, p90 = [], {}, {}, {}
    print(
        f"budget {args.budget:g} s per run, {args.seeds} seeds, chatter weight "
        f"{args.chatter_weight}, per-trajectory mode",
        flush=True,
    )
    for c in ctrls:
        for obj in objectives:
            robust = obj == "robust"
            for m in methods:  # warm-up: fills the compilation cache
                run_one(m, c, trajs, min(args.budget, 2.0), 10_000, robust, args.duration, chatter)
            for m in methods:
                per_seed, per_seed_p90 = [], []
                for s in range(args.seeds):
                    curve, cell, gains = run_one(
                        m, c, trajs, args.budget, s, robust, args.duration, chatter
                    )
                    per_seed.append(cell)
                    curves[(c, obj, m, s)] = curve
                    if robust and gains is not None:
                        per_seed_p90.append(_heldout_p90(c, gains, trajs, args.duration))
                cells[(c, obj, m)] = np.array(per_seed)
                if per_seed_p90:
                    p90[(c, obj, m)] = np.array(per_seed_p90)
                finals = np.array(per_seed).mean(axis=1)
                rows.append(
                    {
                        "controller": c,
                        "objective": obj,
                        "method": m,
                        "median": float(np.median(finals)),
                        "min": float(np.min(finals)),
                        "max": float(np.max(finals)),
                        **{f"{t}_median": float(v) for t, v in zip(trajs, np.median(per_seed, 0))},
                    }
                )
                print(
                    f"{c:<5} {obj:<8} {m:<9} final loss median {rows[-1]['median']:.4f} "
                    f"[{rows[-1]['min']:.4f}, {rows[-1]['max']:.4f}] over {args.seeds} seeds",
                    flush=True,
                )
    cma = {(r["controller"], r["objective"]): r["median"] for r in rows if r["method"] == "cmaes"}
    print(
        f"\n| controller | objective | method | median loss | min | max | / CMA-ES (budget "
        f"{args.budget:g} s) |"
    )
    print("|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        ref = cma.get((r["controller"], r["objective"]), np.nan)
        print(
            f"| {r['controller']} | {r['objective']} | {r['method']} | {r['median']:.4f} | "
            f"{r['min']:.4f} | {r['max']:.4f} | {r['median'] / ref:.3f} |"
        )
    for obj in objectives:
        cell_table(cells, ctrls, obj, methods, trajs, f"{obj} objective, training loss")
    if p90:
        cell_table(p90, ctrls, "robust", methods, trajs, "robust objective, held-out p90 RMSE")
    with open(out / "tuner_comparison.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    np.savez(
        out / "tuner_comparison_cells.npz",
        **{"|".join(k): v for k, v in cells.items()},
        **{"p90|" + "|".join(k): v for k, v in p90.items()},
    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        len(objectives), len(ctrls), figsize=(4 * len(ctrls), 3 * len(objectives)), squeeze=False
    )
    grid_t = np.linspace(0, args.budget, 50)
    for i, obj in enumerate(objectives):
        for k, c in enumerate(ctrls):
            ax = axes[i, k]
            for m in methods:
                ys = []
                for s in range(args.seeds):
                    pts = curves[(c, obj, m, s)]
                    if not pts:
                        continue
                    t, y = np.array(pts).T
                    ys.append([y[t <= g].min() if np.any(t <= g) else np.nan for g in grid_t])
                if ys:
                    ys = np.array(ys)
                    ax.plot(grid_t, np.nanmedian(ys, axis=0), label=m)
                    ax.fill_between(grid_t, np.nanmin(ys, 0), np.nanmax(ys, 0), alpha=0.15)
            ax.set_title(f"{c}, {obj}")
            ax.set_xlabel("wall time, s")
            ax.set_ylabel("best loss (1 = thesis)")
            ax.set_yscale("log")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "tuner_comparison.png", dpi=120)
    print(f"wrote {out}/tuner_comparison.png, .csv and _cells.npz")


if __name__ == "__main__":
    main()
