"""Helpers shared by the hand-written derivative rules (``jax.custom_jvp`` with
``symbolic_zeros=True``) of :mod:`pneujax.dynamics` and :mod:`pneujax.integrator`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero


def is_zero(t) -> bool:
    """Whether a tangent is a symbolic zero (its input is not being differentiated)."""
    return isinstance(t, SymbolicZero)


def dense(t, like):
    """The tangent ``t`` as an array: zeros shaped like ``like`` for a symbolic zero."""
    return jnp.zeros_like(like) if is_zero(t) else t


def fallback_tangent(fn, params, dparams):
    """``jax.jvp(fn, (params,), (dparams,))[1]``, or None if no leaf of ``dparams`` is perturbed.

    The rules differentiate the plant parameters by automatic differentiation of the plain
    formulas (``fn``): rarely asked for, so it costs nothing unless some parameter is traced.
    """
    if all(is_zero(t) for t in jax.tree_util.tree_leaves(dparams, is_leaf=is_zero)):
        return None
    dparams = jax.tree_util.tree_map(dense, dparams, params, is_leaf=is_zero)
    return jax.jvp(fn, (params,), (dparams,))[1]
