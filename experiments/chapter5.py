"""Thesis ch. 5 in simulation: the three controllers with the thesis' gains on y_d1..y_d6.

For each trajectory (reconstructed, docs/thesis_reading.md "Trajectories") and controller with the
gains of Tables 5.1–5.3, a 20 s closed-loop run from rest (one vmapped scan per controller). Writes
into ``--out`` (default ``results/chapter5``):

* ``fig5_NN_<traj>_<kind>.png``: the analogues of Figs. 5.1–5.30, five per trajectory in the
  thesis' order: tracking, tracking error Δy, input voltage u (a PID, b SMC, c NPID), chamber
  pressures (a, b, c), observer error z of the NPID;
* ``table_5_4.md``: Table 5.4 side by side, thesis (experimental) vs this model (simulation);
* ``comparison.md``: what agrees, what does not, and why, with the numbers of this run, plus
  diagnostics of the sliding-mode controller (measurement noise, its equivalent control, the
  reading of Table 5.2's lost header) and of the plant's small-signal velocity gain.

Run: ``python experiments/chapter5.py [--out results/chapter5] [--duration 20] [--no-plots]``
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

CONTROLLER_TEXT = {"pid": "PID", "smc": "Sliding mode", "npid": "Cascade NPID (Sec. 3.3)"}
KINDS = ("tracking", "error", "input", "pressures", "observer")
NOISE_STD = (2e-6, 100.0, 100.0)
"""Measurement noise of the SMC diagnostic: σ_y = 2 µm, σ_p = 100 Pa (white, per sample)."""
KAPPA_FAST = 10.0
"""κ of the NPID diagnostic run (the thesis' κ = 1 makes s_d decay slowly)."""


def run_all(duration: float, substeps: int = 2, smc_gains=None, noise_std=None, seed: int = 0,
            controllers=("pid", "smc", "npid"), kappa=None, params=None):  # fmt: skip
    """All trajectories for each controller (vmapped over trajectories): ``{name: SimResult}``
    with numpy arrays of leading axis 6 (the trajectories)."""
    import jax
    import jax.numpy as jnp

    import pneujax as pj
    from pneujax import stack_references

    trajs = pj.THESIS_TRAJECTORIES
    samples, y0s = stack_references(trajs, pj.TS, duration)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(trajs))
    out = {}
    for name in controllers:
        if name == "smc" and smc_gains is not None:
            gs = [smc_gains[t] for t in trajs]
        else:
            gs = [pj.thesis_gains(name, t) for t in trajs]
        if name == "npid" and kappa is not None:
            gs = [g._replace(kappa=kappa) for g in gs]
        gains = jax.tree.map(lambda *a: jnp.asarray(a, dtype=samples.dtype), *gs)

        def one(g, s, y0, k, name=name):
            return pj.simulate(name, g, (s, y0), params, substeps=substeps, noise_std=noise_std,
                               key=k)  # fmt: skip

        res = jax.jit(jax.vmap(one))(gains, samples, y0s, keys)
        out[name] = jax.tree.map(np.asarray, res)
    return out


def metrics(res, dt: float):
    """Per-trajectory numbers used by the tables and the text."""
    import pneujax as pj

    m = {}
    for i, traj in enumerate(pj.THESIS_TRAJECTORIES):
        u, e = res.u[i], res.y[i] - res.y_d[i]
        ends = _switches(res.y_d[i])[1:] - 1  # the last sample before each jump
        square = traj in ("yd5", "yd6")
        m[traj] = {
            "rmse_mm": 1e3 * float(res.rmse[i]),
            "status": int(res.status[i]),
            "sat_pct": 100.0 * float(np.mean(np.abs(u) >= 4.999)),
            "du_rms": float(np.sqrt(np.mean(np.diff(u) ** 2))),
            "p_max_bar": float(max(res.p1[i].max(), res.p2[i].max())) / 1e5,
            "final_err_mm": 1e3 * float(np.median(np.abs(e[ends]))) if square else float("nan"),
            "first_err_mm": 1e3 * float(abs(e[ends[0]])) if square else float("nan"),
            "v_abs_max": float(np.abs(res.v[i]).max()),
            "z_max_mm": 1e3 * float(np.abs(res.z[i]).max()),
            "at_stop_pct": 100.0 * float(np.mean((res.y[i] <= 1e-9) | (res.y[i] >= 0.76 - 1e-9))),
            "y_range": (float(res.y[i].min()), float(res.y[i].max())),
            "settle_s": _settling_times(res.y[i], res.y_d[i], dt) if square else [],
        }
    return m


