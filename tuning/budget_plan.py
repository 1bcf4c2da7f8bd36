"""The budget plan: how a robust run (:func:`tuning.product.run_plan`) spends a ``time_budget``.

Issue 23, item 4: a call with ``time_budget=B`` returns within B + 1 s, warm or cold, and counts
what it compiles in the budget. On a cold cache the programs are most of the budget (a tight
one, 60 s for three controllers on 2 cores, holds fewer builds than the run may need), so the
plan decides what is built first, who shares the budget, and what is left out and says so.
:func:`tuning.product.run_plan` and its job loop (:func:`tuning.product._run_jobs`) apply it;
nothing here runs a search.

**What is built first.** The background builder (:func:`pneujax.programs.prefetch` of
:func:`tuning.product.prefetch_items`, :data:`BUILDERS` threads) walks every ``w = 1`` job's
forward metrics program first (the first program a search needs, all CMA-ES needs, and the
programs of the pick and the held-out report), then each ``w = 1`` job's whole walk (its
gradient ``steps`` program), then the pick and the report, then the later jobs (front weights,
the constrained searches), which a tight budget drops first (:func:`_job_item`,
:func:`_post_item`: the items' indices). :class:`_Pace` stamps each walk and says when an item
will have been built, playing the builder's threads forward at the mean item time so far.

**What is kept.** :data:`WRITE_RESERVE` for the writers; a robust run then what its pick and
held-out report are measured to need (:class:`_PostReserve`: one run on stand-in gains beside
the jobs, once the builder has built their programs; :data:`POST_GUESS` of what is left until
then; 0 once it cannot fit or the pace says it will not be built in time: no pick is made,
:data:`POST_NOTE`).

**How shares are given.** Each job's share is what is left divided equally among the jobs
still to run (:func:`_sharers`); compilation counts in it. With a background builder:

- the ``w = 1`` jobs run as their forward metrics programs come: the next to run is the
  first, in turn, whose program the builder has walked (:func:`_first_ready`), waiting for one
  (the ``w = 1`` jobs could not use that time: their programs are building) until each of the
  others has :data:`W1_FLOOR` s left, then the first in turn; its share is counted from the end
  of that wait; the results keep the plan's order;
- the later jobs (front weights, the constrained searches) count in a ``w = 1`` job's share
  only when their first one's programs are built, or would be by the time it would start at
  the builder's pace so far (:meth:`_Pace.eta`); otherwise the ``w = 1`` jobs share what is left
  among themselves (a tight cold budget drops the later jobs first), each later ``w = 1`` job
  counted only when its metrics program would be built by its turn, and at most one per
  :data:`W1_MIN_SHARE` s;
- a ``w = 1`` hybrid whose steps program the pace puts after its CMA-ES deadline runs with
  ``hybrid_fraction`` :data:`COLD_HYBRID_FRACTION` (:func:`_steps_late`; its note says
  :data:`COLD_NOTE`), not resumed ones.

A job that ends early hands what it left on to the jobs after it.

**What a job not run says.** A later job starts only once its programs are built, waiting for
them at most its share: one whose programs are not built within its share is not started (it
would compile past the budget), nor are the ones after it (their programs come later); each
says so in :attr:`tuning.product.RobustResult.notes` (``"<controller> (w = <weight>): not run:
its programs were not built within its share of the budget"``) and the status is
``time_budget``. The ``w = 1`` searches always run (they make ``gains.json``): a cold one whose
metrics program is not built within its share returns the start's gains and says so in its
note; without the pick, :data:`POST_NOTE`.

Without a budget only the builder's order (each job's walk in turn, then the pick and the
report) and the pace's stamps apply.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .product import RobustPlan


BUILDERS = 2
"""Background builder threads of a run (``background_compile``): on a 2-core CPU the search
uses one core and the XLA compilations the other, and when the search waits for a program
both cores compile. Each compilation holds a few hundred MB while it runs. Here because the
pace (:class:`_Pace`) plays that many threads forward."""


def _n_first(plan: RobustPlan) -> int:
    """How many ``w = 1`` jobs ``plan`` has (they come first, :func:`tuning.jobs.plan_jobs`)."""
    return sum(job.weight == 1.0 for job in plan.jobs)


def _job_item(plan: RobustPlan, i: int) -> int:
    """The index of job ``i``'s whole walk among :func:`tuning.product.prefetch_items`."""
    if plan.time_budget is None:
        return i
    m = _n_first(plan)
    return m + i if i < m else 2 * m + int(plan.robust) + (i - m)


def _post_item(plan: RobustPlan) -> int | None:
    """The index of the pick's and report's item among :func:`tuning.product.prefetch_items`
    (None: not a robust run)."""
    if not plan.robust:
        return None
    return len(plan.jobs) if plan.time_budget is None else 2 * _n_first(plan)


