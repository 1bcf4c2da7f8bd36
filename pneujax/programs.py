"""The one place where pneujax builds its jitted entry points, and the record of what it compiled.

Every distinct compiled program costs a user 10-20 s on a cold 2-core CPU, so the programs a
run builds are a budget one can see. :func:`jit` wraps :func:`jax.jit`: on a call with a new
*key* (the values of the static arguments, and the tree structure, shapes, dtypes, weak types
and shardings of the dynamic ones) it traces, lowers and compiles through JAX's ahead-of-time
API (``jitted.trace(*args).lower().compile()``), timing each stage, keeps the executable for
that key and appends a :class:`Record` (name, key text, seconds, whether the persistent
compilation cache answered). A later call with the same key costs one dict lookup on a hashable
key, then the executable's own dispatch.

Inside a trace (``jit``, ``vmap``, ``grad`` of a caller: any dynamic leaf is a tracer) a program
is simply the plain jitted function, inlined into the caller's program: nothing is compiled or
recorded for it there.

Reading the record::

    with programs.recording() as rec:   # this block's own programs
        run_something()
    print(programs.summary(wall_s, rec.records))   # "compiled 3 programs in 41.2 s of a 90.0 s run"
    programs.write_record(path, rec.records)

:func:`records` is every program this process built. :func:`precompile` builds several
programs' executables with their XLA compilations on a thread pool (jaxlib releases the GIL
while compiling); tracing and lowering stay in sequence.

**Building ahead.** Inside :func:`building` (this thread only) a program call builds its
executable if no thread has it or is building it, and returns zeros of its outputs' shapes
without running anything: walking a later job's code there builds what that job will call,
with placeholder values (only shapes, dtypes, weak types and tree structure make a key).
:func:`prefetch` does that walk on a background thread while the caller computes, so the XLA
compilations of later work use a core the caller leaves idle. A call whose key is being built
by another thread waits for that build instead of building it twice; if that build fails, the
caller builds it itself (and sees the error, if there is one). A background build changes no
number: the executable is the one a build on the calling thread gives.

The library sets no JAX option: the persistent compilation cache is the caller's choice, and a
program it answers still counts here (``cache_hit`` True, small ``compile_s``).
"""

from __future__ import annotations

import atexit
import dataclasses
import inspect
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import jax
import numpy as np
from jax._src.array import ArrayImpl
from jax._src.core import Tracer
from jax.extend.core import Literal
from jax.sharding import SingleDeviceSharding

__all__ = [
    "Program",
    "Prefetch",
    "Record",
    "Recorder",
    "background_alive",
    "background_thread",
    "building",
    "host_eval",
    "jit",
    "precompile",
    "prefetch",
    "records",
    "recording",
    "stop_background",
    "summary",
    "write_record",
]

_LOCK = threading.RLock()
_RECORDS: list = []
_ACTIVE: list = []  # open recorders, innermost last
_HITS = threading.local()  # persistent-cache hits seen by this thread's current compile
_LISTENING = False
_LOCAL = threading.local()  # .building: inside building(); .stop: the Event that cancels it
_LOG = logging.getLogger(__name__)

_HIT_EVENT = "/jax/compilation_cache/cache_hits"


@dataclasses.dataclass(frozen=True)
class Record:
    """One compiled program.

    Attributes:
        name: The program's name (``"tuning.update"``).
        key: What keyed it: static arguments and the dynamic arguments' shapes, as text.
        trace_s: Seconds spent tracing to a jaxpr.
        lower_s: Seconds lowering to StableHLO.
        compile_s: Seconds of XLA compilation (or of the persistent cache's answer).
        cache_hit: Whether the persistent compilation cache answered the compilation.
        background: Whether it was built ahead, inside :func:`building` (e.g. by
            :func:`prefetch`'s thread), rather than by the call that needed it.
    """

    name: str
    key: str
    trace_s: float
    lower_s: float
    compile_s: float
    cache_hit: bool
    background: bool = False

    @property
    def total_s(self) -> float:
        return self.trace_s + self.lower_s + self.compile_s


