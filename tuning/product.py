"""The whole robust product in one call: what ``pneujax autotune`` runs, from Python.

:func:`tune_robust` tunes several controllers on several trajectories and returns one
:class:`RobustResult`:

1. **the jobs** (:mod:`tuning.jobs`), each one :func:`tuning.autotune` (the single search):
   every controller's risk-only search (``w = 1``), its other front weights, and its
   constrained search; checkpointed per job (``checkpoint_dir``) and resumable (``resume``),
   ``time_budget`` (optional, on the whole call) shared by the jobs still to run (the budget
   plan, :func:`_run_jobs`), less what the pick and the held-out report are measured to need;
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
order the run will need them (:func:`pneujax.programs.prefetch` of :func:`prefetch_items`:
:func:`tuning.jobs.warm_job` and :func:`_warm_post`; under a budget every ``w = 1`` job's metrics
program first), so that their XLA compilations use a core the search leaves idle. It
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
            held-out report need (run on stand-in gains beside the jobs to compile and time
            them, :class:`_PostReserve`; when they are not measured by the end of the jobs,
            or do not fit in what is left, no pick is made and ``gains`` holds the ``w = 1``
            searches' gains); the rest is shared by the jobs still to run by the budget plan
            (:func:`_run_jobs`: the ``w = 1`` jobs' programs first, the later jobs dropped
            first under a tight cold budget), each job uses its share
            (:func:`tuning.autotune`'s open-ended phases) and says in its ``note`` what it
            could not build in time, and a job not run says so (:attr:`RobustResult.notes`).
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
    ahead = pace = None
    if background_compile and _one_device():
        from pneujax import programs

        items = prefetch_items(plan)
        pace = _Pace(time.perf_counter(), items, _post_item(plan))
        ahead = programs.prefetch(pace.items + list(prefetch_extra), BUILDERS)
    notes, post, skipped = [], True, []
    try:
        budget = end = reserve = None
        if plan.time_budget is not None:
            end = t_call + plan.time_budget - WRITE_RESERVE
            if plan.robust:
                reserve = _PostReserve(plan, end, ahead, pace, _post_item(plan))
            budget = end - time.perf_counter()
        jobs, status = _run_jobs(plan, checkpoint_dir, resume or {}, progress, budget, ahead,
                                 reserve=reserve, pace=pace, skipped=skipped)  # fmt: skip
        tune_s = time.perf_counter() - t_call
        results = {c: r for (c, w), r in jobs.items() if w == 1.0}
        job_notes = [f"{c} (w = {w}): {r.note}" for (c, w), r in jobs.items() if r.note]
        if reserve is not None:
            # the pick and report take about ``kept`` s (None: not measured by the end: their
            # programs were not built in time); the jobs may have run late (a cold w = 1
            # search may compile past its share)
            kept = reserve.measured(end)
            post = kept is not None and time.perf_counter() + kept <= end
            if not post:
                notes.append(POST_NOTE)
        notes += job_notes + skipped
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
    """The background builder's items for ``plan``, in the order the run needs them, each a
    callable for :func:`pneujax.programs.prefetch`:

    - without a ``time_budget``: each job's search (:func:`tuning.jobs.warm_job`), then the
      pick and the held-out report (:func:`_warm_post`; robust runs);
    - with one (the budget plan, :func:`_run_jobs`): first every ``w = 1`` job's forward
      metrics program (:func:`tuning.jobs.warm_metrics`), which its search needs first and
      the pick and the report use too, so that every controller can search (CMA-ES needs
      nothing else) before any steps program is built; then each ``w = 1`` job's whole walk
      (its gradient steps program); then the pick and the report; then the later jobs (front
      weights, the constrained searches), which a tight budget drops first.

    Job ``i``'s whole walk is item :func:`_job_item`; under a budget, ``w = 1`` job ``i``'s
    metrics program is item ``i``."""
    from functools import partial

    from .jobs import warm_job, warm_metrics

    walks = [partial(warm_job, job, plan.trajectories, plan.params) for job in plan.jobs]
    post = [partial(_warm_post, plan)] if plan.robust else []
    if plan.time_budget is None:
        return walks + post
    m = _n_first(plan)
    first = [partial(warm_metrics, job, plan.trajectories, plan.params) for job in plan.jobs[:m]]
    return first + walks[:m] + post + walks[m:]


def _n_first(plan: RobustPlan) -> int:
    """How many ``w = 1`` jobs ``plan`` has (they come first, :func:`tuning.jobs.plan_jobs`)."""
    return sum(job.weight == 1.0 for job in plan.jobs)


def _job_item(plan: RobustPlan, i: int) -> int:
    """The index of job ``i``'s whole walk among :func:`prefetch_items`."""
    if plan.time_budget is None:
        return i
    m = _n_first(plan)
    return m + i if i < m else 2 * m + int(plan.robust) + (i - m)


