"""A time budget that holds and is used (issue 23, item 4).

The driver's budget logic is checked with an injected clock (no timing); one budgeted
:func:`tuning.autotune` call, on the problem shape of tests/test_tuning.py (TRAJS, 0.3 s runs, 2
starts, both modes: its programs are shared), checks that the call returns within its budget
plus 1 s, that the gradient phase runs past its preset count, and that the steps it takes are
those of a run without a budget.
"""

from __future__ import annotations

import time

import numpy as np

from pneujax.status import RESULTS
from tuning import TuneConfig, autotune
from tuning.driver import TuneState, run_phases

TRAJS = ("yd1", "yd3")


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class FakePhase:
    """A phase whose state is its step count; each step advances the clock by ``seconds``."""

    name = "fake"

    def __init__(self, count, clock, seconds=1.0):
        self.count, self.clock, self.seconds = count, clock, seconds

    def init(self, prev):
        return 0

    def template(self):
        return 0

    def done(self, s):
        return s

    def step(self, s):
        self.clock.now += self.seconds
        return s + 1, {"loss": [float(s)], "best": [float(s)]}

    def finish(self, s):
        return s

    def best(self, s):
        return np.zeros((1, 1)), np.zeros(1)


class FakeDispatches(FakePhase):
    """A phase that takes several steps per dispatch (as the gradient phase does): up to
    ``per`` and the driver's ``limit``."""

    def __init__(self, count, clock, per, seconds=1.0):
        super().__init__(count, clock, seconds)
        self.per, self.limits = per, []

    def advance(self, s, limit=None):
        self.limits.append(limit)
        recs = []
        for _ in range(self.per if limit is None else min(self.per, limit)):
            s, rec = self.step(s)
            recs.append(rec)
        return s, recs


def _run(count, deadline, open_ended, seconds=1.0, phase=None, on_state=None):
    clock = FakeClock()
    ph = phase(clock) if phase else FakePhase(count, clock, seconds)
    state = TuneState(0, (0,), [])
    out, status = run_phases(
        [ph], state, deadlines=[deadline], open_ended=[open_ended], clock=clock, t_call=0.0,
        on_state=on_state,
    )  # fmt: skip
    return out, status, clock.now


def test_open_ended_phase_steps_until_the_clock_not_its_count():
    out, status, now = _run(count=2, deadline=10.0, open_ended=True)
    # 1 s steps from t = 0: the 9th ends at 9 s; a 10th would end at the deadline.
    assert len(out.history) == 9 and now == 9.0
    assert status == RESULTS.time_budget
    assert {r["phase_steps"] for r in out.history} == {None}
    assert [r["phase_step"] for r in out.history] == list(range(1, 10))


def test_bounded_phase_stops_at_its_count_and_no_step_ends_past_the_deadline():
    out, status, now = _run(count=2, deadline=10.0, open_ended=False)
    assert len(out.history) == 2 and status == RESULTS.successful
    assert {r["phase_steps"] for r in out.history} == {2}
    # Slow steps: none starts that would end after the deadline at the last step's pace.
    out, status, now = _run(count=100, deadline=10.0, open_ended=True, seconds=3.0)
    assert len(out.history) == 3 and now == 9.0 and status == RESULTS.time_budget


def test_open_ended_without_a_deadline_keeps_the_count():
    out, status, _ = _run(count=3, deadline=None, open_ended=True)
    assert len(out.history) == 3 and status == RESULTS.successful


def test_dispatches_of_several_steps_fit_the_deadline_at_the_last_pace():
    made, saved = [], []

    def phase(count):
        def make(clock):
            made.append(FakeDispatches(count, clock, per=4))
            return made[-1]

        return make

    out, status, now = _run(2, 10.0, True, phase=phase(2), on_state=saved.append)
    # Pace unknown: one step (to t = 1); then 1 s a step: 4 (its own most), to t = 5; then the
    # 4 that end before 10 (to t = 9); a 10th would end at the deadline.
    assert made[-1].limits == [1, 8, 4]
    assert now == 9.0 and status == RESULTS.time_budget
    assert [r["phase_step"] for r in out.history] == list(range(1, 10))
    assert [r["seconds"] for r in out.history] == [1.0] + [5.0] * 4 + [9.0] * 4
    assert [len(s.history) for s in saved] == [1, 5, 9, 9]  # per dispatch, and at the end
    # Bounded by its count and no deadline: the phase's own dispatches, cut at the count.
    out, status, _ = _run(6, None, False, phase=phase(6))
    assert made[-1].limits == [6, 2] and len(out.history) == 6 and status == RESULTS.successful


