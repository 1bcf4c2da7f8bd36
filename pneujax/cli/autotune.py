"""``pneujax autotune``: tune the three controllers on the six trajectories, both modes.

By default the tuning is **robust**: over an ensemble of plants drawn around the nominal one
(``--preset test-bed``, the default, i.e. ``PlantParams.test_bed()``; ``--preset thesis``; or
``--plant FILE``; :mod:`tuning.robust`), by CMA-ES then gradient descent (:mod:`tuning.presets`),
and the tuned gains are checked on fresh plant draws (``robust_heldout.md``). ``--nominal`` tunes
that nominal plant alone, the tool's behaviour before robust tuning.

Writes into ``--out`` (default ``results/autotune``):

* ``gains.json`` — tuned gains (format of :mod:`pneujax.gains_io`; ``pneujax simulate --gains``
  and :func:`pneujax.gains_io.load_gains` read it);
* ``rmse.md`` and ``rmse.csv`` — RMSE per controller and trajectory: thesis gains in simulation,
  tuned per-trajectory, tuned shared, and the thesis' experimental Table 5.4, each labelled;
* ``history_<controller>.json`` and ``loss_curves.png`` — the optimisation history;
* ``tracking_<controller>.png`` — before/after tracking on every trajectory;
* ``robust_heldout.md`` and ``.csv`` (robust runs) — per controller, trajectory and gain set
  (thesis, tuned per trajectory, tuned shared): RMSE on the nominal plant, and mean, p90 and
  worst over ``--heldout`` fresh plants;
* ``checkpoint/<controller>.npz`` — resumable state (``--resume``), data only
  (:mod:`tuning.checkpoint`: loading it never runs code; a truncated, foreign or edited file is
  refused with one line and exit code 2).

A run stops by its counts (the presets', :mod:`tuning.presets`, scaled by ``--effort``): the
same command and seed give the same gains on every machine. ``--time-budget`` is an optional,
machine-dependent cap.

The command is argument parsing (:mod:`pneujax.cli.autotune_args`), one call of the library's
:func:`tuning.run_plan` (:func:`tuning.tune_robust` from Python: the jobs, the front, the pick
and the held-out report) and the writers of its result (:mod:`pneujax.cli.autotune_outputs`).

An interrupted run (Ctrl-C, in any phase: random starts, CMA-ES or gradient) still writes
everything for the controllers that finished and the best gains so far of the one in progress,
and ``--resume`` continues from the checkpoints to the gains of an uninterrupted run, bit for
bit (exit code 130 after an interrupt, :func:`pneujax.status.exit_code`).

Several processes (``--coordinator HOST:PORT --num-processes N --process-id I``, or detected
under SLURM / Open MPI; :mod:`pneujax.cli.distributed`): every process runs the same tuning.

* ``--robust``: the plant ensemble is sharded over the devices of all processes
  (:mod:`tuning.robust`); ``--ensemble`` and ``--heldout`` must be multiples of the total device
  count (else exit 2 naming the numbers: padding by repeated plants would bias the risk). The
  losses every process reads are replicated, so all processes take the same steps and process
  0's ``gains.json`` equals a one-process run's.
* nominal runs (no ``--robust``) are replicated: every process computes the whole problem, and
  more processes do not make it faster.
* Only process 0 writes (``--out``, checkpoints, tables, plots) and prints; the others print
  only errors. A check that can fail in one process only (process 0's output folder, a
  ``--resume`` checkpoint: every process reads ``--out/checkpoint/``, so ``--out`` must be on a
  file system all processes see) ends every process with exit code 2.
* ``--time-budget`` is decided by process 0's clock for all processes. Ctrl-C cannot be handled
  consistently (it reaches the processes at different steps): end every process (e.g.
  ``scancel``) and continue with ``--resume`` from process 0's last checkpoint.
"""

from __future__ import annotations

import os
import time
from functools import partial
from pathlib import Path

from ..references import register_reference
from ..status import RESULTS, exit_code
from .autotune_args import NO_CACHE_ENV, constraint_of, extended_names, front_weights_of
from .autotune_args import add_parser as _add_parser
from .autotune_args import robust_changes as _robust_changes
from .autotune_outputs import figures_under_budget, print_summary, write_outputs
from .common import (
    CLIError,
    OutputDir,
    parse_controllers,
    parse_trajectories,
    progress,
    progress_done,
)
from .distributed import (
    agree_on_input,
    check_distributed_args,
    init_distributed,
    supervise_if_needed,
)
from .inputs import load_trajectory_file_arg, plant_label, read_plant_arg