class Recorder:
    """What a :func:`recording` block did with programs.

    Attributes:
        records: The programs built while the block was open, in order.
        used: ``{(name, key text)}`` of every program called while the block was open, built
            there or earlier in the process (what the block *needs*: the same set on a cold or
            a warm process, which makes it the number a program budget is checked against).
        calls: ``{(name, key text): calls}`` of those programs (how often each ran).
    """

    def __init__(self):
        self.records: list[Record] = []
        self._used: dict = {}
        self._calls: dict = {}

    @property
    def used(self) -> set:
        return set(self._used.values())

    @property
    def calls(self) -> dict:
        return {self._used[i]: n for i, n in self._calls.items()}

    def _use(self, program, key) -> None:
        ident = (id(program), key)
        if ident not in self._used:
            self._used[ident] = (program.name, program.key_text(key))
            self._calls[ident] = 0
        self._calls[ident] += 1


@contextmanager
def recording():
    """Context manager yielding a :class:`Recorder` of the programs built inside the block
    (nested blocks each see their own and their inner blocks' programs)."""
    rec = Recorder()
    with _LOCK:
        _ACTIVE.append(rec)
    try:
        yield rec
    finally:
        with _LOCK:
            _ACTIVE.remove(rec)


def records() -> list[Record]:
    """Every program this process has built, in order."""
    with _LOCK:
        return list(_RECORDS)


def summary(wall_s: float, recs=None) -> str:
    """``"compiled N programs in T s of a W s run"``: ``T`` the tracing, lowering and
    compilation seconds of ``recs`` (default: :func:`records`), ``W`` = ``wall_s``; with
    ``" (B s of them ahead, in the background)"`` when some were built ahead
    (:attr:`Record.background`: those seconds overlap the run's other work, so ``T`` may
    exceed ``W``)."""
    recs = records() if recs is None else list(recs)
    total = sum(r.total_s for r in recs)
    ahead = sum(r.total_s for r in recs if r.background)
    n = len(recs)
    text = f"compiled {n} program{'s' if n != 1 else ''} in {total:.1f} s"
    if ahead:
        text += f" ({ahead:.1f} s of them ahead, in the background)"
    return f"{text} of a {wall_s:.1f} s run"


def write_record(path, recs=None, wall_s: float | None = None) -> None:
    """Write ``recs`` (default: :func:`records`) as JSON: ``{"programs": [Record fields...],
    "n_programs", "trace_s", "lower_s", "compile_s", "wall_s"}``."""
    recs = records() if recs is None else list(recs)
    doc = {
        "n_programs": len(recs),
        "n_background": sum(r.background for r in recs),
        "trace_s": sum(r.trace_s for r in recs),
        "lower_s": sum(r.lower_s for r in recs),
        "compile_s": sum(r.compile_s for r in recs),
        "wall_s": wall_s,
        "programs": [dataclasses.asdict(r) for r in recs],
    }
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")


def _listen():
    """Count persistent-cache hits per thread (registered once, on the first build)."""
    global _LISTENING
    with _LOCK:
        if _LISTENING:
            return
        _LISTENING = True

    def on_event(event, **_):
        if event == _HIT_EVENT:
            _HITS.n = getattr(_HITS, "n", 0) + 1

    jax.monitoring.register_event_listener(on_event)


def _add(record: Record) -> None:
    with _LOCK:
        _RECORDS.append(record)
        for rec in _ACTIVE:
            rec.records.append(record)


def _leaf_key(x):
    """Hashable abstract value of one dynamic leaf; None for a tracer."""
    t = type(x)
    if t is ArrayImpl:
        s = x.sharding
        return (x.shape, x.dtype, x.weak_type, None if type(s) is SingleDeviceSharding else s)
    if t is np.ndarray or isinstance(x, np.generic):
        return (x.shape, x.dtype, False, None)
    if isinstance(x, Tracer):
        return None
    if isinstance(x, jax.Array):
        return (x.shape, x.dtype, x.weak_type, x.sharding)
    return t  # a Python scalar: weakly typed, its value is not part of the program


def _shape_text(k) -> str:
    if isinstance(k, tuple):
        shape, dtype, weak, _ = k
        return f"{np.dtype(dtype).name}[{','.join(map(str, shape))}]{'~' if weak else ''}"
    return k.__name__


