"""State equations of the piston, thesis (2.34)–(2.37), and the cascade form (2.46)–(2.50).

State ``x = [y, ẏ, p1, p2]``: position m (0 at the chamber-1 end stop), velocity m/s, chamber
pressures Pa absolute. Input ``u``: valve command in V, ±5 about the 5 V offset (Remark 1).

Chamber 2 uses the **physical** sign ``+ p2 A2 ẏ`` (it is compressed when ``y`` grows); the thesis
prints ``− p2 ẏ A2`` in (2.25), (2.37) and (2.50), a sign slip that would make the pneumatic
stiffness of chamber 2 negative (docs/thesis_reading.md "Chamber 2 sign").
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from ._ad import dense, fallback_tangent, is_zero
from ._select import clip
from .params import PlantParams
from .valve import mass_flow_partials, mass_flows, mass_flows_and_slopes

VALVE_PARTIALS = "pneujax.valve_partials"
"""``checkpoint_name`` of the valve-law partials in the derivative rule of
:func:`dynamics_and_pressure_slopes` (for ``jax.checkpoint`` policies)."""


def chamber_volumes(y, params: PlantParams):
    """Volumes of chambers 1 and 2, m³: ``V10 + A1 y`` and ``V20 + A2 (L - y)``.

    ``y`` is clipped to [0, L] so that a state slightly past a stop never gives a volume below the
    dead volume.
    """
    yc = clip(y, 0.0, params.L)
    return params.V10 + params.A1 * yc, params.V20 + params.A2 * (params.L - yc)


def piston_force(p1, p2, params: PlantParams):
    """Pneumatic force ``x_f = A1 (p1 − patm) − A2 (p2 − patm)``, N, (2.46)."""
    return params.A1 * (p1 - params.patm) - params.A2 * (p2 - params.patm)


def dynamics(x, u, params: PlantParams):
    """Time derivative ``dx/dt`` of the state, (2.34)–(2.37) with the physical chamber-2 sign.

    Args:
        x: State ``[y, ẏ, p1, p2]`` (m, m/s, Pa, Pa), shape ``(4,)``, or ``[y, ẏ, p1, p2, z]``
            with the LuGre bristle deflection ``z`` (m), shape ``(5,)``; a 4-state ``x`` has
            ``z = 0``.
        u: Valve opening, V of equivalent command (saturated to ±``params.u_max``): the command
            itself for an ideal valve (:mod:`pneujax.plant` maps a command through the delay,
            the spool and the dead band).
        params: Plant parameters.

    Returns:
        ``[ẏ, ÿ, ṗ1, ṗ2]`` (m/s, m/s², Pa/s, Pa/s), and ``ż`` (m/s) for a 5-state ``x``. At an
        end stop the acceleration that would push the piston further into the stop is zero (the
        stop takes the force).
    """
    out = dynamics_and_pressure_slopes(x, u, params)[0]
    return jnp.stack(out[: len(x)])


class Friction(NamedTuple):
    """The LuGre terms of one state (:func:`friction`)."""

    force: jax.Array  # σ0 z + σ1 ż, N (0 when off)
    zdot: jax.Array  # ż, m/s
    wz: jax.Array  # ∂ż/∂z = −σ0 |v| / g, 1/s (the integrator's W entry)
    rate: jax.Array  # σ0 |v| / g, 1/s
    on: jax.Array  # max(Fc, Fs) > 0
    inv_g: jax.Array  # 1/g(v), 1/N (1 when off)
    dg_dv: jax.Array  # g'(v), N·s/m


def friction(v, z, params: PlantParams) -> Friction:
    """LuGre friction beyond the viscous term (Canudas de Wit et al. 1995).

    ``g(v) = Fc + (Fs − Fc) exp(−(v/vs)²)`` (N; ``Fs = 0`` reads as ``Fc``),
    ``ż = v − σ0 |v| z / g(v)`` (m/s) and the bristle force ``F = σ0 z + σ1 ż`` (N), which
    adds to ``Fv ẏ``. Off (``F = ż = 0``) unless ``max(Fc, Fs) > 0``.

    Returns:
        :class:`Friction`: the force, the bristle rate, the W entry ``w_z``, and the pieces the
        derivative rule of :func:`dynamics_and_pressure_slopes` reuses.
    """
    peak = jnp.where(params.Fs > 0.0, params.Fs, params.Fc)
    on = peak > 0.0
    e_v = jnp.exp(-jnp.square(v / params.vs))
    g = params.Fc + (peak - params.Fc) * e_v
    inv_g = 1.0 / jnp.where(on, g, 1.0)
    rate = params.sigma0 * jnp.abs(v) * inv_g
    zdot = jnp.where(on, v - rate * z, 0.0)
    force = jnp.where(on, params.sigma0 * z + params.sigma1 * zdot, 0.0)
    dg_dv = (peak - params.Fc) * e_v * (-2.0 * v / (params.vs * params.vs))
    return Friction(force, zdot, jnp.where(on, -rate, 0.0), rate, on, inv_g, dg_dv)


def leak_flows(p1, p2, params: PlantParams):
    """Laminar leak flows into chambers 1 and 2 (kg/s) and their slopes ``∂ṁ_i/∂p_i``
    (kg/(s·Pa)): the piston seal (``c_leak``, chamber 1 ↔ 2) and the valve's internal leak
    (``c_leak_valve``, each chamber ↔ supply and ↔ atmosphere); ``ṁ = ρ0 c Δp``."""
    seal = params.rho0 * params.c_leak
    lv = params.rho0 * params.c_leak_valve
    m_seal = seal * (p2 - p1)  # into chamber 1
    l1 = m_seal + lv * ((params.ps - p1) + (params.patm - p1))
    l2 = lv * ((params.ps - p2) + (params.patm - p2)) - m_seal
    slope = -(seal + 2.0 * lv)
    return l1, l2, slope


def _state_of(x):
    """``(y, v, p1, p2, z)`` of a 4- or 5-state ``x`` (z = 0 for 4 states)."""
    if len(x) == 5:
        return x[0], x[1], x[2], x[3], x[4]
    return x[0], x[1], x[2], x[3], jnp.zeros_like(x[1])


def _state_equations(x, u, params: PlantParams, mdot, slope):
    """The state derivative and W entries from the valve flows ``mdot`` and slopes ``slope``."""
    y, v, p1, p2, z = _state_of(x)
    V1, V2 = chamber_volumes(y, params)
    fr = friction(v, z, params)
    acc = (piston_force(p1, p2, params) - params.Fv * v - fr.force) * (1.0 / params.M)  # (2.5)
    at_low = (y <= 0.0) & (v <= 0.0) & (acc < 0.0)
    at_high = (y >= params.L) & (v >= 0.0) & (acc > 0.0)
    stopped = at_low | at_high
    acc = jnp.where(stopped, 0.0, acc)
    l1, l2, l_slope = leak_flows(p1, p2, params)
    RT = params.R * params.T
    g1 = params.gamma / V1
    g2 = params.gamma / V2
    dp1 = g1 * ((mdot[0] + l1) * RT - p1 * params.A1 * v)  # (2.24)/(2.36)
    dp2 = g2 * ((mdot[1] + l2) * RT + p2 * params.A2 * v)  # physical sign, cf. (2.37)
    w1 = g1 * ((slope[0] + l_slope) * RT - params.A1 * v)
    w2 = g2 * ((slope[1] + l_slope) * RT + params.A2 * v)
    return ((v, acc, dp1, dp2, fr.zdot), (w1, w2, fr.wz)), (V1, V2, g1, g2, stopped, fr)


def _dynamics_and_pressure_slopes(x, u, params: PlantParams):
    mdot1, mdot2, s1, s2 = mass_flows_and_slopes(x[2], x[3], u, params)
    return _state_equations(x, u, params, (mdot1, mdot2), (s1, s2))[0]


@jax.custom_jvp
def dynamics_and_pressure_slopes(x, u, params: PlantParams):
    """``([ẏ, ÿ, ṗ1, ṗ2, ż], (w1, w2, w_z))``: the state derivative as a tuple, and the slopes
    ``w_i ≈ ∂ṗ_i/∂p_i`` and ``w_z = ∂ż/∂z`` (1/s) that the integrator uses as its W matrix.

    ``x`` is ``(y, v, p1, p2)`` (then ``z = 0``) or ``(y, v, p1, p2, z)``.
    ``w_i = γ/V_i (R T (s_i + s_leak) ∓ A_i ẏ)`` = ``∂ṗ_i/∂p_i`` exactly, with
    ``s_i = ∂ṁ_i/∂p_i`` from :func:`pneujax.valve.mass_flows_and_slopes` and ``s_leak`` from
    :func:`leak_flows`; ``w_z`` from :func:`friction`.

    Derivatives: a hand-written rule (:func:`_dynamics_jvp`) gives the exact derivative in
    ``x`` and ``u`` from the closed-form partials of the valve law
    (:func:`pneujax.valve.mass_flow_partials`), of the LuGre law and of the leaks: about 60
    operations per call instead of automatic differentiation through the three branches of φ and
    the nested derivative that gives the slopes. Reverse mode transposes the same rule.
    Derivatives in the plant parameters fall back to automatic differentiation (only computed
    when asked for).
    """
    return _dynamics_and_pressure_slopes(x, u, params)


@partial(dynamics_and_pressure_slopes.defjvp, symbolic_zeros=True)
def _dynamics_jvp(primals, tangents):
    x, u, params = primals
    dx, du, dparams = tangents
    y, v, p1, p2, z = _state_of(x)
    # Named so that a rematerialised scan may keep them (pneujax._simulate saves them per sample:
    # the backward pass then skips re-evaluating the valve law's derivatives).
    partials = jax.tree_util.tree_map(
        lambda a: checkpoint_name(a, VALVE_PARTIALS), mass_flow_partials(p1, p2, u, params)
    )
    mdot, slope, dmdot_du, dslope_dp, dslope_du = partials
    out, (V1, V2, g1, g2, stopped, fr) = _state_equations(x, u, params, mdot, slope)
    (_, acc, f1, f2, zdot), (w1, w2, wz) = out

    n = len(x)
    if is_zero(dx):  # x given as one array whose tangent is zero
        dx = [dx] * n
    dy, dv, dp1, dp2 = (dense(dx[i], x[i]) for i in range(4))
    dz = dense(dx[4], x[4]) if n == 5 else jnp.zeros_like(v)
    du = dense(du, u)
    A1, A2, RT = params.A1, params.A2, params.R * params.T
    # γ/V_i changes with y inside the stroke (chamber_volumes clips y to [0, L]).
    dy_in = jnp.where((y >= 0.0) & (y <= params.L), dy, 0.0)
    e1 = -(A1 / V1) * dy_in  # d(γ/V1) / (γ/V1)
    e2 = (A2 / V2) * dy_in
    # Leaks: linear in the pressures.
    seal, lv = params.rho0 * params.c_leak, params.rho0 * params.c_leak_valve
    dl1 = seal * (dp2 - dp1) - 2.0 * lv * dp1
    dl2 = seal * (dp1 - dp2) - 2.0 * lv * dp2
    dm1 = slope[0] * dp1 + dmdot_du[0] * du + dl1
    dm2 = slope[1] * dp2 + dmdot_du[1] * du + dl2
    ds1 = dslope_dp[0] * dp1 + dslope_du[0] * du
    ds2 = dslope_dp[1] * dp2 + dslope_du[1] * du
    # LuGre: rate = σ0 |v| / g(v), ż = v − rate z, F = σ0 z + σ1 ż (zero when off: ż = 0).
    on, inv_g = fr.on, fr.inv_g
    dg = fr.dg_dv * dv
    d_abs_v = jnp.where(v >= 0.0, dv, -dv)  # as jax differentiates |v| (+1 at v = 0)
    d_rate = params.sigma0 * (d_abs_v - jnp.abs(v) * dg * inv_g) * inv_g
    d_zdot = jnp.where(on, dv - d_rate * z - fr.rate * dz, 0.0)
    d_flug = jnp.where(on, params.sigma0 * dz + params.sigma1 * d_zdot, 0.0)
    d_wz = jnp.where(on, -d_rate, 0.0)
    d_acc = jnp.where(
        stopped, 0.0, (A1 * dp1 - A2 * dp2 - params.Fv * dv - d_flug) * (1.0 / params.M)
    )
    d_f1 = e1 * f1 + g1 * (RT * dm1 - A1 * (v * dp1 + p1 * dv))
    d_f2 = e2 * f2 + g2 * (RT * dm2 + A2 * (v * dp2 + p2 * dv))
    d_w1 = e1 * w1 + g1 * (RT * ds1 - A1 * dv)
    d_w2 = e2 * w2 + g2 * (RT * ds2 + A2 * dv)
    d_out = ((dv, d_acc, d_f1, d_f2, d_zdot), (d_w1, d_w2, d_wz))

    d_par = fallback_tangent(lambda P: _dynamics_and_pressure_slopes(x, u, P), params, dparams)
    if d_par is not None:
        d_out = jax.tree_util.tree_map(jnp.add, d_out, d_par)
    return out, d_out


def gamma_bar(x, u, params: PlantParams):
    """γ̄ of (2.49): the gain from the signed conductance ``C(u)`` to the force rate.

    ``ẋ_f = γ̄ C(u) + b(t) ẏ`` (2.48), with ``C(u) = c_valve·u`` in m³/(s·Pa) (signed), so γ̄ is
    in (N/s)/(m³/(s·Pa)). γ̄1 = ṁ1/C and γ̄2 = −ṁ2/C of (2.42)–(2.43) are evaluated at the real
    pressure ratio for the valve direction given by the sign of ``u`` (``u >= 0``: supply →
    chamber 1). Both are ≥ 0, so γ̄ ≥ 0 (Remark 2).
    """
    y, p1, p2 = x[0], x[2], x[3]
    V1, V2 = chamber_volumes(y, params)
    u_dir = jnp.where(u >= 0.0, params.u_max, -params.u_max)
    mdot1, mdot2 = mass_flows(p1, p2, u_dir, params)
    c_dir = params.c_valve * u_dir
    k = params.gamma * params.R * params.T
    return (params.A1 * k / V1 * mdot1 - params.A2 * k / V2 * mdot2) / c_dir


def b_coefficient(x, params: PlantParams):
    """b(t) of (2.50) with the physical chamber-2 sign, N·s/m² (force rate per velocity).

    ``b = −γ (A1² x3 / V1 + A2² x4 / V2)``: both chambers oppose motion (the thesis' printed
    ``−`` between the two terms follows from the sign slip in (2.37)).
    """
    y, p1, p2 = x[0], x[2], x[3]
    V1, V2 = chamber_volumes(y, params)
    return -params.gamma * (params.A1**2 * p1 / V1 + params.A2**2 * p2 / V2)