def test_open_ended_phase_stops_at_its_capacity():
    def phase(clock):
        ph = FakePhase(2, clock)
        ph.capacity = 5
        return ph

    out, status, _ = _run(2, 100.0, True, phase=phase)
    assert len(out.history) == 5 and status == RESULTS.successful
    assert {r["phase_steps"] for r in out.history} == {None}


def test_budgeted_call_returns_in_time_and_uses_its_budget():
    kw = dict(steps=3, n_starts=2, duration=0.3, eval_every=2, seed=7, method="gradient")
    cfg = TuneConfig(**kw)
    plain = autotune("pid", TRAJS, mode="both", config=cfg)  # compiles the shapes' programs
    budget = 8.0
    t0 = time.perf_counter()
    res = autotune("pid", TRAJS, mode="both", config=cfg, time_budget=budget)
    wall = time.perf_counter() - t0
    assert wall <= budget + 1.0, wall
    assert res.status == RESULTS.time_budget
    assert res.steps_done > cfg.steps  # past the preset count: the clock stopped it
    # Its first steps are those of the run without a budget (the warm-up changes nothing).
    drop = ("seconds", "phase_steps")
    strip = [{k: v for k, v in r.items() if k not in drop} for r in res.history[: cfg.steps]]
    assert strip == [{k: v for k, v in r.items() if k not in drop} for r in plain.history]
    # Past the schedule the steps are exact (smoothing 0), and never worse than the thesis'.
    assert {r["smoothing"] for r in res.history[cfg.steps :]} == {0.0}
    for t in TRAJS:
        assert res.rmse_per_trajectory[t] <= res.rmse_thesis[t]
        assert res.rmse_per_trajectory[t] <= plain.rmse_per_trajectory[t] * (1 + 1e-9)
    # budget_caps_only: the counts end the run, the cap is a safety stop: the plain run's gains.
    capped = autotune("pid", TRAJS, mode="both", config=cfg, time_budget=budget,
                      budget_caps_only=True)  # fmt: skip
    assert capped.status == RESULTS.successful and capped.steps_done == cfg.steps
    assert capped.per_trajectory == plain.per_trajectory and capped.shared == plain.shared


def test_budgeted_robust_call_keeps_its_budget_with_pick_and_report(pid_cli_robust):
    """tune_robust with a budget: the jobs use their shares (more steps than the count), and
    the pick and held-out report fit in what was kept for them (the shapes of
    tests/test_product.py: PID, yd3, 0.3 s, 1 start, 2 plants; the run without a budget is the
    suite's shared one, conftest ``pid_cli_robust``, which built the shapes' programs)."""
    import tuning

    plain, kw = pid_cli_robust.res, pid_cli_robust.kw
    budget = 12.0  # pick, report, writers and two jobs, each job more than its set-up
    t0 = time.perf_counter()
    res = tuning.tune_robust(["pid"], ["yd3"], time_budget=budget, **kw)
    wall = time.perf_counter() - t0
    assert wall <= budget + 1.0, wall
    assert res.status == RESULTS.time_budget and res.heldout and res.front
    assert list(res.jobs) == list(plain.jobs)
    assert all(r.steps_done > 1 for r in res.jobs.values())


def _unbudgeted_and_budgeted(cfg, budget):
    """``(run without a budget, run with time_budget=budget)`` of ``cfg`` on the PID, the
    budgeted one checked to return within ``budget + 1`` s."""
    plain = autotune("pid", TRAJS, mode="both", config=cfg)
    t0 = time.perf_counter()
    res = autotune("pid", TRAJS, mode="both", config=cfg, time_budget=budget)
    wall = time.perf_counter() - t0
    assert wall <= budget + 1.0, wall
    return plain, res


