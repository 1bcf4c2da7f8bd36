"""ISO 6358 orifice flow of the proportional valve, thesis (2.26)–(2.32), (2.42)–(2.43).

Differences from the thesis, on purpose (docs/thesis_reading.md "Exhaust choking",
"Plant model"):

* The flow function ψ is evaluated at the **real** pressure ratio in both directions (filling and
  exhaust); the thesis' "exhaust always choked" (Table 2.1, cases 1 and 5) is false for a 2 bar
  gauge supply whenever the exhausting chamber is below ≈ 1.92 bar.
* Near ratio 1 the subsonic branch ``sqrt(1 - q²)`` has an infinite slope (stiff ODE, NaN
  gradients). Above ``b_lam`` it is replaced by a quadratic in ``s = 1 - r`` that matches value
  *and* slope at ``b_lam`` and is zero at ``r = 1``: ψ is C¹ on [0, 1] and its slope at ``r = 1``
  is finite (1.5× the slope of the usual linear blend).
* Flow reverses when the downstream pressure exceeds the upstream one (a chamber compressed above
  supply while connected to it); the signed flow is C¹ across equal pressures.

All functions are NaN-free in value and gradient for positive pressures, including ratio 1,
``u = 0``, ``p = patm`` and ``p = ps`` (every ``sqrt`` sees an argument bounded away from 0, and
no branch that ``jnp.where`` discards can produce a NaN).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from ._select import clip
from .params import PlantParams

VALVE_RATES = "pneujax.valve_rates"
"""``checkpoint_name`` of ``(φ, ∂φ/∂p, ∂²φ/∂p²)`` per chamber in :func:`mass_flow_partials` (for
``jax.checkpoint`` policies; an identity outside them)."""


def _laminar_coefficients(b, b_lam):
    """``(a, c)`` of the laminar branch ``ψ = s (a + c s)``, ``s = 1 − r``: it matches the value
    and the slope of the subsonic branch at ``r = b_lam`` and is zero at ``r = 1``."""
    one_minus_b = 1.0 - b
    q0 = (b_lam - b) / one_minus_b
    psi0 = jnp.sqrt(1.0 - q0 * q0)
    g = q0 / (one_minus_b * psi0)  # −dψ/dr of the subsonic branch at b_lam
    s0 = 1.0 - b_lam
    c = (g * s0 - psi0) / (s0 * s0)
    a = g - 2.0 * c * s0
    return a, c


def _psi_subsonic(r, b, b_lam):
    # Evaluated at a ratio clipped into [b, b_lam], so sqrt never sees 0 (no NaN gradient).
    q = (clip(r, b, b_lam) - b) * (1.0 / (1.0 - b))
    return jnp.sqrt(1.0 - q * q)


def flow_function(r, b, b_lam):
    """ψ(r) of (2.27)/(2.28) with a C¹ laminar branch for ``r > b_lam``.

    Args:
        r: Pressure ratio ``p_downstream / p_upstream`` in [0, 1], dimensionless.
        b: Critical pressure ratio, dimensionless.
        b_lam: Start of the laminar branch, in (b, 1).

    Returns:
        ψ in [0, 1]: 1 when choked (``r <= b``), ``sqrt(1 - ((r - b)/(1 - b))²)`` subsonic,
        and ``a s + c s²`` (``s = 1 - r``) on the laminar branch.
    """
    a, c = _laminar_coefficients(b, b_lam)
    s = 1.0 - clip(r, b_lam, 1.0)
    psi_lam = s * (a + c * s)
    return jnp.where(r <= b, 1.0, jnp.where(r < b_lam, _psi_subsonic(r, b, b_lam), psi_lam))


def conductance_function(r, b, b_lam):
    """φ(r) = ψ(r) / (1 − r), dimensionless, finite on [0, 1] (φ(1) = a, the laminar slope).

    With it the orifice law reads ``ṁ = C ρ0 φ(r) (p_from − p_to)`` in either direction (since
    ``p_u (1 − r) = |p_from − p_to|``): a relaxation towards the reservoir pressure whose rate
    ``C ρ0 φ`` is also the exact *secant* slope ``−∂ṁ/∂p`` between the chamber and the reservoir.
    The integrator uses that slope (:mod:`pneujax.integrator`).
    """
    return conductance_derivatives(r, b, b_lam)[0]


def conductance_derivatives(r, b, b_lam):
    """``(φ, φ′, φ″)`` of :func:`conductance_function` in closed form, branch by branch.

    With ``s = 1 − r``, ``β = 1/(1 − b)``, ``q = β (r − b)`` and ``ψ = sqrt(1 − q²)``:
    ``φ′ = ψ′/s + φ/s`` and ``φ″ = ψ″/s + 2 φ′/s`` with ``ψ′ = −β q/ψ``, ``ψ″ = −β²/ψ³`` on the
    subsonic branch (``ψ = 1``, ``ψ′ = ψ″ = 0`` when choked); ``φ′ = −c``, ``φ″ = 0`` on the
    laminar one (``r <= b`` choked, ``r < b_lam`` subsonic, as in :func:`flow_function`). ``φ``
    is :func:`conductance_function` (which returns this first output); the simulation's derivative
    rule (:mod:`pneujax.dynamics`) needs ``φ″``.
    """
    a, c = _laminar_coefficients(b, b_lam)
    beta = 1.0 / (1.0 - b)
    choked = r <= b
    laminar = r >= b_lam
    q = (clip(r, b, b_lam) - b) * beta
    psi_sub = jnp.sqrt(1.0 - q * q)
    psi = jnp.where(choked, 1.0, psi_sub)
    inv_psi = 1.0 / psi_sub
    dpsi = jnp.where(choked, 0.0, -beta * q * inv_psi)
    d2psi = jnp.where(choked, 0.0, -(beta * beta) * inv_psi * inv_psi * inv_psi)
    inv_s = 1.0 / (1.0 - jnp.where(laminar, 0.0, r))  # 1 − r ≥ 1 − b_lam > 0 where used
    phi_sub = psi * inv_s
    dphi_sub = (dpsi + phi_sub) * inv_s
    d2phi_sub = (d2psi + 2.0 * dphi_sub) * inv_s
    s_lam = 1.0 - clip(r, b_lam, 1.0)
    return (
        jnp.where(laminar, a + c * s_lam, phi_sub),
        jnp.where(laminar, -c, dphi_sub),
        jnp.where(laminar, 0.0, d2phi_sub),
    )


def orifice_flow(p_from, p_to, conductance, params: PlantParams):
    """Signed mass flow from the port at ``p_from`` to the port at ``p_to``, kg/s, (2.28).

    ``ṁ = C ρ0 p_u ψ(p_d / p_u)`` with ``p_u = max``, ``p_d = min`` of the two pressures and the
    sign of ``p_from − p_to``; computed as ``C ρ0 φ(r) (p_from − p_to)``
    (:func:`conductance_function`). Pressures in Pa absolute, ``conductance`` in m³/(s·Pa).
    """
    return conductance * params.rho0 * orifice_rate(p_from, p_to, params) * (p_from - p_to)


def orifice_rate(p_a, p_b, params: PlantParams):
    """``φ(p_lo / p_hi)`` of two port pressures (symmetric in its arguments), dimensionless."""
    return _rate_derivatives(p_a, p_b, params)[0]


def _rate_derivatives(p_res, p, params: PlantParams):
    """``φ``, ``∂φ/∂p`` (1/Pa) and ``∂²φ/∂p²`` (1/Pa²) for a chamber at ``p`` and a port at
    ``p_res``: ``r = p/p_res`` when the chamber is downstream, else ``r = p_res/p``."""
    forward = p_res >= p  # the chamber is downstream: r = p / p_res
    p_up = jnp.where(forward, p_res, p)
    p_down = jnp.where(forward, p, p_res)
    inv_up = 1.0 / p_up
    r = p_down * inv_up
    dr_dp = jnp.where(forward, inv_up, -r * inv_up)
    d2r_dp2 = jnp.where(forward, 0.0, 2.0 * r * inv_up * inv_up)
    phi, dphi_dr, d2phi_dr2 = conductance_derivatives(r, params.b, params.b_lam)
    return phi, dphi_dr * dr_dp, d2phi_dr2 * dr_dp * dr_dp + dphi_dr * d2r_dp2


def supply_path(C, params: PlantParams):
    """Conductance of the valve's supply path in series with the supply line, and its slope.

    ``C_eff = C / sqrt(1 + (C/c_supply)²)``, i.e. ``1/C_eff² = 1/C² + 1/c_supply²`` (two
    turbulent orifices in series, exact for incompressible flow; :attr:`PlantParams.c_supply`),
    m³/(s·Pa), and ``dC_eff/dC = (1 + (C/c_supply)²)^(−3/2)``. ``c_supply = 0`` is an ideal
    supply: ``C_eff = C``, slope 1.
    """
    on = params.c_supply > 0.0
    ratio = C / jnp.where(on, params.c_supply, 1.0)
    inv = 1.0 / jnp.sqrt(1.0 + ratio * ratio)
    return jnp.where(on, C * inv, C), jnp.where(on, inv * inv * inv, 1.0)


def valve_ports(u, params: PlantParams):
    """Reservoir pressures seen by chambers 1 and 2 (Pa) and the conductances of their paths
    (m³/(s·Pa)): ``(res1, res2, C1, C2)``.

    ``u ≥ 0``: chamber 1 ↔ supply, chamber 2 ↔ atmosphere; ``u < 0``: the reverse. The
    valve's conductance is ``C(u) = c_valve·|u|`` with ``u`` saturated to ±``u_max`` (0 when
    ``u = 0``: closed); the path to the supply has ``C`` in series with the supply line
    (:func:`supply_path`), the path to the atmosphere ``C`` itself.
    """
    return _ports(u, params)[:4]


def _ports(u, params: PlantParams):
    u = clip(u, -params.u_max, params.u_max)
    positive = u >= 0.0
    res1 = jnp.where(positive, params.ps, params.patm)
    res2 = jnp.where(positive, params.patm, params.ps)
    C = params.c_valve * jnp.abs(u)
    C_sup, dC_sup = supply_path(C, params)
    one = jnp.ones_like(dC_sup)
    return (
        res1,
        res2,
        jnp.where(positive, C_sup, C),
        jnp.where(positive, C, C_sup),
        jnp.where(positive, dC_sup, one),
        jnp.where(positive, one, dC_sup),
    )


def mass_flows(p1, p2, u, params: PlantParams):
    """Mass flows into chambers 1 and 2, kg/s, for valve command ``u`` in V (±u_max).

    ``u > 0``: supply → chamber 1 and chamber 2 → atmosphere; ``u < 0``: supply → chamber 2 and
    chamber 1 → atmosphere; ``u = 0``: closed. The conductance is ``C(u) = c_valve·|u|`` (App. A's
    ``C(u) = 0.8 u``, unit: docs/thesis_reading.md "Valve unit"). ``u`` is saturated to ±``u_max``.

    Returns:
        ``(mdot1, mdot2)``: flows *into* the chambers (negative when they exhaust).
    """
    mdot1, mdot2, _, _ = mass_flows_and_slopes(p1, p2, u, params)
    return mdot1, mdot2


def mass_flows_and_slopes(p1, p2, u, params: PlantParams):
    """Flows into the chambers (kg/s) and their slopes ``∂ṁ_i/∂p_i`` (kg/(s·Pa), ≤ 0 in
    practice), from ``ṁ_i = C ρ0 φ(r_i) (p_res,i − p_i)``: the tangent, computed from
    ``φ`` and ``φ'`` only (cheaper than a JVP of the whole state equation)."""
    (mdot1, mdot2), (s1, s2), *_ = mass_flow_partials(p1, p2, u, params)
    return mdot1, mdot2, s1, s2


