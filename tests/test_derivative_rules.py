"""The hand-written derivative rules of the plant agree with automatic differentiation of the
plain formulas and with finite differences.

``dynamics_and_pressure_slopes`` and the reservoir limiter carry custom JVP rules (reverse mode
transposes them); the valve law has closed-form φ′, φ″. Each is checked against ``jax.jvp`` /
``jax.vjp`` of the undecorated implementation, over random states that visit every branch (both
valve directions, choked / subsonic / laminar ratios, u = 0 and saturated, both end stops, active
and inactive bounds), and the closed forms also against central differences in float64.

Each comparison runs inside ``jax.jit``: one compilation per check instead of one per primitive in
eager mode (most of this file's time was compiling single operations).
"""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pneujax import PlantParams
from pneujax.integrator import _limit_plain, _limit_reservoir_crossing, ros2_step
from pneujax.valve import (
    conductance_derivatives,
    conductance_function,
    flow_function,
    mass_flow_partials,
    mass_flows_and_slopes,
)

dyn = importlib.import_module("pneujax.dynamics")
P = PlantParams()
# Every unmodelled effect of the state equations on (friction with a Stribeck peak, supply line,
# both leaks), at plausible sizes, so that their terms of the rule are exercised.
P_EFFECTS = PlantParams(
    Fc=15.0, Fs=20.0, vs=0.01, sigma0=1e5, sigma1=300.0, c_supply=3e-8, c_leak=1e-11,
    c_leak_valve=5e-12,
)  # fmt: skip


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-300))


def _states(n=3000, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 6)
    y = P.L * jax.random.uniform(k[0], (n,))
    y = y.at[:20].set(0.0).at[20:40].set(P.L).at[40:50].set(-1e-4).at[50:60].set(P.L + 1e-4)
    v = 0.3 * jax.random.normal(k[1], (n,))
    v = v.at[:10].set(-0.1).at[20:30].set(0.1)  # pushing into the stops
    p1 = 1.0e5 + 2.1e5 * jax.random.uniform(k[2], (n,))
    p2 = 1.0e5 + 2.1e5 * jax.random.uniform(k[3], (n,))
    p1 = p1.at[60:80].set(P.ps).at[80:100].set(P.patm)  # exactly at a reservoir (r = 1)
    u = 12.0 * jax.random.uniform(k[4], (n,)) - 6.0
    u = u.at[100:120].set(0.0).at[120:130].set(P.u_max).at[130:140].set(-P.u_max)
    return (y, v, p1, p2), u, k[5]


def _tangents(key, n):
    t = jax.random.normal(key, (5, n))
    scale = jnp.asarray([1e-3, 1e-2, 1e3, 1e3, 1.0])[:, None]
    t = t * scale
    return (t[0], t[1], t[2], t[3]), t[4]


def test_phi_closed_form_derivatives_match_finite_differences():
    # Interior points of each branch (central differences need both sides in the same branch).
    r = np.concatenate(
        [np.linspace(0.01, P.b - 0.01, 50), np.linspace(P.b + 0.005, P.b_lam - 1e-4, 200)]
        + [np.linspace(P.b_lam + 1e-5, 1.0 - 1e-5, 20)]
    )
    h = 1e-7
    phi, d1, d2 = (np.asarray(a) for a in conductance_derivatives(jnp.asarray(r), P.b, P.b_lam))

    def f(x):
        return np.asarray(conductance_function(jnp.asarray(x), P.b, P.b_lam))

    # φ = ψ/(1 − r) with ψ from flow_function (tested against the textbook in test_valve.py).
    np.testing.assert_allclose(
        phi, np.asarray(flow_function(jnp.asarray(r), P.b, P.b_lam)) / (1 - r), rtol=1e-14
    )
    fd1 = (f(r + h) - f(r - h)) / (2 * h)
    np.testing.assert_allclose(d1, fd1, rtol=1e-6, atol=1e-6)
    g1 = (
        np.asarray(conductance_derivatives(jnp.asarray(r + h), P.b, P.b_lam)[1])
        - np.asarray(conductance_derivatives(jnp.asarray(r - h), P.b, P.b_lam)[1])
    ) / (2 * h)
    np.testing.assert_allclose(d2, g1, rtol=1e-5, atol=1e-5)


