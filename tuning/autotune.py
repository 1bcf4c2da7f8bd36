"""Auto-tuning of one controller over several trajectories, both modes at once.

:func:`autotune` minimises the normalised RMSE (5.7) of the exact closed-loop simulation
(:mod:`tuning.objective`) over log-gains in a box (:mod:`tuning.space`), for per-trajectory
gain sets (like Tables 5.1–5.3) and shared ones (one for all trajectories) in one vmapped
computation. With no ``config`` it runs the controller's preset (:func:`tuning.preset`), the
same search as ``pneujax autotune``.

It is a composition of phases (:mod:`tuning.phases`) run by one driver (:mod:`tuning.driver`):
``config.method`` ``"gradient"`` is the gradient phase alone (Adam through the RMSE, with an
annealed smoothing of sign/saturation, from the thesis' gains and ``n_starts − 1`` random
starts); ``"cmaes"`` is random exploration (if ``explore_samples``) then CMA-ES; ``"hybrid"``
is those, then the gradient phase with their best as one start. Each phase starts from the
previous one's best, so the last phase's best is the best of all; the thesis' gains stay a
candidate of the final choice. Every reported RMSE and every "best" is measured on the
**exact** controllers.

A run stops by its counts (same seed, same gains, on any machine); ``time_budget`` is an
optional cap that the run uses: under it the gradient phase steps until the clock stops it, and
every program the run may call starts building at the call, on background threads that the
call stops waiting for at its deadlines (compilation counts in the budget; what was not built
in time is said in ``note``). A ``KeyboardInterrupt`` returns the best so far (``status``
``interrupted``), and ``resume=`` continues from a :class:`~tuning.driver.TuneState` (e.g. a
checkpoint, :mod:`tuning.checkpoint`) to the gains of an uninterrupted run, bit for bit, in any
phase.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from functools import partial

import jax
import numpy as np

from pneujax import programs
from pneujax.controllers import get_controller
from pneujax.params import PlantParams
from pneujax.references import THESIS_TRAJECTORIES, get_reference
from pneujax.status import RESULTS

from .cmaes import popsize_for
from .driver import TuneState, initial_state, run_phases, template_state
from .objective import GRAD_METHODS, Problem, make_layout, normalised_loss, start_gains
from .optim import CAP_GROUPS, check_method, method_of
from .phases import CMAES, Explore, Gradient, initial_theta
from .robust import check_risk, draw_ensemble, nominal_plant, validate_ranges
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
        time_budget: Optional wall-clock cap, s, from the call of :func:`autotune` to its
            return (None, the default: no clock; the run stops by its counts and gives the same
            gains on every machine). With a cap the result depends on the machine's speed and
            load: no step starts that would end after the cap at the pace of the last
            dispatch (the gradient phase takes several steps per dispatch, as many as fit),
            less the time the final exact evaluation is estimated to need, and the best so
            far is returned (``status`` ``time_budget``). Under a cap the gradient phase has
            no step count: it steps until the clock stops it, so the run uses its budget (``steps``
            is then the length of the smoothing schedule, exact steps after it), and so has
            the CMA-ES of ``method="cmaes"`` (up to ``CMA_BUDGET_CAPACITY`` = 20 times
            ``cma_generations``, at least ``CMA_BUDGET_MIN_GENERATIONS`` = 2000), a
            hybrid's CMA-ES too, until ``hybrid_fraction`` of the budget; ``explore_samples``
            stays a maximum (the time it leaves goes to the next phase). Compilation counts in
            the budget (:attr:`TuneResult.build_s` says how much of it): every program the
            run may call starts building at the call, on background threads the call stops
            waiting for at its deadlines, so what is compiled does not depend on where the
            clock stops. The forward metrics programs come first (the one at ``substeps``
            gives the normalisers, the thesis' RMSEs; the one at ``report_substeps`` the
            report), the two side by side; a call whose budget ends less than 0.5 s after
            they are built returns the start's gains unsimulated (NaN RMSEs, no step; a cold
            call on a 2-core CPU needs 30-60 s for them). A phase whose programs are not built
            by its deadline takes no step (a hybrid's CMA-ES searches while the gradient's
            steps program builds). Either way ``status`` is ``time_budget`` and
            :attr:`TuneResult.note` says what was not built; the builds go on (daemon
            threads: they never delay the process's exit) and serve a next call. In a
            ``jax.distributed`` run every build is waited for, and process 0's clock decides
            for all processes (:func:`tuning.collective.agree`).
        cma_generations: CMA-ES generations (``"cmaes"``, and the first phase of ``"hybrid"``).
        explore_samples: Random log-uniform points per member evaluated before CMA-ES
            (``"cmaes"``, ``"hybrid"``; :class:`tuning.phases.Explore`), in batches of the
            population size; CMA-ES starts from the best of them and the thesis' gains (0: from
            the thesis' gains).
        cma_sigma: CMA-ES initial step size, log-gain units (0.5: a factor e^0.5 ≈ 1.6).
        hybrid_fraction: Share of ``time_budget`` (if one is set) given to the explore and
            CMA-ES phases of ``"hybrid"``.
        ensemble: Robust tuning (:mod:`tuning.robust`): number of plants drawn around the
            nominal one (0: tune the nominal plant only).
        risk: Risk measure over the ensemble: ``"mean"``, ``"cvar"`` or ``"worst"``.
        cvar_alpha: α of CVaR_α (mean of the worst ``1 − α`` share of the plants).
        risk_temperature: Temperature of the smoothed maximum (``"worst"``), relative.
        ensemble_seed: Seed of the Latin hypercube draws (kept for the whole run).
        uncertainty: ``{field: (lo, hi)}`` factor ranges (default
            :data:`tuning.robust.DEFAULT_RANGES`).
        front_weight: Robust runs: ``w`` of the front's objective ``(1 − w)·RMSE_nominal +
            w·risk`` (:mod:`tuning.front`; 1, the default: the risk alone).
        constraint_weight: Robust runs: ``μ`` of the constrained search (0, the default: none).
            With ``μ > 0`` each simulation's loss is ``risk/risk(thesis) + μ·(relu(RMSE_nom/
            RMSE_cap − 1) + relu(Δu_nom/Δu_cap − 1))`` (+ the chatter term): the ensemble risk
            the search minimises, and an exact penalty on the nominal plant's RMSE (m) above
            ``RMSE_cap`` and its chatter (Δu RMS, V) above ``Δu_cap``, the thesis' gains'
            nominal RMSE and ``max(their Δu RMS, tuning.front.CHATTER_FLOOR)`` (the rule of
            :func:`tuning.front.pick`: do no harm on the nominal bench, no bang-bang valve);
            :func:`tuning.objective.constrained_rmse`. With ``front_weight < 1`` the risk is
            that front's mix. ``μ`` and the caps are data: one compiled program for all.
        constraint_margin: The caps of ``constraint_weight`` at ``1 − margin`` of the thesis'
            numbers, in ``[0, 1)``: the search tunes ``tune_duration`` s at ``substeps``, the
            pick judges the whole run at ``report_substeps``, and a point tuned onto a cap
            could land just above it there. 0.05: a guess, not measured.
        cma_full_max: Largest number of tuned parameters ``n`` (entries of ``θ``,
            :attr:`tuning.space.GainSpace.size`) for which CMA-ES learns a full covariance;
            above it, separable CMA-ES (diagonal covariance, pycma's ``CMA_diagonal``). Full
            CMA-ES's rank-one rate is ``c1 ≈ 2/n²``: it needs ``O(n²)`` evaluations to learn a
            covariance, the separable one ``O(n)`` (its rates are about ``(n + 2)/3`` times
            larger). 32: measured on the NPID with a 60-knot feedforward (n = 64, 1 s runs of
            y_d1, 6 s warm, one seed, a loaded 2-core CPU; experiments/dimension_scaling.py)
            separable CMA-ES reached 0.18 of the start's loss and full CMA-ES 0.54 (the
            gradient 0.15); the issue's harness had them equal at n = 64 over 15 s. See
            :func:`build_phases`.
        hybrid_gradient_min: From this ``n`` on, ``"hybrid"`` is the gradient phase alone: no
            random exploration or CMA-ES, and their work goes to gradient steps
            (``cma_generations // 2`` more steps: a generation costs about half a step,
            :mod:`tuning.presets`; with a ``time_budget``, the whole budget). A reverse-mode
            gradient costs the same at any ``n`` (4–6 forward runs), a CMA-ES generation
            improves by ``O(1/n)``; at n = 64 above, the gradient was ahead of both CMA-ES
            (and at n = 256 the issue's harness found it 0.2x CMA-ES's loss).
        budget_caps_only: With a ``time_budget``: False (default), the gradient phase has no
            step count and the run uses its budget; True, every count stays a maximum and the
            budget only caps the run (a count-bounded run with a safety stop: same seed, same
            gains as without it while the cap is not reached).
        step_cap: Largest L2 norm of one member's gradient step in ``θ`` (None, the default:
            no cap; :mod:`tuning.optim`). Adam's first step has norm ``learning_rate·√n``.
        lr_schedule: ``"constant"`` (default) or ``"cosine"``: a linear warm-up over
            ``lr_warmup_steps`` steps, then a cosine decay to ``lr_final_fraction`` of
            ``learning_rate`` at ``steps`` (:func:`tuning.optim.build_injected`).
        lr_warmup_steps: Warm-up steps of ``"cosine"`` (>= 0, below ``steps``).
        lr_final_fraction: End of ``"cosine"``'s decay, a fraction of ``learning_rate``.
        step_cap_groups: ``"leaf"`` (default): ``step_cap`` holds for each tuned leaf's part
            of a step (a scalar gain, a spline's coefficients); ``"member"``: for the whole.
        log_learning_rate: Adam's step size for the log-scale leaves (a base controller's
            gains), ``learning_rate`` then being the linear leaves' (a feedforward); None
            (default): ``learning_rate`` for all.
        start_step_scales: A factor on each start's whole gradient step (its learning rate and
            ``step_cap`` together), cycled over the starts: ``(1, 3)`` steps start 0 at the
            method's size, start 1 at 3x, start 2 at 1x, ...; None (default): 1 for all
            (:mod:`tuning.optim`).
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
    cma_sigma: float = 0.5
    hybrid_fraction: float = 0.5
    ensemble: int = 0
    risk: str = "cvar"
    cvar_alpha: float = 0.75
    risk_temperature: float = 0.1
    ensemble_seed: int = 0
    uncertainty: dict | None = None
    front_weight: float = 1.0
    constraint_weight: float = 0.0
    constraint_margin: float = 0.05
    cma_full_max: int = 32
    hybrid_gradient_min: int = 64
    budget_caps_only: bool = False
    step_cap: float | None = None
    lr_schedule: str = "constant"
    lr_warmup_steps: int = 0
    lr_final_fraction: float = 0.1
    step_cap_groups: str = "leaf"
    log_learning_rate: float | None = None
    start_step_scales: tuple[float, ...] | None = None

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
        if not (np.isfinite(self.front_weight) and 0.0 <= self.front_weight <= 1.0):
            bad("front_weight", self.front_weight, "in [0, 1]")
        if not (np.isfinite(self.constraint_weight) and self.constraint_weight >= 0):
            bad("constraint_weight", self.constraint_weight, "a finite number >= 0")
        if self.constraint_weight > 0 and not self.ensemble:
            bad("constraint_weight", self.constraint_weight, "0 without an ensemble")
        if not (np.isfinite(self.constraint_margin) and 0.0 <= self.constraint_margin < 1.0):
            bad("constraint_margin", self.constraint_margin, "in [0, 1)")
        if self.ensemble:
            check_risk(self.risk, self.cvar_alpha, self.risk_temperature)
            if self.uncertainty is not None:
                validate_ranges(self.uncertainty)
        if self.log_learning_rate is not None and not (
            np.isfinite(self.log_learning_rate) and self.log_learning_rate > 0
        ):
            bad("log_learning_rate", self.log_learning_rate, "a finite number > 0 or None")
        check_method(method_of(self))
        if self.step_cap_groups not in CAP_GROUPS:
            bad("step_cap_groups", self.step_cap_groups, f"one of {list(CAP_GROUPS)}")
        if not isinstance(self.budget_caps_only, bool):
            bad("budget_caps_only", self.budget_caps_only, "True or False")
        for name in ("cma_full_max", "hybrid_gradient_min"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                bad(name, value, "a positive integer")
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
        history: One dict per step of every phase (:class:`tuning.driver.TuneState`), with one
            ``loss`` and ``best`` entry per member of the final layout.
        nan_events: Total non-finite evaluations (rejected steps, non-finite candidates).
        steps_done: Steps of all phases done (``len(history)``).
        status: How the run ended (:class:`pneujax.status.RESULTS`: ``successful``,
            ``interrupted`` or ``time_budget``).
        wall_s: Wall seconds of the whole call, every phase and the final evaluation included.
        n_per: Per-trajectory starts (members ``r·n_traj + j``), 0 if not tuned.
        n_shared: Shared starts (the last members), 0 if not tuned.
        chatter_thesis: ``{trajectory: Δu_RMS V}`` of the thesis' gains (:mod:`tuning.metrics`).
        chatter_per_trajectory: ``{trajectory: Δu_RMS V}`` of the tuned per-trajectory gains.
        chatter_shared: ``{trajectory: Δu_RMS V}`` of the tuned shared gains.
        build_s: Seconds of the call spent building programs (tracing, lowering and XLA
            compilation, :func:`pneujax.programs.recording`; 0 on a warm process; under a
            budget, those finished by the return). Under a ``time_budget`` they are part of
            the budget (:attr:`TuneConfig.time_budget`).
        note: ``""``, or under a ``time_budget`` what it could not build in time: ``"budget
            spent building: N of M programs built (not in time: ...)"``, with ``"; the start's
            gains, not simulated"`` when not even the forward metrics programs were built (the
            per-trajectory gains are then the thesis', the RMSEs NaN).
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
    status: RESULTS
    wall_s: float
    n_per: int = 0
    n_shared: int = 0
    chatter_thesis: dict = dataclasses.field(default_factory=dict)
    chatter_per_trajectory: dict = dataclasses.field(default_factory=dict)
    chatter_shared: dict = dataclasses.field(default_factory=dict)
    build_s: float = 0.0
    note: str = ""


def best_summary(best, n_traj: int, n_per: int, n_shared: int) -> tuple[float, float]:
    """``(mean over trajectories of the best per-trajectory loss, best shared loss)`` from the
    per-member best losses of one history record (NaN where a mode is not tuned); the number
    of starts is read from the record's length."""
    per_start = n_traj * (n_per > 0) + (n_shared > 0)
    starts = len(best) // per_start
    return make_layout(n_traj, starts * (n_per > 0), starts * (n_shared > 0)).best_summary(best)


