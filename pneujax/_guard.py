r"""A derivative guard on the scan carry: the forward value is untouched, the carry's adjoint (or
tangent) is kept finite.

Why (issue 11, experiments/nan_fuzz.py): some gain sets at 0.01–100× the thesis' chatter inside
a boundary layer where the *linearised* closed loop is unstable. The run itself stays bounded
(finite RMSE), but the true derivative of the RMSE grows like the product of the per-sample
Jacobians: on one SMC set 1e13 after 0.3 s, 1e180 after 7.5 s, then it overflows and
``inf − inf`` gives a NaN gradient. Such a derivative is correct but useless; a NaN poisons a
whole vmapped batch of gradients.

What the guard does. At the entry of every sample ``k`` of the scan, the cotangent ``λ_{k,i}`` of
each float leaf ``i`` of the carry (y, v, p1, p2, the spool and friction states, the delay line,
each controller state, the accumulators; an array leaf as one) passes through

.. math::

    λ_{k,i} ← s_{k,i} λ_{k,i}, \qquad s_{k,i} = \begin{cases} 1 & \max |λ_{k,i}| \le B \\
    B / \max |λ_{k,i}| & \text{finite, larger} \\ 0 & \text{NaN/inf}
    \end{cases}

with ``B`` = :data:`GUARD_BOUND` (1e50, in that leaf's units per unit of the loss: 1/m, s/m,
1/Pa, …). The guarded gradient is the one of the adjoint recursion
``λ_k = S_k (J_kᵀ λ_{k+1} + ∂ℓ_k/∂x_k)`` with ``S_k = diag(s_{k,i})``: a truncated derivative,
as gradient clipping in back-propagation through time (Pascanu et al. 2013), whose samples before
a blow-up contribute at most ``B``-sized adjoints. **It equals the true gradient bit for bit
whenever no adjoint exceeds B** (``s = 1`` selects ``λ`` itself): on the thesis' gains the largest
carry adjoint is many orders of magnitude below 1e50 (tests/test_reliability.py, benchmarks:
see experiments/nan_fuzz.py). It differs only on runs whose true derivative is astronomically
large (> ~1e50), where it gives a finite, huge gradient instead of NaN.

Each leaf is guarded by its own ``custom_vjp`` call rather than all leaves by one (which would
keep the direction of the whole adjoint): one joint call marks every leaf as differentiated and
keeps unused ones alive, which cost 1.8x in reverse mode (PID, benchmarks/gradient_cost.py);
leaf by leaf the guard costs nothing measurable.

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
    """The leaves scaled jointly by ``s`` (see the module docstring; :func:`guard` passes one
    leaf at a time); unchanged bits if s = 1."""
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
        tree: The scan carry (any pytree; non-float leaves, e.g. flags, pass untouched); each
            float leaf is guarded on its own.
        grad_guard: ``"reverse"``, ``"forward"`` or ``"none"`` (static).
        bound: ``B``, the largest max-abs adjoint/tangent left as it is (static).
    """
    if grad_guard == "none":
        return tree
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    pos = [i for i, x in enumerate(leaves) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    fn = _reverse if grad_guard == "reverse" else _forward
    for i in pos:
        (leaves[i],) = fn(float(bound), (leaves[i],))
    return jax.tree_util.tree_unflatten(treedef, leaves)