def test_phi_closed_form_derivatives_match_autodiff_incl_branch_points():
    r = jnp.concatenate([jnp.linspace(0.0, 1.0, 4001), jnp.asarray([P.b, P.b_lam, 1.0])])

    def f(x):
        return conductance_function(x, P.b, P.b_lam)

    @jax.jit
    def both(r):
        _, d1, d2 = conductance_derivatives(r, P.b, P.b_lam)
        return d1, d2, jax.vmap(jax.grad(f))(r), jax.vmap(jax.grad(jax.grad(f)))(r)

    d1, d2, g1, g2 = both(r)
    assert _rel(d1, g1) < 1e-13
    assert _rel(d2, g2) < 1e-13


def test_mass_flow_partials_match_autodiff():
    (_, _, p1, p2), u, _ = _states()
    flows = jax.vmap(lambda a, b, c: jnp.stack(mass_flows_and_slopes(a, b, c, P)))
    jac = jax.vmap(
        jax.jacfwd(lambda a, b, c: jnp.stack(mass_flows_and_slopes(a, b, c, P)), (0, 1, 2))
    )

    @jax.jit
    def both(p1, p2, u):
        return mass_flow_partials(p1, p2, u, P), flows(p1, p2, u), jac(p1, p2, u)

    (mdot, slope, dm_du, ds_dp, ds_du), values, (d_p1, d_p2, d_u) = both(p1, p2, u)
    for i in range(2):
        assert _rel(mdot[i], values[:, i]) < 1e-14
        assert _rel(slope[i], values[:, 2 + i]) < 1e-14
        assert _rel(dm_du[i], d_u[:, i]) < 1e-13
        assert _rel(ds_du[i], d_u[:, 2 + i]) < 1e-13
        assert _rel(ds_dp[i], (d_p1, d_p2)[i][:, 2 + i]) < 1e-13
    assert float(jnp.max(jnp.abs(d_p2[:, 0]))) == 0.0  # ṁ1 does not depend on p2


@pytest.mark.parametrize("x_as_array", [False, True])
@pytest.mark.parametrize("effects", [False, True])
def test_dynamics_rule_matches_autodiff_forward_and_reverse(x_as_array, effects):
    x, u, key = _states()
    dx, du = _tangents(key, u.shape[0])
    params = P
    if effects:
        # 5 states: bristle deflections up to ±1.5 Fs/σ0, on both sides of the sliding value,
        # and velocities around the Stribeck range and exactly 0.
        kz, kv = jax.random.split(key)
        n = u.shape[0]
        z = 1.5 * P_EFFECTS.Fs / P_EFFECTS.sigma0 * (2.0 * jax.random.uniform(kz, (n,)) - 1.0)
        v = x[1].at[200:400].set(0.02 * jax.random.normal(kv, (200,))).at[400:410].set(0.0)
        x = (x[0], v, x[2], x[3], z)
        dx = dx + (1e-5 * jax.random.normal(jax.random.PRNGKey(3), (n,)),)
        params = P_EFFECTS
    if x_as_array:
        x, dx = jnp.stack(x), jnp.stack(dx)

    def rule(x, u):
        return dyn.dynamics_and_pressure_slopes(x, u, params)

    def plain(x, u):
        return dyn._dynamics_and_pressure_slopes(x, u, params)

    @jax.jit
    def forward(x, u, dx, du):
        return jax.jvp(rule, (x, u), (dx, du)), jax.jvp(plain, (x, u), (dx, du))

    @jax.jit
    def reverse(x, u, ct):
        return jax.vjp(rule, x, u)[1](ct), jax.vjp(plain, x, u)[1](ct)

    (out_a, tan_a), (out_b, tan_b) = forward(x, u, dx, du)
    for a, b in zip(
        jax.tree_util.tree_leaves((out_a, tan_a)), jax.tree_util.tree_leaves((out_b, tan_b))
    ):
        assert _rel(a, b) < 1e-13
    ya = out_a
    keys = jax.random.split(jax.random.PRNGKey(7), len(jax.tree_util.tree_leaves(ya)))
    ct = jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(ya),
        [jax.random.normal(k, a.shape) for k, a in zip(keys, jax.tree_util.tree_leaves(ya))],
    )
    rev_a, rev_b = reverse(x, u, ct)
    for a, b in zip(jax.tree_util.tree_leaves(rev_a), jax.tree_util.tree_leaves(rev_b)):
        assert _rel(a, b) < 1e-13


