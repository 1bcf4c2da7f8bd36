"""Closed-loop simulation: timing, loop equivalence, vmap, gradients, failure flags, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pneujax as pj
from pneujax import (
    STATUS_NONFINITE,
    STATUS_OK,
    reference_arrays,
    rollout,
    stack_references,
    tracking_rmse,
)

TRAJ = pj.THESIS_TRAJECTORIES
NAMES = ("pid", "smc", "npid")
P = pj.PlantParams()
DT = pj.TS


def stacked_gains(name, trajectories=TRAJ):
    gs = [pj.thesis_gains(name, t) for t in trajectories]
    return jax.tree.map(lambda *a: jnp.asarray(a, dtype=jnp.float64), *gs)


def as_f64(gains):
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.float64), gains)


def test_result_fields_and_start_at_rest():
    r = pj.simulate("pid", pj.thesis_gains("pid", "yd5"), "yd5", duration=0.3)
    n = int(round(0.3 / DT))
    for f in ("t", "y", "y_d", "u", "p1", "p2", "x_f", "y_hat", "z", "v"):
        assert getattr(r, f).shape == (n,), f
    np.testing.assert_allclose(r.t, np.arange(n) * DT)
    x0 = pj.rest_state(0.10, P)
    assert (float(r.y[0]), float(r.v[0]), float(r.p1[0]), float(r.p2[0])) == tuple(
        float(v) for v in x0
    )
    assert float(r.x_f[0]) == pytest.approx(0.0, abs=1e-9)  # force balance
    assert int(r.status) == STATUS_OK and bool(r.ok)
    np.testing.assert_array_equal(r.y_hat, r.y)  # no observer: ŷ = y, z = 0
    np.testing.assert_array_equal(r.z, 0.0)
    assert float(r.rmse) == pytest.approx(float(pj.rmse(r.y, r.y_d)), rel=1e-12)
    assert float(r.rmse_mm) == pytest.approx(1e3 * float(r.rmse))
    np.testing.assert_allclose(r.x_f, pj.piston_force(r.p1, r.p2, P), rtol=1e-12, atol=1e-9)
    assert float(jnp.max(jnp.abs(r.u))) <= 5.0


@pytest.mark.parametrize("name", NAMES)
def test_scan_equals_python_loop_with_zoh(name):
    """Sample k measures x(t_k), u_k is held over [t_k, t_k + dt): a plain loop gives the same."""
    ctrl = pj.get_controller(name)
    g = as_f64(pj.thesis_gains(name, "yd2"))
    samples, y0 = reference_arrays("yd2", DT, 0.03)
    r = rollout(name, g, samples, y0, P)
    x = pj.rest_state(y0, P)
    meas = jnp.stack([x[0], x[2], x[3]])
    state = ctrl.init(g, meas, samples[0], DT)
    for k in range(samples.shape[0]):
        meas = jnp.stack([x[0], x[2], x[3]])
        assert float(r.y[k]) == pytest.approx(float(x[0]), rel=1e-12, abs=1e-15)
        assert float(r.p1[k]) == pytest.approx(float(x[2]), rel=1e-12)
        if ctrl.y_hat is not None:
            assert float(r.y_hat[k]) == pytest.approx(float(state.y_hat), rel=1e-12)
        u, state = ctrl.step(g, state, meas, samples[k], DT, 0.0)
        assert float(r.u[k]) == pytest.approx(float(u), rel=1e-9, abs=1e-12)
        x = pj.advance(x, u, P, DT)


def test_tracking_rmse_equals_rollout_and_no_recompile():
    # 0.3 s, as the other runs of this file: the rollout is test_nonfinite_member_is_flagged's.
    samples, y0 = reference_arrays("yd1", DT, 0.3)
    g = as_f64(pj.thesis_gains("pid", "yd1"))
    r = rollout("pid", g, samples, y0, P)
    e = tracking_rmse("pid", g, samples, y0, P)
    assert float(e) == pytest.approx(float(r.rmse), rel=1e-12)
    n_cache = tracking_rmse.__wrapped__._cache_size()
    g2 = g._replace(kp=jnp.asarray(80.0))
    tracking_rmse("pid", g2, samples, y0, P, DT, 2, jnp.asarray(0.1))
    tracking_rmse("pid", g2, samples, y0, P, DT, 2, jnp.asarray(0.2))
    assert (
        tracking_rmse.__wrapped__._cache_size() == n_cache + 1
    )  # new smoothing values: no recompile


def test_integrator_keyword_reaches_every_entry_point():
    # ``integrator`` is a static argument of each jitted entry point: a misspelt static name
    # would make the string a traced argument (an error), and a dropped one would run ROS2.
    assert pj.INTEGRATORS == ("ros2", "rk4") and not hasattr(pj, "METHODS")
    samples, y0 = reference_arrays("yd1", DT, 0.3)
    g = as_f64(pj.thesis_gains("pid", "yd1"))
    kw = {"integrator": "rk4"}  # at the default 2 substeps: finite on this run, and the ROS2
    # run below, at the same substeps, is test_tracking_rmse_equals_rollout's program
    r = rollout("pid", g, samples, y0, P, **kw)
    # rel 1e-12: the same run; a ROS2 run's RMSE is 2e-5 off (relative)
    assert float(tracking_rmse("pid", g, samples, y0, P, **kw)) == pytest.approx(
        float(r.rmse), rel=1e-12
    )
    assert float(pj.tracking_metrics("pid", g, samples, y0, P, **kw).rmse) == pytest.approx(
        float(r.rmse), rel=1e-12
    )
    s = pj.simulate("pid", g, (samples, y0), P, **kw)
    np.testing.assert_array_equal(np.asarray(s.y), np.asarray(r.y))
    ros2 = rollout("pid", g, samples, y0, P)
    assert not np.array_equal(np.asarray(ros2.p1), np.asarray(r.p1))  # another integrator ran


def test_public_names_are_functions_of_pneujax_not_module_attributes():
    # diffrax's layout: a private module, public names re-exported; ``pneujax.simulate`` is only
    # the function (no attributes glued on), the module is ``pneujax._simulate``.
    import pneujax._simulate as mod

    assert pj.simulate is mod.simulate and pj.rollout is mod.rollout
    assert not hasattr(pj.simulate, "rollout") and not hasattr(pj.simulate, "tracking_rmse")
    assert pj.TS == 1.5e-3  # App. A, one home: pneujax._timing


@pytest.mark.parametrize("name", NAMES)
def test_vmap_gains_by_references_equals_loop(name):
    trajs = ("yd1", "yd4", "yd6")
    # 0.3 s: the lone runs below are the programs of the other 0.3 s simulate calls.
    samples, y0s = stack_references(trajs, DT, duration=0.3)
    gains = stacked_gains(name, ("yd2", "yd5"))
    f = jax.vmap(  # gains outer, references inner
        jax.vmap(lambda g, s, y0: tracking_rmse(name, g, s, y0, P), in_axes=(None, 0, 0)),
        in_axes=(0, None, None),
    )
    batch = f(gains, samples, y0s)
    assert batch.shape == (2, 3)
    for i, gt in enumerate(("yd2", "yd5")):
        for j, tr in enumerate(trajs):
            one = pj.simulate(name, pj.thesis_gains(name, gt), tr, duration=0.3)
            assert float(batch[i, j]) == pytest.approx(float(one.rmse), rel=1e-10)


def test_vmap_simulate_over_references_and_plant_params():
    # One batched program: the references (passed as arrays) and a plant parameter vary
    # together along one vmapped axis; every member equals its own lone run (by name).
    trajs = ("yd1", "yd5", "yd5")
    samples, y0s = stack_references(trajs, DT, duration=0.3)
    g = pj.thesis_gains("npid", "yd1")
    ps = jnp.asarray([2.5e5, 3.01325e5, 4e5])
    params = pj.PlantParams(ps=ps)
    axes = jax.tree.map(lambda leaf: 0 if jnp.ndim(leaf) else None, params)
    out = jax.vmap(lambda s, y0, p: pj.simulate("npid", g, (s, y0), p), in_axes=(0, 0, axes))(
        samples, y0s, params
    )
    assert out.y.shape == (3, 200) and out.status.shape == (3,)
    for i, (tr, v) in enumerate(zip(trajs, ps, strict=True)):
        one = pj.simulate("npid", g, tr, pj.PlantParams(ps=float(v)), duration=0.3)
        np.testing.assert_allclose(out.y[i], one.y, rtol=1e-10)
        assert float(out.rmse[i]) == pytest.approx(float(one.rmse), rel=1e-10)


def test_nonfinite_member_is_flagged_not_fatal():
    samples, y0 = reference_arrays("yd1", DT, 0.3)
    good = as_f64(pj.thesis_gains("pid", "yd1"))
    gains = jax.tree.map(lambda a: jnp.stack([a, a]), good)
    gains = gains._replace(kp=jnp.asarray([65.0, jnp.nan]))
    res = jax.vmap(lambda g: rollout("pid", g, samples, y0, P))(gains)
    assert res.status.tolist() == [STATUS_OK, STATUS_NONFINITE]
    assert np.isfinite(float(res.rmse[0])) and np.isnan(float(res.rmse[1]))
    assert bool(jnp.all(jnp.isfinite(res.y[1])))  # state frozen at the last finite sample
    one = rollout("pid", good, samples, y0, P)
    assert float(res.rmse[0]) == pytest.approx(float(one.rmse), rel=1e-12)


def test_nonfinite_member_of_tracking_rmse_is_nan_and_leaves_the_others_exact():
    # tracking_rmse does not freeze a failed run (only rollout does, for its traces): the run's
    # RMSE is NaN, the others' values and gradients are those of their own runs.
    samples, y0 = reference_arrays("yd1", DT, 0.3)
    good = as_f64(pj.thesis_gains("pid", "yd1"))
    gains = jax.tree.map(lambda a: jnp.stack([a, a]), good)
    gains = gains._replace(kp=jnp.asarray([65.0, jnp.nan]))

    def batch(kp):
        g = gains._replace(kp=kp)
        return jax.vmap(lambda g: tracking_rmse("pid", g, samples, y0, P))(g)

    def one(kp):
        return tracking_rmse("pid", good._replace(kp=kp), samples, y0, P)

    @jax.jit  # the batch and the lone run in one program: one compilation instead of four
    def both(kp, kp_good):
        r, vjp = jax.vjp(batch, kp)
        (g,) = vjp(jnp.ones(2))
        return r, g, jax.value_and_grad(one)(kp_good)

    r, g, (r_one, g_one) = both(gains.kp, good.kp)
    assert np.isfinite(float(r[0])) and np.isnan(float(r[1]))
    assert float(r[0]) == pytest.approx(float(r_one), rel=1e-12)
    assert float(g[0]) == pytest.approx(float(g_one), rel=1e-10)


CD_CASES = {"pid": ("yd1", 0.0), "smc": ("yd3", 0.2), "npid": ("yd6", 0.2)}


@pytest.mark.parametrize("name", NAMES)
def test_grad_finite_for_every_gain_and_matches_central_differences(name):
    """jax.grad of the RMSE (1 s horizon) is finite for every gain of ``name`` on all six
    trajectories, and agrees with central differences where the loop is smooth (a PID case, and
    the smoothed SMC / NPID)."""
    samples, y0s = stack_references(TRAJ, DT, duration=1.0)
    gains = stacked_gains(name)

    def rmse(g, s, y0, smoothing):
        return tracking_rmse(name, g, s, y0, P, DT, 2, smoothing)

    axes = (0, 0, 0, None)
    # One program for the gradients and the differences' values (a second, forward-only
    # program would be another compilation).
    value_and_grad = jax.jit(jax.vmap(jax.value_and_grad(rmse), in_axes=axes))

    def grad(*args):
        return value_and_grad(*args)[1]

    def fwd(*args):
        return value_and_grad(*args)[0]

    gr = grad(gains, samples, y0s, 0.0)
    for field, value in zip(gains._fields, gr, strict=True):
        assert value.shape == (6,)
        assert bool(jnp.all(jnp.isfinite(value))), (name, field, value)
    for field in pj.get_controller(name).tunable:  # the tuned gains do move the RMSE
        assert bool(jnp.any(getattr(gr, field) != 0)), (name, field)

    traj, smoothing = CD_CASES[name]
    i = TRAJ.index(traj)
    rng = np.random.default_rng(0)
    tunable = pj.get_controller(name).tunable
    d = gains._replace(**{f: getattr(gains, f) * rng.uniform(0.5, 1.5) for f in tunable})
    d = d._replace(**{f: jnp.zeros(6) for f in gains._fields if f not in tunable})
    gs = grad(gains, samples, y0s, smoothing)
    exact = sum(float(a[i] * b[i]) for a, b in zip(gs, d, strict=True))
    h = 1e-6
    plus = fwd(jax.tree.map(lambda g, v: g + h * v, gains, d), samples, y0s, smoothing)
    minus = fwd(jax.tree.map(lambda g, v: g - h * v, gains, d), samples, y0s, smoothing)
    fd = (float(plus[i]) - float(minus[i])) / (2 * h)
    assert exact != 0.0
    assert exact == pytest.approx(fd, rel=2e-3)


def test_validation_errors():
    g = pj.thesis_gains("pid", "yd1")
    with pytest.raises(ValueError, match="unknown controller"):
        pj.simulate("lqr", g, "yd1")
    with pytest.raises(ValueError, match="takes PIDGains, got SMCGains"):
        pj.simulate("pid", pj.thesis_gains("smc", "yd1"), "yd1")
    with pytest.raises(ValueError, match="unknown trajectory"):
        pj.simulate("pid", g, "yd9")
    with pytest.raises(ValueError, match="smoothing"):
        pj.simulate("pid", g, "yd1", duration=0.1, smoothing=-1.0)
    with pytest.raises(ValueError, match="shape"):
        pj.simulate("pid", g, (jnp.zeros((10, 3)), 0.3))
    with pytest.raises(ValueError, match="key"):
        pj.simulate("pid", g, "yd1", duration=0.1, noise_std=(1e-6, 0.0, 0.0))
    with pytest.raises(ValueError, match="unknown integrator 'euler'"):
        pj.simulate("pid", g, "yd1", duration=0.1, integrator="euler")
    with pytest.raises(ValueError, match="different lengths"):
        stack_references(("yd1", pj.Reference("short", pj.REFERENCES["yd1"].fn, duration=1.0)))


def test_smc_behaviour_against_thesis_description():
    """The thesis (5.5-5.7): the SMC is slow, does not reach the square waves' final values, and
    its input chatters through the noisy ÿ in u_eq. In this noise-free model with the "notes"
    reading of Table 5.2 (docs/thesis_reading.md "SMC table reading"), it does not reach the final
    values either, and chattering appears as soon as the position measurement has noise (the PID
    and NPID stay smooth with the same noise).
    See experiments/chapter5.py for the full comparison."""
    half = int(2.5 / DT)
    for traj, final_gap in (("yd5", 0.02), ("yd6", 0.01)):
        g = pj.thesis_gains("smc", traj, smc_reading="notes")
        r = pj.simulate("smc", g, traj, duration=10.0)
        ends = np.arange(1, 5) * half - 2  # just before each switch
        assert np.all(np.abs(np.asarray(r.error)[ends]) > final_gap), traj
    key = jax.random.PRNGKey(0)
    noise = (2e-6, 100.0, 100.0)
    du = {}
    for name in NAMES:
        g = pj.thesis_gains(name, "yd1", smc_reading="notes")
        r = pj.simulate(name, g, "yd1", duration=2.0, noise_std=noise, key=key)
        du[name] = float(jnp.sqrt(jnp.mean(jnp.diff(r.u) ** 2)))
    assert du["smc"] > 20 * du["pid"] and du["smc"] > 20 * du["npid"]


def test_tracking_metrics_equal_the_rollout_traces_and_flag_a_bounded_controller():
    # 0.3 s on the file's plant P: the SMC rollout is the program of the lone runs of
    # test_vmap_gains_by_references_equals_loop[smc].
    s, y0 = pj.reference_arrays("yd1", duration=0.3)
    g = pj.thesis_gains("smc", "yd1")
    m = pj.tracking_metrics("smc", g, s, y0, P)
    r = pj.simulate("smc", g, (s, y0), P)  # simulate passes dt and smoothing: its program
    du = np.diff(np.asarray(r.u))
    assert float(m.rmse) == pytest.approx(float(r.rmse), rel=1e-12)
    assert float(m.du_rms) == pytest.approx(float(np.sqrt(np.mean(du * du))), rel=1e-10)
    assert float(r.du_rms) == pytest.approx(float(m.du_rms), rel=1e-10)
    assert int(m.status) == pj.STATUS_OK
    # A PID whose integral gain is absurd: its integral is held at the bound (finite run, flag 2).
    wild = pj.PIDGains(65.0, 1e7, 0.05)
    m = pj.tracking_metrics("pid", wild, s, y0, pj.PlantParams())
    assert np.isfinite(float(m.rmse)) and int(m.status) == pj.STATUS_BOUNDED
