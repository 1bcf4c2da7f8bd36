"""The checkpoint policy of the closed-loop scan (``Controller.checkpoint_policy``): speed only.

The NPID ships ``"rates"`` (the valve's conductance function and its derivatives stored per
call) and the PID ``"plant-rates"`` (the same, with only the plant step rematerialised) instead
of the old ``"valve"`` (the valve law's partials, the whole sample rematerialised): each
gradient must be the old policy's to rounding and agree with central differences, and the
forward run must give the old policy's bits.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pneujax as pj
from pneujax._simulate import CHECKPOINT_POLICIES, checkpoint_policy
from pneujax.controllers import get_controller

P = pj.PlantParams()
DURATION = 1.0
SHIPPED = {"npid": "rates", "pid": "plant-rates", "smc": "valve"}
CASES = {"npid": ("yd6", 0.2), "pid": ("yd1", 0.0)}
"""Trajectory and smoothing where the RMSE is smooth in the gains (tests/test_simulate.py)."""


def _loss_fn(ctrl, name):
    """RMSE (m) of ``ctrl`` on its case as a function of the log of its tunable gains."""
    traj, smoothing = CASES[name]
    base = pj.thesis_gains(name, traj)
    samples, y0 = pj.reference_arrays(traj, duration=DURATION)
    tunable = ctrl.tunable

    def loss(theta):
        g = base._replace(**{f: jnp.exp(theta[k]) for k, f in enumerate(tunable)})
        return pj.tracking_rmse(ctrl, g, samples, y0, P, smoothing=smoothing)

    theta0 = jnp.log(jnp.asarray([float(getattr(base, f)) for f in tunable]))
    return loss, theta0


def test_shipped_policies():
    for name, policy in SHIPPED.items():
        assert get_controller(name).checkpoint_policy == policy
    for name in CHECKPOINT_POLICIES:
        scope, _ = checkpoint_policy(name)  # each valid name has a policy
        assert scope == ("plant" if name.startswith("plant-") else "sample")


def test_unknown_policy_is_a_value_error():
    bad = get_controller("pid")._replace(checkpoint_policy="everything")
    with pytest.raises(ValueError, match="checkpoint_policy 'everything'"):
        pj.simulate(bad, pj.thesis_gains("pid", "yd1"), "yd1", duration=0.1)


@pytest.mark.parametrize("name", sorted(CASES))
def test_policy_leaves_the_forward_run_unchanged(name):
    """The policy only acts when the run is differentiated: the forward run gives the same
    bits under the shipped policy and under ``"valve"``."""
    traj, smoothing = CASES[name]
    g = pj.thesis_gains(name, traj)
    runs = [
        pj.simulate(
            get_controller(name)._replace(checkpoint_policy=policy), g, traj, P,
            duration=0.3, smoothing=smoothing,
        )
        for policy in (SHIPPED[name], "valve")
    ]  # fmt: skip
    for field in ("y", "u", "p1", "p2", "rmse"):
        np.testing.assert_array_equal(getattr(runs[0], field), getattr(runs[1], field))


@pytest.mark.parametrize("name", sorted(CASES))
def test_shipped_gradient_equals_valve_and_central_differences(name):
    """The value and gradient under the shipped policy equal those under the old ``"valve"``
    to rounding, and the gradient agrees with central differences (h = 1e-6 on the
    log-gains, along a random direction)."""
    ctrl = get_controller(name)
    loss_s, theta0 = _loss_fn(ctrl, name)
    loss_v, _ = _loss_fn(ctrl._replace(checkpoint_policy="valve"), name)
    vg_s = jax.jit(jax.value_and_grad(loss_s))
    vg_v = jax.jit(jax.value_and_grad(loss_v))
    val_s, g_s = vg_s(theta0)
    val_v, g_v = vg_v(theta0)
    assert float(val_s) == pytest.approx(float(val_v), rel=1e-13)
    g_s, g_v = np.asarray(g_s), np.asarray(g_v)
    assert np.all(np.isfinite(g_s)) and np.any(g_s != 0)
    np.testing.assert_allclose(g_s, g_v, rtol=1e-9, atol=1e-12 * np.max(np.abs(g_v)))

    rng = np.random.default_rng(3)
    d = jnp.asarray(rng.normal(size=theta0.shape))
    h = 1e-6
    plus = float(vg_s(theta0 + h * d)[0])  # the values come from the same program
    minus = float(vg_s(theta0 - h * d)[0])
    fd = (plus - minus) / (2 * h)
    exact = float(jnp.dot(jnp.asarray(g_s), d))
    assert exact != 0.0
    assert exact == pytest.approx(fd, rel=2e-3)
