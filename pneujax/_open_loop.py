"""Open-loop simulation: a sequence of held valve commands through the plant (one ``lax.scan``)."""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._select import clip
from ._timing import TS
from .dynamics import leak_flows, piston_force
from .integrator import check_integrator
from .params import PlantParams
from .plant import opening_now, plant_init, plant_step, spool_discretisation
from .valve import mass_flows


class OpenLoopResult(NamedTuple):
    """Trajectory of an open-loop run, sampled at the instants the commands are applied.

    Attributes:
        t: Sample instants ``k·dt``, s, shape ``(n,)``.
        x: States ``[y, ẏ, p1, p2]`` at ``t`` (m, m/s, Pa abs., Pa abs.), shape ``(n, 4)``.
        u: Applied (saturated) commands, V, held on ``[t_k, t_k + dt)``, shape ``(n,)``.
        mdot: Mass flows into chambers 1 and 2 at ``t`` (valve and leaks), kg/s, shape ``(n, 2)``.
        x_final: State at ``n·dt``, shape ``(4,)``.
    """

    t: jax.Array
    x: jax.Array
    u: jax.Array
    mdot: jax.Array
    x_final: jax.Array

    @property
    def y(self):
        """Position, m."""
        return self.x[..., 0]

    @property
    def v(self):
        """Velocity, m/s."""
        return self.x[..., 1]

    @property
    def p1(self):
        """Chamber-1 pressure, Pa absolute."""
        return self.x[..., 2]

    @property
    def p2(self):
        """Chamber-2 pressure, Pa absolute."""
        return self.x[..., 3]


def rest_state(y0, params: PlantParams, p2=None):
    """State at rest at position ``y0`` (m) with the chamber pressures in force balance.

    ``A1 (p1 − patm) = A2 (p2 − patm)`` (docs/thesis_reading.md "Plant model"). The balance leaves
    one pressure free: ``p2`` defaults to the mid pressure ``(patm + ps)/2`` (a closed, critically
    centred valve); pass another value (Pa absolute) to change it.
    """
    if p2 is None:
        p2 = 0.5 * (params.patm + params.ps)
    p1 = params.patm + params.A2 / params.A1 * (p2 - params.patm)
    y0 = jnp.asarray(y0, dtype=jnp.result_type(float))
    return jnp.stack([y0, jnp.zeros_like(y0), p1 + 0 * y0, p2 + 0 * y0])


@partial(jax.jit, static_argnames=("substeps", "integrator"))
def _open_loop(u, x0, params, dt, substeps, integrator):
    u = clip(u, -params.u_max, params.u_max)
    spool = spool_discretisation(params, dt / substeps)

    def body(state, uk):
        o = opening_now(state, uk, params)
        m1, m2 = mass_flows(state.p1, state.p2, o, params)
        l1, l2, _ = leak_flows(state.p1, state.p2, params)
        new = plant_step(state, uk, params, dt, substeps, integrator, spool)
        return new, (jnp.stack(state.x), jnp.stack([m1 + l1, m2 + l2]))

    final, (xs, mdot) = jax.lax.scan(body, plant_init(x0), u)
    t = jnp.arange(u.shape[0], dtype=xs.dtype) * dt
    return OpenLoopResult(t=t, x=xs, u=u, mdot=mdot, x_final=jnp.stack(final.x))


def open_loop(
    u, x0, params: PlantParams | None = None, *, dt=TS, substeps: int = 2, integrator: str = "ros2"
) -> OpenLoopResult:
    """Simulate the plant for a sequence of valve commands held one sample each.

    Args:
        u: Commands, V (±u_max about the 5 V offset), shape ``(n,)``; saturated to ±u_max. They
            reach the valve through the plant's delay, spool and dead band
            (:mod:`pneujax.plant`).
        x0: Initial state ``[y, ẏ, p1, p2]`` (m, m/s, Pa, Pa); see :func:`rest_state`. The
            bristle deflection starts at 0, the spool at rest in the centre, the delay line
            empty (:func:`pneujax.plant_init`).
        params: Plant parameters (defaults: :class:`PlantParams`).
        dt: Sample time, s.
        substeps: Integrator steps per sample (2 keeps position within ~0.02 mm and pressures
            within ~0.5 kPa of a Radau solution on App. A's signals; see the tests).
        integrator: ``"ros2"`` or ``"rk4"`` (:data:`pneujax.INTEGRATORS`).

    Returns:
        :class:`OpenLoopResult`. Jit-compiled (one ``lax.scan``); differentiable in ``u``,
        ``x0`` and ``params``; ``vmap`` it for batches.
    """
    check_integrator(integrator, substeps)
    params = PlantParams() if params is None else params
    u = jnp.asarray(u, dtype=jnp.result_type(float))
    if u.ndim != 1:
        raise ValueError(f"u must be a 1-D sequence of commands, got shape {u.shape}")
    x0 = jnp.asarray(x0, dtype=u.dtype)
    if x0.shape != (4,):
        raise ValueError(f"x0 must have shape (4,) = [y, v, p1, p2], got {x0.shape}")
    return _open_loop(u, x0, params, dt, substeps, integrator)


def force(result: OpenLoopResult, params: PlantParams):
    """Pneumatic force ``x_f`` (2.46) along a result, N."""
    return piston_force(result.p1, result.p2, params)