def member_counts(mode: str, n_starts: int) -> tuple[int, int]:
    """``(per-trajectory starts, shared starts)`` for a mode (``ValueError`` if unknown)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; valid: {list(MODES)}")
    n_per = n_starts if mode in ("per_trajectory", "both") else 0
    n_shared = n_starts if mode in ("shared", "both") else 0
    return n_per, n_shared


class _Shapes:
    """What a phase's constructor and template read of a problem (its layout and space):
    a stand-in that simulates nothing."""

    def __init__(self, space, layout):
        self.space, self.layout = space, layout


def search_plan(n: int, config: TuneConfig) -> dict:
    """What the search does at ``n`` tuned parameters: ``{"method", "cma": "full" |
    "separable" | None, "steps"}``. ``"hybrid"`` from ``config.hybrid_gradient_min`` on is the
    gradient phase alone with ``cma_generations // 2`` more steps (about the cost of the
    generations it skips); CMA-ES (of ``"cmaes"`` or ``"hybrid"``) is separable above
    ``config.cma_full_max`` (:class:`TuneConfig`)."""
    method, steps = config.method, config.steps
    if method == "hybrid" and n >= config.hybrid_gradient_min:
        method, steps = "gradient", steps + config.cma_generations // 2
    cma = None
    if method in ("cmaes", "hybrid"):
        cma = "separable" if n > config.cma_full_max else "full"
    return {"method": method, "cma": cma, "steps": steps}


def build_phases(space, trajectories, mode: str, config: TuneConfig, params=None, ensemble=None,
                 shapes_only: bool = False):  # fmt: skip
    """The phases of ``config.method`` and the problem the result is reported on:
    ``(phases, final_problem)``. ``shapes_only``: stand-ins that carry the layouts only (for
    :func:`state_template`; nothing is simulated, ``final_problem`` is None). The number of
    parameters chooses between full and separable CMA-ES, and a large hybrid runs the
    gradient phase alone (:func:`search_plan`)."""
    n_traj, (n_per, n_shared) = len(trajectories), member_counts(mode, config.n_starts)
    plan = search_plan(space.size, config)
    if plan["steps"] != config.steps:
        config = dataclasses.replace(config, steps=plan["steps"])

    def problem(k_per, k_shared):
        layout = make_layout(n_traj, k_per, k_shared)
        if shapes_only:
            return _Shapes(space, layout)
        return Problem.from_config(space, trajectories, layout, config, params, ensemble)

    one = (min(n_per, 1), min(n_shared, 1))
    n_one = make_layout(n_traj, *one).n_members
    phases, final = [], None
    if plan["method"] in ("cmaes", "hybrid"):
        k = popsize_for(space.size)
        pop = problem(k * one[0], k * one[1])
        if config.explore_samples:
            phases.append(Explore(pop, config.explore_samples, config.seed + 7919, n_one))
        diagonal = plan["cma"] == "separable"
        cap = _cma_capacity(config.cma_generations) if _cma_open(config, plan) else None
        phases.append(CMAES(pop, config.cma_generations, config.cma_sigma, config.seed, n_one,
                            diagonal, capacity=cap))  # fmt: skip
        if plan["method"] == "cmaes":
            final = None if shapes_only else problem(*one)
    if plan["method"] in ("gradient", "hybrid"):
        grad = problem(n_per, n_shared)
        phases.append(Gradient(grad, config))
        final = None if shapes_only else grad
    return phases, final


def state_template(controller: str, trajectories, mode: str, config: TuneConfig, fields=None):
    """A zero :class:`~tuning.driver.TuneState` with the structure, shapes and dtypes of a run
    of this problem, built without any simulation (what :func:`tuning.checkpoint.load_state`
    checks a file against)."""
    ctrl = get_controller(controller)
    trajectories = tuple(trajectories)
    space = make_space(ctrl.name, trajectories, config.band, fields)
    phases, _ = build_phases(space, trajectories, mode, config, shapes_only=True)
    return template_state(phases)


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
    """Tune ``controller`` on ``trajectories`` through the exact RMSE.

    Args:
        controller: ``"pid"``, ``"smc"``, ``"npid"``, ``"gpi"`` or an extended name (e.g.
            ``"npid+pva+spline64"``: its gain vectors are searched as :mod:`tuning.space` says).
        trajectories: Trajectory names (default: the thesis' six).
        mode: ``"per_trajectory"``, ``"shared"`` or ``"both"`` (computed together).
        config: :class:`TuneConfig` (default: ``tuning.preset(controller)``, what ``pneujax
            autotune`` runs: robust, hybrid); keyword ``overrides`` (e.g. ``steps=20``,
            ``method="gradient"``, ``time_budget=20``) update it.
        params: Plant parameters (default: ``PlantParams()``; with an ensemble its nominal
            plant, :func:`tuning.robust.nominal_plant`).
        fields: Gain fields to tune (default: the controller's tunable ones).
        bounds: ``{field: (lo, hi)}`` box overrides.
        resume: A :class:`~tuning.driver.TuneState` of the same problem to continue from.
        callback: ``callback(record)`` after every step of every phase (progress).
        on_state: ``on_state(TuneState)`` after every step and at the end (checkpoints).

    Returns:
        :class:`TuneResult`. A ``KeyboardInterrupt`` ends the run early and still returns the
        best gains so far (``status`` ``interrupted``). In a ``jax.distributed`` run call it
        with the same arguments in every process; an interrupt then cannot be handled
        consistently (it reaches the processes at different steps): stop such a run with
        ``time_budget`` or end all its processes.
    """
    t_call = time.perf_counter()
    ctrl = get_controller(controller)
    trajectories = tuple(get_reference(t).name for t in trajectories)
    if not trajectories:
        raise ValueError("at least one trajectory is needed")
    if config is None:
        from .presets import preset

        config = preset(ctrl.name)
    config = dataclasses.replace(config, **overrides)
    config.validate()
    space = make_space(ctrl.name, trajectories, config.band, fields, bounds)
    problem = (space, trajectories, mode, config, params)  # and the ensemble (_with_ensemble)
    with programs.recording() as built:
        if config.time_budget is None:
            phases, final = build_phases(*_with_ensemble(problem))
            deadlines, ready, stages = [None] * len(phases), None, None
        else:
            setup, stages = _budgeted_setup(problem, t_call)
            if setup is None:  # the budget ended before the metrics programs were built
                res = _unbuilt_result(problem, t_call, stages)
                res.build_s = float(sum(r.total_s for r in built.records))
                return res
            phases, final, deadlines = setup
            ready = _warm_up(phases, deadlines, stages)
        state = initial_state(phases) if resume is None else _checked(resume, phases)
        state, status = run_phases(
            phases, state, deadlines=deadlines, callback=callback, on_state=on_state,
            t_call=t_call, open_ended=_open_ended(config, phases), ready=ready,
        )  # fmt: skip
        last = min(state.phase, len(phases) - 1)
        best = phases[last].best(state.states[last])
        if last < len(phases) - 1:  # stopped before the last phase: into its layout
            best = phases[-1].best(phases[-1].init(best))
        res = _result(final, np.asarray(best[0]), state, status, t_call, config.report_substeps)
    res.build_s = float(sum(r.total_s for r in built.records))
    if stages is not None:
        res.note = _build_note(stages)
    return res


def _checked(state: TuneState, phases) -> TuneState:
    """``state`` if its arrays have the shapes of a run of ``phases``, else ``ValueError``."""
    import jax

    want = jax.tree_util.tree_map(np.shape, template_state(phases).states)
    got = jax.tree_util.tree_map(np.shape, tuple(state.states))
    if want != got:
        raise ValueError(f"cannot resume: the saved state is of another problem ({got} != {want})")
    return state


def _deadlines(config: TuneConfig, phases, final: Problem, t_call: float):
    """Per-phase deadlines of a budgeted run (None each without ``time_budget``). The final
    exact evaluation is compiled and timed first, and the search stops when only about that
    much is left (2x one report run + 0.1 s, an estimate); a hybrid's explore and CMA-ES
    phases end at ``hybrid_fraction`` of the budget."""
    if config.time_budget is None:
        return [None] * len(phases)
    probe = initial_theta(final, config.seed, config.start_spread)
    reserve = 2.0 * final.time_report(probe, config.report_substeps) + 0.1
    end = t_call + config.time_budget - reserve
    if len(phases) == 1 or config.method != "hybrid":
        return [end] * len(phases)
    search = min(end, t_call + config.hybrid_fraction * config.time_budget)
    return [search] * (len(phases) - 1) + [end]


CMA_BUDGET_CAPACITY = 20
"""A budgeted ``method="cmaes"`` run's CMA-ES takes up to this many times
``cma_generations`` generations, and at least :data:`CMA_BUDGET_MIN_GENERATIONS` (the size of
its log, :class:`tuning.phases.CMAES`)."""

CMA_BUDGET_MIN_GENERATIONS = 2000
"""The least a budgeted ``method="cmaes"`` run's log holds: 20 times the preset's 6
generations (120) ended a 20 s budget after about 1 s on a 2-trajectory PID problem, leaving
its budget unused. The log is preallocated (untouched pages cost no memory) and written one row
per generation; a checkpoint of it holds the whole log."""


def _cma_capacity(generations: int) -> int:
    """Generations a budgeted ``method="cmaes"`` run's CMA-ES may take (its log's size)."""
    return max(int(generations) * CMA_BUDGET_CAPACITY, CMA_BUDGET_MIN_GENERATIONS)


def _cma_open(config: TuneConfig, plan: dict) -> bool:
    """Whether CMA-ES steps past its count until the clock stops it: under a budget (not
    ``budget_caps_only``), in ``method="cmaes"`` (its deadline the call's) and in a hybrid (its
    deadline at ``hybrid_fraction`` of the budget; the gradient phase has the rest)."""
    return (config.time_budget is not None and not config.budget_caps_only
            and plan["method"] in ("cmaes", "hybrid"))  # fmt: skip


def _open_ended(config: TuneConfig, phases) -> list[bool]:
    """Which phases of a budgeted run step until the clock stops them rather than at their
    count: the gradient phase (its state has a fixed size; past ``steps`` its smoothing stays
    0, :meth:`TuneConfig.smoothing_at`, so the run continues with exact steps), and CMA-ES (up
    to :func:`_cma_capacity` generations: its state logs every generation), so a hybrid's
    CMA-ES has its ``hybrid_fraction`` of the budget: at equal time CMA-ES alone had beaten a
    hybrid whose CMA-ES stopped at its 6 generations (experiments/tuner_comparison.py, PID
    1.25x, NPID 1.12x). Explore keeps its count as a maximum: the time it leaves goes to the
    next phase. None with ``budget_caps_only``."""
    on = config.time_budget is not None and not config.budget_caps_only
    return [on and isinstance(ph, (Gradient, CMAES)) for ph in phases]


class _Warming:
    """A piece of a budgeted call's building (compile, and where it is a phase's warm-up run
    once) on a thread of its own, so that the call can stop waiting for it at its deadline
    while the compilation goes on (its programs then serve the next call). A
    :func:`pneujax.programs.background_thread`: it does not keep a working process alive, and
    at exit it stops at its next program call (the exit waits for a build in progress only;
    the command does not wait at all)."""

    def __init__(self, fn):
        self._out, self._done = None, threading.Event()

        def run():
            try:
                self._out = (True, fn())
            except BaseException as err:  # handed to the waiter
                self._out = (False, err)
            finally:
                self._done.set()

        programs.background_thread(run, "pneujax-warm-up")

    def wait(self, end: float) -> bool:
        """Whether it finished by ``end`` (a ``time.perf_counter()`` value; inf: wait)."""
        if end == float("inf"):
            return self._done.wait()
        return self._done.wait(max(0.0, end - time.perf_counter()))

    def result(self):
        ok, out = self._out
        if not ok:
            raise out
        return out


_WARMING: dict = {}
"""Warm-ups a budgeted call stopped waiting for, by the phase's ``warm_key``: a later call of
the same problem waits for the one in flight instead of compiling its programs again."""

SETUP_SLACK = 0.5
"""Seconds before the end of its budget by which a budgeted call's set-up (its problems'
normalisers and the timing of its report, :func:`_budgeted_setup`) must be done for the call to
search at all: the final report, run once more after the search, must still fit in the
budget's last second."""


