"""Open-loop throughput of the plant simulator, in samples per second.

A *sample* is one 1.5 ms control interval (one held command through :func:`pneujax.advance`).
For each integrator setting the script times one jitted ``open_loop`` run of ``--samples``
samples for a batch of 1 and a ``vmap``-ed batch of ``--batch`` different commands (sines of
random amplitude and frequency), after a warm-up call (compile), best of ``--repeats``, with
``block_until_ready``. It prints samples/s and the batch/single ratio measured in the same run.

Settings compared: the default ROS2 with 2 substeps, ROS2 with 1 substep, and classic RK4 with
4 and 16 substeps (RK4 with 1 substep is unstable in the stiff corner of this plant; it needs
≈ 14+ substeps per sample there, docs/thesis_reading.md "Measured facts"). The convergence order
and the accuracy against a Radau solution are measured by ``tests/test_integrator.py``, not here.

Run: ``python benchmarks/open_loop_throughput.py [--samples 1000] [--batch 1024] [--repeats 3]``
"""

from __future__ import annotations

import argparse

import numpy as np
from _timing import best_time

SETTINGS = (("ros2", 2), ("ros2", 1), ("rk4", 4), ("rk4", 16))


def commands(batch: int, samples: int, seed: int = 0) -> np.ndarray:
    from pneujax import TS

    rng = np.random.default_rng(seed)
    amp = rng.uniform(1.0, 5.0, (batch, 1))
    freq = rng.uniform(0.1, 1.0, (batch, 1))
    t = np.arange(samples) * TS
    return amp * np.sin(2 * np.pi * freq * t)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000, help="samples per run (1.5 ms each)")
    ap.add_argument("--batch", type=int, default=1024, help="batch size of the vmapped run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--settings",
        default=",".join(f"{m}:{s}" for m, s in SETTINGS),
        help="comma-separated integrator:substeps",
    )
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    from pneujax import PlantParams, open_loop, rest_state

    params = PlantParams()
    x0 = rest_state(0.38, params)
    u = jnp.asarray(commands(args.batch, args.samples))
    settings = [(m, int(s)) for m, s in (item.split(":") for item in args.settings.split(","))]

    print(
        f"# open-loop throughput, {args.samples} samples per run, float64, "
        f"{jax.devices()[0].platform} ({jax.device_count()} device), best of {args.repeats}"
    )
    print(
        f"{'integrator':<11}{'substeps':>9}{'batch 1 samples/s':>19}"
        f"{f'batch {args.batch} samples/s':>24}{'ratio':>8}"
    )
    base = None
    for integrator, substeps in settings:

        def final_y(uu, integrator=integrator, substeps=substeps):
            return open_loop(uu, x0, params, substeps=substeps, integrator=integrator).x_final

        single = jax.jit(final_y)
        batched = jax.jit(jax.vmap(final_y))
        t1 = best_time(single, u[0], repeats=args.repeats)
        tb = best_time(batched, u, repeats=args.repeats)
        r1, rb = args.samples / t1, args.batch * args.samples / tb
        base = base or (r1, rb)
        print(f"{integrator:<11}{substeps:>9}{r1:>19.3g}{rb:>24.3g}{rb / r1:>8.1f}")
    print(
        f"# first row is the default; batch {args.batch} is {base[1] / base[0]:.1f}x "
        "batch 1 in samples/s"
    )


if __name__ == "__main__":
    main()
