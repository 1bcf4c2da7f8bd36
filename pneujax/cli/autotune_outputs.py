"""What ``pneujax autotune`` writes and prints, from a :class:`tuning.product.RobustResult`.

:func:`write_outputs` writes every file of the command's output folder (module docstring of
:mod:`pneujax.cli.autotune`) from the result alone, so a run of :func:`tuning.tune_robust`
from Python gives the command's files too::

    res = tuning.tune_robust(["pid"], ["yd1"])
    with OutputDir("results/mine") as out:
        write_outputs(out, res, "preset test-bed (PlantParams.test_bed())")
"""

from __future__ import annotations

import csv
import dataclasses
import io
import time

import numpy as np

from ..controllers import THESIS_RMSE_MM
from ..report import tune_rmse_header


def write_outputs(out, result, plant: str, plots: bool = True) -> str:
    """gains.json (the front's picks in a robust run), rmse.md/.csv, pareto.md/.csv/.png,
    robust_heldout.md/.csv, history_<c>.json and the plots of ``result`` into ``out`` (an
    :class:`~pneujax.cli.common.OutputDir`); ``plant`` names the nominal plant
    (:func:`pneujax.cli.inputs.plant_label`). Returns the RMSE table (markdown) the command
    prints."""
    from ..gains_io import gains_document

    results, robust = result.results, result.front is not None
    out.write_json("gains.json", gains_document(result.gains))
    if robust:
        from tuning.front import front_tables

        md, csv_text = front_tables(result.front, plant, result.n_validation)
        out.write_text("pareto.md", md)
        out.write_text("pareto.csv", csv_text)
        if plots:
            from .pareto import pareto_plot

            pareto_plot(result.front, out.file("pareto.png"), plant, result.n_validation)
    cfg0 = next(iter(result.configs.values()))
    head = tune_rmse_header(plant, cfg0.risk if cfg0.ensemble else None, cfg0.ensemble,
                            cfg0.cvar_alpha)  # fmt: skip
    if robust:
        head += (
            " In this robust run the tuned per-trajectory columns are the w = 1 (risk-only) "
            "search; gains.json holds the front's picks (pareto.md, robust_heldout.md)."
        )
    table_md, table_csv = rmse_tables(results, result.trajectories, head)
    out.write_text("rmse.md", table_md)
    out.write_text("rmse.csv", table_csv)
    if result.heldout is not None:
        held_md, held_csv = heldout_tables(result.heldout, result.n_heldout, plant)
        out.write_text("robust_heldout.md", held_md)
        out.write_text("robust_heldout.csv", held_csv)
    for c, r in results.items():
        out.write_json(f"history_{c}.json", history_document(c, r))
    if plots:
        from .plots import loss_curves, tracking_before_after, tuning_ensemble

        loss_curves(results, out.file("loss_curves.png"), plant)
        for c, r in results.items():  # "after": the gains written to gains.json
            shown = dataclasses.replace(r, per_trajectory=result.picks[c])
            tracking_before_after(
                shown, out.file(f"tracking_{c}.png"), result.params,
                tuning_ensemble(result.configs[c], result.params), plant,
                result.configs[c].duration,
            )  # fmt: skip
    return table_md


FIGURE_SECONDS = 2.0
"""Seconds a budgeted command expects to spend on the figures per controller (matplotlib,
and the tracking runs once their programs are built): measured about 1-2 s warm, under load."""

BUDGET_SLACK = 1.0
"""Seconds past ``--time-budget`` the writers of a budgeted command may end at (the command's
target is the budget + 5 s, the process's start and end included)."""


def figures_under_budget(args, plan, result, t_start: float, n_extra: int) -> tuple[bool, str]:
    """``(write the figures?, why not)`` of the command (``--no-plots``: never): with
    ``--time-budget``, only when the background builder walked the figures' runs (its last
    ``n_extra`` items, after :func:`tuning.product.prefetch_items`'s; their programs cost
    seconds to build) and :data:`FIGURE_SECONDS` per controller still fit before ``t_start``
    + the budget (``plan.time_budget``, what was left of ``--time-budget`` at ``t_start``) +
    :data:`BUDGET_SLACK`."""
    from tuning.product import prefetch_items

    if args.no_plots or plan.time_budget is None:
        return not args.no_plots, ""
    ahead, n_items = getattr(result, "background", None), len(prefetch_items(plan)) + n_extra
    if ahead is None or not (ahead.wait(n_items - 1, 0.0) and ahead.walked(n_items - 1)):
        return False, "figures not written: their programs were not built within --time-budget"
    left = t_start + plan.time_budget + BUDGET_SLACK - time.perf_counter()
    need = FIGURE_SECONDS * len(result.results)
    if left < need:
        return False, (f"figures not written: {max(left, 0):.1f} s of --time-budget left, "
                       f"they need about {need:.0f} s")  # fmt: skip
    return True, ""


