"""The robust front's pick rule and its validation evaluation (tuning.front)."""

import jax
import jax.numpy as jnp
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
    """The vmapped (candidate x plant) evaluation equals one simulation at a time. The shapes
    of _constrained_pid (PID, 0.4 s, 1 substep, 4 plants): its forward metrics program, and
    _direct's one run program."""
    nominal = PlantParams()
    ens = draw_ensemble(4, seed=3, nominal=nominal)
    g0 = thesis_gains("pid", "yd3")
    g1 = g0._replace(kp=g0.kp * 2.0)
    got = evaluate_candidates(
        "pid", [("thesis", None, g0), ("x2", 0.5, g1)], "yd3", ens, nominal, 1, duration=0.4
    )
    for c, g in zip(got, (g0, g1), strict=True):
        r_nom, du_nom, r = _direct(g, nominal, ens, "yd3", risk=np.array)
        np.testing.assert_allclose(c.nominal, r_nom, rtol=1e-12)
        np.testing.assert_allclose(c.chatter, du_nom, rtol=1e-12)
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
    for th, got in ((theta[0], rmse[0]), (prob.thesis_theta()[0], rmse_th[0])):
        g = thesis_gains("pid", "yd1")._replace(**dict(zip(space.fields, np.exp(th), strict=True)))
        r_nom, _, cvar = _direct(g, nominal, ens)  # CVaR_0.75 of 4 plants: the worst one
        np.testing.assert_allclose(got, (1 - w) * r_nom + w * cvar, rtol=1e-10)
    with pytest.raises(ValueError, match="needs an ensemble"):
        Problem(space, ("yd1",), make_layout(1, 1, 0), nominal, 0.4, 1, front_weight=0.5)


# -- the constrained search (tuning.objective.constrained_rmse) --------------------------------


def test_constraint_penalty_is_zero_inside_the_caps_and_positive_outside():
    from tuning.objective import constrained_rmse, constraint_excess, constraint_limits

    # caps: RMSE 2 mm, Δu 20 mV; numbers by hand
    assert float(constraint_excess(1.5e-3, 0.010, 2e-3, 0.02)) == 0.0
    assert float(constraint_excess(2e-3, 0.02, 2e-3, 0.02)) == 0.0  # on the caps
    assert float(constraint_excess(3e-3, 0.010, 2e-3, 0.02)) == pytest.approx(0.5)
    assert float(constraint_excess(1e-3, 0.05, 2e-3, 0.02)) == pytest.approx(1.5)
    assert float(constraint_excess(3e-3, 0.05, 2e-3, 0.02)) == pytest.approx(2.0)
    # r = mix + μ·ref·excess: 4 mm + 10·5 mm·0.5 = 29 mm
    lim = np.array([5e-3, 2e-3, 0.02])
    assert float(constrained_rmse(4e-3, 3e-3, 0.01, lim, 10.0)) == pytest.approx(29e-3)
    assert float(constrained_rmse(4e-3, 1e-3, 0.01, lim, 10.0)) == 4e-3
    # caps: (1 − margin)·thesis, the chatter cap floored at CHATTER_FLOOR (20 mV) first
    got = constraint_limits([5e-3, 6e-3], [2e-3, 3e-3], [0.001, 0.05], 0.1)
    np.testing.assert_allclose(got, [[5e-3, 1.8e-3, 0.018], [6e-3, 2.7e-3, 0.045]])


def _constrained_pid(margin=0.0, mu=10.0):
    """The shapes of test_front_weight_mixes_nominal_and_risk (one compiled front program):
    PID, y_d1, 0.4 s, 1 substep, 4 plants; w = 1 and μ as data."""
    from tuning.objective import Problem, make_layout
    from tuning.space import make_space

    nominal = PlantParams()
    ens = draw_ensemble(4, seed=3, nominal=nominal)
    space = make_space("pid", ("yd1",), 10.0)
    prob = Problem(space, ("yd1",), make_layout(1, 1, 0), nominal, 0.4, 1, ensemble=ens,
                   constraint_weight=mu, constraint_margin=margin)  # fmt: skip
    return prob, nominal, ens, space


def _direct(g, nominal, ens, trajectory="yd1", risk=max):
    """(nominal RMSE, nominal Δu RMS, ``risk`` of the plants' RMSEs; ``max``: CVaR_0.75 of 4
    plants = the worst), one run at a time over ``trajectory``'s first 0.4 s. One program: the
    RMSEs of the plants are tracking_metrics' too, and the gains are float64 arrays, however
    they came (a thesis' Python float is weakly typed, so it would key a program of its own)."""
    ref, y0 = reference_arrays(trajectory, duration=0.4)
    g = jax.tree.map(np.float64, g)

    def rmse_du(plant):
        m = pneujax.tracking_metrics("pid", g, ref, y0, plant, substeps=1)
        return float(m.rmse), float(m.du_rms)

    r = [
        rmse_du(nominal.replace(
            **{f: float(np.asarray(getattr(ens.params, f))[e]) for f in ens.factors}
        ))[0]
        for e in range(ens.n)
    ]  # fmt: skip
    return (*rmse_du(nominal), risk(r))


def _gains(space, th):
    return thesis_gains("pid", "yd1")._replace(**dict(zip(space.fields, np.exp(th), strict=True)))


