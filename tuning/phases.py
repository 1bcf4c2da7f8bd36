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
* ``advance(state, limit) -> (state, records)`` (optional; the gradient phase): several steps
  in one dispatch, at most ``limit``, one record per step; the driver calls it where a phase
  has it.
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

from pneujax import programs

from .cmaes import BAD, member_rows
from .objective import Problem, Spec, _jit, _member_loss, _sim_metrics, value_and_grad_fn
from .optim import build_injected, method_of, static_part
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

    ``capacity``: generations the log holds (default ``generations``); an open-ended run (a
    budget, :mod:`tuning.driver`) steps past ``generations`` up to it.
    """

    name = "cmaes"

    def __init__(
        self, pop: Problem, generations: int, sigma0: float, seed: int, n_members: int,
        diagonal: bool = False, capacity: int | None = None,
    ):  # fmt: skip
        self.pop, self.count, self.sigma0 = pop, int(generations), float(sigma0)
        self.capacity = max(self.count, int(capacity or 0))
        self.diagonal = bool(diagonal)
        self.seed, self.n_members = int(seed), n_members
        self.popsize = max(pop.layout.n_per, pop.layout.n_shared)
        self.rows = member_rows(pop.layout, n_members)
        self._es, self._at = None, -1  # the cached strategies and the generation they are at

    def template(self) -> CMAState:
        m, p = self.n_members, self.pop.space.size
        n, g, z = self.pop.layout.n_members, self.capacity, np.zeros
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
        # Generation g's row of the log, written in place: rows from ``s.done`` on are unused
        # by ``s`` (its replay reads rows < done), so ``s`` still means what it meant, and a
        # generation costs O(1) in the log's capacity (a copy of the whole log per generation
        # made a budgeted run's large log its cost). A read-only log (a loaded checkpoint's)
        # is copied once.
        asked, told_log = _writable(s.asked), _writable(s.told)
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


MAX_STEPS = 8
"""Most optimiser steps per dispatch of the gradient phase (the length of its scan,
:func:`steps_fn`; fewer are taken as data, so every dispatch is the same program)."""

DISPATCH_WORK = 150_000
"""Simulated plant samples (simulations × plants × samples × substeps) of a dispatch's
reverse-mode steps that :func:`steps_per_dispatch` aims at, for dispatches of about 0.5-1 s on
the project's 2-core CPU: the issue measured 33 ms idle for one 10 s ``value_and_grad`` of the
80-parameter NPID (6,667 samples), about 5 µs a sample; its 2 members' took 145-250 ms
per step on the loaded CPU (benchmarks/gradient_step_cost.py), so its 8 steps a dispatch
take 0.5 s idle and 1-2 s loaded."""


def steps_per_dispatch(problem: Problem) -> int:
    """Steps a gradient dispatch takes at most on ``problem``: :data:`DISPATCH_WORK` over the
    work of one step, in ``[1, MAX_STEPS]``. A function of the problem's shapes only (never of
    the clock), so a run's dispatches are the same on every machine; a default robust problem
    (24 simulations × 8 plants × 6,667 samples) takes one step per dispatch, the 80-parameter
    NPID above 8."""
    plants = 1 if problem.ensemble is None else int(problem.ensemble.n)
    samples = int(np.shape(problem.data[0])[1]) * int(problem.substeps)
    work = problem.layout.sim_traj.shape[0] * plants * samples
    return int(min(MAX_STEPS, max(1, DISPATCH_WORK // max(work, 1))))


def make_optimizer(method) -> optax.GradientTransformationExtraArgs:
    """The inner optimiser of ``method`` (a :class:`tuning.optim.Method` or a bare learning
    rate; :func:`inner_optimizer`), wrapped in the per-member NaN rollback
    (:func:`tuning.rollback.rollback_nonfinite`, half step per rollback)."""
    return rollback_nonfinite(inner_optimizer(method), shrink=0.5)


def inner_optimizer(method) -> optax.GradientTransformation:
    """The optimiser the rollback wraps (:func:`tuning.optim.build_injected`): ``method`` a
    :class:`tuning.optim.Method` (the config's :func:`tuning.optim.method_of`: Adam with its
    schedule, step cap and per-leaf rates) or a bare learning rate (``optax.adam``), with the
    learning rate in its state (``optax.inject_hyperparams``), so that one compiled update
    serves every learning rate: the programs built from it (:func:`steps_fn`) are keyed by the
    method's other settings (:func:`tuning.optim.static_part`) and read the rate from the
    carry, never from this argument."""
    return build_injected(method)


def init_carry(tx, theta0, loss0=None) -> TuneCarry:
    """The carry at log-gains ``theta0`` ``(M, P)`` with best-so-far ``(theta0, loss0)``
    (``loss0`` None: inf)."""
    # numpy (JAX's dtypes) where it can be: an eager jnp op compiles a program of its own
    theta0 = np.array(theta0, jax.dtypes.canonicalize_dtype(np.result_type(theta0)))
    m = theta0.shape[0]
    loss0 = np.full(m, np.inf, theta0.dtype) if loss0 is None else loss0
    loss0 = np.array(loss0, theta0.dtype)  # not weakly typed: the jitted step's own types
    for x in (theta0, loss0):  # copies, read-only as JAX's arrays were
        x.setflags(write=False)
    count = np.zeros(m, jax.dtypes.canonicalize_dtype(np.int64))
    return TuneCarry(theta0, programs.host_eval(tx.init, theta0), theta0, loss0, count)


def _update_step(spec: Spec, tx):
    """The traceable ``(carry, smoothing, data, box) -> (carry, (loss, ok))`` of one Adam step
    of every member (:func:`update_fn`)."""
    vg = value_and_grad_fn(spec)

    def update(carry: TuneCarry, smoothing, data, box):
        loss, grad, _ = vg(carry.theta, smoothing, data)
        ok = member_finite(grad, loss)
        updates, opt_state = tx.update(grad, carry.opt_state, carry.theta, value=loss)
        theta = jnp.clip(optax.apply_updates(carry.theta, updates), box[0], box[1])
        exact = jnp.where((smoothing == 0) & ok, loss, jnp.inf)
        best_theta, best_loss = _improve(carry.best_theta, carry.best_loss, carry.theta, exact)
        nan = carry.nan_count + (~ok).astype(carry.nan_count.dtype)
        return TuneCarry(theta, opt_state, best_theta, best_loss, nan), (loss, ok)

    return update


def update_fn(spec: Spec, method=1.0):
    """Jitted ``update(carry, smoothing, data, box) -> (carry, info)``: one Adam step of every
    member (rolled back where non-finite), projected onto ``box = (log_lo, log_hi)``; at
    ``smoothing == 0`` the evaluated loss is exact and updates the best-so-far. ``info``: the
    member losses ``loss`` and whether they were finite, ``ok`` ``(M,)``. The learning rate is
    the carry's (:func:`inner_optimizer`): ``method`` (a :class:`tuning.optim.Method` or a
    bare learning rate) keys the program by its other settings only. The tuner itself runs
    :func:`steps_fn`; this one step is for experiments."""
    return _update_fn(spec, static_part(method))


@lru_cache(maxsize=64)
def _update_fn(spec: Spec, fixed):
    step = _update_step(spec, make_optimizer(fixed))

    def update(carry, smoothing, data, box):
        carry, (loss, ok) = step(carry, smoothing, data, box)
        return carry, {"loss": loss, "ok": ok}

    return _jit(spec, update, "update")


def steps_fn(spec: Spec, method=1.0, max_steps: int = MAX_STEPS):
    """Jitted ``run(carry, n, smoothing (K,), exact (K,), restart, data, box) -> (carry,
    info)``: the first ``n`` (``()`` int, ``0 <= n <= K = max_steps``) of ``K`` optimiser steps
    of :func:`update_fn`'s update, as one ``lax.scan`` over the carry (``smoothing[i]``: step
    ``i``'s smoothing; the steps past ``n`` are skipped by an unbatched ``lax.cond``, so every
    ``n`` shares this program). Where ``exact[i]``, the exact loss of the current gains (a
    forward run of every member at smoothing 0, under a ``lax.cond``) goes into the best before
    step ``i``. ``restart = (src (M,), mask (M,), loss (M,))`` is applied before the first step
    (:func:`_restarted`; ``mask`` all False: none). ``info``: per step ``loss`` and ``ok``
    ``(K, M)`` and the best-so-far ``best`` ``(K, M)`` after it (NaN, False and the carry's
    best past ``n``). ``method`` (a :class:`tuning.optim.Method` or a bare learning rate) keys
    the program by its settings other than the learning rate (:func:`tuning.optim.static_part`):
    the rate is the carry's."""
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps!r}")
    return _steps_fn(spec, static_part(method), int(max_steps))


