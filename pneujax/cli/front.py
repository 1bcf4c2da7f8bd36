"""``pneujax autotune``'s robust front: tune the extra weights, judge, pick (:mod:`tuning.front`).

For each controller of a robust run: the plain robust tuning (``w = 1``) has run; every other
``--front-weights`` value is a tuning of ``(1 − w)·nominal + w·risk`` (per-trajectory mode, the
same preset). The candidates of each trajectory are the thesis' gains, each weight's tuned
gains, and points on the log-gain segment from the thesis' gains to the ``w = 1`` gains
(:data:`SEGMENT`): the issue's probe found points there that beat the robust end on both counts.
All are judged on a validation ensemble (:data:`tuning.front.VALIDATION_SEED_OFFSET`) and the
pick (:func:`tuning.front.pick`) goes into ``gains.json``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SEGMENT = (0.25, 0.5, 0.75)
"""Fractions along the log-gain segment from the thesis' gains to the robust (w = 1) gains."""


def _along(base, tuned, fields, frac: float):
    """Gains at ``frac`` of the log-gain segment from ``base`` to ``tuned`` (tuned fields only)."""
    return base._replace(
        **{
            f: float(
                np.exp((1 - frac) * np.log(getattr(base, f)) + frac * np.log(getattr(tuned, f)))
            )
            for f in fields
        }
    )


def candidates(controller: str, trajectory: str, robust, extra: dict) -> list:
    """``[(label, weight, gains)]`` of one trajectory: the thesis' gains first, then each
    weight's tuned gains (``extra``: ``{w: TuneResult}``, and ``robust`` for ``w = 1``), then the
    segment points."""
    from pneujax.controllers import reference_gains

    thesis = reference_gains(controller, trajectory)
    out = [("thesis", None, thesis)]
    for w, res in sorted(extra.items()):
        out.append((f"w={w:g}", w, res.per_trajectory[trajectory]))
    tuned = robust.per_trajectory[trajectory]
    out.append(("w=1", 1.0, tuned))
    for a in SEGMENT:
        out.append((f"{a:g} of thesis→w=1", None, _along(thesis, tuned, robust.fields, a)))
    return out


def tune_extra_weights(autotune_one, controller: str, cfg, weights) -> dict:
    """``{w: TuneResult}`` for the weights other than 1, tuned per trajectory by
    ``autotune_one(config)`` (the caller's autotune with its progress and checkpoints)."""
    out = {}
    for w in weights:
        if w < 1.0:
            out[w] = autotune_one(dataclasses.replace(cfg, front_weight=w))
    return out


def pick_all(results: dict, extra: dict, trajectories, configs, nominal, n_validation: int,
             substeps: int = 2):  # fmt: skip
    """Judge every candidate on the validation ensemble and pick. Returns ``(rows, picks)``:
    ``rows`` for :func:`tuning.front.front_tables`, ``picks`` ``{controller: {trajectory:
    gains}}``."""
    from tuning.front import VALIDATION_SEED_OFFSET, evaluate_candidates, pick
    from tuning.robust import draw_ensemble

    rows, picks = [], {}
    for c, res in results.items():
        cfg = configs[c]
        val = draw_ensemble(
            n_validation, cfg.ensemble_seed + VALIDATION_SEED_OFFSET, cfg.uncertainty, nominal
        )
        picks[c] = {}
        for t in trajectories:
            cands = evaluate_candidates(
                c, candidates(c, t, res, extra.get(c, {})), t, val, nominal, substeps,
                cfg.duration,
            )  # fmt: skip
            p = pick(cands)
            rows.append({"controller": c, "trajectory": t, "candidates": cands, "pick": p})
            picks[c][t] = cands[p.index].gains
    return rows, picks
