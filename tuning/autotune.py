"""Gradient auto-tuning (optax) of one controller over several trajectories, both modes at once.

:func:`autotune` minimises the normalised RMSE (5.7) of the exact closed-loop simulation by Adam
on log-gains, projected onto a box (:mod:`tuning.space`). Per-trajectory gain sets (like
Tables 5.1–5.3) and shared gain sets (one for all trajectories) are optimised together in one
vmapped computation (:mod:`tuning.objective`), from the thesis' gains plus ``n_starts − 1``
log-uniform random starts in the box; the best start is kept.

Non-smooth parts (sign terms, saturation, end stops) make the loss piecewise smooth. The default
strategy anneals smooth surrogates of sign and saturation (``smoothing``, see
:mod:`pneujax.controllers._base`) geometrically to zero, and runs the last ``exact_fraction`` of
the steps on the exact controllers. Whatever the strategy, every RMSE that is reported and every
"best" gain set is measured on the **exact** controllers (``smoothing = 0``).

Structure: the whole optimiser state is one pytree, :class:`TuneCarry` (log-gains and the state
of the NaN-safe optimiser, which holds the last good copies and the step-size scale), advanced
by a jitted ``update(carry, smoothing) -> (carry, info)`` (:func:`make_update`).

NaN safety (:func:`tuning.rollback.rollback_nonfinite`, an optax transformation): a member whose
loss or gradient is NaN/inf at its current gains goes back to its last finite gains and
optimiser state, its step size is halved, and the event is counted in the history; its
non-finite values never reach the gains or the optimiser.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pneujax.controllers import get_controller, reference_gains
from pneujax.params import PlantParams
from pneujax.references import THESIS_TRAJECTORIES, get_reference

from .collective import stop_together
from .objective import GRAD_METHODS, Problem, make_layout
from .robust import check_risk, draw_ensemble, nominal_plant, validate_ranges
from .rollback import RollbackState, member_finite, reset_members, rollback_nonfinite
from .space import DEFAULT_BAND, make_space

MODES = ("per_trajectory", "shared", "both")
METHODS = ("gradient", "cmaes", "hybrid")


@dataclasses.dataclass
class TuneConfig:
    """Settings of one tuning run (all have defaults that suit the thesis' problem).

    Attributes:
        steps: Optimiser steps (> 0).
        learning_rate: Adam step size in log-gain units (0.05 ≈ 5 % per step).
        n_starts: Starts per member: the thesis' gains plus ``n_starts − 1`` random ones.
        seed: Seed of the random starts (same seed, same result).
        band: Box half-width as a factor on the thesis' gains.
        smoothing: Initial smoothing of sign/saturation (0 disables the surrogate strategy).
        exact_fraction: Fraction of the steps, at the end, run on the exact controllers.
        eval_every: Steps between exact evaluations of the current gains (for the "best").
        reseed_at: Fraction of the steps after which the best gains found so far by *any*
            member are tried exactly on every trajectory, and a member whose own best is worse
            restarts from the best of them (0 disables). This lets a trajectory whose start is
            stuck (a limit cycle, a flat loss) borrow what worked on a similar trajectory.
        start_spread: Random starts are the thesis' gains times ``spread**U(-1, 1)`` per gain
            (log-uniform), clipped to the box: near the thesis' gains, where the closed loop is
            stable (uniform starts over a 10-D box are mostly unstable for the cascade NPID).
        grad_method: ``"reverse"`` (checkpointed) or ``"forward"`` (sensitivities).
        duration: Run length, s (None: the references' own, 20 s). Every reported RMSE is over
            the whole run.
        tune_duration: Run length of the tuning loss, s (None, or at least the run length:
            the whole run): the search sees the first ``tune_duration`` s of each run only,
            which makes each evaluation that much cheaper; the final choice between starts and
            every reported number use the whole run. 10 s covers one period of the slowest
            thesis sine (0.1 Hz) and two of the square waves.
        substeps: Integrator substeps per sample while tuning (1: position within ~0.05 mm and
            pressures within ~1.2 kPa of Radau, and half the cost of 2).
        report_substeps: Substeps of the final exact evaluation that every reported RMSE and
            the choice between starts use (2, the library default).
        chatter_weight: Weight ``λ`` of the effort/chatter penalty: each simulation's loss is
            ``RMSE/RMSE_thesis + λ · Δu_RMS/Δu_RMS_thesis`` (Δu_RMS: RMS of the per-sample
            change of u, V; :mod:`tuning.metrics`). 0: no penalty (the RMSE-only scan).
        method: ``"gradient"`` (Adam through the RMSE, the starts above), ``"cmaes"`` (one
            CMA-ES per member, :mod:`tuning.cmaes`, ``cma_generations`` generations) or
            ``"hybrid"`` (CMA-ES first, then the gradient tuner with CMA-ES's best as one of
            its starts; the best of both is kept).
        time_budget: Wall seconds from the call of :func:`autotune` to its return (None: no
            limit). The tuner stops starting steps/generations when the time left is what its
            final exact evaluation is estimated to need, and returns its best so far.
            ``steps`` and ``cma_generations`` stay maximums (``schedule="time"`` anneals the
            gradient phase over the budget instead of the steps).
            In a ``jax.distributed`` run process 0's clock decides for all processes
            (:func:`tuning.collective.stop_together`).
        cma_generations: CMA-ES generations (``"cmaes"``, and the first phase of ``"hybrid"``).
        schedule: What the gradient phase's smoothing and reseeding follow: ``"steps"`` (the
            share of ``steps`` done; deterministic, the default) or ``"time"`` (with a
            ``time_budget``, the share of the phase's time if that is further along, so that
            a budgeted run with a high ``steps`` cap still anneals; the result then depends on
            the machine's speed).
        explore_samples: Random log-uniform points per member evaluated before CMA-ES
            (``"cmaes"``, ``"hybrid"``; :func:`tuning.cmaes.random_starts`), in batches of the
            population size; CMA-ES starts from the best of them and the thesis' gains (0: from
            the thesis' gains).
        cma_sigma: CMA-ES initial step size, log-gain units (0.5: a factor e^0.5 ≈ 1.6).
        hybrid_fraction: Share of ``time_budget`` given to the CMA-ES phase of ``"hybrid"``.
        ensemble: Robust tuning (:mod:`tuning.robust`): number of plants drawn around the
            nominal one (0: tune the nominal plant only).
        risk: Risk measure over the ensemble: ``"mean"``, ``"cvar"`` or ``"worst"``.
        cvar_alpha: α of CVaR_α (mean of the worst ``1 − α`` share of the plants).
        risk_temperature: Temperature of the smoothed maximum (``"worst"``), relative.
        ensemble_seed: Seed of the Latin hypercube draws (kept for the whole run).
        uncertainty: ``{field: (lo, hi)}`` factor ranges (default
            :data:`tuning.robust.DEFAULT_RANGES`).
    """

    steps: int = 60
    learning_rate: float = 0.05
    n_starts: int = 3
    seed: int = 0
    band: float = DEFAULT_BAND
    smoothing: float = 0.3
    exact_fraction: float = 0.34
    eval_every: int = 5
    reseed_at: float = 0.35
    start_spread: float = 3.0
    grad_method: str = "reverse"
    duration: float | None = None
    tune_duration: float | None = None
    substeps: int = 1
    report_substeps: int = 2
    chatter_weight: float = 0.0
    method: str = "gradient"
    time_budget: float | None = None
    cma_generations: int = 30
    explore_samples: int = 0
    schedule: str = "steps"
    cma_sigma: float = 0.5
    hybrid_fraction: float = 0.5
    ensemble: int = 0
    risk: str = "cvar"
    cvar_alpha: float = 0.75
    risk_temperature: float = 0.1
    ensemble_seed: int = 0
    uncertainty: dict | None = None

    def validate(self) -> None:
        def bad(name, value, why):
            raise ValueError(f"{name} must be {why}, got {value!r}")

        if not isinstance(self.steps, int) or self.steps < 1:
            bad("steps", self.steps, "a positive integer")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            bad("learning_rate", self.learning_rate, "a finite number > 0")
        if not isinstance(self.n_starts, int) or self.n_starts < 1:
            bad("n_starts", self.n_starts, "a positive integer")
        if not (np.isfinite(self.smoothing) and self.smoothing >= 0):
            bad("smoothing", self.smoothing, "a finite number >= 0")
        if not (0 <= self.exact_fraction <= 1):
            bad("exact_fraction", self.exact_fraction, "in [0, 1]")
        if not (0 <= self.reseed_at < 1):
            bad("reseed_at", self.reseed_at, "in [0, 1)")
        if not (np.isfinite(self.start_spread) and self.start_spread >= 1):
            bad("start_spread", self.start_spread, "a finite factor >= 1")
        if not isinstance(self.eval_every, int) or self.eval_every < 1:
            bad("eval_every", self.eval_every, "a positive integer")
        if not (np.isfinite(self.chatter_weight) and self.chatter_weight >= 0):
            bad("chatter_weight", self.chatter_weight, "a finite number >= 0")
        if self.method not in METHODS:
            bad("method", self.method, f"one of {list(METHODS)}")
        if self.time_budget is not None and not (
            np.isfinite(self.time_budget) and self.time_budget > 0
        ):
            bad("time_budget", self.time_budget, "a positive number of seconds or None")
        if self.schedule not in ("steps", "time"):
            bad("schedule", self.schedule, "'steps' or 'time'")
        if not isinstance(self.explore_samples, int) or self.explore_samples < 0:
            bad("explore_samples", self.explore_samples, "an integer >= 0")
        if not isinstance(self.cma_generations, int) or self.cma_generations < 1:
            bad("cma_generations", self.cma_generations, "a positive integer")
        if not (np.isfinite(self.cma_sigma) and self.cma_sigma > 0):
            bad("cma_sigma", self.cma_sigma, "a finite number > 0")
        if not (0 < self.hybrid_fraction < 1):
            bad("hybrid_fraction", self.hybrid_fraction, "in (0, 1)")
        if not isinstance(self.ensemble, int) or self.ensemble < 0:
            bad("ensemble", self.ensemble, "an integer >= 0 (0: nominal plant only)")
        if self.ensemble:
            check_risk(self.risk, self.cvar_alpha, self.risk_temperature)
            if self.uncertainty is not None:
                validate_ranges(self.uncertainty)
        if self.grad_method not in GRAD_METHODS:
            bad("grad_method", self.grad_method, f"one of {list(GRAD_METHODS)}")
        for name in ("duration", "tune_duration"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                bad(name, value, "a positive number of seconds or None")
        for name in ("substeps", "report_substeps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                bad(name, value, "a positive integer")

    def smoothing_at(self, step: int) -> float:
        """Smoothing used at ``step``: geometric decay to 1 % of the start, then exactly 0."""
        n_smooth = int(round(self.steps * (1.0 - self.exact_fraction)))
        if self.smoothing == 0 or step >= n_smooth:
            return 0.0
        return float(self.smoothing * 0.01 ** (step / max(n_smooth - 1, 1)))

    def smoothing_at_fraction(self, done: float) -> float:
        """Smoothing when a share ``done`` (0–1) of a time-budgeted gradient phase has passed:
        the same geometric decay as :meth:`smoothing_at`, over time instead of steps."""
        smooth_share = 1.0 - self.exact_fraction
        if self.smoothing == 0 or done >= smooth_share:
            return 0.0
        return float(self.smoothing * 0.01 ** (done / smooth_share))


@dataclasses.dataclass
class TuneResult:
    """Outcome of :func:`autotune` for one controller.

    Attributes:
        controller: Controller name.
        trajectories: Trajectory names, in order.
        fields: Tuned gain fields.
        per_trajectory: ``{trajectory: gains}`` best per-trajectory gains (exact RMSE), or {}.
        shared: Best shared gains, or None.
        rmse_thesis: ``{trajectory: RMSE m}`` of the thesis' gains in simulation.
        rmse_per_trajectory: ``{trajectory: RMSE m}`` of the tuned per-trajectory gains.
        rmse_shared: ``{trajectory: RMSE m}`` of the tuned shared gains.
        at_box_edge: ``{"yd1": [fields...], "shared": [...]}``: tuned fields at a box bound.
        history: One dict per step: step, smoothing, loss (per member), nan_events, best,
            seconds (wall time since the call).
        nan_events: Total rejected steps.
        steps_done: Steps completed (less than requested if interrupted).
        seconds: Wall time of the optimisation, s.
        n_per: Per-trajectory starts (members ``r·n_traj + j``), 0 if not tuned.
        n_shared: Shared starts (the last members), 0 if not tuned.
        chatter_thesis: ``{trajectory: Δu_RMS V}`` of the thesis' gains (:mod:`tuning.metrics`).
        chatter_per_trajectory: ``{trajectory: Δu_RMS V}`` of the tuned per-trajectory gains.
        chatter_shared: ``{trajectory: Δu_RMS V}`` of the tuned shared gains.
    """

    controller: str
    trajectories: tuple[str, ...]
    fields: tuple[str, ...]
    per_trajectory: dict
    shared: object
    rmse_thesis: dict
    rmse_per_trajectory: dict
    rmse_shared: dict
    at_box_edge: dict
    history: list
    nan_events: int
    steps_done: int
    seconds: float
    n_per: int = 0
    n_shared: int = 0
    chatter_thesis: dict = dataclasses.field(default_factory=dict)
    chatter_per_trajectory: dict = dataclasses.field(default_factory=dict)
    chatter_shared: dict = dataclasses.field(default_factory=dict)


def best_summary(best, n_traj: int, n_per: int, n_shared: int) -> tuple[float, float]:
    """``(mean over trajectories of the best per-trajectory loss, best shared loss)`` from the
    per-member best losses of one history record (NaN where a mode is not tuned).

    The number of starts is read from the record's length, so the CMA-ES records of a hybrid
    run (one start per mode) and its gradient records (``n_starts``) both work."""
    per_start = n_traj * (n_per > 0) + (n_shared > 0)
    starts = len(best) // per_start
    return make_layout(n_traj, starts * (n_per > 0), starts * (n_shared > 0)).best_summary(best)


class TuneCarry(NamedTuple):
    """Everything the jitted step changes, as one pytree (brax's ``TrainingState`` shape).

    Attributes:
        theta: Current log-gains of every member, ``(M, P)``.
        opt_state: State of the NaN-safe optimiser (:class:`tuning.rollback.RollbackState`):
            the inner optimiser's state, its last good copy, the last good log-gains and the
            step-size scale of every member.
    """

    theta: jax.Array
    opt_state: RollbackState


@dataclasses.dataclass
class TuneState:
    """Resumable state of a run: the jitted carry plus host-side records (saved by
    :mod:`tuning.checkpoint`).

    Attributes:
        step: Steps done.
        carry: :class:`TuneCarry`.
        nan_count: Rejected steps per member, ``(M,)``.
        best_theta: Best log-gains found per member (exact RMSE), ``(M, P)``.
        best_loss: Their exact loss, ``(M,)`` (inf: none yet).
        history: One record per step.
    """

    step: int
    carry: TuneCarry
    nan_count: np.ndarray
    best_theta: np.ndarray
    best_loss: np.ndarray
    history: list

    @staticmethod
    def array_fields() -> tuple[str, ...]:
        """The fields holding arrays (the others, ``step`` and ``history``, are plain data)."""
        return ("carry", "nan_count", "best_theta", "best_loss")


def member_counts(mode: str, n_starts: int) -> tuple[int, int]:
    """``(per-trajectory starts, shared starts)`` for a mode (``ValueError`` if unknown)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; valid: {list(MODES)}")
    n_per = n_starts if mode in ("per_trajectory", "both") else 0
    n_shared = n_starts if mode in ("shared", "both") else 0
    return n_per, n_shared


def make_optimizer(config: TuneConfig) -> optax.GradientTransformationExtraArgs:
    """The optimiser of a run: Adam on log-gains at ``config.learning_rate``, wrapped in the
    per-member NaN rollback (:func:`tuning.rollback.rollback_nonfinite`, half step per
    rollback)."""
    return rollback_nonfinite(optax.adam(config.learning_rate), shrink=0.5)


def init_carry(tx: optax.GradientTransformation, theta0) -> TuneCarry:
    """The carry at log-gains ``theta0`` ``(M, P)``."""
    theta0 = jnp.asarray(theta0)
    return TuneCarry(theta0, tx.init(theta0))


def state_template(
    controller: str, trajectories, mode: str, config: TuneConfig, fields=None
) -> TuneState:
    """A zero :class:`TuneState` with the structure, shapes and dtypes of a run of this problem,
    built without any simulation (what :func:`tuning.checkpoint.load_state` checks a file
    against)."""
    ctrl = get_controller(controller)
    n_per, n_shared = member_counts(mode, config.n_starts)
    space = make_space(ctrl.name, tuple(trajectories), config.band, fields)
    n = make_layout(len(trajectories), n_per, n_shared).n_members
    theta = np.zeros((n, len(space.fields)))
    carry = jax.device_get(init_carry(make_optimizer(config), theta))
    return TuneState(0, carry, np.zeros(n, int), theta, np.zeros(n), [])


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


def reseed(problem: Problem, state: TuneState) -> list:
    """Try every member's best gains on every trajectory (exact) and restart the worst start of
    each member group from the best candidate when that beats the group's worst member.

    Returns the list of ``(member, candidate, loss)`` restarts to make.
    """
    finite = np.isfinite(state.best_loss)
    if not np.any(finite):
        return []
    cands = state.best_theta[finite]
    cand_ids = np.flatnonzero(finite)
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
        worst = int(members[np.argmax(state.best_loss[members])])
        c = int(np.argmin(cand_loss))
        if cand_loss[c] < state.best_loss[worst] and cand_ids[c] != worst:
            moves.append((worst, int(cand_ids[c]), float(cand_loss[c])))
    return moves


def make_update(problem: Problem, tx: optax.GradientTransformationExtraArgs):
    """The jitted step ``update(carry, smoothing, data=None) -> (carry, info)``.

    ``info`` holds the member losses ``loss`` ``(M,)`` and simulation RMSEs ``rmse`` ``(S,)``
    at the gains the step evaluated (``carry.theta``), and ``ok`` ``(M,)``: whether they were
    finite. ``tx`` (:func:`make_optimizer`) rolls non-finite members back; the new log-gains are
    projected onto the box. ``data``: ``problem.data``, the references and plants (None:
    closed over, which makes them constants of the compiled step; a robust ensemble sharded
    over several processes must be passed in). With a sharded ensemble the outputs are
    replicated on its mesh (:meth:`tuning.objective.Problem.jit`).
    """
    lo = jnp.asarray(problem.space.log_lo)
    hi = jnp.asarray(problem.space.log_hi)

    def update(carry: TuneCarry, smoothing, data=None):
        loss, grad, rmse = problem.value_and_grad(carry.theta, smoothing, data)
        updates, opt_state = tx.update(grad, carry.opt_state, carry.theta, value=loss)
        theta = jnp.clip(optax.apply_updates(carry.theta, updates), lo, hi)
        info = {"loss": loss, "ok": member_finite(grad, loss), "rmse": rmse}
        return TuneCarry(theta, opt_state), info

    return problem.jit(update)


def _best_update(state: TuneState, loss_exact: np.ndarray, theta: np.ndarray) -> None:
    better = np.isfinite(loss_exact) & (loss_exact < state.best_loss)
    state.best_loss = np.where(better, loss_exact, state.best_loss)
    state.best_theta = np.where(better[:, None], theta, state.best_theta)


def autotune(
    controller: str = "pid",
    trajectories=THESIS_TRAJECTORIES,
    *,
    mode: str = "both",
    config: TuneConfig | None = None,
    params: PlantParams | None = None,
    fields=None,
    bounds: dict | None = None,
    resume: TuneState | None = None,
    callback: Callable | None = None,
    on_state: Callable | None = None,
    **overrides,
) -> TuneResult:
    """Tune ``controller`` on ``trajectories`` through the exact RMSE (``config.method``:
    gradient descent, CMA-ES or both; ``method=`` and ``time_budget=`` are keyword overrides).

    Args:
        controller: ``"pid"``, ``"smc"`` or ``"npid"``.
        trajectories: Trajectory names (default: the thesis' six).
        mode: ``"per_trajectory"``, ``"shared"`` or ``"both"`` (computed together).
        config: :class:`TuneConfig`; keyword ``overrides`` (e.g. ``steps=20``) update it.
        params: Plant parameters (nominal by default).
        fields: Gain fields to tune (default: the controller's tunable ones).
        bounds: ``{field: (lo, hi)}`` box overrides.
        resume: A :class:`TuneState` to continue from (same problem).
        callback: ``callback(record)`` after every step (progress display).
        on_state: ``on_state(TuneState)`` every ``eval_every`` steps (checkpointing; gradient
            phase only).
        **overrides: :class:`TuneConfig` fields, e.g. ``method="hybrid"``, ``time_budget=20``.

    Returns:
        :class:`TuneResult`. A ``KeyboardInterrupt`` ends the loop early and still returns the
        best gains so far (``steps_done`` says how far it got). In a ``jax.distributed`` run
        call it with the same arguments in every process; an interrupt then cannot be handled
        consistently (it reaches the processes at different steps, and the others wait in a
        collective): stop such a run with ``time_budget`` or end all its processes.
    """
    t_call = time.perf_counter()
    ctrl = get_controller(controller)
    trajectories = tuple(get_reference(t).name for t in trajectories)
    if not trajectories:
        raise ValueError("at least one trajectory is needed")
    config = dataclasses.replace(config or TuneConfig(), **overrides)
    config.validate()
    if resume is not None and config.method != "gradient":
        raise ValueError(f"resume is only supported for method='gradient', not {config.method!r}")
    deadline = None if config.time_budget is None else t_call + config.time_budget
    space = make_space(ctrl.name, trajectories, config.band, fields, bounds)
    ensemble = None
    if config.ensemble:
        params = nominal_plant() if params is None else params
        ensemble = draw_ensemble(
            config.ensemble, config.ensemble_seed, config.uncertainty, nominal=params
        )

    report_duration = None  # None: the tuning loss already sees the whole run
    if config.tune_duration is not None:
        report_duration = config.duration
        if report_duration is None:
            own = {get_reference(t).duration for t in trajectories}
            if len(own) != 1:
                raise ValueError(
                    f"trajectories have different durations {sorted(own)}; pass duration"
                )
            report_duration = own.pop()
        if config.tune_duration >= report_duration:  # the search sees the whole run
            report_duration = None

    def make_problem(n_starts):
        n_per, n_shared = member_counts(mode, n_starts)
        return Problem(
            space,
            trajectories,
            make_layout(len(trajectories), n_per, n_shared),
            params,
            config.duration if report_duration is None else config.tune_duration,
            config.substeps,
            config.grad_method,
            chatter_weight=config.chatter_weight,
            ensemble=ensemble,
            risk_measure=config.risk,
            alpha=config.cvar_alpha,
            temperature=config.risk_temperature,
            report_duration=report_duration,
        )

    # The problem whose final exact evaluation (at the report's substeps) the result comes
    # from. With a time budget it is compiled and timed first, and the search stops when only
    # that much time is left: ``reserve`` is an estimate (2x one report run + 0.1 s, which also
    # covers the last step's exact evaluation), not a bound.
    one = make_problem(1) if config.method in ("cmaes", "hybrid") else None
    problem = one if config.method == "cmaes" else make_problem(config.n_starts)
    reserve = 0.0
    if deadline is not None:
        probe = initial_theta(problem, config.seed, config.start_spread)
        reserve = 2.0 * problem.time_report(probe, config.report_substeps) + 0.1
    cma_best = None
    if config.method in ("cmaes", "hybrid"):
        cma_deadline = None if deadline is None else deadline - reserve
        if deadline is not None and config.method == "hybrid":
            cma_deadline = t_call + config.hybrid_fraction * config.time_budget
        cma_best = _cma_phase(one, make_problem, config, cma_deadline, callback, t_call)
        if config.method == "cmaes":
            state = TuneState(
                cma_best[2],
                init_carry(make_optimizer(config), cma_best[0]),
                np.zeros(one.layout.n_members, int),
                cma_best[0],
                cma_best[1],
                cma_best[3],
            )
            return _result(one, state, time.perf_counter() - t_call, config.report_substeps)

    layout = problem.layout
    tx = make_optimizer(config)
    update = make_update(problem, tx)
    if resume is None:
        theta0 = initial_theta(problem, config.seed, config.start_spread)
        if cma_best is not None:  # hybrid: CMA-ES's best is start 1 (start 0 if only one)
            r = 1 if config.n_starts > 1 else 0
            rows = np.flatnonzero(layout.member_start == r)
            theta0[rows] = cma_best[0]
        state = TuneState(
            0,
            init_carry(tx, theta0),
            np.zeros(layout.n_members, int),
            theta0.copy(),
            np.full(layout.n_members, np.inf),
            [] if cma_best is None else _widen(cma_best[3], layout),
        )
        _best_update(state, np.asarray(problem.exact_loss(theta0)), theta0)
    else:
        state = resume
        if state.carry.theta.shape != (layout.n_members, len(space.fields)):
            raise ValueError(
                f"cannot resume: saved state has shape {state.carry.theta.shape}, this problem "
                f"needs {(layout.n_members, len(space.fields))}"
            )
    # A hybrid's history starts with its CMA-ES generations; its steps are numbered after them.
    step_offset = 0 if cma_best is None else len(cma_best[3])

    t0 = time.perf_counter()
    carry = jax.tree_util.tree_map(jnp.asarray, state.carry)
    reseed_step = int(round(config.reseed_at * config.steps)) if config.reseed_at > 0 else -1
    reseeded = False
    # With a time budget the schedule (smoothing, reseeding) follows the share of the phase's
    # time that has passed, or of its steps if that is further along: a budgeted run may set
    # ``steps`` high and let the clock end it.
    t_phase = time.perf_counter()
    phase_end = None if deadline is None else deadline - reserve
    try:
        t_step = 0.0  # duration of the last step (the first one includes its compilation)
        for step in range(state.step, config.steps):
            # Process 0's clock decides for every process (tuning.collective).
            if phase_end is not None and stop_together(time.perf_counter() + t_step >= phase_end):
                break
            t_start = time.perf_counter()
            if phase_end is None or config.schedule == "steps":
                eps = config.smoothing_at(step)
                due = step == reseed_step
            else:
                done = max(
                    step / config.steps, (t_start - t_phase) / max(phase_end - t_phase, 1e-9)
                )
                eps = config.smoothing_at_fraction(done)
                due = config.reseed_at > 0 and not reseeded and done >= config.reseed_at
            restarts = []
            if due:
                reseeded = True
                moves = reseed(problem, state)
                if moves:
                    carry = _restart(tx, moves, state, carry)
                    restarts = [[m, c] for m, c, _ in moves]
            evaluated = np.asarray(carry.theta)
            carry, info = update(carry, jnp.asarray(eps), problem.data)
            loss, ok = np.asarray(info["loss"]), np.asarray(info["ok"])
            state.nan_count = state.nan_count + (~ok)
            if eps == 0.0:
                _best_update(state, np.where(ok, loss, np.inf), evaluated)
            elif (step + 1) % config.eval_every == 0:
                exact = np.asarray(problem.exact_loss(evaluated))
                _best_update(state, exact, evaluated)
            record = {
                "step": step + 1 + step_offset,
                "smoothing": eps,
                "loss": loss.tolist(),
                "nan_events": int(np.sum(~ok)),
                "best": state.best_loss.tolist(),
                "restarts": restarts,
                "seconds": time.perf_counter() - t_call,
            }
            state.history.append(record)
            state.step = step + 1
            state.carry = carry
            if callback is not None:
                callback(record)
            if on_state is not None and (state.step % config.eval_every == 0):
                on_state(state)
            t_step = time.perf_counter() - t_start
        # The final gains have not been evaluated yet.
        final = np.asarray(carry.theta)
        _best_update(state, np.asarray(problem.exact_loss(final)), final)
    except KeyboardInterrupt:
        pass
    if on_state is not None:
        on_state(state)
    return _result(problem, state, time.perf_counter() - t0, config.report_substeps)


def _widen(history: list, layout) -> list:
    """CMA-ES records (one start per mode) widened to ``layout``'s starts (each start shows
    the CMA-ES value), so that every record of a hybrid run has one entry per member."""
    n_t = layout.n_traj if layout.n_per else 0

    def widen(values):
        return values[:n_t] * layout.n_per + values[n_t:] * layout.n_shared

    return [{**r, "loss": widen(r["loss"]), "best": widen(r["best"])} for r in history]


def _cma_phase(one: Problem, make_problem, config: TuneConfig, deadline, callback, t_call):
    """CMA-ES for every member of ``one`` (one start per mode), started at the thesis' gains.

    Returns ``(best_theta (M, P), best_loss (M,), generations, history)``.
    """
    from .cmaes import popsize_for, random_starts, run_cmaes

    popsize = popsize_for(len(one.space.fields))
    pop = make_problem(popsize)
    center = initial_theta(one, config.seed, config.start_spread)
    history = []

    def record(gen, best, phase="cmaes"):
        rec = {
            "step": len(history) + 1,
            "smoothing": 0.0,
            "loss": best.tolist(),
            "nan_events": 0,
            "best": best.tolist(),
            "restarts": [],
            "phase": phase,
            "seconds": time.perf_counter() - t_call,
        }
        history.append(rec)
        if callback is not None:
            callback(rec)

    explored = None
    if config.explore_samples:
        explored = random_starts(
            pop,
            center,
            popsize,
            config.explore_samples,
            config.seed + 7919,
            deadline,
            lambda b, best: record(b, best, "explore"),
        )
        center = explored[0]  # CMA-ES starts from the best of the thesis' gains and the points
    best_theta, best_loss, gens, _ = run_cmaes(
        pop,
        center,
        popsize,
        config.cma_generations,
        config.cma_sigma,
        config.seed,
        deadline,
        record,
    )
    if explored is not None:  # a random point CMA-ES did not improve on stays a candidate
        better = explored[1] < best_loss
        best_theta = np.where(better[:, None], explored[0], best_theta)
        best_loss = np.where(better, explored[1], best_loss)
        gens += explored[2]
    # The thesis' gains (the centre) stay candidates: :func:`_result` compares with them.
    return best_theta, best_loss, gens, history


def _restart(tx, moves, state: TuneState, carry: TuneCarry) -> TuneCarry:
    """Restart members from candidates: new gains, fresh optimiser rows, full step size."""
    members = np.array([m for m, _, _ in moves])
    rows = state.best_theta[np.array([c for _, c, _ in moves])]
    theta = carry.theta.at[members].set(rows)
    mask = jnp.zeros(theta.shape[0], bool).at[members].set(True)
    opt_state = reset_members(tx, carry.opt_state, mask, theta)
    state.best_theta = np.array(state.best_theta)
    state.best_loss = np.array(state.best_loss)
    for i, (m, _, loss) in enumerate(moves):
        state.best_theta[m] = rows[i]
        state.best_loss[m] = loss
    return TuneCarry(theta, opt_state)


def _gains(problem: Problem, traj_index: int, theta_row: np.ndarray):
    base = reference_gains(problem.ctrl.name, problem.trajectories[traj_index])
    return base._replace(
        **{f: float(np.exp(v)) for f, v in zip(problem.space.fields, theta_row, strict=True)}
    )


def _result(problem: Problem, state: TuneState, seconds: float, report_substeps: int) -> TuneResult:
    trajs = problem.trajectories
    layout = problem.layout
    # Every member's best gains and the thesis' gains, re-evaluated exactly at the report
    # accuracy; the choice between starts is made on these numbers, and the thesis' gains stay
    # a candidate (tuned gains are never reported worse than the start).
    rmse_best, du_best, rmse_thesis, du_thesis = problem.report_metrics(
        jnp.asarray(state.best_theta), report_substeps
    )
    w = problem.chatter_weight
    du_norm = np.maximum(du_thesis, 1e-3)[layout.sim_traj]
    sim_loss = rmse_best / rmse_thesis[layout.sim_traj] + w * du_best / du_norm
    report_loss = np.asarray(layout.member_loss(sim_loss, np.ones(len(trajs))))
    report_loss = np.where(np.isfinite(report_loss), report_loss, np.inf)
    per, rmse_per, shared, rmse_shared, edges = {}, {}, None, {}, {}
    du_per, du_shared = {}, {}
    if layout.n_per:
        for j, t in enumerate(trajs):
            members = layout.per_trajectory_members(j)
            m = int(members[np.argmin(report_loss[members])])
            sim = layout.sims_of(m)[0]
            # The thesis' gains stay a candidate: their loss is 1 + w (normalised by themselves).
            if report_loss[m] <= 1.0 + w:
                per[t], rmse_per[t] = _gains(problem, j, state.best_theta[m]), float(rmse_best[sim])
                du_per[t] = float(du_best[sim])
                edges[t] = problem.space.at_edge(np.exp(state.best_theta[m]))
            else:
                per[t], rmse_per[t] = reference_gains(problem.ctrl.name, t), float(rmse_thesis[j])
                du_per[t] = float(du_thesis[j])
                edges[t] = []
    if layout.n_shared:
        members = layout.shared_members()
        m = int(members[np.argmin(report_loss[members])])
        shared = _gains(problem, 0, state.best_theta[m])
        rmse_shared = {trajs[layout.sim_traj[s]]: float(rmse_best[s]) for s in layout.sims_of(m)}
        du_shared = {trajs[layout.sim_traj[s]]: float(du_best[s]) for s in layout.sims_of(m)}
        edges["shared"] = problem.space.at_edge(np.exp(state.best_theta[m]))
    return TuneResult(
        controller=problem.ctrl.name,
        trajectories=trajs,
        fields=problem.space.fields,
        per_trajectory=per,
        shared=shared,
        rmse_thesis={t: float(r) for t, r in zip(trajs, rmse_thesis, strict=True)},
        rmse_per_trajectory=rmse_per,
        rmse_shared=rmse_shared,
        at_box_edge=edges,
        history=state.history,
        nan_events=int(np.sum(state.nan_count)),
        steps_done=state.step,
        seconds=seconds,
        n_per=layout.n_per,
        n_shared=layout.n_shared,
        chatter_thesis={t: float(d) for t, d in zip(trajs, du_thesis, strict=True)},
        chatter_per_trajectory=du_per,
        chatter_shared=du_shared,
    )
