"""The budget plan of a robust run (tuning.budget_plan: _Pace, _PostReserve, the shares;
tuning.product: prefetch_items, _run_jobs). No compilation: plans are data, and the clock, the
background builder and the search are stand-ins whose programs become ready at given times."""

import functools
import types

import pytest

import tuning
from pneujax.status import RESULTS
from tuning import budget_plan, product
from tuning.jobs import warm_job, warm_metrics


class _Clock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class _Ahead:
    """A background builder whose item ``i`` is walked at clock time ``ready[i]`` (inf:
    never); waiting moves the clock to when the items are ready, or by the whole timeout."""

    def __init__(self, clock, ready):
        self.clock, self.ready, self.asked = clock, dict(ready), []

    def _at(self, index):
        return max(self.ready.get(i, float("inf")) for i in range(index + 1))

    def wait(self, index, timeout=None):
        self.asked.append((index, timeout))
        at, timeout = self._at(index), max(timeout, 0.0)
        if at <= self.clock.t + timeout:
            self.clock.t = max(self.clock.t, at)
            return True
        self.clock.t += timeout
        return False

    def walked(self, index):
        return self._at(index) <= self.clock.t


class _Oracle:
    """A pace that knows when the items will be ready."""

    def __init__(self, ahead):
        self.ahead = ahead

    def eta(self, index, now, alone=False):
        at = self.ahead.ready.get(index, float("inf")) if alone else self.ahead._at(index)
        return max(at, now)

    @property
    def done(self):
        return {i for i, t in self.ahead.ready.items() if t <= self.ahead.clock.t}


def _search(clock, shares, t_built=None, fractions=None):
    """A budgeted search that uses its share (its programs built by then: ``t_built``
    ``{controller: clock time}``, else its note says it could not build them); ``fractions``
    gets each call's ``hybrid_fraction``."""

    def search(controller, trajectories, config, **_):
        shares.append((controller, config.time_budget))
        if fractions is not None:
            fractions.append(config.hybrid_fraction)
        start = clock.t
        clock.t += config.time_budget
        built = t_built is None or t_built.get(controller, 0.0) <= start + config.time_budget
        note = "" if built else "budget spent building: 0 of 2 programs built"
        return types.SimpleNamespace(status=RESULTS.time_budget, note=note)

    return search


def _plan(controllers=("pid", "smc", "npid"), budget=60.0):
    return tuning.plan_robust(list(controllers), ["yd3"], duration=0.3, time_budget=budget)


def _what(item):
    return (item.func.__name__, getattr(item.args[0], "name", None))


def test_the_builder_walks_every_w1_jobs_metrics_program_first_under_a_budget():
    plan = _plan()
    names = [j.name for j in plan.jobs]
    assert names == ["pid", "smc", "npid", "pid_constrained", "smc_constrained",
                     "npid_constrained"]  # fmt: skip
    got = [_what(it) for it in product.prefetch_items(plan)]
    assert got == [("warm_metrics", "pid"), ("warm_metrics", "smc"), ("warm_metrics", "npid"),
                   ("warm_job", "pid"), ("warm_job", "smc"), ("warm_job", "npid"),
                   ("_warm_post", None), ("warm_job", "pid_constrained"),
                   ("warm_job", "smc_constrained"), ("warm_job", "npid_constrained")]  # fmt: skip
    items = product.prefetch_items(plan)
    for i, job in enumerate(plan.jobs):
        it = items[budget_plan._job_item(plan, i)]
        assert it.func is warm_job and it.args[0] is job
        if job.weight == 1.0:
            assert items[i].func is warm_metrics and items[i].args[0] is job
    assert items[budget_plan._post_item(plan)].func is product._warm_post
    # Without a budget the order is the one it was: the jobs in turn, then the pick.
    free = tuning.plan_robust(["pid", "smc"], ["yd3"], duration=0.3)
    got = [_what(it) for it in product.prefetch_items(free)]
    assert got == [("warm_job", "pid"), ("warm_job", "smc"), ("warm_job", "pid_constrained"),
                   ("warm_job", "smc_constrained"), ("_warm_post", None)]  # fmt: skip
    assert [budget_plan._job_item(free, i) for i in range(4)] == [0, 1, 2, 3]
    assert budget_plan._post_item(free) == 4
    nominal = tuning.plan_robust(["pid"], ["yd3"], robust=False, duration=0.3, time_budget=9.0)
    assert [_what(it) for it in product.prefetch_items(nominal)] == [
        ("warm_metrics", "pid"), ("warm_job", "pid")]  # fmt: skip
    assert budget_plan._post_item(nominal) is None


