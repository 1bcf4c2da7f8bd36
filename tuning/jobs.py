"""The jobs of a robust tuning run, their configs and their checkpoints (:mod:`tuning.product`).

A run of :func:`tuning.tune_robust` (what ``pneujax autotune`` runs) is a list of **jobs**, each
one call of :func:`tuning.autotune` (the single search) on every trajectory of one controller:

1. each controller's risk-only search (``w = 1``, in the run's mode);
2. then, per controller, each other front weight ``w < 1`` of ``front_weights``
   (:mod:`tuning.front`, per-trajectory mode);
3. then, in a robust run with ``constraint_weight > 0``, each controller's constrained search
   (weight :data:`CONSTRAINED`, per-trajectory mode, the whole run).

Each job is checkpointed in its own file (:meth:`Job.file_name`) under its own key
(:func:`checkpoint_key`: the problem and every setting of its search), so a resumed run
continues each job where it stopped, and a checkpoint of another problem is refused.

:func:`warm_job` walks a job's set-up and one step of each of its phases inside
:func:`pneujax.programs.building`, which builds the programs the job will call without running
any of them: :func:`tuning.product.run_plan` does that for the later jobs on a background thread
(:func:`pneujax.programs.prefetch`) while the first ones search.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pneujax._pytree import fields_of

from .autotune import TuneConfig

CONSTRAINED = "constrained"
"""The job kind (in place of a front weight) of the constrained search."""
DEFAULT_FRONT = (1.0,)
"""Front weights of a robust run (``--front-weights``). By default only the risk-only search
runs (w = 1), and the front is its gains, the thesis' gains and the points between them
(:data:`tuning.candidates.SEGMENT`): each extra weight is one more whole tuning of every
controller, which would take the default command past its 3 minutes on a 2-core CPU.
``(0.25, 0.5, 1.0)`` tunes a fuller front."""
DEFAULT_CONSTRAINT_WEIGHT = 10.0
"""``μ`` of a robust run's constrained search (``--constraint-weight``,
:attr:`tuning.autotune.TuneConfig.constraint_weight`). An exact penalty needs ``μ`` above the
constraints' Lagrange multipliers, the risk ratio gained per unit of relative nominal excess;
the w = 1 search traded 1.2-4x the thesis' nominal RMSE for its risk, well under 1 per unit.
Not tuned by a measurement."""
CHECKPOINT_SUFFIX = ".npz"
"""File suffix of the per-job checkpoints."""


@dataclasses.dataclass(frozen=True)
class Job:
    """One search of a run: ``controller`` at front weight ``weight``.

    Attributes:
        controller: Controller name.
        weight: ``1.0`` (the risk-only search), a front weight in ``[0, 1)``, or
            :data:`CONSTRAINED`.
        mode: ``"per_trajectory"``, ``"shared"`` or ``"both"`` (every job but ``w = 1`` is
            per-trajectory: a front point is picked per trajectory).
        config: The job's :class:`~tuning.autotune.TuneConfig` (without the run's time cap).
    """

    controller: str
    weight: float | str
    mode: str
    config: TuneConfig

    @property
    def key(self) -> tuple:
        """``(controller, weight)``: the job's key in :attr:`tuning.product.RobustResult.jobs`."""
        return (self.controller, self.weight)

    @property
    def name(self) -> str:
        """The checkpoint's stem: ``pid``, ``pid_w0.5``, ``pid_constrained``."""
        if self.weight == CONSTRAINED:
            return f"{self.controller}_{CONSTRAINED}"
        return self.controller if self.weight == 1.0 else f"{self.controller}_w{self.weight:g}"

    @property
    def file_name(self) -> str:
        return f"{self.name}{CHECKPOINT_SUFFIX}"

    @property
    def label(self) -> str:
        """How the progress lines name it: ``pid``, ``pid front w=0.5``, ``pid constrained``."""
        c, w = self.controller, self.weight
        return c if w == 1.0 else (f"{c} {w}" if w == CONSTRAINED else f"{c} front w={w:g}")


def job_config(config: TuneConfig, weight, constraint: tuple,
               overrides: dict | None = None) -> TuneConfig:  # fmt: skip
    """The config of the job at ``weight`` from the controller's ``config``; ``constraint`` is
    ``(μ, margin)`` of the constrained search. The constrained search tunes the whole run
    (``tune_duration`` None), not the preset's 10 s prefix: its caps are judged by the pick on
    the whole run, and on a prefix a point inside them was measured 7–9 % over them on the
    whole run (NPID y_d1, y_d2 of a default run), which the pick then rejected.
    ``overrides``: more :class:`TuneConfig` changes of the constrained job
    (:func:`tuning.presets.constrained_overrides`: the NPID's holds its chatter by the cap
    alone), applied last; ignored for the other jobs."""
    if weight == CONSTRAINED:
        mu, margin = constraint
        changes = dict(constraint_weight=mu, constraint_margin=margin, tune_duration=None)
        return dataclasses.replace(config, **{**changes, **(overrides or {})})
    return config if weight == 1.0 else dataclasses.replace(config, front_weight=weight)


