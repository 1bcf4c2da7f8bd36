"""Sliding-mode control after Ning & Bone (2005), thesis (3.2)–(3.8).

Model (3.2): ``G(s) = Y/U = n0 / (s (s² + d2 s + d1))``, i.e. ``y⃛ = −d2 ÿ − d1 ẏ + n0 u``, with
the identified ``n0 = 12051``, ``d2 = 10002.6``, ``d1 = 25641`` (the same for all trajectories).

* Sliding surface (3.4): ``s = Δÿ + 2λ Δẏ + λ² Δy`` (m/s²), ``Δ· = · − ·_d``.
* Switching term (3.6)–(3.7): ``u_s = −k_s sat(s/φ)``, ``sat`` the unit saturation.
* Equivalent control (3.8), with the printed ``ẍ`` read as ``ÿ``:
  ``u_eq = (y⃛_d + d2 ÿ + d1 ẏ − 2λ(ÿ − ÿ_d) − λ²(ẏ − ẏ_d)) / n0`` (from ``ṡ = 0`` on the model).
* ``u = sat_{u_max}(u_eq + u_s)``.

Velocity and acceleration come from the sampled position by backward differences,
``ẏ_k = (y_k − y_{k−1})/dt`` and ``ÿ_k = (ẏ_k − ẏ_{k−1})/dt``. The piston starts at rest, so the
initial state is ``y_{−1} = y_0`` and ``ẏ_{−1} = 0`` (``ẏ_0 = ÿ_0 = 0``).

Reliability: the SMC has no integrator (its state is the last sample and a difference
velocity, both bounded by the stroke), so it has no state to bound
(:mod:`pneujax.controllers._base`).

Table 5.2's header was lost in the OCR; its columns are read (docs/thesis_reading.md "SMC table
reading") as ``φ`` (boundary layer, m/s²), ``λ`` (rad/s), ``k_s`` (V) by default: see
:data:`pneujax.controllers.thesis.SMC_TABLE_COLUMNS`, the only place that mapping lives.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from ._base import SMOOTHING_SCALES, Controller, GainField, gain_table, saturate_u, smooth_clip

N0 = 12051.0
D2 = 10002.6
D1 = 25641.0


class SMCGains(NamedTuple):
    """Gains and identified model of (3.2)–(3.8).

    Attributes:
        phi: Boundary-layer width φ of (3.6)–(3.7), m/s² (the unit of ``s``).
        k_s: Switching gain, V.
        lam: Surface bandwidth λ of (3.4), rad/s.
        n0: Model gain of (3.2), m/(s³·V) (12051).
        d2: Model coefficient of (3.2), 1/s (10002.6).
        d1: Model coefficient of (3.2), 1/s² (25641).
        u_max: Output saturation, V (5).
    """

    phi: Any
    k_s: Any
    lam: Any
    n0: Any = N0
    d2: Any = D2
    d1: Any = D1
    u_max: Any = 5.0


SMC_GAIN_FIELDS = (
    GainField("phi", "m/s²", tunable=True),
    GainField("k_s", "V", tunable=True),
    GainField("lam", "rad/s", tunable=True),
    GainField("n0", "m/(s³·V)"),
    GainField("d2", "1/s"),
    GainField("d1", "1/s²"),
    GainField("u_max", "V"),
)
"""Unit and tunability of every gains field, in field order (the only place they are listed)."""


class SMCState(NamedTuple):
    """State of the SMC: the last sampled position (m) and difference velocity (m/s)."""

    y_prev: Any
    v_prev: Any


class SMCTerms(NamedTuple):
    """Intermediate quantities of one SMC sample (for tests and plots)."""

    v: Any
    a: Any
    s: Any
    u_eq: Any
    u_s: Any


def smc_init(gains: SMCGains, meas, ref, dt) -> SMCState:
    """At rest: ``y_{−1} = y_0``, ``ẏ_{−1} = 0``."""
    y0 = meas[0]
    return SMCState(y_prev=y0, v_prev=jnp.zeros_like(y0))


def smc_terms(gains: SMCGains, state: SMCState, meas, ref, dt, smoothing=0.0) -> SMCTerms:
    """Velocity, acceleration, surface (3.4), ``u_eq`` (3.8) and ``u_s`` (3.6) at one sample."""
    y = meas[0]
    yd, vd, ad, jd = ref[0], ref[1], ref[2], ref[3]
    v = (y - state.y_prev) / dt
    a = (v - state.v_prev) / dt
    lam = gains.lam
    s = (a - ad) + 2.0 * lam * (v - vd) + lam**2 * (y - yd)  # (3.4)
    sat = smooth_clip(s / gains.phi, -1.0, 1.0, smoothing, SMOOTHING_SCALES["smc_sat"])  # (3.7)
    u_s = -gains.k_s * sat  # (3.6)
    u_eq = (jd + gains.d2 * a + gains.d1 * v - 2.0 * lam * (a - ad) - lam**2 * (v - vd)) / (
        gains.n0
    )  # (3.8), ẍ read as ÿ
    return SMCTerms(v=v, a=a, s=s, u_eq=u_eq, u_s=u_s)


def smc_step(gains: SMCGains, state: SMCState, meas, ref, dt, smoothing=0.0):
    """One sample of (3.5): ``u = sat(u_eq + u_s)``; returns ``(u, new_state)``."""
    terms = smc_terms(gains, state, meas, ref, dt, smoothing)
    u = saturate_u(terms.u_eq + terms.u_s, gains.u_max, smoothing)
    return u, SMCState(y_prev=meas[0], v_prev=terms.v)


SMC = Controller(
    name="smc",
    gains_type=SMCGains,
    **gain_table(SMCGains, SMC_GAIN_FIELDS),
    init=smc_init,
    step=smc_step,
    y_hat=None,
    equations="(3.2)-(3.8)",
)