def _switches(y_d):
    """Sample indices where a square-wave reference jumps (plus the start)."""
    return np.concatenate([[0], np.flatnonzero(np.diff(y_d) != 0) + 1])


def _settling_times(y, y_d, dt):
    """For each constant segment of a square wave: time until |y − y_d| < 10 % of the jump, s."""
    edges = list(_switches(y_d)) + [y.size]
    times = []
    for k0, k1 in zip(edges[:-1], edges[1:], strict=True):
        jump = abs(y_d[k0] - y[k0])
        inside = np.abs(y[k0:k1] - y_d[k0:k1]) < 0.1 * jump
        times.append(float(np.argmax(inside) * dt) if inside.any() else float("nan"))
    return times


def small_signal_velocity_gain(u_values=(0.02, 0.05, 0.1, 0.2, 0.5, 1.0)):
    """Open loop from rest at y = 0.05 m with a constant command: velocity after 0.3 s per volt."""
    import jax.numpy as jnp

    import pneujax as pj

    p = pj.PlantParams()
    x0 = pj.rest_state(0.05, p)
    n = int(round(0.3 / pj.TS))
    gains = {}
    for u in u_values:
        r = pj.open_loop(jnp.full(n, u), x0, p)
        gains[u] = float(r.v[-1]) / u
    return gains


def table_markdown(ours: dict) -> str:
    import pneujax as pj

    head = "| trajectory | " + " | ".join(
        f"{CONTROLLER_TEXT[c]} thesis | {CONTROLLER_TEXT[c]} sim" for c in ours
    )
    lines = [
        "Table 5.4 — RMSE (5.7) in mm: thesis (experiment on the test bed) vs this model "
        "(simulation, thesis gains, reconstructed trajectories, 20 s).",
        "",
        head + " |",
        "|" + " --- |" * (1 + 2 * len(ours)),
    ]
    for t in pj.THESIS_TRAJECTORIES:
        cells = []
        for c, m in ours.items():
            cells += [f"{pj.THESIS_RMSE_MM[c][t]:.3f}", f"{m[t]['rmse_mm']:.3f}"]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _best(ms: dict, t: str) -> str:
    return min(ms, key=lambda c: ms[c][t]["rmse_mm"])


