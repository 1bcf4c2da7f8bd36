"""Gain grids: the RMSE (5.7) of many gain sets of one controller on several trajectories.

Usage::

    import jax
    jax.config.update("jax_enable_x64", True)
    from pneujax.grid import evaluate_grid, grid_points

    points = grid_points(["kp=10:300:32:log", "ki=0.1:10:16:log"], "pid")  # 512 points
    res = evaluate_grid("pid", points, ["yd1", "yd5"])  # kd etc.: Table 5.1 per trajectory
    res.rmse_mm   # (512, 2) mm, NaN where a run became non-finite (or was not run)
    res.done      # (512,) bool: points evaluated

Gain sets are given either as a dict ``{field: values (n_points,)}`` of the varied fields, the
other fields taken from ``base`` (default: the thesis' Table 5.x gains of each trajectory; or one
gains pytree for all trajectories; or ``{trajectory: gains}``), or as a gains pytree of the
controller whose leaves have a leading batch axis ``(n_points,)`` (scalar leaves are broadcast;
``base`` is then unused). A grid point is one gain set; a *simulation* is one (point,
trajectory) pair.

Grid specs (:func:`parse_grid_spec`, :func:`grid_points`): ``name=lo:hi:n[:lin|log]`` gives ``n``
values from ``lo`` to ``hi`` (both included; ``lin`` by default, ``log`` geometric); several specs
give their cartesian product, the first spec varying slowest (C order, so
``rmse.reshape(*shape, n_traj)`` indexes ``[i_spec0, i_spec1, ..., trajectory]``).

Memory. Only the RMSE path (:func:`pneujax.tracking_rmse`) is used for the grid: the
squared error is accumulated in the scan carry and no traces are stored, so the memory of a chunk
does not grow with the duration. Per simulation it holds the scan carry (plant state, controller
state, squared error, flag) and the body's temporaries (valve law, two ROS2 stages), all scalars.
XLA's buffer assignment for a chunk (``compiled.memory_analysis().temp_size_in_bytes`` at two chunk
sizes, CPU, float64, 20 s runs) grows by 195 B per simulation for the PID, 200 B for the SMC and
240 B for the cascade NPID (25–30 scalars), plus a fixed part of about twice the reference
samples (the argument and one transposed copy, ``n_traj × n × 4`` numbers each: 2.6 MB for six
20 s runs). :func:`bytes_per_simulation` takes :data:`BYTES_PER_SIMULATION_F64` (1 KiB, ≥ 4×
those) scaled by the item size, and :func:`choose_chunk_size` fits ``chunk × n_traj``
simulations into ``memory_budget`` (default 4 GiB) after the shared reference samples. The budget is
rarely what limits the chunk: arrays of ≈ 2,000–8,000 simulations per device keep the scan's
working set in the CPU's L2 cache and are the fastest, so by default a chunk is also capped at
:data:`CHUNK_SIMULATIONS_PER_DEVICE` simulations per device (a few seconds of work per chunk on
CPU, which also keeps progress reports and Ctrl-C responsive); ``chunk_size`` overrides that cap
but not the budget. Host memory for the results is ``n_points × (n_traj + n_varied) × 8`` bytes.
All chunks have the same shape (the last one is padded), so the grid compiles once.

Devices. Each chunk is split over all JAX devices with :mod:`jax.sharding`: a 1-D
:class:`~jax.sharding.Mesh` of ``jax.devices()`` with the point axis sharded (``NamedSharding``
``P("points")``) and the references, base gains and plant parameters replicated; the chunk is
padded to a multiple of the device count and the padding dropped. The same code runs on one CPU,
on several GPUs, on CPU "devices" forced with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (one per core: that is how a CPU run uses
several cores explicitly), and on several hosts: call ``jax.distributed.initialize()`` in every
process first (this module never does), then call :func:`evaluate_grid` with the same arguments
in every process; the inputs are placed with ``jax.make_array_from_callback`` and the results
gathered with ``multihost_utils.process_allgather``, so every process gets all results. (With
several hosts an interrupt must reach every process; each then returns its own ``done`` mask.)
The numbers do not depend on the device count: every simulation is computed alone (the tests
check 2 CPU devices against 1).

Precision. The arrays take the dtype of JAX's mode, ``jnp.result_type(float)``: float64 when
``jax_enable_x64`` is on (the default of the ``pneujax`` command), float32 otherwise; the gains,
references, start positions and plant parameters are cast to it. Measured with
``benchmarks/grid_throughput.py`` (PID grid of 64 points, kp 20–400, ki 0.05–5, kd 0.01–0.5, log
spaced, six trajectories, 20 s): float32 changes the RMSE by at most 2.8e-4 relative (y_d3;
the median is 1–4e-6 on every trajectory) and by at most 2.6 µm absolute (y_d5, whose RMSE is
≈ 250 mm); no run became non-finite in either precision. On CPU float32 runs ≈ 1.8× faster
(twice the SIMD lanes). Use float32 for coarse maps, float64 for numbers to report.

Failures and interrupts. A gain set whose run becomes non-finite gets a NaN RMSE (its
simulation is flagged and frozen, :mod:`pneujax._simulate`); the rest of its chunk is unaffected.
A ``KeyboardInterrupt`` (Ctrl-C, or raised by ``callback``) stops the loop between chunks:
:func:`evaluate_grid` returns the results so far with ``done`` marking the evaluated points and
``status`` :attr:`RESULTS.interrupted <pneujax.status.RESULTS.interrupted>` (the chunk in
flight is lost).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import programs
from ._numbers import parse_float
from ._simulate import SimResult, rollout, stack_references, tracking_rmse
from ._timing import TS
from ._xla import note_runs
from .controllers import Controller, get_controller, thesis_gains
from .params import PlantParams
from .references import get_reference
from .status import RESULTS

BYTES_PER_SIMULATION_F64 = 1024
"""Estimated memory of one simulation on the RMSE-only path in float64, bytes (see module doc)."""

CHUNK_SIMULATIONS_PER_DEVICE = 6144
"""Default cap of a chunk, in simulations per device (cache-friendly; see module doc)."""

MAX_TRACE_SIMULATIONS = 256
"""Most (point, trajectory) pairs whose traces :func:`evaluate_grid` returns."""

SCALES = ("lin", "log")
AXIS = "points"


class GridSpec(NamedTuple):
    """One axis of a gain grid: ``n`` values of gain ``name`` from ``lo`` to ``hi``.

    Attributes:
        name: Gain field of the controller (e.g. ``"kp"``).
        lo: First value, in the gain's unit.
        hi: Last value (``> lo``).
        n: Number of values (``>= 1``; 1 gives ``[lo]``).
        scale: ``"lin"`` (evenly spaced) or ``"log"`` (geometric; needs ``lo > 0``).
    """

    name: str
    lo: float
    hi: float
    n: int
    scale: str = "lin"

    def values(self) -> np.ndarray:
        """The ``n`` values, float64."""
        if self.scale == "log":
            return np.geomspace(self.lo, self.hi, self.n)
        return np.linspace(self.lo, self.hi, self.n)

    def __str__(self) -> str:
        return f"{self.name}={self.lo:g}:{self.hi:g}:{self.n}:{self.scale}"


def parse_grid_spec(text: str, controller: str | Controller) -> GridSpec:
    """Parse ``name=lo:hi:n[:lin|log]`` for a gain of ``controller``.

    Raises:
        ValueError: one line naming the bad part: no ``=``, unknown gain, wrong number of
            fields, non-numeric or non-finite bound, non-integer or non-positive ``n``, empty or
            reversed range (``lo >= hi``), unknown scale, log scale with ``lo <= 0``.
    """
    ctrl = get_controller(controller)
    where = f"in grid spec {text!r}"
    name, sep, rest = str(text).partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"grid spec {text!r} must be name=lo:hi:n[:lin|log]")
    if name not in ctrl.gain_names:
        raise ValueError(
            f"unknown {ctrl.name} gain {name!r} {where}; valid: {', '.join(ctrl.gain_names)}"
        )
    parts = [p.strip() for p in rest.split(":")]
    if len(parts) not in (3, 4):
        raise ValueError(f"grid spec {text!r} must be name=lo:hi:n[:lin|log]")
    lo, hi = (parse_float(p, f"{b} {where}") for b, p in zip(("lo", "hi"), parts[:2], strict=True))
    try:
        n = int(parts[2])
    except ValueError:
        raise ValueError(f"number of points {parts[2]!r} is not an integer {where}") from None
    if n < 1:
        raise ValueError(f"number of points must be >= 1, got {n} {where}")
    if lo >= hi:
        raise ValueError(f"empty or reversed range lo={lo:g} >= hi={hi:g} {where}")
    scale = parts[3] if len(parts) == 4 else "lin"
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r} {where}; valid: lin, log")
    if scale == "log" and lo <= 0:
        raise ValueError(f"log range needs lo > 0, got lo={lo:g} {where}")
    return GridSpec(name, lo, hi, n, scale)


def parse_grid_specs(specs: Sequence[str | GridSpec], controller) -> tuple[GridSpec, ...]:
    """Parse several specs (strings or :class:`GridSpec`); a gain may appear only once."""
    out = []
    seen = set()
    for s in specs:
        spec = s if isinstance(s, GridSpec) else parse_grid_spec(s, controller)
        if spec.name in seen:
            raise ValueError(f"gain {spec.name!r} appears in more than one grid spec ({s!r})")
        seen.add(spec.name)
        out.append(spec)
    if not out:
        raise ValueError("no grid specs given")
    return tuple(out)


def grid_points(specs: Sequence[str | GridSpec], controller) -> dict[str, np.ndarray]:
    """Cartesian product of grid specs: ``{gain: values (n_points,)}``, first spec slowest.

    ``n_points = Π n_i``; the result's shape is ``tuple(s.n for s in specs)`` in C order.
    """
    parsed = parse_grid_specs(specs, controller)
    mesh = np.meshgrid(*[s.values() for s in parsed], indexing="ij")
    return {s.name: m.reshape(-1) for s, m in zip(parsed, mesh, strict=True)}


class GridProgress(NamedTuple):
    """What :func:`evaluate_grid` passes to its ``callback`` after each chunk.

    Attributes:
        chunk: Chunks done so far.
        n_chunks: Chunks in all.
        done: Points done so far.
        n_points: Points in all.
        wall_s: Wall time since the start (compilation included), s.
        points_per_s: Throughput over the chunks after the first (compilation excluded; the
            first chunk's rate until then).
        steps_per_s: Control steps per second (``points_per_s × n_traj × n_samples``).
    """

    chunk: int
    n_chunks: int
    done: int
    n_points: int
    wall_s: float
    points_per_s: float
    steps_per_s: float


class GridResult(NamedTuple):
    """RMSE of a gain grid.

    Attributes:
        controller: Controller name.
        trajectories: Trajectory names, the columns of ``rmse``.
        values: ``{gain: values (n_points,)}`` of the varied gains (float64).
        base: Gains of the fixed fields per trajectory (one gains pytree per trajectory; the
            varied fields in it are overridden by ``values``).
        rmse: RMSE (5.7), m, shape ``(n_points, n_traj)``, float64; NaN where the run became
            non-finite or the point was not evaluated (``~done``).
        done: ``(n_points,)`` bool, True for evaluated points.
        status: How the evaluation ended (:class:`pneujax.status.RESULTS`): ``successful``
            (every point done) or ``interrupted`` (a ``KeyboardInterrupt`` stopped it between
            chunks; ``done`` marks the points evaluated). A point whose run became non-finite
            is a NaN in ``rmse`` (see :attr:`failed`), not a status of the grid.
        chunk_size: Points per chunk.
        n_devices: Devices the chunks were sharded over.
        n_samples: Samples per simulation.
        dtype: ``"float64"`` or ``"float32"``.
        wall_s: Wall time, s (compilation included).
        traces: Traces of the points ``trace_points`` as a :class:`SimResult` with leading axes
            ``(len(trace_points), n_traj)``, or ``None``.
        trace_points: Indices of the traced points, or ``None``.
    """

    controller: str
    trajectories: tuple[str, ...]
    values: dict
    base: tuple
    rmse: np.ndarray
    done: np.ndarray
    status: RESULTS
    chunk_size: int
    n_devices: int
    n_samples: int
    dtype: str
    wall_s: float
    traces: SimResult | None = None
    trace_points: np.ndarray | None = None

    @property
    def rmse_mm(self) -> np.ndarray:
        """RMSE in mm."""
        return self.rmse * 1e3

    @property
    def n_points(self) -> int:
        return int(self.done.shape[0])

    @property
    def failed(self) -> np.ndarray:
        """``(n_points, n_traj)`` bool: evaluated simulations whose run became non-finite."""
        return self.done[:, None] & ~np.isfinite(self.rmse)


def bytes_per_simulation(dtype=None) -> int:
    """Estimated memory of one simulation on the RMSE-only path, bytes (see module doc)."""
    itemsize = np.dtype(jnp.result_type(float) if dtype is None else dtype).itemsize
    return BYTES_PER_SIMULATION_F64 * itemsize // 8


def choose_chunk_size(
    n_points: int,
    n_traj: int,
    n_samples: int,
    *,
    memory_budget: float = 4 * 2**30,
    chunk_size: int | None = None,
    n_devices: int = 1,
    dtype=None,
) -> int:
    """Points per chunk: a multiple of ``n_devices`` whose simulations fit ``memory_budget``.

    Args:
        n_points: Points in the grid (the chunk is never larger, except for device padding).
        n_traj: Trajectories per point.
        n_samples: Samples per simulation (for the shared reference arrays).
        memory_budget: Bytes for one chunk's arrays.
        chunk_size: Requested points per chunk (rounded up to a multiple of ``n_devices``);
            default ``CHUNK_SIMULATIONS_PER_DEVICE × n_devices / n_traj``.
        n_devices: Devices a chunk is split over.
        dtype: Array dtype (default: JAX's float).

    Raises:
        ValueError: the budget does not hold one point per device, or ``chunk_size`` needs
            more than the budget.
    """
    if n_points < 1 or n_traj < 1 or n_devices < 1:
        raise ValueError(
            f"need n_points, n_traj, n_devices >= 1, got {n_points, n_traj, n_devices}"
        )
    per_sim = bytes_per_simulation(dtype)
    itemsize = np.dtype(jnp.result_type(float) if dtype is None else dtype).itemsize
    # references: argument + one transposed copy, replicated on every device
    shared = 2 * n_traj * n_samples * 4 * itemsize * n_devices
    fit = int((memory_budget - shared) // (per_sim * n_traj))
    if fit < n_devices:
        raise ValueError(
            f"memory_budget {memory_budget / 2**20:.1f} MiB holds no chunk: "
            f"{n_devices} point(s) x {n_traj} trajectories need "
            f"{(shared + per_sim * n_traj * n_devices) / 2**20:.1f} MiB"
        )
    if chunk_size is not None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        size = -(-min(chunk_size, n_points) // n_devices) * n_devices
        if size > fit:
            raise ValueError(
                f"chunk_size {chunk_size} needs ~{(shared + size * n_traj * per_sim) / 2**30:.2f}"
                f" GiB, more than memory_budget {memory_budget / 2**30:.2f} GiB"
            )
        return size
    cap = max(1, CHUNK_SIMULATIONS_PER_DEVICE // n_traj) * n_devices
    size = min(fit, cap, -(-n_points // n_devices) * n_devices)
    return max(n_devices, size // n_devices * n_devices)


def _as_points(ctrl: Controller, points, base, trajectories):
    """``(values {name: float64 (P,)}, base rows [gains per trajectory])``."""
    names = ctrl.gain_names
    if isinstance(points, ctrl.gains_type):
        if base is not None:
            raise ValueError("base is only used with a dict of varied gains, not a gains pytree")
        arrays = {f: np.asarray(v, dtype=float) for f, v in points._asdict().items()}
        bad = {f: a.shape for f, a in arrays.items() if a.ndim > 1}
        if bad:
            raise ValueError(f"gains leaves must be scalars or (n_points,), got shapes {bad}")
        lengths = {a.shape[0] for a in arrays.values() if a.ndim == 1}
        if len(lengths) > 1:
            raise ValueError(f"gains leaves have different lengths {sorted(lengths)}")
        n = lengths.pop() if lengths else 1
        values = {f: np.broadcast_to(a, (n,)).copy() for f, a in arrays.items()}
        rows = [ctrl.gains_type(**{f: float(a[0]) for f, a in values.items()})] * len(trajectories)
        return values, rows
    if isinstance(points, tuple) and hasattr(points, "_fields"):
        raise ValueError(
            f"controller {ctrl.name!r} takes {ctrl.gains_type.__name__}, "
            f"got {type(points).__name__}"
        )
    if not isinstance(points, Mapping):
        raise ValueError(
            f"points must be a dict {{gain: values}} or a {ctrl.gains_type.__name__} pytree, got "
            f"{type(points).__name__}"
        )
    if not points:
        raise ValueError("points: no gains to vary")
    unknown = [k for k in points if k not in names]
    if unknown:
        raise ValueError(f"unknown {ctrl.name} gain(s) {unknown}; valid: {', '.join(names)}")
    values = {k: np.asarray(v, dtype=float) for k, v in points.items()}
    shapes = {k: v.shape for k, v in values.items()}
    if any(len(s) != 1 for s in shapes.values()) or len(set(shapes.values())) != 1:
        raise ValueError(f"varied gains must be 1-D arrays of one length, got shapes {shapes}")
    if values[next(iter(values))].shape[0] < 1:
        raise ValueError("points: no gain sets (length 0)")
    if base is None:
        rows = [thesis_gains(ctrl.name, t) for t in trajectories]
    elif isinstance(base, ctrl.gains_type):
        rows = [base] * len(trajectories)
    elif isinstance(base, Mapping):
        missing = [t for t in trajectories if t not in base]
        if missing:
            raise ValueError(f"base has no gains for trajectory(ies) {missing}")
        rows = [base[t] for t in trajectories]
        for t, g in zip(trajectories, rows, strict=True):
            if not isinstance(g, ctrl.gains_type):
                raise ValueError(
                    f"base[{t!r}] must be {ctrl.gains_type.__name__}, got {type(g).__name__}"
                )
    else:
        raise ValueError(
            f"base must be None (thesis gains), a {ctrl.gains_type.__name__} or a dict "
            f"{{trajectory: gains}}, got {type(base).__name__}"
        )
    return values, rows


@lru_cache(maxsize=32)
def _chunk_fn(ctrl: Controller, names: tuple, substeps: int, integrator: str, mesh: Mesh):
    """Jitted ``(varied, base, samples, y0s, params, dt) -> rmse (n_traj, chunk)``, sharded.

    Trajectories are the outer ``vmap`` and points the inner one, so every array of the scan
    body is ``(n_traj, chunk)`` with the long, contiguous axis innermost: XLA vectorises the
    loops over it. (Points outer gives ``(chunk, n_traj)`` arrays whose inner loops run over
    only ``n_traj`` elements: 2.2× slower on CPU, measured.)
    """

    def one(varied, base, samples, y0, params, dt):
        gains = base._replace(**varied)
        return tracking_rmse(ctrl, gains, samples, y0, params, dt, substeps, 0.0, integrator)

    per_point = jax.vmap(one, in_axes=(0, None, None, None, None, None))
    per_traj = jax.vmap(per_point, in_axes=(None, 0, 0, 0, None, None))
    batch = NamedSharding(mesh, PartitionSpec(AXIS))
    rep = NamedSharding(mesh, PartitionSpec())
    out = NamedSharding(mesh, PartitionSpec(None, AXIS))
    return programs.jit(
        per_traj,
        name=f"grid.chunk[{ctrl.name}]",
        in_shardings=(batch, rep, rep, rep, rep, rep),
        out_shardings=out,
    )


def _put(x, sharding):
    """Place a host array (identical on every process) with ``sharding``."""
    x = np.asarray(x)
    if sharding.is_fully_addressable:
        return jax.device_put(x, sharding)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _fetch(a) -> np.ndarray:
    if a.is_fully_addressable:
        return np.asarray(a)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))


def _stack(rows, dtype):
    return jax.tree.map(lambda *a: np.asarray(a, dtype=dtype), *rows)


def evaluate_grid(
    controller: str | Controller,
    points,
    trajectories: Sequence = ("yd1", "yd2", "yd3", "yd4", "yd5", "yd6"),
    *,
    base=None,
    params: PlantParams | None = None,
    dt: float = TS,
    duration: float | None = None,
    substeps: int = 2,
    integrator: str = "ros2",
    memory_budget: float = 4 * 2**30,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    trace_points: Sequence[int] | None = None,
    callback: Callable[[GridProgress], Any] | None = None,
) -> GridResult:
    """RMSE of every gain set in ``points`` on every trajectory, in chunks, over all devices.

    Args:
        controller: ``"pid"``, ``"smc"``, ``"npid"`` or a :class:`Controller`.
        points: ``{gain: values (n_points,)}`` (other fields from ``base``), or a gains pytree
            with leaves ``(n_points,)`` or scalars (see module doc); e.g. :func:`grid_points`.
        trajectories: Reference names or :class:`~pneujax.Reference` objects (same duration, or
            pass ``duration``).
        base: Fixed gains: ``None`` (the thesis' gains of each trajectory), one gains pytree, or
            ``{trajectory name: gains}``.
        params: Plant parameters (default :class:`PlantParams`).
        dt: Sample time, s.
        duration: Run length, s (default: the references', 20 s).
        substeps: Integrator steps per sample.
        integrator: ``"ros2"`` or ``"rk4"``.
        memory_budget: Bytes for one chunk (default 4 GiB); see :func:`choose_chunk_size`.
        chunk_size: Points per chunk (default: chosen from the budget and a cache-friendly cap).
        devices: Devices to shard over (default ``jax.devices()``, all processes').
        trace_points: Indices of up to a few points whose traces to return (after the grid;
            at most :data:`MAX_TRACE_SIMULATIONS` simulations, and within the budget).
        callback: Called with a :class:`GridProgress` after each chunk; raising
            ``KeyboardInterrupt`` in it stops the grid like Ctrl-C.

    Returns:
        :class:`GridResult`; after an interrupt, the partial results (``done`` mask,
        ``status == RESULTS.interrupted``, no traces).

    Raises:
        ValueError: unknown controller/gain/trajectory, bad shapes, a budget too small, too
            many trace points.
    """
    t_start = time.perf_counter()
    ctrl = get_controller(controller)
    refs, traj_names = _check_trajectories(trajectories)
    values, rows = _as_points(ctrl, points, base, traj_names)
    n_points = int(next(iter(values.values())).shape[0])
    n_traj = len(refs)
    note_runs(n_points * n_traj)
    dtype = np.dtype(jnp.result_type(float))
    params = PlantParams() if params is None else params

    samples, y0s = stack_references(refs, dt, duration)
    n_samples = int(samples.shape[1])
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), (AXIS,))
    size = choose_chunk_size(
        n_points,
        n_traj,
        n_samples,
        memory_budget=memory_budget,
        chunk_size=chunk_size,
        n_devices=len(devices),
        dtype=dtype,
    )
    trace_idx = _check_trace_points(trace_points, n_points, n_traj, n_samples, dtype, memory_budget)

    fn = _chunk_fn(ctrl, tuple(values), substeps, integrator, mesh)
    inputs = _place_inputs(mesh, rows, samples, y0s, params, dt, dtype)
    clock = _Clock(t_start, n_points, size, n_traj * n_samples)
    rmse, done, interrupted = _run_chunks(fn, inputs, values, mesh, size, dtype, clock, callback)

    traces = None
    if trace_idx is not None and not interrupted:
        traces = _traces(
            ctrl, values, trace_idx, rows, samples, y0s, params, dt, substeps, integrator, dtype
        )
    return GridResult(
        controller=ctrl.name,
        trajectories=traj_names,
        values=values,
        base=tuple(rows),
        rmse=rmse,
        done=done,
        status=RESULTS.interrupted if interrupted else RESULTS.successful,
        chunk_size=size,
        n_devices=len(devices),
        n_samples=n_samples,
        dtype=str(dtype),
        wall_s=time.perf_counter() - t_start,
        traces=traces,
        trace_points=trace_idx,
    )


def _check_trajectories(trajectories) -> tuple[list, tuple[str, ...]]:
    """The :class:`~pneujax.Reference` objects and their names; none or a repeat is an error."""
    refs = [get_reference(t) for t in trajectories]
    if not refs:
        raise ValueError("no trajectories given")
    names = tuple(r.name for r in refs)
    if len(set(names)) != len(names):
        raise ValueError(f"trajectory listed twice in {list(names)}")
    return refs, names


def _check_trace_points(trace_points, n_points, n_traj, n_samples, dtype, memory_budget):
    """``trace_points`` as indices in ``0..n_points-1`` (``None`` if not given).

    Raises:
        ValueError: an index out of range, or more traces than :data:`MAX_TRACE_SIMULATIONS`
            simulations or than fit into ``memory_budget`` (bytes).
    """
    if trace_points is None:
        return None
    idx = np.asarray(trace_points, dtype=int).reshape(-1)
    if idx.size and (idx.min() < -n_points or idx.max() >= n_points):
        raise ValueError(f"trace_points must index 0..{n_points - 1}, got {idx}")
    idx = idx % n_points
    n_sims = idx.size * n_traj
    trace_bytes = n_sims * n_samples * 24 * dtype.itemsize
    if n_sims > MAX_TRACE_SIMULATIONS or trace_bytes > memory_budget:
        raise ValueError(
            f"traces of {idx.size} points x {n_traj} trajectories are too many "
            f"(at most {MAX_TRACE_SIMULATIONS} simulations within memory_budget)"
        )
    return idx


class _Inputs(NamedTuple):
    """The arguments shared by every chunk, replicated over the mesh."""

    base: Any
    samples: jax.Array
    y0s: jax.Array
    params: Any
    dt: jax.Array


def _place_inputs(mesh, rows, samples, y0s, params, dt, dtype) -> _Inputs:
    """Cast the shared arguments to ``dtype`` and replicate them over ``mesh``."""
    rep = NamedSharding(mesh, PartitionSpec())

    def put(a):
        return _put(np.asarray(a, dtype), rep)

    return _Inputs(
        base=jax.tree.map(put, _stack(rows, dtype)),
        samples=put(samples),
        y0s=put(y0s),
        params=jax.tree.map(put, params),
        dt=put(dt),
    )


class _Clock:
    """Progress of the chunk loop: wall time and throughput (:class:`GridProgress`)."""

    def __init__(self, t_start: float, n_points: int, size: int, steps_per_point: int):
        self.t_start, self.t_first = t_start, None
        self.n_points, self.size, self.steps_per_point = n_points, size, steps_per_point

    def report(self, chunk: int, n_chunks: int, done: int) -> GridProgress:
        """Progress after ``chunk`` of ``n_chunks`` chunks, ``done`` points evaluated.

        The rate is over the chunks after the first (compilation excluded), the first chunk's
        rate until then.
        """
        now = time.perf_counter()
        if self.t_first is None:
            self.t_first = now
            rate = done / (now - self.t_start)
        else:
            rate = (done - min(self.size, self.n_points)) / (now - self.t_first)
        elapsed = now - self.t_start
        return GridProgress(
            chunk, n_chunks, done, self.n_points, elapsed, rate, rate * self.steps_per_point
        )


def _run_chunks(fn, inputs: _Inputs, values, mesh, size, dtype, clock: _Clock, callback):
    """Evaluate all chunks in order, keeping the next one queued while one runs.

    Returns:
        ``(rmse (n_points, n_traj), done (n_points,), interrupted)``; a ``KeyboardInterrupt``
        (Ctrl-C or raised by ``callback``) stops between chunks with the results so far.
    """
    n_points = clock.n_points
    n_traj = int(inputs.samples.shape[0])
    batch = NamedSharding(mesh, PartitionSpec(AXIS))
    rmse = np.full((n_points, n_traj), np.nan)
    done = np.zeros(n_points, bool)
    starts = list(range(0, n_points, size))

    def dispatch(start):
        idx = np.minimum(np.arange(start, start + size), n_points - 1)  # pad with the last point
        varied = {k: _put(v[idx].astype(dtype), batch) for k, v in values.items()}
        return fn(varied, *inputs)

    try:
        pending = dispatch(starts[0])
        for i, start in enumerate(starts):
            current = pending
            if i + 1 < len(starts):
                pending = dispatch(starts[i + 1])  # queue the next chunk while this one runs
            out = _fetch(current)  # (n_traj, chunk)
            stop = min(start + size, n_points)
            rmse[start:stop] = out[:, : stop - start].T
            done[start:stop] = True
            progress = clock.report(i + 1, len(starts), stop)
            if callback is not None:
                callback(progress)
    except KeyboardInterrupt:
        return rmse, done, True
    return rmse, done, False


@lru_cache(maxsize=32)
def _traces_fn(ctrl: Controller, dt, substeps: int, integrator: str):
    """Jitted ``(varied, base, samples, y0s, params) -> SimResult (points, n_traj, ...)``."""

    def one(varied, base, s, y0, params):
        gains = base._replace(**varied)
        return rollout(ctrl, gains, s, y0, params, dt, substeps, 0.0, integrator)

    per_traj = jax.vmap(one, in_axes=(None, 0, 0, 0, None))
    return programs.jit(
        jax.vmap(per_traj, in_axes=(0, None, None, None, None)), name=f"grid.traces[{ctrl.name}]"
    )


def _traces(ctrl, values, idx, rows, samples, y0s, params, dt, substeps, integrator, dtype):
    """Traces of the points ``idx`` × all trajectories (small; one device)."""
    fn = _traces_fn(ctrl, dt, substeps, integrator)
    varied = {k: jnp.asarray(v[idx], dtype) for k, v in values.items()}
    return fn(
        varied,
        jax.tree.map(jnp.asarray, _stack(rows, dtype)),
        jnp.asarray(samples, dtype),
        jnp.asarray(y0s, dtype),
        jax.tree.map(lambda a: jnp.asarray(a, dtype), params),
    )