def _budget_end(config: TuneConfig, t_call: float) -> float:
    """The ``time.perf_counter()`` value by which a budgeted call's set-up must be done (inf in
    a ``jax.distributed`` run: every process must build and run the same programs)."""
    if jax.process_count() > 1:
        return float("inf")
    return t_call + config.time_budget - SETUP_SLACK


def _with_ensemble(problem) -> tuple:
    """``problem`` ``(space, trajectories, mode, config, params)`` with its plant ensemble
    (:func:`tuning.robust.draw_ensemble`; None without one) and nominal plant: the arguments
    of :func:`build_phases`. Under a budget drawn on the set-up's thread (its first draw costs
    about a second of small compilations)."""
    space, trajectories, mode, config, params = problem
    ensemble = None
    if config.ensemble:
        params = nominal_plant() if params is None else params
        ensemble = draw_ensemble(config.ensemble, config.ensemble_seed, config.uncertainty, params)
    return space, trajectories, mode, config, params, ensemble


def _walk(problem) -> None:
    """The programs of a budgeted call in the order it needs them after the normalisers: the
    report's metrics program (at ``report_substeps``), then each gradient phase's steps
    program; for :func:`pneujax.programs.prefetch` (it builds them and runs none). Walked
    beside the call's own set-up, which builds the normalisers' metrics program meanwhile, so
    that two XLA compilations use both cores."""
    space, config = problem[0], problem[3]
    phases, final = build_phases(*_with_ensemble(problem))
    final.report_metrics(np.zeros((final.layout.n_members, space.size)), config.report_substeps)
    prev = None
    for ph in phases:
        s = ph.init(prev)
        if isinstance(ph, Gradient):
            s, _ = ph.step(s)
        prev = ph.best(s)


