"""ISO 6358 orifice flow of the proportional valve, thesis (2.26)–(2.32), (2.42)–(2.43).

Differences from the thesis, on purpose (NOTES.md):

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

from .params import PlantParams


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
    one_minus_b = 1.0 - b
    # Subsonic branch, evaluated at a ratio clipped into [b, b_lam] so sqrt never sees 0.
    q = (jnp.clip(r, b, b_lam) - b) / one_minus_b
    psi_sub = jnp.sqrt(1.0 - q * q)
    # Laminar branch: value psi0 and slope dpsi/dr = -g at r = b_lam, zero at r = 1.
    q0 = (b_lam - b) / one_minus_b
    psi0 = jnp.sqrt(1.0 - q0 * q0)
    g = q0 / (one_minus_b * psi0)
    s0 = 1.0 - b_lam
    c = (g * s0 - psi0) / (s0 * s0)
    a = g - 2.0 * c * s0
    # Clip with `where`, not `jnp.clip`: the clip's gradient is 1/2 at its bounds, and r = 1
    # exactly (equal pressures, e.g. a chamber settled at supply) would get half the slope.
    s = 1.0 - jnp.where(r < b_lam, b_lam, jnp.where(r > 1.0, 1.0, r))
    psi_lam = s * (a + c * s)
    return jnp.where(r <= b, 1.0, jnp.where(r < b_lam, psi_sub, psi_lam))


def orifice_flow(p_from, p_to, conductance, params: PlantParams):
    """Signed mass flow from the port at ``p_from`` to the port at ``p_to``, kg/s, (2.28).

    ``ṁ = C ρ0 p_u ψ(p_d / p_u)`` with ``p_u = max``, ``p_d = min`` of the two pressures and the
    sign of ``p_from - p_to``. Pressures in Pa absolute, ``conductance`` in m³/(s·Pa).
    """
    forward = p_from >= p_to
    p_up = jnp.where(forward, p_from, p_to)
    p_down = jnp.where(forward, p_to, p_from)
    psi = flow_function(p_down / p_up, params.b, params.b_lam)
    sign = jnp.where(forward, 1.0, -1.0)
    return sign * conductance * params.rho0 * p_up * psi


def mass_flows(p1, p2, u, params: PlantParams):
    """Mass flows into chambers 1 and 2, kg/s, for valve command ``u`` in V (±u_max).

    ``u > 0``: supply → chamber 1 and chamber 2 → atmosphere; ``u < 0``: supply → chamber 2 and
    chamber 1 → atmosphere; ``u = 0``: closed. The conductance is ``C(u) = c_valve·|u|`` (App. A's
    ``C(u) = 0.8 u``, unit per NOTES.md). ``u`` is saturated to ±``u_max``.

    Returns:
        ``(mdot1, mdot2)``: flows *into* the chambers (negative when they exhaust).
    """
    u = jnp.clip(u, -params.u_max, params.u_max)
    c_pos = params.c_valve * jnp.maximum(u, 0.0)
    c_neg = params.c_valve * jnp.maximum(-u, 0.0)
    mdot1 = orifice_flow(params.ps, p1, c_pos, params) + orifice_flow(
        params.patm, p1, c_neg, params
    )
    mdot2 = orifice_flow(params.patm, p2, c_pos, params) + orifice_flow(
        params.ps, p2, c_neg, params
    )
    return mdot1, mdot2
