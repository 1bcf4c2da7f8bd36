"""The whole robust product in one call: what ``pneujax autotune`` runs, from Python.

:func:`tune_robust` tunes several controllers on several trajectories and returns one
:class:`RobustResult`:

1. **the jobs** (:mod:`tuning.jobs`), each one :func:`tuning.autotune` (the single search):
   every controller's risk-only search (``w = 1``), its other front weights, and its
   constrained search; checkpointed per job (``checkpoint_dir``) and resumable (``resume``),
   ``time_budget`` (optional, on the whole call) shared equally by the jobs still to run,
   less what the pick and the held-out report are measured to need;
2. **the front and the pick** (robust runs, :mod:`tuning.candidates`, :mod:`tuning.front`):
   the candidates of each trajectory judged on ``n_validation`` validation plants, and the pick
   per trajectory (what ``gains.json`` holds);
3. **the held-out report** (robust runs): the thesis', tuned and picked gains on ``n_heldout``
   fresh plants (:func:`tuning.robust.heldout_table`).

The command (:mod:`pneujax.cli.autotune`) is argument parsing, this call, and writers of its
result (:mod:`pneujax.cli.autotune_outputs`): the same arguments give the same ``gains.json``,
bit for bit. :func:`plan_robust` checks the inputs and decides the jobs without computing
anything; :func:`run_plan` runs a plan (``tune_robust`` is the two in turn).

**Background compilation** (``background_compile``, on by default): while the jobs run, a
background thread builds the programs of the jobs, the pick and the held-out report in the
order the run will need them (:func:`pneujax.programs.prefetch` of :func:`tuning.jobs.warm_job`
and :func:`_warm_post`), so that their XLA compilations use a core the search leaves idle. It
changes no result (an executable is the same whichever thread builds it, and the walk writes
nothing a run reads), only when each program is built.

A run stops by its counts (same seed, same gains, on every machine). Ctrl-C (a
``KeyboardInterrupt`` inside a search) keeps the jobs done and the best so far of the one in
progress and runs no more (``status`` ``interrupted``); the pick and the held-out report are
then made of the ``w = 1`` searches that ran.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

from pneujax.params import PlantParams
from pneujax.references import THESIS_TRAJECTORIES, get_reference
from pneujax.status import RESULTS

from .autotune import MODES, TuneConfig
from .jobs import DEFAULT_CONSTRAINT_WEIGHT, DEFAULT_FRONT, Job, plan_jobs
from .presets import DEFAULT_EFFORT, constrained_overrides, effort_split, preset

DEFAULT_CONTROLLERS = ("pid", "smc", "npid")
"""The controllers ``pneujax autotune`` tunes by default."""
DEFAULT_HELDOUT = 32
"""Plants of the held-out report (fresh draws, ``--heldout``)."""

PROGRAM_BUDGET = 4
"""Most programs a robust run may use per controller (:class:`pneujax.programs.Recorder`
``used``): the forward metrics program, one for the search's and the report's substeps (every
forward run: the searches' exact evaluations, the nominal caps, the report, the validation pick
and the held-out report), the two jobs' gradient ``steps`` programs (K optimiser steps per
dispatch, the reseed's restart inside; the w = 1 job and the constrained one differ in members
and run length) and the figures' rollout (the nominal plant and the ensemble in one program,
``plots.rollout``). Measured: 4 for the default run of the PID (``--controllers pid``, its
``programs.json``; 5 with a metrics program per substep count); 15 for the three controllers
with a metrics program per substep count, 33 before the pick, the held-out report and the
nominal caps went through the metrics program and the restart into the steps program. A
ceiling, checked by the suite, so that a new shape cannot creep in unseen; with one steps
program for both jobs it becomes 3, the target (3 per controller plus 3 shared)."""


BUILDERS = 2
"""Background builder threads of a run (``background_compile``): on a 2-core CPU the search
uses one core and the XLA compilations the other, and when the search waits for a program
both cores compile. Each compilation holds a few hundred MB while it runs."""


@dataclasses.dataclass(frozen=True)
class RobustPlan:
    """Everything :func:`run_plan` runs, checked (:func:`plan_robust`); nothing computed yet.

    Attributes:
        controllers: Controller names, in order.
        trajectories: Trajectory names, in order.
        params: The nominal plant (:class:`~pneujax.params.PlantParams`).
        configs: ``{controller: TuneConfig}`` of the ``w = 1`` searches.
        mode: Gain sets of the ``w = 1`` searches (``"per_trajectory"``, ``"shared"``,
            ``"both"``).
        front_weights: Front weights, sorted, with 1 (robust runs; ``(1.0,)`` otherwise).
        constraint: ``(μ, margin)`` of the constrained search (μ = 0: none).
        n_validation: Validation plants of the pick.
        n_heldout: Plants of the held-out report.
        nominal_gains: ``{controller: {trajectory: gains}}`` of a nominal run, added to the
            held-out report, or None.
        time_budget: Optional wall-clock cap, s, on the whole run: jobs, pick and held-out
            report (None: counts only).
        effort: The scale on the presets' counts the configs were built with.
        jobs: The jobs, in order (:func:`tuning.jobs.plan_jobs`).
    """

    controllers: tuple
    trajectories: tuple
    params: PlantParams
    configs: dict
    mode: str
    front_weights: tuple
    constraint: tuple
    n_validation: int
    n_heldout: int
    nominal_gains: dict | None
    time_budget: float | None
    effort: float
    jobs: tuple

    @property
    def robust(self) -> bool:
        """True for a run over a plant ensemble (front, pick and held-out report)."""
        return bool(next(iter(self.configs.values())).ensemble)


@dataclasses.dataclass
class RobustResult:
    """Outcome of :func:`tune_robust` (RMSEs in m).

    Attributes:
        controllers: Controller names, in order.
        trajectories: Trajectory names, in order.
        params: The nominal plant.
        configs: ``{controller: TuneConfig}`` of the ``w = 1`` searches.
        jobs: ``{(controller, weight): TuneResult}`` of every job that ran, in order (weight 1,
            a front weight, or :data:`tuning.jobs.CONSTRAINED`).
        gains: ``{controller: {"per_trajectory": {trajectory: gains}, "shared": gains or
            None}}``, what ``gains.json`` holds (:func:`pneujax.gains_io.gains_document`): in a
            robust run the pick per trajectory, else the ``w = 1`` search's gains; the shared
            gains are the ``w = 1`` search's.
        front: Robust runs: one row per (controller, trajectory), ``{"controller",
            "trajectory", "candidates": [tuning.front.Candidate], "pick": tuning.front.Pick}``
            (:func:`tuning.front.front_tables` formats them); None otherwise.
        heldout: Robust runs: ``[{"controller", "trajectory", "gains", "nominal", "mean",
            "p90", "worst"}]`` (m) on :attr:`n_heldout` fresh plants; None otherwise.
        n_validation: Validation plants of the pick.
        n_heldout: Plants of the held-out report.
        effort: The scale on the presets' counts.
        tune_s: Wall seconds of the jobs (compilation included).
        wall_s: Wall seconds of the whole call.
        status: How the run ended (:class:`pneujax.status.RESULTS`): ``interrupted`` after a
            Ctrl-C, else the last job's status that was not ``successful`` (e.g.
            ``time_budget``), else ``successful``.
        background: The background builder (:class:`pneujax.programs.Prefetch`, its
            ``errors`` kept) when ``background_compile`` was on, else None. Stopped, unless
            it still builds ``prefetch_extra``'s programs (then ``stop()`` it when those are
            used).
        notes: What a ``time_budget`` left out, one line each: a job's
            :attr:`tuning.TuneResult.note` (``"budget spent building: ..."``), and
            :data:`POST_NOTE` when the pick and the held-out report were not built in time
            (``gains`` is then the ``w = 1`` searches' own, ``front`` and ``heldout`` None).
    """

    controllers: tuple
    trajectories: tuple
    params: PlantParams
    configs: dict
    jobs: dict
    gains: dict
    front: list | None
    heldout: list | None
    n_validation: int
    n_heldout: int
    effort: float
    tune_s: float
    wall_s: float
    status: RESULTS
    background: object = None
    notes: tuple = ()

    @property
    def results(self) -> dict:
        """``{controller: TuneResult}`` of the ``w = 1`` searches that ran (the per-controller
        tables, histories and plots)."""
        return {c: r for (c, w), r in self.jobs.items() if w == 1.0}

    @property
    def picks(self) -> dict:
        """``{controller: {trajectory: gains}}``: the per-trajectory gains of :attr:`gains`."""
        return {c: g["per_trajectory"] for c, g in self.gains.items()}


def plan_robust(
    controllers=DEFAULT_CONTROLLERS,
    trajectories=THESIS_TRAJECTORIES,
    *,
    params: PlantParams | None = None,
    robust: bool = True,
    mode: str = "both",
    effort: float = DEFAULT_EFFORT,
    configs: dict | None = None,
    front_weights=DEFAULT_FRONT,
    constraint_weight: float | None = None,
    constraint_margin: float = TuneConfig.constraint_margin,
    n_validation: int | None = None,
    n_heldout: int = DEFAULT_HELDOUT,
    nominal_gains: dict | None = None,
    time_budget: float | None = None,
    **overrides,
) -> RobustPlan:
    """Check the inputs of :func:`tune_robust` and decide its jobs (arguments: there).

    Raises:
        ValueError: a bad input, named (an unknown controller or trajectory, a mode, a count,
            a front weight, a constraint, an ``effort`` that is not > 0, ...).
    """
    from .front import DEFAULT_VALIDATION, check_weights
    from .robust import nominal_plant

    controllers = tuple(controllers)
    if not controllers:
        raise ValueError("at least one controller is needed")
    if len(set(controllers)) != len(controllers):
        raise ValueError(f"a controller is listed twice: {list(controllers)}")
    trajectories = tuple(get_reference(t).name for t in trajectories)
    if not trajectories:
        raise ValueError("at least one trajectory is needed")
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; valid: {list(MODES)}")
    constrained = {}
    if configs is None:
        # an effort above 1 is split between the w = 1 and the constrained jobs where there is
        # a constrained job; a run without one gives it all to its w = 1 jobs
        has_constrained = robust and (constraint_weight is None or constraint_weight > 0)
        split = {
            c: effort_split(c, effort) if has_constrained else (effort, {}) for c in controllers
        }
        configs = {
            c: dataclasses.replace(preset(c, robust=robust, effort=split[c][0]), **overrides)
            for c in controllers
        }
        # the constrained jobs' own preset changes and counts, where the caller set none of
        # those fields
        constrained = {
            c: {
                k: v
                for k, v in {**constrained_overrides(c), **split[c][1]}.items()
                if k not in overrides
            }
            for c in controllers
        }
    else:
        if effort != DEFAULT_EFFORT or overrides:
            raise ValueError("effort and TuneConfig overrides apply to the presets, not configs=")
        if set(configs) != set(controllers):
            raise ValueError(f"configs= must have one TuneConfig per controller {controllers}")
        configs = {c: configs[c] for c in controllers}
    for cfg in configs.values():
        cfg.validate()
    if len({bool(cfg.ensemble) for cfg in configs.values()}) > 1:
        raise ValueError("the configs mix robust (ensemble > 0) and nominal (ensemble = 0) runs")
    is_robust = bool(next(iter(configs.values())).ensemble)
    front = tuple(sorted(set(check_weights(front_weights)) | {1.0}))
    if not is_robust:
        if front != (1.0,):
            raise ValueError(f"front_weights {list(front_weights)} need a robust run")
        if constraint_weight:
            raise ValueError(f"constraint_weight {constraint_weight} needs a robust run")
        constraint_weight = 0.0
    elif constraint_weight is None:
        constraint_weight = DEFAULT_CONSTRAINT_WEIGHT
    if not (constraint_weight >= 0 and constraint_weight < float("inf")):
        raise ValueError(f"constraint_weight must be a finite number >= 0, got {constraint_weight}")
    if not 0.0 <= constraint_margin < 1.0:
        raise ValueError(f"constraint_margin must be in [0, 1), got {constraint_margin}")
    n_validation = DEFAULT_VALIDATION if n_validation is None else n_validation
    for name, n in (("n_validation", n_validation), ("n_heldout", n_heldout)):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{name} must be a positive integer, got {n!r}")
    if time_budget is not None and not (0 < time_budget < float("inf")):
        raise ValueError(f"time_budget must be a positive number of seconds or None, got "
                         f"{time_budget!r}")  # fmt: skip
    constraint = (float(constraint_weight), float(constraint_margin))
    return RobustPlan(
        controllers=controllers,
        trajectories=trajectories,
        params=nominal_plant() if params is None else params,
        configs=configs,
        mode=mode,
        front_weights=front,
        constraint=constraint,
        n_validation=n_validation,
        n_heldout=n_heldout,
        nominal_gains=nominal_gains,
        time_budget=time_budget,
        effort=effort,
        jobs=tuple(plan_jobs(configs, mode, front, constraint, constrained)),
    )


def tune_robust(
    controllers=DEFAULT_CONTROLLERS,
    trajectories=THESIS_TRAJECTORIES,
    *,
    params: PlantParams | None = None,
    robust: bool = True,
    mode: str = "both",
    effort: float = DEFAULT_EFFORT,
    configs: dict | None = None,
    front_weights=DEFAULT_FRONT,
    constraint_weight: float | None = None,
    constraint_margin: float = TuneConfig.constraint_margin,
    n_validation: int | None = None,
    n_heldout: int = DEFAULT_HELDOUT,
    nominal_gains: dict | None = None,
    time_budget: float | None = None,
    checkpoint_dir=None,
    resume: bool | dict = False,
    progress: Callable | None = None,
    background_compile: bool = True,
    **overrides,
) -> RobustResult:
    """Tune ``controllers`` on ``trajectories`` as ``pneujax autotune`` does (module docstring).

    Args:
        controllers: Controller names (default pid, smc, npid; any name :func:`tuning.preset`
            knows, extended ones included).
        trajectories: Trajectory names (default: the thesis' six; a registered
            :class:`pneujax.Reference` by its name).
        params: The nominal plant (default :func:`tuning.robust.nominal_plant`, the test bed).
        robust: Tune over the presets' plant ensemble (True, the default) or the nominal plant
            alone (False: no front, pick nor held-out report).
        mode: Gain sets of the ``w = 1`` searches: ``"per_trajectory"``, ``"shared"`` or
            ``"both"``.
        effort: Scale on the presets' counts (CMA-ES generations, gradient steps, explore
            points; :func:`tuning.presets.scale_counts`); no shape changes, so no new program.
            Above 1, in a run with a constrained search, it is split between the ``w = 1`` and
            the constrained jobs (:func:`tuning.presets.effort_split`).
        configs: ``{controller: TuneConfig}`` used as they are, instead of the presets (then
            neither ``effort`` nor ``overrides``, nor the constrained jobs' preset changes).
            Without it, each constrained job is its preset with
            :func:`tuning.presets.constrained_overrides` (the fields ``overrides`` leaves
            unset).
        front_weights: Front weights in ``[0, 1]`` (1 is always added): each ``w < 1`` one
            more tuning per controller (:mod:`tuning.front`).
        constraint_weight: ``μ`` of the constrained search (robust runs; default
            :data:`tuning.jobs.DEFAULT_CONSTRAINT_WEIGHT`; 0: none).
        constraint_margin: Its caps at ``1 − margin`` of the thesis' numbers, in ``[0, 1)``.
        n_validation: Validation plants of the pick (default
            :data:`tuning.front.DEFAULT_VALIDATION`).
        n_heldout: Plants of the held-out report.
        nominal_gains: ``{controller: {trajectory: gains}}`` of a nominal run, added to the
            held-out report.
        time_budget: Optional wall-clock cap, s, on the whole call (machine-dependent; None:
            the run stops by its counts). Compilation counts in it: the call returns within
            about ``time_budget`` + 1 s, whatever is built by then. It keeps
            :data:`WRITE_RESERVE` for the writers; a robust run then keeps what its pick and
            held-out report need (run once on stand-in gains to compile and time them,
            :func:`_post_reserve`, waited for at most until the writers' share: when they are
            not built by then, no pick is made and ``gains`` holds the ``w = 1`` searches'
            gains); the rest is shared equally by the jobs still to run, each of which uses
            its share (:func:`tuning.autotune`'s open-ended gradient phase) and says in its
            ``note`` what it could not build in time (:attr:`RobustResult.notes`).
        checkpoint_dir: Folder of the per-job checkpoints (written after every step; None:
            none). In a ``jax.distributed`` run give it in one process only.
        resume: True: continue every job from its checkpoint in ``checkpoint_dir``
            (:func:`tuning.jobs.load_checkpoints`); or ``{job key: TuneState}``.
        progress: ``progress(job, record, seconds)`` after every step of every job
            (:class:`tuning.jobs.Job`, the history record, seconds since the job started), and
            ``progress(job, None, seconds)`` when the job ends.
        background_compile: Build the later jobs', the pick's and the held-out report's
            programs on a background thread while the first jobs run (module docstring; on
            one device of one process only); no result depends on it.
        **overrides: :class:`TuneConfig` fields set on every controller's preset (``seed=1``,
            ``ensemble=16``, ``risk="worst"``, ``method="gradient"``, ``steps=10``, ...); they
            win over ``effort``.

    Returns:
        :class:`RobustResult`.

    Raises:
        ValueError: bad input (:func:`plan_robust`); FileNotFoundError or
            :class:`tuning.checkpoint.CheckpointError` for ``resume=True`` without a usable
            checkpoint.
    """
    plan = plan_robust(
        controllers, trajectories, params=params, robust=robust, mode=mode, effort=effort,
        configs=configs, front_weights=front_weights, constraint_weight=constraint_weight,
        constraint_margin=constraint_margin, n_validation=n_validation, n_heldout=n_heldout,
        nominal_gains=nominal_gains, time_budget=time_budget, **overrides,
    )  # fmt: skip
    return run_plan(plan, checkpoint_dir=checkpoint_dir, resume=resume, progress=progress,
                    background_compile=background_compile)  # fmt: skip


def run_plan(plan: RobustPlan, checkpoint_dir=None, resume: bool | dict = False,
             progress: Callable | None = None, background_compile: bool = True,
             prefetch_extra=()) -> RobustResult:  # fmt: skip
    """Run ``plan`` (:func:`plan_robust`): the jobs, then (robust runs, if any ``w = 1``
    search ran) the pick and the held-out report. Arguments as :func:`tune_robust`'s;
    ``prefetch_extra``: more items for the background builder after the run's own (e.g. the
    command's figures; :func:`pneujax.programs.prefetch`)."""
    t_call = time.perf_counter()
    if resume is True:
        if checkpoint_dir is None:
            raise ValueError("resume=True needs a checkpoint_dir")
        from .jobs import load_checkpoints

        resume = load_checkpoints(plan.jobs, plan.trajectories, plan.params, checkpoint_dir)
    ahead = None
    if background_compile and _one_device():
        from pneujax import programs

        ahead = programs.prefetch(prefetch_items(plan) + list(prefetch_extra), BUILDERS)
    notes, post = [], True
    try:
        budget = end = None
        if plan.time_budget is not None:
            end = t_call + plan.time_budget - WRITE_RESERVE
            reserve = 0.0
            if plan.robust:
                reserve = _budgeted_post_reserve(plan, end)
                post = reserve is not None
                if not post:
                    notes.append(POST_NOTE)
            budget = end - time.perf_counter() - (reserve or 0.0)
        jobs, status = _run_jobs(plan, checkpoint_dir, resume or {}, progress, budget, ahead)
        tune_s = time.perf_counter() - t_call
        results = {c: r for (c, w), r in jobs.items() if w == 1.0}
        notes += [f"{c} (w = {w}): {r.note}" for (c, w), r in jobs.items() if r.note]
        if post and end is not None and plan.robust and time.perf_counter() + reserve > end:
            # the jobs ran late (a cold w = 1 search may compile past its share): the pick and
            # report, which take about ``reserve`` s, would end past the budget
            post = False
            notes.append(POST_NOTE)
        if post:
            front, held, picks = _pick_and_report(plan, jobs, results)
        else:  # the w = 1 searches' own gains
            front, held, picks = None, None, {c: r.per_trajectory for c, r in results.items()}
        if notes and status == RESULTS.successful:
            status = RESULTS.time_budget
    except BaseException:
        if ahead is not None:  # start no more builds (one in progress ends on its own)
            ahead.stop(timeout=0.0)
        raise
    if ahead is not None and not prefetch_extra:  # nothing left that it builds for
        ahead.stop(timeout=0.0)
    if plan.time_budget is not None:  # what the budget gave up on: no more builds
        from pneujax import programs

        programs.stop_background()
    return RobustResult(
        controllers=plan.controllers,
        trajectories=plan.trajectories,
        params=plan.params,
        configs=plan.configs,
        jobs=jobs,
        gains={c: {"per_trajectory": picks[c], "shared": r.shared} for c, r in results.items()},
        front=front,
        heldout=held,
        n_validation=plan.n_validation,
        n_heldout=plan.n_heldout,
        effort=plan.effort,
        tune_s=tune_s,
        wall_s=time.perf_counter() - t_call,
        status=status,
        background=ahead,
        notes=tuple(notes),
    )


def _pick_and_report(plan: RobustPlan, jobs: dict, results: dict):
    """``(front rows, held-out rows, picks)`` of a run's jobs: the pick and the held-out report
    for a robust run (None, None and the ``w = 1`` gains otherwise)."""
    front = held = None
    picks = {c: r.per_trajectory for c, r in results.items()}
    if plan.robust and results:  # collective computations on sharded ensembles
        from .candidates import pick_all
        from .jobs import CONSTRAINED

        extra = {
            c: {w: r for (c2, w), r in jobs.items() if c2 == c and w != CONSTRAINED and w < 1.0}
            for c in results
        }
        constrained = {c: jobs[c, CONSTRAINED] for c in results if (c, CONSTRAINED) in jobs}
        front, picks = pick_all(
            results, extra, plan.trajectories, plan.configs, plan.params, plan.n_validation,
            constrained=constrained,
        )  # fmt: skip
        held = heldout_rows(plan, results, picks)
    return front, held, picks


def _one_device() -> bool:
    """True on one device of one process, where the background builder runs: its placeholder
    outputs are unsharded, so on a sharded ensemble they would key other programs than the
    run's."""
    import jax

    return jax.process_count() == 1 and jax.device_count() == 1


def prefetch_items(plan: RobustPlan) -> list:
    """The background builder's items for ``plan``, in the order the run needs them: each
    job's search (:func:`tuning.jobs.warm_job`), then the pick and the held-out report
    (:func:`_warm_post`); a budgeted robust run needs the pick and the report first (it
    measures them before the jobs, :func:`_post_reserve`). Each is a callable for
    :func:`pneujax.programs.prefetch`; job ``i``'s is item ``i + _post_first(plan)``."""
    from functools import partial

    from .jobs import warm_job

    items = [partial(warm_job, job, plan.trajectories, plan.params) for job in plan.jobs]
    if plan.robust:
        post = partial(_warm_post, plan)
        items = [post, *items] if _post_first(plan) else [*items, post]
    return items


def _post_first(plan: RobustPlan) -> int:
    """1 if the background builder walks the pick and the report before the jobs (a budgeted
    robust run), else 0."""
    return int(plan.robust and plan.time_budget is not None)


def _stand_ins(plan: RobustPlan):
    """``(jobs, w = 1 results)`` of stand-in results, every job's gains the thesis': the same
    candidates, and so the same programs, as the run's pick and held-out report."""
    import types

    from pneujax.controllers import reference_gains

    def stand_in(c):
        gains = {t: reference_gains(c, t) for t in plan.trajectories}
        return types.SimpleNamespace(per_trajectory=gains, shared=None, fields=None)

    jobs = {job.key: stand_in(job.controller) for job in plan.jobs}
    return jobs, {c: r for (c, w), r in jobs.items() if w == 1.0}


def _warm_post(plan: RobustPlan) -> None:
    """The pick and the held-out report of ``plan`` on stand-in results
    (:func:`_stand_ins`): inside :func:`pneujax.programs.building`, builds their programs."""
    jobs, results = _stand_ins(plan)
    _pick_and_report(plan, jobs, results)


def _post_reserve(plan: RobustPlan) -> float:
    """Seconds a budgeted robust run keeps for its pick and held-out report: they are run once
    before the jobs on stand-in results (every job's gains the thesis', so the same candidates
    and programs as the run's), which compiles their programs inside the budget, then timed
    on a second run; the reserve is twice that, plus 0.5 s for the writers."""
    jobs, results = _stand_ins(plan)
    _pick_and_report(plan, jobs, results)
    t0 = time.perf_counter()
    _pick_and_report(plan, jobs, results)
    return 2.0 * (time.perf_counter() - t0) + 0.5


WRITE_RESERVE = 1.0
"""Seconds a budgeted run keeps at the end of its budget for its writers (``gains.json``, the
tables, the histories; the command decides on its figures by what is left,
:mod:`pneujax.cli.autotune`)."""

POST_NOTE = ("budget spent building: the pick and the held-out report were not built in time; "
             "gains.json holds the w = 1 searches' gains")  # fmt: skip


def _budgeted_post_reserve(plan: RobustPlan, end: float) -> float | None:
    """:func:`_post_reserve` on a daemon thread that a budgeted run stops waiting for at
    ``end`` (a ``time.perf_counter()`` value; in a ``jax.distributed`` run it is always waited
    for): its seconds, or None when its programs (the forward metrics programs at the report's
    substeps, which the ``w = 1`` searches' reports use too) were not built by then. Its builds
    then go on (daemon threads), and the searches find what they have built."""
    import jax

    from .autotune import _Warming

    job = _Warming(lambda: _post_reserve(plan))
    if not job.wait(float("inf") if jax.process_count() > 1 else end):
        return None
    return job.result()


def _run_jobs(plan: RobustPlan, checkpoint_dir, resume: dict, progress,
              budget: float | None = None, ahead=None, clock=time.perf_counter,
              search=None) -> tuple[dict, RESULTS]:  # fmt: skip
    """Tune the jobs in turn (``budget`` s, if given, shared equally by the jobs still to run:
    ``time_budget`` less what was spent and kept before them). A Ctrl-C keeps the jobs done and
    the best so far of the one in progress, and runs no more. Returns ``({(controller, w):
    TuneResult}, overall status)``.

    With a budget and a background builder (``ahead``, :func:`pneujax.programs.prefetch` of
    :func:`prefetch_items`), a job after the ``w = 1`` ones (a front weight, the constrained
    search) starts only once its programs are built, waiting for them at most its share:
    compilation counts in the budget, and such a job whose programs are not built within its
    share is not started (it would compile past the budget), nor are the ones after it (their
    programs come later); the status is then ``time_budget``. The ``w = 1`` searches always
    run (they make ``gains.json``; a cold one may compile past its share).
    ``clock`` and ``search`` (:func:`tuning.autotune`) are injectable for tests."""
    if search is None:
        from .autotune import autotune as search

    results, status = {}, RESULTS.successful
    t_all, n = clock(), len(plan.jobs)
    for i, job in enumerate(plan.jobs):
        cfg = job.config
        if budget is not None:
            left = budget - (clock() - t_all)
            if ahead is not None and job.weight != 1.0:  # a w = 1 job always runs
                if left <= 0 or not ahead.wait(i + _post_first(plan), left / (n - i)):
                    return results, RESULTS.time_budget
                left = budget - (clock() - t_all)
            cfg = dataclasses.replace(cfg, time_budget=max(left, 1e-3) / (n - i))
        t0 = time.perf_counter()
        show, keep = _callbacks(plan, job, checkpoint_dir, progress, t0)
        try:
            res = search(
                job.controller, plan.trajectories, mode=job.mode, config=cfg, params=plan.params,
                resume=resume.get(job.key), callback=show, on_state=keep,
            )  # fmt: skip
        except KeyboardInterrupt:  # outside the search (e.g. while compiling): nothing to keep
            return results, RESULTS.interrupted
        finally:
            if progress is not None:
                progress(job, None, time.perf_counter() - t0)
        results[job.key] = res
        if res.status == RESULTS.interrupted:
            return results, res.status
        if res.status != RESULTS.successful:
            status = res.status
    return results, status


def _callbacks(plan: RobustPlan, job: Job, checkpoint_dir, progress, t0: float):
    """``(callback, on_state)`` of :func:`tuning.autotune` for ``job``: the progress call, and
    the checkpoint written after every step (None each where not asked for)."""
    show = keep = None
    if progress is not None:

        def show(rec):
            progress(job, rec, time.perf_counter() - t0)

    if checkpoint_dir is not None:
        from .checkpoint import save_state
        from .jobs import job_key

        path = Path(checkpoint_dir) / job.file_name
        key = job_key(job, plan.trajectories, plan.params)

        def keep(state):
            path.parent.mkdir(parents=True, exist_ok=True)
            save_state(path, state, key)

    return show, keep


def heldout_rows(plan: RobustPlan, results: dict, picks: dict | None = None) -> list[dict]:
    """The held-out report's rows: per controller, trajectory and gain set (thesis, nominally
    tuned if ``plan.nominal_gains``, the ``w = 1`` search, the pick, the shared gains), RMSE
    (m) on the nominal plant and mean, p90 and worst over ``plan.n_heldout`` fresh plant draws
    around it (:data:`tuning.robust.HELDOUT_SEED_OFFSET`: never used while tuning nor for the
    pick)."""
    from pneujax.controllers import reference_gains

    from .objective import search_evaluator
    from .robust import HELDOUT_SEED_OFFSET, draw_ensemble, heldout_table

    rows = []
    for c, r in results.items():
        cfg = plan.configs[c]
        heldout = draw_ensemble(  # unsharded: data of the search's metrics program (chunks)
            plan.n_heldout, cfg.ensemble_seed + HELDOUT_SEED_OFFSET, cfg.uncertainty, plan.params,
            shard=False,
        )  # fmt: skip
        sets = {"thesis": {t: reference_gains(c, t) for t in plan.trajectories}}
        if plan.nominal_gains is not None:
            sets["tuned nominal"] = plan.nominal_gains[c]
        sets["tuned robust w=1"] = r.per_trajectory
        if picks is not None:
            sets["pick (gains.json)"] = picks[c]
        if r.shared is not None:
            sets["tuned robust shared"] = {t: r.shared for t in plan.trajectories}
        evaluator = search_evaluator(c, plan.trajectories, cfg, r.fields)
        rows += heldout_table(c, sets, plan.trajectories, heldout, plan.params,
                              duration=cfg.duration, evaluator=evaluator)  # fmt: skip
    return rows


__all__ = ["RobustPlan", "RobustResult", "plan_robust", "prefetch_items", "run_plan",
           "tune_robust"]  # fmt: skip