def _budgeted_setup(problem, t_call: float):
    """``((phases, final problem, deadlines), stages)`` of a budgeted call, or ``(None,
    stages)`` when its set-up is not done by :func:`_budget_end`. The set-up (the problems,
    whose normalisers run the forward metrics program at ``substeps``, and :func:`_deadlines`,
    which builds and times the report's at ``report_substeps``) runs on a :class:`_Warming`
    thread, and the later
    programs are built beside it (:func:`_walk` on a background builder): compilation counts
    in the budget, and the call stops waiting for it at the budget's end; what was not built
    then goes on building in the background for a next call. ``stages``: ``[(what, built)]``,
    the programs the call needs in order (:func:`_build_note`)."""
    config = problem[3]
    ahead = programs.prefetch([partial(_walk, problem)], 1) if _one_device() else None
    done = {"normalisers": False}
    job = _Warming(lambda: _set_up(problem, t_call, done))
    counts = sorted({config.substeps, config.report_substeps})
    # One program: the problem's metrics program holds both counts (Spec.metric_substeps).
    stages = [(f"the metrics program (at {' and '.join(map(str, counts))} substeps)", True)]
    if not job.wait(_budget_end(config, t_call)):
        stages = [(stages[0][0], done["normalisers"])]
        if config.method in ("gradient", "hybrid"):
            stages.append(("the gradient steps program", False))
        return None, stages
    phases, final, deadlines = job.result()
    if ahead is not None:
        ahead.stop(timeout=0.0)  # its phases' programs are the warm-ups' from here
    return (phases, final, deadlines), stages