def test_budgeted_cmaes_runs_past_its_generation_count():
    """``method="cmaes"`` under a budget: CMA-ES is the last phase, so its generations are
    open-ended too (up to _cma_capacity(count) generations: 20 times the count, at least
    2000), so it goes on past 20 times a small count; the first generations are those of a run
    without a budget."""
    from tuning.autotune import CMA_BUDGET_CAPACITY, _cma_capacity

    kw = dict(method="cmaes", cma_generations=2, n_starts=2, duration=0.3, seed=3)
    cfg = TuneConfig(**kw)
    plain, res = _unbudgeted_and_budgeted(cfg, budget=6.0)
    assert CMA_BUDGET_CAPACITY * cfg.cma_generations < res.steps_done
    assert res.steps_done <= _cma_capacity(cfg.cma_generations)
    assert [r["best"] for r in res.history[:2]] == [r["best"] for r in plain.history]


def test_budgeted_hybrid_gives_cmaes_its_share_past_its_count():
    """A hybrid under a budget: its CMA-ES is open-ended until ``hybrid_fraction`` of the
    budget (not its count), then the gradient phase has the rest; its first generations are
    those of a run without a budget."""
    kw = dict(method="hybrid", cma_generations=2, steps=2, n_starts=2, duration=0.3, seed=3)
    cfg = TuneConfig(**kw, hybrid_fraction=0.5)
    plain, res = _unbudgeted_and_budgeted(cfg, budget=6.0)
    cma = [r for r in res.history if r["phase"] == "cmaes"]
    grad = [r for r in res.history if r["phase"] == "gradient"]
    assert len(cma) > cfg.cma_generations and len(grad) >= 1
    plain_cma = [r["best"] for r in plain.history if r["phase"] == "cmaes"]
    assert [r["best"] for r in cma[: len(plain_cma)]] == plain_cma


def test_warm_up_stops_waiting_at_the_deadline_and_a_later_call_waits_for_it():
    """A cold compile longer than the budget: the call stops waiting for the phase's warm-up at
    its deadline (the phase then takes no step) and the warm-up goes on; the next call of the
    same problem waits for it rather than starting a second one."""
    import threading

    from tuning.autotune import _warm_up

    class Slow(FakePhase):
        warm_key = ("slow", 1)

        def __init__(self):
            super().__init__(3, FakeClock())
            self.calls, self.running, self.most = 0, 0, 0
            self.lock = threading.Lock()

        def step(self, s):
            with self.lock:
                self.calls, self.running = self.calls + 1, self.running + 1
                self.most = max(self.most, self.running)
            time.sleep(1.0)  # a compilation
            with self.lock:
                self.running -= 1
            return s + 1, {}

    ph = Slow()
    t0 = time.perf_counter()
    (ready,) = _warm_up([ph], [t0 + 0.2], [])
    assert not ready(t0 + 0.2)
    assert time.perf_counter() - t0 < 0.7 and ph.calls == 1
    (again,) = _warm_up([ph], [time.perf_counter() + 10.0], [])
    assert again(time.perf_counter() + 10.0)
    assert ph.calls == 1 and ph.most == 1 and ph.running == 0


def test_a_phase_not_built_by_its_deadline_takes_no_step_and_the_next_one_runs():
    clock = FakeClock()
    first, second = FakePhase(5, clock), FakePhase(2, clock)
    asked = []

    def not_built(end):
        asked.append(end)
        clock.now = end  # waited for its build until the deadline
        return False

    state = TuneState(0, (0, 0), [])
    out, status = run_phases(
        [first, second], state, deadlines=[4.0, 10.0], open_ended=[True, False],
        ready=[not_built, lambda end: True], clock=clock, t_call=0.0,
    )  # fmt: skip
    assert asked == [4.0] and status == RESULTS.time_budget
    assert [r["phase_step"] for r in out.history] == [1, 2] and out.phase == 2
    # without deadlines nothing is waited for: the counts decide
    out, status = run_phases([FakePhase(2, clock)], TuneState(0, (0,), []), ready=[not_built])
    assert len(out.history) == 2 and status == RESULTS.successful and len(asked) == 1


