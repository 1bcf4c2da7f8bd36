"""The controller spec and the smooth surrogates of sign() and saturation.

A controller is a pure pair over pytrees (NamedTuples of float leaves), like optax's
``GradientTransformation``::

    state = init(gains, meas, ref, dt)
    u, state = step(gains, state, meas, ref, dt, smoothing)

with ``meas = [y, p1, p2]`` (m, Pa abs., Pa abs.: the outputs measured on the test bed),
``ref = [y_d, ẏ_d, ÿ_d, y⃛_d]`` (m, m/s, m/s², m/s³), ``dt`` the sample time in s and ``smoothing``
a float ≥ 0 (see below). ``u`` is in V about the valve's 5 V offset, saturated to ``±gains.u_max``.

Smoothing (used by gradient tuners to anneal towards the exact controller). With
``smoothing == 0`` every controller is the exact discrete law of thesis ch. 3. With
``smoothing = σ > 0``:

* every ``sign(x)`` becomes ``tanh(x / (σ·scale))``, where ``scale`` is the characteristic size of
  ``x`` listed in :data:`SMOOTHING_SCALES`;
* every hard saturation ``clip(x, lo, hi)`` becomes the softplus clip
  ``lo + w·softplus((x − lo)/w) − w·softplus((x − hi)/w)`` with width ``w = σ·scale``. It is
  C^∞, lies within ``w·ln 2`` of the hard clip everywhere (the largest gap is at the corners) and
  tends to it as ``σ → 0``.

``smoothing`` may be a traced value (so annealing does not recompile). Both branches are then
evaluated and selected with the JAX "double where" rule: the smooth branch is evaluated with a
safe width of 1 where ``σ == 0``, so no NaN reaches the gradient of the branch not taken.

Bounded internal states (not in the thesis; issue 11). A controller with integrators or an
observer can diverge while the plant stays bounded (the command saturates, the stroke has end
stops): with random gains at 0.01–100× the thesis', 91 of 128 cascade-NPID sets overflowed to a
NaN RMSE, and an overflowing state also makes the gradient NaN through a saturated command
(``0 · inf``). So every internal state is clipped, after its update, to a generous band
(:data:`STATE_BOUNDS`), chosen to the *contribution* of the state to the command or to the
velocity it feeds, so that normal operation never reaches it (the thesis' runs are unchanged):

* an integrator whose term enters the command (PID ``k_i I``, NPID ``k_pf k_γf σ_f``) is clipped
  so that the term is at most ``u_factor × u_max`` in magnitude (a clamping anti-windup that only
  acts 10× beyond saturation);
* an integrator whose term enters a velocity (NPID ``k_d λ_z ∫z``, ``k_γy σ_y``, and ``s_d``) is
  clipped so that the term is at most ``velocity`` m/s;
* the observer's estimate ŷ is kept within ``observer_band`` m of the measured position.

A bound that divides by a gain uses the "double where" rule (:func:`bound_by_gain`): a zero gain
gives an infinite bound without a ``0 · inf`` in the gradient. Clipping also cuts the chain of
derivatives through a state at its bound (its derivative there is 0), so the gradient of a
finite RMSE stays finite. Of the two options of issue 11 (bound the states, or guard ``u``),
this is the first only: with bounded states ``u`` is finite for finite gains, and a guard that
replaced a non-finite ``u`` by 0 V would only hide invalid input (a NaN gain), which the
simulation loop must keep flagging as a failed run. Each controller's
``at_bound(gains, state, meas)`` tells whether a state sits at its bound, for a status flag.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .._select import clip

SMOOTHING_SCALES = {
    "u": 1.0,
    "smc_sat": 1.0,
    "s_y1": 1e-3,
    "dx_f": 1.0,
}
"""Characteristic scale of each smoothed quantity (width = ``smoothing × scale``).

* ``u``: output saturation ±u_max of all controllers, V.
* ``smc_sat``: ``sat(s/φ)`` of the SMC (3.7), in units of ``s/φ`` (dimensionless).
* ``s_y1``: ``sign(s_y1)`` of the cascade NPID (3.14), m/s.
* ``dx_f``: ``sign(Δx_f)`` of the cascade NPID (3.24), N.
"""


STATE_BOUNDS = {
    "u_factor": 10.0,
    "velocity": 1000.0,
    "observer_band": 1.0,
}
"""Bounds of the controllers' internal states (see the module docstring).

* ``u_factor``: an integrator's term in the command is at most this many ``u_max`` (-).
* ``velocity``: an integrator's term in a velocity signal is at most this, m/s. The piston's top
  speed is below 3 m/s, but the NPID's internal velocity signals are large by design on a square
  wave (``λ_y Δy`` = 200 × 0.56 m = 112 m/s at the start of y_d5): 10 m/s bound the thesis' run
  there; 1000 m/s keeps every state finite without touching any thesis run.
