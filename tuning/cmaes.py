"""CMA-ES helpers shared by the search phases (:mod:`tuning.phases`).

One CMA-ES (``cma.CMAEvolutionStrategy``, Hansen's reference implementation) per member: per
trajectory and shared, each in the member's log-gain box. Candidate ``r`` of member ``m`` is
start ``r`` of a :class:`~tuning.objective.Layout` with ``popsize`` starts, so one generation
of every member is one vmapped, jitted exact evaluation.

Why pycma: it is numpy-only (no second JAX stack: evosax pins its own JAX/flax versions), and
the simulations, not the CMA-ES updates, are the cost. Its state is not arrays, so
:class:`tuning.phases.CMAES` keeps the asked points and told losses as its state and rebuilds
the strategies by replaying them (deterministic given pycma's seed and the same tells).
"""

from __future__ import annotations

import numpy as np

BAD = 1e6
"""Loss told to CMA-ES for a non-finite candidate (normalised losses are O(1))."""


def popsize_for(n_params: int) -> int:
    """CMA-ES's default population ``4 + ⌊3 ln P⌋`` (7 for 3 gains, 10 for 10)."""
    return 4 + int(3 * np.log(n_params))


def member_rows(lay, n_m: int) -> list:
    """Candidate rows of each searched member (per-trajectory members, then the shared one) in
    a population layout ``lay``."""
    rows = [lay.per_trajectory_members(j) for j in range(lay.n_traj if lay.n_per else 0)]
    if lay.n_shared:
        rows.append(lay.shared_members())
    if len(rows) != n_m:
        raise ValueError(f"{n_m} members to search, but the population layout has {len(rows)}")
    return rows
