"""pneujax.programs: one recorded executable per key, counted as JAX's own log counts them."""

import json
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pneujax import programs

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_EVENTS: list = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, secs, **_: _EVENTS.append(event) if event == BACKEND_COMPILE else None
)


class _Log(logging.Handler):
    """The lines of ``jax.log_compiles`` that say an XLA compilation finished."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines = []

    def emit(self, record):
        if "Finished XLA compilation" in record.getMessage():
            self.lines.append(record.getMessage())


class _Compiles(logging.Handler):
    """The names of the programs ``jax.log_compiles`` says it compiles (cache hits too)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.names = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            self.names.append(msg.split()[1])


def _scaled(x, y, n):
    return jnp.sin(x) * n + y


def test_second_call_builds_nothing_new_shape_builds_one():
    prog = programs.jit(_scaled, name="test.scaled", static_argnames=("n",))
    x3, x4 = jnp.arange(3.0), jnp.arange(4.0)
    handler, log = _Log(), logging.getLogger("jax")
    log.addHandler(handler)
    n_events = len(_EVENTS)
    try:
        with jax.log_compiles(), programs.recording() as rec:
            a = prog(x3, 1.0, n=2)
            b = prog(x3, 5.0, n=2)  # another value of a dynamic scalar: same program
            assert len(rec.records) == 1
            c = prog(x4, 1.0, n=2)  # a new shape: one more
            assert len(rec.records) == 2
            d = prog(x3, 1.0, n=3)  # a new static value: one more
            e = prog(np.arange(3.0), 1.0, n=2)  # numpy input of a built key: nothing new
    finally:
        log.removeHandler(handler)
    assert [r.name for r in rec.records] == ["test.scaled"] * 3
    assert "n=2" in rec.records[0].key and "float64[3]" in rec.records[0].key
    assert "float64[4]" in rec.records[1].key and "n=3" in rec.records[2].key
    # the count agrees with JAX's own log and its monitoring events
    assert len(handler.lines) == 3, handler.lines
    assert len(_EVENTS) - n_events == 3
    assert prog._cache_size() == 3
    np.testing.assert_array_equal(a, np.sin(np.arange(3.0)) * 2 + 1.0)
    np.testing.assert_array_equal(b, np.sin(np.arange(3.0)) * 2 + 5.0)
    np.testing.assert_array_equal(c, np.sin(np.arange(4.0)) * 2 + 1.0)
    np.testing.assert_array_equal(d, np.sin(np.arange(3.0)) * 3 + 1.0)
    np.testing.assert_array_equal(e, a)
    for r in rec.records:
        assert r.trace_s > 0 and r.lower_s > 0 and r.compile_s > 0


def test_a_recording_sees_the_programs_it_uses_built_or_not():
    """``Recorder.used`` is what a block needs, the same on a warm process as on a cold one:
    the program budget of a run is checked against it."""
    prog = programs.jit(_scaled, name="test.used", static_argnames=("n",))
    x3, x4 = jnp.arange(3.0), jnp.arange(4.0)
    with programs.recording() as cold:
        prog(x3, 1.0, n=2)
        prog(x4, 1.0, n=2)
    with programs.recording() as warm:  # both built already: nothing built, two used
        prog(x3, 2.0, n=2)
        prog(x4, 2.0, n=2)
        prog(x3, 3.0, n=2)
    assert len(cold.records) == 2 and warm.records == []
    assert warm.used == cold.used and len(warm.used) == 2
    assert {name for name, _ in warm.used} == {"test.used"}
    assert {key for _, key in warm.used} == {r.key for r in cold.records}
    with programs.recording() as outer:
        with programs.recording() as inner:
            prog(x3, 1.0, n=5)
        prog(x3, 1.0, n=2)
    assert len(inner.used) == 1 and len(outer.used) == 2


def test_positional_static_and_pytrees():
    def f(tree, k):
        return tree["a"] * k + tree["b"][0]

    prog = programs.jit(f, name="test.tree", static_argnums=1)
    tree = {"a": jnp.ones(2), "b": (jnp.full(2, 3.0),)}
    with programs.recording() as rec:
        out = prog(tree, 4)
        prog(tree, 4)
        prog({"a": jnp.ones(2), "b": (jnp.ones(2), jnp.ones(1))}, 4)  # new structure
    np.testing.assert_array_equal(out, np.full(2, 7.0))
    assert len(rec.records) == 2 and "#1=4" in rec.records[0].key


