"""The robust trade made explicit: a front of nominal RMSE against ensemble risk, and the pick.

Robust tuning trades the nominal bench for the bad plants: gains tuned for the CVaR over an
ensemble can be worse than the thesis' gains on the nominal plant itself. An engineer whose bench
is close to nominal must see that trade, and the default must not make their bench worse.

So a robust run tunes a small **front** per controller and trajectory: gain sets that minimise

    J_w = (1 − w) · RMSE_nominal / RMSE_nominal(thesis) + w · risk / risk(thesis)  (+ chatter)

for a few weights ``w`` in ``[0, 1]`` (:data:`DEFAULT_WEIGHTS`): one tuning per weight
(:class:`tuning.objective.Problem` with ``front_weight``), ``w`` being data, so that every
``w < 1`` runs the same compiled program. ``w = 0`` is a nominal tuning, ``w = 1`` the plain
robust tuning. A front also holds the constrained search (``constraint_weight``: the risk with
the nominal RMSE and chatter held at the thesis' gains', :func:`tuning.objective.constrained_rmse`).

Every point of the front, and the thesis' gains, is then judged on a **validation ensemble**,
drawn apart from the tuning ensemble and from the held-out report's (seed offset
:data:`VALIDATION_SEED_OFFSET`), on the nominal plant and on each validation plant
(:func:`evaluate_candidates`). The default pick (:func:`pick`):

1. A candidate *qualifies* when, on the nominal plant, its RMSE and its chatter (RMS of Δu) are
   at most the thesis' gains' (do no harm on the nominal bench, and no bang-bang valve), and its
   validation p90 RMSE is at most the thesis' gains' (never worse on the bad plants).
2. The pick is the qualifying candidate with the lowest validation p90. The thesis' gains always
   qualify, so there is always a pick; when it is the thesis' gains the pick is *flagged*: no
   tuned point improved the bad plants without harming the nominal bench.

The held-out report (32 fresh plants, another seed) then covers the pick, so the numbers a user
reads were never used to choose.
"""

from __future__ import annotations

import dataclasses
import io

import numpy as np

from pneujax import TS

