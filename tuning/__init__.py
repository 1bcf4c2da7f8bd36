"""tuning: auto-tuning of pneujax controllers through the RMSE (5.7).

``tuning.autotune(controller, trajectories)`` runs the controller's preset (``tuning.preset``,
what ``pneujax autotune`` runs) and returns a :class:`~tuning.autotune.TuneResult` with the best
per-trajectory and shared gains (measured on the exact controllers), the history, the
per-trajectory RMSE and chatter, ``status`` and ``wall_s``. The search is phases over one state
(:mod:`tuning.phases`: random exploration, CMA-ES, gradient descent through the simulation) run
by one driver (:mod:`tuning.driver`); ``ensemble=N`` tunes over N plants drawn around the nominal
one (:mod:`tuning.robust`); ``chatter_weight`` penalises the per-sample change of u
(:mod:`tuning.metrics`).
"""

from .autotune import METHODS, MODES, TuneConfig, TuneResult, autotune
from .driver import TuneState
from .phases import TuneCarry
from .presets import preset
from .robust import RISKS, draw_ensemble, heldout_table, risk
from .space import GainSpace, make_space

__all__ = [
    "GainSpace",
    "METHODS",
    "MODES",
    "RISKS",
    "TuneCarry",
    "TuneConfig",
    "TuneResult",
    "TuneState",
    "autotune",
    "draw_ensemble",
    "heldout_table",
    "make_space",
    "preset",
    "risk",
]
