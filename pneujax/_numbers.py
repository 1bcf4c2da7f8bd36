"""Parsing of numbers written by a user (command-line options, grid specs, ``NAME=VALUE``
lists): one place, one wording of the error."""

from __future__ import annotations

import math


def parse_float(text, what: str, *, minimum: float | None = None, strict: bool = False) -> float:
    """``float(text)``, finite, and ``>= minimum`` (``> minimum`` when ``strict``).

    Args:
        text: The user's text (or a number).
        what: How the message names the value, e.g. ``"--noise: y"`` or ``"lo in grid spec
            'kp=1:2:3'"``.
        minimum: Lower bound, or None for none.
        strict: Whether the bound itself is excluded.

    Raises:
        ValueError: one line naming ``what`` and the bad text: not a number, not finite, or
            below the bound.
    """
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"{what}: {text!r} is not finite")
    if minimum is not None and (v <= minimum if strict else v < minimum):
        raise ValueError(f"{what}: must be {'>' if strict else '>='} {minimum:g}, got {text}")
    return v
