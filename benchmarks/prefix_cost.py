"""Run time of a tuned prefix as data (``n_valid``) against the run of that length.

The search tunes the first 10 s of the report's 20 s runs; with the prefix as data
(:func:`pneujax.tracking_rmse`'s ``n_valid``) both are one program, and the samples after the
prefix are skipped by a ``lax.cond``. Prints the forward and ``value_and_grad`` seconds of a
batch of PID runs on the test-bed plant: the plain ``T`` s run, and the ``2T`` s arrays with
``n_valid`` = ``T`` s, and their ratio (same process, best of repeats after a warm-up).

Usage: python benchmarks/prefix_cost.py [--seconds 2.0] [--batch 8]
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _timing import best_time

from pneujax import PlantParams, reference_arrays, thesis_gains, tracking_rmse


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--no-compiled-loops", action="store_true")
    a = ap.parse_args()
    if not a.no_compiled_loops:  # as the commands run (pneujax.enable_compiled_cpu_loops)
        import pneujax

        pneujax.enable_compiled_cpu_loops()
    jax.config.update("jax_enable_x64", True)
    prm = PlantParams.test_bed()
    g = thesis_gains("pid", "yd1")
    short, y0 = reference_arrays("yd1", duration=a.seconds)
    long, _ = reference_arrays("yd1", duration=2 * a.seconds)
    n = np.int32(short.shape[0])
    kp = g.kp * jnp.linspace(0.8, 1.2, a.batch)

    def total(kp, ref, n_valid=None):
        def one(k):
            kw = {} if n_valid is None else {"n_valid": n_valid}
            return tracking_rmse("pid", g._replace(kp=k), ref, y0, prm, substeps=1, **kw)

        return jnp.sum(jax.vmap(one)(kp))

    plain_f = jax.jit(lambda k: total(k, short))
    mask_f = jax.jit(lambda k, m: total(k, long, m))
    plain_g = jax.jit(jax.value_and_grad(lambda k: total(k, short)))
    mask_g = jax.jit(jax.value_and_grad(lambda k, m: total(k, long, m)))
    f0, f1 = best_time(plain_f, kp, repeats=5), best_time(mask_f, kp, n, repeats=5)
    g0, g1 = best_time(plain_g, kp, repeats=5), best_time(mask_g, kp, n, repeats=5)
    print(
        f"forward: plain {f0 * 1e3:.1f} ms, prefix as data {f1 * 1e3:.1f} ms, ratio {f1 / f0:.2f}"
    )
    print(f"value_and_grad: plain {g0 * 1e3:.1f} ms, prefix {g1 * 1e3:.1f} ms, ratio {g1 / g0:.2f}")


if __name__ == "__main__":
    main()
