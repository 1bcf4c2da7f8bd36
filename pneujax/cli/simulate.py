"""``pneujax simulate``: one controller on chosen trajectories, or a grid of its gains.

The plant is ``--preset test-bed`` (default, ``PlantParams.test_bed()``), ``--preset thesis``
(``PlantParams()``) or ``--plant FILE``; every table and plot names it.

Single run (no ``--grid``): simulates the controller with the given gains (``--gains thesis``: the
Table 5.1/5.2/5.3 gains of each trajectory, yd1's for a ``--trajectory-file`` trajectory; or a
gains JSON from ``pneujax autotune``, per trajectory or shared) on each trajectory, prints the
RMSE table (simulation, mm, next to the thesis' experimental Table 5.4, labelled) and writes into
``--out`` (default ``results/simulate``):

* ``rmse.md``, ``rmse.csv`` — the table;
* ``<trajectory>_tracking.png``, ``_error.png``, ``_u.png``, ``_pressures.png`` per trajectory.

Gain grid (``--grid kp=10:300:32:log --grid ki=0.1:10:16:log``, cartesian product; the other gains
from ``--gains``): evaluates every grid point on every trajectory with
:func:`pneujax.grid.evaluate_grid` (chunks sized to ``--memory-budget``, sharded over all JAX
devices), shows progress on stderr, and writes:

* ``rmse.npz`` — ``controller``, ``trajectories``, ``gain_names``, ``shape`` (points per grid
  axis), ``axis_<gain>`` (each axis' values), ``gain_<gain>`` (value per point, ``(n_points,)``),
  ``rmse`` (``(n_points, n_traj)``, m, NaN where non-finite or not done), ``done``
  (``(n_points,)`` bool), ``rmse_base`` (RMSE at the ``--gains`` gains, m), ``dtype``,
  ``duration_s``, ``status`` (``"successful"`` or ``"interrupted"``), ``wall_s``, ``plant``;
* ``rmse.csv`` — one row per point and trajectory (``rmse_mm`` empty where not done);
* ``summary.md`` — best point per trajectory and of the mean normalised RMSE;
* ``heatmap_<trajectory>.png`` and ``heatmap_mean_normalised.png`` — RMSE over the two
  ``--heatmap`` gains (default: the first two grid gains; with more grid gains, the minimum over
  the others, as the titles say), best point marked. The mean normalised RMSE is
  ``mean_j RMSE_j / RMSE_j(--gains)``. With a single grid gain, ``rmse_vs_<gain>.png`` instead.

Ctrl-C during a grid writes the points done so far (``done`` mask) and exits with 130. Bad input:
one line on stderr, exit code 2, no output folder.

Several processes (``--coordinator HOST:PORT --num-processes N --process-id I``, or detected
under SLURM / Open MPI; :mod:`pneujax.cli.distributed`): each process evaluates its share of the
grid, process 0 writes the whole of it (the same ``rmse.npz`` as one process), the others write
nothing.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._timing import TS
from ..controllers import CONTROLLERS, THESIS_RMSE_MM, get_controller, reference_gains
from ..references import register_reference
from ..report import THESIS_GAIN_TABLE
from ..status import RESULTS, exit_code
from .common import (
    CLIError,
    OutputDir,
    parse_names,
    parse_trajectories,
    positive_float,
    positive_int,
    progress,
    progress_done,
)
from .distributed import (
    add_distributed_args,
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


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate one controller on chosen trajectories, or a grid of its gains",
        description="Simulate one controller with given gains on chosen trajectories (RMSE "
        "table and plots), or evaluate a grid of gains (rmse.npz, rmse.csv, "
        "heatmaps).",
    )
    p.add_argument(
        "--controller",
        default="pid",
        choices=list(CONTROLLERS),
        help="controller (default: pid)",
    )
    p.add_argument(
        "--gains",
        default="thesis",
        help="'thesis' (default: Table 5.1/5.2/5.3 of each trajectory) or a gains "
        "JSON written by 'pneujax autotune'",
    )
    p.add_argument(
        "--gains-mode",
        default="per_trajectory",
        choices=["per_trajectory", "shared"],
        help="which gain set of a gains JSON (default: per_trajectory)",
    )
    p.add_argument(
        "--trajectories",
        default=None,
        help="comma-separated trajectories, or 'all' (default: all, or none when "
        "--trajectory-file is given)",
    )
    p.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="run length, s (default: the trajectories', 20 s)",
    )
    p.add_argument(
        "--substeps",
        type=positive_int,
        default=2,
        help="integrator steps per 1.5 ms sample (default 2)",
    )
    p.add_argument(
        "--integrator",
        default="ros2",
        choices=["ros2", "rk4"],  # pneujax.INTEGRATORS (not imported here)
        help="ros2 (default: L-stable Rosenbrock) or rk4 (needs ~14+ substeps in the stiff "
        "corner; docs/thesis_reading.md, Measured facts)",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="GAIN=LO:HI:N[:lin|log]",
        help="a grid axis; repeat for a cartesian product",
    )
    p.add_argument(
        "--heatmap",
        default=None,
        metavar="G1,G2",
        help="two grid gains to map (default: the first two grid gains)",
    )
    p.add_argument(
        "--chunk-size",
        type=positive_int,
        default=None,
        help="grid points per chunk (default: from --memory-budget and a cache-friendly cap)",
    )
    p.add_argument(
        "--memory-budget",
        type=positive_float,
        default=4.0,
        help="memory for one chunk, GiB (default 4)",
    )
    p.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--out", default="results/simulate", help="output folder")
    add_plant_arg(p)
    add_trajectory_file_arg(p)
    add_distributed_args(p)
    p.set_defaults(run=run)


def _load_gains(args, controller: str, trajectories: list[str]):
    """``({trajectory: gains}, label)`` from ``--gains`` / ``--gains-mode``."""
    if args.gains == "thesis":
        if args.gains_mode == "shared":
            raise CLIError(
                "--gains-mode shared needs a gains file (--gains PATH); the thesis "
                "gives gains per trajectory"
            )
        # A trajectory of the user's has no thesis gains: it gets yd1's (reference_gains), the
        # gains a tuning on it starts from.
        gains = {t: reference_gains(controller, t) for t in trajectories}
        label = f"thesis Table {THESIS_GAIN_TABLE[controller]}"
        own = [t for t in trajectories if t not in THESIS_RMSE_MM[controller]]
        if own:
            label += f" (yd1's for {', '.join(own)})"
        return gains, label
    from ..gains_io import load_gains

    gains = {t: load_gains(args.gains, controller, t, args.gains_mode) for t in trajectories}
    return gains, f"{args.gains} ({args.gains_mode})"


def _parse_heatmap(text, grid_names: tuple[str, ...]) -> tuple[str, ...]:
    if text is None:
        return grid_names[:2]
    names = parse_names(text, grid_names, "heatmap gain (must be a --grid gain)")
    if len(names) != 2:
        raise CLIError(f"--heatmap needs two grid gains, got {text!r}")
    return tuple(names)


def _check_budget(args, specs, trajectories) -> None:
    """Fail before any output if the chunk does not fit ``--memory-budget``."""
    import jax

    from ..grid import choose_chunk_size
    from ..references import get_reference

    lengths = {int(round((args.duration or get_reference(t).duration) / TS)) for t in trajectories}
    choose_chunk_size(
        math.prod(s.n for s in specs),
        len(trajectories),
        max(lengths),
        memory_budget=args.memory_budget * 2**30,
        chunk_size=args.chunk_size,
        n_devices=len(jax.devices()),
    )


def run(args) -> int:
    ctrl = get_controller(args.controller)
    args.params = load_plant_arg(args)
    files = load_trajectory_file_arg(args, args.params)
    default = "all" if not files else None
    text = args.trajectories if args.trajectories is not None else default
    trajectories = parse_trajectories(text) if text is not None else []
    for ref in files:  # only now registered: a bad file above leaves the registry alone
        register_reference(ref, overwrite=True)
        trajectories.append(ref.name)
    gains, label = _load_gains(args, ctrl.name, trajectories)
    specs = None
    if args.grid:
        from ..grid import parse_grid_specs

        specs = parse_grid_specs(args.grid, ctrl.name)
        heat = _parse_heatmap(args.heatmap, tuple(s.name for s in specs))
        check_distributed_args(args)
        code = supervise_if_needed(args)  # a multi-process run: in a watched child
        if code is not None:
            return code
        dist = init_distributed(args)  # before the first JAX computation
        _check_budget(args, specs, trajectories)
    elif args.heatmap is not None:
        raise CLIError("--heatmap needs --grid")
    elif check_distributed_args(args) is not None:
        raise CLIError("--coordinator/--num-processes/--process-id need --grid")
    dtype = "float32" if args.float32 else "float64"
    if specs is not None and not dist.is_writer:  # another process writes the grid
        return _run_grid(args, ctrl, trajectories, gains, label, dtype, specs, heat, None)
    with OutputDir(args.out) as out:
        if specs is None:
            code = _run_single(args, ctrl, trajectories, gains, label, dtype, out)
        else:
            code = _run_grid(args, ctrl, trajectories, gains, label, dtype, specs, heat, out)
    print(f"wrote {out.path}/")
    return code


# ----------------------------------------------------------------------------- single runs


def _simulate_one(args, ctrl, gains, trajectory):
    """One run of the base gains on ``trajectory`` with the command's plant, duration, integrator
    and substeps (a single run's result, and a grid's base RMSE)."""
    from .. import simulate

    return simulate(
        ctrl.name,
        gains[trajectory],
        trajectory,
        args.params,
        duration=args.duration,
        substeps=args.substeps,
        integrator=args.integrator,
    )


def _run_single(args, ctrl, trajectories, gains, label, dtype, out) -> int:
    from ..report import rmse_table, rmse_table_csv

    results = {t: _simulate_one(args, ctrl, gains, t) for t in trajectories}
    n = int(next(iter(results.values())).t.shape[0])
    head = (
        f"{ctrl.name}: gains {label}; plant {plant_label(args)}; {args.integrator.upper()}, "
        f"{args.substeps} substeps; {dtype}; {n} samples ({n * TS:g} s)"
    )
    text = rmse_table(ctrl, results, gains, head)
    print(text, end="")
    out.write_text("rmse.md", text)
    out.write_text("rmse.csv", rmse_table_csv(ctrl, results, gains))
    if not args.no_plots:
        from .plots import run_traces

        for t, r in results.items():
            run_traces(r, t, f"{ctrl.name}, {label}, {plant_label(args)}", out)
    return 0


# ----------------------------------------------------------------------------- grids


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _run_grid(args, ctrl, trajectories, gains, label, dtype, specs, heat, out) -> int:
    """Evaluate the grid; write it into ``out`` (None: a process other than 0, which only
    computes its shard and writes nothing)."""
    from ..grid import evaluate_grid, grid_points
    from ..report import grid_arrays, grid_csv, grid_summary

    points = grid_points(specs, ctrl.name)
    n_points = int(next(iter(points.values())).shape[0])
    budget = args.memory_budget * 2**30
    base_rmse = np.array([float(_simulate_one(args, ctrl, gains, t).rmse) for t in trajectories])
    t0 = time.perf_counter()
    if out is not None:
        progress(f"grid: {n_points} points x {len(trajectories)} trajectories, {dtype}; compiling")

    def report(p):
        eta = (p.n_points - p.done) / p.points_per_s if p.points_per_s > 0 else float("nan")
        progress(
            f"grid: chunk {p.chunk}/{p.n_chunks}, {p.done}/{p.n_points} points "
            f"({100 * p.done / p.n_points:.1f}%), {p.points_per_s:.0f} points/s, "
            f"{p.steps_per_s / 1e6:.2f} M steps/s, elapsed {_fmt_time(p.wall_s)}, "
            f"ETA {_fmt_time(eta)}"
        )

    res = evaluate_grid(
        ctrl.name,
        points,
        trajectories,
        base=gains,
        params=args.params,
        duration=args.duration,
        substeps=args.substeps,
        integrator=args.integrator,
        memory_budget=budget,
        chunk_size=args.chunk_size,
        callback=report if out is not None else None,
    )
    if out is None:
        return exit_code(res.status)
    progress_done()
    elapsed = time.perf_counter() - t0
    np.savez(out.file("rmse.npz"), **grid_arrays(res, specs, base_rmse, plant_label(args)))
    out.write_text("rmse.csv", grid_csv(res, specs))
    summary = grid_summary(res, specs, base_rmse, label, dtype, elapsed, plant_label(args))
    print(summary, end="")
    out.write_text("summary.md", summary)
    if not args.no_plots:
        from .plots import grid_maps

        grid_maps(res, specs, heat, base_rmse, f"{label}; {plant_label(args)}", out)
    if res.status == RESULTS.interrupted:
        progress(
            f"grid: interrupted: {int(res.done.sum())}/{n_points} points done; partial "
            "results written (see 'done')"
        )
    return exit_code(res.status)
