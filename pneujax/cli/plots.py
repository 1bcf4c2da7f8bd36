"""PNG figures written by the commands (matplotlib, Agg backend)."""

from __future__ import annotations

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def loss_curves(results: dict, path) -> None:
    """Mean normalised loss of each controller's per-trajectory and shared members per step."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.6), squeeze=False)
    for ax, (c, r) in zip(axes[0], results.items(), strict=True):
        if not r.history:
            continue
        steps = [h["step"] for h in r.history]
        loss = np.array([h["loss"] for h in r.history], dtype=float)
        best = np.array([h["best"] for h in r.history], dtype=float)
        n_traj = len(r.trajectories)
        n_per = len(r.per_trajectory) and (loss.shape[1] - (1 if r.shared is not None else 0))
        ax.semilogy(steps, loss, color="0.8", lw=0.6)
        if n_per:
            ax.semilogy(
                steps,
                np.nanmin(best[:, :n_traj], axis=1),
                "C0",
                label="best per-trajectory (start 0), exact",
            )
        if r.shared is not None:
            ax.semilogy(steps, np.nanmin(best[:, -1:], axis=1), "C1", label="best shared, exact")
        ax.set_title(f"{c}: loss = RMSE / RMSE(thesis gains)")
        ax.set_xlabel("step")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def tracking_before_after(result, path) -> None:
    """Tracking with the thesis' gains and the tuned gains on every trajectory of ``result``."""
    from ..controllers import thesis_gains
    from ..simulate import simulate

    plt = _plt()
    trajs = result.trajectories
    fig, axes = plt.subplots(len(trajs), 1, figsize=(9, 2.2 * len(trajs)), squeeze=False)
    for ax, t in zip(axes[:, 0], trajs, strict=True):
        before = simulate(result.controller, thesis_gains(result.controller, t), t)
        ax.plot(before.t, before.y_d * 1e3, "k:", lw=1, label="desired (reconstructed)")
        ax.plot(
            before.t,
            before.y * 1e3,
            "C3",
            lw=0.9,
            label=f"thesis gains, RMSE {float(before.rmse) * 1e3:.2f} mm",
        )
        if t in result.per_trajectory:
            after = simulate(result.controller, result.per_trajectory[t], t)
            ax.plot(
                after.t,
                after.y * 1e3,
                "C0",
                lw=0.9,
                label=f"tuned, RMSE {float(after.rmse) * 1e3:.2f} mm",
            )
        if result.shared is not None:
            sh = simulate(result.controller, result.shared, t)
            ax.plot(
                sh.t,
                sh.y * 1e3,
                "C2",
                lw=0.7,
                alpha=0.8,
                label=f"tuned shared, RMSE {float(sh.rmse) * 1e3:.2f} mm",
            )
        ax.set_ylabel(f"{t}: y [mm]")
        ax.legend(fontsize=6, loc="upper right")
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{result.controller}: tracking before/after tuning (simulation)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
