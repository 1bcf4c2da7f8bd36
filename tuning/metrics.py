"""Tracking RMSE and command chatter of one closed-loop run, for the tuning objective.

Chatter is the RMS of the per-sample change of the command,
``Δu_RMS = sqrt(mean_{k≥1} (u_k − u_{k−1})²)`` in V: it stands for valve wear and for the
high-frequency switching that a sliding-mode law or a high-gain cascade produces. Both come from
one scan, :func:`pneujax.tracking_metrics` (no traces stored); :func:`loss_terms` returns the two
numbers the loss is made of as a plain pair.
"""

from __future__ import annotations

import pneujax
from pneujax import TS


def loss_terms(
    controller,
    gains,
    ref_samples,
    y0,
    params,
    dt=TS,
    substeps: int = 2,
    smoothing=0.0,
    grad_guard: str = "reverse",
    n_valid=None,
):
    """``(RMSE m, Δu_RMS V)`` of one closed-loop run (arguments as
    :func:`pneujax.tracking_rmse`), both NaN if the run became non-finite.

    The two terms of a member's loss; :func:`pneujax.tracking_metrics` (which this calls) returns
    them with the run's status in a result object. ``n_valid``: the first samples only
    (:func:`pneujax.tracking_rmse`).
    """
    m = pneujax.tracking_metrics(
        controller,
        gains,
        ref_samples,
        y0,
        params,
        dt,
        substeps,
        smoothing,
        grad_guard=grad_guard,
        n_valid=n_valid,
    )
    return m.rmse, m.du_rms
