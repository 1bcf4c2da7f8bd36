"""The robust front's pick rule and its validation evaluation (tuning.front)."""

import numpy as np
import pytest

import pneujax
from pneujax import PlantParams, reference_arrays, thesis_gains
from tuning.front import Candidate, check_weights, evaluate_candidates, front_tables, pick
from tuning.robust import draw_ensemble


def cand(label, nominal, p90, chatter=0.03, w=0.5):
    return Candidate(label, w, None, nominal, chatter, p90, p90, p90)


def test_pick_takes_lowest_p90_among_harmless_points():
    cands = [
        cand("thesis", 2.0, 10.0, w=None),
        cand("w=1", 7.7, 3.0),  # best p90, but harms the nominal bench
        cand("w=0.5", 1.9, 5.0),  # qualifies
        cand("w=0.75", 2.0, 4.0),  # qualifies (ties the nominal), lower p90: the pick
        cand("w=0.25", 1.0, 4.5, chatter=0.5),  # chatters more than the thesis: out
    ]
    p = pick(cands)
    assert p.index == 3 and not p.flagged
    assert p.qualified == (0, 2, 3)


def test_pick_never_worse_than_thesis_at_p90_and_flags_fallback():
    cands = [cand("thesis", 2.0, 10.0, w=None), cand("w=0", 1.0, 11.0), cand("w=1", 3.0, 1.0)]
    p = pick(cands)
    assert p.index == 0 and p.flagged
    assert p.qualified == (0,)


def test_pick_treats_failed_runs_as_bad():
    cands = [cand("thesis", 2.0, 10.0, w=None), cand("w=1", float("nan"), 1.0)]
    assert pick(cands).index == 0


def test_check_weights():
    assert check_weights([1, 0, 0.5]) == (0.0, 0.5, 1.0)
    for bad in ([], [1.5], [0.5, 0.5], [float("nan")]):
        with pytest.raises(ValueError):
            check_weights(bad)


def test_evaluate_candidates_matches_loop():
    """The vmapped (candidate x plant) evaluation equals one simulation at a time."""
    nominal = PlantParams()
    ens = draw_ensemble(3, seed=5, nominal=nominal)
    g0 = thesis_gains("pid", "yd3")
    g1 = g0._replace(kp=g0.kp * 2.0)
    got = evaluate_candidates(
        "pid", [("thesis", None, g0), ("x2", 0.5, g1)], "yd3", ens, nominal, 1, duration=0.6
    )
    ref, y0 = reference_arrays("yd3", duration=0.6)
    for c, g in zip(got, (g0, g1), strict=True):
        m = pneujax.tracking_metrics("pid", g, ref, y0, nominal, substeps=1)
        np.testing.assert_allclose(c.nominal, float(m.rmse), rtol=1e-12)
        np.testing.assert_allclose(c.chatter, float(m.du_rms), rtol=1e-12)
        r = []
        for e in range(ens.n):
            plant = nominal.replace(
                **{f: float(np.asarray(getattr(ens.params, f))[e]) for f in ens.factors}
            )
            r.append(float(pneujax.tracking_rmse("pid", g, ref, y0, plant, substeps=1)))
        np.testing.assert_allclose(c.val_p90, np.percentile(r, 90), rtol=1e-12)
        np.testing.assert_allclose(c.val_worst, max(r), rtol=1e-12)
    md, csv = front_tables(
        [{"controller": "pid", "trajectory": "yd3", "candidates": got, "pick": pick(got)}],
        "PlantParams()",
        ens.n,
    )
    assert "PlantParams()" in md and md.count("| pid | yd3 |") == 2
    assert csv.count("\n") == 3


def test_front_weight_mixes_nominal_and_risk():
    """A front problem's RMSE is (1 - w) * nominal + w * CVaR over the ensemble, computed here
    from one simulation at a time."""
    from tuning.objective import Problem, make_layout
    from tuning.space import make_space

    nominal = PlantParams()
    ens = draw_ensemble(4, seed=3, nominal=nominal)
    space = make_space("pid", ("yd1",), 10.0)
    w = 0.3
    prob = Problem(
        space, ("yd1",), make_layout(1, 1, 0), nominal, 0.4, 1, ensemble=ens, front_weight=w
    )
    theta = prob.thesis_theta() + np.log(1.5)
    rmse, _, rmse_th, _ = prob.report_metrics(theta, 1)
    ref, y0 = reference_arrays("yd1", duration=0.4)
    for th, got in ((theta[0], rmse[0]), (prob.thesis_theta()[0], rmse_th[0])):
        g = thesis_gains("pid", "yd1")._replace(**dict(zip(space.fields, np.exp(th), strict=True)))
        r_nom = float(pneujax.tracking_rmse("pid", g, ref, y0, nominal, substeps=1))
        r = sorted(
            float(
                pneujax.tracking_rmse(
                    "pid", g, ref, y0,
                    nominal.replace(
                        **{f: float(np.asarray(getattr(ens.params, f))[e]) for f in ens.factors}
                    ),
                    substeps=1,
                )
            )
            for e in range(ens.n)
        )  # fmt: skip
        cvar = np.mean(r[-1:])  # CVaR_0.75 of 4 plants: the worst one
        np.testing.assert_allclose(got, (1 - w) * r_nom + w * cvar, rtol=1e-10)
    with pytest.raises(ValueError, match="needs an ensemble"):
        Problem(space, ("yd1",), make_layout(1, 1, 0), nominal, 0.4, 1, front_weight=0.5)
