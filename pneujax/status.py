"""How a computation ended: one enumeration for every result object, like diffrax's ``RESULTS``.

Every result object of the library (:class:`pneujax.SimResult`, :class:`pneujax.grid.GridResult`,
:class:`pneujax.fit.FitResult`, :class:`tuning.TuneResult`) carries a ``status`` field with
values of :class:`RESULTS`, and one timing field, ``wall_s`` (wall seconds of the whole call,
compilation included). The CLI maps a status to a message (:func:`message`) and an exit code
(:func:`exit_code`); nobody infers how a run ended from a step count.

The first three codes are those of a single simulation and may sit in a JAX array (an
``int32`` per run: a batch never fails for one member); the others describe a host-side loop.
"""

from __future__ import annotations

import enum


class RESULTS(enum.IntEnum):
    """Named status codes (``int`` values, usable inside ``jnp.where``)."""

    successful = 0
    """Finished as asked: every count done, every value finite."""
    nonfinite = 1
    """A simulation's state or command became NaN/inf (its RMSE is NaN)."""
    bounded = 2
    """Finite, but a controller state reached the bound that keeps it finite
    (:data:`pneujax.controllers.STATE_BOUNDS`)."""
    interrupted = 3
    """Stopped by the user (Ctrl-C): the result holds what was done (best so far)."""
    time_budget = 4
    """Stopped by the wall-clock limit the user asked for (``time_budget``)."""
    max_steps = 5
    """An iterative solver used all its steps without meeting its tolerance."""


_MESSAGES = {
    RESULTS.successful: "finished",
    RESULTS.nonfinite: "a simulation became non-finite",
    RESULTS.bounded: "a controller state reached its bound",
    RESULTS.interrupted: "interrupted by the user; the best result so far was kept",
    RESULTS.time_budget: "stopped by the time budget; the best result so far was kept",
    RESULTS.max_steps: "the solver used all its steps without converging",
}


def message(status) -> str:
    """A short human-readable sentence for ``status`` (a :class:`RESULTS` or its int)."""
    try:
        return _MESSAGES[RESULTS(int(status))]
    except ValueError:
        raise ValueError(f"unknown status {status!r}; valid: {[int(s) for s in RESULTS]}") from None


def exit_code(status) -> int:
    """The CLI's exit code for a run that ended with ``status``: 130 after Ctrl-C (the shell's
    convention for SIGINT), else 0 (a budget that ran out, or a fit that did not converge, is
    a result the user asked for or can judge, and is reported in the output)."""
    return 130 if RESULTS(int(status)) == RESULTS.interrupted else 0
