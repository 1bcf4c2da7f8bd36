"""PID control law (3.1), discretised at the sample time ``dt``.

``u(t) = −(k_p Δy + k_i ∫₀ᵗ Δy dτ + k_d dΔy/dt)`` with ``Δy = y − y_d`` (m). Discretisation, at
sample ``k`` (``e_k = y_k − y_d,k``):

* integral by the left rectangle rule (explicit): ``I_k = Σ_{j<k} e_j·dt``, ``I_0 = 0``;
* derivative by the backward difference ``(e_k − e_{k−1})/dt``, optionally through the first-order
  filter ``τ_d ḋ + d = ė`` discretised by backward Euler:
  ``d_k = (τ_d d_{k−1} + e_k − e_{k−1}) / (τ_d + dt)``. ``τ_d = 0`` (default, the thesis' law) is
  the plain backward difference. At ``k = 0`` there is no past sample: ``e_{−1} = e_0``, so
  ``d_0 = 0`` (no derivative kick on a start with an error, e.g. the square wave y_d5);
* ``u_k = sat(−(k_p e_k + k_i I_k + k_d d_k))`` to ``±u_max``.

Anti-windup is not in the thesis, and the registry's ``"pid"`` has none. ``make_pid(True)``
gives a variant with conditional integration (clamping): ``I`` is frozen while the unsaturated
command is beyond ±u_max and the error would drive it further out.

Bounded state (both variants, see :mod:`pneujax.controllers._base`): the integral is clipped so
that ``|k_i I| <= u_factor · u_max`` (10 × 5 V), far beyond saturation, so the thesis' runs are
unchanged but a diverging integrator cannot overflow.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from .._select import clip
from ._base import STATE_BOUNDS, Controller, GainField, beyond, gain_bound, gain_table, saturate_u


class PIDGains(NamedTuple):
    """Gains of (3.1). Table 5.1 gives ``kp, ki, kd`` per trajectory.

    Attributes:
        kp: Proportional gain, V/m.
        ki: Integral gain, V/(m·s).
        kd: Derivative gain, V·s/m.
        tau_d: Time constant of the derivative filter, s (0: unfiltered, the thesis' law).
        u_max: Output saturation, V (5).
    """

    kp: Any
    ki: Any
    kd: Any
    tau_d: Any = 0.0
    u_max: Any = 5.0


PID_GAIN_FIELDS = (
    GainField("kp", "V/m", tunable=True),
    GainField("ki", "V/(m·s)", tunable=True),
    GainField("kd", "V·s/m", tunable=True),
    GainField("tau_d", "s"),
    GainField("u_max", "V"),
)
"""Unit and tunability of every gains field, in field order (the only place they are listed)."""


class PIDState(NamedTuple):
    """State of the discrete PID.

    Attributes:
        integral: ``I_k = Σ_{j<k} e_j dt``, m·s.
        e_prev: Error at the previous sample, m.
        d_prev: Filtered error derivative at the previous sample, m/s.
    """

    integral: Any
    e_prev: Any
    d_prev: Any


def pid_init(gains: PIDGains, meas, ref, dt) -> PIDState:
    """Initial state: zero integral, ``e_{−1} = e_0`` (no derivative kick), zero derivative."""
    e0 = meas[0] - ref[0]
    return PIDState(integral=jnp.zeros_like(e0), e_prev=e0, d_prev=jnp.zeros_like(e0))


def _pid_step(gains: PIDGains, state: PIDState, meas, ref, dt, smoothing, anti_windup: bool):
    e = meas[0] - ref[0]
    d = (gains.tau_d * state.d_prev + (e - state.e_prev)) / (gains.tau_d + dt)
    u_raw = -(gains.kp * e + gains.ki * state.integral + gains.kd * d)
    u = saturate_u(u_raw, gains.u_max, smoothing)
    integral = state.integral + dt * e
    if anti_windup:
        # Conditional integration: freeze I while saturated and integrating would push further.
        # The integral term contributes −k_i I, so integrating e moves u by −k_i e dt.
        pushes_out = ((u_raw > gains.u_max) & (gains.ki * e < 0)) | (
            (u_raw < -gains.u_max) & (gains.ki * e > 0)
        )
        integral = jnp.where(pushes_out, state.integral, integral)
    b = _integral_bound(gains)
    return u, PIDState(integral=clip(integral, -b, b), e_prev=e, d_prev=d)


def _integral_bound(gains: PIDGains):
    """Largest ``|I|`` (m·s): ``|k_i I| <= u_factor · u_max``."""
    return gain_bound(gains.ki, STATE_BOUNDS["u_factor"] * gains.u_max)


def pid_at_bound(gains: PIDGains, state: PIDState, meas):
    """True if the integral sits at its bound."""
    del meas
    return beyond(state.integral, _integral_bound(gains))


def pid_step(gains: PIDGains, state: PIDState, meas, ref, dt, smoothing=0.0):
    """One sample of (3.1): returns ``(u, new_state)``; ``u`` in V, saturated to ±u_max."""
    return _pid_step(gains, state, meas, ref, dt, smoothing, anti_windup=False)


def pid_step_anti_windup(gains: PIDGains, state: PIDState, meas, ref, dt, smoothing=0.0):
    """As :func:`pid_step`, with conditional integration (not in the thesis)."""
    return _pid_step(gains, state, meas, ref, dt, smoothing, anti_windup=True)


def make_pid(anti_windup: bool = False) -> Controller:
    """The PID spec; ``anti_windup=True`` gives the clamping variant named ``"pid_aw"``."""
    return Controller(
        name="pid_aw" if anti_windup else "pid",
        gains_type=PIDGains,
        **gain_table(PIDGains, PID_GAIN_FIELDS),
        init=pid_init,
        step=pid_step_anti_windup if anti_windup else pid_step,
        y_hat=None,
        equations="(3.1)",
        at_bound=pid_at_bound,
        # Rematerialise only the plant step, storing the valve's conductance function: -6 to
        # -16 % on the PID's value_and_grad (docs/gradient_cost.md); "pid_aw" is unmeasured.
        checkpoint_policy="valve" if anti_windup else "plant-rates",
    )


PID = make_pid()
