"""The checkpoint policy of the closed-loop scan (``Controller.checkpoint_policy``): speed only.

The NPID ships ``"rates"`` (the valve's conductance function and its derivatives stored per
call) instead of the other controllers' ``"valve"`` (the valve law's partials): its gradient
must be the old policy's to rounding and agree with central differences, and its forward
program must be the one the old policy gave.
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
SMOOTHING = 0.2  # the smoothed NPID: its RMSE is differentiable (tests/test_simulate.py)
TRAJ = "yd6"


def _loss_fn(ctrl):
    """RMSE (m) of ``ctrl`` on ``TRAJ`` as a function of the log of its tunable gains."""
    base = pj.thesis_gains("npid", TRAJ)
    samples, y0 = pj.reference_arrays(TRAJ, duration=DURATION)
    tunable = ctrl.tunable

    def loss(theta):
        g = base._replace(**{f: jnp.exp(theta[k]) for k, f in enumerate(tunable)})
        return pj.tracking_rmse(ctrl, g, samples, y0, P, smoothing=SMOOTHING)

    theta0 = jnp.log(jnp.asarray([float(getattr(base, f)) for f in tunable]))
    return loss, theta0


def test_npid_ships_rates_and_the_others_valve():
    assert get_controller("npid").checkpoint_policy == "rates"
    for name in ("pid", "smc"):
        assert get_controller(name).checkpoint_policy == "valve"
    for name in CHECKPOINT_POLICIES:
        checkpoint_policy(name)  # each valid name has a policy


def test_unknown_policy_is_a_value_error():
    bad = get_controller("pid")._replace(checkpoint_policy="everything")
    with pytest.raises(ValueError, match="checkpoint_policy 'everything'"):
        pj.simulate(bad, pj.thesis_gains("pid", "yd1"), "yd1", duration=0.1)


def test_policy_leaves_the_forward_program_unchanged():
    """The policy only acts when the run is differentiated: both forward programs lower to the
    same text (lowering only, nothing compiled)."""
    npid = get_controller("npid")
    texts = []
    for policy in ("rates", "valve"):
        loss, theta0 = _loss_fn(npid._replace(checkpoint_policy=policy))
        texts.append(jax.jit(loss).lower(theta0).as_text(debug_info=False))
    assert texts[0] == texts[1]


def test_rates_gradient_equals_valve_and_central_differences():
    """The NPID's value and gradient under ``"rates"`` equal those under the old ``"valve"``
    to rounding, and the gradient agrees with central differences (h = 1e-6 on the
    log-gains, along a random direction)."""
    npid = get_controller("npid")
    loss_r, theta0 = _loss_fn(npid)
    loss_v, _ = _loss_fn(npid._replace(checkpoint_policy="valve"))
    vg_r = jax.jit(jax.value_and_grad(loss_r))
    vg_v = jax.jit(jax.value_and_grad(loss_v))
    val_r, g_r = vg_r(theta0)
    val_v, g_v = vg_v(theta0)
    assert float(val_r) == pytest.approx(float(val_v), rel=1e-13)
    g_r, g_v = np.asarray(g_r), np.asarray(g_v)
    assert np.all(np.isfinite(g_r)) and np.any(g_r != 0)
    np.testing.assert_allclose(g_r, g_v, rtol=1e-9, atol=1e-12 * np.max(np.abs(g_v)))

    rng = np.random.default_rng(3)
    d = jnp.asarray(rng.normal(size=theta0.shape))
    h = 1e-6
    plus = float(vg_r(theta0 + h * d)[0])  # the values come from the same program
    minus = float(vg_r(theta0 - h * d)[0])
    fd = (plus - minus) / (2 * h)
    exact = float(jnp.dot(jnp.asarray(g_r), d))
    assert exact != 0.0
    assert exact == pytest.approx(fd, rel=2e-3)
