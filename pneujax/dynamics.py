"""State equations of the piston, thesis (2.34)–(2.37), and the cascade form (2.46)–(2.50).

State ``x = [y, ẏ, p1, p2]``: position m (0 at the chamber-1 end stop), velocity m/s, chamber
pressures Pa absolute. Input ``u``: valve command in V, ±5 about the 5 V offset (Remark 1).

Chamber 2 uses the **physical** sign ``+ p2 A2 ẏ`` (it is compressed when ``y`` grows); the thesis
prints ``− p2 ẏ A2`` in (2.25), (2.37) and (2.50), a sign slip that would make the pneumatic
stiffness of chamber 2 negative (NOTES.md).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._select import clip
from .params import PlantParams
from .valve import mass_flows, mass_flows_and_slopes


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
        x: State ``[y, ẏ, p1, p2]`` (m, m/s, Pa, Pa), shape ``(4,)``.
        u: Valve command, V (saturated to ±``params.u_max``).
        params: Plant parameters.

    Returns:
        ``[ẏ, ÿ, ṗ1, ṗ2]`` in m/s, m/s², Pa/s, Pa/s. At an end stop the acceleration that would
        push the piston further into the stop is zero (the stop takes the force).
    """
    return jnp.stack(dynamics_and_pressure_slopes(x, u, params)[0])


def dynamics_and_pressure_slopes(x, u, params: PlantParams):
    """``([ẏ, ÿ, ṗ1, ṗ2], (w1, w2))``: the state derivative as a tuple, and the slopes
    ``w_i ≈ ∂ṗ_i/∂p_i`` (1/s) that the integrator uses as its W matrix.

    ``w_i = γ/V_i (R T s_i ∓ A_i ẏ)`` = ``∂ṗ_i/∂p_i`` exactly, with ``s_i = ∂ṁ_i/∂p_i`` from
    :func:`pneujax.valve.mass_flows_and_slopes`.
    """
    y, v, p1, p2 = x[0], x[1], x[2], x[3]
    mdot1, mdot2, s1, s2 = mass_flows_and_slopes(p1, p2, u, params)
    V1, V2 = chamber_volumes(y, params)
    acc = (piston_force(p1, p2, params) - params.Fv * v) * (1.0 / params.M)  # (2.5)/(2.35)
    at_low = (y <= 0.0) & (v <= 0.0) & (acc < 0.0)
    at_high = (y >= params.L) & (v >= 0.0) & (acc > 0.0)
    acc = jnp.where(at_low | at_high, 0.0, acc)
    RT = params.R * params.T
    g1 = params.gamma / V1
    g2 = params.gamma / V2
    dp1 = g1 * (mdot1 * RT - p1 * params.A1 * v)  # (2.24)/(2.36)
    dp2 = g2 * (mdot2 * RT + p2 * params.A2 * v)  # physical sign, cf. (2.37)
    w1 = g1 * (s1 * RT - params.A1 * v)
    w2 = g2 * (s2 * RT + params.A2 * v)
    return (v, acc, dp1, dp2), (w1, w2)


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