DEFAULT_WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0)
"""Weights ``w`` of the front (0: nominal only, 1: risk only)."""
VALIDATION_SEED_OFFSET = 2_000_029
"""Seed offset of the validation draws (apart from the tuning's seed and from
:data:`tuning.robust.HELDOUT_SEED_OFFSET`)."""
DEFAULT_VALIDATION = 32
"""Plants of the validation ensemble: with 32 draws the p90 sits between the 3rd and 4th worst
plant, which is what the pick compares."""
CHATTER_FLOOR = 0.02
"""Δu RMS floor (V per 1.5 ms sample) of the chatter constraint: a candidate may chatter up to
``max(thesis' Δu RMS, CHATTER_FLOOR)``. 20 mV is a smooth command (a 3 V sine at 1 Hz has
20 mV); what the constraint must forbid is the bang-bang command an unconstrained search drives
to (0.2–2 V). Without a floor, the thesis' PID (about 2 mV on the fine sines, chatter not
penalised by its preset) would forbid any tuned PID gains at all."""


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One gain set judged for the pick (RMSEs in m, chatter in V).

    Attributes:
        label: ``"thesis"`` or ``"w=0.25"`` etc.
        weight: Front weight ``w`` (None for the thesis' gains).
        gains: The gains pytree.
        nominal: RMSE on the nominal plant.
        chatter: RMS of Δu on the nominal plant.
        val_mean: Mean RMSE over the validation plants.
        val_p90: 90th percentile of the RMSE over the validation plants (NaN-safe: a failed run
            counts as infinitely bad).
        val_worst: Largest RMSE over the validation plants.
    """

    label: str
    weight: float | None
    gains: object
    nominal: float
    chatter: float
    val_mean: float
    val_p90: float
    val_worst: float


@dataclasses.dataclass(frozen=True)
class Pick:
    """The pick of one (controller, trajectory).

    Attributes:
        index: Index of the picked candidate in the list given to :func:`pick`.
        qualified: Indices of the candidates that qualified.
        flagged: True when the pick is the thesis' gains (no tuned point qualified with a
            lower validation p90).
        reason: One line saying why.
    """

    index: int
    qualified: tuple[int, ...]
    flagged: bool
    reason: str


def check_weights(weights) -> tuple[float, ...]:
    """``weights`` as a sorted tuple of distinct floats in ``[0, 1]``.

    Raises:
        ValueError: empty, a value outside ``[0, 1]`` or not finite, or a repeated weight.
    """
    w = tuple(float(x) for x in weights)
    if not w:
        raise ValueError("a front needs at least one weight")
    bad = [x for x in w if not (np.isfinite(x) and 0.0 <= x <= 1.0)]
    if bad:
        raise ValueError(f"front weights must lie in [0, 1], got {bad}")
    if len(set(w)) != len(w):
        raise ValueError(f"front weights must be distinct, got {list(w)}")
    return tuple(sorted(w))


def pick(candidates: list[Candidate], thesis_index: int = 0,
         chatter_floor: float = CHATTER_FLOOR) -> Pick:  # fmt: skip
    """The default pick among ``candidates`` (module docstring); ``candidates[thesis_index]`` is
    the thesis' gains; a candidate may chatter up to ``max(thesis', chatter_floor)`` V."""
    th = candidates[thesis_index]
    du_max = max(th.chatter, chatter_floor)

    def ok(c: Candidate) -> bool:
        return (
            np.isfinite(c.nominal)
            and c.nominal <= th.nominal
            and c.chatter <= du_max
            and c.val_p90 <= th.val_p90
        )

    qualified = tuple(i for i, c in enumerate(candidates) if i == thesis_index or ok(c))
    best = min(qualified, key=lambda i: (candidates[i].val_p90, candidates[i].nominal, i))
    if best == thesis_index:
        return Pick(
            best,
            qualified,
            True,
            "no tuned point beat the thesis' gains' validation p90 without a higher nominal "
            "RMSE or chatter",
        )
    c = candidates[best]
    return Pick(
        best,
        qualified,
        False,
        f"{c.label}: lowest validation p90 among the {len(qualified)} candidates with nominal "
        "RMSE, nominal chatter and validation p90 at most the thesis' gains'",
    )


def _percentile90(r: np.ndarray) -> float:
    r = np.where(np.isfinite(r), r, np.inf)
    return float(np.percentile(r, 90, method="linear")) if np.all(np.isfinite(r)) else np.inf


def evaluate_candidates(
    controller: str,
    labelled_gains: list[tuple[str, float | None, object]],
    trajectory: str,
    ensemble,
    nominal,
    substeps: int = 2,
    duration: float | None = None,
    dt: float = TS,
    *,
    evaluator=None,
) -> list[Candidate]:
    """Judge gain sets on the nominal plant and on ``ensemble`` (validation plants), exactly.

    Args:
        controller: Controller name.
        labelled_gains: ``[(label, weight or None, gains)]``.
        trajectory: Trajectory name.
        ensemble: :class:`tuning.robust.Ensemble` of validation plants.
        nominal: Nominal :class:`~pneujax.params.PlantParams`.
        substeps: Integrator substeps (the report's accuracy).
        duration: Run length, s (None: the trajectory's own).
        evaluator: The search's :class:`tuning.objective.Evaluator` (whose forward metrics
            program to run the rows through; its trajectories must include ``trajectory``), or
            None: one over this trajectory alone.

    Returns:
        One :class:`Candidate` per entry, in order.
    """
    return evaluate_all(controller, {trajectory: labelled_gains}, ensemble, nominal, substeps,
                        duration, dt, evaluator=evaluator)[trajectory]  # fmt: skip


def evaluate_all(controller: str, labelled: dict, ensemble, nominal, substeps: int = 2,
                 duration: float | None = None, dt: float = TS, *,
                 evaluator=None) -> dict:  # fmt: skip
    """:func:`evaluate_candidates` of every trajectory at once: ``labelled`` is
    ``{trajectory: [(label, weight or None, gains)]}``, the result ``{trajectory:
    [Candidate]}``. All rows (candidate × trajectory) go through the forward metrics program
    together (:meth:`tuning.objective.Evaluator.plant_metrics`), so that its fixed row chunks
    are filled across trajectories."""
    from .objective import search_evaluator

    if evaluator is None:
        from .presets import preset

        evaluator = dataclasses.replace(
            search_evaluator(controller, tuple(labelled), preset(controller)), n_plants=None
        )
    if dt != evaluator.spec.dt:
        evaluator = dataclasses.replace(
            evaluator, spec=dataclasses.replace(evaluator.spec, dt=float(dt))
        )
    index = {t: j for j, t in enumerate(evaluator.trajectories)}
    missing = [t for t in labelled if t not in index]
    if missing:
        raise ValueError(f"trajectories {missing} are not among {list(index)}")
    gains = [g for t, rows in labelled.items() for _, _, g in rows]
    traj = [index[t] for t, rows in labelled.items() for _ in rows]
    rmse, du = evaluator.plant_metrics(gains, traj, ensemble, nominal, substeps, duration)
    out, i = {}, 0
    for t, rows in labelled.items():
        out[t] = []
        for label, w, g in rows:
            r_val = rmse[i, 1:]
            finite = np.isfinite(r_val)
            out[t].append(
                Candidate(
                    label=label,
                    weight=w,
                    gains=g,
                    nominal=float(rmse[i, 0]) if np.isfinite(rmse[i, 0]) else np.inf,
                    chatter=float(du[i, 0]) if np.isfinite(du[i, 0]) else np.inf,
                    val_mean=float(np.mean(r_val)) if finite.all() else np.inf,
                    val_p90=_percentile90(r_val),
                    val_worst=float(np.max(r_val)) if finite.all() else np.inf,
                )
            )
            i += 1
    return out


def front_tables(rows: list[dict], plant_label: str, n_validation: int) -> tuple[str, str]:
    """Markdown and CSV of the fronts and picks.

    ``rows``: ``{"controller", "trajectory", "candidates": [Candidate], "pick": Pick}``.
    """
    lines = [
        f"Robust trade per controller and trajectory, on {plant_label}: RMSE (mm) and chatter "
        f"(RMS of Δu, mV) on the nominal plant, and mean / p90 / worst RMSE (mm) over "
        f"{n_validation} validation plants (drawn apart from the tuning ensemble and the "
        "held-out report). Each tuned row minimised (1 − w)·nominal + w·risk. The pick: lowest "
        "validation p90 among the rows whose nominal RMSE, nominal chatter and validation p90 "
        "are at most the thesis' gains'; 'flag' marks a pick that fell back to the thesis' gains.",
        "",
        "| controller | trajectory | gains | w | nominal | chatter | val mean | val p90 | "
        "val worst | qualifies | pick |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    csv_rows = []
    for row in rows:
        p = row["pick"]
        for i, c in enumerate(row["candidates"]):
            mark = ("flag" if p.flagged else "pick") if i == p.index else ""
            w = "" if c.weight is None else f"{c.weight:g}"
            lines.append(
                f"| {row['controller']} | {row['trajectory']} | {c.label} | {w} | "
                f"{c.nominal * 1e3:.3f} | {c.chatter * 1e3:.1f} | {c.val_mean * 1e3:.3f} | "
                f"{c.val_p90 * 1e3:.3f} | {c.val_worst * 1e3:.3f} | "
                f"{'yes' if i in p.qualified else 'no'} | {mark} |"
            )
            csv_rows.append(
                {
                    "controller": row["controller"],
                    "trajectory": row["trajectory"],
                    "gains": c.label,
                    "weight": w,
                    "nominal_mm": f"{c.nominal * 1e3:.6g}",
                    "chatter_mV": f"{c.chatter * 1e3:.6g}",
                    "val_mean_mm": f"{c.val_mean * 1e3:.6g}",
                    "val_p90_mm": f"{c.val_p90 * 1e3:.6g}",
                    "val_worst_mm": f"{c.val_worst * 1e3:.6g}",
                    "qualifies": int(i in p.qualified),
                    "pick": mark,
                }
            )
    import csv

    buf = io.StringIO()
    if csv_rows:
        w = csv.DictWriter(buf, fieldnames=list(csv_rows[0]))
        w.writeheader()
        w.writerows(csv_rows)
    return "\n".join(lines) + "\n", buf.getvalue()