def test_under_transformations_the_program_is_inlined():
    prog = programs.jit(_scaled, name="test.inline", static_argnames=("n",))
    x = jnp.linspace(0.0, 1.0, 5)
    with programs.recording() as rec:
        g = jax.grad(lambda v: prog(v, 0.0, n=2).sum())(x)
        v = jax.vmap(lambda v: prog(v, 1.0, n=2))(x[:, None])
        j = jax.jit(lambda v: prog(v, 1.0, n=2))(x)
    assert rec.records == []  # nothing of its own: it ran inside the callers' programs
    np.testing.assert_allclose(g, 2 * np.cos(np.linspace(0.0, 1.0, 5)), rtol=1e-14)
    np.testing.assert_allclose(v[:, 0], j, rtol=1e-14)


def test_summary_and_record_file(tmp_path):
    prog = programs.jit(_scaled, name="test.summary", static_argnames=("n",))
    with programs.recording() as rec:
        prog(jnp.arange(7.0), 1.0, n=1)
        prog(jnp.arange(8.0), 1.0, n=1)
    text = programs.summary(12.5, rec.records)
    total = sum(r.trace_s + r.lower_s + r.compile_s for r in rec.records)
    assert text == f"compiled 2 programs in {total:.1f} s of a 12.5 s run"
    path = tmp_path / "programs.json"
    programs.write_record(path, rec.records, wall_s=12.5)
    doc = json.loads(path.read_text())
    assert doc["n_programs"] == 2 and [p["name"] for p in doc["programs"]] == ["test.summary"] * 2
    assert all(r in programs.records() for r in rec.records)


def test_precompile_builds_on_threads_then_calls_build_nothing():
    progs = [programs.jit(_scaled, name=f"test.pre{i}", static_argnames=("n",)) for i in range(3)]
    x = jnp.arange(6.0)
    with programs.recording() as rec:
        n = programs.precompile([(p, (x, 1.0), {"n": 2}) for p in progs], workers=2)
        assert n == 3 and len(rec.records) == 3
        outs = [p(x, 1.0, n=2) for p in progs]
        assert len(rec.records) == 3
        assert programs.precompile([(progs[0], (x, 1.0), {"n": 2})]) == 0
    for o in outs:
        np.testing.assert_array_equal(o, np.sin(np.arange(6.0)) * 2 + 1.0)


def test_building_builds_without_running_and_returns_zeros_of_the_outputs():
    ran = []

    def f(x, k):
        jax.debug.callback(lambda: ran.append(1))  # runs only when the program runs
        return {"y": jnp.sin(x) * k, "n": (jnp.sum(x > 0), x.astype(jnp.int32))}

    prog = programs.jit(f, name="test.building")
    x = jnp.linspace(-1.0, 1.0, 5)
    with programs.recording() as rec:
        with programs.building():
            out = prog(x, 2.0)
            again = prog(x, 3.0)  # built: nothing more
        assert len(rec.records) == 1 and rec.used == set() and ran == []
        assert rec.records[0].background
        assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(again)
        assert out["y"].shape == (5,) and out["y"].dtype == np.float64 and not out["y"].any()
        assert out["n"][0].shape == () and out["n"][1].dtype == np.int32
        real = prog(x, 2.0)  # runs what was built, builds nothing
    jax.effects_barrier()
    assert len(rec.records) == 1 and ran == [1]
    np.testing.assert_array_equal(real["y"], np.sin(np.linspace(-1.0, 1.0, 5)) * 2.0)


def test_a_call_waits_for_the_background_build_of_its_key():
    """The caller reaches a key while the background thread is tracing it: one build, shared
    (the trace is held open until the caller has asked, so the overlap is certain)."""
    import threading

    started, release = threading.Event(), threading.Event()

    def f(x):
        if threading.current_thread().name == "pneujax-prefetch":
            started.set()
            release.wait(10.0)
        return jnp.cos(x) + 1.0

    prog = programs.jit(f, name="test.inflight")
    x = jnp.arange(4.0)
    with programs.recording() as rec:
        ahead = programs.prefetch([(prog, (x,))])
        assert started.wait(10.0)
        threading.Timer(0.2, release.set).start()
        out = prog(x)  # in flight on the other thread: waits for it
        assert ahead.join(10.0) and ahead.errors == []
    assert len(rec.records) == 1 and prog._cache_size() == 1
    np.testing.assert_array_equal(out, np.cos(np.arange(4.0)) + 1.0)