class Program:
    """A jitted function that records and keeps one executable per key (:func:`jit`).

    Attributes:
        name: The program's name in the record.
        jitted: The plain ``jax.jit`` function (what runs inside a caller's trace).
    """

    def __init__(self, fn, name: str, static_argnums=(), static_argnames=(),
                 compiler_options: dict | None = None, **jit_kwargs):  # fmt: skip
        self.compiler_options = dict(compiler_options) if compiler_options else None
        if isinstance(static_argnums, int):
            static_argnums = (static_argnums,)
        if isinstance(static_argnames, str):
            static_argnames = (static_argnames,)
        self.name = str(name)
        nums, names = set(static_argnums), set(static_argnames)
        try:
            params = list(inspect.signature(fn).parameters.values())
        except (TypeError, ValueError):
            params = []
        for i, p in enumerate(params):
            if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD):
                if p.name in names:
                    nums.add(i)
                elif i in nums:
                    names.add(p.name)
        self._static_nums = frozenset(nums)
        self._static_names = frozenset(names)
        # both given in full (jax infers neither from the other when both are passed)
        self.jitted = jax.jit(
            fn, static_argnums=tuple(sorted(nums)), static_argnames=tuple(sorted(names)),
            **jit_kwargs,
        )  # fmt: skip
        self._exes: dict = {}
        self._inflight: dict = {}  # key -> threading.Event set when that build ends
        self._outs: dict = {}  # key -> output shapes (what building() returns zeros of)
        self.__wrapped__ = self.jitted
        self.__doc__ = getattr(fn, "__doc__", None)
        self.__name__ = getattr(fn, "__name__", self.name)

    # -- keys --------------------------------------------------------------------------
    def _split(self, args, kwargs):
        """``(static key part, dynamic args, dynamic kwargs)``."""
        sn, sk = self._static_nums, self._static_names
        if sn:
            statics = tuple((i, a) for i, a in enumerate(args) if i in sn)
            args = tuple(a for i, a in enumerate(args) if i not in sn)
        else:
            statics = ()
        if kwargs and sk:
            statics += tuple((k, v) for k, v in kwargs.items() if k in sk)
            kwargs = {k: v for k, v in kwargs.items() if k not in sk}
        return statics, args, kwargs

    def _key(self, statics, args, kwargs):
        leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
        keys = []
        for x in leaves:
            k = _leaf_key(x)
            if k is None:
                return None
            keys.append(k)
        return statics, treedef, tuple(keys)

    def key_text(self, key) -> str:
        statics, _, leaves = key
        st = ", ".join(f"{k}={v!r}" if isinstance(k, str) else f"#{k}={v!r}" for k, v in statics)
        st = st if len(st) <= 160 else st[:157] + "..."
        shapes = " ".join(_shape_text(k) for k in leaves)
        shapes = shapes if len(shapes) <= 240 else shapes[:237] + "..."
        return f"{st}; {shapes}" if st else shapes

    # -- building ----------------------------------------------------------------------
    def _lower(self, args, kwargs, key=None):
        t0 = time.perf_counter()
        traced = self.jitted.trace(*args, **kwargs)
        t1 = time.perf_counter()
        if key is not None:
            self._outs[key] = traced.out_info
        lowered = traced.lower()
        t2 = time.perf_counter()
        return lowered, t1 - t0, t2 - t1

    def _compile(self, lowered):
        _listen()
        _HITS.n = 0
        t0 = time.perf_counter()
        exe = lowered.compile(compiler_options=self.compiler_options)
        dt = time.perf_counter() - t0
        return exe, dt, getattr(_HITS, "n", 0) > 0

    def _store(self, key, exe, trace_s, lower_s, compile_s, hit):
        with _LOCK:
            if key in self._exes:  # built meanwhile by another thread: keep the first
                return self._exes[key]
            self._exes[key] = exe
        ahead = getattr(_LOCAL, "building", False)
        _add(Record(self.name, self.key_text(key), trace_s, lower_s, compile_s, hit, ahead))
        return exe

    def _build(self, key, args, kwargs, wait: bool = True):
        """The executable of ``key``, built here unless another thread has it or is building
        it: then wait for that build (``wait``; if it failed, build here) or return None."""
        with _LOCK:
            exe = self._exes.get(key)
            if exe is not None:
                return exe
            done = self._inflight.get(key)
            mine = done is None
            if mine:
                done = self._inflight[key] = threading.Event()
        if not mine:
            if not wait:
                return None
            done.wait()
            exe = self._exes.get(key)
            return exe if exe is not None else self._build(key, args, kwargs)
        try:
            lowered, tr, lo = self._lower(args, kwargs, key)
            exe, co, hit = self._compile(lowered)
            return self._store(key, exe, tr, lo, co, hit)
        finally:
            with _LOCK:
                self._inflight.pop(key, None)
            done.set()

    def _placeholder(self, key, args, kwargs):
        """Zeros (numpy) of the outputs' shapes and dtypes at ``key``: what a call inside
        :func:`building` returns."""
        out = self._outs.get(key)
        if out is None:
            out = self._outs[key] = self.jitted.eval_shape(*args, **kwargs)
        return jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), out)

    def __call__(self, *args, **kwargs):
        statics, dargs, dkwargs = self._split(args, kwargs)
        try:
            key = self._key(statics, dargs, dkwargs)
            exe = self._exes.get(key) if key is not None else None
        except TypeError:  # an unhashable static value: let jax say so
            return self.jitted(*args, **kwargs)
        if key is None:  # inside a caller's trace: inline the plain jitted function
            return self.jitted(*args, **kwargs)
        serial = getattr(threading.current_thread(), "_pneujax_serial", None)
        if serial is not None and (_SHUTDOWN.is_set() or serial < _STOP_BELOW[0]):
            raise _Stopped  # the process is ending, or its run is done: no new build nor run
        if getattr(_LOCAL, "building", False):  # build only (building(), prefetch())
            stop = getattr(_LOCAL, "stop", None)
            if stop is not None and stop.is_set():
                raise _Stopped
            if exe is None:
                self._build(key, args, kwargs, wait=False)
            return self._placeholder(key, args, kwargs)
        if exe is None:
            exe = self._build(key, args, kwargs)
        if _ACTIVE:  # a recording block is open: note the use (cheap: a dict lookup)
            for rec in tuple(_ACTIVE):
                rec._use(self, key)
        return exe(*dargs, **dkwargs)

    # -- what jax.jit offers too -------------------------------------------------------
    def trace(self, *args, **kwargs):
        return self.jitted.trace(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def eval_shape(self, *args, **kwargs):
        return self.jitted.eval_shape(*args, **kwargs)

    def _cache_size(self) -> int:
        """Executables built so far (one per key)."""
        return len(self._exes)

    def __repr__(self):
        return f"Program({self.name!r}, {len(self._exes)} built)"


def jit(fn=None, *, name: str | None = None, static_argnums=(), static_argnames=(),
        compiler_options: dict | None = None, **jit_kwargs):  # fmt: skip
    """``jax.jit(fn, ...)`` as a recorded :class:`Program` named ``name`` (default: the
    function's module and name). Usable as a decorator: ``@programs.jit(name="x")``.
    ``compiler_options``: XLA options of its compilations (``Lowered.compile``'s), e.g.
    :data:`CHEAP`."""
    if fn is None:
        return lambda f: jit(f, name=name, static_argnums=static_argnums,
                             static_argnames=static_argnames, compiler_options=compiler_options,
                             **jit_kwargs)  # fmt: skip
    if name is None:
        name = f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__name__', 'fn')}"
    return Program(fn, name, static_argnums, static_argnames, compiler_options, **jit_kwargs)


def precompile(jobs, workers: int | None = None) -> int:
    """Build the executables of ``jobs`` = ``[(program, args)]`` or ``[(program, args,
    kwargs)]``: trace and lower each in sequence, then run the XLA compilations on a thread
    pool of ``workers`` threads (default: one per CPU, at most the number of jobs). Jobs whose
    key is built already are skipped. Returns the number of programs built."""
    todo, seen = [], set()
    for job in jobs:
        prog, args = job[0], tuple(job[1])
        kwargs = dict(job[2]) if len(job) > 2 else {}
        statics, dargs, dkwargs = prog._split(args, kwargs)
        key = prog._key(statics, dargs, dkwargs)
        if key is None or key in prog._exes or (id(prog), key) in seen:
            continue
        seen.add((id(prog), key))
        lowered, tr, lo = prog._lower(args, kwargs, key)
        todo.append((prog, key, lowered, tr, lo))
    if not todo:
        return 0
    import os

    n = workers or min(len(todo), os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=max(1, n)) as pool:
        built = list(pool.map(lambda t: t[0]._compile(t[2]), todo))
    for (prog, key, _, tr, lo), (exe, co, hit) in zip(todo, built, strict=True):
        prog._store(key, exe, tr, lo, co, hit)
    return len(todo)


def _broadcast_in_dim(x, *, shape, broadcast_dimensions, **_):
    expanded = [1] * len(shape)
    for i, d in enumerate(broadcast_dimensions):
        expanded[d] = x.shape[i]
    return np.broadcast_to(x.reshape(expanded), shape).copy()


_HOST_RULES = {
    "broadcast_in_dim": _broadcast_in_dim,
    "convert_element_type": lambda x, *, new_dtype, **_: np.asarray(x, new_dtype),
    "copy": lambda x, **_: np.array(x),
    "copy_p": lambda x, **_: np.array(x),
    "neg": lambda x, **_: np.negative(x),
    "add": lambda x, y, **_: np.add(x, y),
    "sub": lambda x, y, **_: np.subtract(x, y),
    "mul": lambda x, y, **_: np.multiply(x, y),
}
"""The primitives :func:`host_eval` evaluates with numpy: the ones that make arrays of a shape
(zeros, ones, a value broadcast) and exact scalar arithmetic."""


def host_eval(fn, *args):
    """``fn(*args)`` on concrete arrays, evaluated with numpy (outputs numpy, in the dtypes JAX
    gives) when its jaxpr holds only the primitives of :data:`_HOST_RULES`, else called as it
    is. An eager ``jnp`` operation compiles a small XLA program of its own per shape; an
    optimiser's ``init`` (zeros and ones of the parameters' shape, its hyperparameters) is such
    a function, and on a loaded machine its compilations cost seconds. Only tracing is done
    here (``jax.make_jaxpr``), nothing compiles."""
    closed, shapes = jax.make_jaxpr(fn, return_shape=True)(*args)
    jaxpr = closed.jaxpr
    if any(e.primitive.name not in _HOST_RULES for e in jaxpr.eqns):
        return fn(*args)
    env = {}

    def read(v):
        if isinstance(v, Literal):
            return np.asarray(v.val, v.aval.dtype)
        return env[v]

    for v, c in zip(jaxpr.constvars, closed.consts, strict=True):
        env[v] = np.asarray(c)
    for v, a in zip(jaxpr.invars, jax.tree_util.tree_leaves(args), strict=True):
        env[v] = np.asarray(a, v.aval.dtype)
    for e in jaxpr.eqns:
        out = _HOST_RULES[e.primitive.name](*map(read, e.invars), **e.params)
        (v,) = e.outvars
        env[v] = np.asarray(out, v.aval.dtype)
    outs = [read(v) for v in jaxpr.outvars]
    for o, v in zip(outs, jaxpr.outvars, strict=True):
        if o.shape != v.aval.shape:  # a rule's shape is not JAX's: let JAX compute it
            return fn(*args)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shapes), outs)


