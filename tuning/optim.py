"""The gradient phase's inner optimiser: which optax transformation a :class:`Method` builds.

The tuner's gradient phase (:mod:`tuning.phases`) steps every member's log-gains ``θ`` ``(M, P)``
with an optax transformation wrapped in the per-member NaN rollback
(:func:`tuning.rollback.rollback_nonfinite`). :func:`tuning.phases.inner_optimizer` builds that
inner transformation, and builds it here, from optax pieces only:

* **Adam** (``optax.scale_by_adam``) at ``learning_rate`` in ``θ`` units (a log-gain, or a linear
  leaf over a tenth of its box, :mod:`tuning.space`).
* **A schedule** of the learning rate (``optax.scale_by_learning_rate`` of an optax schedule):
  ``"constant"``, or ``"cosine"``: a linear warm-up from 0 over ``warmup_steps`` steps, then a
  cosine decay to ``final_fraction · learning_rate`` at ``decay_steps`` (then constant;
  ``optax.warmup_cosine_decay_schedule``).
* **A cap on each member's step** ``‖Δθ_m‖₂ ≤ step_cap`` (``optax.stateless``: a step whose norm
  is above the cap is scaled down onto it, direction kept). Why: Adam's first step moves every
  entry by about the learning rate (``m̂/√v̂ = g/|g|``), a step of norm ``lr·√P``; at ``P = 100``
  and the presets' ``lr = 0.2`` that is 2 in ``θ``, while on the test-bed plant the extended
  NPID's loss along ``−g`` is lowest near 0.3 and 22x the start at 1.4
  (``experiments/testbed_gradient.py``). A cap bounds the step at any ``P`` and leaves a
  low-dimensional problem's steps (norm ``lr·√P`` below the cap) as they were. Per tuned leaf
  (``groups``, :func:`leaf_groups`; ``TuneConfig.step_cap_groups = "leaf"``, the default): a
  scalar gain's step (about ``lr``) stays Adam's, and only a vector leaf (a spline's
  coefficients) is held to the cap; on a whole row, a PID's 3 gains beside a 125-coefficient
  spline would get ``cap/√128`` each.
* **Per-leaf learning rates**: ``TuneConfig.log_learning_rate`` for the log-scale leaves (the
  base controller's gains), ``learning_rate`` for the linear ones (a feedforward's terms and
  spline coefficients), as a factor per entry of ``θ`` after Adam's scaling.
* **Per-start step scales** (``TuneConfig.start_step_scales``): a factor on each member's whole
  step after the cap (its learning rate and its cap together), by the member's start, cycled
  over the starts: a portfolio of step sizes from one program. Why: at n >= 64 the problems
  disagree on the step that pays (``experiments/dimension_scaling.py``: an NPID feedforward on
  the nominal plant keeps improving at 3-4x the preset's step, a PID + spline on the test bed
  is worse there), and the members after the first cost little (2 -> 4 members: +15 % a step).

``Method()`` (no cap, constant) is ``optax.adam(learning_rate)`` exactly: the same updates bit
for bit (``tests/test_optim.py``). A :class:`Method` is a hashable NamedTuple of numbers, so it
can key the jitted update programs (``functools.lru_cache``) as the bare learning rate did.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import optax

SCHEDULES = ("constant", "cosine")
"""Valid :attr:`Method.schedule` values."""
CAP_GROUPS = ("leaf", "member")
"""Valid ``TuneConfig.step_cap_groups``: the cap per tuned leaf, or on a member's whole step."""


