"""Time integration of the plant over one controller sample with the input held (ZOH).

Method: **ROS2**, the two-stage, second-order, L-stable Rosenbrock *W-method* of Verwer, Spee,
Blom and Hundsdorfer (SIAM J. Sci. Comput. 20, 1999), with ``γ = 1 + 1/√2``::

    (I − γ h W) k1 = f(x_n)
    (I − γ h W) k2 = f(x_n + h k1) − 2 k1
    x_{n+1} = x_n + h (3/2 k1 + 1/2 k2)

Why this method:

* The stiffness of this plant sits in two scalar modes: each chamber pressure against its own
  valve flow (∂ṗ_i/∂p_i reaches −2.5e4 1/s with chamber 1 at its dead volume, valve open and the
  pressure near supply; docs/thesis_reading.md "Measured facts"). The mechanical modes are slow
  (|λ| ≲ 50 1/s). RK4 is stable only for ``h·|λ| < 2.8``, i.e. ≥ 14 substeps per 1.5 ms sample
  in that corner.
* ROS2 is second order for *any* matrix W (that is what makes it a W-method), so W can be
  diagonal in the two pressure rows, ``W = diag(0, 0, w1, w2)``, clipped to ≤ 0. The "linear
  solve" is then an elementwise division: no matrix factorisation, nothing that slows ``vmap``.
* ``w_i = ∂ṗ_i/∂p_i`` is computed from the flow law written as ``ṁ = C ρ0 φ(r) (p_res − p)``
  (:func:`pneujax.valve.conductance_function`) and ``φ'``: no JVP of the whole state equation.
  (The secant slope ``−C ρ0 φ`` was tried too: it removes the overshoot below, but triples the
  pressure error on square-wave inputs, 0.53 → 3.7 kPa on u4.)
* Reservoir limiter: ψ is sqrt-shaped near ratio 1, so a step that crosses its steep part
  overshoots the reservoir pressure (up to 0.9 kPa below patm with 2 substeps, measured). The
  exact ODE cannot cross the reservoir pressure except by compression or expansion, and
  :func:`_limit_reservoir_crossing` enforces exactly that bound; it is inactive otherwise.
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
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._ad import dense, fallback_tangent, is_zero
from ._select import clip, maximum, minimum
from .dynamics import chamber_volumes, dynamics, dynamics_and_pressure_slopes
from .params import PlantParams
from .valve import valve_ports

ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
INTEGRATORS = ("ros2", "rk4")


def _apply_end_stops(x, params: PlantParams):
    """Project ``(y, v, p1, p2)`` onto the stroke (a tuple in, a tuple out)."""
    y, v = x[0], x[1]
    low = y <= 0.0
    high = y >= params.L
    v = jnp.where(low, maximum(v, 0.0), jnp.where(high, minimum(v, 0.0), v))
    y = clip(y, 0.0, params.L)
    return (y, v, x[2], x[3])


class _Bound(NamedTuple):
    """One chamber's pressure bound in the reservoir limiter, and what it was selected from."""

    above: jax.Array  # the chamber started at or above its reservoir: b is a lower bound
    top_old: jax.Array  # the old pressure is the larger of the two (pmax = p_old)
    pmax: jax.Array  # max(p_old, p_new), Pa
    k: jax.Array  # h γ A pmax / V, Pa/(m/s)
    b: jax.Array  # the bound, Pa
    active: jax.Array  # the valve is open and the new pressure crosses the bound


class _LimiterPieces(NamedTuple):
    hi_old: jax.Array  # v_hi = max(v_old, v_new) is v_old
    lo_old: jax.Array  # v_lo = min(v_old, v_new) is v_old
    grow: jax.Array  # max(v_hi, 0), m/s: expansion rate of chamber 1
    grow_on: jax.Array
    shrink: jax.Array  # max(-v_lo, 0), m/s: expansion rate of chamber 2
    shrink_on: jax.Array
    V1: jax.Array
    V2: jax.Array
    ch1: _Bound
    ch2: _Bound


def _chamber_bound(p_o, p, res, area, volume, expand, compress, is_open, params, h) -> _Bound:
    # Above its reservoir the chamber may drop below it only by expanding, below it it may rise
    # above it only by being compressed. Ties go to the first argument (pneujax._select).
    above = p_o >= res
    top_old = p_o >= p
    pmax = jnp.where(top_old, p_o, p)
    k = h * params.gamma * area * pmax / volume
    b = jnp.where(above, res - k * expand, res + k * compress)
    active = is_open & jnp.where(above, p < b, p > b)
    return _Bound(above, top_old, pmax, k, b, active)


