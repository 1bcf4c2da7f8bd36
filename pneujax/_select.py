"""``max``/``min``/``clip`` written as one ``where`` each, for the simulation's hot path.

``jnp.maximum``, ``jnp.minimum`` and ``jnp.clip`` split the gradient 50/50 at ties, and their
derivative rules cost a compare, two selects and a multiply per use. Inside the scanned closed
loop, reverse mode pays that at every sample: the reservoir limiter alone (10 max/min) had a
vector-Jacobian product 12× its forward cost. These forms give the whole gradient to one side at
a tie (a valid subgradient; ties have measure zero) and differentiate to a single select.

``clip`` also fixes a real bias: at a bound, ``jnp.clip``'s gradient is ½, so a pressure ratio of
exactly 1 (a chamber settled at its reservoir pressure) would get half the laminar slope.
"""

from __future__ import annotations

import jax.numpy as jnp


def maximum(a, b):
    """``max(a, b)``; at a tie the value and the gradient are ``a``'s."""
    return jnp.where(a >= b, a, b)


def minimum(a, b):
    """``min(a, b)``; at a tie the value and the gradient are ``a``'s."""
    return jnp.where(a <= b, a, b)


def clip(x, lo, hi):
    """``clip(x, lo, hi)`` (for ``lo <= hi``); at a bound the gradient is ``x``'s."""
    return jnp.where(x < lo, lo, jnp.where(x > hi, hi, x))
