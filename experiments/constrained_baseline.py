"""A plain constrained CMA-ES baseline for the robust default (issue 16), and its comparison
with a default run's picks on the held-out plants.

The baseline, per (controller, trajectory) cell, written without the tuner's machinery:

* pycma in log-gain space, from the thesis' gains, box ``--band`` (10×) around them;
* objective: CVaR_0.75 of the RMSE over ``--ensemble`` (16) plants drawn around
  ``PlantParams.test_bed()`` (:func:`tuning.robust.draw_ensemble`, seed ``--seed``), divided by
  the thesis' gains' CVaR, plus the exact penalty ``μ·(relu(RMSE_nom/cap − 1) + relu(Δu_nom/cap
  − 1))`` holding the nominal plant's RMSE (m) and chatter (Δu RMS, V) at or below the thesis'
  gains' (the chatter cap floored at :data:`tuning.front.CHATTER_FLOOR`, the pick's rule; the
  caps at ``1 − --margin`` of the thesis' numbers);
* ``--seconds`` of wall time per cell, compilation excluded (machine-dependent: it is the
  issue's equal-time comparison), or ``--generations`` for a count that gives the same gains on
  every machine;
* the tuning runs ``--tune-duration`` s at ``--substeps`` (the preset's 10 s, 1 substep); the
  best point by that objective is kept, the thesis' gains when nothing beat them.

Then the baseline's gains, the thesis' and (with ``--run DIR``) the picks of a ``pneujax
autotune`` run (``DIR/gains.json``) are judged on the nominal plant and on the same ``--heldout``
(32) held-out plants the CLI's ``robust_heldout.md`` uses (seed ``HELDOUT_SEED_OFFSET``, the
default uncertainty set, around the test bed), over the whole run at 2 substeps. Printed and
written to ``--out`` (``constrained_baseline.md``/``.csv``): per cell, p90 and nominal RMSE of
each as × the thesis', and the count of cells where the pick's p90 ≤ the baseline's.

    python experiments/constrained_baseline.py --seconds 45 --run results/autotune

The baseline's gains are written to ``baseline_gains.json``; ``--baseline DIR`` judges them
again (against another ``--run``) without tuning again.

A smoke run: ``--controllers pid --trajectories yd1 --seconds 3``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import pneujax  # noqa: E402

pneujax.enable_compiled_cpu_loops()  # as the CLI does: each simulation loop one CPU kernel

from pneujax import reference_arrays  # noqa: E402
from pneujax.controllers import reference_gains  # noqa: E402
from tuning.front import CHATTER_FLOOR, evaluate_candidates  # noqa: E402
from tuning.robust import HELDOUT_SEED_OFFSET, draw_ensemble, nominal_plant  # noqa: E402
from tuning.space import make_space  # noqa: E402

SINES = ("yd1", "yd2", "yd3", "yd4")


def _broadcast_plants(ensemble, nominal):
    """Nominal plant first, then the ensemble's, every leaf batched ``(1 + n,)`` (this script's
    own grid, apart from the library's evaluator: the baseline shares none of its code)."""
    n = ensemble.n

    def join(nom, ens, ax):
        ens = jnp.broadcast_to(jnp.asarray(ens), (n,)) if ax is None else jnp.asarray(ens)
        return jnp.concatenate([jnp.asarray(nom)[None], ens])

    return jax.tree_util.tree_map(join, nominal, ensemble.params, ensemble.axes,
                                  is_leaf=lambda x: x is None)  # fmt: skip


@partial(jax.jit, static_argnames=("controller", "substeps"))
def _metrics_grid(controller, gains, ref, y0, plants, substeps):
    """RMSE and Δu RMS of every candidate (leading axis of ``gains``) on every plant (leading
    axis of every ``plants`` leaf): ``(C, E)`` each."""

    def one(g, p):
        m = pneujax.tracking_metrics(controller, g, ref, y0, p, substeps=substeps)
        return m.rmse, m.du_rms

    over_plants = jax.vmap(one, in_axes=(None, 0))
    return jax.vmap(over_plants, in_axes=(0, None))(gains, plants)


def cvar(r: np.ndarray, alpha: float = 0.75) -> np.ndarray:
    """CVaR_α over the last axis: the mean of the worst ``⌈(1 − α) n⌉`` (NaN counts as inf)."""
    r = np.where(np.isfinite(r), r, np.inf)
    k = int(np.ceil((1 - alpha) * r.shape[-1]))
    return np.sort(r, axis=-1)[..., -k:].mean(axis=-1)


