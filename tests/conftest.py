"""Test configuration: float64 and strict dtype promotion, as diffrax's tests do, plus what keeps
the suite short (most of its time is XLA compilation, not simulation):

* **A persistent compilation cache shared by the whole run.** Every process of a run (pytest, its
  xdist workers, and the subprocesses tests start, which inherit the environment) reads and
  writes one JAX cache folder, so a computation compiled by one of them is loaded by the others,
  and a test that builds a new ``jax.jit`` of an already compiled program loads it instead of
  compiling it again. Every compilation is cached, however short. The folder is
  ``.pytest_cache/jax-compilation-cache`` in the repository (a fresh clone starts cold; a second
  run starts warm), or ``$JAX_COMPILATION_CACHE_DIR`` if you set it;
  ``PNEUJAX_TEST_COMPILE_CACHE=0`` turns it off. A cache hit gives the executable a cold compile
  gives (the cache key is the program, the XLA flags and the JAX version), so no result depends
  on it. The session summary says how many compilations it saved.
* **XLA's optimiser mostly off** (``JAX_DISABLE_MOST_OPTIMIZATIONS=1``: LLVM at -O0, no
  expensive passes). A gradient program of the tuner then compiles in about half the time
  (measured on one core: 15 s against 8 s for a PID ``value_and_grad``), while the suite's short
  runs take a few milliseconds longer. The suite checks what the programs compute, not how fast
  XLA makes them: XLA's CPU backend does not use fast math at any level, so a program gives the
  same numbers run after run, and bit-identity checks (resume, 1 or 2 processes, cold or warm)
  compare programs built the same way. Two *different* programs of the same computation (a
  controller and its extension with every term at zero) may be fused differently at any level
  and differ by an ulp; those comparisons carry an ulp-level tolerance. Benchmarks, experiments
  and the CLI run at XLA's default level.
  ``PNEUJAX_TEST_FULL_OPTIMIZATION=1`` runs the suite at the default level instead.
* **Tests that share compiled programs run in one process, the longest first** (:data:`GROUPS`,
  :data:`FIRST`). A program compiled by one xdist worker is only *loaded* by the other (the
  cache above), but each process still traces and lowers it again, and two workers that reach
  a program at the same time both compile it. So the tests that use one set of shapes (the
  robust CLI runs of the PID on a 0.3 s trajectory, the tuner's ``TRAJS`` problem, the fit's
  log) form one ``xdist_group``, every other file is a group of its own, and ``--dist
  loadgroup`` (pyproject.toml) hands each group whole to the next idle worker, in the order
  given here: the longest groups first, so that the run does not end with one of them alone.
  Module fixtures are built once, since a file never splits (except for the tests
  :data:`GROUPS` moves to another file's group).
* **One robust run, read by every test that checks its result** (the session fixture
  ``pid_cli_robust``, built once in the worker of the pid-cli group).
"""

import json
import os
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CACHE_ENV = "PNEUJAX_TEST_COMPILE_CACHE"
CACHE_MAX_BYTES = 2 * 1024**3
"""A cache folder larger than this is emptied when a run starts (it only grows as code changes)."""


def _compile_cache_dir() -> Path | None:
    """The run's shared JAX cache folder (module doc), created; None when turned off."""
    if os.environ.get(CACHE_ENV, "1") in ("", "0"):
        return None
    default = ROOT / ".pytest_cache" / "jax-compilation-cache"
    path = Path(os.environ.get("JAX_COMPILATION_CACHE_DIR") or default)
    if "PYTEST_XDIST_WORKER" not in os.environ:  # the first process of the run: tidy once
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else 0
        if size > CACHE_MAX_BYTES:
            shutil.rmtree(path, ignore_errors=True)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable folder costs compile time, nothing else
    return path


OPT_ENV = "PNEUJAX_TEST_FULL_OPTIMIZATION"
if os.environ.get(OPT_ENV, "") in ("", "0"):
    # XLA at its lowest optimisation (module doc); environment first, so that the xdist workers and
    # every CLI subprocess inherit it (JAX reads it when it is imported).
    os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

_CACHE = _compile_cache_dir()
if _CACHE is not None:
    # Environment first: xdist workers and test subprocesses inherit it, and JAX reads it when it is
    # imported (below, and in every subprocess).
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
    # `pneujax autotune` would point JAX at the user's cache folder instead: keep it on this one
    # (and out of ~/.cache), in this process and in the CLI subprocesses.
    os.environ.setdefault("PNEUJAX_NO_COMPILE_CACHE", "1")