def _set_up(problem, t_call: float, done: dict):
    phases, final = build_phases(*_with_ensemble(problem))
    done["normalisers"] = True
    return phases, final, _deadlines(problem[3], phases, final, t_call)


def _one_device() -> bool:
    return jax.process_count() == 1 and jax.device_count() == 1


def _build_note(stages) -> str:
    """``""`` when every program of ``stages`` was built in time, else ``"budget spent
    building: N of M programs built (not: ...)"``."""
    missing = [what for what, ok in stages if not ok]
    if not missing:
        return ""
    n, m = len(stages) - len(missing), len(stages)
    return f"budget spent building: {n} of {m} programs built (not in time: {'; '.join(missing)})"


def _unbuilt_result(problem, t_call: float, stages) -> TuneResult:
    """What a budgeted call returns when its budget ends before its forward metrics programs
    are built: the start's gains (the thesis' per trajectory; the first trajectory's as the
    shared set), no RMSE (NaN: nothing could be simulated), ``status`` ``time_budget`` and a
    :attr:`TuneResult.note` that says so. The builds go on in the background (daemon threads)
    and serve a next call of the same problem."""
    space, trajectories, mode, config, _ = problem
    n_per, n_shared = member_counts(mode, config.n_starts)
    run = config.duration
    starts = {t: start_gains(space.controller, t, run) for t in trajectories}
    nan = {t: float("nan") for t in trajectories}
    note = _build_note(stages) + "; the start's gains, not simulated"
    return TuneResult(
        controller=space.controller,
        trajectories=tuple(trajectories),
        fields=space.fields,
        per_trajectory=starts if n_per else {},
        shared=starts[trajectories[0]] if n_shared else None,
        rmse_thesis=dict(nan),
        rmse_per_trajectory=dict(nan) if n_per else {},
        rmse_shared=dict(nan) if n_shared else {},
        at_box_edge={},
        history=[],
        nan_events=0,
        steps_done=0,
        status=RESULTS.time_budget,
        wall_s=time.perf_counter() - t_call,
        n_per=n_per,
        n_shared=n_shared,
        note=note,
    )


