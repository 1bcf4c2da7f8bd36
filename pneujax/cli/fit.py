"""``pneujax fit``: estimate plant parameters from a recorded run (a CSV log).

Reads a log ``t,u,y[,p1][,p2]`` (s, V, m, Pa absolute; see :mod:`pneujax.logs`), fits the chosen
:class:`pneujax.PlantParams` fields by weighted least squares with multiple shooting
(:func:`pneujax.fit.fit_plant`), and writes into ``--out``:

* ``params.json`` — the plant file (``pneujax-plant/1``: every field, the fitted fields'
  standard errors, null where not identifiable, and the fit's settings under ``meta``), which
  ``--plant FILE`` and :func:`pneujax.plant_io.load_plant` read;
* ``fit.png`` — measured against simulated y, p1, p2 with the residuals;
* ``summary.md`` — field, start, fitted, stderr, identifiable (and why not), residual RMS.

Every input is checked before anything is computed or written: a bad log, an unknown field or a
bad option is one line on stderr, exit code 2, and no output folder.
"""

from __future__ import annotations

from .._numbers import parse_float
from .common import CLIError, OutputDir, nonnegative_float, positive_float, positive_int
from .inputs import add_plant_arg, load_plant_arg, plant_label


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="estimate plant parameters from a recorded run (CSV t,u,y[,p1][,p2])",
        description="Fit PlantParams fields to a logged run by weighted least squares with "
        "multiple shooting (Levenberg-Marquardt); writes params.json, fit.png, summary.md.",
    )
    p.add_argument("log", metavar="LOG.csv", help="CSV with header t,u,y[,p1][,p2] (s, V, m, Pa)")
    p.add_argument(
        "--fit",
        required=True,
        metavar="F1,F2,...",
        help="comma-separated PlantParams fields to estimate, e.g. M,Fv,c_valve",
    )
    p.add_argument("--out", default="results/fit", help="output folder (default results/fit)")
    add_plant_arg(p, "start values (and the values of the fields not fitted)")
    p.add_argument(
        "--start",
        default="",
        metavar="F=V,...",
        help="start values of some fields, in their units (e.g. Fc=10); needed for a field "
        "whose start value is 0",
    )
    p.add_argument(
        "--segment",
        type=positive_float,
        default=None,
        metavar="S",
        help="multiple-shooting segment length, s (default 0.5)",
    )
    p.add_argument(
        "--noise",
        default="",
        metavar="SIG=STD,...",
        help="noise std of some signals (y in m, p1/p2 in Pa); default: estimated from the log",
    )
    p.add_argument(
        "--continuity-weight",
        type=nonnegative_float,
        default=1.0,
        help="weight of the segment continuity penalty (default 1)",
    )
    p.add_argument(
        "--solver",
        default="lm",
        choices=["lm", "trf", "optimistix", "lbfgs"],  # pneujax.fit.SOLVERS (not imported here)
        help="least-squares solver (default lm: MINPACK Levenberg-Marquardt; see pneujax.fit)",
    )
    p.add_argument(
        "--max-steps", type=positive_int, default=200, help="most optimiser steps (default 200)"
    )
    p.add_argument(
        "--substeps", type=positive_int, default=2, help="integrator steps per sample (2)"
    )
    p.add_argument("--no-plot", action="store_true", help="skip fit.png")
    p.set_defaults(run=run)


def _pairs(text: str, valid, what: str, **bounds) -> dict:
    """``"a=1,b=2"`` → ``{"a": 1.0, "b": 2.0}``, names checked against ``valid``, values by
    :func:`pneujax._numbers.parse_float` (``bounds``: its ``minimum`` and ``strict``)."""
    out = {}
    for item in [s.strip() for s in text.split(",") if s.strip()]:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep:
            raise CLIError(f"{what}: expected NAME=VALUE, got {item!r}")
        if name not in valid:
            raise CLIError(f"{what}: unknown name {name!r}; valid: {', '.join(valid)}")
        try:
            out[name] = parse_float(value.strip(), f"{what}: {name}", **bounds)
        except ValueError as err:
            raise CLIError(str(err)) from None
    return out


def _start_params(args):
    """Start plant: ``--plant`` or ``--preset``, with the ``--start`` values."""
    from ..params import PlantParams

    params = load_plant_arg(args)
    changes = _pairs(args.start, PlantParams._field_names, "--start")
    return params.replace(**changes) if changes else params


