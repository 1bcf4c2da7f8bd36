"""Check an exported module against the simulator: compile it, load it, replay a run.

* :func:`compile_module` builds an :class:`ExportedModule` with the system's C compiler under the
  export's flags (``-std=c99 -Wall -Wextra -Werror -pedantic``) into a shared library and loads
  it with :mod:`ctypes` (:class:`CController`);
* :func:`measured_inputs` gives the measurements ``[y, p1, p2]`` a closed-loop
  :func:`pneujax.simulate` run's controller saw, sample for sample: the run's true ``y, p1, p2``
  through the plant's sensors (:func:`pneujax.plant.measure`: encoder quantum, pressure noise
  drawn from the run's key as the simulator draws it, pressure quantum);
* :func:`open_loop_commands` feeds a :class:`CController` a measurement sequence;
* :func:`closed_loop` runs a :class:`CController` in the loop with the JAX plant, one sample at
  a time (:func:`pneujax.plant.plant_step`, jitted once), with the simulator's timing: measure at
  ``t_k``, command, hold over ``[t_k, t_k + dt)``.

Not for a user's extra ``noise_std``: the replay covers the plant's own sensor model.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._module import ExportedModule

CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic")
"""The flags every exported module must build under without a warning."""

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
                   opt: str = "-O2") -> CController:  # fmt: skip
    """Write ``module`` into ``folder`` (a new temporary one by default), build it as a shared
    library with ``cc`` under :data:`CFLAGS` and load it.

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
    cmd = [cc, *CFLAGS, opt, "-shared", "-fPIC", "-o", lib, src, "-lm"]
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
"""The controllers :func:`closed_loop` is running, by ``id`` (the scan's callbacks look them up,
so one compiled loop serves every controller)."""


def _c_init(cid, meas, r):
    ctrl = _LOOP_CONTROLLERS[int(cid)]
    ctrl.init(np.asarray(meas), np.asarray(r))
    return np.zeros((), np.asarray(meas).dtype)


def _c_step(cid, meas, r):
    ctrl = _LOOP_CONTROLLERS[int(cid)]
    return np.asarray(ctrl.step(np.asarray(meas), np.asarray(r)), np.asarray(meas).dtype)


@partial(jax.jit, static_argnames=("substeps", "integrator"))
def _loop(cid, ref, y0, params, xi, dt, substeps, integrator):
    from jax.experimental import io_callback

    from .._open_loop import rest_state
    from ..plant import measure, plant_init, plant_step, spool_discretisation

    dtype = ref.dtype
    out_t = jax.ShapeDtypeStruct((), dtype)
    x = plant_init(rest_state(y0, params), dtype)
    spool = spool_discretisation(params, dt / substeps)
    m0 = jnp.stack(measure(x, params, xi[0]))
    go = io_callback(_c_init, out_t, cid, m0, ref[0], ordered=True)

    def body(x, inp):
        r, xi_k = inp
        meas = jnp.stack(measure(x, params, xi_k))
        u = io_callback(_c_step, out_t, cid, meas, r, ordered=True)
        return plant_step(x, u, params, dt, substeps, integrator, spool), (x.y, u)

    _, (ys, us) = jax.lax.scan(body, x, (ref + 0 * go, xi))
    return ys, us


def closed_loop(ctrl: CController, reference, params, *, dt: float | None = None,
                substeps: int = 2, integrator: str = "ros2", duration=None,
                key=None, samples: int | None = None) -> ClosedLoop:  # fmt: skip
    """Run ``ctrl`` in the loop with the plant ``params`` on ``reference`` (a name or a
    :class:`pneujax.Reference`), one sample at a time, as :func:`pneujax.simulate` does (rest
    start at the reference's start, sensor noise from ``key``, default key 0). ``samples``:
    run only the first ``samples`` samples of the run of ``duration`` (with that run's noise
    draws, so the result is the start of the full run).

    The loop is a ``lax.scan`` over the JAX plant (:func:`pneujax.plant.plant_step`) whose body
    calls the C ``init``/``step`` through ordered :func:`jax.experimental.io_callback` (the C
    state lives in ``ctrl``): one program, compiled once per process and plant structure.
    """
    from .._simulate import reference_arrays
    from ..plant import default_key, pressure_noise

    dt = ctrl.module.dt if dt is None else dt
    ref, y0 = reference_arrays(reference, dt, duration)
    n = ref.shape[0]
    # The same draws as the simulator's (the shape decides the stream: exactly n rows).
    xi = pressure_noise(default_key() if key is None else key, n, params, ref.dtype)
    if samples is not None:
        ref, xi = ref[:samples], xi[:samples]
    cid = id(ctrl)
    _LOOP_CONTROLLERS[cid] = ctrl
    try:
        ys, us = _loop(np.int64(cid), ref, y0, params, xi, dt, substeps, integrator)
        ys, us = np.asarray(ys), np.asarray(us)
    finally:
        del _LOOP_CONTROLLERS[cid]
    rmse = float(np.sqrt(np.mean((ys - np.asarray(ref)[:, 0]) ** 2)))
    return ClosedLoop(ys, us, rmse)