def plan_jobs(configs: dict, mode: str, front_weights=DEFAULT_FRONT,
              constraint: tuple = (0.0, TuneConfig.constraint_margin),
              constrained: dict | None = None) -> list[Job]:  # fmt: skip
    """The jobs, in the order they run (module docstring): ``configs`` is ``{controller:
    TuneConfig}`` (in order), ``constraint`` ``(μ, margin)`` (μ = 0, or a nominal run: no
    constrained search), ``constrained`` ``{controller: overrides}`` of the constrained jobs
    (:func:`job_config`; a controller not in it: none)."""
    robust = any(cfg.ensemble for cfg in configs.values())
    weights = [(c, w) for c in configs for w in front_weights if w < 1.0]
    if robust and constraint[0] > 0:
        weights += [(c, CONSTRAINED) for c in configs]
    weights = [(c, 1.0) for c in configs] + weights
    return [
        Job(
            c,
            w,
            mode if w == 1.0 else "per_trajectory",
            job_config(configs[c], w, constraint, (constrained or {}).get(c)),
        )
        for c, w in weights
    ]


def checkpoint_key(controller: str, trajectories, mode: str, config: TuneConfig,
                   plant=None) -> dict:  # fmt: skip
    """What a checkpoint must match to be resumed: the problem and every setting of the search
    (the optional time cap and how it applies aside)."""
    clock = ("time_budget", "budget_caps_only")
    cfg = {k: v for k, v in dataclasses.asdict(config).items() if k not in clock}
    if cfg["uncertainty"] is not None:
        cfg["uncertainty"] = sorted(cfg["uncertainty"].items())
    return {
        "plant": None if plant is None else {k: float(v) for k, v in fields_of(plant)},
        "controller": controller,
        "trajectories": list(trajectories),
        "mode": mode,
        "config": cfg,
    }


def job_key(job: Job, trajectories, plant=None) -> dict:
    """:func:`checkpoint_key` of ``job``."""
    return checkpoint_key(job.controller, trajectories, job.mode, job.config, plant)


def warm_job(job: Job, trajectories, params=None) -> None:
    """Walk ``job``'s search as :func:`tuning.autotune` would run it, one step of each phase
    (the gradient phase's reseeding evaluation too) and the final report, calling each
    program it needs. Meant for :func:`pneujax.programs.building` (then it builds those
    programs and runs none; every value it sees is a placeholder), where it changes nothing a
    run computes: no shared state is written, and CMA-ES is not stepped (pycma seeds numpy's
    global generator, which the run's own CMA-ES draws from), only its population evaluated.
    ``params``: the run's nominal plant (None: :func:`tuning.robust.nominal_plant`)."""
    import numpy as np

    from pneujax.controllers import get_controller

    from .autotune import build_phases
    from .phases import CMAES, Gradient
    from .robust import draw_ensemble, nominal_plant
    from .space import make_space

    cfg, trajectories = job.config, tuple(trajectories)
    space = make_space(get_controller(job.controller).name, trajectories, cfg.band)
    ensemble = None
    if cfg.ensemble:
        params = nominal_plant() if params is None else params
        ensemble = draw_ensemble(cfg.ensemble, cfg.ensemble_seed, cfg.uncertainty, params)
    phases, final = build_phases(space, trajectories, job.mode, cfg, params, ensemble)
    prev = None
    for ph in phases:
        s = ph.init(prev)
        if isinstance(ph, CMAES):
            lay = ph.pop.layout
            ph.pop.exact_loss(np.zeros((lay.n_members, ph.pop.space.size)))
        else:
            s, _ = ph.step(s)  # the gradient's: its one steps program (restarts inside it)
        if isinstance(ph, Gradient):
            if ph.reseed_step > 0:
                ph.problem.cross_rmse(np.zeros((1, ph.problem.space.size)))
            s = ph.finish(s)
        prev = ph.best(s)
    final.report_metrics(np.asarray(prev[0]), cfg.report_substeps)


def load_checkpoints(jobs: list[Job], trajectories, plant, folder) -> dict:
    """The checkpoints in ``folder``: ``{job.key: TuneState}``, one per job that had started
    (the jobs after an interrupted one start afresh).

    Raises:
        FileNotFoundError: no job has a checkpoint in ``folder``.
        tuning.checkpoint.CheckpointError: a checkpoint is unreadable or of another problem
            (one line naming the file).
    """
    from .autotune import state_template
    from .checkpoint import load_state

    folder, trajectories, resume = Path(folder), list(trajectories), {}
    for job in jobs:
        path = folder / job.file_name
        if path.is_file():
            template = state_template(job.controller, trajectories, job.mode, job.config)
            resume[job.key] = load_state(path, job_key(job, trajectories, plant), template)
    if not resume:
        raise FileNotFoundError(f"no checkpoint in {str(folder)!r}")
    return resume