def test_a_budget_that_ends_before_the_metrics_programs_returns_the_start_unsimulated(
    monkeypatch,
):
    """No compilation here: the set-up is held until the call has returned."""
    import importlib
    import threading

    from pneujax.controllers import reference_gains

    at = importlib.import_module("tuning.autotune")  # the module (tuning.autotune: the function)

    release = threading.Event()
    monkeypatch.setattr(at, "_walk", lambda problem: None)
    monkeypatch.setattr(at, "_set_up", lambda problem, t_call, done: release.wait(30))
    monkeypatch.setattr(at, "_budget_end", lambda config, t_call: t_call)
    try:
        res = autotune("pid", TRAJS, mode="both", steps=4, n_starts=2, method="gradient",
                       time_budget=5.0)  # fmt: skip
    finally:
        release.set()
    assert res.status == RESULTS.time_budget and res.steps_done == 0 and not res.history
    assert res.per_trajectory == {t: reference_gains("pid", t) for t in TRAJS}
    assert res.shared == reference_gains("pid", TRAJS[0])
    assert all(np.isnan(v) for v in res.rmse_thesis.values())
    assert all(np.isnan(v) for v in res.rmse_per_trajectory.values())
    assert res.note.startswith("budget spent building: 0 of 2 programs built")
    assert "not simulated" in res.note


def test_build_note_names_what_was_not_built():
    from tuning.autotune import _build_note

    assert _build_note([("a", True), ("b", True)]) == ""
    note = _build_note([("a", True), ("b", False), ("c", False)])
    assert note == "budget spent building: 1 of 3 programs built (not in time: b; c)"


def test_a_budgeted_robust_run_whose_pick_is_not_built_in_time_keeps_the_searches_gains(
    monkeypatch,
):
    """No compilation: the pick's set-up is held past the budget and the jobs are stand-ins.
    gains.json then holds the w = 1 searches' gains, with no front nor held-out report, and the
    notes say what was left out."""
    import importlib
    import threading
    import types

    import pneujax as pj
    import tuning

    product = importlib.import_module("tuning.product")
    plan = tuning.plan_robust(["pid"], ["yd3"], params=pj.PlantParams.test_bed(), duration=0.3,
                              ensemble=2, n_heldout=2, n_validation=3, time_budget=5.0)  # fmt: skip
    release, budgets = threading.Event(), []
    monkeypatch.setattr(product, "_post_reserve", lambda plan: release.wait(30))
    monkeypatch.setattr(product, "WRITE_RESERVE", 4.9)  # the post waited for 0.1 s at most

    def jobs(plan, ckpt, resume, progress, budget, ahead):
        budgets.append(budget)
        gains = {"yd3": {"kp": 1.0}}
        ran = types.SimpleNamespace(per_trajectory=gains, shared=None, note="")
        late = types.SimpleNamespace(per_trajectory={}, shared=None, note="budget spent x")
        return {("pid", 1.0): ran, ("pid", "constrained"): late}, RESULTS.time_budget

    monkeypatch.setattr(product, "_run_jobs", jobs)
    try:
        res = product.run_plan(plan, background_compile=False)
    finally:
        release.set()
    assert res.front is None and res.heldout is None
    assert res.gains == {"pid": {"per_trajectory": {"yd3": {"kp": 1.0}}, "shared": None}}
    assert res.notes == (product.POST_NOTE, "pid (w = constrained): budget spent x")
    assert res.status == RESULTS.time_budget and budgets[0] < 0.1
    # in time: its seconds are kept for it
    monkeypatch.setattr(product, "_post_reserve", lambda plan: 1.5)
    assert product._budgeted_post_reserve(plan, time.perf_counter() + 30.0) == 1.5


