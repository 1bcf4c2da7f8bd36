"""Let XLA compile each simulation loop into one CPU kernel (set at ``import pneujax``).

A closed-loop run is a ``lax.scan`` of ~13,000 tiny steps (a handful of float64 lanes each). XLA's
CPU runtime executes a loop body as a sequence of separately dispatched kernels, ~50 per step
forward and ~250 in reverse mode, and that dispatch, not arithmetic, was most of the run time.
XLA has a pass that compiles a whole while loop into a single kernel when the loop touches less
than ``xla_cpu_small_while_loop_byte_threshold`` bytes (1 kB by default). Raising the threshold
makes every simulation loop eligible (measured on 2 CPU cores, 6 trajectories × 20 s: a forward
run 4.4–6.1× and a value-and-gradient evaluation 8.5–14× faster, identical results;
``benchmarks/gradient_cost.py --compare-xla``).

:func:`enable_compiled_cpu_loops` adds the option to ``XLA_FLAGS`` at ``import pneujax`` unless

* the environment variable ``PNEUJAX_NO_XLA_FLAGS`` is set (to anything non-empty),
* ``XLA_FLAGS`` already names the option (your value wins), or
* JAX's backend is already running (flags are read once, when it starts): import ``pneujax``
  before running JAX computations, or set the option yourself::

      XLA_FLAGS="--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"

The option only affects the CPU backend.
"""

from __future__ import annotations

import os
import re

SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
DEFAULT_THRESHOLD = 1_000_000_000
"""Bytes: loops touching less are compiled as one kernel (every pneujax loop up to ~10⁵ runs)."""
OPT_OUT_ENV = "PNEUJAX_NO_XLA_FLAGS"


def with_small_loop_option(flags: str, threshold: int = DEFAULT_THRESHOLD) -> str:
    """``flags`` (an ``XLA_FLAGS`` string) with the small-loop option added to
    ``--xla_backend_extra_options`` (merged into an existing one)."""
    option = f"{SMALL_LOOP_OPTION}={int(threshold)}"
    match = re.search(r"--xla_backend_extra_options=(\S*)", flags)
    if match is None:
        return f"{flags} --xla_backend_extra_options={option}".strip()
    merged = f"{match.group(1)},{option}" if match.group(1) else option
    return flags[: match.start(1)] + merged + flags[match.end(1) :]


def enable_compiled_cpu_loops(threshold: int = DEFAULT_THRESHOLD) -> bool:
    """Add the small-loop option to ``XLA_FLAGS`` if allowed (see module doc).

    Returns:
        True if the option was added now, False if it was left alone.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get(OPT_OUT_ENV) or SMALL_LOOP_OPTION in flags:
        return False
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return False
    os.environ["XLA_FLAGS"] = with_small_loop_option(flags, threshold)
    return True


def compiled_cpu_loops() -> bool:
    """Whether ``XLA_FLAGS`` names the small-loop option (as set by pneujax or by you)."""
    return SMALL_LOOP_OPTION in os.environ.get("XLA_FLAGS", "")


# Applied on import (pneujax/__init__.py imports this module first).
enable_compiled_cpu_loops()