def test_dynamics_rule_plant_parameter_derivative_falls_back_to_autodiff():
    x, u, _ = _states(500)
    dP = jax.tree_util.tree_map(lambda a: 1e-3 * a, P)

    @jax.jit
    def both(x, u, P, dP):
        a = jax.jvp(lambda Q: dyn.dynamics_and_pressure_slopes(x, u, Q), (P,), (dP,))[1]
        b = jax.jvp(lambda Q: dyn._dynamics_and_pressure_slopes(x, u, Q), (P,), (dP,))[1]
        return a, b

    a, b = both(x, u, P, dP)
    for c, d in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        assert _rel(c, d) < 1e-13
    # and against a central difference in one parameter (independent of both)
    g = jax.jit(
        jax.grad(lambda m: jnp.sum(dyn.dynamics_and_pressure_slopes(x, u, P.replace(M=m))[0][1]))
    )
    plain_v = jax.jit(
        lambda m: jnp.sum(dyn._dynamics_and_pressure_slopes(x, u, P.replace(M=m))[0][1])
    )
    h = 1e-6 * P.M
    fd = (plain_v(P.M + h) - plain_v(P.M - h)) / (2 * h)
    assert abs(float(g(P.M)) - float(fd)) <= 1e-6 * abs(float(fd))


def _limiter_inputs(n=20000, seed=1):
    k = jax.random.split(jax.random.PRNGKey(seed), 12)
    yo = P.L * jax.random.uniform(k[0], (n,))
    yo = yo.at[:10].set(0.0).at[10:20].set(P.L)
    vo = 0.3 * jax.random.normal(k[1], (n,))
    vn = vo + 0.05 * jax.random.normal(k[2], (n,))
    # Pressures within a few kPa of the reservoirs, so that the bounds are often active.
    res1 = jnp.where(jax.random.uniform(k[3], (n,)) < 0.5, P.ps, P.patm)
    res2 = jnp.where(jax.random.uniform(k[4], (n,)) < 0.5, P.ps, P.patm)
    p1o, p1 = (res1 + 2e3 * jax.random.normal(kk, (n,)) for kk in k[5:7])
    p2o, p2 = (res2 + 2e3 * jax.random.normal(kk, (n,)) for kk in k[7:9])
    u = 12.0 * jax.random.uniform(k[9], (n,)) - 6.0
    u = u.at[30:40].set(0.0)
    t = jax.random.normal(k[10], (9, n)) * jnp.asarray([1e-3, 1e-2, 1e3, 1e3] * 2 + [1.0])[:, None]
    return (yo, vo, p1o, p2o), (yo + 1e-4, vn, p1, p2), u, (tuple(t[:4]), tuple(t[4:8]), t[8])


def test_limiter_rule_matches_autodiff_with_active_bounds():
    xo, xn, u, (to, tn, tu) = _limiter_inputs()
    h = 7.5e-4

    def rule(a, b, c):
        return _limit_reservoir_crossing(a, b, c, P, h)

    def plain(a, b, c):
        return _limit_plain(a, b, c, P, h)

    jvp = jax.jit(lambda f, *a: jax.jvp(f, a[:3], a[3:]), static_argnums=0)
    out_a, tan_a = jvp(rule, xo, xn, u, to, tn, tu)
    out_b, tan_b = jvp(plain, xo, xn, u, to, tn, tu)
    active = (out_b[2] != xn[2]) | (out_b[3] != xn[3])
    assert 0.1 < float(jnp.mean(active)) < 0.9  # the test visits both pieces
    assert float(jnp.max(jnp.abs(out_a - out_b))) == 0.0
    assert _rel(tan_a, tan_b) < 1e-13
    vjp = jax.jit(lambda f, ct, *a: jax.vjp(f, *a)[1](ct), static_argnums=0)
    ct = jax.random.normal(jax.random.PRNGKey(5), out_a.shape)
    for a, b in zip(
        jax.tree_util.tree_leaves(vjp(rule, ct, xo, xn, u)),
        jax.tree_util.tree_leaves(vjp(plain, ct, xo, xn, u)),
    ):
        assert float(jnp.max(jnp.abs(a - b))) <= 1e-13 * (float(jnp.max(jnp.abs(b))) + 1e-300)


