"""CMA-ES over the same box and loss as the gradient tuner (pycma, batched evaluation).

One CMA-ES (``cma.CMAEvolutionStrategy``, Hansen's reference implementation) per member: per
trajectory and shared, each in the member's log-gain box, started at the thesis' gains (shared:
their geometric mean) with step size ``sigma0`` in log-gain units. Each generation asks every
member's population, evaluates all candidates **exactly** (``smoothing = 0``) in one vmapped,
jitted call of :meth:`tuning.objective.Problem.exact_loss` (candidate ``r`` of member ``m`` is
start ``r`` of a :class:`~tuning.objective.Layout` with ``popsize`` starts) and tells the
losses back; a non-finite loss is told as a large finite one.

Why pycma: it is numpy-only (no second JAX stack: evosax pins its own JAX/flax versions), and
the simulations, not the CMA-ES updates, are the cost; the batch of all members' populations is
already one vmapped JAX call.
"""

from __future__ import annotations

import time

import numpy as np

from .collective import stop_together
from .objective import Problem

_BAD = 1e6
"""Loss told to CMA-ES for a non-finite candidate (normalised losses are O(1))."""


def popsize_for(n_params: int) -> int:
    """CMA-ES's default population ``4 + ⌊3 ln P⌋`` (7 for 3 gains, 10 for 10)."""
    return 4 + int(3 * np.log(n_params))


def run_cmaes(
    pop_problem: Problem,
    center: np.ndarray,
    popsize: int,
    generations: int,
    sigma0: float,
    seed: int,
    deadline: float | None = None,
    callback=None,
):
    """Run one CMA-ES per member of ``center`` ``(M, P)`` (member order of the result layout).

    Args:
        pop_problem: Problem whose layout has ``popsize`` starts per member (candidates).
        center: Start mean of each member, log-gains ``(M, P)``: the per-trajectory members
            (one per trajectory, if tuned) then the shared one (if tuned).
        popsize: Candidates per member and generation.
        generations: Maximum number of generations.
        sigma0: Initial step size, log-gain units.
        seed: Seed (CMA-ES member ``m`` uses ``seed + m``).
        deadline: ``time.perf_counter()`` value by which the last generation should end: no
            generation starts that would end after it at the last generation's pace.
        callback: ``callback(generation, best_loss (M,))`` after each generation.

    Returns:
        ``(best_theta (M, P), best_loss (M,), generations_done, evaluations)``.
    """
    import cma

    lay = pop_problem.layout
    lo, hi = pop_problem.space.log_lo, pop_problem.space.log_hi
    n_m = center.shape[0]
    # Member m of the result layout (one start per mode: per-trajectory members 0..T-1, then
    # one shared member) -> its candidate rows in the population layout.
    rows = _member_rows(lay, n_m)
    opts = {"bounds": [list(lo), list(hi)], "popsize": popsize, "verbose": -9}
    es = [
        cma.CMAEvolutionStrategy(np.clip(center[m], lo, hi), sigma0, {**opts, "seed": seed + m + 1})
        for m in range(n_m)
    ]
    best_theta = center.copy()
    best_loss = np.full(n_m, np.inf)
    theta = np.zeros((lay.n_members, center.shape[1]))
    done = evals = 0
    t_gen = 0.0  # duration of the last generation (the first one includes its compilation):
    # no generation starts that would end after the deadline
    for gen in range(generations):
        if deadline is not None and stop_together(time.perf_counter() + t_gen >= deadline):
            break  # process 0's clock decides for every process (tuning.collective)
        t_start = time.perf_counter()
        cands = [np.asarray(e.ask()) for e in es]
        for m in range(n_m):
            theta[rows[m]] = cands[m]
        loss = np.asarray(pop_problem.exact_loss(theta))
        for m in range(n_m):
            lm = loss[rows[m]]
            lm = np.where(np.isfinite(lm), lm, _BAD)
            es[m].tell(list(cands[m]), list(lm))
            i = int(np.argmin(lm))
            if lm[i] < best_loss[m]:
                best_loss[m], best_theta[m] = lm[i], cands[m][i]
        done, evals = gen + 1, evals + theta.shape[0]
        t_gen = time.perf_counter() - t_start
        if callback is not None:
            callback(gen + 1, best_loss)
    return best_theta, best_loss, done, evals


def _member_rows(lay, n_m: int) -> list:
    """Candidate rows of each result member (per-trajectory members, then the shared one) in
    a population layout ``lay``."""
    rows = [lay.per_trajectory_members(j) for j in range(lay.n_traj if lay.n_per else 0)]
    if lay.n_shared:
        rows.append(lay.shared_members())
    if len(rows) != n_m:
        raise ValueError(f"{n_m} members to search, but the population layout has {len(rows)}")
    return rows


def random_starts(
    pop_problem: Problem,
    center: np.ndarray,
    popsize: int,
    n_samples: int,
    seed: int,
    deadline: float | None = None,
    callback=None,
):
    """Random exploration before CMA-ES: ``n_samples`` log-uniform points per member in its
    box, evaluated exactly in batches of ``popsize`` (one vmapped call per batch, the cost of
    one CMA-ES generation); the first batch holds ``center`` itself. A multi-start design: on
    the SMC the box holds optima 30-100x below what CMA-ES reaches from the thesis' gains
    (y_d3, y_d4), which 100 random points find and a local search from the thesis' gains
    does not.

    Returns ``(best_theta (M, P), best_loss (M,), batches_done)``: the best of the points and
    ``center`` per member (``center`` where every loss was non-finite).
    """
    lay = pop_problem.layout
    lo, hi = pop_problem.space.log_lo, pop_problem.space.log_hi
    n_m, n_p = center.shape
    rows = _member_rows(lay, n_m)
    rng = np.random.default_rng(seed)
    best_theta, best_loss = center.copy(), np.full(n_m, np.inf)
    batches = max(1, -(-n_samples // popsize))
    t_batch, done = 0.0, 0
    for b in range(batches):
        if deadline is not None and stop_together(time.perf_counter() + t_batch >= deadline):
            break
        t_start = time.perf_counter()
        theta = rng.uniform(lo, hi, (lay.n_members, n_p))
        if b == 0:
            theta[lay.member_start == 0] = center
        loss = np.asarray(pop_problem.exact_loss(theta))
        for m in range(n_m):
            lm = np.where(np.isfinite(loss[rows[m]]), loss[rows[m]], np.inf)
            i = int(np.argmin(lm))
            if lm[i] < best_loss[m]:
                best_loss[m], best_theta[m] = lm[i], theta[rows[m]][i]
        done = b + 1
        t_batch = time.perf_counter() - t_start
        if callback is not None:
            callback(done, best_loss)
    return best_theta, best_loss, done