@lru_cache(maxsize=64)
def _steps_fn(spec: Spec, fixed, max_steps: int):
    tx = make_optimizer(fixed)
    inner = inner_optimizer(fixed)
    step = _update_step(spec, tx)
    m = spec.layout.n_members

    def run(carry: TuneCarry, n, smoothing, exact, restart, data, box):
        carry = _restarted(inner, carry, *restart)

        def improve(c):  # the exact loss at the current gains, into the best
            loss = _member_loss(spec, data, *_sim_metrics(spec, c.theta, 0.0 * smoothing[0], data))
            best_theta, best_loss = _improve(c.best_theta, c.best_loss, c.theta, loss)
            return c._replace(best_theta=best_theta, best_loss=best_loss)

        def body(c, x):
            i, eps, ex = x

            def take(c):
                c = jax.lax.cond(ex, improve, lambda c: c, c)
                c, (loss, ok) = step(c, eps, data, box)
                return c, (loss, ok, c.best_loss)

            def skip(c):
                return c, (jnp.full(m, jnp.nan, c.best_loss.dtype), jnp.zeros(m, bool), c.best_loss)

            return jax.lax.cond(i < n, take, skip, c)

        idx = jnp.arange(smoothing.shape[0], dtype=jnp.asarray(n).dtype)
        carry, (loss, ok, best) = jax.lax.scan(body, carry, (idx, smoothing, exact))
        return carry, {"loss": loss, "ok": ok, "best": best}

    return _jit(spec, run, f"steps{max_steps}")


