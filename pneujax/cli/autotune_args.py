"""``pneujax autotune``'s options (argparse), and their checks: one-line errors (:class:`CLIError`)
naming the option, for what argparse's types cannot check alone."""

from __future__ import annotations

import numpy as np

from tuning.jobs import DEFAULT_CONSTRAINT_WEIGHT, DEFAULT_FRONT
from tuning.presets import DEFAULT_EFFORT

from .common import CLIError, nonnegative_float, parse_controllers, positive_float, positive_int
from .distributed import add_distributed_args
from .inputs import add_plant_arg, add_trajectory_file_arg

NO_CACHE_ENV = "PNEUJAX_NO_COMPILE_CACHE"
"""Environment variable: set to 1 to turn the persistent compilation cache off."""


def add_parser(sub, run) -> None:
    """Add the ``autotune`` subcommand's parser; ``run`` runs it (:func:`~.autotune.run`)."""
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
        "--budget-caps-only",
        action="store_const",
        const=True,
        default=None,
        help="with --time-budget: keep every count as a maximum and use the budget only as a "
        "cap (default: the gradient steps until the budget is spent)",
    )
    p.add_argument(
        "--effort",
        type=positive_float,
        default=DEFAULT_EFFORT,
        metavar="X",
        help="scale on the presets' counts (CMA-ES generations, gradient steps, random explore "
        "points), each rounded and at least 1: 3 searches three times as long, 0.5 half. "
        "Counts only, no new compiled program; an explicit --steps wins (default 1)",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help=f"do not use JAX's persistent compilation cache (also: {NO_CACHE_ENV}=1)",
    )
    p.add_argument(
        "--no-background-compile",
        action="store_true",
        help="build every program on the main thread when first needed, instead of building "
        "the later jobs' programs on a background thread while the first ones search (no "
        "result depends on it)",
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
        help="TOML or JSON table {field = [lo, hi]} of factor ranges over the defaults, or "
        "over the fit's ranges with --plant-uncertainty fit (implies --robust)",
    )
    p.add_argument(
        "--plant-uncertainty",
        default=None,
        choices=["fit", "generic"],
        help="the uncertainty set the robust ensembles are drawn from: fit, each fitted field "
        "of a --plant file within --fit-sigmas of its standard error (the file's stderr) and "
        "the fields not fitted held (tuning.robust.fit_ranges); generic, the default ranges "
        "(tuning.robust.DEFAULT_RANGES) of a plant not measured. Default: fit for a --plant "
        "file with standard errors (written by 'pneujax fit'), generic otherwise",
    )
    p.add_argument(
        "--fit-sigmas",
        type=positive_float,
        default=None,
        metavar="K",
        help="half-width of a fitted field's range in standard errors (--plant-uncertainty "
        "fit; default 3)",
    )
    p.add_argument(
        "--fit-floor",
        type=nonnegative_float,
        default=None,
        metavar="H",
        help="least relative half-width of a fitted field's range (--plant-uncertainty fit; "
        "default 0.01, i.e. +-1 %%)",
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


def robust_changes(args, plant=None) -> dict:
    """TuneConfig changes of --robust/--ensemble/--risk/--cvar-alpha/--uncertainty and the
    fitted plant's set (--plant-uncertainty/--fit-sigmas/--fit-floor, :func:`plant_ranges`);
    ``plant``: ``(params, stderr)`` of ``--plant`` already read (``read_plant_arg``), or None
    to read it here."""
    from tuning.robust import DEFAULT_ENSEMBLE, load_ranges

    options = ("robust", "ensemble", "risk", "cvar_alpha", "uncertainty", "nominal_gains",
               "plant_uncertainty", "fit_sigmas", "fit_floor")  # fmt: skip
    asked = [  # "is not": a value of 0 (--fit-floor 0) is asked for, though 0 == False
        f"--{a.replace('_', '-')}"
        for a in options
        if getattr(args, a, None) is not None and getattr(args, a) is not False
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
    base = plant_ranges(args, plant)
    if base is not None:
        changes["uncertainty"] = base
    if args.uncertainty is not None:
        try:
            changes["uncertainty"] = load_ranges(args.uncertainty, base)
        except ValueError as err:
            raise CLIError(f"--uncertainty: {err}") from None
    return changes


def plant_ranges(args, plant=None) -> dict | None:
    """The fitted plant's uncertainty set (:func:`tuning.robust.fit_ranges`) when
    ``--plant-uncertainty`` is fit, or left out with a ``--plant`` file that has a standard
    error (a field the fit identified); None for the generic set. CLIError for fit without
    such a file, or for --fit-sigmas/--fit-floor with the generic set. ``plant``: as
    :func:`robust_changes` takes it."""
    from tuning.robust import DEFAULT_FIT_FLOOR, DEFAULT_FIT_SIGMAS, fit_ranges

    from .inputs import read_plant_arg

    choice = getattr(args, "plant_uncertainty", None)
    params, stderr = None, None
    if getattr(args, "plant", None) is not None and choice != "generic":
        params, stderr = read_plant_arg(args) if plant is None else plant
    fitted = any(s is not None for s in (stderr or {}).values())  # the log pinned a field
    if choice == "fit" and not fitted:
        raise CLIError(
            "--plant-uncertainty fit needs a --plant file with standard errors (its 'stderr' "
            "section, written by 'pneujax fit')"
        )
    sigmas, floor = getattr(args, "fit_sigmas", None), getattr(args, "fit_floor", None)
    if not fitted:
        if sigmas is not None or floor is not None:
            flag = "--fit-sigmas" if sigmas is not None else "--fit-floor"
            raise CLIError(f"{flag} needs the fit's uncertainty set (--plant-uncertainty fit)")
        return None
    sigmas = DEFAULT_FIT_SIGMAS if sigmas is None else sigmas
    floor = DEFAULT_FIT_FLOOR if floor is None else floor
    try:
        return fit_ranges(params, stderr, sigmas, floor)
    except ValueError as err:
        raise CLIError(f"--plant {args.plant}: {err}") from None


def front_weights_of(args, robust) -> tuple:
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


def constraint_of(args, robust) -> tuple:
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


def budget_left(plan, args, now: float):
    """``plan`` with its ``time_budget`` (``--time-budget``) less the seconds since the command
    started (``args.started``, :func:`pneujax.cli.main`: the imports and the set-up before
    ``now``, a ``time.perf_counter()`` value), at least 1 ms; unchanged without a budget."""
    import dataclasses

    if plan.time_budget is None:
        return plan
    left = plan.time_budget - (now - getattr(args, "started", now))
    return dataclasses.replace(plan, time_budget=max(left, 1e-3))
