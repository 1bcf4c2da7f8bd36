"""Timing helper shared by the benchmark scripts (run as ``python benchmarks/<name>.py``)."""

from __future__ import annotations

import time


def best_time(fn, *args, repeats: int) -> float:
    """Best wall time (s) of ``fn(*args)`` over ``repeats`` runs after one warm-up call (which
    compiles), each waited for with ``jax.block_until_ready``."""
    import jax

    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best