class _Stopped(Exception):
    """Raised inside a prefetch walk when its :class:`Prefetch` was stopped, and in a
    background thread (:func:`background_thread`) at its next program call once the process
    is ending."""


_SHUTDOWN = threading.Event()  # set at interpreter exit: background threads stop
_THREADS: list = []  # live background threads (background_thread)
_SERIALS = iter(range(1, 1 << 62))  # each background thread's serial number
_STOP_BELOW = [0]  # background threads of a lower serial stop (stop_background)


def background_thread(target, name: str) -> threading.Thread:
    """Start ``target()`` on a daemon thread that the process does not wait for while it
    works, and that stops at its next program call once the interpreter exits (an ``atexit``
    hook then waits for the builds already running, so that no thread is inside XLA while the
    interpreter tears down: a daemon thread killed inside a C++ call aborts the process)."""
    thread = threading.Thread(target=target, name=name, daemon=True)
    with _LOCK:
        _THREADS[:] = [t for t in _THREADS if t.is_alive()]
        _THREADS.append(thread)
    thread._pneujax_background = True
    with _LOCK:
        thread._pneujax_serial = next(_SERIALS)
    thread.start()
    return thread


def stop_background() -> None:
    """Every background thread started so far (:func:`background_thread`) starts no other
    program: it raises at its next program call (a build or run in progress ends first). For
    a budgeted run that is done (:func:`tuning.run_plan`): what it gave up on would only take
    the interpreter lock and the cores from what the caller does next. Later threads are not
    affected."""
    with _LOCK:
        _STOP_BELOW[0] = next(_SERIALS)


