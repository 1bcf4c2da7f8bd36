"""tuning: gradient-based auto-tuning of pneujax controllers through the RMSE (5.7).

``tuning.autotune(controller, trajectories, mode="both", ...)`` returns a
:class:`~tuning.autotune.TuneResult` with the best per-trajectory and shared gains (measured on
the exact controllers), the history and the per-trajectory RMSE.
"""

from .autotune import MODES, TuneConfig, TuneResult, TuneState, autotune
from .presets import preset
from .space import GainSpace, make_space

__all__ = [
    "GainSpace",
    "MODES",
    "TuneConfig",
    "TuneResult",
    "TuneState",
    "autotune",
    "make_space",
    "preset",
]