* ``observer_band``: ``|ŷ − y| ≤`` this, m (more than the 0.76 m stroke).
"""


def gain_bound(gain, limit):
    """``limit / |gain|`` (``limit`` > 0), ``inf`` for a zero gain: the largest ``|x|`` with
    ``|gain · x| <= limit``. Computed on a safe denominator (double where), so its gradient is
    finite for every gain, zero included."""
    nonzero = gain != 0
    mag = jnp.where(nonzero, jnp.abs(gain), 1.0)
    return jnp.where(nonzero, limit / mag, jnp.inf)


def bound_by_gain(x, gain, limit):
    """Clip ``x`` so that ``|gain · x| <= limit`` (a zero gain leaves ``x`` free)."""
    b = gain_bound(gain, limit)
    return clip(x, -b, b)


def beyond(x, b) -> jax.Array:
    """True if ``|x| >= b`` (a state at its bound ``b``)."""
    return jnp.abs(x) >= b


def _is_static_zero(smoothing: Any) -> bool:
    return (
        isinstance(smoothing, (int, float)) and not isinstance(smoothing, bool) and (smoothing == 0)
    )


def smooth_sign(x, smoothing, scale: float):
    """``sign(x)`` (with sign(0) = 0) if ``smoothing == 0``, else ``tanh(x/(smoothing·scale))``."""
    exact = jnp.sign(x)
    if _is_static_zero(smoothing):
        return exact
    eps = smoothing * scale
    on = eps > 0
    safe = jnp.where(on, eps, 1.0)
    return jnp.where(on, jnp.tanh(x / safe), exact)


def smooth_clip(x, lo, hi, smoothing, scale: float):
    """``clip(x, lo, hi)`` if ``smoothing == 0``, else the softplus clip of width
    ``w = smoothing·scale``: ``lo + w·softplus((x − lo)/w) − w·softplus((x − hi)/w)``."""
    exact = clip(x, lo, hi)
    if _is_static_zero(smoothing):
        return exact
    w = smoothing * scale
    on = w > 0
    safe = jnp.where(on, w, 1.0)
    soft = lo + safe * jax.nn.softplus((x - lo) / safe) - safe * jax.nn.softplus((x - hi) / safe)
    return jnp.where(on, soft, exact)


def saturate_u(u, u_max, smoothing):
    """Output saturation ``±u_max`` (V), smoothed with width ``smoothing × 1 V``."""
    return smooth_clip(u, -u_max, u_max, smoothing, SMOOTHING_SCALES["u"])


class GainField(NamedTuple):
    """One field of a controller's gains NamedTuple: the one place its unit and tunability live.

    Attributes:
        name: Field name.
        unit: SI unit, e.g. ``"V/m"``.
        tunable: Whether a tuner varies it by default (False: a model constant the law needs,
            such as the identified model, piston areas or the saturation).
    """

    name: str
    unit: str
    tunable: bool = False


def gain_table(gains_type: type, fields: Sequence[GainField]) -> dict:
    """The ``gain_units`` and ``tunable`` arguments of :class:`Controller` from one table.

    Raises:
        ValueError: the table's names are not exactly ``gains_type``'s fields, in order.
    """
    names = tuple(f.name for f in fields)
    if names != tuple(gains_type._fields):
        raise ValueError(
            f"gain table {names} does not list the fields {gains_type._fields} of "
            f"{gains_type.__name__} in order"
        )
    return {
        "gain_units": tuple((f.name, f.unit) for f in fields),
        "tunable": tuple(f.name for f in fields if f.tunable),
    }


class Controller(NamedTuple):
    """Specification of a discrete-time controller (hashable: usable as a static jit argument).

    Attributes:
        name: Registry key (``"pid"``, ``"smc"``, ``"npid"``).
        gains_type: NamedTuple class of the gains (every field a float leaf).
        gain_units: ``((field, unit), ...)`` for every field of ``gains_type``, in order.
        tunable: Fields a tuner should vary by default; the others are model constants the law
            needs (identified model, piston areas, saturation). Both are built from one table of
            :class:`GainField` per controller by :func:`gain_table`.
        init: ``init(gains, meas, ref, dt) -> state``.
        step: ``step(gains, state, meas, ref, dt, smoothing) -> (u, state)``.
        y_hat: ``y_hat(state) -> ŷ`` (m), the observer's position estimate at the sample the state
            belongs to; ``None`` for controllers without an observer.
        equations: Thesis equations implemented, e.g. ``"(3.1)"``.
        at_bound: ``at_bound(gains, state, meas) -> bool``: whether a state returned by ``step``
            (with the same ``meas``) sits at one of its :data:`STATE_BOUNDS`; ``None`` for a
            controller without bounded states.
        checkpoint_policy: What the simulation's rematerialised scan stores per sample for
            reverse mode (:data:`pneujax._simulate.CHECKPOINT_POLICIES`: ``"valve"``,
            ``"rates"`` or ``"nothing"``, each also with a ``"plant-"`` prefix that
            rematerialises only the plant step); speed only, the gradient is the same up to
            rounding.
            Chosen per controller by measurement (docs/gradient_cost.md).
    """

    name: str
    gains_type: type
    gain_units: tuple[tuple[str, str], ...]
    tunable: tuple[str, ...]
    init: Callable
    step: Callable
    y_hat: Callable | None = None
    equations: str = ""
    at_bound: Callable | None = None
    checkpoint_policy: str = "valve"

    @property
    def gain_names(self) -> tuple[str, ...]:
        """Names of all gain fields, in order."""
        return tuple(n for n, _ in self.gain_units)

    def units(self, field: str) -> str:
        """Unit of one gain field."""
        return dict(self.gain_units)[field]