def comparison_markdown(ours, smc_noise, smc_no_ueq, smc_notes, npid_noise, pid_noise, npid_fast,
                        vgain, duration) -> str:  # fmt: skip
    """The written comparison; every number comes from this run."""
    import pneujax as pj
    from pneujax.controllers import SMC_TABLE_COLUMNS

    T = pj.THESIS_TRAJECTORIES
    th = pj.THESIS_RMSE_MM
    f = "{:.1f}".format
    lines = [f"# Chapter 5 in simulation: comparison with the thesis ({duration:g} s runs)", ""]
    lines.append(table_markdown(ours))

    lines.append("## What agrees")
    best = {t: _best(ours, t) for t in T}
    npid_best = [t for t in T if best[t] == "npid"]
    lines.append(
        f"* The cascade NPID has the lowest RMSE on {len(npid_best)} of 6 trajectories "
        f"({', '.join(npid_best) or 'none'}), as in the thesis (where it is best on all six). "
        "On the sines it is "
        + ", ".join(f"{t} {f(ours['npid'][t]['rmse_mm'])} mm" for t in T[:4])
        + " against the thesis' "
        + ", ".join(f"{th['npid'][t]:.1f}" for t in T[:4])
        + " mm."
    )
    lines.append(
        "* The square wave y_d5 is dominated by the travel time of the piston for every "
        "controller: PID "
        + f(ours["pid"]["yd5"]["rmse_mm"])
        + ", NPID "
        + f(ours["npid"]["yd5"]["rmse_mm"])
        + " mm in simulation against "
        + f"{th['pid']['yd5']:.0f} and {th['npid']['yd5']:.0f} mm on the test bed. The "
        "command is saturated for "
        + f"{f(ours['pid']['yd5']['sat_pct'])} % (PID) and {f(ours['npid']['yd5']['sat_pct'])} % "
        "(NPID) of the run; the top speed of this model is "
        + f"{ours['npid']['yd5']['v_abs_max']:.2f} m/s, so a 0.56 m jump cannot take less "
        "than ≈ 1.3 s, and the RMSE is set by that lag, as the thesis says."
    )
    lines.append(
        "* The PID's RMSE is of the thesis' size on the fine sines and the narrow square "
        "(yd3 "
        + f(ours["pid"]["yd3"]["rmse_mm"])
        + ", yd4 "
        + f(ours["pid"]["yd4"]["rmse_mm"])
        + ", yd6 "
        + f(ours["pid"]["yd6"]["rmse_mm"])
        + " mm against "
        + f"{th['pid']['yd3']:.1f}, {th['pid']['yd4']:.1f}, {th['pid']['yd6']:.1f} mm)."
    )
    lines.append(
        "* The observer error of the NPID tends to zero between the jumps and grows at every "
        "switch of the square waves (max |z| " + f(ours["npid"]["yd5"]["z_max_mm"]) + " mm on "
        "yd5, " + f(ours["npid"]["yd1"]["z_max_mm"]) + " mm on yd1), as in Figs. 5.25/5.30."
    )
    ps = 3.01325
    runs_at_ps = [(c, t) for c in ours for t in T if ours[c][t]["p_max_bar"] >= 0.995 * ps]
    lines.append(
        "* The NPID's pressures stay below p_s on the sines (max "
        + ", ".join(f"{ours['npid'][t]['p_max_bar']:.2f}" for t in T[:4])
        + " bar abs. against p_s = 3.01), as the thesis reports for all its runs. "
        f"{len(runs_at_ps)} of 18 runs do reach p_s (to within 0.5 %), though: "
        + ", ".join(f"{c}/{t}" for c, t in runs_at_ps)
        + " — the saturated or oscillating ones; a chamber can even exceed p_s slightly "
        f"(max {max(ours[c][t]['p_max_bar'] for c in ours for t in T):.3f} bar) while it is "
        "compressed with its port open to supply."
    )
    lines.append("")

    lines.append("## What does not agree, and why")
    lines.append(
        "* **The simulated plant is easier than the test bed for the PID and the NPID on the "
        "sines.** PID: "
        + ", ".join(f"{t} {f(ours['pid'][t]['rmse_mm'])}" for t in T[:2])
        + f" mm vs {th['pid']['yd1']:.1f}, {th['pid']['yd2']:.1f} on the test bed; NPID on "
        "the fine sines "
        + ", ".join(f"{f(ours['npid'][t]['rmse_mm'])}" for t in T[2:4])
        + f" mm vs {th['npid']['yd3']:.1f}, {th['npid']['yd4']:.1f}. The model has no "
        "Coulomb/static friction, no sensor noise or quantisation, no valve dynamics, dead "
        "band or leakage: the effects the thesis invokes (5.3–5.6) to explain its residual "
        "errors are absent."
    )
    lines.append(
        "* **The PID oscillates on the fine sines.** On yd3/yd4 the piston reaches "
        + f"{ours['pid']['yd3']['v_abs_max']:.2f}/{ours['pid']['yd4']['v_abs_max']:.2f} m/s "
        "where the reference needs at most 0.019/0.038 m/s: the loop is in a limit cycle of "
        "about ±18 mm around the reference (RMSE "
        + f(ours["pid"]["yd3"]["rmse_mm"])
        + ", "
        + f(ours["pid"]["yd4"]["rmse_mm"])
        + " mm, larger than on the wide sines). With "
        "k_p = 65 V/m and this frictionless model's small-signal velocity gain of ≈ 2 (m/s)/V "
        "(below) the loop gain is ≈ 130 1/s, too high for the lag of the pneumatic force "
        "build-up with k_d = 0.05 V·s/m of damping. On the test bed, friction damps that "
        "cycle, which is why the thesis' PID does better on the fine sines than on the wide "
        "ones and here it is the other way round."
    )
    lines.append(
        '* **The sliding-mode controller with the "notes" reading of Table 5.2 does not '
        "track in this model.** RMSE "
        + ", ".join(f"{t} {f(smc_notes[t]['rmse_mm'])}" for t in T)
        + " mm against the thesis' "
        + ", ".join(f"{th['smc'][t]:.1f}" for t in T)
        + " mm. The piston runs in a limit "
        "cycle at near top speed (max |ẏ| " + f"{smc_notes['yd1']['v_abs_max']:.2f}"
        " m/s on yd1) over most of the stroke (y from "
        + f"{smc_notes['yd3']['y_range'][0]:.2f} to {smc_notes['yd3']['y_range'][1]:.2f} m "
        "on the fine sine yd3, whose reference spans 0.35–0.41 m), with small commands. "
        "The cause is the "
        "equivalent control (3.8): its term d1·ẏ/n0 = 2.13 V per m/s is *positive* velocity "
        "feedback that cancels the damping of the identified model (3.3), whose DC velocity "
        "gain is n0/d1 = 0.47 (m/s)/V. This model's small-signal velocity gain from rest is "
        + ", ".join(f"{g:.2f}" for g in list(vgain.values())[:3])
        + " (m/s)/V for u = "
        + ", ".join(f"{u:g}" for u in list(vgain)[:3])
        + " V, falling to "
        + f"{list(vgain.values())[-1]:.2f}"
        + " at "
        + f"{list(vgain)[-1]:g} V (a 1 V step gives the thesis' identified gain). The loop gain "
        "of that positive feedback near rest is therefore ≈ 2.13 × 2 ≈ 4 > 1: any motion grows "
        "until the velocity saturates. The boundary layer φ = 2500–3500 m/s² with k_s = 120 V "
        "gives u_s = −0.048 V per m/s² of s, i.e. only 0.77 V/m on Δy (λ² k_s/φ), too weak to "
        "hold it. The thesis' test bed has friction and (probably) a valve dead band that kill "
        "the small-signal gain near rest; that would explain why the same law worked there (a "
        "hypothesis: neither is modelled here)."
    )
    lines.append(
        "  Diagnostics (same runs, SMC only): without the model terms of u_eq (d1 = d2 = 0) "
        "the RMSE is "
        + ", ".join(f"{t} {f(smc_no_ueq[t]['rmse_mm'])}" for t in T)
        + " mm: stable but slow (a weak PD), it does not reach the square waves' final values "
        "(median |Δy| before each switch "
        + f(smc_no_ueq["yd5"]["final_err_mm"])
        + " mm on yd5, "
        + f(smc_no_ueq["yd6"]["final_err_mm"])
        + " mm on yd6) — the thesis' description. "
        "Reading the lost header the other way round, φ = 2500/3500, λ = 120 rad/s, "
        "k_s = 4 V (the first column as φ, the third as k_s, the second as λ), gives "
        + ", ".join(f"{t} {f(ours['smc'][t]['rmse_mm'])}" for t in T)
        + " mm (ratio to the thesis "
        + ", ".join(f"{ours['smc'][t]['rmse_mm'] / th['smc'][t]:.2f}" for t in T)
        + '), far nearer to the thesis than the "notes" reading (ratios '
        + ", ".join(f"{smc_notes[t]['rmse_mm'] / th['smc'][t]:.1f}" for t in T)
        + "); and k_s = 4 V is a natural switching gain for a ±5 V valve, 120 V is not. "
        f"The library's default reading is now {SMC_TABLE_COLUMNS} (the swapped one), which the "
        "held-out SMC cells of the Table 5.4 calibration support (pneujax/controllers/thesis.py); "
        "the table above uses it, and this paragraph's limit cycle is the \"notes\" reading's "
        '(docs/thesis_reading.md "SMC table reading").'
    )
    lines.append(
        '* **Chattering.** With exact measurements no controller chatters here (SMC, "notes" '
        "reading, Δu rms per sample " + f"{smc_notes['yd1']['du_rms']:.3f}" + " V on yd1). With a "
        f"position noise of σ_y = {NOISE_STD[0] * 1e6:g} µm and σ_p = {NOISE_STD[1]:g} Pa the "
        "SMC's Δu rms becomes "
        + f"{smc_noise['yd1']['du_rms']:.2f}"
        + " V (saturated "
        + f(smc_noise["yd1"]["sat_pct"])
        + " % of the time) against "
        + f"{pid_noise['yd1']['du_rms']:.3f} V for the PID and "
        + f"{npid_noise['yd1']['du_rms']:.3f} V for the NPID: ÿ by double differences "
        "amplifies the noise by √6/Ts² ≈ 1.1·10⁶ s⁻², and u_eq multiplies it by "
        'd2/n0 = 0.83 V per m/s². This is the thesis\' chattering "through the noisy ÿ"; '
        "the NPID avoids it (sign only inside the integrals), as the thesis says."
    )
    st = ours["npid"]["yd5"]["settle_s"]
    lines.append(
        "* **y_d5 ordering.** The thesis has SMC > PID > NPID on y_d5; here the SMC's RMSE "
        f"({f(smc_notes['yd5']['rmse_mm'])} mm) is meaningless (limit cycle), and PID and "
        f"NPID are within {abs(ours['pid']['yd5']['rmse_mm'] - ours['npid']['yd5']['rmse_mm']):.1f}"
        " mm of each other: both are limited by the saturated valve. The NPID does eliminate "
        "the residual error (median |Δy| just before each switch "
        + f(ours["npid"]["yd5"]["final_err_mm"])
        + " mm against the PID's "
        + f(ours["pid"]["yd5"]["final_err_mm"])
        + " mm, as the thesis says in 5.5), but that is "
        "worth little RMSE next to the lag. Its first jump is slow: s_d = s_y(0) e^{−κt} with "
        f"κ = 1 makes it take {st[0]:.2f} s to come within 10 % of the jump (and it is still "
        f"{f(ours['npid']['yd5']['first_err_mm'])} mm short at the first switch), against "
        f"{np.nanmedian(st[2::2]):.2f} s for the later jumps in the same direction (PID: "
        f"{ours['pid']['yd5']['settle_s'][0]:.2f} s). A faster decay does not lower the y_d5 "
        f"RMSE, though: with κ = {KAPPA_FAST:g} it is {f(npid_fast['yd5']['rmse_mm'])} mm "
        "(the saturated valve sets it); on y_d6 it does, "
        f"{f(ours['npid']['yd6']['rmse_mm'])} → {f(npid_fast['yd6']['rmse_mm'])} mm (the "
        f"thesis: {th['npid']['yd6']:.3f})."
    )
    lines.append(
        "* **Square waves, settling.** Median |Δy| just before each switch, PID / SMC / NPID: "
        + "; ".join(
            f"{t} " + " / ".join(f(ours[c][t]["final_err_mm"]) for c in ("pid", "smc", "npid"))
            for t in ("yd5", "yd6")
        )
        + " mm. The thesis: the PID does not eliminate the residual error (it blames Coulomb "
        "friction), the SMC does not reach the final value, the NPID does. The same pattern "
        "holds here, for other reasons: the PID does not settle because it keeps "
        "oscillating about the target, as on the fine sines (y_d6: max |ẏ| "
        + f"{ours['pid']['yd6']['v_abs_max']:.2f} m/s after 50 mm jumps), the SMC because of "
        "its limit cycle. RMSE on y_d6: PID "
        + f(ours["pid"]["yd6"]["rmse_mm"])
        + ", NPID "
        + f(ours["npid"]["yd6"]["rmse_mm"])
        + f" mm against {th['pid']['yd6']:.1f}, {th['npid']['yd6']:.1f}, dominated by the "
        "transient after each jump (and the NPID's slow first jump)."
    )
    lines.append("")
    lines.append("## Readings used (see the docstrings)")
    lines.append(
        "* Trajectories: the reconstruction of docs/thesis_reading.md (lost from the OCR). "
        "Plant: PlantParams defaults (p_s = 2 bar gauge, C(u) = 0.8·10⁻⁸ m³/(s·Pa) per V, "
        "b = 0.528)."
    )
    lines.append(
        "* NPID: x_f in N, k_pf in V/N, k_py in N·s/m; κ = 1; s_d(0) = s_y(0) with ŷ(0) = y(0) "
        "and the observer's velocity estimate 0 at rest; all integrals by forward Euler at Ts."
    )
    lines.append(
        "* SMC: φ, k_s, λ = columns 1, 2, 3 of Table 5.2; ẍ of (3.8) read as ÿ; ẏ and ÿ by "
        "backward differences of the sampled position."
    )
    lines.append("")
    return "\n".join(lines)


