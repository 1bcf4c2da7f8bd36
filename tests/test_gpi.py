"""GPI controller: designed poles on the linearised loop, full gains, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pneujax as pj
from pneujax.controllers import GPI, GPI_FULL, GPIGains, get_controller, gpi_full_gains
from pneujax.controllers.gpi import make_gpi

DT = 1.5e-3


def closed_loop_matrix(ctrl, gains, b0_plant, dt=DT):
    """Jacobian of one sample of (ideal chain ``y⃛ = b0 u`` by forward Euler) + controller, at
    rest at the origin, in the state ``(y, ẏ, ÿ, z)``."""
    n = ctrl.init(gains, jnp.zeros(3), jnp.zeros(4), dt).z.shape[0]

    def f(s):
        x, z = s[:3], s[3:]
        meas = jnp.stack([x[0], 0.0, 0.0])
        u, st = ctrl.step(gains, pj.controllers.GPIState(z=z), meas, jnp.zeros(4), dt, 0.0)
        x_new = x + dt * jnp.stack([x[1], x[2], b0_plant * u])
        return jnp.concatenate([x_new, st.z])

    return np.asarray(jax.jacobian(f)(jnp.zeros(3 + n)))


@pytest.mark.parametrize("m", [1, 2])
def test_closed_loop_poles_sit_where_the_bandwidths_put_them(m):
    # Separation principle on the ideal chain: tracking poles at −ω_c (×3), observer poles at
    # −ω_o (×(3 + m)); forward Euler maps −ω to 1 − ω dt exactly. Compared as characteristic
    # polynomials (repeated roots are ill-conditioned as eigenvalues).
    wc, wo = 40.0, 200.0
    ctrl = GPI if m == 2 else make_gpi(m)
    gains = GPIGains(omega_c=wc, omega_o=wo, b0=230.0)
    J = closed_loop_matrix(ctrl, gains, b0_plant=230.0)
    designed = [1 - wc * DT] * 3 + [1 - wo * DT] * (3 + m)
    np.testing.assert_allclose(np.poly(J), np.poly(designed), rtol=0, atol=1e-10)
    # Continuous-time reading: (J − I)/dt has the eigenvalues −ω_c and −ω_o (within the
    # sensitivity of a repeated root).
    ev = np.sort(np.linalg.eigvals((J - np.eye(len(J))) / DT).real)
    np.testing.assert_allclose(ev[: 3 + m], -wo, rtol=2e-2)
    np.testing.assert_allclose(ev[3 + m :], -wc, rtol=2e-2)


def test_a_wrong_plant_gain_moves_the_poles():
    # The test can fail: with the plant's b twice b0 the loop is no longer the designed one.
    gains = GPIGains(omega_c=40.0, omega_o=200.0, b0=230.0)
    J = closed_loop_matrix(GPI, gains, b0_plant=460.0)
    designed = [1 - 40.0 * DT] * 3 + [1 - 200.0 * DT] * 5
    assert np.max(np.abs(np.poly(J) - np.poly(designed))) > 1e-6


def test_full_gains_are_the_hurwitz_coefficients_and_drive_the_same_law():
    g = GPIGains(omega_c=37.0, omega_o=190.0, b0=250.0)
    full = gpi_full_gains(g)
    np.testing.assert_allclose(np.asarray(full.k), np.poly([-37.0] * 3)[1:][::-1], rtol=1e-13)
    np.testing.assert_allclose(np.asarray(full.ell), np.poly([-190.0] * 5)[1:][::-1], rtol=1e-13)
    meas, ref = jnp.asarray([0.31, 2.0e5, 2.1e5]), jnp.asarray([0.3, 0.1, -0.2, 0.05])
    s1 = GPI.init(g, meas, ref, DT)
    s2 = GPI_FULL.init(full, meas, ref, DT)
    for k in range(5):
        m = meas.at[0].add(1e-3 * k)
        u1, s1 = GPI.step(g, s1, m, ref, DT, 0.0)
        u2, s2 = GPI_FULL.step(full, s2, m, ref, DT, 0.0)
        assert float(u1) == float(u2)
    assert get_controller("gpi_full") is GPI_FULL


def test_bad_order_raises():
    with pytest.raises(ValueError, match="order m"):
        make_gpi(0)


# The gradient in the bandwidths (as knot tables of a schedule) is checked against central
# differences in tests/test_feedforward.py (test_gradients_of_every_new_parameter_...).