def tune_cell(controller, trajectory, args, ensemble, nominal):
    """The baseline's gains of one cell and a summary dict."""
    import cma

    thesis = reference_gains(controller, trajectory)
    space = make_space(controller, (trajectory,), args.band)
    ref, y0 = reference_arrays(trajectory, duration=args.tune_duration)
    plants = _broadcast_plants(ensemble, nominal)

    def metrics(thetas):
        gains = [space.gains_with(thesis, t) for t in thetas]
        stacked = jax.tree_util.tree_map(lambda *xs: np.asarray(xs), *gains)
        r, du = _metrics_grid(controller, stacked, ref, y0, plants, args.substeps)
        return np.asarray(r), np.asarray(du)

    theta0 = space.theta_of(thesis)
    r0, du0 = metrics([theta0])
    risk0, nom_cap = cvar(r0[0, 1:]), (1 - args.margin) * r0[0, 0]
    du_cap = (1 - args.margin) * max(du0[0, 0], CHATTER_FLOOR)

    def loss(thetas):
        r, du = metrics(thetas)
        over = np.maximum(r[:, 0] / nom_cap - 1, 0) + np.maximum(du[:, 0] / du_cap - 1, 0)
        out = cvar(r[:, 1:]) / risk0 + args.mu * over
        return np.where(np.isfinite(out), out, np.inf)

    best_theta, best_loss = theta0, float(loss([theta0])[0])
    loss_thesis = best_loss
    es = cma.CMAEvolutionStrategy(
        theta0,
        args.sigma,
        {
            "bounds": [list(space.log_lo), list(space.log_hi)],
            "seed": args.seed + 1,
            "verbose": -9,
            **({"popsize": args.popsize} if args.popsize else {}),
        },
    )
    loss(np.tile(theta0, (es.popsize, 1)))  # compile the population's program off the clock
    t0, gen = time.perf_counter(), 0
    while True:
        count = None if args.generations is None else args.generations[controller]
        if count is not None and gen >= count:
            break
        if count is None and time.perf_counter() - t0 >= args.seconds:
            break
        xs = es.ask()
        f = loss(xs)
        es.tell(xs, [float(v) if np.isfinite(v) else 1e30 for v in f])
        i = int(np.argmin(f))
        if f[i] < best_loss:
            best_theta, best_loss = np.asarray(xs[i]), float(f[i])
        gen += 1
    seconds = time.perf_counter() - t0
    gains = space.gains_with(thesis, best_theta)
    info = {"generations": gen, "seconds": seconds, "loss": best_loss, "loss_thesis": loss_thesis}
    return gains, info