def test_a_failed_background_build_is_kept_and_the_caller_builds_it():
    import threading

    def f(x):
        if threading.current_thread().name == "pneujax-prefetch":
            raise RuntimeError("only in the background")
        return x * 2.0

    prog = programs.jit(f, name="test.bgfail")
    x = jnp.arange(3.0)
    with programs.recording() as rec:
        ahead = programs.prefetch([(prog, (x,)), lambda: 1 / 0])
        assert ahead.join(10.0)
        assert [i for i, _ in ahead.errors] == [0, 1]
        assert "RuntimeError: only in the background" in ahead.errors[0][1]
        assert rec.records == []
        np.testing.assert_array_equal(prog(x), np.arange(3.0) * 2.0)
    assert len(rec.records) == 1


def test_several_builders_share_the_items_and_wait_means_every_earlier_item():
    import threading

    gate = threading.Event()
    progs = [programs.jit(_scaled, name=f"test.pool{i}", static_argnames=("n",)) for i in range(4)]
    x = jnp.arange(5.0)
    items = [lambda: gate.wait(10.0)] + [(p, (x, 1.0), {"n": 2}) for p in progs]
    with programs.recording() as rec:
        ahead = programs.prefetch(items, workers=2)  # item 0 holds one thread ...
        for _ in range(1000):  # ... while the other builds items 1-4
            if sum(p._cache_size() for p in progs) == 4:
                break
            gate.wait(0.01)
        assert sum(p._cache_size() for p in progs) == 4
        assert not ahead.wait(1, 0.05)  # item 1 is built, but item 0 is not walked yet
        gate.set()
        assert ahead.wait(4, 10.0) and ahead.join(10.0) and ahead.errors == []
    assert len(rec.records) == 4 and all(r.background for r in rec.records)


def test_a_stopped_prefetch_builds_no_more():
    progs = [programs.jit(_scaled, name=f"test.stop{i}", static_argnames=("n",)) for i in range(3)]
    x = jnp.arange(2.0)
    ahead = programs.prefetch([])
    assert ahead.stop(10.0) and ahead.done
    import threading

    gate = threading.Event()
    ahead = programs.prefetch([lambda: gate.wait(10.0)] + [(p, (x, 1.0), {"n": 2}) for p in progs])
    assert not ahead.done
    ahead._stop.set()
    gate.set()
    assert ahead.join(10.0) and sum(p._cache_size() for p in progs) == 0


def test_unhashable_static_is_jax_error():
    prog = programs.jit(_scaled, name="test.bad", static_argnames=("n",))
    with pytest.raises((TypeError, ValueError)):
        prog(jnp.ones(2), 1.0, n=[1])


def test_a_masked_prefix_is_the_shorter_run_in_one_program():
    # The tuned prefix as data (n_valid): the RMSE, chatter and gradient of the first n samples
    # of a longer run equal the run of n samples (test-bed plant: its sensor noise included),
    # samples after the prefix are not run (NaN there changes nothing), and every prefix length
    # is the same program.
    from pneujax import PlantParams, reference_arrays, thesis_gains, tracking_metrics

    prm = PlantParams.test_bed()
    g = thesis_gains("pid", "yd1")
    short, y0 = reference_arrays("yd1", duration=0.3)
    long, _ = reference_arrays("yd1", duration=0.6)
    n = short.shape[0]
    ref = tracking_metrics("pid", g, short, y0, prm, substeps=1)
    poisoned = jnp.asarray(long).at[n:].set(jnp.nan)
    with programs.recording() as rec:
        masked = tracking_metrics("pid", g, poisoned, y0, prm, substeps=1, n_valid=np.int32(n))
        other = tracking_metrics("pid", g, long, y0, prm, substeps=1, n_valid=np.int32(n + 7))
    assert [r.name for r in rec.records] == ["simulate.tracking_metrics"]
    np.testing.assert_allclose(masked.rmse, ref.rmse, rtol=1e-12)
    np.testing.assert_allclose(masked.du_rms, ref.du_rms, rtol=1e-12)
    assert int(masked.status) == int(ref.status)
    longer = tracking_metrics("pid", g, long[: n + 7], y0, prm, substeps=1)
    np.testing.assert_allclose(other.rmse, longer.rmse, rtol=1e-12)

    def loss(kp, samples, n_valid=None):
        kw = {} if n_valid is None else {"n_valid": n_valid}
        return tracking_metrics("pid", g._replace(kp=kp), samples, y0, prm, substeps=1, **kw).rmse

    d_ref = jax.grad(loss)(g.kp, short)
    d_mask = jax.grad(loss)(g.kp, poisoned, np.int32(n))
    np.testing.assert_allclose(d_mask, d_ref, rtol=1e-10)
    assert np.isfinite(d_mask)


