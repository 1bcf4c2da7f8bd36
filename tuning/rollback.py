"""Per-member NaN rollback as an optax gradient transformation.

The tuner optimises many independent members at once (a leading member axis on the parameters,
``(M, P)``). When one member's loss or gradient is NaN/inf at its current parameters, that
member — and only that member — goes back to its last finite parameters and optimiser state,
its step size is multiplied by ``shrink``, and it takes no step; the others step normally.

``optax.apply_if_finite`` does not fit: it checks the updates as a whole (one NaN anywhere skips
the step of every member), it keeps the current parameters (here the current parameters are
the bad ones: the NaN was found *at* them, so they must be left) and it has no step-size scale.
:func:`rollback_nonfinite` is the same idea per member, with the rollback expressed as an
update (``good − params``) so that ``optax.apply_updates`` applies it. The member's loss is
passed as the ``value`` extra argument (as optax's line searches take it), so a NaN loss with a
finite gradient is caught too.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


class RollbackState(NamedTuple):
    """State of :func:`rollback_nonfinite` (leading axis = members where it has one).

    Attributes:
        inner: The wrapped optimiser's state at the current parameters.
        good_inner: Its state at the last finite parameters.
        good_params: The last parameters whose loss and gradient were finite, ``(M, P)``.
        scale: Step-size scale per member, ``(M,)`` (1 at the start, × ``shrink`` per rollback).
    """

    inner: optax.OptState
    good_inner: optax.OptState
    good_params: jax.Array
    scale: jax.Array


def member_axes(inner: optax.GradientTransformation, params) -> optax.OptState:
    """Which leaves of ``inner``'s state have a member axis (a pytree of bools of the state's
    structure): the leaves whose leading dimension follows the number of members, found by
    initialising the state abstractly (``jax.eval_shape``) for ``M`` and ``M + 1`` members. No
    leaf is guessed from its shape (a scalar step count stays shared even if ``M`` is 1)."""
    shape = jnp.shape(params)
    one = jax.eval_shape(inner.init, jax.ShapeDtypeStruct(shape, jnp.result_type(params)))
    more = (shape[0] + 1, *shape[1:])
    two = jax.eval_shape(inner.init, jax.ShapeDtypeStruct(more, jnp.result_type(params)))
    return jax.tree_util.tree_map(
        lambda a, b: len(a.shape) > 0 and a.shape[0] != b.shape[0], one, two
    )


def select_rows(mask, new, old, axes, *, shared_from_new: bool):
    """Member-wise choice between two pytrees: ``new`` where ``mask`` ``(M,)`` is true, else
    ``old``, on the leaves ``axes`` marks as having a leading member axis
    (:func:`member_axes`). The other leaves (Adam's step count) come from ``new`` if
    ``shared_from_new``, else from ``old``."""

    def one(has_axis, n, o):
        if has_axis:
            return jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o)
        return n if shared_from_new else o

    return jax.tree_util.tree_map(one, axes, new, old)


def member_finite(grads, value=None):
    """True per member where every gradient entry (and ``value``, if given) is finite, ``(M,)``."""
    ok = jnp.all(jnp.isfinite(grads.reshape(grads.shape[0], -1)), axis=1)
    if value is not None:
        ok = ok & jnp.isfinite(value)
    return ok


def rollback_nonfinite(
    inner: optax.GradientTransformation, shrink: float = 0.5
) -> optax.GradientTransformationExtraArgs:
    """Wrap ``inner`` so that a member with a non-finite loss or gradient is rolled back.

    Args:
        inner: The optimiser (e.g. ``optax.adam``), applied to all members at once.
        shrink: Factor on a member's step size per rollback, in (0, 1].

    Returns:
        A transformation whose ``update(grads, state, params, value=loss)`` returns, per member,
        ``scale · inner_update`` where the member is finite, and ``good_params − params`` (back
        to its last finite point, no step) where it is not.
    """
    if not (0 < shrink <= 1):
        raise ValueError(f"shrink must be in (0, 1], got {shrink!r}")

    def init(params):
        s = inner.init(params)
        return RollbackState(s, s, params, jnp.ones(params.shape[0], params.dtype))

    def update(grads, state, params=None, *, value=None, **extra):
        del extra
        ok = member_finite(grads, value)
        axes = member_axes(inner, params)
        at = jnp.where(ok[:, None], params, state.good_params)
        inner_state = select_rows(ok, state.inner, state.good_inner, axes, shared_from_new=True)
        scale = jnp.where(ok, state.scale, shrink * state.scale)
        safe = jnp.where(ok[:, None], grads, 0.0)
        # optax mixes a float decay with its int32 step count; allow that under strict promotion.
        with jax.numpy_dtype_promotion("standard"):
            step, new_inner = inner.update(safe, inner_state, at)
        new_inner = select_rows(ok, new_inner, inner_state, axes, shared_from_new=True)
        step = jnp.where(ok[:, None], scale[:, None] * step, 0.0)
        updates = (at - params) + step
        return updates, RollbackState(new_inner, inner_state, at, scale)

    return optax.GradientTransformationExtraArgs(init, update)


def reset_members(
    inner: optax.GradientTransformation, state: RollbackState, mask, params
) -> RollbackState:
    """Restart the members where ``mask`` is true at ``params`` (``(M, P)``, the new rows):
    fresh rows of ``inner``'s state (the optimiser :func:`rollback_nonfinite` wraps), ``params``
    as their last good point, step-size scale 1."""
    fresh, axes = inner.init(params), member_axes(inner, params)
    return RollbackState(
        inner=select_rows(mask, fresh, state.inner, axes, shared_from_new=False),
        good_inner=select_rows(mask, fresh, state.good_inner, axes, shared_from_new=False),
        good_params=jnp.where(mask[:, None], params, state.good_params),
        scale=jnp.where(mask, 1.0, state.scale),
    )