def _post_item(plan: RobustPlan) -> int | None:
    """The index of the pick's and report's item among :func:`prefetch_items` (None: not a
    robust run)."""
    if not plan.robust:
        return None
    return len(plan.jobs) if plan.time_budget is None else 2 * _n_first(plan)


class _Pace:
    """The background builder's items (``items``), each stamped when its walk starts and ends,
    and the builder's pace measured from those stamps (:meth:`eta`). The item at ``free`` (the
    pick and the report, whose programs are the jobs' metrics programs) costs nothing in it;
    ``workers``: the builder's threads (:data:`BUILDERS`)."""

    def __init__(self, t0: float, items, free: int | None = None, workers: int = BUILDERS):
        from functools import partial

        self.t0, self.free, self.workers = t0, free, max(1, int(workers))
        self.started, self.done = {}, {}
        self.items = [partial(self._walk, i, item) for i, item in enumerate(items)]

    def _walk(self, i: int, item) -> None:
        self.started[i] = time.perf_counter()
        item()
        self.done[i] = time.perf_counter()

    def eta(self, index: int, now: float, alone: bool = False) -> float:
        """When items ``0 … index`` (``alone``: item ``index``) will have been walked (a
        ``time.perf_counter()`` value): ``now`` if they were; else, with each item taking the
        mean time of those walked so far (``inf`` before any ended), the items in progress
        ending that long after they started (``now`` at the earliest) and those not started
        taken in order by the first thread free, when the last of them ends. Each item builds
        about one program (a job's metrics or steps program)."""
        import heapq

        todo = [i for i in range(index + 1) if i not in self.done]
        if not todo or (alone and index in self.done):
            return now
        took = [self.done[i] - self.started[i] for i in self.done if i != self.free]
        if not took:
            return float("inf")
        each = sum(took) / len(took)
        ends, threads = {}, []
        for i in todo:
            cost = 0.0 if i == self.free else each
            if i in self.started:
                ends[i] = max(self.started[i] + cost, now)
                threads.append(ends[i])
        threads += [now] * max(self.workers - len(threads), 0)
        heapq.heapify(threads)
        for i in todo:
            if i not in self.started:
                ends[i] = heapq.heappop(threads) + (0.0 if i == self.free else each)
                heapq.heappush(threads, ends[i])
        return ends[index] if alone else max(ends.values())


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


def _post_reserve(plan: RobustPlan, built: bool = False) -> float:
    """Seconds a budgeted robust run keeps for its pick and held-out report: they are run on
    stand-in results (every job's gains the thesis', so the same candidates and programs as
    the run's), once to compile their programs inside the budget (unless ``built``: the
    background builder has built them), then timed on a run; the reserve is twice that, plus
    0.5 s for the writers."""
    jobs, results = _stand_ins(plan)
    if not built:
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


POST_GUESS = 0.1
"""Share of what is left of a budgeted robust run that its jobs keep for the pick and the
held-out report while :class:`_PostReserve` has not measured them yet. A guess: measured,
they took 100 s warm for the three default controllers under a load of 6-8 on 2 cores (about
half that alone), so a 60 s budget never holds them and a 600 s one does."""