def parse_generations(text: str, controllers, ap) -> dict:
    """``{controller: count}`` of ``--generations`` (``N`` for all, or ``pid=N,smc=M,...``)."""
    try:
        if "=" not in text:
            out = dict.fromkeys(controllers, int(text))
        else:
            out = {k.strip(): int(v) for k, v in (x.split("=") for x in text.split(","))}
    except ValueError:
        ap.error(f"--generations {text!r}: give N or pid=N,smc=M,npid=K")
    missing = [c for c in controllers if c not in out]
    if missing or any(n < 1 for n in out.values()):
        ap.error(f"--generations {text!r}: a count >= 1 for each of {controllers}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--controllers", default="pid,smc,npid")
    ap.add_argument("--trajectories", default=",".join(SINES))
    ap.add_argument("--seconds", type=float, default=45.0, help="wall time per cell, s")
    ap.add_argument(
        "--generations",
        type=str,
        default=None,
        help="CMA-ES generations per cell instead of --seconds (reproducible): N, or per "
        "controller pid=N,smc=M,npid=K (e.g. the counts --seconds gave on an idle machine)",
    )
    ap.add_argument("--ensemble", type=int, default=16, help="tuning plants (default 16)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the tuning draws and pycma")
    ap.add_argument("--band", type=float, default=10.0, help="box factor (default 10)")
    ap.add_argument("--mu", type=float, default=10.0, help="penalty weight (default 10)")
    ap.add_argument(
        "--margin",
        type=float,
        default=0.05,
        help="caps at (1 - margin) of the thesis' (default 0.05, as the tuner)",
    )
    ap.add_argument("--sigma", type=float, default=0.5, help="CMA-ES step, log-gain (0.5)")
    ap.add_argument("--popsize", type=int, default=None, help="default: pycma's")
    ap.add_argument("--tune-duration", type=float, default=10.0)
    ap.add_argument("--substeps", type=int, default=1)
    ap.add_argument("--heldout", type=int, default=32, help="held-out plants (default 32)")
    ap.add_argument("--run", default=None, help="a pneujax autotune output folder to compare")
    ap.add_argument(
        "--baseline",
        default=None,
        help="a folder of an earlier run of this script: reuse its baseline_gains.json (and its "
        "generations and seconds) instead of tuning again",
    )
    ap.add_argument("--out", default="results/constrained_baseline")
    args = ap.parse_args(argv)
    if not (args.seconds > 0 and args.ensemble > 0 and 0 <= args.margin < 1 and args.mu >= 0):
        ap.error("--seconds and --ensemble must be > 0, --mu >= 0, --margin in [0, 1)")
    if args.generations is not None:
        args.generations = parse_generations(args.generations, args.controllers.split(","), ap)
    run_gains = None
    if args.run is not None:
        run_gains = Path(args.run) / "gains.json"
        if not run_gains.is_file():
            ap.error(f"--run {args.run!r}: no gains.json there")

    from pneujax.gains_io import gains_document, load_gains

    earlier = None
    if args.baseline is not None:
        earlier_dir = Path(args.baseline)
        if not (earlier_dir / "baseline_gains.json").is_file():
            ap.error(f"--baseline {args.baseline!r}: no baseline_gains.json there")
        with open(earlier_dir / "constrained_baseline.csv", encoding="utf-8") as f:
            earlier = {(r["controller"], r["trajectory"]): r for r in csv.DictReader(f)}

    controllers = args.controllers.split(",")
    trajectories = args.trajectories.split(",")
    nominal = nominal_plant()
    tuning = draw_ensemble(args.ensemble, args.seed, None, nominal, shard=False)
    held = draw_ensemble(args.heldout, HELDOUT_SEED_OFFSET, None, nominal, shard=False)
    rows, found = [], {}
    for c in controllers:
        for t in trajectories:
            if earlier is None:
                gains, info = tune_cell(c, t, args, tuning, nominal)
            else:
                if (c, t) not in earlier:
                    ap.error(f"--baseline {args.baseline!r} has no {c} {t} cell")
                gains = load_gains(Path(args.baseline) / "baseline_gains.json", c, t)
                info = {k: float(earlier[(c, t)][k]) for k in ("generations", "seconds")}
                info["generations"] = int(info["generations"])
            found.setdefault(c, {"per_trajectory": {}})["per_trajectory"][t] = gains
            sets = [("thesis", None, reference_gains(c, t)), ("baseline", None, gains)]
            if run_gains is not None:
                sets.append(("pick", None, load_gains(run_gains, c, t)))
            cands = {x.label: x for x in evaluate_candidates(c, sets, t, held, nominal)}
            th = cands["thesis"]
            row = {
                "controller": c,
                "trajectory": t,
                "generations": info["generations"],
                "seconds": round(info["seconds"], 1),
                "thesis_nominal_mm": th.nominal * 1e3,
                "thesis_p90_mm": th.val_p90 * 1e3,
            }
            for name in ("baseline", "pick"):
                if name in cands:
                    x = cands[name]
                    row[f"{name}_p90_x"] = x.val_p90 / th.val_p90
                    row[f"{name}_nominal_x"] = x.nominal / th.nominal
                    row[f"{name}_chatter_mV"] = x.chatter * 1e3
            if "pick" in cands:
                row["pick_p90_le_baseline"] = int(row["pick_p90_x"] <= row["baseline_p90_x"])
            rows.append(row)
            print(
                f"{c} {t}: {info['generations']} generations in {info['seconds']:.1f} s, "
                f"baseline p90 {row['baseline_p90_x']:.3f}x nominal "
                f"{row['baseline_nominal_x']:.3f}x",
                flush=True,
            )
    md = table_md(rows, args)
    print(md)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "constrained_baseline.md").write_text(md)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()}
                for r in rows)  # fmt: skip
    (out / "constrained_baseline.csv").write_text(buf.getvalue())
    (out / "baseline_gains.json").write_text(json.dumps(gains_document(found), indent=1) + "\n")
    return 0


def table_md(rows, args) -> str:
    has_pick = "pick_p90_x" in rows[0]
    budget = (
        "generations " + ",".join(f"{c}={n}" for c, n in args.generations.items())
        if args.generations is not None
        else f"{args.seconds:g} s"
    )  # fmt: skip
    if args.baseline is not None:  # judged again: its own budget, not this call's options
        budget = f"the generations of the table ({args.baseline})"
    lines = [
        f"Constrained CMA-ES baseline (pycma, log gains, box {args.band:g}x, CVaR_0.75 over "
        f"{args.ensemble} plants around the test bed, nominal RMSE and chatter held at "
        f"{1 - args.margin:g}x the thesis' by a penalty μ = {args.mu:g}, {budget} per cell, "
        f"{args.tune_duration:g} s runs at {args.substeps} substep(s))"
        + (f" against the picks of {args.run}" if has_pick else "")
        + f". Judged on the nominal test bed and {args.heldout} held-out plants (the CLI's "
        "robust_heldout.md draws), whole runs at 2 substeps; × the thesis' gains'.",
        "",
        "| controller | trajectory | generations | baseline p90 | baseline nominal | "
        + ("pick p90 | pick nominal | pick p90 ≤ baseline |" if has_pick else ""),
        "|---|---|---:|---:|---:|" + ("---:|---:|---|" if has_pick else ""),
    ]
    for r in rows:
        line = (
            f"| {r['controller']} | {r['trajectory']} | {r['generations']} | "
            f"{r['baseline_p90_x']:.3f} | {r['baseline_nominal_x']:.3f} |"
        )
        if has_pick:
            line += (
                f" {r['pick_p90_x']:.3f} | {r['pick_nominal_x']:.3f} | "
                f"{'yes' if r['pick_p90_le_baseline'] else 'no'} |"
            )
        lines.append(line)
    if has_pick:
        n = sum(r["pick_p90_le_baseline"] for r in rows)
        lines += ["", f"Cells where the pick's held-out p90 ≤ the baseline's: {n} of {len(rows)}."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