import jax  # noqa: E402
import pytest  # noqa: E402

import pneujax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
if _CACHE is not None:  # in case JAX was imported before this file (a plugin)
    jax.config.update("jax_compilation_cache_dir", str(_CACHE))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

# What a program using pneujax does first (the library itself never sets it): the XLA option that
# compiles each simulation loop into one CPU kernel. Without it the suite runs ~5x slower.
pneujax.enable_compiled_cpu_loops()

GROUPS = {
    # The robust and nominal CLI/library runs of the PID on one 0.3 s trajectory (yd3 or the
    # user's file), 1-2 starts, 2 plants: one set of programs (their docstrings say which).
    "test_product.py": "pid-cli",
    "test_budget.py::test_budgeted_robust_call_keeps_its_budget_with_pick_and_report": "pid-cli",
    "test_user_files.py": "pid-cli",
    "test_cli_autotune.py": "pid-cli",
    # its one-process reference runs in this process, on the programs the group built
    "test_cli_distributed.py::test_robust_autotune_two_processes_equal_one_process": "pid-cli",
    # The tuner's problem (TRAJS, 0.3 s runs, 2 starts, both modes).
    "test_tuning.py": "tuner",
    "test_budget.py": "tuner",
    # The fit's log and fields.
    "test_fit.py": "fit",
    "test_user_files.py::test_fit_on_a_log_then_simulate_on_the_fitted_plant": "fit",
}
"""xdist groups (module doc): a test file, or one test (``file::name``, which wins over its
file), to a group; a file not named here is a group of its own."""

FIRST = (
    "pid-cli",
    "test_simulate.py",
    "tuner",
    "test_robust.py",  # a 2-device subprocess and ensemble tuning
    "test_cli_distributed.py",  # several CLI processes at once
    "test_front.py",
    "test_open_loop.py",
    "fit",
    "test_reliability.py",
    "test_tune_extended.py",
    "test_grid.py",  # a 2-device subprocess
    "test_cli_simulate.py",
    "test_check_bench.py",
    "test_export.py",
    "test_derivative_rules.py",
    "test_feedforward.py",
    "test_programs.py",
)
"""Groups (:data:`GROUPS`, or a file's name) that run first, in this order (module doc): the
longest first, measured by ``--durations``; the others follow in their order."""


def _group(item) -> str:
    name = item.path.name
    return GROUPS.get(f"{name}::{item.originalname}", GROUPS.get(name, name))


PID_CLI_ROBUST = dict(
    method="gradient", steps=1, n_starts=1, duration=0.3, ensemble=2, n_heldout=2, n_validation=3
)
"""The pid-cli group's robust run (:data:`GROUPS`) of the PID on y_d3, on
``PlantParams.test_bed(M=7.0)``: ``tuning.tune_robust``'s arguments besides those."""


@pytest.fixture(scope="session")
def pid_cli_robust(tmp_path_factory):
    """That robust run through the library, once per process, for every test that reads it
    (test_product.py, test_budget.py): ``res`` (the :func:`tuning.tune_robust` result, with
    the background builder on, the default), ``seen`` (its progress calls: job name, and
    whether the call was a step's or the job's end), ``checkpoint_dir`` and ``kw`` (the
    arguments). Read it, never change it."""
    from types import SimpleNamespace

    import tuning

    kw = dict(params=pneujax.PlantParams.test_bed(M=7.0), **PID_CLI_ROBUST)
    ckpt = tmp_path_factory.mktemp("pid_cli_ckpt")
    seen = []
    res = tuning.tune_robust(
        ["pid"], ["yd3"], checkpoint_dir=ckpt,
        progress=lambda job, rec, s: seen.append((job.name, rec is None)), **kw,
    )  # fmt: skip
    return SimpleNamespace(res=res, seen=seen, checkpoint_dir=ckpt, kw=kw)


@pytest.fixture(autouse=True)
def _reference_registry_restored():
    """Each test sees the built-in references only: ``main()`` with ``--trajectory-file``
    registers the file's trajectory in :data:`pneujax.REFERENCES`, which would otherwise leak into
    later tests (and make their outcome depend on the order the files run in)."""
    saved = dict(pneujax.REFERENCES)
    yield
    pneujax.REFERENCES.clear()
    pneujax.REFERENCES.update(saved)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(FIRST)}
    groups = [_group(item) for item in items]
    first = {}
    for i, g in enumerate(groups):
        first.setdefault(g, i)
    order = sorted(
        range(len(items)), key=lambda i: (rank.get(groups[i], len(FIRST)), first[groups[i]], i)
    )
    items[:] = [items[i] for i in order]  # each group whole, in FIRST's order, then as collected
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))


