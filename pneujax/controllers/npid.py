"""Cascade nonlinear PID with second-order sliding mode and velocity observer, (3.9)–(3.25).

After Arteaga-Pérez et al. (2006). Outer (mechanical) loop with observer, at sample ``k``:

* ``z = y − ŷ`` (3.9), observation error, m;
* ``ŷ' = ẏ_d − λ_y(ŷ − y_d) + s_d + k_d λ_z ∫z + λ_z z + k_d z`` (3.10), the observer;
* ``s_y = ŷ' − ẏ_d + λ_y(ŷ − y_d)`` (3.11), ``s_d = s_y(0) e^{−κt}`` (3.12),
  ``s_y1 = s_y − s_d`` (3.13), all m/s;
* ``σ_y = ∫₀ᵗ (k_βy s_y1 + sign(s_y1)) dϑ`` (3.14), s;
* ``ẏ_r = ẏ_d − λ_y(ŷ − y_d) + s_d − k_γy σ_y`` (3.15), ``ẏ_o = ŷ' − λ_z z`` (3.16),
  ``s_o = ẏ_o − ẏ_r`` (3.17), m/s;
* ``x_fd = −k_py s_o`` (3.20), the desired piston force, N.

Inner (force) loop, no observer:

* ``x_f = A1 (p1 − patm) − A2 (p2 − patm)`` (2.46) from the measured pressures, N;
* ``Δx_f = x_f − x_fd`` (3.21), ``σ_f = ∫₀ᵗ (k_βf Δx_f + sign(Δx_f)) dϑ`` (3.24, upper limit
  read as ``t``), ``s_f = Δx_f + k_γf σ_f`` (3.23);
* ``u = sat_{u_max}(−k_pf s_f)`` (3.25), V.

Readings (documented choices):

* **Units.** ``x_f`` is a force in N, so ``k_pf`` is in V/N and ``k_py`` in N·s/m. With Table
  5.3's ``k_pf = 0.025`` V/N a 200 N force error saturates the valve. On this plant's model the
  valve's force rate ``γ̄ C'`` at rest is ≈ 1.4·10³ N/s per volt at mid stroke and 3–4.5·10³ near
  the ends, so the force loop's bandwidth ``k_pf γ̄ C'`` is ≈ 35 1/s mid stroke and up to ≈ 110
  1/s near the ends: a sensible inner loop under an outer loop with ``k_py λ_y = 10⁴ N/m``.
  The thesis' gains, read this way, track well in simulation (experiments/chapter5.py). The
  other units follow from dimensional consistency: ``k_βy`` s/m, ``k_γy`` m/s², ``k_βf`` 1/N,
  ``k_γf`` N/s, ``λ_y``, ``λ_z``, ``k_d``, ``κ`` 1/s.
* **Signs.** As printed: ``u > 0`` fills chamber 1 and raises ``x_f``, so ``u = −k_pf s_f`` is
  negative feedback on the force error; ``x_fd = −k_py s_o`` is negative feedback on the velocity
  error (``s_o ≈ Δẏ + λ_y Δy`` once the observer has converged).
* **κ.** Table 5.3's κ column reads "1" or "−1" with an overline in the OCR; read as ``κ = 1``
  (1/s) everywhere (a negative κ would make ``s_d`` grow without bound).
* **s_y(0).** (3.10)–(3.12) define ``s_d`` through ``s_y(0)`` and ``s_y`` through ``s_d``; this is
  consistent only with ``z(0) = 0``. The observer starts at ``ŷ(0) = y(0)``, ``∫z(0) = 0``, and
  ``s_y(0)`` is (3.11) with the velocity estimate ``ŷ'(0) = 0`` of a piston at rest:
  ``s_d(0) = s_y(0) = −ẏ_d(0) + λ_y (y(0) − y_d(0))``. Then (3.10) at ``t = 0`` indeed gives
  ``ŷ'(0) = 0`` and ``s_y1(0) = 0``: the sliding mode holds from the start.
* **Discretisation.** Every integral (``ŷ``, ``∫z``, ``σ_y``, ``σ_f``) by forward Euler at ``dt``
  (the value used at sample ``k`` uses samples ``0..k−1``), as a real-time loop would do. The
  observer's linear part has eigenvalues −72.6 and −602 1/s with Table 5.3's gains, so forward
  Euler at 1.5 ms (``|1 + λ dt| ≤ 0.90``) is stable without oscillation. ``s_d`` is updated
  exactly: ``s_d,k+1 = s_d,k e^{−κ dt}``.
* **Bounded states** (not in the thesis; :mod:`pneujax.controllers._base`). With large gains the
  forward-Euler observer and the integrators diverge (91 of 128 random sets at 0.01–100× the
  thesis' overflowed to NaN). After each update: ``ŷ`` is kept within ``observer_band`` (1 m) of
  the measured ``y``; ``∫z`` and ``σ_y`` so that their terms in the velocities (3.10),
  (3.15) are at most ``velocity`` (10 m/s): ``|k_d λ_z ∫z|``, ``|k_γy σ_y|``; ``σ_f``
  so that its term in the command is at most ``u_factor · u_max`` (50 V): ``|k_pf k_γf σ_f|``.
  ``s_d`` is not bounded: it decays exactly (κ > 0), and on a square wave it starts large by
  design (``s_d(0) = −112 m/s`` on y_d5 with the thesis' λ_y = 200). No run with the thesis'
  gains reaches these bounds (``STATUS_BOUNDED``), on ``PlantParams()`` or ``test_bed()``.
* **Piston areas.** The law needs ``A1``, ``A2`` and ``patm`` (thesis 5.7: the only static plant
  information it uses); they are fields of the gains pytree (defaults: App. A), independent of the
  simulated plant's parameters, so a robustness study can make them differ.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from .._select import clip
from ..dynamics import piston_force
from ..params import P_ATM
from ._base import (
    SMOOTHING_SCALES,
    STATE_BOUNDS,
    Controller,
    GainField,
    beyond,
    gain_bound,
    gain_table,
    saturate_u,
    smooth_sign,
)


class NPIDGains(NamedTuple):
    """Gains of (3.9)–(3.25), Table 5.3's columns in order, then the plant constants the law uses.

    Attributes:
        k_beta_f: k_βf, weight of Δx_f in σ_f (3.24), 1/N.
        k_beta_y: k_βy, weight of s_y1 in σ_y (3.14), s/m.
        k_gamma_f: k_γf, weight of σ_f in s_f (3.23), N/s.
        k_gamma_y: k_γy, weight of σ_y in ẏ_r (3.15), m/s².
        k_py: k_py, outer-loop gain (3.20), N·s/m.
        lam_y: λ_y of (3.10)–(3.15), 1/s.
        lam_z: λ_z of (3.10), (3.16), 1/s.
        k_d: k_d of the observer (3.10), 1/s.
        kappa: κ, decay rate of s_d (3.12), 1/s.
        k_pf: k_pf, force-loop gain (3.25), V/N.
        A1: Piston area on the chamber-1 side used by (2.46), m² (5.0265e-4).
        A2: Annular area on the chamber-2 side used by (2.46), m² (4.5357e-4).
        patm: Atmospheric pressure used by (2.46), Pa absolute (101325).
        u_max: Output saturation, V (5).
    """

    k_beta_f: Any
    k_beta_y: Any
    k_gamma_f: Any
    k_gamma_y: Any
    k_py: Any
    lam_y: Any
    lam_z: Any
    k_d: Any
    kappa: Any
    k_pf: Any
    A1: Any = 5.0265e-4
    A2: Any = 4.5357e-4
    patm: Any = P_ATM
    u_max: Any = 5.0


NPID_GAIN_FIELDS = (
    GainField("k_beta_f", "1/N", tunable=True),
    GainField("k_beta_y", "s/m", tunable=True),
    GainField("k_gamma_f", "N/s", tunable=True),
    GainField("k_gamma_y", "m/s²", tunable=True),
    GainField("k_py", "N·s/m", tunable=True),
    GainField("lam_y", "1/s", tunable=True),
    GainField("lam_z", "1/s", tunable=True),
    GainField("k_d", "1/s", tunable=True),
    GainField("kappa", "1/s", tunable=True),
    GainField("k_pf", "V/N", tunable=True),
    GainField("A1", "m²"),
    GainField("A2", "m²"),
    GainField("patm", "Pa"),
    GainField("u_max", "V"),
)
"""Unit and tunability of every gains field, in field order (the only place they are listed)."""


class NPIDState(NamedTuple):
    """State of the cascade NPID at sample ``k`` (before its update).

    Attributes:
        y_hat: Observer position ŷ_k, m.
        int_z: ``∫₀^{t_k} z``, m·s.
        sigma_y: σ_y at t_k (3.14), s.
        sigma_f: σ_f at t_k (3.24), s.
        s_d: ``s_d(t_k) = s_y(0) e^{−κ t_k}`` (3.12), m/s.
    """

    y_hat: Any
    int_z: Any
    sigma_y: Any
    sigma_f: Any
    s_d: Any


class NPIDTerms(NamedTuple):
    """Intermediate quantities of one NPID sample (for tests and plots)."""

    z: Any
    yhat_dot: Any
    s_y: Any
    s_y1: Any
    yr_dot: Any
    yo_dot: Any
    s_o: Any
    x_fd: Any
    x_f: Any
    dx_f: Any
    s_f: Any
    u_raw: Any


class _Areas(NamedTuple):
    A1: Any
    A2: Any
    patm: Any


def npid_init(gains: NPIDGains, meas, ref, dt) -> NPIDState:
    """``ŷ(0) = y(0)``, zero integrals, ``s_d(0) = −ẏ_d(0) + λ_y (y(0) − y_d(0))`` (see module)."""
    y0 = meas[0]
    zero = jnp.zeros_like(y0)
    s_d0 = -ref[1] + gains.lam_y * (y0 - ref[0])
    return NPIDState(y_hat=y0, int_z=zero, sigma_y=zero, sigma_f=zero, s_d=s_d0 + zero)


def npid_terms(gains: NPIDGains, state: NPIDState, meas, ref, dt, smoothing=0.0) -> NPIDTerms:
    """All auxiliary quantities of (3.9)–(3.25) at one sample, before saturation."""
    y, p1, p2 = meas[0], meas[1], meas[2]
    yd, vd = ref[0], ref[1]
    z = y - state.y_hat  # (3.9)
    e_hat = state.y_hat - yd
    yhat_dot = (
        vd
        - gains.lam_y * e_hat
        + state.s_d
        + gains.k_d * gains.lam_z * state.int_z
        + gains.lam_z * z
        + gains.k_d * z
    )  # (3.10)
    s_y = yhat_dot - vd + gains.lam_y * e_hat  # (3.11)
    s_y1 = s_y - state.s_d  # (3.13)
    yr_dot = vd - gains.lam_y * e_hat + state.s_d - gains.k_gamma_y * state.sigma_y  # (3.15)
    yo_dot = yhat_dot - gains.lam_z * z  # (3.16)
    s_o = yo_dot - yr_dot  # (3.17)
    x_fd = -gains.k_py * s_o  # (3.20)
    x_f = piston_force(p1, p2, _Areas(gains.A1, gains.A2, gains.patm))  # (2.46)
    dx_f = x_f - x_fd  # (3.21)
    s_f = dx_f + gains.k_gamma_f * state.sigma_f  # (3.23)
    u_raw = -gains.k_pf * s_f  # (3.25)
    return NPIDTerms(
        z=z,
        yhat_dot=yhat_dot,
        s_y=s_y,
        s_y1=s_y1,
        yr_dot=yr_dot,
        yo_dot=yo_dot,
        s_o=s_o,
        x_fd=x_fd,
        x_f=x_f,
        dx_f=dx_f,
        s_f=s_f,
        u_raw=u_raw,
    )


class _Bounds(NamedTuple):
    """Half-widths of the bands of :class:`NPIDState`'s fields (``y_hat``: around ``y``)."""

    y_hat: Any
    int_z: Any
    sigma_y: Any
    sigma_f: Any