def test_a_tight_cold_budget_drops_the_later_jobs_and_shares_among_the_w1_jobs():
    """Cold: each controller's metrics program is built about 20 s apart, the steps programs
    and the later jobs' never in time. The w = 1 jobs wait for their metrics program (the time
    could not be used otherwise), then share what is left among themselves; the later jobs are
    not run, and each says so. The clock does not pass the budget."""
    plan, clock, shares = _plan(), _Clock(), []
    ready = {0: 120.0, 1: 125.0, 2: 140.0}  # the metrics programs; the rest never in time
    ahead = _Ahead(clock, ready)
    skipped, fractions = [], []
    jobs, status = product._run_jobs(plan, None, {}, None, budget=75.0, ahead=ahead, clock=clock,
                                     search=_search(clock, shares, fractions=fractions),
                                     pace=_Oracle(ahead), skipped=skipped)  # fmt: skip
    # their steps programs come after their CMA-ES deadlines: CMA-ES keeps the gradient's time
    assert fractions == [budget_plan.COLD_HYBRID_FRACTION] * 3
    assert all(r.note.endswith(budget_plan.COLD_NOTE) for r in jobs.values())
    assert status == RESULTS.time_budget
    assert list(jobs) == [("pid", 1.0), ("smc", 1.0), ("npid", 1.0)]
    # pid waited 20 s (item 0), then 55 s left among 3; smc's and npid's were ready in time
    assert shares == [(c, pytest.approx(55.0 / 3)) for c in ("pid", "smc", "npid")]
    assert {i for i, _ in ahead.asked} == {0} and max(t for _, t in ahead.asked) <= budget_plan.POLL
    assert clock.t - 100.0 <= 75.0 + 1e-9
    assert skipped == [f"{c} (w = constrained): not run: its programs were not built within "
                       "its share of the budget" for c in ("pid", "smc", "npid")]  # fmt: skip


def test_the_w1_job_whose_metrics_program_comes_first_runs_first():
    """smc's program is built before pid's: smc searches while pid's builds; the results keep
    the plan's order. A w = 1 job waits for a program at most until each w = 1 job after it
    has W1_FLOOR s left; then the first in turn runs on what is left."""
    plan, clock, shares = _plan(), _Clock(), []
    ahead = _Ahead(clock, {0: 140.0, 1: 110.0, 2: 135.0})
    jobs, _ = product._run_jobs(plan, None, {}, None, budget=95.0, ahead=ahead, clock=clock,
                                search=_search(clock, shares), pace=_Oracle(ahead))  # fmt: skip
    assert [c for c, _ in shares] == ["smc", "npid", "pid"]  # npid's came before pid's
    assert shares[0][1] == pytest.approx(85.0 / 3)  # pid's and npid's come in time for theirs
    assert list(jobs) == [("pid", 1.0), ("smc", 1.0), ("npid", 1.0)]
    # nothing built in time: the wait ends with W1_FLOOR s left for each later w = 1 job
    clock.t, shares[:] = 100.0, []
    never = _Ahead(clock, {})
    product._run_jobs(plan, None, {}, None, budget=30.0, ahead=never, clock=clock,
                      search=_search(clock, shares), pace=_Oracle(never))  # fmt: skip
    assert shares[0] == ("pid", pytest.approx(2 * budget_plan.W1_FLOOR))
    assert [c for c, _ in shares] == ["pid", "smc", "npid"]


def test_a_w1_share_is_not_cut_below_the_least_that_tunes():
    """35 s left for three w = 1 jobs: two shares of 17.5 s rather than three of 11.7 s
    (W1_MIN_SHARE); the third runs on what is left and its note says what it could not do."""
    assert 35.0 / 3 < budget_plan.W1_MIN_SHARE <= 17.5
    plan, clock, shares = _plan(), _Clock(), []
    ahead = _Ahead(clock, {0: 120.0, 1: 120.0, 2: 120.0})
    product._run_jobs(plan, None, {}, None, budget=55.0, ahead=ahead, clock=clock,
                      search=_search(clock, shares), pace=_Oracle(ahead))  # fmt: skip
    assert shares == [("pid", pytest.approx(17.5)), ("smc", pytest.approx(17.5)),
                      ("npid", pytest.approx(1e-3))]  # fmt: skip


