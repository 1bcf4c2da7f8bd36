"""Reports of simulations and gain grids: RMSE tables, CSV/npz files and heatmap maths.

Pure functions returning text or arrays (no plotting, no folders); ``pneujax simulate`` writes
what they return. All RMSE inputs are in m (the :class:`~pneujax.SimResult` /
:class:`~pneujax.GridResult` unit); tables and CSV files show mm.

* Single runs: :func:`rmse_table` (markdown, next to the thesis' experimental Table 5.4) and
  :func:`rmse_table_csv`.
* Grids: :func:`grid_arrays` (the ``rmse.npz`` content), :func:`grid_csv`, :func:`grid_summary`,
  :func:`mean_normalised`, and for heatmaps :func:`cell_edges` and :func:`heatmap_values`.
"""

from __future__ import annotations

import csv
import io
import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from ._timing import TS
from .controllers import THESIS_RMSE_MM, get_controller
from .status import RESULTS

_STATUS_TEXT = {0: "ok", 1: "non-finite", 2: "ok, controller state at its bound"}
"""Text of a run's status (pneujax.STATUS_OK / STATUS_NONFINITE / STATUS_BOUNDED)."""

THESIS_GAIN_TABLE = {"pid": "5.1", "smc": "5.2", "npid": "5.3"}
"""The thesis table that lists each controller's gains per trajectory."""

RECONSTRUCTION_NOTE = (
    'Trajectories yd1..yd6 are a reconstruction (docs/thesis_reading.md, "Trajectories": the '
    "thesis' formulas were lost); Table 5.4 is measured on the test bed, not simulated."
)


def tune_rmse_header(plant: str, risk: str | None = None, ensemble: int = 0, alpha=None) -> str:
    """The header of ``pneujax autotune``'s ``rmse.md``: what its columns are, on which plant.

    Args:
        plant: The tuning's nominal plant, as the user named it (``"preset test-bed
            (PlantParams.test_bed())"``, ``"plant file bench.json"``).
        risk: The robust run's risk measure (``"cvar"``, ``"mean"``, ``"worst"``), or None for
            a nominal run.
        ensemble: Plants in the tuning ensemble (robust runs).
        alpha: CVaR's alpha (``risk == "cvar"``).
    """
    if risk is None:
        sim = f"the nominal plant, {plant}"
    else:
        what = {"cvar": f"CVaR_{alpha:g} of the RMSE", "mean": "mean RMSE", "worst": "worst RMSE"}
        sim = (
            f"{what.get(risk, risk)} over the {ensemble}-plant tuning ensemble drawn around "
            f"{plant} (not the nominal plant alone: robust_heldout.md has the nominal-plant "
            "and held-out numbers)"
        )
    return (
        f"RMSE (5.7) in mm. Simulation columns (thesis gains, tuned per trajectory, tuned "
        f"shared): {sim}; exact controllers, the reconstructed trajectories "
        '(docs/thesis_reading.md, "Trajectories"). Experiment: thesis Table 5.4 (test bed). '
        "Chatter: RMS of the per-sample change of u, mV (valve wear)"
        + ("" if risk is None else ", mean over the ensemble")
        + '. A trajectory read from a file has no thesis gains: its "thesis gains" column '
        "is its start gains (yd1's)."
    )


def gains_text(controller, gains) -> str:
    """The tunable gains of ``gains`` as ``name=value`` pairs (4 significant digits)."""
    ctrl = get_controller(controller)
    return " ".join(f"{k}={getattr(gains, k):.4g}" for k in ctrl.tunable)