def _warm_phase(ph, s):
    """``ph``'s warm-up from state ``s`` (one step and the finish, on throwaway states) as a
    :class:`_Warming` job; a later call of a problem whose warm-up is still in flight shares
    it (:data:`_WARMING`)."""
    key = getattr(ph, "warm_key", None)
    pending = _WARMING.get(key) if key is not None else None
    if pending is not None:
        return pending
    job = _Warming(lambda: ph.finish(ph.step(s)[0]))
    if key is not None:
        _WARMING[key] = job
    return job


def _warm_up(phases, deadlines, stages: list):
    """Start building (and running once, on throwaway states) every program a budgeted run may
    call, so that what is compiled does not depend on where its clock stops: one step and the
    finish of each phase, each on its own :class:`_Warming` thread, all started at once (a
    later phase's programs build while an earlier phase searches). For the gradient phase
    that is every program it has: its one :func:`tuning.phases.steps_fn` program serves any
    number of steps per dispatch and holds the reseed's restart, and the reseed's
    ``cross_rmse`` runs the forward metrics program its exact evaluations use. The time this
    takes is part of the budget (the clock starts at the call). The run itself starts from its
    own state: the phases are pure functions of their states (CMA-ES rebuilds its strategies
    from its log), so a budgeted run takes the same steps as one without the warm-up.

    Returns the driver's ``ready`` (:func:`tuning.driver.run_phases`): before a phase's first
    step the call waits for its warm-up until the phase's deadline; a phase whose programs are
    not built by then (a cold compile longer than what is left) takes no step, ``stages``
    records it (:func:`_build_note`), and its compilation goes on in the background for the
    next call (which waits for it rather than compiling again). In a ``jax.distributed`` run
    the warm-ups run one after the other and are always waited for: each process has its own
    clock, and a warm-up's step runs the collectives every process must run alike, in one
    order."""
    jobs, prev, collective = [], None, jax.process_count() > 1
    for ph in phases:
        s = ph.init(prev)
        jobs.append(_warm_phase(ph, s))
        if collective:  # one at a time: every process must run the collectives in one order
            jobs[-1].wait(float("inf"))
        prev = ph.best(s)
    ready = []
    for ph, job in zip(phases, jobs, strict=True):
        index = len(stages)
        if isinstance(ph, Gradient):
            stages.append(("the gradient steps program", True))

        def wait(end, job=job, ph=ph, index=index):
            end = float("inf") if jax.process_count() > 1 else end
            if not job.wait(end):
                if isinstance(ph, Gradient):
                    stages[index] = (stages[index][0], False)
                return False
            key = getattr(ph, "warm_key", None)
            if _WARMING.get(key) is job:
                _WARMING.pop(key, None)
            job.result()  # a failed warm-up raises here, as the step itself would
            return True

        ready.append(wait)
    return ready


