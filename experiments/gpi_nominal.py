"""The GPI tuned on the nominal test-bed plant with its preset, against the thesis' NPID gains.

Issue 18's done-when item "tuned on the nominal test-bed plant with its preset, the GPI tracks
y_d1 and y_d3 no worse than the thesis' NPID gains do on that plant". On
``PlantParams.test_bed()`` (the App. A model calibrated to the bench), per trajectory:

* ``npid thesis``: the thesis' NPID gains (Table 5.3) of that trajectory, simulated;
* ``gpi default``: the GPI's default gains (:data:`pneujax.controllers.GPI_DEFAULT`, untuned);
* ``gpi tuned``: ``tuning.autotune("gpi", ..., config=tuning.preset("gpi", robust=False),
  params=PlantParams.test_bed(), mode="per_trajectory")``: the preset's counts (no clock, so the
  same seed gives the same gains on any machine), on the nominal test-bed plant alone.

Every number is a whole run (the references' 20 s unless ``--duration``) at ``--substeps``
integrator substeps (2, the tuner's report substeps), with the plant's own sensor model and its
default noise key. Printed: RMSE (mm, (5.7)), Δu_RMS chatter (mV, :attr:`SimResult.du_rms`), and
the tuned GPI's RMSE over the thesis NPID's (≤ 1: no worse).

Run from the repository root: ``PYTHONPATH=. python experiments/gpi_nominal.py [--trajectories
yd1,yd3] [--seed 0]``. A short check: ``--duration 2 --trajectories yd1``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

jax.config.update("jax_enable_x64", True)

import pneujax as pj  # noqa: E402

pj.enable_compiled_cpu_loops()  # as the CLI does: each simulation loop one CPU kernel

from tuning import autotune, preset  # noqa: E402


def run(controller, gains, traj, params, duration, substeps):
    """``(RMSE mm, Δu_RMS mV, status)`` of one whole run."""
    res = pj.simulate(controller, gains, traj, params, duration=duration, substeps=substeps)
    return float(res.rmse_mm), 1e3 * float(res.du_rms), int(res.status)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", default="yd1,yd3", help="comma-separated (yd1,yd3)")
    ap.add_argument("--seed", type=int, default=0, help="tuner seed (0)")
    ap.add_argument("--duration", type=float, default=None, help="run length, s (20)")
    ap.add_argument("--substeps", type=int, default=2, help="report substeps (2)")
    args = ap.parse_args(argv)
    trajs = tuple(t.strip() for t in args.trajectories.split(",") if t.strip())
    plant = pj.PlantParams.test_bed()
    cfg = dataclasses.replace(
        preset("gpi", robust=False),
        seed=args.seed,
        duration=args.duration,
        report_substeps=args.substeps,
    )
    if args.duration is not None and cfg.tune_duration and cfg.tune_duration > args.duration:
        cfg = dataclasses.replace(cfg, tune_duration=None)
    print(f"preset('gpi', robust=False): {cfg}")
    t0 = time.perf_counter()
    res = autotune("gpi", trajs, mode="per_trajectory", config=cfg, params=plant)
    print(f"tuned in {time.perf_counter() - t0:.1f} s, status {res.status.name}")
    rows = []
    for traj in trajs:
        npid = run("npid", pj.thesis_gains("npid", traj), traj, plant, args.duration, args.substeps)
        gdef = run("gpi", pj.thesis_gains("gpi", traj), traj, plant, args.duration, args.substeps)
        tuned_gains = res.per_trajectory[traj]
        gtun = run("gpi", tuned_gains, traj, plant, args.duration, args.substeps)
        rows.append((traj, npid, gdef, gtun, tuned_gains))
    print(
        f"\nPlantParams.test_bed(), {args.substeps} substeps, "
        f"{'20' if args.duration is None else f'{args.duration:g}'} s runs; RMSE mm "
        "(Δu_RMS mV) [status]\n"
    )
    print("| trajectory | NPID thesis | GPI default | GPI tuned | tuned GPI / NPID |")
    print("|---|---:|---:|---:|---:|")
    for traj, npid, gdef, gtun, _ in rows:
        cells = [f"{r:.3f} ({c:.1f}) [{s}]" for r, c, s in (npid, gdef, gtun)]
        print(f"| {traj} | " + " | ".join(cells) + f" | {gtun[0] / npid[0]:.3f} |")
    print("\ntuned GPI gains:")
    for traj, *_, g in rows:
        print(f"  {traj}: " + ", ".join(f"{k}={float(v):.4g}" for k, v in g._asdict().items()))


if __name__ == "__main__":
    main()
