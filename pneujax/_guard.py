"""A derivative guard on the scan carry: the forward value is untouched, the carry's adjoint (or
tangent) is kept finite.

Why (issue 11, experiments/nan_fuzz.py): some gain sets at 0.01–100× the thesis' chatter inside
a boundary layer where the *linearised* closed loop is unstable. The run itself stays bounded
(finite RMSE), but the true derivative of the RMSE grows like the product of the per-sample
Jacobians: on one SMC set 1e13 after 0.3 s, 1e180 after 7.5 s, then it overflows and
``inf − inf`` gives a NaN gradient. Such a derivative is correct but useless; a NaN poisons a
whole vmapped batch of gradients.

What the guard does. At the entry of every sample ``k`` of the scan, the cotangent ``λ_k`` of the
carry (plant state, controller state, accumulators: all float leaves, jointly) passes through

.. math::

    λ_k ← s_k λ_k, \\qquad s_k = \\begin{cases} 1 & \\max_i |λ_{k,i}| \\le B \\\\
    B / \\max_i |λ_{k,i}| & \\text{finite, larger} \\\\ 0 & \\text{some entry NaN/inf}
    \\end{cases}

with ``B`` = :data:`GUARD_BOUND` (1e50, in the carry's own units: 1/m, 1/Pa, … per unit of the
loss). Rescaling the *whole* cotangent by one positive factor keeps its direction, so the guarded
gradient is

.. math::

    \\tilde g = \\sum_k \\Big(\\prod_{j > k} s_j\\Big) g_k,

the true per-sample contributions ``g_k`` with those of the samples before a blow-up discounted
(a truncated derivative, as gradient-norm clipping in back-propagation through time, Pascanu et
al. 2013). **It equals the true gradient bit for bit whenever no adjoint exceeds B** (``s_k = 1``
selects ``λ_k`` itself): on the thesis' gains the largest carry adjoint is many orders of magnitude
below 1e50 (tests/test_reliability.py checks bitwise equality and central differences). It differs
only on runs whose true derivative is astronomically large (> ~1e50), where it is a finite
descent-meaningful direction with an honest, huge magnitude instead of NaN.

Mode. ``jax.custom_vjp`` cannot be differentiated in forward mode and ``jax.custom_jvp`` cannot
have a non-linear transpose, so the guard is chosen by mode (``grad_guard``, static):
``"reverse"`` (the default; for ``jax.grad`` / ``value_and_grad``; ``jax.jvp``/``jacfwd`` then
raise JAX's "can't apply forward-mode autodiff (jvp) to a custom_vjp function"), ``"forward"``
(the same rescaling applied to the tangent at every sample, per tangent direction; for ``jvp`` /
``jacfwd``; reverse mode then fails to transpose), or ``"none"`` (the plain true derivative, both
modes). The forward pass is the identity in every mode.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

GUARD_BOUND = 1e50
"""Default bound ``B`` of the carry's adjoint/tangent (max-abs over its float leaves)."""

GRAD_GUARDS = ("reverse", "forward", "none")
"""Valid ``grad_guard`` values."""


def check_guard(grad_guard: str) -> None:
    """ValueError for an unknown ``grad_guard``."""
    if grad_guard not in GRAD_GUARDS:
        raise ValueError(f"unknown grad_guard {grad_guard!r}; valid: {list(GRAD_GUARDS)}")


def _rescale(bound, leaves):
    """The leaves scaled jointly by ``s`` (see the module docstring); unchanged bits if s = 1."""
    big = jnp.max(jnp.stack([jnp.max(jnp.abs(c)) for c in leaves]))
    finite = jnp.isfinite(big)
    over = big > bound
    scale = jnp.where(finite, bound / jnp.where(over & finite, big, 1.0), 0.0)
    keep = finite & ~over
    return tuple(jnp.where(keep, c, jnp.where(finite, c * scale, 0.0)) for c in leaves)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _reverse(bound, leaves):
    return leaves


def _reverse_fwd(bound, leaves):
    return leaves, None


def _reverse_bwd(bound, _, cts):
    return (_rescale(bound, cts),)


_reverse.defvjp(_reverse_fwd, _reverse_bwd)


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def _forward(bound, leaves):
    return leaves


@_forward.defjvp
def _forward_jvp(bound, primals, tangents):
    (leaves,), (dleaves,) = primals, tangents
    return leaves, _rescale(bound, dleaves)


def guard(tree, grad_guard: str = "reverse", bound: float = GUARD_BOUND):
    """``tree`` unchanged; its float leaves' derivative guarded (module docstring).

    Args:
        tree: The scan carry (any pytree; non-float leaves, e.g. flags, pass untouched).
        grad_guard: ``"reverse"``, ``"forward"`` or ``"none"`` (static).
        bound: ``B``, the largest max-abs adjoint/tangent left as it is (static).
    """
    if grad_guard == "none":
        return tree
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    pos = [i for i, x in enumerate(leaves) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    fn = _reverse if grad_guard == "reverse" else _forward
    out = fn(float(bound), tuple(leaves[i] for i in pos))
    for i, x in zip(pos, out, strict=True):
        leaves[i] = x
    return jax.tree_util.tree_unflatten(treedef, leaves)