def test_limiter_rule_step_size_and_parameter_derivatives():
    xo, xn, u, _ = _limiter_inputs(2000, seed=3)
    h = 7.5e-4
    dP = jax.tree_util.tree_map(lambda q: 1e-3 * q, P)

    @jax.jit
    def derivatives(xo, xn, u, P, dP, h):
        def in_h(f):
            return jax.jvp(lambda s: f(xo, xn, u, P, s), (h,), (jnp.ones_like(h),))[1]

        def in_params(f):
            return jax.jvp(lambda Q: f(xo, xn, u, Q, h), (P,), (dP,))[1]

        return [g(f) for g in (in_h, in_params) for f in (_limit_reservoir_crossing, _limit_plain)]

    a_h, b_h, a_p, b_p = derivatives(xo, xn, u, P, dP, jnp.asarray(h))
    assert _rel(a_h, b_h) < 1e-13
    assert _rel(a_p, b_p) < 1e-13


def test_ros2_step_gradient_matches_central_differences():
    # End to end through both rules: d(step)/d(p1, u) against central differences.
    x, u, _ = _states(340, seed=4)
    # Only the random samples (the first 140 sit exactly on kinks: stops, p = p_res, u = 0 or
    # u_max, where a central difference straddles two branches), kept off the stops.
    x = (jnp.clip(x[0][140:], 0.01, P.L - 0.01), x[1][140:], x[2][140:], x[3][140:])
    u = u[140:]
    h = 7.5e-4

    def out(p1, uu):
        return jnp.stack(ros2_step((x[0], x[1], p1, x[3]), uu, P, h))

    jp = jax.jit(jax.jacfwd(lambda a: out(a, u), 0))
    ju = jax.jit(jax.jacfwd(lambda b: out(x[2], b), 0))
    dp_ad = jnp.diagonal(jp(x[2]), axis1=1, axis2=2)
    du_ad = jnp.diagonal(ju(u), axis1=1, axis2=2)
    ep, eu = 1.0, 1e-5
    out = jax.jit(out)
    dp_fd = (out(x[2] + ep, u) - out(x[2] - ep, u)) / (2 * ep)
    du_fd = (out(x[2], u + eu) - out(x[2], u - eu)) / (2 * eu)
    # Error relative to each output row's scale: >= 99 % of the samples agree to 1e-6 (one may
    # straddle a branch of the valve law).
    for ad, fd in ((dp_ad, dp_fd), (du_ad, du_fd)):
        scale = jnp.max(jnp.abs(fd), axis=1, keepdims=True)
        # 1e-9: the rounding floor of the difference quotient for the position row, whose exact
        # derivative in u is 0 over one step (u reaches y through ÿ only at the next step).
        ok = jnp.abs(ad - fd) <= 1e-6 * scale + 1e-9
        assert float(jnp.min(jnp.mean(ok, axis=1))) >= 0.99


def test_ros2_step_with_effects_gradient_matches_central_differences():
    # Friction (LuGre state z), supply line and leaks on, a moving opening (u -> u_end): the
    # derivatives of one step in v, z and both openings against central differences.
    x, u, key = _states(340, seed=5)
    n = 200
    sl = slice(140, 140 + n)
    z = 0.8 * P_EFFECTS.Fs / P_EFFECTS.sigma0 * (2.0 * jax.random.uniform(key, (n,)) - 1.0)
    x = (jnp.clip(x[0][sl], 0.01, P.L - 0.01), 0.05 * x[1][sl], x[2][sl], x[3][sl], z)
    u0 = u[sl]
    u1 = u0 + 0.3 * jax.random.normal(jax.random.PRNGKey(9), (n,))
    h = 7.5e-4

    def out(v, zz, a, b):
        return jnp.stack(ros2_step((x[0], v, x[2], x[3], zz), a, P_EFFECTS, h, b))

    args = (x[1], x[4], u0, u1)
    steps = (1e-6, 1e-8, 1e-5, 1e-5)
    out_jit = jax.jit(out)
    for i, eps in enumerate(steps):
        jac = jax.jit(jax.jacfwd(lambda a, i=i: out(*args[:i], a, *args[i + 1 :])))(args[i])
        ad = jnp.diagonal(jac, axis1=1, axis2=2)
        plus = list(args)
        minus = list(args)
        plus[i] = args[i] + eps
        minus[i] = args[i] - eps
        fd = (out_jit(*plus) - out_jit(*minus)) / (2 * eps)
        scale = jnp.max(jnp.abs(fd), axis=1, keepdims=True)
        ok = jnp.abs(ad - fd) <= 1e-5 * scale + 1e-9
        assert float(jnp.min(jnp.mean(ok, axis=1))) >= 0.97, (i, jnp.mean(ok, axis=1))