class Method(NamedTuple):
    """The inner optimiser's settings (a hashable key of the compiled update).

    Attributes:
        learning_rate: Adam's step size, ``θ`` units per step (> 0).
        step_cap: Largest L2 norm of one member's step in ``θ`` (None: no cap).
        schedule: ``"constant"`` or ``"cosine"`` (warm-up, then cosine decay).
        warmup_steps: Steps of the linear warm-up from 0 (``"cosine"`` only; >= 0).
        decay_steps: Step at which the cosine reaches ``final_fraction · learning_rate``
            (``"cosine"`` only; > ``warmup_steps``).
        final_fraction: The cosine's end value over ``learning_rate``, in [0, 1].
        groups: Column ranges ``(start, stop)`` of ``θ`` capped separately (each tuned leaf:
            a PID's ``kp``, an NPID's ``ff.k_v``, a spline's coefficients), or None: a member's
            whole row is one group.
        column_scale: A factor on the learning rate per entry of ``θ`` (``P`` floats), or None
            (1 everywhere): per-leaf learning rates (``TuneConfig.log_learning_rate``).
        row_scale: A factor on each member's whole step after the cap (``M`` floats), or None
            (1 everywhere): per-start step sizes (``TuneConfig.start_step_scales``).
    """

    learning_rate: float
    step_cap: float | None = None
    schedule: str = "constant"
    warmup_steps: int = 0
    decay_steps: int = 1
    final_fraction: float = 0.1
    groups: tuple[tuple[int, int], ...] | None = None
    column_scale: tuple[float, ...] | None = None
    row_scale: tuple[float, ...] | None = None


def check_method(m: Method) -> None:
    """``ValueError`` naming the bad value of ``m``."""

    def bad(name, value, why):
        raise ValueError(f"{name} must be {why}, got {value!r}")

    if not (math.isfinite(m.learning_rate) and m.learning_rate > 0):
        bad("learning_rate", m.learning_rate, "a finite number > 0")
    if m.step_cap is not None and not (math.isfinite(m.step_cap) and m.step_cap > 0):
        bad("step_cap", m.step_cap, "a finite number > 0 or None")
    if m.groups is not None and (
        [a for a, _ in m.groups[1:]] != [b for _, b in m.groups[:-1]] or m.groups[0][0] != 0
    ):
        bad("groups", m.groups, "contiguous column ranges from 0")
    if m.column_scale is not None and not all(math.isfinite(x) and x > 0 for x in m.column_scale):
        bad("log_learning_rate", m.column_scale, "finite and > 0 (as a factor per entry)")
    if m.row_scale is not None and not all(math.isfinite(x) and x > 0 for x in m.row_scale):
        bad("start_step_scales", m.row_scale, "finite and > 0 (as a factor per member)")
    if m.schedule not in SCHEDULES:
        bad("lr_schedule", m.schedule, f"one of {list(SCHEDULES)}")
    if (
        not isinstance(m.warmup_steps, int)
        or isinstance(m.warmup_steps, bool)
        or (m.warmup_steps < 0)
    ):
        bad("lr_warmup_steps", m.warmup_steps, "an integer >= 0")
    if m.schedule == "cosine" and not m.decay_steps > m.warmup_steps:
        bad("lr_warmup_steps", m.warmup_steps, f"below the steps of the decay ({m.decay_steps})")
    if not (math.isfinite(m.final_fraction) and 0.0 <= m.final_fraction <= 1.0):
        bad("lr_final_fraction", m.final_fraction, "in [0, 1]")


def leaf_groups(space) -> tuple[tuple[int, int], ...]:
    """The column range of each tuned leaf of a :class:`tuning.space.GainSpace` in ``θ``."""
    stops = np.cumsum(space.sizes)
    return tuple((int(b - n), int(b)) for b, n in zip(stops, space.sizes, strict=True))


def method_of(config, space=None, member_start=None) -> Method:
    """The :class:`Method` of a :class:`tuning.autotune.TuneConfig`: its ``learning_rate``,
    ``step_cap``, ``lr_schedule``, ``lr_warmup_steps`` and ``lr_final_fraction``; the cosine
    decays over the config's ``steps`` (the smoothing schedule's length; 1 for a constant
    rate, so that its compiled programs do not depend on the count); with
    ``step_cap_groups`` ``"leaf"`` and a ``space``, the cap holds per tuned leaf
    (:func:`leaf_groups`); with ``log_learning_rate`` and a ``space``, the log-scale leaves
    step at that rate (``column_scale``; None where it changes nothing). Nothing is checked
    here (:func:`check_method`)."""
    per_leaf = space is not None and config.step_cap_groups == "leaf"
    column_scale = None
    if space is not None and config.log_learning_rate is not None:
        factor = float(config.log_learning_rate) / float(config.learning_rate)
        per = [factor if scale == "log" else 1.0 for scale in space.scales]
        if any(f != 1.0 for f in per):
            column_scale = tuple(float(x) for x in np.repeat(per, space.sizes))
    row_scale = None
    scales = getattr(config, "start_step_scales", None)
    if scales:
        starts = np.arange(len(scales)) if member_start is None else np.asarray(member_start)
        row = [float(scales[int(k) % len(scales)]) for k in starts]
        row_scale = None if all(f == 1.0 for f in row) else tuple(row)
    return Method(
        learning_rate=float(config.learning_rate),
        step_cap=None if config.step_cap is None else float(config.step_cap),
        schedule=config.lr_schedule,
        warmup_steps=config.lr_warmup_steps,
        # Only the cosine reads the steps: a constant rate's program must not depend on the
        # count (an effort or a warm-up call with other steps would build another one).
        decay_steps=config.steps if config.lr_schedule == "cosine" else 1,
        final_fraction=float(config.lr_final_fraction),
        groups=leaf_groups(space) if per_leaf else None,
        column_scale=column_scale,
        row_scale=row_scale,
    )