def test_a_background_thread_starts_no_program_once_the_process_ends(monkeypatch):
    """At exit (programs._drain) a background thread raises at its next program call instead
    of building or running it; other threads are not affected. No compilation: the call
    raises before building, and the main thread's call is of a program built already."""
    import threading

    from pneujax import programs

    prog = programs.jit(lambda x: x + 1, name="test.shutdown")
    assert float(prog(np.float64(1.0))) == 2.0
    monkeypatch.setattr(programs, "_SHUTDOWN", threading.Event())
    programs._SHUTDOWN.set()
    seen = []

    def work():
        try:
            prog(np.float64(1.0))
            seen.append("ran")
        except programs._Stopped:
            seen.append("stopped")

    programs.background_thread(work, "test").join()
    assert seen == ["stopped"] and programs.background_alive() == 0
    assert float(prog(np.float64(2.0))) == 3.0  # the caller's own thread still runs


def test_the_command_counts_its_start_in_the_budget_and_writes_figures_only_if_they_fit():
    """No compilation: a plan is data, and the background builder is a stand-in."""
    import argparse
    import types

    import tuning
    from pneujax.cli.autotune_args import budget_left
    from pneujax.cli.autotune_outputs import FIGURE_SECONDS, figures_under_budget
    from tuning.product import prefetch_items

    plan = tuning.plan_robust(["pid", "smc"], ["yd3"], duration=0.3, time_budget=60.0)
    args = argparse.Namespace(started=100.0, no_plots=False, time_budget=60.0)
    assert budget_left(plan, args, 107.5).time_budget == 52.5
    assert budget_left(plan, args, 500.0).time_budget == 1e-3
    free = tuning.plan_robust(["pid"], ["yd3"], duration=0.3)
    assert budget_left(free, args, 107.5) is free

    class Ahead:
        def __init__(self, walked):
            self.walked_all, self.asked = walked, []

        def wait(self, index, timeout):
            self.asked.append((index, timeout))
            return True  # the walk ended (walked, or stopped: only `walked` tells)

        def walked(self, index):
            return self.walked_all

    def result(walked):
        return types.SimpleNamespace(background=Ahead(walked), results={"pid": 0, "smc": 0})

    now = time.perf_counter()
    n = len(prefetch_items(plan)) + 1
    ok = result(True)
    assert figures_under_budget(args, plan, ok, now, 1) == (True, "")
    assert ok.background.asked == [(n - 1, 0.0)]  # the figures' item: the builder's last
    plots, why = figures_under_budget(args, plan, result(False), now, 1)
    assert not plots and "not built" in why
    late = now - plan.time_budget - 1.0 + 2 * FIGURE_SECONDS - 0.5  # 0.5 s short of two plots
    plots, why = figures_under_budget(args, plan, result(True), late, 1)
    assert not plots and "they need about 4 s" in why
    assert figures_under_budget(args, free, result(False), now, 1) == (True, "")
    off = argparse.Namespace(no_plots=True)
    assert figures_under_budget(off, plan, result(True), now, 1) == (False, "")


def test_stop_background_stops_the_threads_started_before_it_only():
    """A budgeted run that is done stops what it left building (programs.stop_background): a
    thread started before raises at its next program call, one started after runs, and a
    stopped prefetch walk does not count as walked. No compilation: the program is built
    first, on this thread."""
    import threading

    from pneujax import programs

    prog = programs.jit(lambda x: x * 2, name="test.stop_background")
    assert float(prog(np.float64(1.0))) == 2.0
    go, seen = threading.Event(), []

    def work():
        go.wait(30)
        try:
            prog(np.float64(1.0))
            seen.append("ran")
        except programs._Stopped:
            seen.append("stopped")

    before = programs.background_thread(work, "test-before")
    walk = programs.prefetch([lambda: go.wait(30) and prog(np.float64(1.0))])
    programs.stop_background()
    after = programs.background_thread(work, "test-after")
    go.set()
    before.join(), after.join(), walk.join(30)
    assert sorted(seen) == ["ran", "stopped"]
    assert walk.wait(0, 0.0) and not walk.walked(0)