def test_a_w1_job_whose_metrics_program_comes_too_late_takes_no_share_of_the_others():
    """npid's metrics program comes after the budget's end: pid and smc share the time, and
    npid runs on what is left (its search then says what it could not build)."""
    plan, clock, shares = _plan(), _Clock(), []
    ahead = _Ahead(clock, {0: 120.0, 1: 125.0, 2: 170.0})
    jobs, _ = product._run_jobs(plan, None, {}, None, budget=55.0, ahead=ahead, clock=clock,
                                search=_search(clock, shares), pace=_Oracle(ahead))  # fmt: skip
    assert shares[:2] == [("pid", pytest.approx(17.5)), ("smc", pytest.approx(17.5))]
    assert shares[2] == ("npid", pytest.approx(1e-3)) and clock.t - 100.0 <= 55.0 + 1e-2
    assert list(jobs) == [("pid", 1.0), ("smc", 1.0), ("npid", 1.0)]


def test_a_warm_budget_keeps_the_equal_shares_of_every_job():
    """Warm (every program ready within a second): every job runs on an equal share of what
    is left, as before the budget plan."""
    plan, clock, shares = _plan(), _Clock(), []
    ahead, fractions = _Ahead(clock, {i: 100.0 + 0.1 * i for i in range(10)}), []
    jobs, status = product._run_jobs(plan, None, {}, None, budget=60.0, ahead=ahead, clock=clock,
                                     search=_search(clock, shares, fractions=fractions),
                                     pace=_Oracle(ahead))  # fmt: skip
    want = [plan.jobs[i].config.hybrid_fraction for i in range(6)]
    assert fractions == want and 0.5 in want and 0.75 in want  # the presets' own
    assert all(r.note == "" for r in jobs.values())
    assert len(jobs) == 6 and status == RESULTS.time_budget
    assert [s for _, s in shares] == pytest.approx([10.0] * 6)
    # Without a builder (background_compile off) every job runs on its share, as before.
    clock.t, shares[:] = 100.0, []
    jobs, _ = product._run_jobs(plan, None, {}, None, budget=60.0, clock=clock,
                                search=_search(clock, shares))  # fmt: skip
    assert [s for _, s in shares] == pytest.approx([10.0] * 6)


def test_the_later_jobs_count_when_the_builder_would_have_them_by_their_start():
    """A long cold budget: the later jobs' programs come at 250 s, before their start at
    about 100 + 3 × 600 / 6 s, so the w = 1 jobs keep an equal share of all six; one that
    comes after that start is dropped from the shares."""
    plan, clock, shares = _plan(budget=600.0), _Clock(), []
    ready = {i: 120.0 + 10 * i for i in range(7)} | {i: 250.0 for i in range(7, 10)}
    ahead = _Ahead(clock, ready)
    jobs, _ = product._run_jobs(plan, None, {}, None, budget=600.0, ahead=ahead, clock=clock,
                                search=_search(clock, shares), pace=_Oracle(ahead))  # fmt: skip
    assert len(jobs) == 6
    assert shares[0][1] == pytest.approx(580.0 / 6)
    clock.t, shares[:] = 100.0, []
    late = _Ahead(clock, ready | {7: 500.0})
    jobs, _ = product._run_jobs(plan, None, {}, None, budget=600.0, ahead=late, clock=clock,
                                search=_search(clock, shares), pace=_Oracle(late))  # fmt: skip
    assert shares[0][1] == pytest.approx(580.0 / 3)  # later jobs left out of the shares
    # A pace that cannot tell yet (no item walked) counts them only when built.
    clock.t = 120.0
    assert budget_plan._sharers(plan, 0, late, None, 580.0, 120.0) == 3
    assert budget_plan._sharers(plan, 3, late, None, 10.0, 120.0) == 3  # a later job: all left