def _limiter_pieces(x_old, x_new, u, params: PlantParams, h) -> _LimiterPieces:
    """Everything the limiter selects on: shared by its value (:func:`_limit_plain`) and its
    derivative rule (:func:`_limit_jvp`)."""
    res1, res2, cond, _ = valve_ports(u, params)
    V1, V2 = chamber_volumes(x_old[0], params)
    vo, vn = x_old[1], x_new[1]
    hi_old, lo_old = vo >= vn, vo <= vn
    v_hi, v_lo = jnp.where(hi_old, vo, vn), jnp.where(lo_old, vo, vn)
    grow_on, shrink_on = v_hi >= 0.0, -v_lo >= 0.0
    grow, shrink = jnp.where(grow_on, v_hi, 0.0), jnp.where(shrink_on, -v_lo, 0.0)
    is_open = cond > 0.0
    # Chamber 1 expands for ẏ > 0, chamber 2 for ẏ < 0.
    ch1 = _chamber_bound(x_old[2], x_new[2], res1, params.A1, V1, grow, shrink, is_open, params, h)
    ch2 = _chamber_bound(x_old[3], x_new[3], res2, params.A2, V2, shrink, grow, is_open, params, h)
    return _LimiterPieces(hi_old, lo_old, grow, grow_on, shrink, shrink_on, V1, V2, ch1, ch2)


def _limit_plain(x_old, x_new, u, params: PlantParams, h):
    """Keep each chamber pressure from crossing the reservoir it is connected to, beyond what the
    volume change over the step allows.

    In the exact ODE, ``ṗ = γ/V (R T ṁ ∓ p A ẏ)`` with ``ṁ ∝ (p_res − p)``: at ``p = p_res`` only
    the volume term acts, so a chamber can pass its reservoir's pressure only by compression or
    expansion. The linearised step can overshoot it through the steep, sqrt-shaped part of ψ
    (a truncation error of up to ~0.9 kPa below patm with 2 substeps, measured). The bound used is
    ``p_res ∓ h·(rate of the volume term across p_res)``, with the fastest piston speed of the
    step. Inactive when the valve is closed or the step does not cross the reservoir pressure.
    """
    q = _limiter_pieces(x_old, x_new, u, params, h)
    return jnp.stack(
        [
            x_new[0],
            x_new[1],
            jnp.where(q.ch1.active, q.ch1.b, x_new[2]),
            jnp.where(q.ch2.active, q.ch2.b, x_new[3]),
        ]
    )


@jax.custom_jvp
def _limit_reservoir_crossing(x_old, x_new, u, params: PlantParams, h):
    """:func:`_limit_plain` with a hand-written derivative rule (:func:`_limit_jvp`).

    The map is piecewise: each output pressure is either the new pressure or its bound. The rule
    differentiates only the selected piece; automatic differentiation of the ten ``max``/``min``
    and the ``where`` tree cost seven times the forward evaluation in reverse mode.
    """
    return _limit_plain(x_old, x_new, u, params, h)


@partial(_limit_reservoir_crossing.defjvp, symbolic_zeros=True)
def _limit_jvp(primals, tangents):
    x_old, x_new, u, params, h = primals
    d_old, d_new, _, dparams, dh = tangents
    d_old = [dense(d_old[i], x_old[i]) for i in range(4)]
    d_new = [dense(d_new[i], x_new[i]) for i in range(4)]
    q = _limiter_pieces(x_old, x_new, u, params, h)
    dv_hi = jnp.where(q.hi_old, d_old[1], d_new[1])
    dv_lo = jnp.where(q.lo_old, d_old[1], d_new[1])
    d_grow = jnp.where(q.grow_on, dv_hi, 0.0)
    d_shrink = jnp.where(q.shrink_on, -dv_lo, 0.0)
    y_o = x_old[0]
    dy_in = jnp.where((y_o >= 0.0) & (y_o <= params.L), d_old[0], 0.0)
    rel_h = 0.0 if is_zero(dh) else dh / h

    def d_pressure(c: _Bound, p, dp_o, dp, dvol_rel, expand, d_expand, compress, d_compress):
        dk = c.k * (jnp.where(c.top_old, dp_o, dp) / c.pmax - dvol_rel + rel_h)
        db = jnp.where(c.above, -(dk * expand + c.k * d_expand), dk * compress + c.k * d_compress)
        return jnp.where(c.active, c.b, p), jnp.where(c.active, db, dp)

    P1, dP1 = d_pressure(
        q.ch1,
        x_new[2],
        d_old[2],
        d_new[2],
        params.A1 * dy_in / q.V1,
        q.grow,
        d_grow,
        q.shrink,
        d_shrink,
    )
    P2, dP2 = d_pressure(
        q.ch2,
        x_new[3],
        d_old[3],
        d_new[3],
        -params.A2 * dy_in / q.V2,
        q.shrink,
        d_shrink,
        q.grow,
        d_grow,
    )
    out = jnp.stack([x_new[0], x_new[1], P1, P2])
    d_out = jnp.stack([d_new[0], d_new[1], dP1, dP2])
    d_par = fallback_tangent(lambda P: _limit_plain(x_old, x_new, u, P, h), params, dparams)
    return out, (d_out if d_par is None else d_out + d_par)