class _Pace:
    """The background builder's items (``items``), each stamped when its walk starts and ends,
    and the builder's pace measured from those stamps (:meth:`eta`). The item at ``free`` (the
    pick and the report, whose programs are the jobs' metrics programs) costs nothing in it;
    ``workers``: the builder's threads (:data:`BUILDERS`)."""

    def __init__(self, t0: float, items, free: int | None = None, workers: int = BUILDERS):
        from functools import partial

        self.t0, self.free, self.workers = t0, free, max(1, int(workers))
        self.started, self.done = {}, {}
        self.items = [partial(self._walk, i, item) for i, item in enumerate(items)]

    def _walk(self, i: int, item) -> None:
        self.started[i] = time.perf_counter()
        item()
        self.done[i] = time.perf_counter()

    def eta(self, index: int, now: float, alone: bool = False) -> float:
        """When items ``0 … index`` (``alone``: item ``index``) will have been walked (a
        ``time.perf_counter()`` value): ``now`` if they were; else, with each item taking the
        mean time of those walked so far (``inf`` before any ended), the items in progress
        ending that long after they started (``now`` at the earliest) and those not started
        taken in order by the first thread free, when the last of them ends. Each item builds
        about one program (a job's metrics or steps program)."""
        import heapq

        todo = [i for i in range(index + 1) if i not in self.done]
        if not todo or (alone and index in self.done):
            return now
        took = [self.done[i] - self.started[i] for i in self.done if i != self.free]
        if not took:
            return float("inf")
        each = sum(took) / len(took)
        ends, threads = {}, []
        for i in todo:
            cost = 0.0 if i == self.free else each
            if i in self.started:
                ends[i] = max(self.started[i] + cost, now)
                threads.append(ends[i])
        threads += [now] * max(self.workers - len(threads), 0)
        heapq.heapify(threads)
        for i in todo:
            if i not in self.started:
                ends[i] = heapq.heappop(threads) + (0.0 if i == self.free else each)
                heapq.heappush(threads, ends[i])
        return ends[index] if alone else max(ends.values())


def _post_reserve(plan: RobustPlan, built: bool = False) -> float:
    """Seconds a budgeted robust run keeps for its pick and held-out report: they are run on
    stand-in results (every job's gains the thesis', so the same candidates and programs as
    the run's), once to compile their programs inside the budget (unless ``built``: the
    background builder has built them), then timed on a run; the reserve is twice that, plus
    0.5 s for the writers."""
    from .product import _pick_and_report, _stand_ins

    jobs, results = _stand_ins(plan)
    if not built:
        _pick_and_report(plan, jobs, results)
    t0 = time.perf_counter()
    _pick_and_report(plan, jobs, results)
    return 2.0 * (time.perf_counter() - t0) + 0.5


WRITE_RESERVE = 1.0
"""Seconds a budgeted run keeps at the end of its budget for its writers (``gains.json``, the
tables, the histories; the command decides on its figures by what is left,
:mod:`pneujax.cli.autotune`)."""

POST_NOTE = ("budget spent building: the pick and the held-out report were not built in time; "
             "gains.json holds the w = 1 searches' gains")  # fmt: skip


POST_GUESS = 0.1
"""Share of what is left of a budgeted robust run that its jobs keep for the pick and the
held-out report while :class:`_PostReserve` has not measured them yet. A guess: measured,
they took 100 s warm for the three default controllers under a load of 6-8 on 2 cores (about
half that alone), so a 60 s budget never holds them and a 600 s one does."""


class _PostReserve:
    """What a budgeted robust run keeps for its pick and held-out report, measured on a daemon
    thread (a :class:`tuning.autotune._Warming`) that does not hold the jobs up.

    With a background builder (``ahead``, ``pace``: :func:`tuning.product.run_plan`'s) the
    thread waits until the builder has walked the pick's item (``item``: every ``w = 1`` job's
    programs and the pick's are built), then times one run of the pick and the report on
    stand-in results (:func:`_post_reserve`, ``built=True``): it runs on the core the builder
    leaves idle.
    Without one it compiles and times them itself (:func:`_post_reserve`). In a
    ``jax.distributed`` run it is measured before the jobs and always waited for (every
    process must run the pick's collectives in one order).

    Call it for the seconds the jobs keep now: the measurement once it is done and while it
    fits in what is left before ``end``, else 0 (the pick will not be made: its time goes to
    the jobs); 0 too while the builder's pace says the pick's programs will not be built by
    ``end`` (:meth:`_Pace.eta`, once it has a pace); else :data:`POST_GUESS` of what is
    left."""

    def __init__(self, plan: RobustPlan, end: float, ahead=None, pace=None, item=None):
        import jax

        from .autotune import _Warming

        self.end, self._pace, self._item = end, pace, item

        def measure():
            if ahead is None or item is None:
                return _post_reserve(plan)
            ahead.wait(item)
            return _post_reserve(plan, built=True) if ahead.walked(item) else None

        self._job = _Warming(measure)
        if jax.process_count() > 1:
            self._job.wait(float("inf"))

    def measured(self, end: float) -> float | None:
        """The measured seconds, waiting for them until ``end`` (a ``time.perf_counter()``
        value), or None when they were not measured by then (its builds go on, daemon
        threads)."""
        import jax

        if not self._job.wait(float("inf") if jax.process_count() > 1 else end):
            return None
        return self._job.result()

    def __call__(self) -> float:
        now = time.perf_counter()
        left = max(self.end - now, 0.0)
        got = self.measured(0.0)
        if got is not None:
            return got if got <= left else 0.0
        if self._pace is not None and self._item is not None:
            eta = self._pace.eta(self._item, now)  # inf: no pace yet (nothing walked)
            if self.end <= eta < float("inf"):
                return 0.0
        return POST_GUESS * left