def run(args) -> int:
    from ..fit import fit_plant
    from ..logs import load_log
    from ..params import PlantParams
    from ..plant_io import plant_document
    from ..status import exit_code
    from .common import parse_names

    fields = parse_names(args.fit, PlantParams._field_names, "PlantParams field")
    start = _start_params(args)
    log = load_log(args.log)
    noise = _pairs(args.noise, log.signals, "--noise", minimum=0.0, strict=True)
    for f in fields:
        if float(getattr(start, f)) <= 0:
            raise CLIError(
                f"field {f} starts at {float(getattr(start, f))}: give a positive start value "
                f"with --start {f}=VALUE"
            )
    kw = {} if args.segment is None else {"segment_s": args.segment}
    out = OutputDir(args.out)
    try:
        res = fit_plant(
            log,
            fields,
            start,
            noise=noise,
            continuity_weight=args.continuity_weight,
            solver=args.solver,
            max_steps=args.max_steps,
            substeps=args.substeps,
            **kw,
        )
        meta = {
            "log": str(args.log),
            "start_plant": plant_label(args),
            "fields": list(res.fields),
            "identifiable": res.identifiable,
            "reasons": res.reasons,
            "start": {f: float(getattr(res.start, f)) for f in res.fields},
            "rms": res.rms,
            "noise": res.noise,
            "cost": res.cost,
            "iterations": res.iterations,
            "status": res.status.name,
            "wall_s": res.wall_s,
            "solver": res.solver,
            "segments": int(res.segment_starts.size),
            "segment_s": float(res.segment_starts[1] * log.dt)
            if res.segment_starts.size > 1
            else float(log.n * log.dt),
        }
        out.write_json("params.json", plant_document(res.params, res.stderr, meta))
        text = summary_markdown(res, args.log, plant_label(args))
        out.write_text("summary.md", text)
        if not args.no_plot:
            fit_plot(res, out.file("fit.png"))
        path = out.commit()
    except BaseException:
        out.discard()
        raise
    print(text, end="")
    print(f"wrote {path}/")
    return exit_code(res.status)


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.5g}"


def summary_markdown(res, source, start_label: str = "the start plant") -> str:
    """The ``summary.md`` text: the start plant, how the fit ended, the fitted fields and the
    residuals."""
    from ..status import message

    lines = [
        f"# Plant fit of {source}",
        "",
        f"Start values and fields not fitted: {start_label}.",
        "",
        f"{res.solver}, {res.iterations} steps: {message(res.status)} ({res.status.name}), "
        f"{res.wall_s:.1f} s; {res.segment_starts.size} segments; "
        f"s² = {res.cost:.3g} (≈ 1 when the model fits to the noise)",
        "",
        "| field | start | fitted | stderr | identifiable |",
        "| --- | --- | --- | --- | --- |",
    ]
    for f in res.fields:
        ok = "yes" if res.identifiable[f] else f"**no**: {res.reasons[f]}"
        fitted = res.value(f) if res.identifiable[f] else None
        lines.append(
            f"| {f} | {_fmt(float(getattr(res.start, f)))} | {_fmt(fitted)} | "
            f"{_fmt(res.stderr[f])} | {ok} |"
        )
    lines += ["", "| signal | residual RMS | noise std (weight 1/std) |", "| --- | --- | --- |"]
    unit = {"y": "m", "p1": "Pa", "p2": "Pa"}
    for s, v in res.rms.items():
        lines.append(f"| {s} [{unit[s]}] | {v:.4g} | {res.noise[s]:.4g} |")
    lines.append("")
    lines.append("A field that is not identifiable keeps its start value in params.json.")
    return "\n".join(lines) + "\n"


def fit_plot(res, path) -> None:
    """Measured against simulated signals, and the residuals, one row per signal."""
    from .plots import _plt

    plt = _plt()
    sig = list(res.measured)
    scale = {"y": (1e3, "mm"), "p1": (1e-5, "bar"), "p2": (1e-5, "bar")}
    fig, axes = plt.subplots(len(sig), 2, figsize=(12, 2.6 * len(sig)), squeeze=False)
    t = res.t
    for row, s in zip(axes, sig, strict=True):
        k, unit = scale[s]
        meas, sim = res.measured[s] * k, res.simulated[s] * k
        row[0].plot(t, meas, "k", lw=0.6, label="measured")
        row[0].plot(t, sim, "C0", lw=0.8, label="simulated (fitted)")
        for t0 in t[res.segment_starts]:
            row[0].axvline(t0, color="0.85", lw=0.5, zorder=0)
        row[0].set_ylabel(f"{s} [{unit}]")
        row[0].legend(fontsize=7, loc="upper right")
        row[1].plot(t, sim - meas, "C3", lw=0.6)
        row[1].set_ylabel(f"{s} residual [{unit}]")
        row[1].set_title(f"RMS {res.rms[s] * k:.3g} {unit}", fontsize=8)
        for ax in row:
            ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("pneujax fit: measured vs simulated (segments in grey)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
