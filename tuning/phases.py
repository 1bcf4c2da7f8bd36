"""The tuner's phases: random exploration, CMA-ES and gradient descent, each an ``init``/``step``
pair over a state of arrays (evosax's ask/tell strategies, optax's transformations).

Every phase works on *members* (:mod:`tuning.objective`) and keeps its best-so-far log-gains
and exact losses inside its state. Its interface:

* ``init(prev) -> state``: start from the previous phase's best ``(theta, loss)`` (or None:
  the thesis' gains). No simulation runs here.
* ``template() -> state``: a zero state of the same structure, shapes and dtypes (what a
  checkpoint is checked against, built without any simulation).
* ``count``: steps the phase takes; ``done(state)``: steps taken.
* ``step(state) -> (state, record)``: one batch, generation or optimiser step; ``record`` is a
  JSON-able dict (``loss``, ``best``, ``nan_events``, ``smoothing``, ``restarts``).
* ``finish(state) -> state``: what follows the last step (the gradient's final exact
  evaluation); idempotent.
* ``best(state) -> (theta (M, P), loss (M,))``: the best exact points per member.

A state is a function of the seed and the counts only (no clock): the explore phase draws
batch ``b`` from ``numpy.random.default_rng([seed, b])``, CMA-ES logs each generation's asked
points and told losses, and the gradient phase's carry is the whole optimiser. A phase resumed
from a saved state therefore continues bit for bit as if it had never stopped; the CMA-ES
strategies (pycma objects) are rebuilt by replaying ask/tell from the log (:class:`CMAES`).
The driver (:mod:`tuning.driver`) owns counts, the clock, progress and checkpoints.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .cmaes import BAD, member_rows
from .objective import Problem, Spec, _jit, value_and_grad_fn
from .optim import build as build_method
from .optim import method_of
from .rollback import RollbackState, member_finite, reset_members, rollback_nonfinite


def _improve(best_theta, best_loss, theta, loss):
    """Best-so-far update (numpy or jnp): keep ``theta``'s rows whose finite ``loss`` is lower."""
    better = jnp.isfinite(loss) & (loss < best_loss)
    return jnp.where(better[:, None], theta, best_theta), jnp.where(better, loss, best_loss)


def _count(n) -> np.ndarray:
    return np.asarray(n, dtype=np.int64)


def thesis_center(problem: Problem) -> np.ndarray:
    """One row per member of a one-start-per-mode search: the thesis' gains of each
    trajectory (per-trajectory members), then their geometric mean (the shared member)."""
    lay, thesis = problem.layout, problem.thesis_theta()
    rows = [thesis] if lay.n_per else []
    if lay.n_shared:
        rows.append(thesis.mean(axis=0, keepdims=True))
    return np.vstack(rows)


# -- random exploration --------------------------------------------------------------------


class ExploreState(NamedTuple):
    """Attributes: ``done`` (batches evaluated, ``()``), ``best_theta`` ``(M, P)``,
    ``best_loss`` ``(M,)`` (inf: none yet)."""

    done: np.ndarray
    best_theta: np.ndarray
    best_loss: np.ndarray


