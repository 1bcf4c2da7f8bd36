"""``pareto.png``: the robust trade of every (controller, trajectory), with the pick marked."""

from __future__ import annotations

from pathlib import Path


def pareto_plot(rows: list[dict], path: str | Path, plant_label: str, n_validation: int) -> None:
    """One panel per (controller, trajectory): nominal RMSE (mm, x) against validation p90 RMSE
    (mm, y) of every front point and of the thesis' gains. The region where a point does no harm
    (nominal and p90 at most the thesis') is shaded; the pick is ringed.

    ``rows``: as for :func:`tuning.front.front_tables`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from tuning.candidates import CONSTRAINED_LABEL

    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    trajs = list(dict.fromkeys(r["trajectory"] for r in rows))
    from matplotlib.ticker import LogLocator, NullFormatter

    fig, axes = plt.subplots(
        len(controllers),
        len(trajs),
        figsize=(2.9 * len(trajs), 2.7 * len(controllers)),
        squeeze=False,
        constrained_layout=True,
    )
    for ax in axes.flat:
        ax.set_visible(False)
    for row in rows:
        ax = axes[controllers.index(row["controller"]), trajs.index(row["trajectory"])]
        ax.set_visible(True)
        cands, p = row["candidates"], row["pick"]
        th = cands[0]
        x = np.array([c.nominal for c in cands]) * 1e3
        y = np.array([c.val_p90 for c in cands]) * 1e3
        good = np.isfinite(x) & np.isfinite(y)
        ax.axvspan(0, th.nominal * 1e3, ymin=0, ymax=1, color="0.93", zorder=0)
        ax.axvline(th.nominal * 1e3, color="0.6", lw=0.8, ls="--")
        ax.axhline(th.val_p90 * 1e3, color="0.6", lw=0.8, ls="--")
        tuned = [i for i in range(1, len(cands)) if good[i] and cands[i].weight is not None]
        held = [i for i in range(1, len(cands)) if good[i] and cands[i].label == CONSTRAINED_LABEL]
        between = [i for i in range(1, len(cands))
                   if good[i] and cands[i].weight is None and i not in held]  # fmt: skip
        ax.plot(x[between], y[between], "D", color="0.55", ms=4, zorder=2,
                label="thesis→w=1 segment")  # fmt: skip
        ax.plot(x[held], y[held], "s", color="tab:orange", ms=6, zorder=3,
                label="constrained")  # fmt: skip
        sc = ax.scatter(
            x[tuned],
            y[tuned],
            c=[cands[i].weight for i in tuned],
            cmap="viridis",
            vmin=0,
            vmax=1,
            s=22,
            zorder=3,
        )
        ax.plot(x[0], y[0], "k*", ms=10, zorder=4, label="thesis")
        if good[p.index]:
            ax.plot(x[p.index], y[p.index], "o", mfc="none", mec="r", ms=13, mew=1.6, zorder=5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):  # decade ticks only: minor labels overlap
            axis.set_major_locator(LogLocator(numticks=4))
            axis.set_minor_formatter(NullFormatter())
        ax.set_title(f"{row['controller']} {row['trajectory']}" + (" (flag)" if p.flagged else ""),
                     fontsize=9)  # fmt: skip
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("nominal RMSE, mm", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel(f"p90 over {n_validation}\nvalidation plants, mm", fontsize=8)
    fig.colorbar(sc, ax=axes, shrink=0.6, label="front weight w (0: nominal, 1: risk)")
    fig.suptitle(
        f"Robust trade on {plant_label}: ★ thesis' gains, ○ the pick, ◆ points between the "
        "thesis' and the w = 1 gains, ■ the constrained search (risk with the nominal RMSE "
        "and chatter held); shaded: no worse nominally",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
