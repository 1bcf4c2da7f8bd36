"""Cost of the unmodelled plant effects (issue 9): forward and value-and-gradient, against the
code before them.

Problem: one gain set per controller (thesis gains), the six thesis trajectories × 20 s, the mean
RMSE as loss, the tuner's 1 substep (``--substeps``). Three variants, each timed best-of-N:

* ``before``: the library at git revision ``--baseline`` (default: the last commit without the
  effects), imported in a child process from a temporary ``git worktree`` of that revision;
* ``off``: this checkout with ``PlantParams()`` (every effect off);
* ``on``: this checkout with every effect on (:func:`effects_on`: friction with a Stribeck peak,
  a 100 Hz spool, dead band, 2 samples of delay, supply line, leaks, encoder and pressure-sensor
  quantisation and noise).

It prints the forward time, the value-and-gradient time and their ratio for each, and the targets
of the issue: forward(on) / forward(before) ≤ 1.5, value-and-gradient(on) / forward(on) ≤ 5. The
``before`` numbers come from a child process run right before the others (same machine, same
run, not interleaved).

Run: ``python benchmarks/effects_cost.py [--repeats 10] [--baseline REV] [--substeps 1]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
BASELINE = "b5bb81b"


def effects_on(PlantParams):
    """Every effect on, at plausible sizes (docs/thesis_reading.md "Unmodelled effects")."""
    return PlantParams(
        Fc=15.0,
        Fs=20.0,
        vs=0.01,
        sigma0=1e5,
        sigma1=300.0,
        valve_wn=2 * 3.141592653589793 * 100.0,
        valve_zeta=0.8,
        u_deadband=0.1,
        delay=2.0,
        c_supply=3e-8,
        c_leak=1e-11,
        c_leak_valve=5e-12,
        y_quantum=1e-5,
        p_noise=300.0,
        p_quantum=244.0,
    )


def measure(variant: str, repeats: int, substeps: int, duration: float) -> list:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import pneujax as pj

    if hasattr(pj, "enable_compiled_cpu_loops"):
        pj.enable_compiled_cpu_loops()
    from pneujax.references import THESIS_TRAJECTORIES

    params = effects_on(pj.PlantParams) if variant == "on" else pj.PlantParams()
    refs, y0 = pj.stack_references(THESIS_TRAJECTORIES, duration=duration)
    rows = []
    for name in ("pid", "smc", "npid"):
        ctrl = pj.get_controller(name)
        # The same gains in every variant: the "before" code reads Table 5.2 the "notes" way.
        base = [pj.thesis_gains(name, t, smc_reading="notes") for t in THESIS_TRAJECTORIES]
        base = jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs), *base)
        idx = [ctrl.gain_names.index(f) for f in ctrl.tunable]
        theta0 = jnp.zeros(len(idx))

        def loss(theta, base=base, idx=idx, ctrl=ctrl, name=name):
            leaves = list(base)
            for k, i in enumerate(idx):
                leaves[i] = leaves[i] * jnp.exp(theta[k])
            g = ctrl.gains_type(*leaves)
            one = jax.vmap(
                lambda g, r, y: pj.tracking_rmse(name, g, r, y, params, substeps=substeps)
            )
            return jnp.mean(one(g, refs, y0))

        fwd = jax.jit(loss)
        vag = jax.jit(jax.value_and_grad(loss))
        jax.block_until_ready(fwd(theta0))
        jax.block_until_ready(vag(theta0))
        best = {"fwd": float("inf"), "vag": float("inf")}
        for _ in range(repeats):
            for key, fn in (("fwd", fwd), ("vag", vag)):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(theta0))
                best[key] = min(best[key], time.perf_counter() - t0)
        rows.append((name, best["fwd"], best["vag"], float(fwd(theta0))))
    return rows


def _baseline_rows(rev: str, args) -> list:
    with tempfile.TemporaryDirectory() as tmp:
        wt = os.path.join(tmp, "base")
        subprocess.run(
            ["git", "-C", ROOT, "worktree", "add", "-q", "--detach", wt, rev], check=True
        )
        try:
            env = dict(os.environ, PYTHONPATH=wt)
            cmd = [sys.executable, os.path.abspath(__file__), "--child", "before"]
            cmd += ["--repeats", str(args.repeats), "--substeps", str(args.substeps)]
            cmd += ["--duration", str(args.duration)]
            out = subprocess.run(cmd, env=env, cwd=wt, check=True, capture_output=True, text=True)
            return json.loads(out.stdout.strip().splitlines()[-1])
        finally:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", wt], check=False)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--substeps", type=int, default=1)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--baseline", default=BASELINE, help="git revision before the effects")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.child, args.repeats, args.substeps, args.duration)))
        return
    table = {"before": _baseline_rows(args.baseline, args)}
    for variant in ("off", "on"):
        table[variant] = measure(variant, args.repeats, args.substeps, args.duration)
    print(
        f"# 6 trajectories x {args.duration:g} s, {args.substeps} substep(s), float64, "
        f"best of {args.repeats}; 'before' = revision {args.baseline}"
    )
    print(f"{'ctrl':<5} {'variant':<7} {'fwd ms':>8} {'v+g ms':>8} {'v+g/fwd':>8} "
          f"{'fwd/before':>10} {'rmse mm':>8}")  # fmt: skip
    for i, name in enumerate(("pid", "smc", "npid")):
        f_before = table["before"][i][1]
        for variant in ("before", "off", "on"):
            _, f, g, r = table[variant][i]
            print(
                f"{name:<5} {variant:<7} {f * 1e3:>8.2f} {g * 1e3:>8.2f} {g / f:>8.2f} "
                f"{f / f_before:>10.2f} {r * 1e3:>8.3f}"
            )


if __name__ == "__main__":
    main()
