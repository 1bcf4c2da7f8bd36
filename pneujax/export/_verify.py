"""Check an exported module against the simulator: compile it, load it, replay a run.

* :func:`compile_module` builds an :class:`ExportedModule` with the system's C compiler under the
  export's flags (``-std=c99 -Wall -Wextra -Werror -pedantic``) into a shared library and loads
  it with :mod:`ctypes` (:class:`CController`);
* :func:`measured_inputs` gives the measurements ``[y, p1, p2]`` a closed-loop
  :func:`pneujax.simulate` run's controller saw, sample for sample: the run's true ``y, p1, p2``
  through the plant's sensors (:func:`pneujax.plant.measure`: encoder quantum, pressure noise
  drawn from the run's key as the simulator draws it, pressure quantum);
* :func:`open_loop_commands` feeds a :class:`CController` a measurement sequence;
* :func:`closed_loops` (:func:`closed_loop` for one) runs C controllers in the loop with the
  JAX plant, one sample at a time (:func:`pneujax.plant.plant_step`, one compiled scan), with
  the simulator's timing: measure at ``t_k``, command, hold over ``[t_k, t_k + dt)``.

Not for a user's extra ``noise_std``: the replay covers the plant's own sensor model.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile
from functools import cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._module import ExportedModule

CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic")
"""The flags every exported module must build under without a warning."""


@cache
def xla_fuses_multiply_add() -> bool:
    """Whether XLA, as configured in this process, evaluates ``a*b + c`` as one fused
    multiply-add: a tiny jitted probe on values where the two differ (``(1+2⁻³⁰)(1−2⁻³⁰) − 1`` is
    ``−2⁻⁶⁰`` fused, 0 unfused). XLA's CPU backend fuses at its default optimisation level on a
    CPU with FMA, and not with ``JAX_DISABLE_MOST_OPTIMIZATIONS=1`` (the suite's setting)."""
    a = np.asarray(1 + 2.0**-30)
    b = np.asarray(1 - 2.0**-30)
    with jax.enable_x64(True):
        r = jax.jit(lambda a, b, c: a * b + c)(a, b, np.asarray(-1.0))
        return float(r) != 0.0


def xla_arithmetic_flags() -> list[str]:
    """C compiler flags that make the module's arithmetic XLA's, as configured in this process.

    Where XLA contracts ``a*b + c`` into a fused multiply-add (one rounding;
    :func:`xla_fuses_multiply_add`), the checks build with ``-ffp-contract=fast`` (and ``-mfma``
    on x86-64); where it does not, with ``-ffp-contract=off`` (the C standard's default, each
    product and sum rounded). Both are correct IEEE evaluations, but a high-gain observer (the
    GPI's ``ω_o⁵ ≈ 3e11``) amplifies the last bit: measured on yd2, 0.05 V after 20 s when the C
    and XLA disagree on fusion, 0 when they agree. A bench target computes the law just as
    correctly either way, but bit for bit as the simulator only with the same fusion.
    """
    import platform

    if not xla_fuses_multiply_add():
        return ["-ffp-contract=off"]
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64"):
        return ["-ffp-contract=fast", "-mfma"]
    return ["-ffp-contract=fast"]


_CTYPES = {"double": ctypes.c_double, "float": ctypes.c_float, "int": ctypes.c_int}


def find_cc() -> str | None:
    """The system C compiler (``$CC``, else ``cc``, ``gcc``, ``clang``), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _struct(name: str, fields, ftype) -> type:
    cols = []
    for n, _, shape, *_ in fields:
        size = int(np.prod(shape)) if shape else 0
        cols.append((n, ftype * size if shape else ftype))
    return type(name, (ctypes.Structure,), {"_fields_": cols})


class CController:
    """A compiled exported module, loaded with ctypes (state and gains held here).

    Attributes:
        module: The :class:`ExportedModule`.
        lib: The loaded shared library.
        gains: The gains struct, filled by the module's ``..._tuned_gains``.
        state: The state struct.
    """

    def __init__(self, module: ExportedModule, lib_path: str):
        self.module = module
        self.lib = ctypes.CDLL(lib_path)
        ft = _CTYPES["float" if module.dtype == "float32" else "double"]
        self._ft = ft
        self._np = np.float32 if module.dtype == "float32" else np.float64
        gt = _struct("Gains", module.gain_fields, ft)
        st = _struct("State", module.state_fields, ft)
        self.gains, self.state = gt(), st()
        p = f"pneujax_{module.name}_"
        self._tuned = getattr(self.lib, p + "tuned_gains")
        self._init = getattr(self.lib, p + "init")
        self._step = getattr(self.lib, p + "step")
        args = [ctypes.POINTER(gt), ctypes.POINTER(st), ctypes.POINTER(ft), ctypes.POINTER(ft)]
        self._init.argtypes, self._init.restype = args, None
        self._step.argtypes, self._step.restype = args, ft
        self._tuned.argtypes, self._tuned.restype = [ctypes.POINTER(gt)], None
        self._tuned(ctypes.byref(self.gains))
        self._m, self._r = (ft * 3)(), (ft * 4)()

    def init(self, meas, ref) -> None:
        """``..._init`` at the first sample."""
        self._m[:], self._r[:] = [float(x) for x in meas], [float(x) for x in ref]
        self._init(ctypes.byref(self.gains), ctypes.byref(self.state), self._m, self._r)

    def step(self, meas, ref) -> float:
        """``..._step``: the command, V."""
        self._m[:], self._r[:] = [float(x) for x in meas], [float(x) for x in ref]
        return self._step(ctypes.byref(self.gains), ctypes.byref(self.state), self._m, self._r)


def compile_module(module: ExportedModule, folder: str | None = None, cc: str | None = None,
                   opt: str = "-O2", match_xla: bool = True) -> CController:  # fmt: skip
    """Write ``module`` into ``folder`` (a new temporary one by default), build it as a shared
    library with ``cc`` under :data:`CFLAGS` and load it; ``match_xla`` adds
    :func:`xla_arithmetic_flags` (FMA contraction as XLA's CPU backend does it).

    Raises:
        RuntimeError: no C compiler, or the build failed or warned (the compiler's output).
    """
    cc = cc or find_cc()
    if cc is None:
        raise RuntimeError("no C compiler found (cc, gcc, clang or $CC)")
    folder = folder or tempfile.mkdtemp(prefix=f"pneujax_{module.name}_")
    for name, text in module.files.items():
        with open(os.path.join(folder, name), "w", encoding="utf-8") as f:
            f.write(text)
    src = os.path.join(folder, f"pneujax_{module.name}.c")
    lib = os.path.join(folder, f"libpneujax_{module.name}.so")
    extra = xla_arithmetic_flags() if match_xla else []
    cmd = [cc, *CFLAGS, opt, *extra, "-shared", "-fPIC", "-o", lib, src, "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0 or r.stderr.strip():
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr}")
    return CController(module, lib)


def measured_inputs(result, params, key=None) -> np.ndarray:
    """``(n, 3)`` measurements ``[y, p1, p2]`` (m, Pa, Pa) that the controller of a
    :func:`pneujax.simulate` run (without ``noise_std``) saw: its traces through the sensors."""
    from ..plant import PlantState, default_key, measure, pressure_noise

    y = jnp.asarray(result.y)
    n = y.shape[0]
    xi = pressure_noise(default_key() if key is None else key, n, params, y.dtype)
    zero = jnp.zeros_like(y)
    state = PlantState(y, result.v, result.p1, result.p2, zero, zero, zero, None)
    return np.stack([np.asarray(m) for m in measure(state, params, xi.T)], axis=1)


def open_loop_commands(ctrl: CController, meas, ref) -> np.ndarray:
    """The C commands (V) over the measurement sequence ``meas`` (n, 3) and reference ``ref``
    (n, 4): ``init`` at sample 0, then ``step`` at every sample."""
    meas, ref = np.asarray(meas, float), np.asarray(ref, float)
    ctrl.init(meas[0], ref[0])
    return np.array([ctrl.step(m, r) for m, r in zip(meas, ref, strict=True)])


class ClosedLoop(NamedTuple):
    """A closed-loop run of a C controller on the JAX plant.

    Attributes:
        y: Position at each sample, m.
        u: Command, V.
        rmse: RMSE (5.7) of ``y − y_d``, m.
    """

    y: np.ndarray
    u: np.ndarray
    rmse: float


_LOOP_CONTROLLERS: dict[int, CController] = {}
"""The controllers :func:`closed_loops` is running, by ``id`` (the scan's callbacks look them
up, so one compiled loop serves every controller of a batch size)."""


def _c_init(cids, meas, r):
    for cid, m, rk in zip(np.asarray(cids), np.asarray(meas), np.asarray(r), strict=True):
        _LOOP_CONTROLLERS[int(cid)].init(m, rk)
    return np.zeros(np.shape(cids), np.asarray(meas).dtype)


def _c_step(cids, meas, r):
    meas, r = np.asarray(meas), np.asarray(r)
    out = [_LOOP_CONTROLLERS[int(c)].step(m, rk) for c, m, rk in zip(cids, meas, r, strict=True)]
    return np.asarray(out, meas.dtype)


@partial(jax.jit, static_argnames=("substeps", "integrator"))
def _loop(cids, ref, y0, params, xi, dt, substeps, integrator):
    """``B`` closed loops in one scan: ``ref`` (B, n, 4), ``y0`` (B,), ``xi`` (B, n, 2)."""
    from jax.experimental import io_callback

    from .._open_loop import rest_state
    from ..plant import measure, plant_init, plant_step, spool_discretisation

    dtype = ref.dtype
    out_t = jax.ShapeDtypeStruct(cids.shape, dtype)
    x = jax.vmap(lambda y: plant_init(rest_state(y, params), dtype))(y0)
    spool = spool_discretisation(params, dt / substeps)

    def sense(x, xi_k):
        return jax.vmap(lambda xb, eb: jnp.stack(measure(xb, params, eb)))(x, xi_k)

    go = io_callback(_c_init, out_t, cids, sense(x, xi[:, 0]), ref[:, 0], ordered=True)

    def body(x, inp):
        r, xi_k = inp
        u = io_callback(_c_step, out_t, cids, sense(x, xi_k), r, ordered=True)
        step = jax.vmap(lambda xb, ub: plant_step(xb, ub, params, dt, substeps, integrator, spool))
        return step(x, u), (x.y, u)

    inputs = (jnp.swapaxes(ref, 0, 1) + 0 * go[None, :, None], jnp.swapaxes(xi, 0, 1))
    _, (ys, us) = jax.lax.scan(body, x, inputs)
    return ys.T, us.T


def closed_loops(ctrls, references, params, *, dt: float | None = None, substeps: int = 2,
                 integrator: str = "ros2", duration=None, key=None,
                 samples: int | None = None) -> list[ClosedLoop]:  # fmt: skip
    """Run each C controller of ``ctrls`` in the loop with the plant ``params`` on the reference
    of the same position in ``references`` (names or :class:`pneujax.Reference`, all of one
    length), one sample at a time, as :func:`pneujax.simulate` does each run: rest start at the
    reference's start, sensor noise from ``key`` (default key 0, the same draws as ``simulate``
    of that reference). ``samples``: only the first ``samples`` samples of the run of
    ``duration`` (with that run's noise draws, so the result is the start of the full run).

    The runs are one ``lax.scan`` over the JAX plant (:func:`pneujax.plant.plant_step`,
    vmapped over the runs) whose body calls the C ``init``/``step`` of every run through one
    ordered :func:`jax.experimental.io_callback` (the C states live in ``ctrls``): one program
    per batch size and plant structure, compiled once per process.
    """
    from .._simulate import reference_arrays
    from ..plant import default_key, pressure_noise

    ctrls = list(ctrls)
    if len(ctrls) != len(references) or not ctrls:
        raise ValueError(f"{len(ctrls)} controllers for {len(references)} references")
    dt = ctrls[0].module.dt if dt is None else dt
    pairs = [reference_arrays(r, dt, duration) for r in references]
    n = {int(r.shape[0]) for r, _ in pairs}
    if len(n) != 1:
        raise ValueError(f"references of different lengths {sorted(n)}; pass duration")
    (n,) = n
    ref = jnp.stack([r for r, _ in pairs])
    y0 = jnp.asarray([y for _, y in pairs], ref.dtype)
    # The same draws as the simulator's (the shape decides the stream: exactly n rows).
    xi_1 = pressure_noise(default_key() if key is None else key, n, params, ref.dtype)
    xi = jnp.broadcast_to(xi_1, (len(ctrls), *xi_1.shape))
    if samples is not None:
        ref, xi = ref[:, :samples], xi[:, :samples]
    cids = [id(c) for c in ctrls]
    if len(set(cids)) != len(cids):
        raise ValueError("a controller object appears twice (its state is one)")
    _LOOP_CONTROLLERS.update(zip(cids, ctrls, strict=True))
    try:
        out = _loop(np.asarray(cids, np.int64), ref, y0, params, xi, dt, substeps, integrator)
        ys, us = (np.asarray(a) for a in out)
    finally:
        for c in cids:
            del _LOOP_CONTROLLERS[c]
    yd = np.asarray(ref)[:, :, 0]
    rmse = np.sqrt(np.mean((ys - yd) ** 2, axis=1))
    return [ClosedLoop(ys[b], us[b], float(rmse[b])) for b in range(len(ctrls))]


def closed_loop(ctrl: CController, reference, params, **kwargs) -> ClosedLoop:
    """One run of :func:`closed_loops` (same keyword arguments)."""
    return closed_loops([ctrl], [reference], params, **kwargs)[0]
