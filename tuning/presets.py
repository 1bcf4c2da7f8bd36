"""Default tuning settings per controller (what ``pneujax autotune`` runs without options)."""

from __future__ import annotations

import dataclasses

from .autotune import TuneConfig
from .robust import DEFAULT_ENSEMBLE

# Chosen so that `pneujax autotune` tunes all three controllers on the six 20 s trajectories in
# both modes in about three minutes on a 2-core CPU (benchmarks/autotune_time.py measures it):
# 2 starts, 40 Adam steps of 0.2 in log-gain, 1 integrator substep while tuning (2 for every
# reported number), a box of 100x around the thesis' gains (the box of the NOTES.md probe; with
# 30x the PID's kd sat at the box edge and y_d2 stopped at 0.52x the thesis RMSE, with 100x it
# reaches 0.18x; kd still ends at the edge: the ideal plant rewards near bang-bang control).
#
# Chatter penalty (TuneConfig.chatter_weight), chosen by benchmarks/chatter_weight.py (4 s runs,
# 20 steps, per-trajectory, six trajectories; max over trajectories of tuned/thesis RMS of Δu):
#   SMC:  w=0: 8.0   w=0.1: 0.72  w=0.3: 0.72  w=1: 0.80
#   NPID: w=0: 14.5  w=0.1: 2.43  w=0.3: 1.27  w=1: 0.65
# The default is the smallest measured weight at which no tuned set chatters more than the
# thesis' gains: 0.1 for the SMC, 1 for the NPID (its tuned RMSE is then 0.68-0.97x the
# thesis', against 0.19-0.90x unpenalised). The PID does not chatter: no penalty, and the
# cheaper RMSE-only scan.
_COMMON = dict(
    learning_rate=0.2,
    n_starts=2,
    band=100.0,
    substeps=1,
    method="hybrid",
    cma_generations=10,
    steps=15,
    ensemble=DEFAULT_ENSEMBLE,
    tune_duration=10.0,
)
_PRESETS = {
    "pid": TuneConfig(**_COMMON),
    "smc": TuneConfig(**_COMMON, chatter_weight=0.1),
    "npid": TuneConfig(**_COMMON, chatter_weight=1.0, hybrid_fraction=0.75),
}


def preset(controller: str, robust: bool = True) -> TuneConfig:
    """A copy of the default :class:`TuneConfig` of ``controller``: robust (an ensemble of
    :data:`tuning.robust.DEFAULT_ENSEMBLE` plants around ``PlantParams.test_bed()``), or on the
    nominal plant alone with ``robust=False`` (``ensemble = 0``, the rest unchanged)."""
    if controller not in _PRESETS:
        raise ValueError(f"no tuning preset for {controller!r}; valid: {list(_PRESETS)}")
    return dataclasses.replace(
        _PRESETS[controller], ensemble=_PRESETS[controller].ensemble * robust
    )
