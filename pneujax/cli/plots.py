"""PNG figures written by the commands (matplotlib, Agg backend)."""

from __future__ import annotations

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def loss_curves(results: dict, path, plant: str = "") -> None:
    """Loss (RMSE / RMSE with the thesis' gains) per step: every member in grey, and the best
    exact values so far: mean over trajectories of the best per-trajectory member, best shared.
    ``plant`` (the tuning's nominal plant, as the user named it) goes into the title."""
    from tuning.autotune import best_summary

    plt = _plt()
    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.6), squeeze=False)
    for ax, (c, r) in zip(axes[0], results.items(), strict=True):
        if not r.history:
            continue
        steps = [h["step"] for h in r.history]
        loss = np.array([h["loss"] for h in r.history], dtype=float)
        summ = np.array(
            [best_summary(h["best"], len(r.trajectories), r.n_per, r.n_shared) for h in r.history]
        )
        ax.semilogy(steps, loss, color="0.8", lw=0.6)
        if r.n_per:
            ax.semilogy(steps, summ[:, 0], "C0", label="per trajectory: mean of best, exact")
        if r.n_shared:
            ax.semilogy(steps, summ[:, 1], "C1", label="shared: best, exact")
        ax.set_title(f"{c}: loss = RMSE / RMSE(thesis gains)")
        ax.set_xlabel("step")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    if plant:
        fig.suptitle(f"tuned on {plant}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ensemble_axes(ensemble):
    """``(batched PlantParams, vmap in_axes)`` of a :class:`tuning.robust.Ensemble` or of a
    batched :class:`~pneujax.PlantParams` (fields with a leading axis are mapped)."""
    from .._pytree import fields_of
    from ..params import PlantParams

    if not isinstance(ensemble, PlantParams):  # a tuning.robust.Ensemble
        return ensemble.params, ensemble.axes
    mapped = {f: 0 for f, v in fields_of(ensemble) if np.ndim(v) > 0}
    if not mapped:
        raise ValueError("ensemble: no PlantParams field has a leading (plants) axis")
    return ensemble, PlantParams.axes(None, **mapped)


def tuning_ensemble(config, params):
    """The tuning ensemble of a :class:`tuning.TuneConfig` around ``params`` (the same draws
    the tuner used: :func:`tuning.robust.draw_ensemble` with its size, seed and ranges), or
    None for a nominal run."""
    if not config.ensemble:
        return None
    from tuning.robust import draw_ensemble

    return draw_ensemble(config.ensemble, config.ensemble_seed, config.uncertainty, params)


def _plant_table(nominal, ensemble):
    """``(plants, in_axes)``: the nominal plant first, then every plant of ``ensemble`` (a
    :class:`tuning.robust.Ensemble` or a batched :class:`~pneujax.PlantParams`), as one batched
    :class:`~pneujax.PlantParams` of numpy fields (a field is batched where the ensemble's is,
    or where its value differs from the nominal's)."""
    from .._pytree import fields_of
    from ..params import PlantParams

    plants, axes = _ensemble_axes(ensemble)
    n = next(np.shape(getattr(plants, f))[0] for f, ax in fields_of(axes) if ax is not None)
    values, mapped = {}, {}
    for f, ax in fields_of(axes):
        nom, ens = np.asarray(getattr(nominal, f)), np.asarray(getattr(plants, f))
        if ax is None and np.array_equal(nom, ens):
            values[f] = nom
            continue
        ens = ens if ax is not None else np.broadcast_to(ens, (n,) + ens.shape)
        values[f] = np.concatenate([nom[None].astype(ens.dtype), ens])
        mapped[f] = 0
    table = object.__new__(PlantParams)  # the table's values are the plants' own: checked
    for f, v in values.items():
        object.__setattr__(table, f, v)
    return table, PlantParams.axes(None, **mapped)


def _runs(controller, gains, ref, y0, plants, axes):
    """The figures' runs of one gain set on one trajectory: :func:`pneujax.rollout` on every
    plant of the table ``plants`` (vmap ``axes``), traces ``(1 + n, samples)``."""
    import jax

    from .._simulate import rollout

    return jax.vmap(lambda prm: rollout(controller, gains, ref, y0, prm), in_axes=(axes,))(plants)


_FIGURE_RUNS = None


def _figure_runs():
    """The recorded program ``plots.rollout`` (:func:`pneujax.programs.jit`) of :func:`_runs`:
    one per controller and plant table, keyed like any program (the table's shapes), so a
    robust run's figures build one program per controller and the record sees it."""
    global _FIGURE_RUNS
    if _FIGURE_RUNS is None:
        from .. import programs

        _FIGURE_RUNS = programs.jit(
            _runs, name="plots.rollout", static_argnames=("controller", "axes")
        )
    return _FIGURE_RUNS


def _as_arrays(gains):
    """``gains`` with every leaf a numpy array of its own dtype (Python floats become float64,
    not weakly typed), so that every gain set of a controller keys the same program."""
    import jax

    return jax.tree_util.tree_map(np.asarray, gains)


def tracking_runs(controller, gains, trajectory, params, ensemble=None, duration=None):
    """One gain set on one trajectory: ``(nominal SimResult, errors (n_plants, n) m or None)``,
    the second the tracking error on every plant of ``ensemble``.

    With an ensemble, the nominal plant and the ensemble's run in one recorded program
    (``plots.rollout``: the nominal plant first in one plant table), whose nominal row is the
    nominal run (numpy fields); without one, the recorded :func:`pneujax.rollout`."""
    from .._simulate import reference_arrays, rollout

    ref, y0 = reference_arrays(trajectory, duration=duration)
    ref, y0, gains = np.asarray(ref), np.asarray(y0), _as_arrays(gains)
    if ensemble is None:
        return rollout(controller, gains, ref, y0, params), None
    plants, axes = _plant_table(params, ensemble)
    out = _figure_runs()(controller, gains, ref, y0, plants, axes=axes)
    out = type(out)(*(np.asarray(x) for x in out))
    nominal = type(out)(*(x[0] for x in out))
    return nominal, out.error[1:]


def tracking_before_after(
    result, path, params, ensemble=None, plant: str = "", duration=None
) -> None:
    """Tracking with the start gains and the tuned gains, on the tuning's nominal plant, for
    every trajectory of ``result`` (a :class:`tuning.TuneResult`).

    Left: position; right: tracking error ``y − y_d``. With an ``ensemble`` (a robust run), the
    right panel shades the p10–p90 band of the error over its plants for both gain sets, and
    the legend gives each set's p90 RMSE over them. The start gains are the thesis' gains of
    the trajectory, or yd1's for a trajectory read from a file
    (:func:`pneujax.controllers.reference_gains`).

    Args:
        result: The tuning's result.
        path: PNG path.
        params: The tuning's nominal plant.
        ensemble: The tuning ensemble (:class:`tuning.robust.Ensemble` or batched
            :class:`~pneujax.PlantParams`), or None (a nominal run: no band).
        plant: How the nominal plant is named in the title (preset name or file path).
        duration: Run length, s (default: the trajectories').
    """
    from ..controllers import reference_gains
    from ..references import THESIS_TRAJECTORIES

    plt = _plt()
    c, trajs = result.controller, result.trajectories
    fig, axes = plt.subplots(len(trajs), 2, figsize=(13, 2.5 * len(trajs) + 0.6), squeeze=False)
    n_plants = None
    for (ax_y, ax_e), t in zip(axes, trajs, strict=True):
        start = "thesis gains" if t in THESIS_TRAJECTORIES else "start gains (yd1's thesis)"
        sets = [(start, reference_gains(c, t), "C3")]
        if t in result.per_trajectory:
            sets.append(("tuned", result.per_trajectory[t], "C0"))
        if result.shared is not None:
            sets.append(("tuned shared", result.shared, "C2"))
        for i, (name, gains, color) in enumerate(sets):
            # one program per controller: every set runs on the table (the shared set's band
            # is not drawn)
            nom, err = tracking_runs(c, gains, t, params, ensemble, duration)
            err = err if name != "tuned shared" else None
            tt = np.asarray(nom.t)
            if i == 0:
                ax_y.plot(tt, np.asarray(nom.y_d) * 1e3, "k:", lw=1, label="desired")
            label = f"{name}: nominal {float(nom.rmse) * 1e3:.2f} mm"
            if err is not None:
                n_plants = err.shape[0]
                p90 = np.percentile(np.sqrt(np.mean(err**2, axis=1)), 90) * 1e3
                label += f", p90 {p90:.2f} mm"
                lo, hi = np.percentile(err * 1e3, [10, 90], axis=0)
                ax_e.fill_between(tt, lo, hi, color=color, alpha=0.25, lw=0)
            ax_y.plot(tt, np.asarray(nom.y) * 1e3, color=color, lw=0.9, label=label)
            ax_e.plot(tt, np.asarray(nom.error) * 1e3, color=color, lw=0.7)
        ax_y.set_ylabel(f"{t}: y [mm]")
        ax_e.set_ylabel("y − y_d [mm]")
        ax_y.legend(fontsize=6, loc="upper right")
        for ax in (ax_y, ax_e):
            ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    title = f"{c}: tracking before/after tuning, simulated on the tuning's nominal plant"
    title += f" ({plant})" if plant else ""
    if n_plants:
        title += (
            f"\nshaded: p10–p90 of the error over the {n_plants}-plant tuning ensemble; "
            "p90: of the RMSE over those plants"
        )
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_traces(r, traj: str, title: str, out) -> None:
    """Tracking, error, command and pressures of one run (``SimResult``), one PNG each, into
    ``out`` (an :class:`~pneujax.cli.common.OutputDir`)."""
    plt = _plt()
    t = np.asarray(r.t)
    sub = f"{traj} (reconstructed): {title}, RMSE {float(r.rmse) * 1e3:.3f} mm"

    def fig(name, ylabel, curves):
        f, ax = plt.subplots(figsize=(8, 3.2))
        for y, kw in curves:
            ax.plot(t, np.asarray(y), lw=0.9, **kw)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(sub, fontsize=9)
        ax.grid(True, alpha=0.3)
        if any("label" in kw for _, kw in curves):
            ax.legend(fontsize=7, loc="upper right")
        f.tight_layout()
        f.savefig(out.file(f"{traj}_{name}.png"), dpi=100)
        plt.close(f)

    fig(
        "tracking",
        "y [mm]",
        [
            (r.y_d * 1e3, {"color": "k", "ls": ":", "label": "desired"}),
            (r.y * 1e3, {"color": "C0", "label": "simulated"}),
        ],
    )
    fig("error", "y − y_d [mm]", [(r.error * 1e3, {"color": "C3"})])
    fig("u", "u [V]", [(r.u, {"color": "C2"})])
    fig(
        "pressures",
        "pressure [bar abs.]",
        [
            (r.p1 * 1e-5, {"color": "C0", "label": "p1"}),
            (r.p2 * 1e-5, {"color": "C1", "label": "p2"}),
        ],
    )


def grid_maps(res, specs, heat, base_rmse, label, out) -> None:
    """Heatmaps of a gain grid over the gains ``heat`` (one per trajectory and of the mean
    normalised RMSE; with one grid gain, RMSE curves instead), into ``out``."""
    from matplotlib.colors import LogNorm

    from ..controllers import get_controller
    from ..report import cell_edges, heatmap_values, mean_normalised

    plt = _plt()

    by = {s.name: s for s in specs}
    maps = [(t, res.rmse[:, j] * 1e3, "RMSE [mm]") for j, t in enumerate(res.trajectories)]
    maps.append(("mean_normalised", mean_normalised(res, base_rmse), "mean RMSE / RMSE(--gains)"))
    if len(specs) == 1:
        s = specs[0]
        f, ax = plt.subplots(figsize=(7, 4))
        v = s.values()
        for j, t in enumerate(res.trajectories):
            ax.plot(v, res.rmse[:, j] / base_rmse[j], lw=1, label=f"{t}")
        ax.plot(v, maps[-1][1], "k", lw=2, label="mean")
        ax.set_xscale("log" if s.scale == "log" else "linear")
        ax.set_yscale("log")
        ax.set_xlabel(s.name)
        ax.set_ylabel("RMSE / RMSE(--gains)")
        ax.set_title(f"{res.controller}: RMSE over {s.name}, other gains {label}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        f.tight_layout()
        f.savefig(out.file(f"rmse_vs_{s.name}.png"), dpi=100)
        plt.close(f)
        return
    sx, sy = by[heat[0]], by[heat[1]]
    others = [s.name for s in specs if s.name not in heat]
    ex, ey = cell_edges(sx.values(), sx.scale), cell_edges(sy.values(), sy.scale)
    for name, values, unit in maps:
        z = heatmap_values(values, specs, heat)
        finite = np.isfinite(z)
        if not finite.any():
            continue
        f, ax = plt.subplots(figsize=(6.4, 5))
        lo, hi = np.nanmin(z), np.nanmax(z)
        norm = LogNorm(lo, hi) if lo > 0 and hi / lo > 20 else None
        m = ax.pcolormesh(ex, ey, np.ma.masked_invalid(z), norm=norm, cmap="viridis_r")
        f.colorbar(m, ax=ax, label=unit)
        iy, ix = np.unravel_index(int(np.nanargmin(z)), z.shape)
        bx, by_ = sx.values()[ix], sy.values()[iy]
        ax.plot(bx, by_, marker="*", color="red", ms=14, mec="white")
        ax.set_xscale("log" if sx.scale == "log" else "linear")
        ax.set_yscale("log" if sy.scale == "log" else "linear")
        ax.set_xlabel(f"{sx.name} [{get_controller(res.controller).units(sx.name)}]")
        ax.set_ylabel(f"{sy.name} [{get_controller(res.controller).units(sy.name)}]")
        what = "mean normalised RMSE" if name == "mean_normalised" else f"{name}: RMSE"
        title = (
            f"{res.controller}, {what}; best {z[iy, ix]:.4g} at {sx.name}={bx:.4g}, "
            f"{sy.name}={by_:.4g}"
        )
        if others:
            title += f"\nmin over {', '.join(others)}"
        if not res.done.all():
            title += f"\npartial: {int(res.done.sum())}/{res.n_points} points done"
        ax.set_title(title, fontsize=8)
        f.tight_layout()
        f.savefig(out.file(f"heatmap_{name}.png"), dpi=100)
        plt.close(f)
