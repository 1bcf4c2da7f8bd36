"""Open-loop runs: gradients through 20 s against finite differences, vmap, result fields."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pneujax import TS, PlantParams, advance, mass_flows, open_loop, rest_state
from pneujax._open_loop import _open_loop, force

P = PlantParams()
X0 = rest_state(0.38, P)
N20 = 13334  # 20 s at Ts = 1.5 ms
T20 = np.arange(N20) * TS
# A smooth command that keeps the piston mid-stroke for 20 s (y ∈ [0.28, 0.53] m, pressures
# inside [1.1, 3.0]e5 Pa, so off the stops and off the laminar band): the offset balances the
# drift caused by A1 ≠ A2. Scaling by the amplitude never flips the sign of a sample.
SMOOTH_SHAPE = jnp.asarray(np.cos(2 * np.pi * 0.5 * T20) - 0.05)
AMPLITUDE = 0.5  # V
# +5 V for 1.5 s, −5 V for 3 s, repeated: into y = L, then into y = 0, for 20 s.
STOP_SHAPE = jnp.asarray(np.where(np.mod(T20, 4.5) < 1.5, 5.0, -5.0))
N_SHORT = 200
"""Samples (0.3 s) of every short run here: one compiled program for all of them (and one
vmapped), instead of one per length."""


def _loss(a, shape, params):
    """Mean position (m) plus mean chamber pressure sum (MPa) over the run."""
    res = open_loop(a * shape, X0, params)
    return jnp.mean(res.y) + jnp.mean(res.p1 + res.p2) / 1e6


_value_and_grad = jax.jit(jax.value_and_grad(_loss, argnums=(0, 1, 2)))
"""The file's one gradient program; the central differences read its values, so the loss
needs no forward program of its own (the compile is nearly all of these tests' time)."""


def _value(a, shape, params):
    return _value_and_grad(a, shape, params)[0]


def _grad(a, shape, params):
    return _value_and_grad(a, shape, params)[1]


def test_smooth_run_stays_mid_stroke():
    res = open_loop(AMPLITUDE * SMOOTH_SHAPE, X0, P)
    y = np.asarray(res.y)
    assert 0.2 < y.min() and y.max() < 0.6
    assert np.all(np.asarray(SMOOTH_SHAPE) != 0.0)  # no sample at the kink of C(u) = c|u|


def test_gradient_through_20_s_matches_central_differences():
    g_a, _, g_p = _grad(AMPLITUDE, SMOOTH_SHAPE, P)
    h = 1e-4 * AMPLITUDE
    fd_a = (_value(AMPLITUDE + h, SMOOTH_SHAPE, P) - _value(AMPLITUDE - h, SMOOTH_SHAPE, P)) / (
        2 * h
    )
    assert float(g_a) == pytest.approx(float(fd_a), rel=1e-5)
    assert abs(float(g_a)) > 1e-2  # a real sensitivity, not 0 ≈ 0

    hv = 1e-4 * P.Fv
    fd_fv = (
        _value(AMPLITUDE, SMOOTH_SHAPE, P.replace(Fv=P.Fv + hv))
        - _value(AMPLITUDE, SMOOTH_SHAPE, P.replace(Fv=P.Fv - hv))
    ) / (2 * hv)
    assert float(g_p.Fv) == pytest.approx(float(fd_fv), rel=1e-5)
    assert abs(float(g_p.Fv)) > 1e-5


def test_gradient_through_both_end_stops_is_finite():
    res = open_loop(STOP_SHAPE, X0, P)
    y = np.asarray(res.y)
    assert (y == 0.0).sum() > 1000 and (y == P.L).sum() > 100  # both stops, for a while
    g_a, g_u, g_p = _grad(1.0, STOP_SHAPE, P)
    assert np.isfinite(float(g_a))
    assert np.all(np.isfinite(np.asarray(g_u))) and np.abs(np.asarray(g_u)).max() > 0.0
    leaves = jax.tree_util.tree_leaves(g_p)
    assert len(leaves) == len(PlantParams._field_names)
    assert all(np.isfinite(np.asarray(leaf)) for leaf in leaves)


def test_vmap_over_inputs_equals_a_loop():
    t = np.arange(N_SHORT) * TS
    batch = jnp.asarray(
        np.stack(
            [
                5.0 * np.sin(2 * np.pi * 1.0 * t),
                np.where(np.mod(t, 0.2) < 0.1, 5.0, -5.0),
                np.full_like(t, -2.0),
                np.zeros_like(t),
            ]
        )
    )
    vm = jax.vmap(lambda u: open_loop(u, X0, P))(batch)
    for i in range(batch.shape[0]):
        one = open_loop(batch[i], X0, P)
        np.testing.assert_allclose(vm.x[i], one.x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(vm.x_final[i], one.x_final, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(vm.mdot[i], one.mdot, rtol=1e-12, atol=1e-18)


def test_result_fields_shapes_and_units():
    n = N_SHORT
    u = np.concatenate([np.full(100, 7.0), np.full(100, -2.0)])  # 7 V saturates to 5 V
    res = open_loop(u, X0, P)
    assert res.t.shape == (n,) and res.x.shape == (n, 4) and res.u.shape == (n,)
    assert res.mdot.shape == (n, 2) and res.x_final.shape == (4,)
    np.testing.assert_allclose(res.t, np.arange(n) * 1.5e-3, rtol=1e-15)
    np.testing.assert_array_equal(res.u[:100], 5.0)
    np.testing.assert_array_equal(res.u[100:], -2.0)
    # x[k] is the state when command k is applied; x_final the state one sample after the last.
    np.testing.assert_array_equal(res.x[0], X0)
    np.testing.assert_allclose(res.x[1], advance(X0, 5.0, P, TS), rtol=1e-14)
    np.testing.assert_allclose(res.x_final, advance(res.x[-1], -2.0, P, TS), rtol=1e-14)
    # mdot[k]: flows into the chambers (kg/s) at x[k] under u[k].
    k = 150
    m1, m2 = mass_flows(res.x[k, 2], res.x[k, 3], -2.0, P)
    np.testing.assert_allclose(res.mdot[k], [m1, m2], rtol=1e-14)
    assert res.mdot[10, 0] > 0.0 > res.mdot[10, 1]
    # named views: metres and pascals absolute
    np.testing.assert_array_equal(res.y, res.x[:, 0])
    np.testing.assert_array_equal(res.v, res.x[:, 1])
    np.testing.assert_array_equal(res.p1, res.x[:, 2])
    np.testing.assert_array_equal(res.p2, res.x[:, 3])
    assert 0.38 < float(res.y[99]) < 0.76
    assert 1.0e5 < float(res.p1.min()) and float(res.p1.max()) < 3.1e5
    np.testing.assert_allclose(
        force(res, P), 5.0265e-4 * (res.p1 - 101325.0) - 4.5357e-4 * (res.p2 - 101325.0)
    )


def test_rest_state_is_in_force_balance():
    x = np.asarray(rest_state(0.38, P))
    assert x[0] == 0.38 and x[1] == 0.0
    assert x[3] == pytest.approx(0.5 * (101325.0 + 301325.0))
    assert 5.0265e-4 * (x[2] - 101325.0) == pytest.approx(4.5357e-4 * (x[3] - 101325.0))
    x = np.asarray(rest_state(0.1, P, p2=1.5e5))
    assert x[3] == 1.5e5
    assert x[2] == pytest.approx(101325.0 + 4.5357e-4 / 5.0265e-4 * 48675.0)


def test_closed_valve_keeps_the_rest_state():
    res = open_loop(np.zeros(N_SHORT), X0, P)
    np.testing.assert_allclose(res.x, np.broadcast_to(X0, (N_SHORT, 4)), rtol=0, atol=1e-9)


def test_default_params_and_input_validation():
    u = np.zeros(N_SHORT)
    np.testing.assert_array_equal(open_loop(u, X0).x_final, open_loop(u, X0, P).x_final)
    with pytest.raises(ValueError, match="1-D"):
        open_loop(np.zeros((2, 5)), X0, P)
    with pytest.raises(ValueError, match="shape"):
        open_loop(u, X0[:3], P)
    with pytest.raises(ValueError, match="unknown integrator 'rk5'"):
        open_loop(u, X0, P, integrator="rk5")
    with pytest.raises(ValueError, match="substeps"):
        open_loop(u, X0, P, substeps=0)


def test_second_call_does_not_recompile():
    u = np.linspace(-1.0, 1.0, N_SHORT)
    open_loop(u, X0, P)
    before = _open_loop._cache_size()
    open_loop(2.0 * u, X0, P.replace(Fv=200.0))
    assert _open_loop._cache_size() == before