def _capped(u, cap):
    """``u`` ``(M, k)`` with each row scaled to norm ``≤ cap`` (a zero row stays zero)."""
    norm = jnp.sqrt(jnp.sum(u * u, axis=1, keepdims=True))
    return u * jnp.where(norm > cap, cap / jnp.where(norm > cap, norm, 1.0), 1.0)


def cap_member_norm(cap: float, groups=None) -> optax.GradientTransformation:
    """Scale each member's update row ``u_m`` ``(M, P)`` to norm ``≤ cap``: ``u_m ·
    min(1, cap/‖u_m‖₂)``; with ``groups`` (column ranges covering the row), each range of the
    row separately."""

    def scale(updates, params=None):
        del params
        if groups is None:
            return _capped(updates, cap)
        return jnp.concatenate([_capped(updates[:, a:b], cap) for a, b in groups], axis=1)

    return optax.stateless(scale)


def _as_method(method: Method | float) -> Method:
    return method if isinstance(method, Method) else Method(float(method))


def static_part(method: Method | float) -> Method:
    """``method`` with its learning rate set to 1: what keys a compiled update whose learning
    rate is in the optimiser's state (:func:`build_injected`)."""
    return _as_method(method)._replace(learning_rate=1.0)


def _transform(m: Method, lr) -> optax.GradientTransformation:
    """The chain of ``m``'s settings at learning rate ``lr`` (a float, or a traced scalar
    inside ``optax.inject_hyperparams``)."""
    plain = m.column_scale is None and m.row_scale is None
    if m.step_cap is None and m.schedule == "constant" and plain:
        return optax.adam(lr)
    # The cosine is built at a peak of 1 and scaled by lr: optax's schedule branches in Python
    # on its peak value, which is a tracer when lr is injected (inside the jitted steps).
    rate = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=1.0,
        warmup_steps=m.warmup_steps,
        decay_steps=m.decay_steps,
        end_value=m.final_fraction,
    )
    parts = [optax.scale_by_adam()]
    if m.schedule != "constant":  # the schedule's shape at a peak of 1, times lr below
        parts.append(optax.scale_by_schedule(rate))
    parts.append(optax.scale_by_learning_rate(lr))
    if m.column_scale is not None:
        factor = np.asarray(m.column_scale)
        parts.append(optax.stateless(lambda u, params=None: u * factor))
    if m.step_cap is not None:
        parts.append(cap_member_norm(m.step_cap, m.groups))
    if m.row_scale is not None:  # after the cap: a member's rate and cap scale together
        rows = np.asarray(m.row_scale)[:, None]
        parts.append(optax.stateless(lambda u, params=None: u * rows))
    return optax.chain(*parts)


def build_injected(method: Method | float) -> optax.GradientTransformation:
    """The inner transformation of ``method`` (a bare float: Adam at that learning rate, as
    ``Method(learning_rate)``) with the learning rate in its state
    (``optax.inject_hyperparams``: ``state.hyperparams["learning_rate"]``), so that one compiled
    update, keyed by :func:`static_part`, serves every learning rate.

    Raises:
        ValueError: a setting out of range (:func:`check_method`).
    """
    m = _as_method(method)
    check_method(m)
    fixed = static_part(m)

    def factory(learning_rate):
        return _transform(fixed, learning_rate)

    return optax.inject_hyperparams(factory)(learning_rate=m.learning_rate)
