"""The tuner: gradients vs central differences, recovery of a known optimum, compile once, NaN
safety, box projection, determinism, the preset default, and resume in every phase. Short
horizons keep it fast; the autotune calls share one problem shape (TRAJS, 0.3 s, 2 starts) so
that they share compiled programs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import pneujax
from pneujax import programs, simulate, thesis_gains
from pneujax.controllers import reference_gains
from pneujax.status import RESULTS
from tuning import TuneConfig, autotune, make_space
from tuning.autotune import best_summary, state_template
from tuning.checkpoint import load_state, save_state
from tuning.driver import TuneState
from tuning.objective import Problem, make_layout
from tuning.phases import (
    MAX_STEPS,
    Explore,
    Gradient,
    init_carry,
    initial_theta,
    make_optimizer,
    steps_fn,
    update_fn,
)
from tuning.rollback import rollback_nonfinite

TRAJS = ("yd1", "yd3")
DUR = 0.6


@pytest.fixture(scope="module")
def pid_problem():
    space = make_space("pid", TRAJS, band=10.0)
    layout = make_layout(len(TRAJS), n_per=1, n_shared=1)
    return Problem(space, TRAJS, layout, duration=DUR, substeps=1)


def test_layout_members_and_weights():
    lay = make_layout(3, n_per=2, n_shared=1)
    assert lay.n_members == 7
    np.testing.assert_array_equal(lay.sim_member, [0, 1, 2, 3, 4, 5, 6, 6, 6])
    np.testing.assert_array_equal(lay.sim_traj, [0, 1, 2, 0, 1, 2, 0, 1, 2])
    np.testing.assert_allclose(lay.sim_weight[-3:], 1 / 3)
    # The layout owns the indexing: member r*n_traj + j is start r on trajectory j.
    assert lay.per_trajectory_members(1).tolist() == [1, 4]
    assert lay.shared_members().tolist() == [6]
    assert lay.sims_of(6).tolist() == [6, 7, 8]
    loss = np.asarray(lay.member_loss(np.arange(1.0, 10.0), np.array([1.0, 2.0, 4.0])))
    np.testing.assert_allclose(loss, [1, 1, 0.75, 4, 2.5, 1.5, (7 + 4 + 2.25) / 3])


def test_member_loss_is_normalised_rmse_of_independent_simulations(pid_problem):
    p = pid_problem
    theta = jnp.asarray(np.vstack([p.thesis_theta(), p.thesis_theta().mean(0)]))
    loss, _, rmse = p.value_and_grad(theta, 0.0)
    # Per-trajectory members at the thesis gains have loss exactly 1 (normalised by themselves).
    np.testing.assert_allclose(np.asarray(loss)[:2], 1.0, rtol=1e-12)
    # Each simulation equals an independent pneujax.simulate run with the same gains.
    g = thesis_gains("pid", "yd3")
    direct = simulate("pid", g, "yd3", duration=DUR, substeps=1).rmse
    np.testing.assert_allclose(float(rmse[1]), float(direct), rtol=1e-10)


@pytest.mark.parametrize("grad_method", ["reverse", "forward"])
def test_gradient_agrees_with_central_differences(grad_method):
    space = make_space("pid", TRAJS, band=10.0)
    layout = make_layout(len(TRAJS), n_per=1, n_shared=1)
    p = Problem(space, TRAJS, layout, duration=DUR, substeps=1, grad_method=grad_method)
    theta = np.vstack([p.thesis_theta(), p.thesis_theta().mean(0)]) + 0.1
    smoothing = 0.5  # smooth surrogate: the loss is differentiable, FD is meaningful
    _, g, _ = p.value_and_grad(jnp.asarray(theta), smoothing)
    g = np.asarray(g)
    h = 1e-5
    for m in range(layout.n_members):
        for k in range(len(space.fields)):
            tp, tm = theta.copy(), theta.copy()
            tp[m, k] += h
            tm[m, k] -= h
            lp = float(p.value_and_grad(jnp.asarray(tp), smoothing)[0][m])
            lm = float(p.value_and_grad(jnp.asarray(tm), smoothing)[0][m])
            fd = (lp - lm) / (2 * h)
            assert g[m, k] == pytest.approx(fd, rel=2e-4, abs=1e-8), (m, k, g[m, k], fd)


def test_recovers_the_optimum_of_a_one_gain_problem_found_by_grid_search():
    # Only kp is tuned on y_d3 (fine sine) over 1 s; its optimum is found independently by a
    # dense grid of exact simulations, and the tuner (from the thesis' kp = 65) must reach it.
    dur = 1.0
    kp = np.geomspace(5.0, 300.0, 121)
    base = thesis_gains("pid", "yd3")
    batch = base._replace(
        kp=jnp.asarray(kp),
        ki=jnp.full(kp.shape, base.ki),
        kd=jnp.full(kp.shape, base.kd),
        tau_d=jnp.zeros(kp.shape),
        u_max=jnp.full(kp.shape, 5.0),
    )
    grid = np.asarray(jax.vmap(lambda g: simulate("pid", g, "yd3", duration=dur).rmse)(batch))
    i = int(np.argmin(grid))
    assert 0 < i < len(kp) - 1  # an interior optimum
    res = autotune(
        "pid",
        ["yd3"],
        mode="per_trajectory",
        config=TuneConfig(),
        fields=["kp"],
        steps=40,
        learning_rate=0.1,
        n_starts=1,
        duration=dur,
        smoothing=0.0,
        bounds={"kp": (5.0, 300.0)},
        reseed_at=0.0,
    )
    got = res.per_trajectory["yd3"].kp
    assert kp[i - 2] <= got <= kp[i + 2], (got, kp[i])
    assert res.rmse_per_trajectory["yd3"] <= grid[i] * 1.01


def _box(p):
    return (p.space.log_lo, p.space.log_hi)


def test_jitted_update_does_not_recompile(pid_problem):
    tx = make_optimizer(0.05)
    update = update_fn(pid_problem.spec, 0.05)
    assert update_fn(pid_problem.spec, 0.05) is update  # cached on the static spec
    theta = jnp.asarray(np.vstack([pid_problem.thesis_theta(), pid_problem.thesis_theta().mean(0)]))
    carry, _ = update(init_carry(tx, theta), jnp.asarray(0.1), pid_problem.data, _box(pid_problem))
    n = update._cache_size()
    carry, info = update(carry, jnp.asarray(0.0), pid_problem.data, _box(pid_problem))
    jax.block_until_ready(carry)
    assert update._cache_size() == n == 1


def test_nan_loss_is_rejected_reverted_and_counted(pid_problem):
    p = pid_problem
    theta = np.vstack([p.thesis_theta(), p.thesis_theta().mean(0)])
    good_theta = theta - 0.05
    # A NaN normaliser on y_d3: its per-trajectory member 1 and the shared member 2 (which sees
    # y_d3 too) get a NaN loss and gradient; member 0 (y_d1) does not.
    data = (*p.data[:4], np.array([p.thesis_rmse[0], np.nan]), p.data[5])
    tx = make_optimizer(0.05)
    carry = init_carry(tx, jnp.asarray(theta))
    carry = carry._replace(opt_state=carry.opt_state._replace(good_params=jnp.asarray(good_theta)))
    new, info = update_fn(p.spec, 0.05)(carry, jnp.asarray(0.0), data, _box(p))
    ok, theta_new = np.asarray(info["ok"]), np.asarray(new.theta)
    assert ok.tolist() == [True, False, False]
    # The bad members go back to their last finite point, with half the step; no NaN anywhere.
    np.testing.assert_allclose(theta_new[1:], good_theta[1:], rtol=0, atol=1e-14)
    assert np.asarray(new.opt_state.scale).tolist() == [1.0, 0.5, 0.5]
    assert np.asarray(new.nan_count).tolist() == [0, 1, 1]
    finite = new._replace(best_loss=np.asarray(new.best_loss)[0])  # the others: no best yet
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(finite))
    assert np.asarray(new.best_loss)[1:].tolist() == [np.inf, np.inf]
    # The good member moved, and its exact (smoothing 0) loss became its best.
    assert not np.allclose(theta_new[0], theta[0])
    assert float(new.best_loss[0]) == float(info["loss"][0])


def test_rollback_is_per_member_unlike_optax_apply_if_finite():
    # One NaN row: optax.apply_if_finite skips every member's step; the rollback only member 1's.
    params = jnp.ones((3, 2))
    grads = jnp.array([[1.0, 1.0], [jnp.nan, 1.0], [1.0, -1.0]])
    skip = optax.apply_if_finite(optax.sgd(0.1), max_consecutive_errors=5)
    u_skip, _ = skip.update(grads, skip.init(params), params)
    assert np.all(np.asarray(u_skip) == 0.0)
    tx = rollback_nonfinite(optax.sgd(0.1))
    u, st = tx.update(grads, tx.init(params), params, value=jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(u), [[-0.1, -0.1], [0.0, 0.0], [-0.1, 0.1]])
    assert np.asarray(st.scale).tolist() == [1.0, 0.5, 1.0]
    # A NaN loss with finite gradients is caught too.
    _, st = tx.update(jnp.ones((3, 2)), tx.init(params), params, value=jnp.array([0, jnp.nan, 0]))
    assert np.asarray(st.scale).tolist() == [1.0, 0.5, 1.0]


def test_autotune_survives_unstable_starts_and_stays_in_the_box():
    # Wide random starts for the cascade NPID (1000x): the result must be finite and inside the
    # box, and never worse than the thesis' gains.
    cfg = TuneConfig(
        steps=4,
        n_starts=3,
        duration=0.3,
        band=1000.0,
        start_spread=1000.0,
        eval_every=2,
        reseed_at=0.0,
        seed=3,
    )
    res = autotune("npid", ["yd1"], mode="per_trajectory", config=cfg)
    # Since the controllers bound their internal states (issue 11), these starts no longer
    # overflow to NaN (they did before); the rejection path itself is tested with a poisoned
    # loss in test_nan_loss_is_rejected_reverted_and_counted.
    assert res.nan_events == sum(h["nan_events"] for h in res.history)
    space = make_space("npid", ["yd1"], band=1000.0)
    vals = space.values(res.per_trajectory["yd1"])
    assert np.all(np.isfinite(vals))
    assert np.all(vals >= space.lo * (1 - 1e-12)) and np.all(vals <= space.hi * (1 + 1e-12))
    assert np.isfinite(res.rmse_per_trajectory["yd1"])
    assert res.rmse_per_trajectory["yd1"] <= res.rmse_thesis["yd1"]


def test_same_seed_same_result_and_resume_equals_uninterrupted(tmp_path):
    kw = dict(mode="both", steps=6, n_starts=2, duration=0.3, eval_every=2, seed=7)
    cfg = TuneConfig(**{k: v for k, v in kw.items() if k != "mode"})
    a = autotune("pid", TRAJS, config=cfg)
    key = {"test": "resume"}
    path = tmp_path / "pid.npz"

    def keep(s):  # the state after the first dispatch (steps 1-2 of 6: the reseed is before
        # step 3), through the data-only checkpoint file
        if len(s.history) == 2:
            save_state(path, s, key)

    b = autotune("pid", TRAJS, config=cfg, on_state=keep)
    assert a.per_trajectory == b.per_trajectory and a.shared == b.shared
    template = state_template("pid", TRAJS, "both", cfg)
    resumed = autotune("pid", TRAJS, config=cfg, resume=load_state(path, key, template))
    assert resumed.steps_done == 6 and resumed.status == RESULTS.successful
    assert resumed.per_trajectory == a.per_trajectory and resumed.shared == a.shared


def _grad_phase(**kw):
    """The gradient phase of an autotune call of this file's shapes (TRAJS, 0.3 s, 2 starts,
    both modes: their programs are shared)."""
    cfg = TuneConfig(n_starts=2, duration=0.3, **kw)
    space = make_space("pid", TRAJS, cfg.band)
    return Gradient(Problem.from_config(space, TRAJS, make_layout(2, 2, 2), cfg), cfg)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_a_run_gives_the_same_bits_whatever_its_dispatch_split(tmp_path):
    # 8 steps, 5 smoothed: exact evaluations (inside the program) before steps 0, 1 and 3, the
    # reseed (on the host) before step 3, so the phase's own dispatches (limited to the count,
    # as the driver does) are steps 0-2 | 3-7.
    ph = _grad_phase(steps=8, eval_every=2, seed=7)

    def run(s, limit):
        recs, spans = [], []
        while ph.done(s) < ph.count:
            s, r = ph.advance(s, min(limit or ph.count, ph.count - ph.done(s)))
            recs, spans = recs + r, spans + [len(r)]
        return s, recs, spans

    whole, recs, spans = run(ph.init(None), None)
    assert spans == [3, 5]
    single, recs_1, spans_1 = run(ph.init(None), 1)
    assert spans_1 == [1] * 8
    assert _leaves_equal(whole, single) and recs == recs_1
    # Stopped inside the last dispatch (after step 5 of 8), through a checkpoint file, resumed.
    s, head = ph.init(None), []
    while ph.done(s) < 6:
        s, r = ph.advance(s, 1)
        head += r
    key = {"test": "split"}
    save_state(tmp_path / "g.npz", TuneState(0, (s,), head), key)
    back = load_state(tmp_path / "g.npz", key, TuneState(0, (ph.template(),), []))
    rest, tail, spans_r = run(back.states[0], None)
    assert spans_r == [2]
    assert _leaves_equal(ph.finish(rest), ph.finish(whole)) and back.history + tail == recs
    assert any(r["restarts"] for r in recs)  # the reseed is part of what was compared


def test_one_steps_program_serves_every_learning_rate_and_step_count():
    ph = _grad_phase(steps=2)
    # the phase's own method (its cap groups too): the program the autotune calls of this file
    # build, not another one of the same computation
    p, fn = ph.problem, steps_fn(ph.problem.spec, ph.method)
    theta = initial_theta(p, seed=0)
    n_m = theta.shape[0]
    none = (np.arange(n_m), np.zeros(n_m, bool), np.zeros(n_m))
    sizes = set()
    for lr, n, eps0 in ((0.05, 1, 0.2), (0.2, 1, 0.0), (0.2, 3, 0.0)):
        eps = np.zeros(MAX_STEPS)
        eps[0] = eps0  # smoothed: the step's loss is not exact; an exact evaluation before it
        carry = jax.device_get(
            init_carry(make_optimizer(ph.method._replace(learning_rate=lr)), theta)
        )
        new, info = fn(carry, np.asarray(n, np.int64), eps, eps > 0, none, p.data, ph.box)
        sizes.add(fn._cache_size())
        if eps0 > 0:  # a smoothed step leaves the best (inf) alone; the exact evaluation
            # before it sets it, to what the forward metrics program gives
            np.testing.assert_allclose(np.asarray(info["best"])[0], p.exact_loss(theta), rtol=1e-10)
        assert np.isfinite(np.asarray(info["loss"])[:n]).all()
        assert np.isnan(np.asarray(info["loss"])[n:]).all()  # the steps past n are skipped
        assert int(new.opt_state.inner.inner_state[0].count) == n
        if n == 1:  # Adam's first step is lr·g/(|g| + 1e-8): lr per gain, off the box
            d = np.abs(np.asarray(new.theta) - theta)
            free = (np.asarray(new.theta) > p.space.log_lo) & (
                np.asarray(new.theta) < p.space.log_hi
            )
            np.testing.assert_allclose(d[free], lr, rtol=1e-4)
    assert sizes == {1}


def test_bad_configuration_names_the_value():
    with pytest.raises(ValueError, match="steps"):
        autotune("pid", TRAJS, steps=0)
    with pytest.raises(ValueError, match="unknown controller 'lqr'"):
        autotune("lqr", TRAJS)
    with pytest.raises(ValueError, match="yd9"):
        autotune("pid", ["yd9"])
    with pytest.raises(ValueError, match="mode"):
        autotune("pid", TRAJS, mode="sometimes")
    with pytest.raises(ValueError, match="cannot tune"):
        make_space("pid", TRAJS, fields=["kq"])


def test_chatter_metric_matches_the_simulated_command_and_enters_the_loss():
    from tuning.metrics import loss_terms

    # The "notes" SMC reading (docs/thesis_reading.md, "SMC table reading"): the default
    # ("swapped") SMC chatters chaotically, so two XLA programs (traces vs accumulator) part
    # ways at round-off level after a few hundred samples.
    g = thesis_gains("smc", "yd3", smc_reading="notes")
    res = simulate("smc", g, "yd3", duration=DUR, substeps=1)
    u = np.asarray(res.u)
    want = np.sqrt(np.mean(np.diff(u) ** 2))
    ref, y0 = pneujax.reference_arrays("yd3", duration=DUR)
    from pneujax import PlantParams

    r, du = loss_terms("smc", g, ref, y0, PlantParams(), substeps=1)
    assert float(du) == pytest.approx(want, rel=1e-12) and want > 0
    assert float(r) == pytest.approx(float(res.rmse), rel=1e-12)
    # With weight w, members at the thesis' gains have loss 1 + w; the gradient matches FD.
    space = make_space("smc", ["yd3"], band=10.0)
    p = Problem(space, ["yd3"], make_layout(1, 1, 0), duration=DUR, substeps=1, chatter_weight=0.5)
    loss, grad, _ = p.value_and_grad(jnp.asarray(p.thesis_theta()), 0.0)
    assert float(loss[0]) == pytest.approx(1.5, rel=1e-12)
    theta = p.thesis_theta() + 0.05
    _, g_ad, _ = p.value_and_grad(jnp.asarray(theta), 0.5)
    h = 1e-5
    for k in range(3):
        tp, tm = theta.copy(), theta.copy()
        tp[0, k] += h
        tm[0, k] -= h
        fd = (
            float(p.value_and_grad(jnp.asarray(tp), 0.5)[0][0])
            - float(p.value_and_grad(jnp.asarray(tm), 0.5)[0][0])
        ) / (2 * h)
        assert float(g_ad[0, k]) == pytest.approx(fd, rel=1e-3, abs=1e-8), (k, g_ad[0, k], fd)


def test_cmaes_and_hybrid_methods_and_time_budget():
    kw = dict(mode="both", config=TuneConfig(), steps=2, n_starts=2, duration=0.3, seed=3)
    kw["cma_generations"] = 3
    c = autotune("pid", TRAJS, method="cmaes", **kw)
    assert c.steps_done == 3 and len(c.history) == 3 and c.status == RESULTS.successful
    h = autotune("pid", TRAJS, method="hybrid", **kw)
    # Every record has one entry per member (CMA-ES records widened to the two starts), and
    # the steps are numbered through both phases: what the progress line and plots read.
    assert {len(rec["best"]) for rec in h.history} == {6}
    assert [rec["step"] for rec in h.history] == list(range(1, 6))
    for rec in h.history:
        assert np.isfinite(best_summary(rec["best"], 2, h.n_per, h.n_shared)).all()
    # The hybrid's CMA-ES phase is the same run (same seed, same generations); its best is one
    # of the gradient's starts, so the hybrid is never worse than CMA-ES alone.
    for t in TRAJS:
        assert c.rmse_per_trajectory[t] <= c.rmse_thesis[t]
        assert h.rmse_per_trajectory[t] <= c.rmse_per_trajectory[t] * (1 + 1e-9)
    # A budget that is already spent: no step is taken, the start's gains are returned (not
    # simulated when even the set-up did not fit in it, tests/test_budget.py).
    g = autotune(
        "pid", TRAJS, mode="per_trajectory", config=TuneConfig(), steps=5, n_starts=1,
        duration=0.3, time_budget=1e-3,
    )  # fmt: skip
    assert g.steps_done == 0 and g.status == RESULTS.time_budget
    for t in TRAJS:  # the thesis' gains (through exp(log(gain)) if simulated: to rounding)
        got, want = (jax.tree_util.tree_leaves(x) for x in (g.per_trajectory[t],
                                                            reference_gains("pid", t)))  # fmt: skip
        assert got == pytest.approx(want, rel=1e-12)
        if g.note:
            assert np.isnan(g.rmse_per_trajectory[t])
        else:
            assert g.rmse_per_trajectory[t] == pytest.approx(g.rmse_thesis[t], rel=1e-12)
    with pytest.raises(ValueError, match="method"):
        autotune("pid", TRAJS, method="annealing")
    with pytest.raises(ValueError, match="time_budget"):
        autotune("pid", TRAJS, time_budget=-1.0)


def test_tune_duration_searches_a_prefix_and_reports_the_whole_run():
    # The search's shapes are those of the other autotune calls here (TRAJS, 0.3 s, 2 starts,
    # both modes): only the 0.6 s report is a program of its own.
    kw = dict(mode="both", steps=2, n_starts=2, seed=1, duration=0.6)
    res = autotune("pid", TRAJS, config=TuneConfig(), tune_duration=0.3, **kw)
    # Reported numbers are over the whole 0.6 s run, computed here independently by simulate.
    for gains, reported in (
        (res.per_trajectory["yd3"], res.rmse_per_trajectory["yd3"]),
        (thesis_gains("pid", "yd3"), res.rmse_thesis["yd3"]),
    ):
        whole = float(simulate("pid", gains, "yd3", duration=0.6).rmse)
        prefix = float(simulate("pid", gains, "yd3", duration=0.3).rmse)
        assert reported == pytest.approx(whole, rel=1e-9)
        assert abs(whole - prefix) > 1e-3 * whole  # the two horizons are distinguishable


def test_random_starts_keep_the_best_point_of_each_member_and_its_true_loss():
    space = make_space("pid", TRAJS, band=10.0)
    pop = Problem(space, TRAJS, make_layout(2, 3, 3), duration=DUR, substeps=1)
    one = Problem(space, TRAJS, make_layout(2, 1, 1), duration=DUR, substeps=1)
    center = np.vstack([one.thesis_theta(), one.thesis_theta().mean(0)])
    phase = Explore(pop, 7, seed=4, n_members=3)
    assert phase.count == 3  # ceil(7 / 3) batches of the population size
    s = phase.init(None)
    np.testing.assert_array_equal(s.best_theta, center)  # the thesis' gains are the start
    for _ in range(phase.count):
        s, rec = phase.step(s)
    theta, loss = phase.best(s)
    assert int(s.done) == 3 and rec["best"] == loss.tolist()
    assert np.all((theta >= space.log_lo) & (theta <= space.log_hi))
    start = np.asarray(one.exact_loss(center))
    assert np.all(loss <= start)  # the centre is one of the points
    # The kept loss is the true loss of the kept point, evaluated independently.
    np.testing.assert_allclose(np.asarray(one.exact_loss(theta)), loss, rtol=1e-9)
    assert np.any(loss < start)  # 3-7 random points in a 10x box beat the thesis somewhere


# The resume tests: one short hybrid run with every phase (2 explore batches, 3 CMA-ES
# generations, 3 gradient steps: records 1-2, 3-5, 6-8; the gradient's dispatches are steps 1
# and 2-3, since the reseed falls before step 2).
HYBRID = TuneConfig(
    method="hybrid", n_starts=2, steps=3, cma_generations=3, explore_samples=14, duration=0.3,
    eval_every=2, seed=5,
)  # fmt: skip


@pytest.fixture(scope="module")
def hybrid_run():
    return autotune("pid", TRAJS, config=HYBRID)


def test_a_second_identical_call_compiles_nothing(hybrid_run):
    import logging

    class Count(logging.Handler):
        lines: list = []

        def emit(self, record):
            if "ompil" in record.getMessage():
                self.lines.append(record.getMessage())

    handler, log = Count(), logging.getLogger("jax")
    log.addHandler(handler)
    try:
        with jax.log_compiles(True), programs.recording() as rec:
            again = autotune("pid", TRAJS, config=HYBRID)
    finally:
        log.removeHandler(handler)
    assert rec.records == [] and handler.lines == [], handler.lines[:3]
    # ... and gives the same gains, history and status, bit for bit.
    assert again.per_trajectory == hybrid_run.per_trajectory and again.shared == hybrid_run.shared
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in again.history]
    assert strip == [{k: v for k, v in r.items() if k != "seconds"} for r in hybrid_run.history]
    # Progress counts within each phase, never past the phase's own count.
    assert [(r["phase"], r["phase_step"], r["phase_steps"]) for r in again.history] == [
        *[("explore", i, 2) for i in (1, 2)],
        *[("cmaes", i, 3) for i in (1, 2, 3)],
        *[("gradient", i, 3) for i in (1, 2, 3)],
    ]
    assert 0 < again.wall_s and again.status == RESULTS.successful


@pytest.mark.parametrize("stop_at", [1, 4, 6])  # in the explore, CMA-ES and gradient phases
def test_interrupt_in_any_phase_then_resume_gives_the_uninterrupted_gains(
    tmp_path, hybrid_run, stop_at
):
    key, path = {"test": stop_at}, tmp_path / "ckpt.npz"

    def ctrl_c(rec):
        if rec["step"] == stop_at:
            raise KeyboardInterrupt

    cut = autotune(
        "pid", TRAJS, config=HYBRID, callback=ctrl_c, on_state=lambda s: save_state(path, s, key)
    )
    assert cut.status == RESULTS.interrupted and cut.steps_done == stop_at
    for t in TRAJS:  # the best so far is kept, never worse than the thesis' gains
        assert cut.rmse_per_trajectory[t] <= cut.rmse_thesis[t]
    state = load_state(path, key, state_template("pid", TRAJS, "both", HYBRID))
    done = autotune("pid", TRAJS, config=HYBRID, resume=state)
    assert done.status == RESULTS.successful and done.steps_done == hybrid_run.steps_done
    assert done.per_trajectory == hybrid_run.per_trajectory and done.shared == hybrid_run.shared
    assert done.rmse_per_trajectory == hybrid_run.rmse_per_trajectory
    assert [r["best"] for r in done.history] == [r["best"] for r in hybrid_run.history]


def test_the_library_default_is_the_preset(monkeypatch):
    import tuning.presets

    asked = []
    real = tuning.presets.preset

    def spy(controller, robust=True):
        asked.append(controller)
        return real(controller, robust)

    monkeypatch.setattr(tuning.presets, "preset", spy)
    with pytest.raises(ValueError, match="steps"):  # the preset, then the bad override
        autotune("smc", TRAJS, steps=0)
    assert asked == ["smc"]
    assert tuning.presets.preset("smc").method == "hybrid" != TuneConfig().method


def test_member_axes_are_found_from_the_optimiser_not_guessed_from_shapes():
    from tuning.rollback import member_axes

    # 2 members of 2 gains: a (2,)-leaf without a member axis cannot be told by its shape alone.
    def init(params):
        return (optax.adam(0.1).init(params), jnp.zeros(params.shape[1]))

    tx = optax.GradientTransformation(init, lambda u, s, p=None: (u, s))
    axes = member_axes(tx, jnp.zeros((2, 2)))
    adam_axes, extra = axes
    assert (adam_axes[0].count, adam_axes[0].mu, adam_axes[0].nu, extra) == (
        False,
        True,
        True,
        False,
    )