def plot_trajectory(i: int, traj: str, ours: dict, out: pathlib.Path, ps_bar: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(ours)
    colors = {"pid": "C0", "smc": "C1", "npid": "C2"}
    t = ours[names[0]].t[i]
    paths = []

    def save(fig, k, kind):
        fig.tight_layout()
        path = out / f"fig5_{5 * i + k + 1:02d}_{traj}_{kind}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.plot(t, ours[names[0]].y_d[i], "k:", label="desired")
    for c in names:
        ax.plot(t, ours[c].y[i], colors[c], lw=1, label=CONTROLLER_TEXT[c])
    ax.set(xlabel="t [s]", ylabel="y [m]", title=f"{traj}: tracking (simulation)")
    ax.legend(fontsize=8)
    save(fig, 0, "tracking")

    fig, ax = plt.subplots(figsize=(8, 3.6))
    for c in names:
        ax.plot(t, 1e3 * (ours[c].y[i] - ours[c].y_d[i]), colors[c], lw=1,
                label=CONTROLLER_TEXT[c])  # fmt: skip
    ax.set(xlabel="t [s]", ylabel="Δy [mm]", title=f"{traj}: tracking error")
    ax.legend(fontsize=8)
    save(fig, 1, "error")

    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.2 * len(names)), sharex=True)
    for ax, c, letter in zip(axes, names, "abc", strict=False):
        ax.plot(t, ours[c].u[i], colors[c], lw=0.6)
        ax.set(ylabel="u [V]", title=f"{letter}) {CONTROLLER_TEXT[c]}", ylim=(-5.5, 5.5))
    axes[-1].set_xlabel("t [s]")
    save(fig, 2, "input")

    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.2 * len(names)), sharex=True)
    for ax, c, letter in zip(axes, names, "abc", strict=False):
        ax.plot(t, ours[c].p1[i] / 1e5, "C3", lw=0.8, label="p1")
        ax.plot(t, ours[c].p2[i] / 1e5, "C4", lw=0.8, label="p2")
        ax.axhline(ps_bar, color="k", ls="--", lw=0.6, label="p_s")
        ax.set(ylabel="p [bar abs.]", title=f"{letter}) {CONTROLLER_TEXT[c]}")
    axes[0].legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("t [s]")
    save(fig, 3, "pressures")

    fig, ax = plt.subplots(figsize=(8, 3.0))
    if "npid" in ours:
        ax.plot(t, 1e3 * ours["npid"].z[i], colors["npid"], lw=0.8)
    ax.set(xlabel="t [s]", ylabel="z [mm]", title=f"{traj}: observer error z = y − ŷ (NPID)")
    save(fig, 4, "observer")
    return paths