def initial_theta(problem: Problem, seed: int, spread: float = 3.0) -> np.ndarray:
    """Start 0 of each member at the thesis' gains (shared: their geometric mean), the others
    at those gains times ``spread**U(-1, 1)`` per log-scale gain (``numpy.random.
    default_rng(seed)``, drawn in member order over every entry), clipped to the box. A
    linear leaf (a learned feedforward's terms and spline coefficients, :mod:`tuning.space`)
    keeps its start value in every start: a random feedforward is a worse start than none
    (start 0 won on the feedforward rows of ``experiments/dimension_scaling.py``), and with
    the base gains fixed the starts then differ only in their step scales
    (``TuneConfig.start_step_scales``)."""
    rng = np.random.default_rng(seed)
    lo, hi = problem.space.log_lo, problem.space.log_hi
    thesis = problem.thesis_theta()
    lay = problem.layout
    log = np.repeat([s == "log" for s in problem.space.scales], problem.space.sizes)
    width = np.log(spread)
    rows = []
    for m in range(lay.n_members):
        j = lay.member_traj[m]
        center = thesis[j] if j >= 0 else thesis.mean(axis=0)
        start = lay.member_start[m]
        rows.append(
            center if start == 0 else center + rng.uniform(-width, width, center.shape) * log
        )
    return np.clip(np.array(rows), lo, hi)


def _writable(x: np.ndarray) -> np.ndarray:
    """``x`` itself where numpy may write to it, else a copy."""
    return x if x.flags.writeable else x.copy()


