"""Tracking RMSE and command chatter of one closed-loop run, for the tuning objective.

Chatter is the RMS of the per-sample change of the command,
``Δu_RMS = sqrt(mean_{k≥1} (u_k − u_{k−1})²)`` in V: it stands for valve wear and for the
high-frequency switching that a sliding-mode law or a high-gain cascade produces. Both come from
one scan, :func:`pneujax.tracking_metrics` (no traces stored).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

import pneujax
from pneujax import TS


def chatter_rms(u):
    """RMS of the per-sample change of the command ``u`` (V, shape ``(..., n)``), V."""
    du = jnp.diff(u, axis=-1)
    return jnp.sqrt(jnp.mean(du * du, axis=-1))


def tracking_metrics(
    controller,
    gains,
    ref_samples,
    y0,
    params,
    dt=TS,
    substeps: int = 2,
    smoothing=0.0,
    grad_guard: str = "reverse",
):
    """``(RMSE m, Δu_RMS V)`` of one closed-loop run (arguments as
    :func:`pneujax.tracking_rmse`), both NaN if the run became non-finite."""
    m = pneujax.tracking_metrics(
        controller, gains, ref_samples, y0, params, dt, substeps, smoothing, grad_guard=grad_guard
    )
    return m.rmse, m.du_rms


def metrics_batch(controller, gains, refs, y0, params, dt=TS, substeps: int = 2):
    """Exact ``(RMSE (B,), Δu_RMS (B,))`` of a batch of gains on a batch of references (vmapped,
    jitted per call; for reports)."""
    f = jax.vmap(lambda g, r, y: tracking_metrics(controller, g, r, y, params, dt, substeps))
    return jax.jit(f)(gains, refs, y0)