__all__ = ["NO_CACHE_ENV", "add_parser", "compile_cache_dir", "enable_compile_cache",
           "extended_names", "run"]  # fmt: skip


def compile_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/pneujax/jax``, or ``~/.cache/pneujax/jax`` (the user's cache folder)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pneujax" / "jax"


def enable_compile_cache(args) -> Path | None:
    """Turn on JAX's persistent compilation cache for this command (CLI only, never at import),
    so that a second ``pneujax autotune`` does not compile again. Off with
    ``--no-compile-cache`` or ``PNEUJAX_NO_COMPILE_CACHE=1``. Returns the folder, or None."""
    import jax

    off = os.environ.get(NO_CACHE_ENV) not in (None, "", "0")
    if off or getattr(args, "no_compile_cache", False):
        return None
    path = compile_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable cache folder only costs compile time
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


def add_parser(sub) -> None:
    """Add the ``autotune`` subcommand (options: :mod:`pneujax.cli.autotune_args`)."""
    _add_parser(sub, run)


_PHASE_LABELS = {"explore": "random starts, batch", "cmaes": "CMA-ES generation"}
_OPTIONS = (("band", "band"), ("steps", "steps"), ("lr", "learning_rate"),
            ("starts", "n_starts"), ("smoothing", "smoothing"), ("grad", "grad_method"),
            ("duration", "duration"), ("chatter_weight", "chatter_weight"),
            ("method", "method"), ("budget_caps_only", "budget_caps_only"))  # fmt: skip
"""``(option, TuneConfig field)`` of the options that set a field of every preset."""


def _stage(rec: dict) -> str:
    """Progress label of a history record: its phase and its count within that phase."""
    label = _PHASE_LABELS.get(rec.get("phase"), "gradient step")
    total = rec["phase_steps"]  # None: a budgeted phase that steps until the clock stops it
    return f"{label} {rec['phase_step']}" + ("" if total is None else f"/{total}")


def _parse_inputs(args):
    """``(plan, plant label)``: the :class:`tuning.product.RobustPlan` of the arguments
    (controllers, plant, trajectories, thesis names and ``--trajectory-file``, each
    controller's config, the front, ``--nominal-gains``); CLIError for bad input."""
    from tuning.product import plan_robust

    controllers = extended_names(
        parse_controllers(args.controllers), args.feedforward, args.schedule
    )
    plant = read_plant_arg(args)  # the plant file read once: its params and standard errors
    params = plant[0]
    files = load_trajectory_file_arg(args, params)
    text = args.trajectories if args.trajectories is not None else (None if files else "all")
    trajectories = parse_trajectories(text, thesis_only=True) if text is not None else []
    for ref in files:  # a user trajectory starts from yd1's thesis gains (reference_gains)
        register_reference(ref, overwrite=True)
        trajectories.append(ref.name)
    robust = _robust_changes(args, plant)
    overrides = {"seed": args.seed, **robust}
    overrides.update({f: getattr(args, a) for a, f in _OPTIONS if getattr(args, a) is not None})
    front, (mu, margin) = front_weights_of(args, robust), constraint_of(args, robust)
    nominal_gains = None
    if args.nominal_gains is not None:
        from ..gains_io import load_gains

        try:
            nominal_gains = {
                c: {t: load_gains(args.nominal_gains, c, t) for t in trajectories}
                for c in controllers
            }
        except (OSError, ValueError, KeyError) as err:
            raise CLIError(f"--nominal-gains: {err}") from None
    plan = plan_robust(
        controllers, trajectories, params=params, robust=bool(robust), mode=args.mode,
        effort=args.effort, front_weights=front, constraint_weight=mu, constraint_margin=margin,
        n_validation=args.validation, n_heldout=args.heldout, nominal_gains=nominal_gains,
        time_budget=args.time_budget, **overrides,
    )  # fmt: skip
    return plan, plant_label(args)


def _check_inputs(args, plan, dist):
    """Every checkpoint is read and checked before anything is written (bad input writes
    nothing); a refusal in any process ends all of them (agree_on_input). Returns
    ``(resume states {job key: TuneState}, output folder or None)``."""
    resume, out, error = {}, None, None
    try:
        if plan.robust:
            _check_ensemble_split(next(iter(plan.configs.values())).ensemble, args.heldout)
        if args.resume:
            resume = _load_checkpoints(args, plan)
        if dist.is_writer:
            out = OutputDir(args.out)
    except CLIError as err:
        error = err
    try:
        agree_on_input(error, dist)
    except CLIError:
        if out is not None:  # another process refused: nothing is written here either
            out.discard()
        raise
    return resume, out


def _load_checkpoints(args, plan) -> dict:
    """The checkpoints in ``--out/checkpoint/`` (:func:`tuning.jobs.load_checkpoints`: one per
    job that had started); CLIError if there is none, or one is refused."""
    from tuning.checkpoint import CheckpointError
    from tuning.jobs import load_checkpoints

    try:
        folder = Path(args.out) / "checkpoint"
        return load_checkpoints(plan.jobs, plan.trajectories, plan.params, folder)
    except (FileNotFoundError, CheckpointError) as err:
        raise CLIError(f"--resume: {err}") from None


def _check_ensemble_split(ensemble: int, heldout: int) -> None:
    """CLIError unless ``--ensemble`` and ``--heldout`` split evenly over the devices of a
    multi-process run (:func:`tuning.robust.ensemble_mesh`)."""
    from tuning.robust import ensemble_mesh

    for flag, n in (("--ensemble", ensemble), ("--heldout", heldout)):
        try:
            ensemble_mesh(n)
        except ValueError as err:
            raise CLIError(f"{flag} {n}: {err}") from None


def _show(plan, dist):
    """The progress callback of :func:`tuning.run_plan`: one line per step (process 0 only)."""
    from tuning.autotune import best_summary, member_counts

    def show(job, rec, seconds):
        if not dist.is_writer:
            return
        if rec is None:  # the job ended
            progress_done()
            return
        n_per, n_shared = member_counts(job.mode, job.config.n_starts)
        per, shared = best_summary(rec["best"], len(plan.trajectories), n_per, n_shared)
        progress(
            f"[{job.label}] {_stage(rec)}  smoothing {rec['smoothing']:.3g}"
            f"  best loss: per-trajectory {per:.4f}  shared {shared:.4f}"
            f"  nan {rec['nan_events']}  {seconds:.0f}s"
        )

    return show


def _warm_plots(plan) -> None:
    """The figures' runs of one trajectory per controller, for the background builder
    (:func:`tuning.run_plan`'s ``prefetch_extra``): it builds their one recorded program per
    controller (``plots.rollout`` on a robust run, :func:`pneujax.rollout` on a nominal one)."""
    from ..controllers import reference_gains
    from .plots import tracking_runs, tuning_ensemble

    t = plan.trajectories[0]
    for c in plan.controllers:
        cfg = plan.configs[c]
        band = tuning_ensemble(cfg, plan.params)
        tracking_runs(c, reference_gains(c, t), t, plan.params, band, cfg.duration)


def run(args) -> int:
    from tuning.product import run_plan

    from .autotune_args import budget_left

    plan, plant = _parse_inputs(args)
    check_distributed_args(args)
    code = supervise_if_needed(args)  # a multi-process run: in a watched child
    if code is not None:
        return code
    dist = init_distributed(args)  # before the first JAX computation
    resume, out = _check_inputs(args, plan, dist)
    enable_compile_cache(args)
    from .. import programs

    n_before = len(programs.records())  # this run's programs: those recorded from here on
    t_all = time.perf_counter()
    plan = budget_left(plan, args, t_all)  # the command's start counts in --time-budget
    try:
        ckpt = Path(args.out) / "checkpoint" if dist.is_writer else None
        extra = () if args.no_plots else (partial(_warm_plots, plan),)
        result = run_plan(
            plan, checkpoint_dir=ckpt, resume=resume, progress=_show(plan, dist),
            background_compile=not args.no_background_compile, prefetch_extra=extra,
        )  # fmt: skip
        if out is None or not result.results:  # another process writes, or nothing was tuned
            if out is not None:
                out.discard()
            return exit_code(result.status)
        plots, why = figures_under_budget(args, plan, result, t_all, len(extra))
        table_md = write_outputs(out, result, plant, plots=plots)
        if result.background is not None:  # its last items (the figures) are used: stop it
            done = result.status == RESULTS.successful  # else it may build what is not needed
            result.background.stop(timeout=60.0 if done else 0.0)
        built, wall = programs.records()[n_before:], time.perf_counter() - t_all
        programs.write_record(out.file("programs.json"), built, wall_s=wall)
        path = out.commit()
    except BaseException:
        if out is not None:
            out.discard()
        raise
    print_summary(table_md, result, path, programs.summary(wall, built), why)
    return exit_code(result.status)
