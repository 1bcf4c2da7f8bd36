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

An interrupted run (Ctrl-C) still writes everything for the best gains found so far, and
``--resume`` continues from the checkpoints.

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
DEFAULT_ROBUST_BUDGET_S = 120.0
"""Default ``--time-budget`` of a robust run, s: tuning time of the whole command, so that with
the held-out report and the plots the default ``pneujax autotune`` stays within about 3 min on a
2-core CPU (measured: 231 s of tuning without a budget). A faster machine reaches the presets'
step and generation counts first; a slower one returns the best found in the budget."""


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
        help="comma-separated controllers, or 'all' (default: pid,smc,npid)",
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
        help="wall seconds for the whole command's tuning, shared equally by the controllers "
        "still to tune; each returns its best within its share (default: "
        f"{DEFAULT_ROBUST_BUDGET_S:g} s for a robust run, which keeps the whole command within "
        "about 3 min on a 2-core CPU; no limit for --nominal)",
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


def _stage(rec: dict, cfg) -> str:
    """Progress label of a history record: a random-start batch, a CMA-ES generation or a
    gradient step (a hybrid numbers its steps after its generations)."""
    phase = rec.get("phase")
    if phase == "explore":
        return f"random starts, batch {rec['step']}"
    if phase == "cmaes":
        return f"CMA-ES record {rec['step']}"
    return f"step {rec['step']}/{cfg.steps}"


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
    return {
        "plant": None if plant is None else {k: float(v) for k, v in fields_of(plant)},
        "controller": controller,
        "trajectories": list(trajectories),
        "mode": mode,
        "n_starts": cfg.n_starts,
        "seed": cfg.seed,
        "band": cfg.band,
        "duration": cfg.duration,
        "substeps": cfg.substeps,
        "chatter_weight": cfg.chatter_weight,
        "method": cfg.method,
        "ensemble": cfg.ensemble,
        "risk": cfg.risk,
        "cvar_alpha": cfg.cvar_alpha,
        "uncertainty": None if cfg.uncertainty is None else sorted(cfg.uncertainty.items()),
    }


