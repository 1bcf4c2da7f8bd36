"""tuning: auto-tuning of pneujax controllers through the RMSE (5.7).

``tuning.autotune(controller, trajectories)`` runs the controller's preset (``tuning.preset``,
what ``pneujax autotune`` runs) and returns a :class:`~tuning.autotune.TuneResult` with the best
per-trajectory and shared gains (measured on the exact controllers), the history, the
per-trajectory RMSE and chatter, ``status`` and ``wall_s``. The search is phases over one state
(:mod:`tuning.phases`: random exploration, CMA-ES, gradient descent through the simulation) run
by one driver (:mod:`tuning.driver`); ``ensemble=N`` tunes over N plants drawn around the nominal
one (:mod:`tuning.robust`); ``chatter_weight`` penalises the per-sample change of u
(:mod:`tuning.metrics`).

``tuning.tune_robust(controllers, trajectories)`` runs what ``pneujax autotune`` runs
(:mod:`tuning.product`): the jobs of every controller (:mod:`tuning.jobs`: the risk-only search,
the front weights, the constrained search, each an ``autotune``), the front's candidates and
the pick on validation plants (:mod:`tuning.candidates`, :mod:`tuning.front`), and the held-out
report, in one :class:`~tuning.product.RobustResult` with a ``status``; ``effort`` scales the
presets' counts (:func:`tuning.presets.scale_counts`).
"""

from .autotune import METHODS, MODES, TuneConfig, TuneResult, autotune
from .driver import TuneState
from .phases import TuneCarry
from .presets import preset, scale_counts
from .product import RobustPlan, RobustResult, plan_robust, run_plan, tune_robust
from .robust import RISKS, draw_ensemble, fit_ranges, heldout_table, risk
from .space import GainSpace, make_space

__all__ = [
    "GainSpace",
    "METHODS",
    "MODES",
    "RISKS",
    "RobustPlan",
    "RobustResult",
    "TuneCarry",
    "TuneConfig",
    "TuneResult",
    "TuneState",
    "autotune",
    "draw_ensemble",
    "fit_ranges",
    "heldout_table",
    "make_space",
    "plan_robust",
    "preset",
    "risk",
    "run_plan",
    "scale_counts",
    "tune_robust",
]
