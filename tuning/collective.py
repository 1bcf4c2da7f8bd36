"""Host-side decisions that every process of a ``jax.distributed`` run must take alike.

A multi-process run executes the same jitted collectives in every process, so every process
must make the same host decisions (how many steps, when to stop). Decisions that depend on
numbers the computation returned already agree (the outputs are replicated,
:mod:`tuning.objective`); decisions that depend on the wall clock do not: each process has its
own clock, and one that stops a step earlier than the others leaves them waiting in a
collective for ever. :func:`stop_together` makes such a decision once, in process 0, and
broadcasts it (``multihost_utils.broadcast_one_to_all``). With one process it costs nothing.
"""

from __future__ import annotations

import jax
import numpy as np


def stop_together(stop: bool) -> bool:
    """Process 0's ``stop`` in every process (a broadcast, only when ``jax.process_count() > 1``);
    with one process, ``stop`` itself.

    Every process must call it at the same point of the same loop (it is a collective).
    """
    if jax.process_count() == 1:
        return bool(stop)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.bool_(stop)))


def agree(value: int) -> int:
    """Process 0's non-negative integer ``value`` in every process (how many steps a dispatch
    takes when the clock chose it); with one process, ``value`` itself. A collective, like
    :func:`stop_together`."""
    if jax.process_count() == 1:
        return int(value)
    from jax.experimental import multihost_utils

    return int(multihost_utils.broadcast_one_to_all(np.int64(value)))
