"""Tuning extended controllers (issue 18): the search space over vector and linear leaves,
gradients of every kind of leaf against central differences, the hybrid's choice by dimension,
presets and the CLI's names, and one short robust autotune of a learned feedforward. Short runs
(0.3-0.5 s), one trajectory, few steps."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from pneujax.cli.autotune import extended_names
from pneujax.cli.common import CLIError, parse_controllers
from pneujax.controllers import FeedforwardGains, thesis_gains
from tuning import TuneConfig, autotune, make_space, preset
from tuning.autotune import build_phases, search_plan
from tuning.objective import Problem, _gains_at, make_layout
from tuning.phases import Gradient, initial_theta

TRAJ = ("yd1",)
EXT = "pid@y3+pva+spline6"  # every kind of leaf: log knot tables, linear scalars and a vector


def test_space_layout_scales_and_boxes():
    sp = make_space("pid+pva+spline8", TRAJ, band=100.0)
    assert sp.fields == ("base.kp", "base.ki", "base.kd", "ff.k_v", "ff.k_a", "ff.k_j", "ff.spline")
    assert sp.size == 3 + 3 + 8 and not sp.plain
    assert sp.entry_names[-1] == "ff.spline[7]"
    pid = thesis_gains("pid", "yd1")
    # log leaves: thesis gain /100 .. x100; linear leaves: their absolute boxes, 10 wide in θ
    np.testing.assert_allclose(sp.lo[:3], np.array([pid.kp, pid.ki, pid.kd]) / 100)
    np.testing.assert_allclose(sp.log_lo[3:], -5.0)
    np.testing.assert_allclose(sp.log_hi[3:], 5.0)
    np.testing.assert_allclose(sp.hi[3:6], 100.0)  # k_v, k_a, k_j: ±100 V·s^k/m
    np.testing.assert_allclose(sp.hi[6:], 5.0)  # spline coefficients: ±5 V
    theta = np.r_[np.log([2.0, 3.0, 4.0]), 0.5, -1.0, 0.25, np.linspace(-2, 2, 8)]
    g = sp.gains_with(_start("pid+pva+spline8"), theta)
    assert isinstance(g, FeedforwardGains)
    assert g.base.kp == pytest.approx(2.0) and g.ff.k_v == pytest.approx(10.0)  # 0.5 x 20
    np.testing.assert_allclose(g.ff.spline, np.linspace(-2, 2, 8))  # s = 1 V
    np.testing.assert_allclose(sp.theta_of(g), theta)
    assert sp.at_edge(sp.from_theta(np.r_[theta[:13], 5.0])) == ["ff.spline[7]"]
    # a plain controller's space is the old one: scalar log leaves, the old code path
    plain = make_space("pid", TRAJ, band=10.0)
    assert plain.plain and plain.size == 3
    with pytest.raises(ValueError, match="base.nope"):
        make_space("pid+spline8", TRAJ, fields=("base.nope",))
    with pytest.raises(ValueError, match="lo < hi"):
        make_space("pid+spline8", TRAJ, bounds={"ff.spline": (1.0, -1.0)})


def _start(name):
    from pneujax.controllers import reference_gains

    return reference_gains(name, "yd1")


def test_general_gains_map_is_the_plain_one_bit_for_bit():
    """The vector/linear path of _gains_at, given a plain space, gives the same bits as the
    plain path (so plain controllers are unchanged whichever path runs)."""
    sp = make_space("npid", ("yd1", "yd3"), band=10.0)
    p = Problem(sp, ("yd1", "yd3"), make_layout(2, 1, 0), duration=0.3, substeps=1)
    assert p.spec.shapes is None
    general = dataclasses.replace(p.spec, shapes=((),) * sp.size, factors=(0.0,) * sp.size)
    theta = jnp.asarray(p.thesis_theta() + 0.37)
    traj = np.array([0, 1])
    a = _gains_at(p.spec, p.data[3], theta, traj)
    b = _gains_at(general, p.data[3], theta, traj)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("grad_method", ["reverse", "forward"])
def test_gradient_of_every_leaf_kind_agrees_with_central_differences(grad_method):
    sp = make_space(EXT, TRAJ, band=100.0)
    assert sp.size == 3 * 3 + 3 + 6
    p = Problem(sp, TRAJ, make_layout(1, 0, 1), duration=0.3, substeps=1, grad_method=grad_method)
    rng = np.random.default_rng(3)
    theta = p.thesis_theta() + np.r_[rng.uniform(-0.2, 0.2, 9), rng.uniform(-0.3, 0.3, 9)]
    smoothing = 0.5  # smooth surrogate: the loss is differentiable, FD is meaningful
    _, g, _ = p.value_and_grad(jnp.asarray(theta), smoothing)
    g = np.asarray(g)[0]
    h = 1e-5
    fd = np.zeros(sp.size)
    for k in range(sp.size):
        tp, tm = theta.copy(), theta.copy()
        tp[0, k] += h
        tm[0, k] -= h
        lp = float(p.value_and_grad(jnp.asarray(tp), smoothing)[0][0])
        lm = float(p.value_and_grad(jnp.asarray(tm), smoothing)[0][0])
        fd[k] = (lp - lm) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=2e-4, atol=1e-7)
    assert np.count_nonzero(np.abs(fd) > 1e-6) >= 8  # the test sees more than a few leaves


def test_search_plan_by_dimension():
    cfg = TuneConfig(method="hybrid", cma_generations=6, steps=4)
    assert search_plan(3, cfg) == {"method": "hybrid", "cma": "full", "steps": 4}
    assert search_plan(64, cfg) == {"method": "gradient", "cma": None, "steps": 7}
    sep = dataclasses.replace(cfg, method="cmaes")
    assert search_plan(33, sep)["cma"] == "separable" and search_plan(32, sep)["cma"] == "full"
    assert search_plan(33, cfg) == {"method": "hybrid", "cma": "separable", "steps": 4}
    # a hybrid of 64+ parameters is the gradient phase alone (no problem is simulated here)
    space = make_space("pid+spline61", TRAJ, band=100.0)
    phases, _ = build_phases(space, TRAJ, "per_trajectory", cfg, shapes_only=True)
    assert [ph.name for ph in phases] == ["gradient"] and phases[0].count == 7
    with pytest.raises(ValueError, match="cma_full_max"):
        dataclasses.replace(cfg, cma_full_max=0).validate()


def test_presets_of_gpi_and_extended_names():
    assert preset("gpi").method == "hybrid"
    assert preset("gpi", robust=False).ensemble == 0
    ext = preset("npid@y8+pva+spline64")
    base = preset("npid")
    assert ext.tune_duration is None and ext.explore_samples == 0
    # tuning.presets._extended: the capped gradient method of a learned feedforward
    learned = dict(learning_rate=0.05, step_cap=0.3, smoothing=0.0, log_learning_rate=0.2,
                   n_starts=4, start_step_scales=(1.0, 4.0, 0.4))  # fmt: skip
    assert all(getattr(ext, k) == v for k, v in learned.items())
    same = {k: getattr(base, k) for k in ("tune_duration", *learned)}
    assert dataclasses.replace(ext, **same) == base
    assert preset("smc+pva").tune_duration == preset("smc").tune_duration
    with pytest.raises(ValueError, match="no tuning preset"):
        preset("nope+pva")
    with pytest.raises(ValueError, match="no tuning preset"):
        preset("nope")


def test_random_starts_vary_the_log_gains_and_keep_every_linear_leaf_at_its_start():
    # tuning.phases.initial_theta: start 0 is the thesis' gains; starts 1-3 move each log-scale
    # gain by a factor in [1/spread, spread] and leave the feedforward (linear leaves) as start 0.
    space = make_space(EXT, TRAJ, band=100.0)
    p = Problem(space, TRAJ, make_layout(1, 4, 0), duration=0.3)
    theta = initial_theta(p, seed=3, spread=3.0)
    log = np.repeat([s == "log" for s in space.scales], space.sizes)
    assert 0 < log.sum() < space.size  # both kinds present
    start = np.clip(p.thesis_theta()[0], space.log_lo, space.log_hi)
    np.testing.assert_array_equal(theta[0], start)
    np.testing.assert_array_equal(theta[1:, ~log], np.broadcast_to(start[~log], (3, (~log).sum())))
    moved = np.abs(theta[1:, log] - start[log])
    assert np.all(moved <= np.log(3.0) + 1e-12) and np.all(moved.max(axis=1) > 0.1)


def test_start_step_scales_reach_the_gradient_phase_per_member():
    # Only linear leaves tuned (the NPID's feedforward): all three starts begin at the same
    # point, so their first steps (same gradient, same Adam step) differ by the starts' factors
    # alone, cycled over the starts: 1, 3, 1.
    fields = ("ff.k_v", "ff.k_a")
    space = make_space("npid+pva", TRAJ, band=100.0, fields=fields)
    p = Problem(space, TRAJ, make_layout(1, 3, 0), duration=0.3, substeps=1)
    cfg = TuneConfig(steps=2, n_starts=3, smoothing=0.0, learning_rate=0.05,
                     start_step_scales=(1.0, 3.0))  # fmt: skip
    ph = Gradient(p, cfg)
    s0 = ph.init(None)
    s1, _ = ph.advance(s0, 1)
    step = np.asarray(s1.carry.theta) - np.asarray(s0.carry.theta)
    np.testing.assert_array_equal(s0.carry.theta[0], s0.carry.theta[1])
    assert np.all(np.abs(step[0]) > 1e-3)
    np.testing.assert_allclose(step[1], 3.0 * step[0], rtol=1e-9)
    np.testing.assert_allclose(step[2], step[0], rtol=1e-9)


def test_cli_names():
    assert parse_controllers("pid, npid@y4+spline8+pva") == ["pid", "npid@y4+pva+spline8"]
    assert parse_controllers("gpi") == ["gpi"]
    assert extended_names(["pid", "npid"], "pva,spline:8", "y:4s") == [
        "pid@y4s+pva+spline8",
        "npid@y4s+pva+spline8",
    ]
    assert extended_names(["pid"], None, None) == ["pid"]
    for args in (("bad:3", None), ("pva", "x:4"), (None, "y:1")):
        with pytest.raises(CLIError):
            extended_names(["pid"], *args)
    with pytest.raises(CLIError, match="nope"):
        parse_controllers("pid,nope")
    with pytest.raises(CLIError, match="twice"):
        parse_controllers("npid+pva,npid+pva")


def test_short_robust_autotune_of_a_learned_feedforward_improves_on_its_start():
    cfg = TuneConfig(
        method="hybrid", cma_generations=2, steps=3, n_starts=1, learning_rate=0.2, band=100.0,
        duration=0.5, substeps=1, report_substeps=1, ensemble=2, eval_every=1,
    )  # fmt: skip
    res = autotune("pid+spline8", TRAJ, mode="per_trajectory", config=cfg)
    g = res.per_trajectory["yd1"]
    assert isinstance(g, FeedforwardGains) and g.ff.spline.shape == (8,)
    assert g.ff.t_end == pytest.approx(0.5)  # the spline spans the tuned run
    assert res.fields[-1] == "ff.spline"
    assert res.rmse_per_trajectory["yd1"] < 0.99 * res.rmse_thesis["yd1"]
    assert {r["phase"] for r in res.history} == {"cmaes", "gradient"}