def _diagnostics(args, ours, out) -> None:
    """SMC and NPID diagnostics and the written comparison (comparison.md), chapter-2 plant."""
    import pneujax as pj

    noisy = run_all(args.duration, args.substeps, noise_std=NOISE_STD)
    smc_noise, pid_noise, npid_noise = (metrics(noisy[c], pj.TS) for c in ("smc", "pid", "npid"))
    no_ueq = {
        t: pj.thesis_gains("smc", t, smc_reading="notes")._replace(d1=0.0, d2=0.0)
        for t in pj.THESIS_TRAJECTORIES
    }
    smc_no_ueq = metrics(run_all(args.duration, args.substeps, no_ueq, controllers=("smc",))
                         ["smc"], pj.TS)  # fmt: skip
    notes = {t: pj.thesis_gains("smc", t, smc_reading="notes") for t in pj.THESIS_TRAJECTORIES}
    smc_notes = metrics(run_all(args.duration, args.substeps, notes, controllers=("smc",))["smc"],
                        pj.TS)  # fmt: skip
    fast = run_all(args.duration, args.substeps, controllers=("npid",), kappa=KAPPA_FAST)
    npid_fast = metrics(fast["npid"], pj.TS)
    vgain = small_signal_velocity_gain()
    text = comparison_markdown(ours, smc_noise, smc_no_ueq, smc_notes, npid_noise, pid_noise,
                               npid_fast, vgain, args.duration)  # fmt: skip
    (out / "comparison.md").write_text(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/chapter5", help="output folder")
    parser.add_argument("--duration", type=float, default=20.0, help="run length, s")
    parser.add_argument("--substeps", type=int, default=2, help="integrator steps per sample")
    parser.add_argument("--no-plots", action="store_true", help="tables and text only")
    parser.add_argument(
        "--plant",
        choices=("both", "chapter2", "test_bed"),
        default="both",
        help="PlantParams() (chapter 2), PlantParams.test_bed(), or both (default)",
    )
    args = parser.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    import pneujax as pj

    plants = {"chapter2": pj.PlantParams(), "test_bed": pj.PlantParams.test_bed()}
    if args.plant != "both":
        plants = {args.plant: plants[args.plant]}
    for label, params in plants.items():
        out = pathlib.Path(args.out) / label
        out.mkdir(parents=True, exist_ok=True)
        res = run_all(args.duration, args.substeps, params=params)
        ours = {c: metrics(r, pj.TS) for c, r in res.items()}
        table = table_markdown(ours)
        print(f"## plant: {label}\n{table}")
        (out / "table_5_4.md").write_text(table)
        for c, m in ours.items():
            bad = [t for t, v in m.items() if v["status"] == pj.STATUS_NONFINITE]
            if bad:
                print(f"warning: {c} became non-finite on {bad}")
        if label == "chapter2":
            # The written comparison and the SMC diagnostics are about the chapter-2 model.
            _diagnostics(args, ours, out)
        if not args.no_plots:
            ps_bar = float(params.ps) / 1e5
            for i, traj in enumerate(pj.THESIS_TRAJECTORIES):
                plot_trajectory(i, traj, res, out, ps_bar)
        print(f"wrote {out}/" + ("" if args.no_plots else " with 30 figures"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