def test_a_later_job_not_built_within_its_share_is_not_started_nor_any_after_it():
    """Compilation counts in the budget: a job after the w = 1 searches waits for its programs
    at most its share of what is left; the first not built by then is not started, nor any
    after it, and each says so. The w = 1 searches always run. (Moved here from
    tests/test_product.py, for the budget plan's item order.)"""
    plan = tuning.plan_robust(["pid", "smc"], ["yd3"], time_budget=100.0, duration=0.3)
    assert [j.name for j in plan.jobs] == ["pid", "smc", "pid_constrained", "smc_constrained"]
    for n_ready, n_run in ((0, 2), (1, 3), (2, 4)):
        clock, shares, skipped = _Clock(), [], []
        ready = {i: 100.0 for i in range(5 + n_ready)}  # the metrics, walks, pick, n_ready
        ahead = _Ahead(clock, ready)
        jobs, status = product._run_jobs(plan, None, {}, None, budget=40.0, ahead=ahead,
                                         clock=clock, search=_search(clock, shares),
                                         skipped=skipped)  # fmt: skip
        assert status == RESULTS.time_budget and len(jobs) == n_run
        assert [c for c, _ in jobs] == ["pid", "smc", "pid", "smc"][:n_run]
        # the later jobs wait for their items (none when the w = 1 jobs took all the time)
        assert [i for i, _ in ahead.asked if i >= 5] == [[], [5, 6], [5, 6]][n_ready]
        assert len(skipped) == 4 - n_run and clock.t - 100.0 <= 40.0 + 1e-9
        if n_run == 2:  # later jobs not built (no pace: only a built one counts): w = 1 share
            assert [s for _, s in shares] == pytest.approx([20.0, 20.0])
        else:
            assert [s for _, s in shares][:2] == pytest.approx([10.0, 10.0])


def test_the_kept_reserve_is_taken_from_every_share():
    plan, clock, shares = _plan(["pid"]), _Clock(), []
    ahead = _Ahead(clock, {i: 100.0 for i in range(4)})
    product._run_jobs(plan, None, {}, None, budget=40.0, ahead=ahead, clock=clock,
                      search=_search(clock, shares), reserve=lambda: 4.0)  # fmt: skip
    assert [s for _, s in shares] == pytest.approx([18.0, 18.0])  # (40 - 4) / 2, then 18 left


def test_the_pace_plays_the_builders_threads_forward_at_the_mean_item_time():
    import time

    t0 = time.perf_counter()
    calls = []
    pace = budget_plan._Pace(t0, [functools.partial(calls.append, i) for i in range(5)], free=2)
    assert pace.workers == budget_plan.BUILDERS == 2
    assert pace.eta(4, t0 + 1.0) == float("inf")  # nothing walked yet: no pace
    pace.items[0]()
    assert calls == [0] and set(pace.done) == set(pace.started) == {0}
    pace.started, pace.done = {0: t0, 1: t0}, {0: t0 + 10.0}  # item 1 in progress since t0
    assert pace.eta(0, t0 + 12.0) == t0 + 12.0  # walked
    assert pace.eta(1, t0 + 12.0) == t0 + 12.0  # overdue at 10 s each: now at the earliest
    assert pace.eta(1, t0 + 4.0) == pytest.approx(t0 + 10.0)
    # from t0 + 4: item 1 ends at 10, the other thread takes 2 (the pick: free) and 3 at 4,
    # ending 3 at 14, then 4 on the first thread free (10) ends at 20
    assert pace.eta(3, t0 + 4.0) == pytest.approx(t0 + 14.0)
    assert pace.eta(4, t0 + 4.0) == pytest.approx(t0 + 20.0)
    assert pace.eta(3, t0 + 4.0, alone=True) == pytest.approx(t0 + 14.0)
    assert pace.eta(2, t0 + 4.0, alone=True) == pytest.approx(t0 + 4.0)  # the pick: free
    assert pace.eta(0, t0 + 4.0, alone=True) == t0 + 4.0  # walked


