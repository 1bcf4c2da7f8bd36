"""Best loss against wall time: the default tuner, CMA-ES and random search at equal time.

Issue 16's done-when measurement. For each controller and objective (nominal plant, and the
robust ensemble of :mod:`tuning.robust`), every method gets the same wall-clock budget
(``--budget`` seconds per call), per-trajectory mode, the same box and the same normalised loss:

* ``default``: ``tuning.autotune(c, trajectories, time_budget=B)`` with the controller's preset
  (its counts are caps; the budget may end it first);
* ``cmaes``: a batched pycma CMA-ES from the thesis' gains (no random starts, no gradient),
  generations unbounded, stopped by the budget;
* ``random``: log-uniform points in the box in batches of 8 per trajectory, one vmapped exact
  call per batch (:meth:`tuning.objective.Problem.exact_loss`), until the budget.

No persistent compilation cache: each method is first called once with the same arguments
(warm-up, seed 10000), so that the timed calls run on programs compiled in this process (the
tuner compiles once per process, :mod:`tuning.objective`). The score is the exact loss of the
best gains found (mean over trajectories of RMSE/RMSE_thesis + penalty; 1 = the thesis' gains;
with ``--chatter-weight 0``, the default, the RMSE ratio itself). The script prints the actual
wall seconds of every budgeted call (``TuneResult.wall_s``), a table of the median and min-max
over seeds, and per cell the ratio of each method's median to CMA-ES's with per-controller
geometric means (the issue's target: <= 1.0 for each controller). Caveat: random search's loss
is at the tuning's integrator substeps (1), the tuners' final losses at their report substeps
(2); they differ by a few per cent at most.

Writes ``tuner_comparison.png`` (median best loss against time) and ``tuner_comparison.csv``
into ``--out``.

Run from the repository root: ``PYTHONPATH=. python experiments/tuner_comparison.py
[--budget 20] [--seeds 5] [--controllers pid,smc,npid] [--duration 20] [--no-robust]``.
The issue's measurement: ``--budget 20 --seeds 3 --no-robust``. A short check: ``--budget 3
--seeds 1 --duration 1 --trajectories yd1,yd3 --no-robust --controllers pid``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import pneujax  # noqa: E402

pneujax.enable_compiled_cpu_loops()  # as the CLI does: each simulation loop one CPU kernel

from tuning import autotune, make_space, preset  # noqa: E402
from tuning.objective import Problem, make_layout, normalised_loss  # noqa: E402
from tuning.robust import (  # noqa: E402
    HELDOUT_SEED_OFFSET,
    draw_ensemble,
    heldout_table,
    nominal_plant,
)

HELDOUT_SIZE = 32
"""Plants in the held-out ensemble of the robust comparison (fresh draws)."""

METHODS = ("default", "cmaes", "random")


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
    """Exact loss of the returned gains on each trajectory (the report's numbers, 2 substeps),
    :func:`tuning.objective.normalised_loss`; with ``w = 0`` it is the RMSE ratio itself."""
    return np.array(
        [
            float(
                normalised_loss(
                    res.rmse_per_trajectory[t],
                    res.chatter_per_trajectory[t],
                    res.rmse_thesis[t],
                    res.chatter_thesis[t],
                    cfg.chatter_weight,
                )
            )  # fmt: skip
            for t in res.trajectories
        ]
    )


def random_search(controller, trajectories, cfg, budget, seed):
    """Random log-uniform search in the box for ``budget`` seconds: ``(curve, cell losses,
    seconds)``. The problem is the tuner's (:meth:`Problem.from_config`), over the whole run."""
    t0 = time.perf_counter()
    ensemble = None
    if cfg.ensemble:
        ensemble = draw_ensemble(cfg.ensemble, cfg.ensemble_seed, cfg.uncertainty, nominal_plant())
    space = make_space(controller, trajectories, cfg.band)
    layout = make_layout(len(trajectories), 8, 0)
    whole = dataclasses.replace(cfg, tune_duration=None)
    params = nominal_plant() if ensemble is not None else None
    p = Problem.from_config(space, trajectories, layout, whole, params, ensemble)
    rng = np.random.default_rng(seed)
    best = np.full(len(trajectories), 1.0 + cfg.chatter_weight)  # the thesis' gains: the start
    curve = []
    while not curve or time.perf_counter() - t0 < budget:  # one batch at least
        theta = rng.uniform(space.log_lo, space.log_hi, (p.layout.n_members, len(space.fields)))
        loss = np.asarray(p.exact_loss(theta))
        loss = np.where(np.isfinite(loss), loss, np.inf)
        for j in range(len(trajectories)):
            best[j] = min(best[j], loss[p.layout.per_trajectory_members(j)].min())
        curve.append((time.perf_counter() - t0, float(np.mean(best))))
    return curve, best.copy(), time.perf_counter() - t0


def run_one(method, controller, trajectories, budget, seed, robust, duration, chatter=None):
    """One timed run: ``(curve, cell losses (T,), per-trajectory gains or None, seconds)``."""
    cfg = preset(controller, robust=robust)
    cfg = dataclasses.replace(cfg, seed=seed, duration=duration)
    if chatter is not None:
        cfg = dataclasses.replace(cfg, chatter_weight=chatter)
    if method == "random":
        curve, cells, seconds = random_search(controller, trajectories, cfg, budget, seed)
        return curve, cells, None, seconds
    if method == "cmaes":  # plain CMA-ES from the thesis' gains until the budget
        # open-ended under the budget (tuning.autotune: up to its log's capacity; a count of
        # 10**6 here once sized that log so large that copying it stopped every generation)
        cfg = dataclasses.replace(cfg, method="cmaes", explore_samples=0)
    res = autotune(controller, trajectories, mode="per_trajectory", config=cfg, time_budget=budget)
    return _curve_from_history(res), _cell_losses(res, cfg), res.per_trajectory, res.wall_s


def warm_up(method, controller, trajectories, robust, duration, chatter=None) -> None:
    """One call of ``method`` with the timed calls' problem and no clock, at the smallest
    counts (1 random batch, 1 generation, 1 step, a reseed at step 0): every program the timed
    calls run is compiled (the programs depend on the problem's shape, not on the counts),
    which a budgeted warm-up that stops before its gradient phase would not guarantee."""
    if method == "random":
        cfg = preset(controller, robust=robust)
        random_search(controller, trajectories, dataclasses.replace(cfg, duration=duration), 0, 0)
        return
    cfg = dataclasses.replace(preset(controller, robust=robust), duration=duration)
    if chatter is not None:
        cfg = dataclasses.replace(cfg, chatter_weight=chatter)
    if method == "cmaes":
        cfg = dataclasses.replace(cfg, method="cmaes", explore_samples=0)
    small = dict(cma_generations=1, steps=1, explore_samples=min(cfg.explore_samples, 1))
    autotune(controller, trajectories, mode="per_trajectory", config=cfg, **small)
    # ... and the budgeted path's own: the report's timing probe.
    autotune(controller, trajectories, mode="per_trajectory", config=cfg, time_budget=1e-3)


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
            for m in methods:  # warm-up: compiles every program of the timed calls
                warm_up(m, c, trajs, robust, args.duration, chatter)
            for m in methods:
                per_seed, per_seed_p90, secs = [], [], []
                for s in range(args.seeds):
                    curve, cell, gains, seconds = run_one(
                        m, c, trajs, args.budget, s, robust, args.duration, chatter
                    )
                    per_seed.append(cell)
                    secs.append(seconds)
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
                        "seconds_min": float(np.min(secs)),
                        "seconds_max": float(np.max(secs)),
                        **{f"{t}_median": float(v) for t, v in zip(trajs, np.median(per_seed, 0))},
                    }
                )
                print(
                    f"{c:<5} {obj:<8} {m:<9} final loss median {rows[-1]['median']:.4f} "
                    f"[{rows[-1]['min']:.4f}, {rows[-1]['max']:.4f}] over {args.seeds} seeds; "
                    f"budgeted calls took {', '.join(f'{x:.2f}' for x in secs)} s "
                    f"(budget {args.budget:g} s)",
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