class Gradient:
    """Adam through the RMSE from ``n_starts`` starts per member: the thesis' gains, random
    ones around them (:func:`initial_theta`), and the previous phase's best as start 1 (start
    0 if there is one start). Smoothing of sign/saturation annealed by
    :meth:`tuning.autotune.TuneConfig.smoothing_at`; exact evaluations of the current gains
    before step 0 and before every step ``k`` with ``(k + 1) % eval_every == 0`` while smoothed
    (a forward run of the members inside the step program), on every step once exact (the
    step's own loss is exact there), and after the last step (on the host, through the
    forward metrics program); reseeding before step ``reseed_at · steps`` (:func:`reseed`).

    Whole steps on the device: :meth:`advance` runs up to :func:`steps_per_dispatch` steps in
    one dispatch of one program (:func:`steps_fn`), as many as there are until the reseed (the
    one host event) or the caller's limit. The number of steps of a dispatch is data, the same
    program runs every dispatch, and the reseed falls on the same step however a run is split
    into dispatches, so a run gives the same bits whatever its split (and a run resumed from a
    checkpoint those of an uninterrupted one)."""

    name = "gradient"

    def __init__(self, problem: Problem, config):
        self.problem, self.config, self.count = problem, config, int(config.steps)
        self.box = (problem.space.log_lo, problem.space.log_hi)
        self.method = method_of(config, problem.space, problem.layout.member_start)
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

    @property
    def warm_key(self):
        """What the programs of this phase are keyed by (:func:`tuning.autotune._warm_up`: one
        warm-up in flight per key)."""
        return ("gradient", self.problem.spec, np.shape(self.problem.data[0]))

    def _exact_before(self, k: int) -> bool:
        """Whether the current gains are evaluated exactly (on the host) before step ``k``."""
        cfg = self.config
        return k == 0 or (cfg.smoothing_at(k) > 0 and (k + 1) % cfg.eval_every == 0)

    def span(self, k: int, limit: int | None = None) -> int:
        """Steps of a dispatch from step ``k``: up to the reseed (a host event: the next
        dispatch starts there), at most :func:`steps_per_dispatch` and ``limit``. A function
        of the counts, the schedule and the shapes only (no clock)."""
        most = steps_per_dispatch(self.problem)
        n = most if limit is None else max(1, min(most, int(limit)))
        return n if not (k < self.reseed_step < k + n) else self.reseed_step - k

    def advance(self, s: GradState, limit: int | None = None):
        """``(state, records)``: :meth:`span` steps from ``s`` in one dispatch of
        :func:`steps_fn`, one record per step."""
        cfg, p = self.config, self.problem
        k, carry, n_m = int(s.done), s.carry, p.layout.n_members
        restart, restarts = (np.arange(n_m), np.zeros(n_m, bool), np.zeros(n_m)), []
        if k == self.reseed_step:
            moves = reseed(p, np.asarray(carry.best_theta), np.asarray(carry.best_loss))
            restart, restarts = _restart_args(n_m, moves), [[m, c] for m, c, _ in moves]
        n = self.span(k, limit)
        eps = np.array([cfg.smoothing_at(k + i) if i < n else 0.0 for i in range(MAX_STEPS)])
        exact = np.array([i < n and self._exact_before(k + i) for i in range(MAX_STEPS)])
        run = steps_fn(p.spec, self.method)
        carry, info = run(carry, _count(n), eps, exact, restart, p.data, self.box)
        carry, info = jax.device_get((carry, info))
        bad = np.sum(~info["ok"], axis=1)
        recs = [
            _record(info["loss"][i], info["best"][i], int(bad[i]), eps[i], restarts * (i == 0))
            for i in range(n)
        ]
        return GradState(_count(k + n), carry), recs

    def step(self, s: GradState):
        """One step (:meth:`advance` with limit 1): ``(state, record)``."""
        s, (rec,) = self.advance(s, 1)
        return s, rec

    def finish(self, s: GradState) -> GradState:
        return s._replace(carry=jax.device_get(_improve_exact(self.problem, s.carry)))

    def best(self, s: GradState):
        return np.asarray(s.carry.best_theta), np.asarray(s.carry.best_loss)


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


def _restart_args(n_members: int, moves):
    """``(src, mask, loss)`` ``(M,)`` arrays of :func:`steps_fn`'s restart from ``moves``."""
    src, mask, loss = np.arange(n_members), np.zeros(n_members, bool), np.zeros(n_members)
    for m, c, cand_loss in moves:
        src[m], mask[m], loss[m] = c, True, cand_loss
    return src, mask, loss


def _restarted(inner, carry: TuneCarry, src, mask, loss) -> TuneCarry:
    """Traceable restart: member ``m`` with ``mask[m]`` restarts at the best gains of member
    ``src[m]``, whose loss is ``loss[m]``: new gains, fresh rows of ``inner``'s state (the
    optimiser the rollback wraps; its shared leaves, the learning rate among them, are kept),
    full step size. ``mask`` all False leaves the carry as it is."""
    rows = carry.best_theta[src]
    theta = jnp.where(mask[:, None], rows, carry.theta)
    opt_state = reset_members(inner, carry.opt_state, mask, theta)
    return carry._replace(
        theta=theta,
        opt_state=opt_state,
        best_theta=jnp.where(mask[:, None], rows, carry.best_theta),
        best_loss=jnp.where(mask, loss, carry.best_loss),
    )


def _record(loss, best, nan_events: int, smoothing: float = 0.0, restarts=()) -> dict:
    return {
        "smoothing": float(smoothing),
        "loss": np.asarray(loss, float).tolist(),
        "nan_events": int(nan_events),
        "best": np.asarray(best, float).tolist(),
        "restarts": list(restarts),
    }