def test_constrained_rmse_is_risk_plus_penalty_of_separate_runs():
    """A constrained problem's RMSE-equivalent is CVaR + μ·CVaR(thesis)·excess, the caps the
    thesis' nominal numbers times (1 − margin), all computed here from single runs."""
    from tuning.front import CHATTER_FLOOR

    mu, margin = 10.0, 0.2
    prob, nominal, ens, space = _constrained_pid(margin, mu)
    th0 = prob.thesis_theta()
    nom_th, du_th, cvar_th = _direct(thesis_gains("pid", "yd1"), nominal, ens)
    caps = ((1 - margin) * nom_th, (1 - margin) * max(du_th, CHATTER_FLOOR))
    np.testing.assert_allclose(prob.limits[0], [cvar_th, *caps], rtol=1e-10)
    theta = th0.copy()
    theta[0, space.fields.index("kp")] += np.log(0.5)  # worse on the nominal plant
    rmse, _, rmse_th, _ = prob.report_metrics(theta, 1)
    for th, got in ((theta[0], rmse[0]), (th0[0], rmse_th[0])):
        nom, du, cvar = _direct(_gains(space, th), nominal, ens)
        excess = max(nom / caps[0] - 1, 0) + max(du / caps[1] - 1, 0)
        assert excess > 0.2  # the thesis' own: 1/0.8 − 1 = 0.25 on its RMSE
        np.testing.assert_allclose(got, cvar + mu * cvar_th * excess, rtol=1e-10)


def test_constrained_gradient_agrees_with_central_differences():
    prob, *_ = _constrained_pid()
    theta = prob.thesis_theta().copy()
    theta[0, 0] += np.log(0.5)  # kp halved: the nominal RMSE cap is active
    free = prob.data[:2] + (prob.data[2]._replace(constraint_weight=np.float64(0)),)
    free = free + prob.data[3:]
    smoothing = 0.5  # smooth surrogate: differentiable, FD is meaningful
    loss, g, _ = prob.value_and_grad(jnp.asarray(theta), smoothing)
    loss_free = prob.value_and_grad(jnp.asarray(theta), smoothing, free)[0]
    assert float(loss[0] - loss_free[0]) > 0.5  # the penalty is on
    h = 1e-5
    for k in range(theta.shape[1]):
        tp, tm = theta.copy(), theta.copy()
        tp[0, k] += h
        tm[0, k] -= h
        fd = (
            float(prob.value_and_grad(jnp.asarray(tp), smoothing)[0][0])
            - float(prob.value_and_grad(jnp.asarray(tm), smoothing)[0][0])
        ) / (2 * h)
        assert float(g[0, k]) == pytest.approx(fd, rel=2e-4, abs=1e-8), (k, g[0, k], fd)


def test_constrained_search_holds_the_nominal_cap_where_the_risk_alone_does_not():
    """A tiny tuning (the best of a fixed candidate set by the exact loss, one program, μ as
    data): with μ = 0 the risk alone picks a point worse than the thesis' gains on the nominal
    plant; with μ = 10 the pick is at or below the cap. Nominal RMSEs from separate runs."""
    prob, nominal, ens, space = _constrained_pid()
    th0 = prob.thesis_theta()
    cands = [th0[0]]
    for name, factor in (("kp", 0.5), ("kp", 0.7), ("kd", 3.0), ("kd", 5.0)):
        t = th0[0].copy()
        t[space.fields.index(name)] += np.log(factor)
        cands.append(t)
    free = prob.data[:2] + (prob.data[2]._replace(constraint_weight=np.float64(0)),)
    free = free + prob.data[3:]

    def best(data):
        losses = [float(prob.value_and_grad(jnp.asarray(t[None]), 0.0, data)[0][0]) for t in cands]
        return cands[int(np.argmin(losses))]

    cap = prob.limits[0, 1]
    nom_free = _direct(_gains(space, best(free)), nominal, ens)[0]
    nom_held = _direct(_gains(space, best(prob.data)), nominal, ens)[0]
    assert nom_free > 1.1 * cap
    assert nom_held <= cap


def test_constraint_config_is_validated():
    from tuning.autotune import TuneConfig
    from tuning.objective import Problem, make_layout
    from tuning.space import make_space

    for bad in (dict(constraint_weight=-1.0, ensemble=4), dict(constraint_weight=float("nan")),
                dict(constraint_weight=5.0, ensemble=0), dict(constraint_margin=1.0)):  # fmt: skip
        with pytest.raises(ValueError, match="constraint_"):
            TuneConfig(**bad).validate()
    space = make_space("pid", ("yd1",), 10.0)
    with pytest.raises(ValueError, match="constraint_weight 5.0 > 0 needs an ensemble"):
        Problem(space, ("yd1",), make_layout(1, 1, 0), PlantParams(), 0.4, 1, constraint_weight=5.0)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--constraint-weight", "-1"], "--constraint-weight"),
        (["--constraint-weight", "nan"], "--constraint-weight"),
        (["--nominal", "--constraint-weight", "3"], "--constraint-weight needs a robust run"),
        (["--nominal", "--constraint-margin", "0.1"], "--constraint-margin needs a robust run"),
        (["--constraint-margin", "1.5"], "--constraint-margin must be in [0, 1)"),
    ],
)
def test_constraint_flags_exit_2_with_one_line(tmp_path, capsys, monkeypatch, args, needle):
    from pneujax.cli import main

    monkeypatch.setenv("PNEUJAX_NO_COMPILE_CACHE", "1")
    out = tmp_path / "out"
    usage = False
    try:
        code = main(["autotune", "--controllers", "pid", *args, "--out", str(out)])
    except SystemExit as exc:  # argparse's own usage error (usage line + error line)
        code, usage = exc.code, True
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "Traceback" not in err
    assert usage or len(err.splitlines()) == 1
    assert not out.exists()
