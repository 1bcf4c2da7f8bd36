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
    budget = 8.0
    t0 = time.perf_counter()
    res = tuning.tune_robust(["pid"], ["yd3"], time_budget=budget, **kw)
    wall = time.perf_counter() - t0
    assert wall <= budget + 1.0, wall
    assert res.status == RESULTS.time_budget and res.heldout and res.front
    assert list(res.jobs) == list(plain.jobs)
    assert all(r.steps_done > 1 for r in res.jobs.values())


def test_budgeted_cmaes_runs_past_its_generation_count():
    """``method="cmaes"`` under a budget: CMA-ES is the last phase, so its generations are
    open-ended too (up to CMA_BUDGET_CAPACITY times the count); the first generations are
    those of a run without a budget."""
    from tuning.autotune import CMA_BUDGET_CAPACITY

    kw = dict(method="cmaes", cma_generations=2, n_starts=2, duration=0.3, seed=3)
    cfg = TuneConfig(**kw)
    plain = autotune("pid", TRAJS, mode="both", config=cfg)
    budget = 6.0
    t0 = time.perf_counter()
    res = autotune("pid", TRAJS, mode="both", config=cfg, time_budget=budget)
    wall = time.perf_counter() - t0
    assert wall <= budget + 1.0, wall
    assert cfg.cma_generations < res.steps_done <= CMA_BUDGET_CAPACITY * cfg.cma_generations
    assert [r["best"] for r in res.history[:2]] == [r["best"] for r in plain.history]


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
    _warm_up([ph], [t0 + 0.2])
    assert time.perf_counter() - t0 < 0.7 and ph.calls == 1
    _warm_up([ph], [time.perf_counter() + 10.0])
    assert ph.calls == 2 and ph.most == 1 and ph.running == 0
