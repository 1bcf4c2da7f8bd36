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

A run stops by its counts (the presets', :mod:`tuning.presets`): the same command and seed give
the same gains on every machine. ``--time-budget`` is an optional, machine-dependent cap.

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

import csv
import dataclasses
import io
import time
from pathlib import Path

import numpy as np

from .._pytree import fields_of
from ..controllers import THESIS_RMSE_MM
from ..references import register_reference
from ..report import tune_rmse_header
from ..status import exit_code
from .common import (
    CLIError,
    OutputDir,
    nonnegative_float,
    parse_controllers,
    parse_trajectories,
    positive_float,
    positive_int,
    progress,
    progress_done,
)
from .distributed import (
    add_distributed_args,
    agree_on_input,
    check_distributed_args,
    init_distributed,
    supervise_if_needed,
)
from .inputs import (
    add_plant_arg,
    add_trajectory_file_arg,
    load_plant_arg,
    load_trajectory_file_arg,
    plant_label,
)

CHECKPOINT_SUFFIX = ".npz"
NO_CACHE_ENV = "PNEUJAX_NO_COMPILE_CACHE"
"""Environment variable: set to 1 to turn the persistent compilation cache off."""


def compile_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/pneujax/jax``, or ``~/.cache/pneujax/jax`` (the user's cache folder)."""
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pneujax" / "jax"


def enable_compile_cache(args) -> Path | None:
    """Turn on JAX's persistent compilation cache for this command (CLI only, never at import),
    so that a second ``pneujax autotune`` does not compile again. Off with
    ``--no-compile-cache`` or ``PNEUJAX_NO_COMPILE_CACHE=1``. Returns the folder, or None."""
    import os

    import jax

    if getattr(args, "no_compile_cache", False) or os.environ.get(NO_CACHE_ENV, "") not in (
        "",
        "0",
    ):
        return None
    path = compile_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable cache folder only costs compile time
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


"""File suffix of the per-controller checkpoints in ``<out>/checkpoint/``."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "autotune",
        help="tune controller gains by gradient descent through the tracking RMSE",
        description="Tune PID, SMC and cascade NPID gains by gradient descent (Adam, optax) "
        "through the RMSE (5.7) of the exact closed-loop simulation, on all chosen "
        "trajectories in parallel: per trajectory and one shared gain set.",
    )
    p.add_argument(
        "--controllers",
        default="pid,smc,npid",
        help="comma-separated controllers, or 'all' (default: pid,smc,npid); pid, smc, npid, "
        "gpi, gpi_full, or an extended name base[@y<K>[s]][+pva][+coulomb][+spline<N>|+pwl<N>], "
        "e.g. npid@y8+pva+spline64",
    )
    p.add_argument(
        "--feedforward",
        default=None,
        metavar="TERMS",
        help="add feedforward to every controller: comma-separated pva (velocity, acceleration, "
        "jerk of y_d), coulomb (Fc_ff tanh(dy_d/eps)), spline:N (a learned u_ff(t), cubic "
        "B-spline of N coefficients over the run) or pwl:N (piecewise linear), e.g. "
        "pva,coulomb,spline:64 (same as the name npid+pva+coulomb+spline64)",
    )
    p.add_argument(
        "--schedule",
        default=None,
        metavar="y:K[s]",
        help="schedule every controller's tunable gains piecewise linearly on the piston "
        "position over K knots along the stroke, e.g. y:8; y:8s keeps two tables by the sign "
        "of dy_d (same as the name npid@y8s)",
    )
    p.add_argument(
        "--trajectories",
        default=None,
        help="comma-separated thesis trajectories yd1..yd6, or 'all' (default: all, or none "
        "when --trajectory-file is given)",
    )
    p.add_argument(
        "--mode",
        default="both",
        choices=["per_trajectory", "shared", "both"],
        help="gain sets to tune (default: both, computed together)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="optimiser steps per controller (default: per-controller preset)",
    )
    p.add_argument(
        "--lr",
        type=positive_float,
        default=None,
        help="Adam learning rate on log-gains (default: per-controller preset)",
    )
    p.add_argument(
        "--starts",
        type=positive_int,
        default=None,
        help="starts per gain set: thesis gains + random ones (default: preset)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts (default 0)")
    p.add_argument(
        "--band",
        type=positive_float,
        default=None,
        help="box: thesis gains divided/multiplied by this factor (default: preset, 100)",
    )
    p.add_argument(
        "--smoothing",
        type=float,
        default=None,
        help="initial smoothing of sign/saturation, annealed to 0 (0: exact "
        "throughout; default: preset)",
    )
    p.add_argument(
        "--grad",
        default=None,
        choices=["reverse", "forward"],
        help="gradient method (default: preset per controller)",
    )
    p.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="run length, s (default: 20 s, the thesis' runs)",
    )
    p.add_argument(
        "--chatter-weight",
        type=nonnegative_float,
        default=None,
        help="weight of the chatter penalty: loss per trajectory = RMSE/RMSE_thesis + W * "
        "RMS(du)/RMS(du)_thesis, du the per-sample change of u (default: preset)",
    )
    p.add_argument(
        "--method",
        default=None,
        choices=["gradient", "cmaes", "hybrid"],
        help="search: gradient descent, CMA-ES, or CMA-ES then gradient (default: preset)",
    )
    p.add_argument(
        "--time-budget",
        type=positive_float,
        default=None,
        help="optional wall-clock cap, s, on the whole command's tuning, shared equally by the "
        "controllers still to tune; each returns its best within its share. Machine-dependent: "
        "with it the gains depend on the machine's speed, load and compile cache. Default: no "
        "cap; the run stops by its counts (explore samples, CMA-ES generations, gradient "
        "steps) and gives the same gains on every machine",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help=f"do not use JAX's persistent compilation cache (also: {NO_CACHE_ENV}=1)",
    )
    p.add_argument(
        "--robust",
        action="store_true",
        help="tune over an ensemble of plants around the nominal one (tuning.robust) and "
        "write a held-out report (robust_heldout.md) on fresh draws (the default)",
    )
    p.add_argument(
        "--nominal",
        action="store_true",
        help="tune the nominal plant alone (--preset or --plant), no ensemble",
    )
    p.add_argument(
        "--ensemble",
        type=positive_int,
        default=None,
        help="plants in the robust ensemble (default 8; implies --robust)",
    )
    p.add_argument(
        "--risk",
        default=None,
        choices=["mean", "cvar", "worst"],
        help="risk measure over the ensemble (default cvar; implies --robust)",
    )
    p.add_argument(
        "--cvar-alpha",
        type=float,
        default=None,
        help="alpha of CVaR: the mean of the worst (1 - alpha) share of the plants (0.75)",
    )
    p.add_argument(
        "--uncertainty",
        default=None,
        metavar="FILE",
        help="TOML or JSON table {field = [lo, hi]} of factor ranges over the defaults "
        "(implies --robust)",
    )
    p.add_argument(
        "--heldout",
        type=positive_int,
        default=32,
        help="plants in the held-out report of --robust (fresh draws; default 32)",
    )
    p.add_argument(
        "--front-weights",
        default=None,
        help="robust runs: comma-separated weights w in [0, 1] of the robust front, each a "
        "tuning of (1 - w)*nominal RMSE + w*risk (w = 1: the risk alone, always run). "
        f"Default {','.join(f'{w:g}' for w in DEFAULT_FRONT)}. The pick per trajectory is "
        "the lowest p90 over --validation plants among the candidates (thesis gains, each "
        "weight's gains, points between the thesis' and the w = 1 gains) no worse than the "
        "thesis' gains on the nominal plant (RMSE, chatter) and at that p90 (pareto.md)",
    )
    p.add_argument(
        "--constraint-weight",
        type=nonnegative_float,
        default=None,
        metavar="MU",
        help="robust runs: weight of the constrained search, one more tuning per controller "
        "and a candidate of the front: minimise risk/risk_thesis + MU * (relu(nominal RMSE / "
        "cap - 1) + relu(nominal RMS(du) / cap - 1)), the caps the thesis' gains' nominal RMSE "
        "and max(their nominal RMS(du), 20 mV) (tuning.objective.constrained_rmse). 0: no "
        "constrained search. Default "
        f"{DEFAULT_CONSTRAINT_WEIGHT:g}",
    )
    p.add_argument(
        "--constraint-margin",
        type=float,
        default=None,
        help="caps of --constraint-weight at (1 - this) of the thesis' numbers, in [0, 1) "
        "(default 0.05: the search's runs are shorter and coarser than the pick's)",
    )
    p.add_argument(
        "--validation",
        type=positive_int,
        default=32,
        help="plants of the validation ensemble that picks from the front (drawn apart from "
        "the tuning ensemble and the held-out report; default 32)",
    )
    p.add_argument(
        "--nominal-gains",
        default=None,
        metavar="FILE",
        help="gains.json of a nominal run, added to the held-out report of --robust",
    )
    p.add_argument("--out", default="results/autotune", help="output folder")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoints in --out")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_plant_arg(p)
    add_trajectory_file_arg(p)
    add_distributed_args(
        p,
        "Every process runs the same tuning. --robust: the plant ensemble is sharded over all "
        "processes' devices (--ensemble and --heldout: multiples of the device count). "
        "Without --robust the run is replicated (every process computes all of it). Only "
        "process 0 writes; --resume reads --out/checkpoint/ in every process (a shared file "
        "system).",
    )
    p.set_defaults(run=run)


_PHASE_LABELS = {"explore": "random starts, batch", "cmaes": "CMA-ES generation"}


def _stage(rec: dict) -> str:
    """Progress label of a history record: its phase and its count within that phase."""
    label = _PHASE_LABELS.get(rec.get("phase"), "gradient step")
    return f"{label} {rec['phase_step']}/{rec['phase_steps']}"


def _robust_changes(args) -> dict:
    """TuneConfig changes of --robust/--ensemble/--risk/--cvar-alpha/--uncertainty."""
    from tuning.robust import DEFAULT_ENSEMBLE, load_ranges

    asked = [
        f"--{a.replace('_', '-')}"
        for a in ("robust", "ensemble", "risk", "cvar_alpha", "uncertainty", "nominal_gains")
        if getattr(args, a) not in (None, False)
    ]
    if args.nominal:
        if asked:
            raise CLIError(f"--nominal tunes one plant: it cannot be combined with {asked[0]}")
        return {}
    changes = {"ensemble": args.ensemble or DEFAULT_ENSEMBLE}
    if args.risk is not None:
        changes["risk"] = args.risk
    if args.cvar_alpha is not None:
        changes["cvar_alpha"] = args.cvar_alpha
    if args.uncertainty is not None:
        try:
            changes["uncertainty"] = load_ranges(args.uncertainty)
        except ValueError as err:
            raise CLIError(f"--uncertainty: {err}") from None
    return changes


def _config(args, controller: str, robust: dict | None = None):
    from tuning.presets import preset

    cfg = preset(controller, robust=bool(robust))
    changes = {"seed": args.seed, **(robust or {})}
    for attr, name in (
        ("band", "band"),
        ("steps", "steps"),
        ("lr", "learning_rate"),
        ("starts", "n_starts"),
        ("smoothing", "smoothing"),
        ("grad", "grad_method"),
        ("duration", "duration"),
        ("chatter_weight", "chatter_weight"),
        ("method", "method"),
    ):
        value = getattr(args, attr)
        if value is not None:
            changes[name] = value
    cfg = dataclasses.replace(cfg, **changes)
    cfg.validate()
    return cfg


def _key(controller, trajectories, mode, cfg, plant=None) -> dict:
    """What a checkpoint must match to be resumed: the problem and every setting of the search
    (the optional time cap aside)."""
    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "time_budget"}
    if config["uncertainty"] is not None:
        config["uncertainty"] = sorted(config["uncertainty"].items())
    return {
        "plant": None if plant is None else {k: float(v) for k, v in fields_of(plant)},
        "controller": controller,
        "trajectories": list(trajectories),
        "mode": mode,
        "config": config,
    }


DEFAULT_CONSTRAINT_WEIGHT = 10.0
"""``--constraint-weight`` of a robust ``pneujax autotune``: ``μ`` of the constrained search
(:attr:`tuning.autotune.TuneConfig.constraint_weight`). An exact penalty needs ``μ`` above the
constraints' Lagrange multipliers, the risk ratio gained per unit of relative nominal excess;
the w = 1 search traded 1.2-4x the thesis' nominal RMSE for its risk, well under 1 per unit.
Not tuned by a measurement."""
CONSTRAINED = "constrained"
"""The job kind (in place of a front weight) of the constrained search."""

DEFAULT_FRONT = (1.0,)
"""Front weights of a robust ``pneujax autotune`` (``--front-weights``). By default only the
risk-only search runs (w = 1), and the front is its gains, the thesis' gains and the points
between them (:data:`pneujax.cli.front.SEGMENT`): each extra weight is one more whole tuning
of every controller, which would take the default command past its 3 minutes on a 2-core CPU.
``--front-weights 0.25,0.5,1`` tunes a fuller front."""


def _front_weights(args, robust) -> tuple:
    """The front weights (robust runs; always with 1), CLIError for a bad list."""
    from tuning.front import check_weights

    if not robust:
        if args.front_weights is not None:
            raise CLIError("--front-weights needs a robust run (it cannot be used with --nominal)")
        return (1.0,)
    if args.front_weights is None:
        return DEFAULT_FRONT
    try:
        w = check_weights(float(x) for x in args.front_weights.split(","))
    except ValueError as err:
        raise CLIError(f"--front-weights {args.front_weights!r}: {err}") from None
    return tuple(sorted(set(w) | {1.0}))


def _jobs(setup) -> list:
    """``[(controller, w)]``: each controller's plain run (w = 1), then its other weights, then
    its constrained search (``w`` :data:`CONSTRAINED`) when ``--constraint-weight`` > 0."""
    extra = [(c, w) for c in setup.controllers for w in setup.front if w < 1.0]
    if setup.robust and setup.constraint[0] > 0:
        extra += [(c, CONSTRAINED) for c in setup.controllers]
    return [(c, 1.0) for c in setup.controllers] + extra


def _job_config(setup, c: str, w):
    """The job's tuning config. The constrained search tunes the whole run (``tune_duration``
    None), not the preset's 10 s prefix: its caps are judged by the pick on the whole run, and
    on a prefix a point inside them was measured 7–9 % over them on the whole run (NPID y_d1,
    y_d2 of a default run), which the pick then rejected."""
    cfg = setup.configs[c]
    if w == CONSTRAINED:
        mu, margin = setup.constraint
        return dataclasses.replace(
            cfg, constraint_weight=mu, constraint_margin=margin, tune_duration=None
        )
    return cfg if w == 1.0 else dataclasses.replace(cfg, front_weight=w)


def _job_mode(args, w) -> str:
    """A front point (w < 1, or the constrained search) is picked per trajectory: its run tunes
    that mode only."""
    return args.mode if w == 1.0 else "per_trajectory"


def _job_name(c: str, w) -> str:
    """The job's checkpoint name (each kind its own file, and its own key: the config)."""
    if w == CONSTRAINED:
        return f"{c}_{CONSTRAINED}"
    return c if w == 1.0 else f"{c}_w{w:g}"


def _constraint(args, robust) -> tuple:
    """``(μ, margin)`` of the constrained search (robust runs; μ = 0: none), CLIError for a bad
    value or a nominal run that names one."""
    from tuning.autotune import TuneConfig

    asked = args.constraint_weight is not None or args.constraint_margin is not None
    if not robust:
        if asked:
            flag = "--constraint-weight" if args.constraint_weight is not None else (
                "--constraint-margin")  # fmt: skip
            raise CLIError(f"{flag} needs a robust run (it cannot be used with --nominal)")
        return (0.0, TuneConfig.constraint_margin)
    mu = DEFAULT_CONSTRAINT_WEIGHT if args.constraint_weight is None else args.constraint_weight
    margin = args.constraint_margin
    if margin is None:
        margin = TuneConfig.constraint_margin
    elif not (np.isfinite(margin) and 0.0 <= margin < 1.0):
        raise CLIError(f"--constraint-margin must be in [0, 1), got {margin:g}")
    return (float(mu), float(margin))


@dataclasses.dataclass
class _Setup:
    """The parsed inputs of one ``pneujax autotune`` call."""

    controllers: list
    trajectories: list
    params: object
    robust: dict
    configs: dict
    nominal_gains: dict | None
    front: tuple = (1.0,)
    plant: str = ""
    constraint: tuple = (0.0, 0.05)
    """``(μ, margin)`` of the constrained search (μ = 0: none)."""
    """How outputs name the nominal plant (:func:`pneujax.cli.inputs.plant_label`)."""


def run(args) -> int:
    setup = _parse_inputs(args)
    check_distributed_args(args)
    code = supervise_if_needed(args)  # a multi-process run: in a watched child
    if code is not None:
        return code
    dist = init_distributed(args)  # before the first JAX computation
    resume, out = _check_inputs(args, setup, dist)
    enable_compile_cache(args)
    from .. import programs

    n_before = len(programs.records())  # this run's programs: those recorded from here on
    try:
        t_all = time.perf_counter()
        jobs, status = _tune_all(args, setup, resume, dist)
        seconds = time.perf_counter() - t_all
        results = {c: r for (c, w), r in jobs.items() if w == 1.0}
        held = front = None
        if setup.robust and results:  # collective computations on sharded ensembles
            front = _pick_from_front(args, setup, jobs, results)
            held = heldout_tables(
                results, setup.trajectories, setup.configs, args.heldout, setup.nominal_gains,
                setup.params, setup.plant, picks=front[1],
            )  # fmt: skip
        if out is None or not results:  # another process writes, or nothing was tuned
            if out is not None:
                out.discard()
            return exit_code(status)
        table_md = _write_outputs(out, args, setup, results, held, front)
        built, wall = programs.records()[n_before:], time.perf_counter() - t_all
        programs.write_record(out.file("programs.json"), built, wall_s=wall)
        path = out.commit()
    except BaseException:
        if out is not None:
            out.discard()
        raise
    _print_summary(table_md, results, seconds, path, status, programs.summary(wall, built))
    return exit_code(status)


def extended_names(controllers, feedforward: str | None, schedule: str | None) -> list[str]:
    """``--controllers`` with ``--feedforward`` (``pva,coulomb,spline:N|pwl:N``) and
    ``--schedule`` (``y:K[s]``) applied to each: canonical extended names (CLIError for a bad
    spelling, or a controller that already has an extension)."""
    if feedforward is None and schedule is None:
        return list(controllers)
    suffix, sched = "", ""
    if schedule is not None:
        kind, _, rest = schedule.strip().partition(":")
        if kind != "y" or not rest:
            raise CLIError(f"--schedule {schedule!r}: expected y:K or y:Ks (K knots), e.g. y:8")
        sched = f"@y{rest}"
    if feedforward is not None:
        terms = [t.strip() for t in feedforward.split(",") if t.strip()]
        if not terms:
            raise CLIError("--feedforward: no term given; valid: pva, coulomb, spline:N, pwl:N")
        for t in terms:
            kind, colon, n = t.partition(":")
            if kind in ("spline", "pwl") and colon and n:
                suffix += f"+{kind}{n}"
            elif t in ("pva", "coulomb"):
                suffix += f"+{t}"
            else:
                raise CLIError(
                    f"--feedforward: unknown term {t!r}; valid: pva, coulomb, spline:N, pwl:N"
                )
    out = []
    for c in controllers:
        if "+" in c or "@" in c:
            raise CLIError(
                f"--feedforward/--schedule extend a plain controller, not {c!r}; spell the "
                "whole name in --controllers instead"
            )
        out.append(f"{c}{sched}{suffix}")
    return parse_controllers(",".join(out))


def _parse_inputs(args) -> _Setup:
    """Controllers, plant, trajectories (thesis names and ``--trajectory-file``), the tuning
    configuration of each controller and ``--nominal-gains``; CLIError for bad input."""
    controllers = extended_names(
        parse_controllers(args.controllers), args.feedforward, args.schedule
    )
    params = load_plant_arg(args)
    files = load_trajectory_file_arg(args, params)
    text = args.trajectories if args.trajectories is not None else (None if files else "all")
    trajectories = parse_trajectories(text, thesis_only=True) if text is not None else []
    for ref in files:  # a user trajectory starts from yd1's thesis gains (reference_gains)
        register_reference(ref, overwrite=True)
        trajectories.append(ref.name)
    robust = _robust_changes(args)
    configs = {c: _config(args, c, robust) for c in controllers}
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
    front = _front_weights(args, robust)
    return _Setup(
        controllers, trajectories, params, robust, configs, nominal_gains, front,
        plant_label(args), _constraint(args, robust),
    )  # fmt: skip


def _check_inputs(args, setup: _Setup, dist):
    """Every checkpoint is read and checked before anything is written (bad input writes
    nothing); a refusal in any process ends all of them (agree_on_input). Returns
    ``(resume states {controller: TuneState}, output folder or None)``."""
    resume, out, error = {}, None, None
    try:
        if setup.robust:
            _check_ensemble_split(setup.robust["ensemble"], args.heldout)
        if args.resume:
            resume = _load_checkpoints(args, setup)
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


def _load_checkpoints(args, setup: _Setup) -> dict:
    """The checkpoints in ``--out/checkpoint/``: one per controller that had started (the
    controllers after an interrupted one start afresh); CLIError if there is none, or one is
    refused."""
    from tuning.autotune import state_template

    ckpt_dir = Path(args.out) / "checkpoint"
    resume = {}
    for c, w in _jobs(setup):
        path = ckpt_dir / f"{_job_name(c, w)}{CHECKPOINT_SUFFIX}"
        if path.is_file():
            cfg, mode = _job_config(setup, c, w), _job_mode(args, w)
            resume[c, w] = _load_checkpoint(
                path,
                _key(c, setup.trajectories, mode, cfg, setup.params),
                state_template(c, setup.trajectories, mode, cfg),
            )
    if not resume:
        raise CLIError(f"--resume: no checkpoint in {str(ckpt_dir)!r}")
    return resume


def _tune_all(args, setup: _Setup, resume: dict, dist):
    """Tune the jobs in turn (:func:`_jobs`: each controller, then its other front weights;
    ``--time-budget``, if given, shared equally by the jobs still to run). A Ctrl-C keeps the
    jobs done and the best so far of the one in progress, and runs no more. Returns
    ``({(controller, w): TuneResult}, overall status)``."""
    from pneujax.status import RESULTS
    from tuning import autotune

    results, status = {}, RESULTS.successful
    t_all, jobs = time.perf_counter(), _jobs(setup)
    for i, (c, w) in enumerate(jobs):
        cfg, mode = _job_config(setup, c, w), _job_mode(args, w)
        if args.time_budget is not None:
            left = args.time_budget - (time.perf_counter() - t_all)
            cfg = dataclasses.replace(cfg, time_budget=max(left, 1e-3) / (len(jobs) - i))
        show, keep = _progress_and_checkpoint(args, setup, c, w, cfg, mode, dist)
        try:
            res = autotune(
                c, setup.trajectories, mode=mode, config=cfg, params=setup.params,
                resume=resume.get((c, w)), callback=show, on_state=keep,
            )  # fmt: skip
        except KeyboardInterrupt:  # outside the search (e.g. while compiling): nothing to keep
            return results, RESULTS.interrupted
        finally:
            if dist.is_writer:
                progress_done()
        results[c, w] = res
        if res.status == RESULTS.interrupted:
            return results, res.status
        if res.status != RESULTS.successful:
            status = res.status
    return results, status


def _progress_and_checkpoint(args, setup: _Setup, c: str, w: float, cfg, mode: str, dist):
    """The progress line and checkpoint callbacks of job ``(c, w)`` (process 0 only)."""
    from tuning.autotune import best_summary, member_counts
    from tuning.checkpoint import save_state

    n_per, n_shared = member_counts(mode, cfg.n_starts)
    n_traj, t0 = len(setup.trajectories), time.perf_counter()
    path = Path(args.out) / "checkpoint" / f"{_job_name(c, w)}{CHECKPOINT_SUFFIX}"
    key = _key(c, setup.trajectories, mode, cfg, setup.params)
    label = c if w == 1.0 else (f"{c} {w}" if w == CONSTRAINED else f"{c} front w={w:g}")

    def show(rec):
        if dist.is_writer:
            per, shared = best_summary(rec["best"], n_traj, n_per, n_shared)
            progress(
                f"[{label}] {_stage(rec)}  smoothing {rec['smoothing']:.3g}"
                f"  best loss: per-trajectory {per:.4f}  shared {shared:.4f}"
                f"  nan {rec['nan_events']}  {time.perf_counter() - t0:.0f}s"
            )

    def keep(state):
        if dist.is_writer:
            path.parent.mkdir(parents=True, exist_ok=True)
            save_state(path, state, key)

    return show, keep


def _pick_from_front(args, setup: _Setup, jobs: dict, results: dict):
    """The robust front's candidates judged on the validation ensemble, and the picks
    (:mod:`pneujax.cli.front`): ``(rows, {controller: {trajectory: gains}})``. A controller
    whose front weights did not all finish (Ctrl-C) is picked from what did."""
    from .front import pick_all

    extra = {
        c: {w: r for (c2, w), r in jobs.items() if c2 == c and w != CONSTRAINED and w < 1.0}
        for c in results
    }
    constrained = {c: jobs[c, CONSTRAINED] for c in results if (c, CONSTRAINED) in jobs}
    return pick_all(
        results, extra, setup.trajectories, setup.configs, setup.params, args.validation,
        constrained=constrained,
    )  # fmt: skip


def _write_outputs(out, args, setup: _Setup, results: dict, held, front=None) -> str:
    """gains.json (the front's picks in a robust run), rmse.md/.csv, pareto.md/.csv/.png,
    robust_heldout.md/.csv, history_<c>.json and the plots into the staging folder ``out``;
    returns the RMSE table (markdown) that is printed."""
    from ..gains_io import gains_document

    picks = {} if front is None else front[1]
    doc = gains_document(
        {
            c: {"per_trajectory": picks.get(c, r.per_trajectory), "shared": r.shared}
            for c, r in results.items()
        }
    )
    out.write_json("gains.json", doc)
    if front is not None:
        from tuning.front import front_tables

        label = setup.plant
        md, csv_text = front_tables(front[0], label, args.validation)
        out.write_text("pareto.md", md)
        out.write_text("pareto.csv", csv_text)
        if not args.no_plots:
            from .pareto import pareto_plot

            pareto_plot(front[0], out.file("pareto.png"), label, args.validation)
    cfg0 = next(iter(setup.configs.values()))
    head = tune_rmse_header(
        setup.plant, cfg0.risk if setup.robust else None, cfg0.ensemble, cfg0.cvar_alpha
    )
    if front is not None:
        head += (
            " In this robust run the tuned per-trajectory columns are the w = 1 (risk-only) "
            "search; gains.json holds the front's picks (pareto.md, robust_heldout.md)."
        )
    table_md, table_csv = rmse_tables(results, setup.trajectories, head)
    out.write_text("rmse.md", table_md)
    out.write_text("rmse.csv", table_csv)
    if held is not None:
        out.write_text("robust_heldout.md", held[0])
        out.write_text("robust_heldout.csv", held[1])
    for c, r in results.items():
        out.write_json(
            f"history_{c}.json",
            {
                "controller": c,
                "fields": list(r.fields),
                "steps_done": r.steps_done,
                "status": r.status.name,
                "nan_events": r.nan_events,
                "wall_s": r.wall_s,
                "at_box_edge": r.at_box_edge,
                "history": r.history,
            },
        )
    if not args.no_plots:
        from .plots import loss_curves, tracking_before_after, tuning_ensemble

        loss_curves(results, out.file("loss_curves.png"), setup.plant)
        for c, r in results.items():  # "after": the gains written to gains.json
            shown = dataclasses.replace(r, per_trajectory=picks.get(c, r.per_trajectory))
            tracking_before_after(
                shown, out.file(f"tracking_{c}.png"), setup.params,
                tuning_ensemble(setup.configs[c], setup.params), setup.plant,
                setup.configs[c].duration,
            )  # fmt: skip
    return table_md


def _print_summary(table_md: str, results: dict, seconds: float, path, status,
                   compiled: str = "") -> None:  # fmt: skip
    from pneujax.status import RESULTS, message

    print(table_md)
    for c, r in results.items():
        edges = {k: v for k, v in r.at_box_edge.items() if v}
        if edges:
            print(f"{c}: gains at a box edge (widen --band to explore further): {edges}")
    if compiled:  # the program budget (pneujax.programs.summary)
        print(compiled)
    print(f"tuned {', '.join(results) or 'nothing'} in {seconds:.1f} s; wrote {path}/")
    if status != RESULTS.successful:
        print(message(status))
    if status == RESULTS.interrupted:
        print("continue with --resume")


def _check_ensemble_split(ensemble: int, heldout: int) -> None:
    """CLIError unless ``--ensemble`` and ``--heldout`` split evenly over the devices of a
    multi-process run (:func:`tuning.robust.ensemble_mesh`)."""
    from tuning.robust import ensemble_mesh

    for flag, n in (("--ensemble", ensemble), ("--heldout", heldout)):
        try:
            ensemble_mesh(n)
        except ValueError as err:
            raise CLIError(f"{flag} {n}: {err}") from None


def _load_checkpoint(path: Path, key: dict, template):
    """The :class:`tuning.autotune.TuneState` saved in ``path``; CLIError if it is missing or
    refused."""
    from tuning.checkpoint import CheckpointError, load_state

    if not path.is_file():
        raise CLIError(f"--resume: no checkpoint {str(path)!r}")
    try:
        return load_state(path, key, template)
    except CheckpointError as err:
        raise CLIError(f"--resume: {err}") from None


def heldout_tables(results, trajectories, configs, n_heldout, nominal_gains=None, nominal=None,
                   plant="", picks=None):  # fmt: skip
    """Markdown and CSV of the held-out robustness report: per controller, trajectory and gain
    set (thesis, nominally tuned if given, robustly tuned), RMSE (mm) on the nominal plant and
    mean, p90 and worst over ``n_heldout`` fresh plant draws around ``nominal`` (the tuning's
    nominal plant: ``--plant``, else :func:`tuning.robust.nominal_plant`)."""
    from tuning.robust import HELDOUT_SEED_OFFSET, draw_ensemble, heldout_table, nominal_plant

    nominal = nominal_plant() if nominal is None else nominal

    from ..controllers import reference_gains

    rows = []
    for c, r in results.items():
        cfg = configs[c]
        heldout = draw_ensemble(
            n_heldout, cfg.ensemble_seed + HELDOUT_SEED_OFFSET, cfg.uncertainty, nominal
        )
        sets = {"thesis": {t: reference_gains(c, t) for t in trajectories}}
        if nominal_gains is not None:
            sets["tuned nominal"] = nominal_gains[c]
        sets["tuned robust w=1"] = r.per_trajectory
        if picks is not None:
            sets["pick (gains.json)"] = picks[c]
        if r.shared is not None:
            sets["tuned robust shared"] = {t: r.shared for t in trajectories}
        rows += heldout_table(c, sets, trajectories, heldout, nominal, duration=cfg.duration)
    lines = [
        f"Held-out robustness: RMSE (mm) on the nominal plant{f' ({plant})' if plant else ''} "
        f"and over {n_heldout} fresh plant draws around it (Latin hypercube over the "
        "uncertainty set, never used while tuning nor for the pick).",
        "",
        "| controller | trajectory | gains | nominal | mean | p90 | worst |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row['controller']} | {row['trajectory']} | {row['gains']} | "
            f"{row['nominal'] * 1e3:.3f} | {row['mean'] * 1e3:.3f} | {row['p90'] * 1e3:.3f} | "
            f"{row['worst'] * 1e3:.3f} |"
        )
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    for row in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return "\n".join(lines) + "\n", buf.getvalue()


def rmse_tables(results: dict, trajectories, header: str | None = None) -> tuple[str, str]:
    """Markdown and CSV tables of RMSE (mm) and chatter (RMS of Δu, mV) per controller and
    trajectory, for every gain set; ``header`` (:func:`pneujax.report.tune_rmse_header`) says
    what the columns are and on which plant."""
    rows = []
    for c, r in results.items():
        for t in trajectories:
            rows.append(
                {
                    "controller": c,
                    "trajectory": t,
                    "thesis_gains_sim_mm": r.rmse_thesis[t] * 1e3,
                    "tuned_per_trajectory_mm": r.rmse_per_trajectory.get(t, np.nan) * 1e3,
                    "tuned_shared_mm": r.rmse_shared.get(t, np.nan) * 1e3,
                    "thesis_experiment_mm": THESIS_RMSE_MM.get(c, {}).get(t, np.nan),
                    "chatter_thesis_mV": r.chatter_thesis.get(t, np.nan) * 1e3,
                    "chatter_per_trajectory_mV": r.chatter_per_trajectory.get(t, np.nan) * 1e3,
                    "chatter_shared_mV": r.chatter_shared.get(t, np.nan) * 1e3,
                }
            )
    lines = [
        header or tune_rmse_header("(unnamed)"),
        "",
        "| controller | trajectory | thesis gains (sim) | tuned per trajectory (sim) | ratio | "
        "tuned shared (sim) | thesis Table 5.4 (experiment) | chatter thesis | "
        "chatter per trajectory | chatter shared |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        ratio = row["tuned_per_trajectory_mm"] / row["thesis_gains_sim_mm"]
        lines.append(
            f"| {row['controller']} | {row['trajectory']} | {row['thesis_gains_sim_mm']:.3f} | "
            f"{row['tuned_per_trajectory_mm']:.3f} | {ratio:.2f} | {row['tuned_shared_mm']:.3f} | "
            f"{row['thesis_experiment_mm']:.3f} | {row['chatter_thesis_mV']:.1f} | "
            f"{row['chatter_per_trajectory_mV']:.1f} | {row['chatter_shared_mV']:.1f} |"
        )
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    for row in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return "\n".join(lines) + "\n", buf.getvalue()
