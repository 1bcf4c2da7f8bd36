"""The one loop that runs a tuner's phases (:mod:`tuning.phases`) over one state.

The driver alone owns what is not the search itself: the counts (each phase's ``count``), the
optional wall-clock cap (a deadline per phase, off by default; a phase marked open-ended runs
past its count until its deadline, so a budgeted run uses its budget), progress
(``callback(record)`` after every step), checkpoints (``on_state(state)`` after every
dispatch and at the end), the collective decisions of a ``jax.distributed`` run
(:func:`tuning.collective.agree`, process 0's clock decides) and ``KeyboardInterrupt`` (the
state of the last complete dispatch is kept, and the run says
:data:`pneujax.status.RESULTS.interrupted`).

A *dispatch* is one call of a phase: ``advance(state, limit)`` where the phase has it (the
gradient phase: several steps as one device program, one record per step), else ``step``.
The phase chooses how many steps a dispatch takes from its counts and schedule; the driver
only lowers that with ``limit``: the steps left of the count, and under a deadline the steps
that fit before it at the pace of the phase's last dispatch (one step when there was none
yet).

:class:`TuneState` is all of a run: the index of the running phase, one state per phase (a
phase not yet started holds its zero template) and the history of records. It is data only
(:mod:`tuning.checkpoint`), and a run resumed from it continues bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from pneujax.status import RESULTS

from .collective import agree


@dataclasses.dataclass
class TuneState:
    """Resumable state of a run.

    Attributes:
        phase: Index of the running phase (``len(phases)``: all done).
        states: One state per phase (NamedTuples of arrays); phases after ``phase`` hold their
            :meth:`template`.
        history: One JSON-able record per step, every phase (``step``: 1, 2, … over the run;
            ``phase``, ``phase_step`` of ``phase_steps``; ``seconds`` since the call).
    """

    phase: int
    states: tuple
    history: list

    def arrays(self) -> dict:
        """The array part (for :mod:`tuning.checkpoint`)."""
        return {"phase": np.asarray(self.phase, np.int64), "states": tuple(self.states)}


def initial_state(phases: Sequence) -> TuneState:
    """Phase 0 initialised from the thesis' gains, the others their templates."""
    states = [phases[0].init(None)] + [ph.template() for ph in phases[1:]]
    return TuneState(0, tuple(states), [])


def template_state(phases: Sequence) -> TuneState:
    """A zero state of the structure, shapes and dtypes of a run of ``phases``."""
    return TuneState(0, tuple(ph.template() for ph in phases), [])


def run_phases(
    phases: Sequence,
    state: TuneState,
    *,
    deadlines: Sequence | None = None,
    callback: Callable | None = None,
    on_state: Callable | None = None,
    t_call: float | None = None,
    open_ended: Sequence[bool] | None = None,
    ready: Sequence[Callable[[float], bool] | None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> tuple[TuneState, RESULTS]:
    """Run ``phases`` from ``state`` to the end of the last one.

    Args:
        phases: The phases (:mod:`tuning.phases`).
        state: Where to start (:func:`initial_state`, or a resumed state).
        deadlines: Per phase, a ``time.perf_counter()`` value by which its last step should end
            (None: no clock). No step starts that would end after it at the pace of the phase's
            last dispatch (:func:`steps_that_fit`); the next phase then starts from the best
            so far.
        callback: ``callback(record)`` after every step (progress; a dispatch's records come
            together after it).
        on_state: ``on_state(state)`` after every dispatch and once at the end (checkpoints).
        t_call: Time origin of the records' ``seconds``.
        open_ended: Per phase, True: its ``count`` is no limit when it has a deadline; it steps
            until the deadline stops it, or at its ``capacity`` where it has one (its records'
            ``phase_steps`` is then None; the run says ``time_budget``). A phase without a
            deadline always stops at its count.
        ready: Per phase, None or ``ready(end) -> bool``, called once before the phase's first
            dispatch where it has a deadline ``end``: whether its programs are built by then
            (:func:`tuning.autotune._warm_up`; it may wait until ``end``). False: the phase
            takes no step (the run says ``time_budget``) and the next starts from its start.
        clock: The time source of the deadlines and records (``time.perf_counter``; tests
            inject a fake one).

    Returns:
        ``(state, status)``: ``successful``, ``time_budget`` (a deadline cut a phase short) or
        ``interrupted`` (``KeyboardInterrupt``; the state is the last complete dispatch's).
    """
    t_call = clock() if t_call is None else t_call
    deadlines = list(deadlines or [None] * len(phases))
    open_ended = list(open_ended or [False] * len(phases))
    status = RESULTS.successful
    try:
        while state.phase < len(phases):
            i = state.phase
            ph, s = phases[i], state.states[i]
            pace = 0.0  # seconds per step of the last dispatch (the first may compile)
            end = deadlines[i]
            unbounded = end is not None and open_ended[i]
            cap = getattr(ph, "capacity", None) if unbounded else ph.count
            wait = None if ready is None or end is None else ready[i]
            if wait is not None and (cap is None or ph.done(s) < cap) and not wait(end):
                status, cap = RESULTS.time_budget, 0  # not built by its deadline: no step
            while cap is None or ph.done(s) < cap:
                limit = None if cap is None else cap - ph.done(s)
                if end is not None:
                    fit = agree(steps_that_fit(end - clock(), pace))
                    if fit < 1:
                        status = RESULTS.time_budget
                        break
                    limit = fit if limit is None else min(limit, fit)
                t0 = clock()
                s, recs = _dispatch(ph, s, limit)
                now = clock()
                recs = [
                    {
                        "step": len(state.history) + j + 1,
                        **rec,
                        "phase": ph.name,
                        "phase_step": ph.done(s) - len(recs) + j + 1,
                        "phase_steps": None if unbounded else ph.count,
                        "seconds": now - t_call,
                    }
                    for j, rec in enumerate(recs)
                ]
                state = _with(state, i, s, state.history + recs)
                if callback is not None:
                    for rec in recs:
                        callback(rec)
                if on_state is not None:
                    on_state(state)
                pace = (clock() - t0) / max(len(recs), 1)
            s = ph.finish(s)
            nxt = list(state.states)
            nxt[i] = s
            if i + 1 < len(phases):
                nxt[i + 1] = phases[i + 1].init(ph.best(s))
            state = TuneState(i + 1, tuple(nxt), state.history)
    except KeyboardInterrupt:
        status = RESULTS.interrupted
    if on_state is not None:
        on_state(state)
    return state, status


def steps_that_fit(left: float, pace: float) -> int:
    """How many steps at ``pace`` seconds each end strictly before ``left`` seconds from now
    (``pace`` 0, unknown: one step if any time is left). No step starts that would end at or
    after the deadline at the pace of the last dispatch."""
    if left <= 0:
        return 0
    if pace <= 0:
        return 1
    return max(0, math.ceil(left / pace) - 1)


def _dispatch(ph, s, limit):
    """One call of phase ``ph``: ``(state, records)``."""
    if hasattr(ph, "advance"):
        return ph.advance(s, limit)
    s, rec = ph.step(s)
    return s, [rec]


def _with(state: TuneState, i: int, s, history: list) -> TuneState:
    states = list(state.states)
    states[i] = s
    return TuneState(state.phase, tuple(states), history)