def test_the_pick_reserve_is_a_guess_until_measured_and_nothing_once_it_cannot_fit(monkeypatch):
    import threading
    import time

    release, calls = threading.Event(), []

    def measure(plan, built=False):
        calls.append(built)
        release.wait(30)
        return 3.25

    monkeypatch.setattr(budget_plan, "_post_reserve", measure)
    end = time.perf_counter() + 50.0
    reserve = budget_plan._PostReserve(_plan(["pid"]), end)  # no builder: it compiles them itself
    assert reserve() == pytest.approx(budget_plan.POST_GUESS * 50.0, rel=0.05)
    assert reserve.measured(time.perf_counter() + 0.05) is None
    release.set()
    assert reserve.measured(time.perf_counter() + 30.0) == 3.25 and reserve() == 3.25
    assert calls == [False]
    # Measured longer than what is left: the pick will not be made, the jobs keep nothing.
    late = budget_plan._PostReserve(_plan(["pid"]), time.perf_counter() + 3.0)
    assert late.measured(time.perf_counter() + 30.0) == 3.25 and late() == 0.0
    # With a builder: measured (one run, built=True) once the builder walked the pick's item;
    # nothing kept while the builder's pace says its programs will not be built in time.
    release.clear()
    calls[:] = []
    walked = threading.Event()

    class Ahead:
        def wait(self, index, timeout=None):
            return walked.wait(timeout)

        def walked(self, index):
            return walked.is_set()

    class Pace:
        eta_at = float("inf")

        def eta(self, index, now):
            return self.eta_at

    pace, end = Pace(), time.perf_counter() + 50.0
    built = budget_plan._PostReserve(_plan(["pid"]), end, Ahead(), pace, item=2)
    guess = pytest.approx(budget_plan.POST_GUESS * 50.0, rel=0.05)
    assert built() == guess and calls == []  # no pace yet (eta inf): the guess
    pace.eta_at = end + 1.0
    assert built() == 0.0 and calls == []  # not built by the end at the pace so far
    pace.eta_at = end - 10.0
    assert built() == pytest.approx(budget_plan.POST_GUESS * 50.0, rel=0.05)
    walked.set()
    release.set()
    assert built.measured(time.perf_counter() + 30.0) == 3.25 and calls == [True]


def test_a_budgeted_cmaes_or_explore_phase_has_no_warm_up_generation():
    """Their one program, the forward metrics program, ran in the budgeted set-up: no
    throwaway generation before their first; other phases still warm up on a thread."""
    from tuning.autotune import _Built, _warm_phase, _Warming
    from tuning.phases import CMAES, Explore

    for kind in (CMAES, Explore):
        job = _warm_phase(object.__new__(kind), None)
        assert isinstance(job, _Built) and job.wait(0.0) and job.result() is None

    class Other:
        def step(self, s):
            return s + 1, {}

        def finish(self, s):
            return s * 10

    job = _warm_phase(Other(), 1)
    assert isinstance(job, _Warming) and job.wait(float("inf")) and job.result() == 20


def test_without_a_budget_every_job_runs_on_its_own_config():
    """The un-budgeted default is untouched by the plan: every job runs, in order, on its
    planned config (no time cap, the preset's hybrid fraction), whatever the builder has."""
    plan = tuning.plan_robust(["pid", "smc"], ["yd3"], duration=0.3)
    clock, seen = _Clock(), []

    def search(controller, trajectories, config, **_):
        seen.append(config)
        return types.SimpleNamespace(status=RESULTS.successful, note="")

    never = _Ahead(clock, {})
    jobs, status = product._run_jobs(plan, None, {}, None, ahead=never, clock=clock,
                                     search=search, pace=_Oracle(never))  # fmt: skip
    assert status == RESULTS.successful and len(jobs) == 4 and never.asked == []
    assert all(a is j.config for a, j in zip(seen, plan.jobs, strict=True))
    assert {c.time_budget for c in seen} == {None}


def test_a_budgeted_call_runs_its_final_report_only_if_one_still_fits():
    """The last deadline keeps two report runs and 0.1 s (a 3 s report: 6.1 s): with less
    than 3 s left at the end of the set-up the call returns the start's gains unsimulated."""
    from tuning.autotune import TuneConfig, _report_fits

    cfg = TuneConfig(time_budget=20.0)
    deadlines = [100.0 + 20.0 - 6.1] * 2  # t_call 100, a 3 s report
    assert _report_fits(cfg, deadlines, 100.0, 116.9)  # 3.1 s left
    assert not _report_fits(cfg, deadlines, 100.0, 117.1)  # 2.9 s left
    assert _report_fits(cfg, [None], 100.0, 500.0)  # no budget