class Explore:
    """Random log-uniform points in the box, ``popsize`` per member and batch, each batch one
    vmapped exact evaluation (the cost of one CMA-ES generation); batch 0 holds the start
    itself. A multi-start design: on the SMC the box holds optima 30-100x below what CMA-ES
    reaches from the thesis' gains (y_d3, y_d4), which 100 random points find.

    Args:
        pop: Problem with ``popsize`` starts per mode (one row per candidate).
        n_samples: Points per member (``ceil(n_samples / popsize)`` batches).
        seed: Batch ``b`` uses ``numpy.random.default_rng([seed, b])``.
    """

    name = "explore"

    def __init__(self, pop: Problem, n_samples: int, seed: int, n_members: int):
        self.pop, self.seed, self.n_members = pop, int(seed), n_members
        self.popsize = max(pop.layout.n_per, pop.layout.n_shared)
        self.count = max(1, -(-n_samples // self.popsize))
        self.rows = member_rows(pop.layout, n_members)

    def template(self) -> ExploreState:
        p = self.pop.space.size
        return ExploreState(_count(0), np.zeros((self.n_members, p)), np.zeros(self.n_members))

    def init(self, prev) -> ExploreState:
        theta, loss = prev if prev is not None else (thesis_center(self.pop), None)
        loss = np.full(self.n_members, np.inf) if loss is None else loss
        return ExploreState(_count(0), np.array(theta, float), np.array(loss, float))

    def done(self, s: ExploreState) -> int:
        return int(s.done)

    def step(self, s: ExploreState):
        lay, sp = self.pop.layout, self.pop.space
        b = int(s.done)
        rng = np.random.default_rng([self.seed, b])
        theta = rng.uniform(sp.log_lo, sp.log_hi, (lay.n_members, sp.size))
        if b == 0:
            theta[lay.member_start == 0] = s.best_theta
        loss = np.asarray(self.pop.exact_loss(theta))
        best_theta, best_loss = s.best_theta, s.best_loss
        for m, rows in enumerate(self.rows):
            lm = np.where(np.isfinite(loss[rows]), loss[rows], np.inf)
            i = int(np.argmin(lm))
            if lm[i] < best_loss[m]:
                best_theta, best_loss = best_theta.copy(), best_loss.copy()
                best_loss[m], best_theta[m] = lm[i], theta[rows][i]
        new = ExploreState(_count(b + 1), best_theta, best_loss)
        return new, _record(best_loss, best_loss, int(np.sum(~np.isfinite(loss))))

    def finish(self, s):
        return s

    def best(self, s: ExploreState):
        return s.best_theta, s.best_loss


# -- CMA-ES ----------------------------------------------------------------------------------


class CMAState(NamedTuple):
    """Attributes: ``done`` (generations, ``()``), ``center`` (start means ``(M, P)``),
    ``asked`` (every generation's candidates, ``(G, N, P)``, N population rows), ``told``
    (the losses told back, ``(G, N)``), ``best_theta`` ``(M, P)``, ``best_loss`` ``(M,)``."""

    done: np.ndarray
    center: np.ndarray
    asked: np.ndarray
    told: np.ndarray
    best_theta: np.ndarray
    best_loss: np.ndarray


class CMAES:
    """One CMA-ES per member (pycma, Hansen's reference implementation), in the member's
    log-gain box, from the previous phase's best (or the thesis' gains) with step size
    ``sigma0`` (log-gain units). Each generation asks every member's population, evaluates all
    candidates exactly in one vmapped call and tells the losses back (a non-finite one as
    :data:`tuning.cmaes.BAD`).

    The pycma objects are a cache, not state: they are rebuilt from :class:`CMAState` by
    replaying ``ask``/``tell`` over the logged generations, in the order of the run (pycma
    seeds numpy's global generator, so the order matters), which gives the same strategies bit
    for bit. Member ``m`` uses pycma seed ``seed + m + 1``.

    ``diagonal``: separable CMA-ES (pycma's ``CMA_diagonal``: a diagonal covariance, learnt
    about ``n/3`` times faster than a full one, at ``O(n)`` cost per sample instead of
    ``O(n²)``); what :func:`tuning.autotune.build_phases` picks above
    ``TuneConfig.cma_full_max`` parameters.
    """

    name = "cmaes"

    def __init__(
        self, pop: Problem, generations: int, sigma0: float, seed: int, n_members: int,
        diagonal: bool = False,
    ):  # fmt: skip
        self.pop, self.count, self.sigma0 = pop, int(generations), float(sigma0)
        self.diagonal = bool(diagonal)
        self.seed, self.n_members = int(seed), n_members
        self.popsize = max(pop.layout.n_per, pop.layout.n_shared)
        self.rows = member_rows(pop.layout, n_members)
        self._es, self._at = None, -1  # the cached strategies and the generation they are at

    def template(self) -> CMAState:
        m, p = self.n_members, self.pop.space.size
        n, g, z = self.pop.layout.n_members, self.count, np.zeros
        return CMAState(_count(0), z((m, p)), z((g, n, p)), z((g, n)), z((m, p)), z(m))

    def init(self, prev) -> CMAState:
        theta, loss = prev if prev is not None else (thesis_center(self.pop), None)
        loss = np.full(self.n_members, np.inf) if loss is None else loss
        s = self.template()
        theta = np.array(theta, float)
        return s._replace(center=theta, best_theta=theta.copy(), best_loss=np.array(loss, float))

    def done(self, s: CMAState) -> int:
        return int(s.done)

    def _strategies(self, s: CMAState):
        """The pycma strategies after ``s.done`` generations (replayed from the log if the
        cache is elsewhere)."""
        if self._es is not None and self._at == int(s.done):
            return self._es
        import cma

        lo, hi = self.pop.space.log_lo, self.pop.space.log_hi
        opts = {"bounds": [list(lo), list(hi)], "popsize": self.popsize, "verbose": -9}
        if self.diagonal:
            opts["CMA_diagonal"] = True
        es = [
            cma.CMAEvolutionStrategy(
                np.clip(s.center[m], lo, hi), self.sigma0, {**opts, "seed": self.seed + m + 1}
            )
            for m in range(self.n_members)
        ]
        for g in range(int(s.done)):
            asked = [np.asarray(e.ask()) for e in es]
            for m, e in enumerate(es):
                if not np.array_equal(asked[m], s.asked[g][self.rows[m]]):
                    raise ValueError(
                        f"CMA-ES replay diverged at generation {g + 1}: the log is not this run's"
                    )
                e.tell(list(s.asked[g][self.rows[m]]), list(s.told[g][self.rows[m]]))
        self._es, self._at = es, int(s.done)
        return es

    def step(self, s: CMAState):
        es = self._strategies(s)
        g = int(s.done)
        theta = np.zeros(s.asked.shape[1:])
        cands = [np.asarray(e.ask()) for e in es]
        for m, rows in enumerate(self.rows):
            theta[rows] = cands[m]
        loss = np.asarray(self.pop.exact_loss(theta))
        told = np.where(np.isfinite(loss), loss, BAD)
        best_theta, best_loss = s.best_theta.copy(), s.best_loss.copy()
        for m, rows in enumerate(self.rows):
            es[m].tell(list(cands[m]), list(told[rows]))
            i = int(np.argmin(told[rows]))
            if told[rows][i] < best_loss[m]:
                best_loss[m], best_theta[m] = told[rows][i], cands[m][i]
        self._at = g + 1
        asked, told_log = s.asked.copy(), s.told.copy()
        asked[g], told_log[g] = theta, told
        new = s._replace(
            done=_count(g + 1), asked=asked, told=told_log, best_theta=best_theta,
            best_loss=best_loss,
        )  # fmt: skip
        return new, _record(best_loss, best_loss, int(np.sum(~np.isfinite(loss))))

    def finish(self, s):
        return s

    def best(self, s: CMAState):
        return s.best_theta, s.best_loss


# -- gradient descent ------------------------------------------------------------------------


class TuneCarry(NamedTuple):
    """Everything the jitted gradient step changes, as one pytree (brax's ``TrainingState``).

    Attributes:
        theta: Current log-gains of every member, ``(M, P)``.
        opt_state: State of the NaN-safe optimiser (:class:`tuning.rollback.RollbackState`).
        best_theta: Best log-gains found per member (exact loss), ``(M, P)``.
        best_loss: Their exact loss, ``(M,)`` (inf: none yet).
        nan_count: Rejected (non-finite) steps per member, ``(M,)``.
    """

    theta: jax.Array
    opt_state: RollbackState
    best_theta: jax.Array
    best_loss: jax.Array
    nan_count: jax.Array


class GradState(NamedTuple):
    """Attributes: ``done`` (steps, ``()``) and the :class:`TuneCarry`."""

    done: np.ndarray
    carry: TuneCarry


def make_optimizer(learning_rate: float) -> optax.GradientTransformationExtraArgs:
    """Adam on log-gains at ``learning_rate`` (:func:`inner_optimizer`), wrapped in the
    per-member NaN rollback (:func:`tuning.rollback.rollback_nonfinite`, half step per
    rollback)."""
    return rollback_nonfinite(inner_optimizer(learning_rate), shrink=0.5)


def inner_optimizer(learning_rate) -> optax.GradientTransformation:
    """The optimiser the rollback wraps (:func:`tuning.optim.build`): ``learning_rate`` a float,
    ``optax.adam(learning_rate)``; a :class:`tuning.optim.Method` (the config's
    :func:`tuning.optim.method_of`), Adam with its schedule and step cap."""
    return build_method(learning_rate)


def init_carry(tx, theta0, loss0=None) -> TuneCarry:
    """The carry at log-gains ``theta0`` ``(M, P)`` with best-so-far ``(theta0, loss0)``
    (``loss0`` None: inf)."""
    theta0 = jnp.asarray(theta0)
    m = theta0.shape[0]
    loss0 = jnp.full(m, jnp.inf, theta0.dtype) if loss0 is None else loss0
    loss0 = jnp.asarray(loss0, theta0.dtype)  # not weakly typed: the jitted step's own types
    return TuneCarry(theta0, tx.init(theta0), theta0, loss0, jnp.zeros(m, jnp.asarray(0).dtype))


@lru_cache(maxsize=64)
def update_fn(spec: Spec, learning_rate: float):
    """Jitted ``update(carry, smoothing, data, box) -> (carry, info)``: one Adam step of every
    member (rolled back where non-finite), projected onto ``box = (log_lo, log_hi)``; at
    ``smoothing == 0`` the evaluated loss is exact and updates the best-so-far. ``info``: the
    member losses ``loss`` and whether they were finite, ``ok`` ``(M,)``."""
    tx = make_optimizer(learning_rate)
    vg = value_and_grad_fn(spec)

    def update(carry: TuneCarry, smoothing, data, box):
        loss, grad, _ = vg(carry.theta, smoothing, data)
        ok = member_finite(grad, loss)
        updates, opt_state = tx.update(grad, carry.opt_state, carry.theta, value=loss)
        theta = jnp.clip(optax.apply_updates(carry.theta, updates), box[0], box[1])
        exact = jnp.where((smoothing == 0) & ok, loss, jnp.inf)
        best_theta, best_loss = _improve(carry.best_theta, carry.best_loss, carry.theta, exact)
        nan = carry.nan_count + (~ok).astype(carry.nan_count.dtype)
        return TuneCarry(theta, opt_state, best_theta, best_loss, nan), {"loss": loss, "ok": ok}

    return _jit(spec, update, "update")


def _improve_exact(problem: Problem, carry: TuneCarry) -> TuneCarry:
    """The exact loss at the current gains, into the best (through the problem's forward metrics
    program, :meth:`tuning.objective.Problem.exact_loss`; the best-so-far update on the host)."""
    theta = np.asarray(carry.theta)
    loss = problem.exact_loss(theta)
    best_theta, best_loss = np.asarray(carry.best_theta), np.asarray(carry.best_loss)
    better = np.isfinite(loss) & (loss < best_loss)
    return carry._replace(
        best_theta=np.where(better[:, None], theta, best_theta),
        best_loss=np.where(better, loss, best_loss).astype(best_loss.dtype),
    )


def initial_theta(problem: Problem, seed: int, spread: float = 3.0) -> np.ndarray:
    """Start 0 of each member at the thesis' gains (shared: their geometric mean), the others
    at those gains times ``spread**U(-1, 1)`` per gain (``numpy.random.default_rng(seed)``,
    drawn in member order), clipped to the box."""
    rng = np.random.default_rng(seed)
    lo, hi = problem.space.log_lo, problem.space.log_hi
    thesis = problem.thesis_theta()
    lay = problem.layout
    width = np.log(spread)
    rows = []
    for m in range(lay.n_members):
        j = lay.member_traj[m]
        center = thesis[j] if j >= 0 else thesis.mean(axis=0)
        start = lay.member_start[m]
        rows.append(center if start == 0 else center + rng.uniform(-width, width, center.shape))
    return np.clip(np.array(rows), lo, hi)


class Gradient:
    """Adam through the RMSE from ``n_starts`` starts per member: the thesis' gains, random
    ones around them (:func:`initial_theta`), and the previous phase's best as start 1 (start
    0 if there is one start). Smoothing of sign/saturation annealed by
    :meth:`tuning.autotune.TuneConfig.smoothing_at`; exact evaluations of the current gains
    every ``eval_every`` steps while smoothed, on every step once exact, and after the last
    step; reseeding at ``reseed_at`` of the steps (:func:`reseed`)."""

    name = "gradient"

    def __init__(self, problem: Problem, config):
        self.problem, self.config, self.count = problem, config, int(config.steps)
        self.box = (problem.space.log_lo, problem.space.log_hi)
        self.method = method_of(config, problem.space)
        self.tx = make_optimizer(self.method)
        self.reseed_step = int(round(config.reseed_at * config.steps)) if config.reseed_at else -1

    def template(self) -> GradState:
        lay = self.problem.layout
        theta = np.zeros((lay.n_members, self.problem.space.size))
        return GradState(_count(0), jax.device_get(init_carry(self.tx, theta)))

    def init(self, prev) -> GradState:
        cfg, lay = self.config, self.problem.layout
        theta0 = initial_theta(self.problem, cfg.seed, cfg.start_spread)
        loss0 = np.full(lay.n_members, np.inf)
        if prev is not None:  # the previous phase's best is start 1 (start 0 if only one)
            rows = np.flatnonzero(lay.member_start == (1 if cfg.n_starts > 1 else 0))
            theta0[rows], loss0[rows] = prev[0], prev[1]
        return GradState(_count(0), jax.device_get(init_carry(self.tx, theta0, loss0)))

    def done(self, s: GradState) -> int:
        return int(s.done)

    def step(self, s: GradState):
        cfg, p = self.config, self.problem
        k = int(s.done)
        carry = jax.tree_util.tree_map(jnp.asarray, s.carry)
        eps = cfg.smoothing_at(k)
        restarts = []
        if k == self.reseed_step:
            moves = reseed(p, np.asarray(carry.best_theta), np.asarray(carry.best_loss))
            if moves:
                carry = _restart(p.spec, self.method, moves, carry)
                restarts = [[m, c] for m, c, _ in moves]
        if k == 0 or (eps > 0 and (k + 1) % cfg.eval_every == 0):
            carry = _improve_exact(p, carry)
        carry, info = update_fn(p.spec, self.method)(carry, jnp.asarray(eps), p.data, self.box)
        carry = jax.device_get(carry)
        loss, ok = np.asarray(info["loss"]), np.asarray(info["ok"])
        rec = _record(loss, carry.best_loss, int(np.sum(~ok)), eps, restarts)
        return GradState(_count(k + 1), carry), rec

    def finish(self, s: GradState) -> GradState:
        return s._replace(carry=jax.device_get(_improve_exact(self.problem, s.carry)))

    def best(self, s: GradState):
        return np.asarray(s.carry.best_theta), np.asarray(s.carry.best_loss)


def reseed(problem: Problem, best_theta: np.ndarray, best_loss: np.ndarray) -> list:
    """Try every member's best gains on every trajectory (exact) and restart the worst start of
    each member group from the best candidate when that beats the group's worst member.

    Returns the list of ``(member, candidate, loss)`` restarts to make.
    """
    finite = np.isfinite(best_loss)
    if not np.any(finite):
        return []
    cands, cand_ids = best_theta[finite], np.flatnonzero(finite)
    norm = problem.cross_rmse(cands) / problem.thesis_rmse[None, :]  # (C, T)
    norm = np.where(np.isfinite(norm), norm, np.inf)
    lay = problem.layout
    groups = []
    if lay.n_per:
        groups = [(lay.per_trajectory_members(j), norm[:, j]) for j in range(lay.n_traj)]
    if lay.n_shared:
        groups.append((lay.shared_members(), norm.mean(axis=1)))
    moves = []
    for members, cand_loss in groups:
        worst = int(members[np.argmax(best_loss[members])])
        c = int(np.argmin(cand_loss))
        if cand_loss[c] < best_loss[worst] and cand_ids[c] != worst:
            moves.append((worst, int(cand_ids[c]), float(cand_loss[c])))
    return moves


def _restart(spec: Spec, learning_rate: float, moves, carry: TuneCarry) -> TuneCarry:
    """Restart members from candidates: new gains, fresh optimiser rows, full step size (one
    jitted program per spec: the moves arrive as fixed-shape arrays)."""
    n = carry.theta.shape[0]
    src, mask, loss = np.arange(n), np.zeros(n, bool), np.zeros(n)
    for m, c, cand_loss in moves:
        src[m], mask[m], loss[m] = c, True, cand_loss
    return restart_fn(spec, learning_rate)(carry, src, mask, loss)


@lru_cache(maxsize=64)
def restart_fn(spec: Spec, learning_rate: float):
    """Jitted ``(carry, src (M,), mask (M,), loss (M,)) -> carry``: member ``m`` with
    ``mask[m]`` restarts at the best gains of member ``src[m]``, whose loss is ``loss[m]``."""
    inner = inner_optimizer(learning_rate)

    def restart(carry: TuneCarry, src, mask, loss):
        rows = carry.best_theta[src]
        theta = jnp.where(mask[:, None], rows, carry.theta)
        opt_state = reset_members(inner, carry.opt_state, mask, theta)
        return carry._replace(
            theta=theta,
            opt_state=opt_state,
            best_theta=jnp.where(mask[:, None], rows, carry.best_theta),
            best_loss=jnp.where(mask, loss, carry.best_loss),
        )

    return _jit(spec, restart, "restart")


def _record(loss, best, nan_events: int, smoothing: float = 0.0, restarts=()) -> dict:
    return {
        "smoothing": float(smoothing),
        "loss": np.asarray(loss, float).tolist(),
        "nan_events": int(nan_events),
        "best": np.asarray(best, float).tolist(),
        "restarts": list(restarts),
    }
