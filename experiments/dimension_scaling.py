"""Where gradients win: best loss against the number of tuned parameters, at equal warm time.

Issue 18's scaling measurement. One trajectory (y_d1 by default), the nominal plant
(``PlantParams()``), 1 integrator substep, a ``--duration`` s run (10 s: one period of y_d1),
the tuner's normalised loss (RMSE / RMSE of the start; 1 = the start). Dimensions ``n`` come from
the controller extensions of :mod:`pneujax.controllers.extend`:

* **PID** (all its gains tuned, log scale): ``n = 3`` the plain PID (Table 5.1's y_d1 gains as
  the start); ``n ≥ 8`` ``pid+spline<n − 3>``: the PID's 3 gains and a learned feedforward
  ``u_ff(t)``, a cubic B-spline of ``n − 3`` coefficients over the run (linear scale, ±5 V);
* **NPID** (the base's 10 gains fixed at Table 5.3's y_d1 gains, as in the issue's harness):
  ``n = 3`` ``npid+pva`` (velocity, acceleration and jerk feedforward of y_d); ``n ≥ 8``
  ``npid+pva+coulomb+spline<n − 4>`` (those 3, a Coulomb term, and the spline).

Methods, each for ``--budget`` s of warm wall time (compilation excluded: every method is first
run once on the same shapes, seed 10000) and, with ``--long``, for ``--long`` s:

* ``gradient``: the project's gradient step (:func:`tuning.phases.update_fn`: Adam in θ
  units at ``--lr`` 0.2, the per-member NaN rollback, projection onto the box), from the start
  jittered by ``U(−0.05, 0.05)`` per θ entry (seed-dependent); exact loss (``--smoothing 0``)
  or an annealed smoothing of sign/saturation over the first half of the budget, with an exact
  evaluation of each iterate then;
* ``cma_full``: pycma CMA-ES, full covariance, from the start with σ0 0.5 (θ units), population
  ``4 + ⌊3 ln n⌋``, each generation one vmapped exact evaluation, bounds = the box;
* ``cma_sep``: the same with ``CMA_diagonal: True`` (separable CMA-ES);
* ``hybrid``: ``tuning.autotune`` with the base's preset on this problem (nominal plant, one
  start, the preset's counts times ``--hybrid-scale`` (10) so that its smoothing anneals over
  its own steps, ``time_budget`` = the budget as a cap; it may end earlier): what the default
  tuner chooses at this ``n`` (:func:`tuning.autotune.search_plan`: full CMA-ES then gradient
  up to n = 32, separable CMA-ES then gradient below 64, the gradient phase alone from 64).

Reported per base and ``n`` (median over seeds, min–max in brackets): the best loss at the
budget (and at ``--long``), the ratio gradient / full CMA-ES and gradient / separable CMA-ES of
the medians, and the time the gradient method needed to reach each CMA-ES's median loss at the
budget (per seed, median; ``—`` if it never did). Writes ``dimension_scaling.md``, ``.csv`` and
``.png`` (best loss against n, one panel per base) into ``--out``.

**The limit-cycle pitfall.** The thesis' PID limit-cycles on this plant (its y_d1 RMSE is a
cycle's, not a tracking error's), and a gradient through a limit cycle describes the cycle's
phase, not the tracking: the issue's harness saw Adam at 4.29–4.45 against CMA-ES's 4.12–4.41
on the PID with a 64-knot feedforward. Here that shows as the PID rows; what this script offers
against it: ``--smoothing`` (the surrogate the project's gradient phase anneals: a smooth
sign/saturation damps the cycle's kinks), the NPID rows (a better-damped base loop, base fixed,
where the feedforward is the only thing tuned), and the hybrid (a population first, below
n = 64). Which of these fixes it is the lead's full run to say; a tiny run says nothing.

Run from the repository root: ``PYTHONPATH=. python experiments/dimension_scaling.py`` (the
issue's run: ``--budget 20 --long 60 --seeds 5``, all dims, both bases; about 2 × 7 × 4 × 5 ×
80 s ≈ 6 h on one machine). A short check: ``--dims 3,8 --seeds 1 --budget 3 --long 0
--duration 1``.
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

import jax.numpy as jnp  # noqa: E402

from tuning import autotune, make_space, preset  # noqa: E402
from tuning.cmaes import BAD, popsize_for  # noqa: E402
from tuning.objective import Problem, make_layout  # noqa: E402
from tuning.phases import init_carry, make_optimizer, update_fn  # noqa: E402

DIMS = (3, 8, 16, 32, 64, 128, 256)
BASES = ("npid", "pid")
METHODS = ("gradient", "cma_full", "cma_sep", "hybrid")
WARMUP_SEED = 10000


def controller_for(base: str, n: int) -> tuple[str, tuple | None]:
    """``(controller name, tuned fields or None for all)`` giving ``n`` parameters."""
    if n < 3 or (3 < n < 8):
        raise ValueError(f"n must be 3 or >= 8, got {n}")
    if base == "pid":
        return ("pid", None) if n == 3 else (f"pid+spline{n - 3}", None)
    if base == "npid":
        if n == 3:
            return "npid+pva", ("ff.k_v", "ff.k_a", "ff.k_j")
        name = f"npid+pva+coulomb+spline{n - 4}"
        return name, ("ff.k_v", "ff.k_a", "ff.k_j", "ff.fc_ff", "ff.spline")
    raise ValueError(f"unknown base {base!r}; valid: {list(BASES)}")


def make_problem(name, fields, traj, duration, popsize=1):
    space = make_space(name, (traj,), band=100.0, fields=fields)
    assert space.size >= 3
    layout = make_layout(1, popsize, 0)
    return Problem(space, (traj,), layout, duration=duration, substeps=1)


def run_gradient(p: Problem, budget, seed, lr, smoothing):
    """``[(seconds, best exact loss)]`` of Adam steps for ``budget`` s."""
    tx = make_optimizer(lr)
    update = update_fn(p.spec, float(lr))
    box = (p.space.log_lo, p.space.log_hi)
    rng = np.random.default_rng(seed)
    theta0 = np.clip(p.thesis_theta() + rng.uniform(-0.05, 0.05, p.space.size), *box)
    carry = init_carry(tx, theta0)
    best, curve = np.inf, []
    t0 = time.perf_counter()
    while (t := time.perf_counter() - t0) < budget:
        eps = smoothing * 0.01 ** min(t / (0.5 * budget), 1.0) if t < 0.5 * budget else 0.0
        if eps > 0:
            loss = float(np.asarray(p.exact_loss(carry.theta))[0])
            best = min(best, loss) if np.isfinite(loss) else best
        carry, info = update(carry, jnp.asarray(eps), p.data, box)
        if eps == 0:
            loss = float(np.asarray(info["loss"])[0])
            best = min(best, loss) if np.isfinite(loss) else best
        curve.append((time.perf_counter() - t0, best))
    return curve


def run_cma(p: Problem, budget, seed, diagonal):
    """``[(seconds, best exact loss)]`` of pycma generations for ``budget`` s."""
    import cma

    lo, hi = p.space.log_lo, p.space.log_hi
    opts = {"bounds": [list(lo), list(hi)], "popsize": p.layout.n_members, "verbose": -9}
    opts["seed"] = seed + 1
    if diagonal:
        opts["CMA_diagonal"] = True
    es = cma.CMAEvolutionStrategy(np.clip(p.thesis_theta()[0], lo, hi), 0.5, opts)
    best, curve = np.inf, []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < budget:
        x = np.asarray(es.ask())
        loss = np.asarray(p.exact_loss(x))
        told = np.where(np.isfinite(loss), loss, BAD)
        es.tell(list(x), list(told))
        best = min(best, float(told.min()))
        curve.append((time.perf_counter() - t0, best))
    return curve


def run_hybrid(name, fields, traj, duration, budget, seed, scale, warmup=False):
    """The default tuner on this problem: the preset's counts times ``scale`` (its smoothing
    anneals over its steps), capped by ``time_budget``. ``warmup``: 2 generations and 2 steps,
    no budget (every program of the run compiled, whatever the budget would have allowed)."""
    base = preset(name, robust=False)
    steps, gens = (2, 2) if warmup else (base.steps * scale, base.cma_generations * scale)
    # chatter_weight 0: the other methods minimise the RMSE alone (the NPID preset's chatter
    # term would make the hybrid minimise another loss).
    cfg = dataclasses.replace(
        base, seed=seed, duration=duration, tune_duration=None, report_substeps=1, n_starts=1,
        steps=steps, cma_generations=gens, time_budget=None if warmup else budget,
        chatter_weight=0.0,
    )  # fmt: skip
    res = autotune(name, (traj,), mode="per_trajectory", config=cfg, fields=fields)
    # The final choice at the report's accuracy; a budgeted run ends within about its budget
    # (its clock starts at the call, problem set-up included), so the result counts as at it.
    final = res.rmse_per_trajectory[traj] / res.rmse_thesis[traj]
    print(f"  hybrid: {len(res.history)} records, {res.wall_s:.1f} s, status {res.status.name}")
    return [(min(res.wall_s, budget), final)]


def at(curve, t):
    """Best loss of a curve at time ``t`` (inf before its first point)."""
    vals = [b for s, b in curve if s <= t]
    return vals[-1] if vals else np.inf


def time_to(curve, target):
    for s, b in curve:
        if b <= target:
            return s
    return np.nan


def run_cell(base, n, args, seeds):
    name, fields = controller_for(base, n)
    horizon = max(args.budget, args.long)
    grad_p = make_problem(name, fields, args.trajectory, args.duration)
    pop_p = make_problem(name, fields, args.trajectory, args.duration, popsize_for(n))
    assert grad_p.space.size == n, (name, grad_p.space.size)
    runners = {
        "gradient": lambda b, s: run_gradient(grad_p, b, s, args.lr, args.smoothing),
        "cma_full": lambda b, s: run_cma(pop_p, b, s, False),
        "cma_sep": lambda b, s: run_cma(pop_p, b, s, True),
        "hybrid": lambda b, s, w=False: run_hybrid(
            name, fields, args.trajectory, args.duration, b, s, args.hybrid_scale, w
        ),
    }
    out = {}
    for m in args.methods:
        if m == "hybrid":  # compile every program of the run (warm-up)
            runners[m](args.budget, WARMUP_SEED, True)
        else:
            runners[m](min(2.0, args.budget), WARMUP_SEED)
        curves = []
        for s in seeds:
            if m == "hybrid":  # a budget changes the hybrid's plan: one run per budget
                c = {args.budget: runners[m](args.budget, s)}
                if args.long:
                    c[args.long] = runners[m](args.long, s)
            else:
                full = runners[m](horizon, s)
                c = {args.budget: full}
                if args.long:
                    c[args.long] = full
            curves.append(c)
            print(f"{base} n={n} {name} {m} seed {s}: {at(c[args.budget], args.budget):.4f}")
        out[m] = curves
    return name, out


def summarise(base, n, name, cells, args):
    b, long_ = args.budget, args.long
    row = {"base": base, "n": n, "controller": name}
    finals = {}
    for m, curves in cells.items():
        f = np.array([at(c[b], b) for c in curves])
        finals[m] = f
        row[f"{m}_{b:g}s"] = float(np.median(f))
        row[f"{m}_{b:g}s_min"], row[f"{m}_{b:g}s_max"] = float(f.min()), float(f.max())
        if long_:
            row[f"{m}_{long_:g}s"] = float(np.median([at(c[long_], long_) for c in curves]))
    if "gradient" in finals:
        for m in ("cma_full", "cma_sep"):
            if m in finals:
                row[f"ratio_gradient_{m}"] = float(
                    np.median(finals["gradient"]) / np.median(finals[m])
                )
                target = float(np.median(finals[m]))
                times = [time_to(c[b], target) for c in cells["gradient"]]
                row[f"t_gradient_to_{m}"] = (
                    float(np.nanmedian(times)) if np.any(np.isfinite(times)) else np.nan
                )
    return row


def fmt(x, spec=".3f"):
    return "—" if x is None or not np.isfinite(x) else format(x, spec)


def write_outputs(rows, args, out: Path):
    out.mkdir(parents=True, exist_ok=True)
    b = args.budget
    with open(out / "dimension_scaling.csv", "w", newline="") as fh:
        keys = sorted(
            {k for r in rows for k in r}, key=lambda k: (k not in ("base", "n", "controller"), k)
        )
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    head = ["base", "n", "controller"]
    cols = [f"{m} {b:g} s" for m in args.methods]
    if args.long:
        cols += [f"{m} {args.long:g} s" for m in args.methods]
    cols += ["grad/full", "grad/sep", "t grad→full (s)", "t grad→sep (s)"]
    lines = [
        f"Best normalised loss (RMSE / start's RMSE, {args.trajectory}, {args.duration:g} s runs, "
        f"nominal plant, 1 substep), median over {len(args.seeds_list)} seed(s) "
        "[min–max], equal warm wall time. Machine: see the run's log; timings under load are "
        "not comparable between runs.",
        "",
        "| " + " | ".join(head + cols) + " |",
        "|" + "---|" * 3 + "---:|" * len(cols),
    ]
    for r in rows:
        cells = [r["base"], str(r["n"]), f"`{r['controller']}`"]
        for m in args.methods:
            cells.append(
                f"{fmt(r.get(f'{m}_{b:g}s'))} [{fmt(r.get(f'{m}_{b:g}s_min'))}–"
                f"{fmt(r.get(f'{m}_{b:g}s_max'))}]"
            )
        if args.long:
            cells += [fmt(r.get(f"{m}_{args.long:g}s")) for m in args.methods]
        cells += [
            fmt(r.get("ratio_gradient_cma_full")),
            fmt(r.get("ratio_gradient_cma_sep")),
            fmt(r.get("t_gradient_to_cma_full"), ".2f"),
            fmt(r.get("t_gradient_to_cma_sep"), ".2f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    (out / "dimension_scaling.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bases = [x for x in BASES if any(r["base"] == x for r in rows)]
    fig, axes = plt.subplots(1, len(bases), figsize=(5.5 * len(bases), 4), squeeze=False)
    for ax, base in zip(axes[0], bases, strict=True):
        rs = [r for r in rows if r["base"] == base]
        ns = [r["n"] for r in rs]
        for m in args.methods:
            med = np.array([r[f"{m}_{b:g}s"] for r in rs])
            lo = med - np.array([r[f"{m}_{b:g}s_min"] for r in rs])
            hi = np.array([r[f"{m}_{b:g}s_max"] for r in rs]) - med
            ax.errorbar(ns, med, yerr=[lo, hi], marker="o", capsize=3, label=m)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("tuned parameters n")
        ax.set_ylabel(f"best loss after {b:g} s (1 = start)")
        ax.set_title(f"{base.upper()} base")
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "dimension_scaling.png", dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dims", default=",".join(map(str, DIMS)), help="comma-separated n")
    ap.add_argument("--bases", default=",".join(BASES), help="npid,pid")
    ap.add_argument("--methods", default=",".join(METHODS), help=",".join(METHODS))
    ap.add_argument("--seeds", type=int, default=5, help="seeds per cell (default 5)")
    ap.add_argument("--budget", type=float, default=20.0, help="warm seconds per run (20)")
    ap.add_argument("--long", type=float, default=60.0, help="second column, s (0: none)")
    ap.add_argument("--duration", type=float, default=10.0, help="run length, s (10)")
    ap.add_argument("--trajectory", default="yd1")
    ap.add_argument("--lr", type=float, default=0.2, help="Adam step in θ units (0.2)")
    ap.add_argument("--smoothing", type=float, default=0.0, help="gradient's initial smoothing")
    ap.add_argument(
        "--hybrid-scale", type=int, default=10, help="hybrid: preset counts times this (10)"
    )
    ap.add_argument("--out", default="results/dimension_scaling")
    args = ap.parse_args(argv)
    dims = [int(x) for x in args.dims.split(",")]
    bases = [x.strip() for x in args.bases.split(",")]
    args.methods = [x.strip() for x in args.methods.split(",")]
    bad = [m for m in args.methods if m not in METHODS]
    if bad or args.seeds < 1 or args.budget <= 0:
        raise SystemExit(f"bad --methods {bad} / --seeds / --budget")
    args.seeds_list = list(range(args.seeds))
    rows = []
    for base in bases:
        for n in dims:
            name, cells = run_cell(base, n, args, args.seeds_list)
            rows.append(summarise(base, n, name, cells, args))
    write_outputs(rows, args, Path(args.out))
    print((Path(args.out) / "dimension_scaling.md").read_text())


if __name__ == "__main__":
    main()
