"""The own-bench path of issue 16: fit a log of a plant the project never saw, tune the NPID on
the fitted plant and the user's own trajectory with the default method, and judge the tuned
gains on the UNSEEN plant against the start gains (target: tuned RMSE <= 0.8x the start's).

Steps (each through the ``pneujax`` command, as a user would run it):

1. The unseen plant: ``PlantParams.test_bed()`` with M, Fv, c_valve and Fc perturbed (seeded).
2. A closed-loop log on it (thesis PID gains on a staircase of set points, the sensors'
   noise and quantisation of the test bed), written as ``log.csv``.
3. ``pneujax fit log.csv --fit M,Fv,c_valve,Fc`` (start: the default preset, test-bed).
4. The user's trajectory ``mine.csv`` (two sines), and ``pneujax autotune --controllers npid
   --plant fit/params.json --trajectory-file mine.csv`` (the default method: robust, presets;
   the ensembles drawn from the fit's standard errors, ``tuning.robust.fit_ranges``, the default
   for a plant file that has them).
5. On the unseen plant: RMSE of the tuned gains and of the start gains (yd1's thesis gains,
   what the tuner starts from on a user trajectory).

Run::

    python experiments/own_bench.py --out results/own_bench           # full: 10 s log
    python experiments/own_bench.py --short --out /tmp/own_bench       # minutes, not a result
    python experiments/own_bench.py --reuse-fit --tune-args "--time-budget 3600 --budget-caps-only"

``--short`` uses a 4 s log, a 4 s trajectory, fewer fit steps and a small tuning budget; its
ratio only shows that the path runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

LEVELS = (0.30, 0.45, 0.35, 0.55, 0.40, 0.25, 0.50, 0.38)  # m, a new set point every 0.5 s


def unseen_plant(seed: int):
    """``test_bed()`` with four fields scaled by factors in [0.8, 1.25] (log-uniform)."""
    import pneujax as pj

    rng = np.random.default_rng(seed)
    base = pj.PlantParams.test_bed()
    factors = {f: float(np.exp(rng.uniform(np.log(0.8), np.log(1.25)))) for f in FIELDS}
    return base.replace(**{f: float(getattr(base, f)) * k for f, k in factors.items()}), factors


FIELDS = ("M", "Fv", "c_valve", "Fc")


def write_log(path: Path, plant, duration: float, seed: int) -> None:
    """A PID staircase run on ``plant`` with the test bed's sensors and extra white noise."""
    import jax

    import pneujax as pj
    from pneujax.logs import Log, save_log

    n = int(round(duration / pj.TS))
    k = np.arange(n)
    y_d = np.asarray(LEVELS)[(k * pj.TS // 0.5).astype(int) % len(LEVELS)]
    ref = pj.Reference.from_samples("staircase", y_d, pj.TS, y0=LEVELS[0])
    key = jax.random.PRNGKey(seed)
    std = (2e-6, 300.0, 300.0)
    res = pj.simulate("pid", pj.thesis_gains("pid", "yd1"), ref, plant, noise_std=std, key=key)
    noise = np.asarray(std) * np.random.default_rng(seed).standard_normal((n, 3))
    log = Log.from_arrays(
        np.asarray(res.t),
        np.asarray(res.u),
        np.asarray(res.y) + noise[:, 0],
        np.asarray(res.p1) + noise[:, 1],
        np.asarray(res.p2) + noise[:, 2],
    )
    save_log(path, log)


def write_trajectory(path: Path, duration: float) -> None:
    t = np.arange(0.0, duration + 1e-9, 0.01)
    y = 0.38 + 0.15 * np.sin(2 * np.pi * 0.25 * t) + 0.03 * np.sin(2 * np.pi * 0.9 * t)
    path.write_text("t,y_d\n" + "".join(f"{a:.4f},{b:.6f}\n" for a, b in zip(t, y, strict=True)))


def pneujax(*argv) -> None:
    from pneujax.cli import main

    t0 = time.perf_counter()
    code = main([str(a) for a in argv])
    print(f"# pneujax {argv[0]}: exit {code}, {time.perf_counter() - t0:.0f} s", flush=True)
    if code != 0:
        sys.exit(f"pneujax {argv[0]} failed with exit code {code}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/own_bench")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--short", action="store_true", help="a quick run that only shows the path")
    ap.add_argument(
        "--tune-args", default="", help="extra autotune arguments, e.g. '--time-budget 60'"
    )
    ap.add_argument(
        "--reuse-fit",
        action="store_true",
        help="keep OUT/log.csv and OUT/fit/ from an earlier run with the same seed (skip the fit)",
    )
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    log_s, traj_s = (4.0, 4.0) if a.short else (10.0, 10.0)

    import pneujax as pj

    pj.enable_compiled_cpu_loops()  # before the first JAX computation (README, "Speed on CPU")
    import jax

    from pneujax.controllers import reference_gains
    from pneujax.gains_io import load_gains

    jax.config.update("jax_enable_x64", True)
    plant, factors = unseen_plant(a.seed)
    print("unseen plant factors over test_bed():", {f: round(v, 4) for f, v in factors.items()})
    if not (a.reuse_fit and (out / "fit" / "params.json").is_file()):
        write_log(out / "log.csv", plant, log_s, a.seed)
        fit_args = ["--max-steps", "20"] if a.short else []
        fields = ",".join(FIELDS)
        pneujax("fit", out / "log.csv", "--fit", fields, "--out", out / "fit", *fit_args)
    fitted = json.loads((out / "fit" / "params.json").read_text())["params"]
    for f in FIELDS:
        err = fitted[f] / float(getattr(plant, f)) - 1
        print(f"fit {f}: {fitted[f]:.5g} (true {float(getattr(plant, f)):.5g}, {err:+.1%})")
    write_trajectory(out / "mine.csv", traj_s)
    tune = ["--time-budget", "30", "--heldout", "8"] if a.short else []
    tune += a.tune_args.split()
    pneujax("autotune", "--controllers", "npid", "--plant", out / "fit" / "params.json",
            "--trajectory-file", out / "mine.csv", "--out", out / "tune", *tune)  # fmt: skip

    t_judge = time.perf_counter()
    ref = pj.Reference.from_csv(out / "mine.csv", dt=pj.TS)
    tuned = load_gains(out / "tune" / "gains.json", "npid", "mine")
    start = reference_gains("npid", "mine")
    fit_plant = pj.load_plant(out / "fit" / "params.json")

    def rmse_mm(gains, on):
        return float(pj.simulate("npid", gains, ref, on).rmse) * 1e3

    r_tuned, r_start = rmse_mm(tuned, plant), rmse_mm(start, plant)
    f_tuned, f_start = rmse_mm(tuned, fit_plant), rmse_mm(start, fit_plant)
    lines = [
        f"Own bench (seed {a.seed}{', short' if a.short else ''}): NPID on mine.csv "
        f"({traj_s:g} s), judged on the UNSEEN plant (test_bed() x {factors}).",
        "The fitted plant's column tells the fit's share of a gap from the search's.",
        "",
        "| gains | RMSE on the unseen plant [mm] | on the fitted plant [mm] |",
        "| --- | ---: | ---: |",
        f"| start (yd1's thesis gains) | {r_start:.3f} | {f_start:.3f} |",
        f"| tuned on the fitted plant | {r_tuned:.3f} | {f_tuned:.3f} |",
        "",
        f"ratio tuned / start: {r_tuned / r_start:.3f} (target <= 0.8)",
    ]
    text = "\n".join(lines) + "\n"
    (out / "own_bench.md").write_text(text)
    print(text)
    print(f"# judging on the unseen plant: {time.perf_counter() - t_judge:.0f} s", flush=True)
    from pneujax import programs

    if programs.background_alive():  # what a --time-budget left building: not waited for
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


if __name__ == "__main__":
    main()
