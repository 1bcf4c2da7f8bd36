"""The plant over one controller sample: command path, state equations and sensors.

What happens to a valve command ``u_k`` (V) issued at sample ``k`` (all of it off in
:class:`PlantParams` by default; see its docstring for the units and readings):

1. it is saturated to ±``u_max`` and enters a transport delay of ``delay`` whole samples
   (:attr:`PlantParams.delay`; the valve sees ``u_{k − delay}``, and 0 V before ``t = 0``);
2. the spool follows it as a second-order lag ``s̈ = wn² (u − s) − 2 ζ wn ṡ``
   (``valve_wn``, ``valve_zeta``; ``valve_wn = 0``: an ideal valve, ``s = u``), integrated
   exactly over each integrator substep with the command held (zero-order hold, matrix
   exponential of the 2×2 system, :func:`spool_discretisation`);
3. the opening is the spool position clipped to ±``u_max`` through the overlap dead band
   (:func:`valve_opening`);
4. the state equations (2.34)–(2.37) with friction and leaks (:mod:`pneujax.dynamics`) are
   integrated by ROS2 (:mod:`pneujax.integrator`), stage 1 with the opening at the start of each
   substep and stage 2 with the opening at its end.

The sensors (:func:`measure`) give ``[y, p1, p2]`` with the encoder quantum and the pressure
sensors' noise and quantum, both with a straight-through derivative.

Everything is carried in one pytree, :class:`PlantState`. Neutral parameter values leave the
chapter-2 model exactly as it was (each effect is selected with ``jnp.where`` on its parameter).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._select import clip, maximum, minimum
from .integrator import advance_openings, check_integrator
from .params import MAX_DELAY, PlantParams


class PlantState(NamedTuple):
    """State of the plant between two samples (leading batch axes under ``vmap``).

    Attributes:
        y: Piston position, m (0 at the chamber-1 end stop).
        v: Piston velocity, m/s.
        p1: Chamber-1 pressure, Pa absolute.
        p2: Chamber-2 pressure, Pa absolute.
        z: LuGre bristle deflection, m (0 without friction).
        s: Spool position, V of equivalent command (the delayed command for an ideal valve).
        s_dot: Spool velocity, V/s (0 for an ideal valve).
        u_hist: The last :data:`MAX_DELAY` commands, V, newest first (the delay line).
    """

    y: jax.Array
    v: jax.Array
    p1: jax.Array
    p2: jax.Array
    z: jax.Array
    s: jax.Array
    s_dot: jax.Array
    u_hist: jax.Array

    @property
    def x(self):
        """``(y, v, p1, p2)`` as a tuple."""
        return (self.y, self.v, self.p1, self.p2)


def plant_init(x0, dtype=None) -> PlantState:
    """The plant state of a piston in state ``x0 = [y, ẏ, p1, p2]`` (m, m/s, Pa, Pa) with no
    bristle deflection, the spool at rest in the centre and no command in the delay line."""
    x0 = jnp.asarray(x0, dtype=dtype)
    zero = jnp.zeros_like(x0[0])
    return PlantState(
        x0[0], x0[1], x0[2], x0[3], zero, zero, zero, jnp.zeros((MAX_DELAY,), x0.dtype)
    )


def valve_opening(s, params: PlantParams):
    """The valve opening (V of equivalent command) of a spool position ``s`` (V): clipped to
    ±``u_max``, then through the overlap dead band ``sign(s) max(|s| − u_db, 0) u_max /
    (u_max − u_db)`` (``u_db = u_deadband``; 0: the clipped position itself)."""
    s = clip(s, -params.u_max, params.u_max)
    db = params.u_deadband
    on = db > 0.0
    gain = params.u_max / (params.u_max - db)
    beyond = jnp.where(s >= 0.0, maximum(s - db, 0.0), minimum(s + db, 0.0))
    return jnp.where(on, beyond * gain, s)


def spool_discretisation(params: PlantParams, h):
    """``(Φ, Γ)`` of the spool over a step ``h`` (s) with the command held: ``[s, ṡ]⁺ = Φ [s, ṡ]
    + Γ u``, exactly, from the matrix exponential of ``[[A, B], [0, 0]] h`` with ``A = [[0, 1],
    [−wn², −2 ζ wn]]``, ``B = [0, wn²]``. Differentiable in ``valve_wn`` and ``valve_zeta``."""
    wn, zeta = params.valve_wn, params.valve_zeta
    zero = jnp.zeros_like(wn * zeta * h)
    m = jnp.stack(
        [
            jnp.stack([zero, 1.0 + zero, zero]),
            jnp.stack([-wn * wn, -2.0 * zeta * wn, wn * wn]),
            jnp.stack([zero, zero, zero]),
        ]
    )
    e = jax.scipy.linalg.expm(m * h)
    return e[:2, :2], e[:2, 2]


def delay_line(u, u_hist, params: PlantParams):
    """``(u_valve, new_hist)``: the command the valve sees now (``u`` delayed by ``delay``
    samples, V) and the delay line after pushing ``u``."""
    buf = jnp.concatenate([jnp.reshape(u, (1,)), u_hist])
    d = jnp.asarray(params.delay).astype(jnp.int32)
    return jax.lax.dynamic_index_in_dim(buf, d, keepdims=False), buf[:MAX_DELAY]


def plant_step(
    state: PlantState,
    u,
    params: PlantParams,
    dt,
    substeps: int = 2,
    integrator: str = "ros2",
    spool=None,
) -> PlantState:
    """Advance the plant over one sample of length ``dt`` (s) with the command ``u`` (V) held.

    Args:
        state: :class:`PlantState` at the start of the sample.
        u: Valve command, V (saturated to ±``u_max``).
        params: Plant parameters.
        dt: Sample time, s.
        substeps: Integrator steps per sample (static).
        integrator: ``"ros2"`` or ``"rk4"`` (static).
        spool: ``spool_discretisation(params, dt / substeps)``, if already computed (loops pass
            it, so that the matrix exponential is evaluated once per run, not per sample).

    Returns:
        The :class:`PlantState` at the end of the sample.
    """
    check_integrator(integrator, substeps)
    h = dt / substeps
    u_valve, hist = delay_line(clip(u, -params.u_max, params.u_max), state.u_hist, params)
    phi, gam = spool_discretisation(params, h) if spool is None else spool
    dynamic = params.valve_wn > 0.0
    s, sd = state.s, state.s_dot
    openings = [valve_opening(jnp.where(dynamic, s, u_valve), params)]
    for _ in range(substeps):
        s, sd = (
            phi[0, 0] * s + phi[0, 1] * sd + gam[0] * u_valve,
            phi[1, 0] * s + phi[1, 1] * sd + gam[1] * u_valve,
        )
        openings.append(valve_opening(jnp.where(dynamic, s, u_valve), params))
    x = (state.y, state.v, state.p1, state.p2, state.z)
    y, v, p1, p2, z = advance_openings(x, openings, params, dt, substeps, integrator)
    s = jnp.where(dynamic, s, u_valve)
    sd = jnp.where(dynamic, sd, 0.0)
    return PlantState(y, v, p1, p2, z, s, sd, hist)


def opening_now(state: PlantState, u, params: PlantParams):
    """The valve opening (V) at the start of the sample in which ``u`` is commanded (what
    :func:`plant_step` uses for its first stage)."""
    u_valve, _ = delay_line(clip(u, -params.u_max, params.u_max), state.u_hist, params)
    return valve_opening(jnp.where(params.valve_wn > 0.0, state.s, u_valve), params)


def quantise(x, q):
    """``q round(x/q)`` with a straight-through derivative (d/dx = 1), or ``x`` if ``q <= 0``.

    ``round`` has a zero derivative almost everywhere: differentiating it would cut the loop's
    sensitivity to the gains. The straight-through estimator keeps the derivative of the
    unquantised signal (Bengio et al. 2013)."""
    on = q > 0.0
    qs = jnp.where(on, q, 1.0)
    step = jnp.where(on, qs * jnp.round(x / qs) - x, 0.0)
    return x + jax.lax.stop_gradient(step)


def measure(state: PlantState, params: PlantParams, p_xi=None, extra=None):
    """The measured outputs ``(y, p1, p2)`` (m, Pa, Pa) of the test bed's sensors.

    Args:
        state: Plant state at the sample.
        params: Plant parameters (``y_quantum``, ``p_noise``, ``p_quantum``).
        p_xi: Standard normal draws ``(ξ1, ξ2)`` for the two pressure sensors at this sample
            (scaled by ``p_noise``), or ``None`` for no sensor noise.
        extra: Optional additive noise ``(n_y, n_p1, n_p2)`` (m, Pa, Pa) before quantisation
            (the ``noise_std`` of :func:`pneujax.simulate`).
    """
    y, p1, p2 = state.y, state.p1, state.p2
    if extra is not None:
        y, p1, p2 = y + extra[0], p1 + extra[1], p2 + extra[2]
    if p_xi is not None:
        p1 = p1 + params.p_noise * p_xi[0]
        p2 = p2 + params.p_noise * p_xi[1]
    return (
        quantise(y, params.y_quantum),
        quantise(p1, params.p_quantum),
        quantise(p2, params.p_quantum),
    )


def pressure_noise(key, n: int, params: PlantParams, dtype):
    """Standard normal draws ``(n, 2)`` for the pressure sensors, or zeros when ``p_noise`` is
    0 (then no random numbers are generated, unless ``p_noise`` is batched under ``vmap``)."""
    return jax.lax.cond(
        jnp.any(params.p_noise > 0.0),
        lambda: jax.random.normal(key, (n, 2), dtype),
        lambda: jnp.zeros((n, 2), dtype),
    )


def default_key():
    """The key used when a simulation is given none: ``jax.random.key(0)`` (so a run with
    sensor noise is still deterministic)."""
    return jax.random.PRNGKey(0)
