"""State equations (2.34)–(2.37) with the physical chamber-2 sign, end stops, and (2.46)–(2.50).

The expected values are computed here in plain Python from the thesis' equations.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pneujax import (
    PlantParams,
    advance,
    b_coefficient,
    chamber_volumes,
    dynamics,
    gamma_bar,
    piston_force,
)

P = PlantParams()
A1, A2, M, V10, V20, L, FV = 5.0265e-4, 4.5357e-4, 5.8, 1.5e-5, 1.35e-5, 0.76, 240.0
GAMMA, R, T, RHO0, PATM, PS, B = 1.4, 287.05, 293.15, 1.204, 101325.0, 301325.0, 0.528
C_PER_V = 0.8e-8


def psi(r):
    """Subsonic/choked ISO 6358 ψ; the states used here keep r < b_lam."""
    assert r <= 0.999
    return 1.0 if r <= B else math.sqrt(1.0 - ((r - B) / (1.0 - B)) ** 2)


def flow(p_from, p_to, c):
    if p_from >= p_to:
        return c * RHO0 * p_from * psi(p_to / p_from)
    return -c * RHO0 * p_to * psi(p_from / p_to)


def hand_dynamics(y, v, p1, p2, u):
    c = C_PER_V * abs(u)
    if u >= 0:
        m1, m2 = flow(PS, p1, c), flow(PATM, p2, c)
    else:
        m1, m2 = flow(PATM, p1, c), flow(PS, p2, c)
    v1, v2 = V10 + A1 * y, V20 + A2 * (L - y)
    acc = (A1 * (p1 - PATM) - A2 * (p2 - PATM) - FV * v) / M  # (2.5)
    dp1 = GAMMA / v1 * (m1 * R * T - p1 * A1 * v)  # (2.24)
    dp2 = GAMMA / v2 * (m2 * R * T + p2 * A2 * v)  # physical sign (docs/thesis_reading.md)
    return np.array([v, acc, dp1, dp2])


STATES = [
    # y, v, p1, p2, u
    (0.2, 0.1, 2.0e5, 1.6e5, 2.0),  # filling 1 subsonic, exhausting 2 subsonic
    (0.5, -0.3, 1.2e5, 2.9e5, -4.0),  # reverse direction
    (0.1, -0.5, 3.05e5, 1.1e5, 5.0),  # chamber 1 compressed above supply: flow back to supply
    (0.6, 0.25, 1.5e5, 2.5e5, 5.0),  # choked exhaust of chamber 2 (patm/p2 < b)
    (0.38, 0.0, 1.9156e5, 2.01325e5, 0.0),  # closed valve
]


@pytest.mark.parametrize("y, v, p1, p2, u", STATES)
def test_dynamics_matches_hand_computation(y, v, p1, p2, u):
    got = np.asarray(dynamics(jnp.array([y, v, p1, p2]), u, P))
    want = hand_dynamics(y, v, p1, p2, u)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_hand_value_of_one_state_written_out():
    # x = [0.2, 0.1, 2e5, 1.6e5], u = 2 V, numbers spelled out once.
    f = np.asarray(dynamics(jnp.array([0.2, 0.1, 2.0e5, 1.6e5]), 2.0, P))
    force = 5.0265e-4 * 98675.0 - 4.5357e-4 * 58675.0
    assert f[1] == pytest.approx((force - 24.0) / 5.8, rel=1e-12)
    m1 = 1.6e-8 * 1.204 * 301325.0 * math.sqrt(1 - ((2e5 / 301325.0 - 0.528) / 0.472) ** 2)
    v1 = 1.5e-5 + 5.0265e-4 * 0.2
    assert f[2] == pytest.approx(
        1.4 / v1 * (m1 * 287.05 * 293.15 - 2e5 * 5.0265e-4 * 0.1), rel=1e-12
    )


def test_chamber_two_is_compressed_when_y_grows():
    x = jnp.array([0.3, 0.2, 2.0e5, 2.0e5])
    f = np.asarray(dynamics(x, 0.0, P))
    v2 = V20 + A2 * (L - 0.3)
    assert f[3] > 0.0
    assert f[3] == pytest.approx(GAMMA * 2.0e5 * A2 * 0.2 / v2, rel=1e-12)
    assert f[2] < 0.0  # chamber 1 expands
    # and the other way round
    f = np.asarray(dynamics(jnp.array([0.3, -0.2, 2.0e5, 2.0e5]), 0.0, P))
    assert f[3] < 0.0 and f[2] > 0.0


def test_closed_valve_has_positive_pneumatic_stiffness():
    # Both chambers act as springs: pushing the piston up (y grows) creates a restoring force.
    x = jnp.array([0.38, 0.1, 2.0e5, 2.0e5])
    f = np.asarray(dynamics(x, 0.0, P))
    force_rate = A1 * f[2] - A2 * f[3]
    assert force_rate < 0.0


@pytest.mark.parametrize(
    "y, v, p1, p2",
    [
        (0.0, 0.0, 1.2e5, 2.9e5),  # at the lower stop, force pushes down
        (0.0, -0.1, 1.2e5, 2.9e5),  # moving into it
        (-1e-9, 0.0, 1.2e5, 2.9e5),  # numerically just past it
    ],
)
def test_lower_end_stop_takes_the_force(y, v, p1, p2):
    f = np.asarray(dynamics(jnp.array([y, v, p1, p2]), -5.0, P))
    assert f[1] == 0.0
    # the pressures keep evolving (chamber 1 at its dead volume exhausting)
    want = hand_dynamics(max(y, 0.0), v, p1, p2, -5.0)
    np.testing.assert_allclose(f[2:], want[2:], rtol=1e-12)


def test_upper_end_stop_takes_the_force():
    f = np.asarray(dynamics(jnp.array([L, 0.0, 2.9e5, 1.2e5]), 5.0, P))
    assert f[1] == 0.0


def test_leaving_a_stop_is_not_blocked():
    # At y = 0 with a force pushing away, the acceleration is the free one.
    y, v, p1, p2 = 0.0, 0.0, 2.9e5, 1.2e5
    f = np.asarray(dynamics(jnp.array([y, v, p1, p2]), 5.0, P))
    assert f[1] > 0.0
    assert f[1] == pytest.approx(hand_dynamics(y, v, p1, p2, 5.0)[1], rel=1e-12)
    # At y = L with a force pulling back, likewise.
    f = np.asarray(dynamics(jnp.array([L, 0.0, 1.2e5, 2.9e5]), -5.0, P))
    assert f[1] < 0.0


def test_piston_force_and_volumes():
    assert float(piston_force(2.0e5, 1.5e5, P)) == pytest.approx(
        5.0265e-4 * 98675.0 - 4.5357e-4 * 48675.0, rel=1e-14
    )
    v1, v2 = (float(v) for v in chamber_volumes(0.25, P))
    assert v1 == pytest.approx(1.5e-5 + 5.0265e-4 * 0.25)
    assert v2 == pytest.approx(1.35e-5 + 4.5357e-4 * 0.51)
    v1, v2 = (float(v) for v in chamber_volumes(-0.01, P))  # clipped: never below dead volume
    assert (v1, v2) == pytest.approx((1.5e-5, 1.35e-5 + 4.5357e-4 * 0.76))


def test_b_coefficient_hand_value():
    x = jnp.array([0.2, 0.0, 2.0e5, 1.6e5])
    v1, v2 = V10 + A1 * 0.2, V20 + A2 * 0.56
    want = -GAMMA * (A1**2 * 2.0e5 / v1 + A2**2 * 1.6e5 / v2)
    assert float(b_coefficient(x, P)) == pytest.approx(want, rel=1e-12)


def test_gamma_bar_hand_value():
    # (2.49) for u > 0: γ̄ = γRT (A1/V1 ρ0 ps ψ(p1/ps) + A2/V2 ρ0 p2 ψ(patm/p2)).
    y, p1, p2 = 0.2, 2.0e5, 1.6e5
    v1, v2 = V10 + A1 * y, V20 + A2 * (L - y)
    want = (
        GAMMA * R * T * (A1 / v1 * RHO0 * PS * psi(p1 / PS) + A2 / v2 * RHO0 * p2 * psi(PATM / p2))
    )
    got = float(gamma_bar(jnp.array([y, 0.0, p1, p2]), 3.0, P))
    assert got == pytest.approx(want, rel=1e-12)
    # u < 0: the other pair of orifices.
    want = (
        GAMMA * R * T * (A1 / v1 * RHO0 * p1 * psi(PATM / p1) + A2 / v2 * RHO0 * PS * psi(p2 / PS))
    )
    got = float(gamma_bar(jnp.array([y, 0.0, p1, p2]), -3.0, P))
    assert got == pytest.approx(want, rel=1e-12)


def _random_interior(n, seed):
    rng = np.random.default_rng(seed)
    y = rng.uniform(0.01, L - 0.01, n)
    v = rng.uniform(-1.0, 1.0, n)
    p = rng.uniform(PATM, PS, (n, 2))
    u = rng.uniform(-5.0, 5.0, n)
    return jnp.asarray(np.column_stack([y, v, p])), jnp.asarray(u)


_gamma_bar_batch = jax.jit(jax.vmap(gamma_bar, in_axes=(0, 0, None)))


def test_gamma_bar_nonnegative_in_the_physical_box():
    x, u = _random_interior(4000, 1)
    g = np.asarray(_gamma_bar_batch(x, u, P))
    assert np.all(np.isfinite(g))
    assert np.all(g >= 0.0)
    # ...including the corners of Remark 2 (p at patm or ps).
    corners = jnp.array([[0.3, 0.0, a, b] for a in (PATM, PS) for b in (PATM, PS)])
    for s in (5.0, -5.0):
        g = np.asarray(_gamma_bar_batch(corners, jnp.full(4, s), P))
        assert np.all(g >= 0.0)


def test_force_rate_is_gamma_bar_c_plus_b_ydot():
    # (2.48): ẋ_f = γ̄ C(u) + b ẏ, with C(u) = 0.8e-8 u signed, against A1 ṗ1 − A2 ṗ2.
    x, u = _random_interior(2000, 2)
    f = jax.jit(jax.vmap(dynamics, in_axes=(0, 0, None)))(x, u, P)
    lhs = np.asarray(A1 * f[:, 2] - A2 * f[:, 3])
    g = _gamma_bar_batch(x, u, P)
    bb = jax.jit(jax.vmap(b_coefficient, in_axes=(0, None)))(x, P)
    rhs = np.asarray(g * C_PER_V * u + bb * x[:, 1])
    np.testing.assert_allclose(rhs, lhs, rtol=1e-9, atol=1e-6 * np.abs(lhs).max())


def test_force_rate_against_finite_difference_of_the_trajectory():
    # x_f(t) along a very short integration, central-difference rate vs (2.48).
    x0 = jnp.array([0.3, 0.05, 1.8e5, 2.2e5])
    u, dt = 2.5, 1e-7
    ahead = advance(x0, u, P, dt)
    back = advance(x0, u, P, -dt)
    rate_fd = float(piston_force(ahead[2], ahead[3], P) - piston_force(back[2], back[3], P))
    rate_fd /= 2 * dt
    rate = float(gamma_bar(x0, u, P) * C_PER_V * u + b_coefficient(x0, P) * x0[1])
    assert rate_fd == pytest.approx(rate, rel=1e-6)
