"""The robust front's candidates of a run, judged and picked (:mod:`tuning.front`).

For each controller of a robust run: the plain robust tuning (``w = 1``) has run; every other
``front_weights`` value (``--front-weights``) is a tuning of ``(1 − w)·nominal + w·risk``
(per-trajectory mode, the same preset). The candidates of each trajectory are the thesis'
gains, each weight's tuned gains, and points on the log-gain segment from the thesis' gains to
the ``w = 1`` gains (:data:`SEGMENT`): the issue's probe found points there that beat the
robust end on both counts.
With ``constraint_weight`` > 0 (the default) the constrained search's gains are one more
candidate (label ``constrained``): the risk minimised with the nominal plant's RMSE and chatter
held at the thesis' gains' (:func:`tuning.objective.constrained_rmse`), the point the pick looks
for, searched for directly instead of found on the way. All are judged on a validation ensemble
(:data:`tuning.front.VALIDATION_SEED_OFFSET`) and the pick (:func:`tuning.front.pick`) goes into
``gains.json``. The weights' and the constrained tunings are jobs of
:func:`tuning.tune_robust` (:mod:`tuning.jobs`: each checkpointed and resumable).
"""

from __future__ import annotations

SEGMENT = (0.25, 0.5, 0.75)
"""Fractions along the log-gain segment from the thesis' gains to the robust (w = 1) gains."""


def _along(space, thesis, tuned, frac: float):
    """Gains at ``frac`` of the segment from ``thesis`` to ``tuned`` in the search coordinates
    ``θ`` of ``space`` (log-gain for positive gains, scaled value for signed ones); the
    untuned leaves are ``tuned``'s."""
    theta = (1 - frac) * space.theta_of(thesis) + frac * space.theta_of(tuned)
    return space.gains_with(tuned, theta)


CONSTRAINED_LABEL = "constrained"
"""Label of the constrained search's candidate (its weight is None: not a front weight)."""


def candidates(controller: str, trajectory: str, robust, extra: dict, space,
               constrained=None) -> list:  # fmt: skip
    """``[(label, weight, gains)]`` of one trajectory: the thesis' gains first, then each
    weight's tuned gains (``extra``: ``{w: TuneResult}``, and ``robust`` for ``w = 1``), then the
    segment points, then the constrained search's gains (``constrained``: a TuneResult, or
    None)."""
    from pneujax.controllers import reference_gains

    thesis = reference_gains(controller, trajectory)
    out = [("thesis", None, thesis)]
    for w, res in sorted(extra.items()):
        out.append((f"w={w:g}", w, res.per_trajectory[trajectory]))
    tuned = robust.per_trajectory[trajectory]
    out.append(("w=1", 1.0, tuned))
    for a in SEGMENT:
        out.append((f"{a:g} of thesis→w=1", None, _along(space, thesis, tuned, a)))
    if constrained is not None:
        out.append((CONSTRAINED_LABEL, None, constrained.per_trajectory[trajectory]))
    return out


def pick_all(results: dict, extra: dict, trajectories, configs, nominal, n_validation: int,
             substeps: int = 2, constrained: dict | None = None):  # fmt: skip
    """Judge every candidate on the validation ensemble and pick. Returns ``(rows, picks)``:
    ``rows`` for :func:`tuning.front.front_tables`, ``picks`` ``{controller: {trajectory:
    gains}}``. ``constrained``: ``{controller: TuneResult}`` of the constrained searches that
    ran."""
    constrained = constrained or {}
    from .front import VALIDATION_SEED_OFFSET, evaluate_all, pick
    from .objective import search_evaluator
    from .robust import draw_ensemble
    from .space import make_space

    trajectories = tuple(trajectories)
    rows, picks = [], {}
    for c, res in results.items():
        cfg = configs[c]
        # Unsharded (every process evaluates all of it, and picks alike): its plants are data
        # of the search's forward metrics program, in chunks of the tuning ensemble's size.
        val = draw_ensemble(
            n_validation,
            cfg.ensemble_seed + VALIDATION_SEED_OFFSET,
            cfg.uncertainty,
            nominal,
            shard=False,
        )
        picks[c] = {}
        space = make_space(c, trajectories, cfg.band, res.fields)
        labelled = {
            t: candidates(c, t, res, extra.get(c, {}), space, constrained.get(c))
            for t in trajectories
        }
        evaluator = search_evaluator(c, trajectories, cfg, res.fields)
        judged = evaluate_all(c, labelled, val, nominal, substeps, cfg.duration,
                              evaluator=evaluator)  # fmt: skip
        for t in trajectories:
            cands = judged[t]
            p = pick(cands)
            rows.append({"controller": c, "trajectory": t, "candidates": cands, "pick": p})
            picks[c][t] = cands[p.index].gains
    return rows, picks