class _PostReserve:
    """What a budgeted robust run keeps for its pick and held-out report, measured on a daemon
    thread (a :class:`tuning.autotune._Warming`) that does not hold the jobs up.

    With a background builder (``ahead``, ``pace``: :func:`run_plan`'s) the thread waits until
    the builder has walked the pick's item (``item``: every ``w = 1`` job's programs and the
    pick's are built), then times one run of the pick and the report on stand-in results
    (:func:`_post_reserve`, ``built=True``): it runs on the core the builder leaves idle.
    Without one it compiles and times them itself (:func:`_post_reserve`). In a
    ``jax.distributed`` run it is measured before the jobs and always waited for (every
    process must run the pick's collectives in one order).

    Call it for the seconds the jobs keep now: the measurement once it is done and while it
    fits in what is left before ``end``, else 0 (the pick will not be made: its time goes to
    the jobs); 0 too while the builder's pace says the pick's programs will not be built by
    ``end`` (:meth:`_Pace.eta`, once it has a pace); else :data:`POST_GUESS` of what is
    left."""

    def __init__(self, plan: RobustPlan, end: float, ahead=None, pace=None, item=None):
        import jax

        from .autotune import _Warming

        self.end, self._pace, self._item = end, pace, item

        def measure():
            if ahead is None or item is None:
                return _post_reserve(plan)
            ahead.wait(item)
            return _post_reserve(plan, built=True) if ahead.walked(item) else None

        self._job = _Warming(measure)
        if jax.process_count() > 1:
            self._job.wait(float("inf"))

    def measured(self, end: float) -> float | None:
        """The measured seconds, waiting for them until ``end`` (a ``time.perf_counter()``
        value), or None when they were not measured by then (its builds go on, daemon
        threads)."""
        import jax

        if not self._job.wait(float("inf") if jax.process_count() > 1 else end):
            return None
        return self._job.result()

    def __call__(self) -> float:
        now = time.perf_counter()
        left = max(self.end - now, 0.0)
        got = self.measured(0.0)
        if got is not None:
            return got if got <= left else 0.0
        if self._pace is not None and self._item is not None:
            eta = self._pace.eta(self._item, now)  # inf: no pace yet (nothing walked)
            if self.end <= eta < float("inf"):
                return 0.0
        return POST_GUESS * left


W1_MIN_SHARE = 15.0
"""Seconds below which a ``w = 1`` job's share is not cut to make room for a later ``w = 1``
job, when the later jobs (front weights, constrained) are left out of the shares (a cold
budget, :func:`_sharers`): a share shorter than a job's set-up, one CMA-ES generation and its
report tunes nothing. A default job (six trajectories, 8 plants) gave its first CMA-ES
record 29 s after its call here under a load of 6-7 on 2 cores (18 s of CPU, with its steps
program compiling beside it); alone about half of that. A guess to measure alone."""

W1_FLOOR = 2.0
"""Seconds of the budget a ``w = 1`` job that waits for its metrics program leaves to each
``w = 1`` job after it (:func:`_run_jobs`)."""


