"""Default tuning settings per controller (what ``pneujax autotune`` runs without options)."""

from __future__ import annotations

import dataclasses

from .autotune import TuneConfig

_PRESETS = {
    "pid": TuneConfig(steps=40, learning_rate=0.15, n_starts=2),
    "smc": TuneConfig(steps=40, learning_rate=0.15, n_starts=2),
    "npid": TuneConfig(steps=40, learning_rate=0.15, n_starts=2),
}


def preset(controller: str) -> TuneConfig:
    """A copy of the default :class:`TuneConfig` of ``controller``."""
    if controller not in _PRESETS:
        raise ValueError(f"no tuning preset for {controller!r}; valid: {list(_PRESETS)}")
    return dataclasses.replace(_PRESETS[controller])