W1_MIN_SHARE = 15.0
"""Seconds below which a ``w = 1`` job's share is not cut to make room for a later ``w = 1``
job, when the later jobs (front weights, constrained) are left out of the shares (a cold
budget, :func:`_sharers`): a share shorter than a job's set-up, one CMA-ES generation and its
report tunes nothing. A default job (six trajectories, 8 plants) gave its first CMA-ES
record 29 s after its call here under a load of 6-7 on 2 cores (18 s of CPU, with its steps
program compiling beside it); alone about half of that. A guess to measure alone."""

W1_FLOOR = 2.0
"""Seconds of the budget a ``w = 1`` job that waits for its metrics program leaves to each
``w = 1`` job after it (:func:`tuning.product._run_jobs`)."""


POLL = 0.25
"""Seconds between looks at which ``w = 1`` job's metrics program the builder has walked
(:func:`_first_ready`)."""


def _first_ready(rest: list, ahead, pace, clock, until: float) -> int:
    """The first of ``rest`` (``w = 1`` job indices, in turn) whose metrics program (under a
    budget, item ``k``) the builder has walked (``pace.done``; without a pace, items ``0 …
    k``), waiting for one until ``until`` (a ``clock()`` value) or until the builder's walk of
    items ``0 … rest[0]`` ended, else ``rest[0]``: the builders build side by side, and the
    program that comes first serves its job first."""
    while True:
        for k in rest:
            if (k in pace.done) if pace is not None else ahead.walked(k):
                return k
        wait = until - clock()
        if wait <= 0 or ahead.wait(rest[0], min(wait, POLL)):
            return rest[0]  # the time is up, or the first's walk ended without it (stopped)


COLD_HYBRID_FRACTION = 0.9
"""``hybrid_fraction`` of a budgeted ``w = 1`` hybrid job whose gradient steps program the
builder's pace says will come after its CMA-ES deadline (:func:`_steps_late`): CMA-ES keeps
the time the gradient phase would have spent waiting, idle, for a program that comes too late
(the last 10 % stays the gradient's, should it come sooner)."""

COLD_NOTE = "CMA-ES kept the gradient's share (its steps program was not expected in time)"


def _steps_late(plan: RobustPlan, i: int, cfg, ahead, pace, now: float) -> bool:
    """Whether ``w = 1`` job ``i`` (a budgeted hybrid, on ``cfg``'s share) would wait, idle,
    for its gradient steps program: it is not built, and the builder's pace
    (:meth:`_Pace.eta` of the job's whole walk) puts it after the job's CMA-ES deadline (its
    ``hybrid_fraction`` of the share from ``now``)."""
    if plan.jobs[i].weight != 1.0 or cfg.method != "hybrid" or pace is None or ahead is None:
        return False
    if plan.time_budget is None or cfg.hybrid_fraction >= COLD_HYBRID_FRACTION:
        return False
    item = _job_item(plan, i)
    if ahead.walked(item):
        return False
    return pace.eta(item, now) > now + cfg.hybrid_fraction * cfg.time_budget


def _sharers(plan: RobustPlan, i: int, ahead, pace, left: float, now: float,
             after=None) -> int:  # fmt: skip
    """How many jobs share what is left at job ``i`` (:func:`tuning.product._run_jobs`): all
    those still to run, but at a ``w = 1`` job with a background builder (``ahead``) and its
    pace (``pace``, :meth:`_Pace.eta`; None: count by what is built only), a later job only
    when its programs are built or would be by the time it would start: a later ``w = 1`` job
    by its metrics program (under a budget, item ``k``; it runs anyway, on what is left when
    its turn comes), the front and constrained jobs by the first one's whole walk. When those
    are left out, the ``w = 1`` jobs counted are at most one per :data:`W1_MIN_SHARE` s left
    (at least this one)."""
    n, m = len(plan.jobs), _n_first(plan)
    if i >= m or ahead is None:
        return n - i
    after = list(range(i + 1, m)) if after is None else list(after)
    w1 = 1 + len(after)
    if pace is not None and plan.time_budget is not None:
        share = left / w1  # they run as their programs come: in the order of their etas
        etas = sorted(pace.eta(k, now, alone=True) for k in after)
        w1 = 1 + sum(eta <= now + (q + 1) * share for q, eta in enumerate(etas))
    everyone = 1 + len(after) + (n - m)
    if m == n:
        return min(w1, max(1, int(left // W1_MIN_SHARE)))
    item = _job_item(plan, m)
    if ahead.walked(item):
        return everyone
    start = now + (1 + len(after)) * left / everyone  # when the first later job would start
    if pace is not None and pace.eta(item, now) <= start:
        return everyone
    return min(w1, max(1, int(left // W1_MIN_SHARE)))