def _run_jobs(plan: RobustPlan, checkpoint_dir, resume: dict, progress,
              budget: float | None = None, ahead=None, clock=time.perf_counter,
              search=None, reserve=None, pace=None,
              skipped: list | None = None) -> tuple[dict, RESULTS]:  # fmt: skip
    """Tune the jobs in turn. A Ctrl-C keeps the jobs done and the best so far of the one in
    progress, and runs no more. Returns ``({(controller, w): TuneResult}, overall status)``.

    The budget plan (``budget`` s, if given: ``time_budget`` less what was spent before the
    jobs; ``reserve()``, if given, the seconds still kept for the pick and the report,
    :class:`_PostReserve`). Each job's share is what is left divided equally among the jobs
    still to run; compilation counts in it. With a background builder (``ahead``,
    :func:`pneujax.programs.prefetch` of :func:`prefetch_items`; ``pace``, its
    :class:`_Pace`):

    - the ``w = 1`` jobs run as their forward metrics programs (the first program a search
      needs) come: the next to run is the first, in turn, whose program the builder has
      walked, waiting for one (the ``w = 1`` jobs could not use that time: their programs are
      building) until each of the others has :data:`W1_FLOOR` s left, then the first in
      turn; its share is counted from the end of that wait; the results keep the plan's
      order;
    - the later jobs (front weights, the constrained searches) count in a ``w = 1`` job's
      share only when their first one's programs are built, or would be by the time it would
      start at the builder's pace so far (:meth:`_Pace.eta`); otherwise the ``w = 1`` jobs
      share what is left among themselves (a tight cold budget drops the later jobs first),
      each later ``w = 1`` job counted only when its metrics program would be built by its
      turn, and at most one per :data:`W1_MIN_SHARE` s (:func:`_sharers`);
    - a ``w = 1`` hybrid whose steps program the pace puts after its CMA-ES deadline runs
      with ``hybrid_fraction`` :data:`COLD_HYBRID_FRACTION` (:func:`_steps_late`; its note
      says so), not resumed ones;
    - a later job starts only once its programs are built, waiting for them at most its
      share: such a job whose programs are not built within its share is not started (it
      would compile past the budget), nor are the ones after it (their programs come
      later); each says so in ``skipped`` (``"<controller> (w = <weight>): not run: ..."``
      lines) and the status is ``time_budget``.

    The ``w = 1`` searches always run (they make ``gains.json``; a cold one whose metrics
    program is not built within its share returns the start's gains and says so in its
    note). A job that ends early hands what it left on to the jobs after it.
    ``clock`` and ``search`` (:func:`tuning.autotune`) are injectable for tests."""
    if search is None:
        from .autotune import autotune as search

    results, status, late = {}, RESULTS.successful, False
    t_all, n, m = clock(), len(plan.jobs), _n_first(plan)
    kept = (lambda: 0.0) if reserve is None else reserve
    order = list(range(n))  # under a budget the w = 1 jobs run as their programs come

    def left():
        return budget - (clock() - t_all) - kept()

    def in_order(st):
        return {j.key: results[j.key] for j in plan.jobs if j.key in results}, st

    for p in range(n):
        i = order[p]
        after = None
        if budget is not None:
            if i < m and ahead is not None and plan.time_budget is not None:
                rest = order[p:m]  # its metrics program, or the first w = 1 one built
                until = clock() + left() - (len(rest) - 1) * W1_FLOOR
                i = _first_ready(rest, ahead, pace, clock, until)
                order[p:m] = [i] + [k for k in rest if k != i]
                after = order[p + 1 : m]
            elif i >= m and ahead is not None:
                k = n - p
                if left() <= 0 or not ahead.wait(_job_item(plan, i), left() / k):
                    if skipped is not None:
                        why = "its programs were not built within its share of the budget"
                        skipped += [f"{j.controller} (w = {j.weight}): not run: {why}"
                                    for j in plan.jobs[i:]]  # fmt: skip
                    return in_order(RESULTS.time_budget)
        job = plan.jobs[i]
        cfg = job.config
        if budget is not None:
            share = left() / _sharers(plan, i, ahead, pace, left(), clock(), after)
            cfg = dataclasses.replace(cfg, time_budget=max(share, 1e-3))
            late = job.key not in resume and _steps_late(plan, i, cfg, ahead, pace, clock())
            if late:
                cfg = dataclasses.replace(cfg, hybrid_fraction=COLD_HYBRID_FRACTION)
        t0 = time.perf_counter()
        show, keep = _callbacks(plan, job, checkpoint_dir, progress, t0)
        try:
            res = search(
                job.controller, plan.trajectories, mode=job.mode, config=cfg, params=plan.params,
                resume=resume.get(job.key), callback=show, on_state=keep,
            )  # fmt: skip
        except KeyboardInterrupt:  # outside the search (e.g. while compiling): nothing to keep
            return in_order(RESULTS.interrupted)
        finally:
            if progress is not None:
                progress(job, None, time.perf_counter() - t0)
        if budget is not None and late:
            res.note = "; ".join(filter(None, [res.note, COLD_NOTE]))
        results[job.key] = res
        if res.status == RESULTS.interrupted:
            return in_order(res.status)
        if res.status != RESULTS.successful:
            status = res.status
    return in_order(status)