def test_one_metrics_program_holds_the_search_and_the_report_substeps():
    # A problem that knows its report's substep count builds one forward metrics program for
    # its exact evaluations (1 substep) and its report (2): each count's outputs are those of
    # a problem holding that count alone (its own program), bit for bit, and a count outside
    # the pair still runs, through a program of its own.
    from tuning.objective import Problem, make_layout
    from tuning.space import make_space

    trajs = ("yd1", "yd3")
    space = make_space("pid", trajs, 10.0)
    lay = make_layout(2, 1, 0)
    theta = space.to_theta(np.stack([space.values(pj_gains) for pj_gains in _thesis(trajs)]))
    theta = theta + 0.03 * np.arange(theta.size).reshape(theta.shape) / theta.size
    with programs.recording() as rec:
        both = Problem(space, trajs, lay, duration=0.2, substeps=1, report_substeps=2)
        exact = both.exact_loss(theta)
        report = both.report_metrics(theta, 2)
    assert [r.name for r in rec.records].count("tuning.metrics[pid]") == 1
    alone1 = Problem(space, trajs, lay, duration=0.2, substeps=1)
    alone2 = Problem(space, trajs, lay, duration=0.2, substeps=2)
    np.testing.assert_array_equal(exact, alone1.exact_loss(theta))
    for got, want in zip(report, alone2.report_metrics(theta, 2), strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(both.thesis_rmse, alone1.thesis_rmse)
    assert not np.array_equal(report[0], alone1.report_metrics(theta, 1)[0])  # counts differ
    with programs.recording() as rec:
        three = both.report_metrics(theta, 3)
    assert [r.name for r in rec.records] == ["tuning.metrics[pid]"]
    assert np.all(np.isfinite(three[0])) and not np.array_equal(three[0], report[0])


def _thesis(trajs):
    from pneujax.controllers import reference_gains

    return [reference_gains("pid", t) for t in trajs]


def test_the_figures_runs_are_one_recorded_program_and_jax_compiles_no_other():
    # The figures of a robust run: every gain set (Python-float thesis gains, numpy tuned
    # gains) on the nominal plant and the ensemble is one recorded program, and JAX's own log
    # shows no other simulation compiled for them (the unrecorded vmapped rollout is gone).
    from pneujax import PlantParams, thesis_gains
    from pneujax.cli.plots import tracking_runs
    from tuning.robust import draw_ensemble

    nominal = PlantParams()
    ens = draw_ensemble(3, seed=2, nominal=nominal)
    thesis = thesis_gains("pid", "yd2")
    tuned = jax.tree_util.tree_map(lambda x: np.float64(x) * 1.1, thesis)

    handler, log = _Compiles(), logging.getLogger("jax")
    log.addHandler(handler)
    try:
        with jax.log_compiles(), programs.recording() as rec:
            runs = [tracking_runs("pid", g, "yd2", nominal, ens, 0.2) for g in (thesis, tuned)]
    finally:
        log.removeHandler(handler)
    assert [r.name for r in rec.records] == ["plots.rollout"]
    assert [n for n in handler.names if "rollout" in n or "runs" in n] == ["jit(_runs)"]
    (nom_a, err_a), (nom_b, err_b) = runs
    assert err_a.shape == (3, nom_a.t.shape[0]) and not np.array_equal(err_a, err_b)


def test_host_eval_gives_the_eager_result_and_compiles_nothing():
    # An optimiser's init (zeros, ones, hyperparameters) evaluated with numpy: the same values,
    # dtypes, shapes and structure as JAX's eager call, with no XLA compilation in JAX's log;
    # a function with another primitive is called as it is.
    import optax

    from tuning.phases import make_optimizer

    theta = np.arange(12.0).reshape(4, 3) / 7.0
    for tx in (make_optimizer(0.05), optax.inject_hyperparams(optax.adam)(learning_rate=0.3)):
        handler, log = _Compiles(), logging.getLogger("jax")
        log.addHandler(handler)
        try:
            with jax.log_compiles():
                got = programs.host_eval(tx.init, theta)
        finally:
            log.removeHandler(handler)
        assert handler.names == []
        want = tx.init(jnp.asarray(theta))
        assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want),
                        strict=True):  # fmt: skip
            assert isinstance(g, np.ndarray) and g.dtype == w.dtype and g.shape == w.shape
            np.testing.assert_array_equal(g, np.asarray(w))
    out = programs.host_eval(lambda x: (jnp.sin(x), x * 2.0), theta)
    np.testing.assert_array_equal(out[0], np.sin(theta))
    np.testing.assert_array_equal(out[1], theta * 2.0)