def mass_flow_partials(p1, p2, u, params: PlantParams):
    """:func:`mass_flows_and_slopes` and the partial derivatives of its outputs, per chamber.

    Returns ``(mdot, slope, dmdot_du, dslope_dp, dslope_du)``, each a pair (chamber 1, chamber
    2): ``ṁ_i`` (kg/s), ``s_i = ∂ṁ_i/∂p_i`` (kg/(s·Pa)), ``∂ṁ_i/∂u`` (kg/(s·V)),
    ``∂s_i/∂p_i`` (kg/(s·Pa²)) and ``∂s_i/∂u`` (kg/(s·Pa·V)). ``ṁ_i`` does not depend on the
    other chamber's pressure; the reservoir pressures are piecewise constant in ``u``. From
    ``ṁ = k φ d`` with ``k = C(u) ρ0``, ``d = p_res − p``: ``∂s/∂p = k (φ_pp d − 2 φ_p)``,
    ``∂ṁ/∂u = k_u φ d`` and ``∂s/∂u = k_u (φ_p d − φ)``, with ``k_u = ± ρ0 c_valve dC_i/dC``
    (the sign of ``u``, + at 0 like the derivative of ``jnp.abs``; ``dC_i/dC`` the slope of the
    supply path, :func:`supply_path`, or 1) inside ±u_max and 0 outside (the command saturates).
    """
    res1, res2, cond1, cond2, dc1, dc2 = _ports(u, params)
    u_c = clip(u, -params.u_max, params.u_max)
    inside = (u >= -params.u_max) & (u <= params.u_max)
    k_u = jnp.where(inside, params.rho0 * params.c_valve * jnp.where(u_c >= 0.0, 1.0, -1.0), 0.0)
    out = []
    for res, p, cond, dc in ((res1, p1, cond1, dc1), (res2, p2, cond2, dc2)):
        k = cond * params.rho0
        k_u_i = k_u * dc
        phi, phi_p, phi_pp = (
            checkpoint_name(a, VALVE_RATES) for a in _rate_derivatives(res, p, params)
        )
        d = res - p
        out.append(
            (
                k * phi * d,
                k * (phi_p * d - phi),
                k_u_i * phi * d,
                k * (phi_pp * d - 2.0 * phi_p),
                k_u_i * (phi_p * d - phi),
            )
        )
    return tuple(zip(*out, strict=True))