# Compilation statistics of each process, summed over the xdist workers in the summary: cache
# hits and misses, and the seconds spent tracing (Python: jaxprs), lowering (to MLIR) and
# compiling (XLA, or loading from the cache). Nested traces (a jitted function called inside
# another's trace) are counted once: only the outermost span adds.
_STATS = {"hits": 0, "misses": 0, "saved_s": 0.0, "trace_s": 0.0, "lower_s": 0.0, "xla_s": 0.0}
_SPANS: list = []
_FILE = [""]
"""The test file running now (its tests, and its fixtures' set-up)."""
_PER_FILE: dict = {}
"""Per test file: [programs compiled (cache misses), cache hits, XLA or cache-load seconds]."""


def _per_file() -> list:
    return _PER_FILE.setdefault(_FILE[0], [0, 0, 0.0])


_TRACE, _LOWER, _XLA = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


def _on_event(event, **kwargs):
    if event == "/jax/compilation_cache/cache_hits":
        _STATS["hits"] += 1
        _per_file()[1] += 1
    elif event == "/jax/compilation_cache/cache_misses":
        _STATS["misses"] += 1
        _per_file()[0] += 1


def _on_duration(event, duration, **kwargs):
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        _STATS["saved_s"] += duration
    elif event == _LOWER:
        _STATS["lower_s"] += duration
    elif event == _XLA:
        _STATS["xla_s"] += duration
        _per_file()[2] += duration


def _on_span(event, start, end, **kwargs):
    if event == _TRACE:
        _SPANS.append((start, end))


def _union_seconds(spans) -> float:
    """Length of the union of ``[start, end]`` spans (nested traces counted once)."""
    total, reach = 0.0, -float("inf")
    for start, end in sorted(spans):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


jax.monitoring.register_event_listener(_on_event)
jax.monitoring.register_event_duration_secs_listener(_on_duration)
jax.monitoring.register_event_time_span_listener(_on_span)

_WORKER_STATS = []


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _FILE[0] = item.path.name
    try:
        return (yield)
    finally:
        _FILE[0] = ""


def pytest_sessionfinish(session):
    _STATS["trace_s"] = _union_seconds(_SPANS)
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # an xdist worker: report to the controller
        workeroutput["pneujax_compile_cache"] = json.dumps({**_STATS, "per_file": _PER_FILE})


@pytest.hookimpl(optionalhook=True)  # an xdist hook
def pytest_testnodedown(node, error):
    stats = getattr(node, "workeroutput", {}).get("pneujax_compile_cache")
    if stats:
        _WORKER_STATS.append(json.loads(stats))


def pytest_terminal_summary(terminalreporter):
    runs = _WORKER_STATS or [{**_STATS, "per_file": _PER_FILE}]
    total = {k: sum(s[k] for s in runs) for k in _STATS}
    per_file: dict = {}
    for s in runs:
        for name, (misses, hits, xla_s) in s["per_file"].items():
            row = per_file.setdefault(name or "(outside tests)", [0, 0, 0.0])
            row[0], row[1], row[2] = row[0] + misses, row[1] + hits, row[2] + xla_s
    top = sorted(per_file.items(), key=lambda kv: -kv[1][2])[:8]
    terminalreporter.write_line(
        "JAX programs compiled (cache misses) / cache hits / XLA or cache-load s, by test file: "
        + ", ".join(f"{name} {m}/{h}/{x:.0f}" for name, (m, h, x) in top)
    )
    terminalreporter.write_line(
        f"JAX in the test processes (subprocesses not counted), summed over {len(runs)} "
        f"process(es): tracing {total['trace_s']:.0f} s, lowering {total['lower_s']:.0f} s, XLA "
        f"compilation or cache loads {total['xla_s']:.0f} s"
    )
    if _CACHE is not None:
        terminalreporter.write_line(
            f"JAX compilation cache ({_CACHE}): {total['hits']} hits, {total['misses']} misses, "
            f"{max(total['saved_s'], 0.0):.0f} s of compilation saved"
        )