def run(args) -> int:
    from tuning import autotune
    from tuning.autotune import best_summary, member_counts, state_template
    from tuning.checkpoint import save_state

    from ..gains_io import gains_document

    controllers = parse_controllers(args.controllers)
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
    if args.resume and any(cfg.method != "gradient" for cfg in configs.values()):
        raise CLIError("--resume continues a gradient run; it cannot be used with --method")
    check_distributed_args(args)
    code = supervise_if_needed(args)  # a multi-process run: in a watched child
    if code is not None:
        return code
    dist = init_distributed(args)  # before the first JAX computation
    ckpt_dir = Path(args.out) / "checkpoint"
    # Every checkpoint is read and checked before anything is written (bad input writes nothing);
    # a refusal in any process ends all of them (agree_on_input).
    resume, out, error = {}, None, None
    try:
        if robust:
            _check_ensemble_split(robust["ensemble"], args.heldout)
        if args.resume:
            for c in controllers:
                resume[c] = _load_checkpoint(
                    ckpt_dir / f"{c}{CHECKPOINT_SUFFIX}",
                    _key(c, trajectories, args.mode, configs[c], params),
                    state_template(c, trajectories, args.mode, configs[c]),
                )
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
    enable_compile_cache(args)
    results, interrupted = {}, False
    try:
        t_all = time.perf_counter()
        for i, c in enumerate(controllers):
            cfg = configs[c]
            t0 = time.perf_counter()
            budget = args.time_budget
            if budget is None and robust:
                budget = DEFAULT_ROBUST_BUDGET_S
            if budget is not None:
                left = budget - (t0 - t_all)
                share = max(left, 1e-3) / (len(controllers) - i)
                cfg = dataclasses.replace(cfg, time_budget=share)

            n_per, n_shared = member_counts(args.mode, cfg.n_starts)

            def show(rec, c=c, cfg=cfg, t0=t0, n_per=n_per, n_shared=n_shared):
                if not dist.is_writer:
                    return
                per, shared = best_summary(rec["best"], len(trajectories), n_per, n_shared)
                progress(
                    f"[{c}] {_stage(rec, cfg)}  smoothing {rec['smoothing']:.3g}"
                    f"  best loss: per-trajectory {per:.4f}  shared {shared:.4f}"
                    f"  nan {rec['nan_events']}  {time.perf_counter() - t0:.0f}s"
                )

            def keep(state, c=c, cfg=cfg):
                if not dist.is_writer:
                    return
                ckpt_dir.mkdir(parents=True, exist_ok=True)
                path = ckpt_dir / f"{c}{CHECKPOINT_SUFFIX}"
                save_state(path, state, _key(c, trajectories, args.mode, cfg, params))

            try:
                res = autotune(
                    c,
                    trajectories,
                    mode=args.mode,
                    config=cfg,
                    params=params,
                    resume=resume.get(c),
                    callback=show,
                    on_state=keep,
                )
            finally:
                if dist.is_writer:
                    progress_done()
            results[c] = res
            if res.steps_done < cfg.steps and cfg.time_budget is None and cfg.method == "gradient":
                interrupted = True
                break
        seconds = time.perf_counter() - t_all
        if robust:  # a collective computation on a sharded ensemble: in every process
            held_md, held_csv = heldout_tables(
                results,
                trajectories,
                configs,
                args.heldout,
                nominal_gains,
                params,
                plant_label(args),
            )
        if out is None:  # another process writes
            return 130 if interrupted else 0
        doc = gains_document(
            {
                c: {"per_trajectory": r.per_trajectory, "shared": r.shared}
                for c, r in results.items()
            }
        )
        out.write_json("gains.json", doc)
        cfg0 = next(iter(configs.values()))
        head = tune_rmse_header(
            plant_label(args), cfg0.risk if robust else None, cfg0.ensemble, cfg0.cvar_alpha
        )
        table_md, table_csv = rmse_tables(results, trajectories, head)
        out.write_text("rmse.md", table_md)
        out.write_text("rmse.csv", table_csv)
        if robust:
            out.write_text("robust_heldout.md", held_md)
            out.write_text("robust_heldout.csv", held_csv)
        for c, r in results.items():
            out.write_json(
                f"history_{c}.json",
                {
                    "controller": c,
                    "fields": list(r.fields),
                    "steps_done": r.steps_done,
                    "nan_events": r.nan_events,
                    "seconds": r.seconds,
                    "at_box_edge": r.at_box_edge,
                    "history": r.history,
                },
            )
        if not args.no_plots:
            from .plots import loss_curves, tracking_before_after, tuning_ensemble

            loss_curves(results, out.file("loss_curves.png"), plant_label(args))
            for c, r in results.items():
                tracking_before_after(
                    r,
                    out.file(f"tracking_{c}.png"),
                    params,
                    tuning_ensemble(configs[c], params),
                    plant_label(args),
                    configs[c].duration,
                )
        path = out.commit()
    except BaseException:
        if out is not None:
            out.discard()
        raise
    print(table_md)
    for c, r in results.items():
        edges = {k: v for k, v in r.at_box_edge.items() if v}
        if edges:
            print(f"{c}: gains at a box edge (widen --band to explore further): {edges}")
    print(f"tuned {', '.join(results)} in {seconds:.1f} s; wrote {path}/")
    if interrupted:
        print("interrupted: best gains so far written; continue with --resume")
        return 130
    return 0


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


def heldout_tables(
    results, trajectories, configs, n_heldout, nominal_gains=None, nominal=None, plant=""
):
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
        sets["tuned robust"] = r.per_trajectory
        if r.shared is not None:
            sets["tuned robust shared"] = {t: r.shared for t in trajectories}
        rows += heldout_table(c, sets, trajectories, heldout, nominal, duration=cfg.duration)
    lines = [
        f"Held-out robustness: RMSE (mm) on the nominal plant{f' ({plant})' if plant else ''} "
        f"and over {n_heldout} fresh plant draws around it (Latin hypercube over the "
        "uncertainty set, never used while tuning).",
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
                    "thesis_experiment_mm": THESIS_RMSE_MM[c].get(t, np.nan),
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