def _widen(history: list, layout) -> list:
    """Records of a one-start-per-mode phase widened to ``layout``'s starts (each start shows
    the phase's value), so that every record has one entry per member of the result."""
    n_t = layout.n_traj if layout.n_per else 0

    def widen(values):
        if len(values) == layout.n_members:
            return values
        return values[:n_t] * layout.n_per + values[n_t:] * layout.n_shared

    return [{**r, "loss": widen(r["loss"]), "best": widen(r["best"])} for r in history]


def _gains(problem: Problem, traj_index: int, theta_row: np.ndarray):
    return problem.space.gains_with(problem.base_gains[traj_index], theta_row)


def _result(problem: Problem, best_theta, state: TuneState, status, t_call, substeps: int):
    """The :class:`TuneResult`: every member's best gains and the thesis' gains re-evaluated
    exactly at the report accuracy; the choice between starts is made on these numbers, and
    the thesis' gains stay a candidate (tuned gains are never reported worse than them)."""
    trajs, layout = problem.trajectories, problem.layout
    rmse_best, du_best, rmse_thesis, du_thesis = problem.report_metrics(
        np.asarray(best_theta, float), substeps
    )
    w = problem.chatter_weight
    t = layout.sim_traj
    sim_loss = np.asarray(normalised_loss(rmse_best, du_best, rmse_thesis[t], du_thesis[t], w))
    report_loss = np.asarray(layout.member_loss(sim_loss, np.ones(len(trajs))))
    report_loss = np.where(np.isfinite(report_loss), report_loss, np.inf)
    per, rmse_per, shared, rmse_shared, edges = {}, {}, None, {}, {}
    du_per, du_shared = {}, {}
    if layout.n_per:
        for j, tr in enumerate(trajs):
            members = layout.per_trajectory_members(j)
            m = int(members[np.argmin(report_loss[members])])
            sim = layout.sims_of(m)[0]
            # The thesis' gains stay a candidate: their loss is 1 + w (normalised by themselves).
            if report_loss[m] <= 1.0 + w:
                per[tr], rmse_per[tr] = _gains(problem, j, best_theta[m]), float(rmse_best[sim])
                du_per[tr] = float(du_best[sim])
                edges[tr] = problem.space.at_edge(problem.space.from_theta(best_theta[m]))
            else:
                per[tr], rmse_per[tr] = (
                    problem.base_gains[j],
                    float(rmse_thesis[j]),
                )
                du_per[tr] = float(du_thesis[j])
                edges[tr] = []
    if layout.n_shared:
        members = layout.shared_members()
        m = int(members[np.argmin(report_loss[members])])
        shared = _gains(problem, 0, best_theta[m])
        rmse_shared = {trajs[layout.sim_traj[s]]: float(rmse_best[s]) for s in layout.sims_of(m)}
        du_shared = {trajs[layout.sim_traj[s]]: float(du_best[s]) for s in layout.sims_of(m)}
        edges["shared"] = problem.space.at_edge(problem.space.from_theta(best_theta[m]))
    history = _widen(state.history, layout)
    return TuneResult(
        controller=problem.ctrl.name,
        trajectories=trajs,
        fields=problem.space.fields,
        per_trajectory=per,
        shared=shared,
        rmse_thesis={tr: float(r) for tr, r in zip(trajs, rmse_thesis, strict=True)},
        rmse_per_trajectory=rmse_per,
        rmse_shared=rmse_shared,
        at_box_edge=edges,
        history=history,
        nan_events=int(sum(r["nan_events"] for r in history)),
        steps_done=len(history),
        status=RESULTS(status),
        wall_s=time.perf_counter() - t_call,
        n_per=layout.n_per,
        n_shared=layout.n_shared,
        chatter_thesis={tr: float(d) for tr, d in zip(trajs, du_thesis, strict=True)},
        chatter_per_trajectory=du_per,
        chatter_shared=du_shared,
    )