def rmse_table(controller, results: Mapping, gains: Mapping, head: str) -> str:
    """Markdown table of single runs: RMSE (mm) per trajectory next to the thesis' Table 5.4.

    Args:
        controller: Controller name or :class:`~pneujax.Controller`.
        results: ``{trajectory: SimResult}``.
        gains: ``{trajectory: gains}`` used for each run.
        head: First line (what was run).
    """
    ctrl = get_controller(controller)
    thesis = THESIS_RMSE_MM[ctrl.name]
    lines = [
        head,
        "",
        "| trajectory | RMSE simulation [mm] | thesis Table 5.4, experiment [mm] | status | "
        "gains |",
        "| --- | ---: | ---: | --- | --- |",
    ]
    for t, r in results.items():
        ref = thesis.get(t)
        lines.append(
            f"| {t} | {float(r.rmse) * 1e3:.3f} | {'' if ref is None else f'{ref:.3f}'} | "
            f"{_STATUS_TEXT.get(int(r.status), 'non-finite')} | {gains_text(ctrl, gains[t])} |"
        )
    lines += ["", RECONSTRUCTION_NOTE]
    return "\n".join(lines) + "\n"


def rmse_table_csv(controller, results: Mapping, gains: Mapping) -> str:
    """CSV of single runs: trajectory, RMSE (mm), thesis Table 5.4 (mm), ok, every gain."""
    ctrl = get_controller(controller)
    thesis = THESIS_RMSE_MM[ctrl.name]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["trajectory", "rmse_sim_mm", "rmse_thesis_table_5_4_mm", "ok", *ctrl.gain_names])
    for t, r in results.items():
        ref = thesis.get(t)
        w.writerow(
            [t, f"{float(r.rmse) * 1e3:.6g}", "" if ref is None else ref, int(bool(r.ok))]
            + [f"{getattr(gains[t], k):.10g}" for k in ctrl.gain_names]
        )
    return buf.getvalue()


def grid_arrays(res, specs: Sequence, base_rmse, plant: str = "") -> dict[str, np.ndarray]:
    """The arrays of ``rmse.npz`` for a :class:`~pneujax.GridResult` over ``specs``.

    Keys: ``controller``, ``trajectories``, ``gain_names``, ``shape``, ``rmse`` (m), ``done``,
    ``rmse_base`` (m), ``dtype``, ``duration_s`` (s), ``status`` (the
    :class:`~pneujax.status.RESULTS` name, e.g. ``"interrupted"``), ``wall_s`` (s), ``plant``
    (how the plant was named), and per grid gain ``axis_<gain>`` (the axis values) and
    ``gain_<gain>`` (the value per point).
    """
    arrays = {
        "controller": np.array(res.controller),
        "trajectories": np.array(res.trajectories),
        "gain_names": np.array([s.name for s in specs]),
        "shape": np.array([s.n for s in specs]),
        "rmse": res.rmse,
        "done": res.done,
        "rmse_base": np.asarray(base_rmse),
        "dtype": np.array(res.dtype),
        "duration_s": np.array(res.n_samples * TS),
        "status": np.array(RESULTS(res.status).name),
        "wall_s": np.array(res.wall_s),
        "plant": np.array(plant),
    }
    for s in specs:
        arrays[f"axis_{s.name}"] = s.values()
        arrays[f"gain_{s.name}"] = res.values[s.name]
    return arrays


def grid_csv(res, specs: Sequence) -> str:
    """One CSV row per point and trajectory: ``point, <gains>, trajectory, rmse_mm, done``
    (``rmse_mm`` empty where not done, ``nan`` where non-finite)."""
    names = [s.name for s in specs]
    buf = io.StringIO()
    buf.write(",".join(["point", *names, "trajectory", "rmse_mm", "done"]) + "\n")
    gains = np.stack([res.values[n] for n in names], axis=1)
    gain_txt = [",".join(f"{v:.10g}" for v in row) for row in gains]
    for j, t in enumerate(res.trajectories):
        col = res.rmse[:, j] * 1e3
        for i in range(res.n_points):
            e = "" if not res.done[i] else ("nan" if not np.isfinite(col[i]) else f"{col[i]:.6g}")
            buf.write(f"{i},{gain_txt[i]},{t},{e},{int(res.done[i])}\n")
    return buf.getvalue()