POLL = 0.25
"""Seconds between looks at which ``w = 1`` job's metrics program the builder has walked
(:func:`_first_ready`)."""


def _first_ready(rest: list, ahead, pace, clock, until: float) -> int:
    """The first of ``rest`` (``w = 1`` job indices, in turn) whose metrics program (under a
    budget, item ``k``) the builder has walked (``pace.done``; without a pace, items ``0 …
    k``), waiting for one until ``until`` (a ``clock()`` value) or until the builder's walk of
    items ``0 … rest[0]`` ended, else ``rest[0]``: the builders build side by side, and the
    program that comes first serves its job first."""
    while True:
        for k in rest:
            if (k in pace.done) if pace is not None else ahead.walked(k):
                return k
        wait = until - clock()
        if wait <= 0 or ahead.wait(rest[0], min(wait, POLL)):
            return rest[0]  # the time is up, or the first's walk ended without it (stopped)


COLD_HYBRID_FRACTION = 0.9
"""``hybrid_fraction`` of a budgeted ``w = 1`` hybrid job whose gradient steps program the
builder's pace says will come after its CMA-ES deadline (:func:`_steps_late`): CMA-ES keeps
the time the gradient phase would have spent waiting, idle, for a program that comes too late
(the last 10 % stays the gradient's, should it come sooner)."""

COLD_NOTE = "CMA-ES kept the gradient's share (its steps program was not expected in time)"


def _steps_late(plan: RobustPlan, i: int, cfg, ahead, pace, now: float) -> bool:
    """Whether ``w = 1`` job ``i`` (a budgeted hybrid, on ``cfg``'s share) would wait, idle,
    for its gradient steps program: it is not built, and the builder's pace
    (:meth:`_Pace.eta` of the job's whole walk) puts it after the job's CMA-ES deadline (its
    ``hybrid_fraction`` of the share from ``now``)."""
    if plan.jobs[i].weight != 1.0 or cfg.method != "hybrid" or pace is None or ahead is None:
        return False
    if plan.time_budget is None or cfg.hybrid_fraction >= COLD_HYBRID_FRACTION:
        return False
    item = _job_item(plan, i)
    if ahead.walked(item):
        return False
    return pace.eta(item, now) > now + cfg.hybrid_fraction * cfg.time_budget


def _sharers(plan: RobustPlan, i: int, ahead, pace, left: float, now: float,
             after=None) -> int:  # fmt: skip
    """How many jobs share what is left at job ``i`` (:func:`_run_jobs`): all those still to
    run, but at a ``w = 1`` job with a background builder (``ahead``) and its pace (``pace``,
    :meth:`_Pace.eta`; None: count by what is built only), a later job only when its
    programs are built or would be by the time it would start: a later ``w = 1`` job by its
    metrics program (under a budget, item ``k``; it runs anyway, on what is left when its turn
    comes), the front and constrained jobs by the first one's whole walk. When those are left
    out, the ``w = 1`` jobs counted are at most one per :data:`W1_MIN_SHARE` s left (at
    least this one)."""
    n, m = len(plan.jobs), _n_first(plan)
    if i >= m or ahead is None:
        return n - i
    after = list(range(i + 1, m)) if after is None else list(after)
    w1 = 1 + len(after)
    if pace is not None and plan.time_budget is not None:
        share = left / w1  # they run as their programs come: in the order of their etas
        etas = sorted(pace.eta(k, now, alone=True) for k in after)
        w1 = 1 + sum(eta <= now + (q + 1) * share for q, eta in enumerate(etas))
    everyone = 1 + len(after) + (n - m)
    if m == n:
        return min(w1, max(1, int(left // W1_MIN_SHARE)))
    item = _job_item(plan, m)
    if ahead.walked(item):
        return everyone
    start = now + (1 + len(after)) * left / everyone  # when the first later job would start
    if pace is not None and pace.eta(item, now) <= start:
        return everyone
    return min(w1, max(1, int(left // W1_MIN_SHARE)))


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
