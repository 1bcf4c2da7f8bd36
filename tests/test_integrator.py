"""ROS2 W-method integrator: accuracy against Radau, convergence order, robustness.

The reference solution integrates an independent plain-numpy implementation of the plant
((2.5), (2.24), chamber 2 with the physical sign, ISO 6358 flow with the C¹ laminar branch above
b_lam) with ``scipy.integrate.solve_ivp(method="Radau", rtol=1e-9)``, sample by sample with the
command held (ZOH), so it shares no code with ``pneujax``.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from pneujax import TS, PlantParams, advance, appendix_a_signal, open_loop, rest_state

P = PlantParams()
A1, A2, M, V10, V20, L, FV = 5.0265e-4, 4.5357e-4, 5.8, 1.5e-5, 1.35e-5, 0.76, 240.0
GAMMA, RT, RHO0, PATM, PS = 1.4, 287.05 * 293.15, 1.204, 101325.0, 301325.0
B, B_LAM, C_PER_V = 0.528, 0.999, 0.8e-8

# ---------------------------------------------------------------------------------------------
# Independent numpy plant


def _subsonic(r):
    return math.sqrt(1.0 - ((r - B) / (1.0 - B)) ** 2)


def _laminar_coefficients():
    q0 = (B_LAM - B) / (1.0 - B)
    slope = q0 / ((1.0 - B) * _subsonic(B_LAM))  # −dψ/dr of the subsonic branch at b_lam
    s0 = 1.0 - B_LAM
    return np.linalg.solve([[s0, s0 * s0], [1.0, 2.0 * s0]], [_subsonic(B_LAM), slope])


_LAM_A, _LAM_C = _laminar_coefficients()


def np_psi(r):
    if r <= B:
        return 1.0
    if r < B_LAM:
        return _subsonic(r)
    s = 1.0 - r
    return _LAM_A * s + _LAM_C * s * s


def np_flow(p_from, p_to, c):
    if p_from >= p_to:
        return c * RHO0 * p_from * np_psi(p_to / p_from)
    return -c * RHO0 * p_to * np_psi(p_from / p_to)


def np_rhs(t, x, u):
    """Free-flight plant (no end stops): the reference runs stop at the first contact."""
    y, v, p1, p2 = x
    c = C_PER_V * abs(u)
    if u >= 0:
        m1, m2 = np_flow(PS, p1, c), np_flow(PATM, p2, c)
    else:
        m1, m2 = np_flow(PATM, p1, c), np_flow(PS, p2, c)
    v1, v2 = V10 + A1 * y, V20 + A2 * (L - y)
    force = A1 * (p1 - PATM) - A2 * (p2 - PATM)
    return [
        v,
        (force - FV * v) / M,
        GAMMA / v1 * (m1 * RT - p1 * A1 * v),
        GAMMA / v2 * (m2 * RT + p2 * A2 * v),
    ]


def _contact(t, x, u):
    return min(x[0], L - x[0])


_contact.terminal = True


def radau_reference(u, x0, stop_at_contact=True):
    """States at the sample instants, up to the last sample before the first end-stop contact."""
    xs = [np.asarray(x0, dtype=float)]
    events = _contact if stop_at_contact else None
    for uk in u:
        sol = solve_ivp(
            np_rhs,
            (0.0, TS),
            xs[-1],
            method="Radau",
            rtol=1e-9,
            atol=[1e-12, 1e-10, 1e-4, 1e-4],
            args=(float(uk),),
            events=events,
        )
        if sol.status == 1:
            break
        assert sol.success
        xs.append(sol.y[:, -1])
    return np.array(xs)


# ---------------------------------------------------------------------------------------------
# Accuracy and convergence on App. A's signals


SIGNALS = ("u1", "u2", "u3", "u4", "u5", "u6")
N_ACC = 1000  # 1.5 s: up to the first contact for u2, u3, u5, u6 (≈ 0.94–1.11 s)
X0 = np.asarray(rest_state(0.38, P))


@pytest.fixture(scope="module")
def commands():
    t = np.arange(N_ACC) * TS
    return np.stack([appendix_a_signal(name, t) for name in SIGNALS])


@pytest.fixture(scope="module")
def references(commands):
    return [radau_reference(u, X0) for u in commands]


_batched_open_loop = jax.jit(
    jax.vmap(lambda u, x0, s: open_loop(u, x0, P, substeps=s), in_axes=(0, None, None)),
    static_argnums=2,
)


@pytest.fixture(scope="module")
def errors(commands, references):
    """Max abs error (y m, v m/s, p1 Pa, p2 Pa) per signal, for substeps 2, 4, 8."""
    out = {}
    for substeps in (2, 4, 8):
        res = _batched_open_loop(jnp.asarray(commands), jnp.asarray(X0), substeps)
        traj = np.concatenate([np.asarray(res.x), np.asarray(res.x_final)[:, None]], axis=1)
        out[substeps] = np.array(
            [np.abs(traj[i, : len(ref)] - ref).max(axis=0) for i, ref in enumerate(references)]
        )
    return out


def test_reference_horizons_are_meaningful(references):
    n = [len(r) - 1 for r in references]
    # u1 and u4 stay off the stops for the whole 1.5 s; the others reach a stop after ≈ 1 s.
    assert n[0] == N_ACC and n[3] == N_ACC
    assert all(k > 600 for k in n)


@pytest.mark.parametrize("i, name", list(enumerate(SIGNALS)))
def test_default_substeps_accuracy_against_radau(errors, i, name):
    e = errors[2][i]
    assert e[0] < 1e-4, f"{name}: position error {e[0] * 1e3:.4f} mm"
    assert e[2] < 1e3 and e[3] < 1e3, f"{name}: pressure errors {e[2]:.1f}, {e[3]:.1f} Pa"


def test_convergence_order_is_two(errors):
    e2, e4, e8 = errors[2], errors[4], errors[8]
    order_y = np.log2(np.stack([e2[:, 0] / e4[:, 0], e4[:, 0] / e8[:, 0]]))
    assert np.all(order_y > 1.6), order_y
    assert np.all(order_y < 2.4), order_y
    # Pressures: pre-asymptotic at these steps (h·|λ| ≫ 1 in the laminar band), still > 1.3.
    order_p = np.log2(np.stack([e2[:, 2:] / e4[:, 2:], e4[:, 2:] / e8[:, 2:]]))
    assert np.all(order_p > 1.3), order_p


# ---------------------------------------------------------------------------------------------
# Robustness


def _random_box(n, seed):
    rng = np.random.default_rng(seed)
    y = rng.uniform(0.0, L, n)
    y[: n // 8] = 0.0
    y[n // 8 : n // 4] = L
    x = np.column_stack([y, rng.uniform(-1.0, 1.0, n), rng.uniform(PATM, PS, (n, 2))])
    u = rng.uniform(-5.0, 5.0, n)
    u[: n // 16] = 5.0
    u[n // 16 : n // 8] = -5.0
    return jnp.asarray(x), jnp.asarray(u)


def test_one_step_from_random_states_is_finite():
    x, u = _random_box(4096, 0)
    step = jax.jit(jax.vmap(lambda x, u: advance(x, u, P, TS)))
    out = np.asarray(step(x, u))
    assert np.all(np.isfinite(out))
    assert np.all(out[:, 2:] > 0.0)
    assert np.all((out[:, 0] >= 0.0) & (out[:, 0] <= L))
    jac = jax.jit(jax.vmap(jax.jacfwd(lambda x, u: advance(x, u, P, TS), argnums=(0, 1))))
    jx, ju = jac(x, u)
    assert np.all(np.isfinite(np.asarray(jx))) and np.all(np.isfinite(np.asarray(ju)))


STIFF = np.array([0.0, 0.0, 3.012e5, 1.5e5])  # chamber 1 at its dead volume, inside the band


@jax.jit
def _amplifications(x):
    def amp(substeps, integrator):
        return jax.jacfwd(lambda z: advance(z, 5.0, P, TS, substeps, integrator))(x)[2, 2]

    return amp(2, "ros2"), amp(1, "rk4")


def test_stiff_corner_ros2_contracts_rk4_amplifies():
    # ∂p1(t+Ts)/∂p1(t): the linearised one-sample map of the stiff pressure mode.
    ros2, rk4 = (float(a) for a in _amplifications(jnp.asarray(STIFF)))
    # Damped to |R| < 0.1 and no oscillation: any sign flip is at round-off size (~1e-5 seen).
    assert -1e-3 <= ros2 < 0.1
    assert abs(rk4) > 2.0  # |R(hλ)| > 1: a perturbation grows every sample


def _run(x0, u, n, substeps, integrator):
    def body(x, _):
        x = advance(x, u, P, TS, substeps, integrator)
        return x, x

    return np.asarray(jax.lax.scan(body, jnp.asarray(x0), None, length=n)[1])


def test_stiff_corner_trajectory_against_radau():
    n = 20
    ref = radau_reference(np.full(n, 5.0), STIFF, stop_at_contact=False)[1:]
    assert np.all(ref[:, 0] > 0.0)  # the piston leaves the stop: free flight is the truth
    ros2 = _run(STIFF, 5.0, n, 2, "ros2")
    assert np.abs(ros2[:, 2:] - ref[:, 2:]).max() < 1e3
    assert np.abs(ros2[:, 0] - ref[:, 0]).max() < 1e-5
    assert ros2[:, 2].max() <= PS + 1.0  # no overshoot past supply
    rk4 = _run(STIFF, 5.0, n, 1, "rk4")
    assert np.abs(rk4[:, 2] - ref[:, 2]).max() > 1e4  # RK4, one step per sample: > 10 kPa off


def _stop_sequence():
    # +5 V for 1.5 s into y = L, −5 V for 3 s into y = 0, +5 V for 1.5 s: 6 s, both stops.
    return jnp.concatenate([jnp.full(1000, 5.0), jnp.full(2000, -5.0), jnp.full(1000, 5.0)])


def test_driving_into_both_end_stops_stays_finite_and_bounded():
    res = open_loop(_stop_sequence(), rest_state(0.38, P), P)
    x = np.asarray(res.x)
    assert np.all(np.isfinite(x))
    assert (x[:, 0] == L).sum() > 100 and (x[:, 0] == 0.0).sum() > 100
    assert np.all((x[:, 0] >= 0.0) & (x[:, 0] <= L))
    # Compression at a reversal may push a chamber a little past supply; bounded by 2 kPa.
    assert x[:, 2:].min() > PATM - 2e3 and x[:, 2:].max() < PS + 2e3


# Gradients through a run into both stops: tests/test_open_loop.py (one shared compile).


HELD = [
    # (y, u, filling chamber's index, exhausting chamber's index, top of the start sweep)
    (L, 5.0, 2, 3, PS),  # chamber 1 fills (large volume), chamber 2 exhausts at dead volume
    (0.0, -5.0, 3, 2, 2.7e5),  # chamber 2 fills, chamber 1 exhausts at its dead volume
]
P_FILL0 = 2.9e5  # start of the filling chamber: with it the force holds the piston at the stop
N_HELD = 200  # 0.3 s


@functools.cache
def _held_runs(y, u, fill, exhaust, top, substeps):
    """Sweep the exhausting chamber's start pressure over [patm, top]."""
    starts = jnp.linspace(PATM + 1.0, top, 801)

    def one(p0):
        x0 = jnp.zeros(4).at[0].set(y).at[fill].set(P_FILL0).at[exhaust].set(p0)
        return _run_traced(x0, u, substeps)

    return np.asarray(jax.jit(jax.vmap(one))(starts))