def ros2_step(x, u, params: PlantParams, h, u_end=None):
    """One ROS2 W-method step of size ``h`` (s) with the valve opening ``u`` (V). See module doc.

    ``x`` is ``(y, v, p1, p2)`` or ``(y, v, p1, p2, z)`` (with the LuGre bristle deflection z, m)
    as a tuple of arrays, and a tuple of the same length is returned: keeping the states as
    separate arrays (no stacking or indexing per step) is what keeps the reverse-mode program
    small (the transpose of an index is a pad).

    ``u_end`` (V) is the opening at the end of the step when it moves within the step (a spool
    with dynamics, :mod:`pneujax.plant`): stage 1 sees ``u`` and stage 2, which ROS2 evaluates at
    ``t + h``, sees ``u_end``. That is ROS2 on the system augmented with time, whose W has a
    zero time column, so the method stays second order. Default: ``u`` held.
    """
    u_end = u if u_end is None else u_end
    n = len(x)
    (f0, w) = dynamics_and_pressure_slopes(x, u, params)
    c = ROS2_GAMMA * h
    # W = diag(0, 0, w1, w2, w_z), clipped to <= 0: the "solve" is a division.
    inv = (1.0, 1.0) + tuple(1.0 / (1.0 - c * minimum(wi, 0.0)) for wi in w)
    k1 = tuple(f0[i] * inv[i] for i in range(n))
    f1 = dynamics_and_pressure_slopes(tuple(x[i] + h * k1[i] for i in range(n)), u_end, params)[0]
    k2 = tuple((f1[i] - 2.0 * k1[i]) * inv[i] for i in range(n))
    x_new = tuple(x[i] + h * (1.5 * k1[i] + 0.5 * k2[i]) for i in range(n))
    p_new = _limit_reservoir_crossing(x[:4], x_new[:4], u, params, h)
    return _apply_end_stops(p_new, params) + x_new[4:]


def rk4_step(x, u, params: PlantParams, h, u_end=None):
    """One classic RK4 step (explicit; for comparison only: unstable for h·|λ| > 2.8).

    Takes and returns a ``(y, v, p1, p2[, z])`` tuple, like :func:`ros2_step`; a moving opening
    is taken at the start, the middle (average) and the end of the step."""
    u_end = u if u_end is None else u_end
    u_mid = 0.5 * (u + u_end)
    n = len(x)
    x = jnp.stack(x)
    k1 = dynamics(x, u, params)
    k2 = dynamics(x + 0.5 * h * k1, u_mid, params)
    k3 = dynamics(x + 0.5 * h * k2, u_mid, params)
    k4 = dynamics(x + h * k3, u_end, params)
    x_new = tuple(x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
    return _apply_end_stops(x_new[:4], params) + x_new[4:n]


_STEPS = {"ros2": ros2_step, "rk4": rk4_step}


def check_integrator(integrator: str, substeps: int) -> None:
    """Raise ``ValueError`` for an unknown integrator or a non-positive substep count."""
    if integrator not in _STEPS:
        raise ValueError(f"unknown integrator {integrator!r}; valid: {list(INTEGRATORS)}")
    if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")


def advance(x, u, params: PlantParams, dt, substeps: int = 2, integrator: str = "ros2"):
    """Advance the state over one sample of length ``dt`` (s) with the valve opening ``u`` held.

    This is the plant's state equation integrator only: ``u`` is the valve opening (the command
    of an ideal valve). The command path (transport delay, spool dynamics, dead band) and its
    states live in :func:`pneujax.plant_step`.

    Args:
        x: State ``[y, ẏ, p1, p2]`` (m, m/s, Pa, Pa), an array of shape ``(4,)``, or ``(5,)`` with
            the LuGre bristle deflection ``z`` (m).
        u: Valve opening, V, held over the sample (zero-order hold).
        params: Plant parameters.
        dt: Sample time, s (the thesis' ``Ts = 1.5e-3``).
        substeps: Number of equal integrator steps per sample (static).
        integrator: ``"ros2"`` (default, see module doc) or ``"rk4"``.

    Returns:
        The state at the end of the sample, the shape of ``x``.
    """
    return jnp.stack(
        advance_tuple(tuple(x[i] for i in range(x.shape[0])), u, params, dt, substeps, integrator)
    )


def advance_tuple(x, u, params: PlantParams, dt, substeps: int = 2, integrator: str = "ros2"):
    """:func:`advance` on a ``(y, v, p1, p2[, z])`` tuple (the form the simulation loops carry)."""
    return advance_openings(x, [u] * (substeps + 1), params, dt, substeps, integrator)


def advance_openings(x, openings, params: PlantParams, dt, substeps: int, integrator: str = "ros2"):
    """Advance a state tuple over one sample whose valve opening moves: ``openings`` (V) are the
    ``substeps + 1`` openings at the substep nodes ``t + j dt/substeps`` (see
    :func:`ros2_step`'s ``u_end``)."""
    check_integrator(integrator, substeps)
    step = _STEPS[integrator]
    h = dt / substeps
    for j in range(substeps):
        x = step(x, openings[j], params, h, openings[j + 1])
    return x