def mean_normalised(res, base_rmse) -> np.ndarray:
    """``mean_j RMSE_j / RMSE_j(base)`` per point, ``(n_points,)``, no unit (NaN propagates)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.mean(res.rmse / np.asarray(base_rmse)[None, :], axis=1)


def grid_summary(
    res, specs: Sequence, base_rmse, label: str, dtype: str, elapsed: float, plant: str = ""
) -> str:
    """Markdown: best point per trajectory and of the mean normalised RMSE.

    Args:
        res: :class:`~pneujax.GridResult`.
        specs: The grid's :class:`~pneujax.GridSpec` axes.
        base_rmse: RMSE at the fixed gains per trajectory, m.
        label: Where the fixed gains come from.
        dtype: ``"float32"`` or ``"float64"``.
        elapsed: Wall time of the grid, s.
        plant: How the plant simulated is named (e.g. ``"preset test-bed
            (PlantParams.test_bed())"``).
    """
    names = [s.name for s in specs]
    thesis = THESIS_RMSE_MM[res.controller]
    n_done = int(res.done.sum())
    lines = [
        f"{res.controller} grid {' x '.join(str(s) for s in specs)} = {res.n_points} points; "
        f"other gains {label}; {dtype}; {res.n_samples} samples; {n_done}/{res.n_points} done "
        f"in {elapsed:.1f} s"
        + (" (interrupted)" if res.status == RESULTS.interrupted else "")
        + (f"; plant: {plant}" if plant else ""),
        f"failed (non-finite) simulations: {int(res.failed.sum())}",
        "",
        "| trajectory | best RMSE [mm] | at | RMSE at --gains [mm] | thesis Table 5.4, "
        "experiment [mm] |",
        "| --- | ---: | --- | ---: | ---: |",
    ]
    cols = [(t, res.rmse[:, j] * 1e3, base_rmse[j] * 1e3) for j, t in enumerate(res.trajectories)]
    cols.append(("mean normalised", mean_normalised(res, base_rmse), 1.0))
    for t, col, ref in cols:
        if np.any(np.isfinite(col)):
            i = int(np.nanargmin(col))
            at = " ".join(f"{n}={res.values[n][i]:.4g}" for n in names)
            best = f"{col[i]:.4f}"
        else:
            at, best = "", "n/a"
        th = thesis.get(t)
        lines.append(f"| {t} | {best} | {at} | {ref:.4f} | {'' if th is None else th} |")
    lines.append("")
    lines.append("(mean normalised: mean over trajectories of RMSE / RMSE at --gains; no unit)")
    return "\n".join(lines) + "\n"


def cell_edges(v: np.ndarray, scale: str) -> np.ndarray:
    """Cell edges ``(n + 1,)`` around grid values ``v`` (midpoints; geometric for ``"log"``)."""
    if scale == "log":
        lv = np.log(v)
        if v.size == 1:
            return np.exp(np.array([lv[0] - 0.1, lv[0] + 0.1]))
        mid = 0.5 * (lv[1:] + lv[:-1])
        return np.exp(np.concatenate([[2 * lv[0] - mid[0]], mid, [2 * lv[-1] - mid[-1]]]))
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


def heatmap_values(values: np.ndarray, specs: Sequence, heat: Sequence[str]) -> np.ndarray:
    """``(n_points,)`` → ``(n_y, n_x)`` map over the two heatmap gains ``heat = (x, y)``, the
    minimum over the other grid gains (NaN ignored)."""
    names = [s.name for s in specs]
    grid = values.reshape([s.n for s in specs])
    ix, iy = names.index(heat[0]), names.index(heat[1])
    others = tuple(k for k in range(len(names)) if k not in (ix, iy))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if others:
            grid = np.nanmin(grid, axis=others)
    keep = [k for k in range(len(names)) if k in (ix, iy)]
    return grid if keep.index(iy) == 0 else grid.T
