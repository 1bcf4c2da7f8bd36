"""Time integration of the plant over one controller sample with the input held (ZOH).

Method: **ROS2**, the two-stage, second-order, L-stable Rosenbrock *W-method* of Verwer, Spee,
Blom and Hundsdorfer (SIAM J. Sci. Comput. 20, 1999), with ``γ = 1 + 1/√2``::

    (I − γ h W) k1 = f(x_n)
    (I − γ h W) k2 = f(x_n + h k1) − 2 k1
    x_{n+1} = x_n + h (3/2 k1 + 1/2 k2)

Why this method:

* The stiffness of this plant sits in two scalar modes: each chamber pressure against its own
  valve flow (∂ṗ_i/∂p_i reaches −2.5e4 1/s with chamber 1 at its dead volume, valve open and the
  pressure near supply; NOTES.md). The mechanical modes are slow (|λ| ≲ 50 1/s). RK4 is stable
  only for ``h·|λ| < 2.8``, i.e. ≥ 14 substeps per 1.5 ms sample in that corner.
* ROS2 is second order for *any* matrix W (that is what makes it a W-method), so W can be the
  diagonal of the Jacobian in the two pressure rows, ``W = diag(0, 0, ∂ṗ1/∂p1, ∂ṗ2/∂p2)``
  (one forward-mode JVP, shared with the first stage's ``f``), clipped to ≤ 0. The "linear
  solve" is then an elementwise division: no matrix factorisation, nothing that slows ``vmap``.
* Its stability function ``R(z) = (1 + (1 − 2γ) z) / (1 − γ z)²`` lies in (0, 1) for every real
  ``z < 0`` and tends to 0 as ``z → −∞`` (L-stable): a *linear* relaxation approaches its
  equilibrium monotonically, without overshoot, whatever the step. The valve law is not linear:
  a chamber at its dead volume exhausting into the steep part of ψ within one step can undershoot
  patm by up to ~0.9 kPa at 2 substeps (a truncation error, falling as h²; see
  tests/test_integrator.py).
* Two function evaluations per substep, smooth in the state: cheap, differentiable gradients.

End stops: after each substep the position is projected into [0, L] and a velocity pointing
into the stop is zeroed (an inelastic stop); `dynamics` already zeroes an acceleration that would
push further into a stop. Pressures keep evolving at the stop.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .dynamics import dynamics
from .params import PlantParams

ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
METHODS = ("ros2", "rk4")
_PRESSURE_TANGENT = (0.0, 0.0, 1.0, 1.0)


def _apply_end_stops(x, params: PlantParams):
    y, v = x[0], x[1]
    low = y <= 0.0
    high = y >= params.L
    v = jnp.where(low, jnp.maximum(v, 0.0), jnp.where(high, jnp.minimum(v, 0.0), v))
    y = jnp.clip(y, 0.0, params.L)
    return jnp.stack([y, v, x[2], x[3]])


def ros2_step(x, u, params: PlantParams, h):
    """One ROS2 W-method step of size ``h`` (s) with the input ``u`` (V) held. See module doc."""
    tangent = jnp.asarray(_PRESSURE_TANGENT, dtype=x.dtype)
    f0, jt = jax.jvp(lambda z: dynamics(z, u, params), (x,), (tangent,))
    w = jnp.minimum(jt, 0.0) * jnp.asarray(_PRESSURE_TANGENT, dtype=x.dtype)
    d = 1.0 - ROS2_GAMMA * h * w
    k1 = f0 / d
    f1 = dynamics(x + h * k1, u, params)
    k2 = (f1 - 2.0 * k1) / d
    return _apply_end_stops(x + h * (1.5 * k1 + 0.5 * k2), params)


def rk4_step(x, u, params: PlantParams, h):
    """One classic RK4 step (explicit; for comparison only: unstable for h·|λ| > 2.8)."""
    k1 = dynamics(x, u, params)
    k2 = dynamics(x + 0.5 * h * k1, u, params)
    k3 = dynamics(x + 0.5 * h * k2, u, params)
    k4 = dynamics(x + h * k3, u, params)
    return _apply_end_stops(x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), params)


_STEPS = {"ros2": ros2_step, "rk4": rk4_step}


def check_method(method: str, substeps: int) -> None:
    """Raise ``ValueError`` for an unknown method or a non-positive substep count."""
    if method not in _STEPS:
        raise ValueError(f"unknown integrator method {method!r}; valid: {list(METHODS)}")
    if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")


def advance(x, u, params: PlantParams, dt, substeps: int = 2, method: str = "ros2"):
    """Advance the state over one sample of length ``dt`` (s) with ``u`` (V) held.

    Args:
        x: State ``[y, ẏ, p1, p2]`` (m, m/s, Pa, Pa).
        u: Valve command, V, held over the sample (zero-order hold).
        params: Plant parameters.
        dt: Sample time, s (the thesis' ``Ts = 1.5e-3``).
        substeps: Number of equal integrator steps per sample (static).
        method: ``"ros2"`` (default, see module doc) or ``"rk4"``.

    Returns:
        The state at the end of the sample.
    """
    check_method(method, substeps)
    step = _STEPS[method]
    h = dt / substeps
    for _ in range(substeps):
        x = step(x, u, params, h)
    return x