def background_alive() -> int:
    """How many background threads (:func:`background_thread`: prefetch walks, budgeted
    set-ups and warm-ups) are still running: what a command that is done may end without
    waiting for (``os._exit``, :func:`pneujax.cli.main`)."""
    with _LOCK:
        return sum(t.is_alive() for t in _THREADS)


def _drain() -> None:
    """At exit: no background thread starts another program (each raises at its next program
    call), and those inside a build or a run are waited for."""
    _SHUTDOWN.set()
    with _LOCK:
        threads = list(_THREADS)
    for t in threads:
        t.join()


atexit.register(_drain)


@contextmanager
def building():
    """Build only, on this thread: inside the block a program call builds its executable (if
    no thread has it or is building it) and returns zeros of its outputs' shapes and dtypes
    (numpy), running nothing. Code walked here sees placeholder values, so it should only
    *call* programs: what it computes from their outputs is meaningless. Nothing is noted in
    :attr:`Recorder.used` (the block runs nothing)."""
    before = getattr(_LOCAL, "building", False)
    _LOCAL.building = True
    try:
        yield
    finally:
        _LOCAL.building = before


class Prefetch:
    """Background threads that build the programs of ``items`` (:func:`prefetch`): each
    thread takes the next item not yet taken, in order, and walks it.

    Attributes:
        errors: ``[(item index, "Type: message")]`` of the items whose walk raised (the walk of
            that item stops there; the programs it did not reach are built by their caller
            when it needs them). Also logged (``logging``, warning level).
    """

    def __init__(self, items, workers: int = 1):
        self._items = list(items)
        self.errors: list = []
        self._stop = threading.Event()
        self._walked = [threading.Event() for _ in self._items]
        self._whole = [False] * len(self._items)  # walked to its end (not stopped, no error)
        self._next = 0
        self._running = max(1, int(workers))
        self._threads = [
            background_thread(self._run, "pneujax-prefetch") for _ in range(max(1, int(workers)))
        ]

    def _take(self):
        with _LOCK:
            i = self._next
            if self._stop.is_set() or i >= len(self._items):
                return None
            self._next += 1
            return i

    def _run(self) -> None:
        _LOCAL.stop = self._stop
        try:
            with building(), np.errstate(all="ignore"):
                while (i := self._take()) is not None:
                    try:
                        self._walk(self._items[i])
                        self._whole[i] = True
                    except _Stopped:
                        return
                    except Exception as err:  # never lost, never fatal: the caller builds it
                        self.errors.append((i, f"{type(err).__name__}: {err}"))
                        _LOG.warning("background build of item %d stopped: %s", i,
                                     self.errors[-1][1])  # fmt: skip
                    finally:
                        self._walked[i].set()
        finally:  # the last thread out, stopped or done: nobody waits for what will not come
            with _LOCK:
                self._running -= 1
                last = self._running == 0
            if last:
                for ev in self._walked:
                    ev.set()

    @staticmethod
    def _walk(item) -> None:
        if callable(item):
            item()
        else:
            prog, args = item[0], tuple(item[1])
            prog(*args, **(dict(item[2]) if len(item) > 2 else {}))

    @property
    def done(self) -> bool:
        """True once every item was walked (or the threads were stopped)."""
        return not any(t.is_alive() for t in self._threads)

    def wait(self, index: int, timeout: float | None = None) -> bool:
        """Wait at most ``timeout`` s until items ``0 … index`` were walked (or the walk
        ended); True if they were."""
        end = None if timeout is None else time.perf_counter() + max(timeout, 0.0)
        for ev in self._walked[: index + 1]:
            left = None if end is None else max(end - time.perf_counter(), 0.0)
            if not ev.wait(left):
                return False
        return True

    def walked(self, index: int) -> bool:
        """Whether items ``0 … index`` were each walked to their end (not stopped, no error):
        their programs are built."""
        return all(self._whole[: index + 1])

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the walk to end (at most ``timeout`` s); returns :attr:`done`."""
        end = None if timeout is None else time.perf_counter() + timeout
        for t in self._threads:
            t.join(None if end is None else max(end - time.perf_counter(), 0.0))
        return self.done

    def stop(self, timeout: float | None = None) -> bool:
        """Start no more builds, wait at most ``timeout`` s for those in progress (an XLA
        compilation cannot be cut short); returns :attr:`done`."""
        self._stop.set()
        return self.join(timeout)


def prefetch(items, workers: int = 1) -> Prefetch:
    """Build the programs of ``items`` on ``workers`` background threads, in order, while the
    caller goes on: each item is a callable walked inside :func:`building` (e.g. the set-up and
    one step of a later job), or a ``(program, args)`` / ``(program, args, kwargs)`` triple;
    each thread walks the next item not yet taken. A program the caller needs meanwhile is
    built once: the caller waits for a build in progress (and a thread skips a program another
    is building). Returns the :class:`Prefetch` (``stop()`` it when the work that needed it
    ends)."""
    return Prefetch(items, workers)