def history_document(controller: str, r) -> dict:
    """``history_<controller>.json`` of a :class:`tuning.TuneResult`."""
    return {
        "controller": controller,
        "fields": list(r.fields),
        "steps_done": r.steps_done,
        "status": r.status.name,
        "nan_events": r.nan_events,
        "wall_s": r.wall_s,
        "at_box_edge": r.at_box_edge,
        "history": r.history,
    }


def print_summary(table_md: str, result, path, compiled: str = "", *notes: str) -> None:
    """The RMSE table, box edges, the program budget line (:func:`pneujax.programs.summary`),
    the time and folder, and how the run ended, on stdout."""
    from pneujax.status import RESULTS, message

    print(table_md)
    for c, r in result.results.items():
        edges = {k: v for k, v in r.at_box_edge.items() if v}
        if edges:
            print(f"{c}: gains at a box edge (widen --band to explore further): {edges}")
    ahead = getattr(result, "background", None)
    if ahead is not None and ahead.errors:  # its programs were built when needed instead
        print(f"background compilation: {len(ahead.errors)} item(s) stopped early, first: "
              f"{ahead.errors[0][1]}")  # fmt: skip
    if compiled:  # printed just before the 'tuned' line (the distributed test reads that last)
        print(compiled)
    names = ", ".join(result.results) or "nothing"
    print(f"tuned {names} in {result.tune_s:.1f} s; wrote {path}/")
    for note in (*getattr(result, "notes", ()), *filter(None, notes)):
        print(note)
    if result.status != RESULTS.successful:
        print(message(result.status))
    if result.status == RESULTS.interrupted:
        print("continue with --resume")


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    for row in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()


def heldout_tables(rows: list[dict], n_heldout: int, plant: str = "") -> tuple[str, str]:
    """Markdown and CSV of the held-out robustness report (:attr:`RobustResult.heldout` rows,
    :func:`tuning.product.heldout_rows`): RMSE (mm) on the nominal plant and mean, p90 and
    worst over ``n_heldout`` fresh plant draws."""
    lines = [
        f"Held-out robustness: RMSE (mm) on the nominal plant{f' ({plant})' if plant else ''} "
        f"and over {n_heldout} fresh plant draws around it (Latin hypercube over the "
        "uncertainty set, never used while tuning nor for the pick).",
        "",
        "| controller | trajectory | gains | nominal | mean | p90 | worst |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row['controller']} | {row['trajectory']} | {row['gains']} | "
            f"{row['nominal'] * 1e3:.3f} | {row['mean'] * 1e3:.3f} | {row['p90'] * 1e3:.3f} | "
            f"{row['worst'] * 1e3:.3f} |"
        )
    return "\n".join(lines) + "\n", _csv(rows)


def rmse_tables(results: dict, trajectories, header: str | None = None) -> tuple[str, str]:
    """Markdown and CSV tables of RMSE (mm) and chatter (RMS of Δu, mV) per controller and
    trajectory, for every gain set; ``header`` (:func:`pneujax.report.tune_rmse_header`) says
    what the columns are and on which plant."""
    rows = []
    for c, r in results.items():
        for t in trajectories:
            rows.append(
                {
                    "controller": c,
                    "trajectory": t,
                    "thesis_gains_sim_mm": r.rmse_thesis[t] * 1e3,
                    "tuned_per_trajectory_mm": r.rmse_per_trajectory.get(t, np.nan) * 1e3,
                    "tuned_shared_mm": r.rmse_shared.get(t, np.nan) * 1e3,
                    "thesis_experiment_mm": THESIS_RMSE_MM.get(c, {}).get(t, np.nan),
                    "chatter_thesis_mV": r.chatter_thesis.get(t, np.nan) * 1e3,
                    "chatter_per_trajectory_mV": r.chatter_per_trajectory.get(t, np.nan) * 1e3,
                    "chatter_shared_mV": r.chatter_shared.get(t, np.nan) * 1e3,
                }
            )
    lines = [
        header or tune_rmse_header("(unnamed)"),
        "",
        "| controller | trajectory | thesis gains (sim) | tuned per trajectory (sim) | ratio | "
        "tuned shared (sim) | thesis Table 5.4 (experiment) | chatter thesis | "
        "chatter per trajectory | chatter shared |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        ratio = row["tuned_per_trajectory_mm"] / row["thesis_gains_sim_mm"]
        lines.append(
            f"| {row['controller']} | {row['trajectory']} | {row['thesis_gains_sim_mm']:.3f} | "
            f"{row['tuned_per_trajectory_mm']:.3f} | {ratio:.2f} | {row['tuned_shared_mm']:.3f} | "
            f"{row['thesis_experiment_mm']:.3f} | {row['chatter_thesis_mV']:.1f} | "
            f"{row['chatter_per_trajectory_mV']:.1f} | {row['chatter_shared_mV']:.1f} |"
        )
    return "\n".join(lines) + "\n", _csv(rows)