def _run_traced(x0, u, substeps):
    def body(x, _):
        x = advance(x, u, P, TS, substeps)
        return x, x

    return jnp.concatenate([x0[None], jax.lax.scan(body, x0, None, length=N_HELD)[1]])


@pytest.mark.parametrize("y, u, fill, exhaust, top", HELD)
def test_held_at_a_stop_pressures_settle_to_the_reservoirs(y, u, fill, exhaust, top):
    x = _held_runs(y, u, fill, exhaust, top, 2)
    assert np.all(x[:, :, 0] == y) and np.all(x[:, :, 1] == 0.0)  # held
    p_fill, p_ex = x[:, :, fill], x[:, :, exhaust]
    # Filling side (large volume, not stiff): monotone, never past supply.
    assert np.all(np.diff(p_fill, axis=1) >= -1.0)
    assert p_fill.max() <= PS + 1.0
    # Both settle at their reservoir within 1 Pa.
    assert np.abs(p_fill[:, -1] - PS).max() < 1.0
    assert np.abs(p_ex[:, -1] - PATM).max() < 1.0


@pytest.mark.parametrize("y, u, fill, exhaust, top", HELD)
def test_held_at_a_stop_exhaust_is_monotone_without_overshoot(y, u, fill, exhaust, top):
    x = _held_runs(y, u, fill, exhaust, top, 2)
    p_ex = x[:, :, exhaust]
    assert p_ex.min() >= PATM - 1.0
    assert np.all(np.diff(p_ex, axis=1) <= 1.0)