def test_a_chunked_prefix_is_the_shorter_run_value_and_gradient():
    # The prefix as data through chunks under one lax.cond each (the gradient's way): value and
    # gradient of the first n samples equal the run of n samples, whether the chunk length
    # divides n or not (the tail of the last running chunk is masked); NaN in the samples after
    # the prefix, which that tail still runs, reaches neither; the gradient matches central
    # finite differences; every prefix length is one program.
    from pneujax import PlantParams, reference_arrays, thesis_gains, tracking_metrics

    g = thesis_gains("pid", "yd1")
    short, y0 = reference_arrays("yd1", duration=0.3)
    long, _ = reference_arrays("yd1", duration=0.6)
    n = short.shape[0]
    chunks = 7  # chunks of 58 samples: neither n (200) nor n + 7 falls on a chunk's edge
    assert n % -(-long.shape[0] // chunks) and (n + 7) % -(-long.shape[0] // chunks)
    poisoned = jnp.asarray(long).at[n:].set(jnp.nan)

    def metrics(kp, samples, prm, **kw):
        return tracking_metrics("pid", g._replace(kp=kp), samples, y0, prm, substeps=1, **kw)

    prm = PlantParams.test_bed()
    ref = metrics(g.kp, short, prm)
    with programs.recording() as rec:
        cut = metrics(g.kp, poisoned, prm, n_valid=np.int32(n), chunks=chunks)
        other = metrics(g.kp, long, prm, n_valid=np.int32(n + 7), chunks=chunks)
    assert [r.name for r in rec.records] == ["simulate.tracking_metrics"]
    np.testing.assert_allclose(cut.rmse, ref.rmse, rtol=1e-12)
    np.testing.assert_allclose(cut.du_rms, ref.du_rms, rtol=1e-12)
    assert int(cut.status) == int(ref.status)
    np.testing.assert_allclose(other.rmse, metrics(g.kp, long[: n + 7], prm).rmse, rtol=1e-12)

    def loss(kp, samples, prm, **kw):
        return metrics(kp, samples, prm, **kw).rmse

    d_ref = jax.grad(loss)(g.kp, short, prm)
    d_cut = jax.grad(loss)(g.kp, poisoned, prm, n_valid=np.int32(n), chunks=chunks)
    assert np.isfinite(d_cut)
    np.testing.assert_allclose(d_cut, d_ref, rtol=1e-10)
    # forward mode (grad_guard="forward", no cut): the same derivative
    _, t_cut = jax.jvp(
        lambda k: loss(k, poisoned, prm, n_valid=np.int32(n), chunks=chunks, grad_guard="forward"),
        (g.kp,), (1.0,),
    )  # fmt: skip
    np.testing.assert_allclose(t_cut, d_ref, rtol=1e-10)
    # finite differences on the nominal plant (the test bed's quantisers make it flat at small
    # steps)
    nominal = PlantParams()
    d = jax.grad(loss)(g.kp, poisoned, nominal, n_valid=np.int32(n), chunks=chunks)
    h = 1e-4 * g.kp
    fd = (loss(g.kp + h, short, nominal) - loss(g.kp - h, short, nominal)) / (2 * h)
    np.testing.assert_allclose(d, fd, rtol=1e-5)