def _bounds(gains: NPIDGains) -> _Bounds:
    v, uf = STATE_BOUNDS["velocity"], STATE_BOUNDS["u_factor"]
    return _Bounds(
        y_hat=STATE_BOUNDS["observer_band"],
        int_z=gain_bound(gains.k_d * gains.lam_z, v),
        sigma_y=gain_bound(gains.k_gamma_y, v),
        sigma_f=gain_bound(gains.k_pf * gains.k_gamma_f, uf * gains.u_max),
    )


def npid_step(gains: NPIDGains, state: NPIDState, meas, ref, dt, smoothing=0.0):
    """One sample of (3.9)–(3.25); returns ``(u, new_state)``, ``u`` in V saturated to ±u_max.

    The new state is clipped to its bands (module docstring, "Bounded states")."""
    t = npid_terms(gains, state, meas, ref, dt, smoothing)
    u = saturate_u(t.u_raw, gains.u_max, smoothing)
    sgn_y = smooth_sign(t.s_y1, smoothing, SMOOTHING_SCALES["s_y1"])
    sgn_f = smooth_sign(t.dx_f, smoothing, SMOOTHING_SCALES["dx_f"])
    b = _bounds(gains)
    y = meas[0]
    new = NPIDState(
        y_hat=clip(state.y_hat + dt * t.yhat_dot, y - b.y_hat, y + b.y_hat),
        int_z=clip(state.int_z + dt * t.z, -b.int_z, b.int_z),
        sigma_y=clip(
            state.sigma_y + dt * (gains.k_beta_y * t.s_y1 + sgn_y), -b.sigma_y, b.sigma_y
        ),  # (3.14)
        sigma_f=clip(
            state.sigma_f + dt * (gains.k_beta_f * t.dx_f + sgn_f), -b.sigma_f, b.sigma_f
        ),  # (3.24)
        s_d=state.s_d * jnp.exp(-gains.kappa * dt),  # (3.12): decays exactly, no bound
    )
    return u, new


def npid_at_bound(gains: NPIDGains, state: NPIDState, meas):
    """True if a state returned by :func:`npid_step` (same ``meas``) sits at its bound."""
    b = _bounds(gains)
    return (
        beyond(state.y_hat - meas[0], b.y_hat)
        | beyond(state.int_z, b.int_z)
        | beyond(state.sigma_y, b.sigma_y)
        | beyond(state.sigma_f, b.sigma_f)
    )


def npid_y_hat(state: NPIDState):
    """Observer estimate ŷ (m) of a state."""
    return state.y_hat


NPID = Controller(
    name="npid",
    gains_type=NPIDGains,
    **gain_table(NPIDGains, NPID_GAIN_FIELDS),
    init=npid_init,
    step=npid_step,
    y_hat=npid_y_hat,
    equations="(3.9)-(3.25)",
    at_bound=npid_at_bound,
    # The valve's conductance function per call, not its 10 partials: -8 to -10 % on the NPID's
    # value_and_grad (docs/gradient_cost.md; the PID and SMC keep "valve").
    checkpoint_policy="rates",
)
