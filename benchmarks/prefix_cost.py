"""Run time of a tuned prefix as data (``n_valid``) against the run of that length.

The search tunes the first 10 s of the report's 20 s runs; with the prefix as data
(:func:`pneujax.tracking_rmse`'s ``n_valid``) both are one program. The samples after the
prefix are skipped either by one ``lax.cond`` per sample (``chunks=0``, the forward metrics
program's way) or by an outer scan over ``C`` chunks, each under one unbatched ``lax.cond``
(``chunks=C``, :func:`pneujax._simulate._chunked_scan`). Prints, per controller, the forward
and ``value_and_grad`` seconds of a batch of runs on the test-bed plant: the plain ``T`` s run,
and the ``2T`` s arrays with ``n_valid`` = ``T`` s (per-sample conds and each chunk count),
with their ratios to the plain run (same process; every variant once per round, interleaved,
after a warm-up: the best of the rounds' times, and the median of the per-round ratios). It also
checks that the prefix's value and gradient equal the plain run's (max relative difference),
and the chunked gradient against central finite differences.

Usage: python benchmarks/prefix_cost.py [--seconds 2.0] [--batch 8] [--controllers pid,npid]
    [--chunks 4,8,20] [--repeats 15] [--cpu-time]
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import best_time

from pneujax import PlantParams, reference_arrays, thesis_gains, tracking_rmse


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _cpu_time(fn, *args) -> float:
    """CPU seconds of this process (all its threads) for one waited-for call of ``fn``."""
    t0 = time.process_time()
    jax.block_until_ready(fn(*args))
    return time.process_time() - t0


def bench(controller, a, prm):
    g = thesis_gains(controller, "yd1")
    short, y0 = reference_arrays("yd1", duration=a.seconds)
    long, _ = reference_arrays("yd1", duration=2 * a.seconds)
    n = np.int32(short.shape[0])
    field = g._fields[0]
    k0 = getattr(g, field)
    ks = k0 * jnp.linspace(0.8, 1.2, a.batch)

    def total(ks, ref, n_valid=None, chunks=0):
        def one(k):
            kw = {} if n_valid is None else {"n_valid": n_valid}
            return tracking_rmse(
                controller, g._replace(**{field: k}), ref, y0, prm, substeps=1, chunks=chunks, **kw
            )

        return jnp.sum(jax.vmap(one)(ks))

    variants = [("plain T", lambda k, m: total(k, short))]
    variants.append(("2T, cond per sample", lambda k, m: total(k, long, m)))
    for c in a.chunks:
        variants.append((f"2T, {c} chunks", lambda k, m, c=c: total(k, long, m, c)))
    fns = []
    for _, f in variants:
        fwd, vg = jax.jit(f), jax.jit(jax.value_and_grad(f))
        jax.block_until_ready((fwd(ks, n), vg(ks, n)))  # compile
        fns.append((fwd, vg))
    # interleaved rounds (every variant once a round), best per variant: robust to other load;
    # --cpu-time: this process's CPU seconds instead of wall seconds (a machine shared with
    # other work slows the wall clock, much less the CPU time of the work itself)
    clock = _cpu_time if a.cpu_time else (lambda f, *x: best_time(f, *x, repeats=1))
    times = np.full((a.repeats, len(fns), 2), np.inf)
    for r in range(a.repeats):
        for i, (fwd, vg) in enumerate(fns):
            times[r, i, 0] = clock(fwd, ks, n)
            times[r, i, 1] = clock(vg, ks, n)
    best = times.min(axis=0)
    ratio = np.median(times / times[:, :1, :], axis=0)  # per-round ratio to the plain run
    v0, g0_ = fns[0][1](ks, n)
    rows = []
    for (name, _), (fwd, vg), (tf, tg), (rf, rg) in zip(variants, fns, best, ratio, strict=True):
        v, gr = vg(ks, n)
        rows.append((name, tf, tg, rf, rg, _rel(v, v0), _rel(gr, g0_)))
    clock = "CPU" if a.cpu_time else "wall"
    print(f"\n{controller}: batch {a.batch}, T = {a.seconds} s, 1 substep, test-bed plant "
          f"({clock} ms)")  # fmt: skip
    print(f"{'run':<22} {'fwd ms':>8} {'ratio':>6} {'median':>6} {'v&g ms':>8} {'ratio':>6} "
          f"{'median':>6} {'value rel':>10} {'grad rel':>10}")  # fmt: skip
    f0, g0 = rows[0][1], rows[0][2]
    for name, tf, tg, rf, rg, dv, dg in rows:
        print(f"{name:<22} {tf * 1e3:8.1f} {tf / f0:6.2f} {rf:6.2f} {tg * 1e3:8.1f} {tg / g0:6.2f} "
              f"{rg:6.2f} {dv:10.1e} {dg:10.1e}")  # fmt: skip
    # central finite differences on the chunked path, one gain, on the nominal plant (the test
    # bed's quantisers make the RMSE piecewise flat at small steps)
    c = a.chunks[-1]

    def one_loss(k):
        return tracking_rmse(controller, g._replace(**{field: k}), long, y0, PlantParams(),
                             substeps=1, n_valid=n, chunks=c)  # fmt: skip

    grad = float(jax.grad(one_loss)(k0))
    h = 1e-5 * abs(float(k0))
    fd = float((one_loss(k0 + h) - one_loss(k0 - h)) / (2 * h))
    print(f"finite differences (nominal plant, {c} chunks, d rmse / d {field}): grad {grad:.6e}, "
          f"central FD {fd:.6e}, rel {abs(grad - fd) / abs(fd):.1e}")  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--controllers", default="pid,npid")
    ap.add_argument("--chunks", default="4,8,20")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-compiled-loops", action="store_true")
    ap.add_argument("--cpu-time", action="store_true")
    a = ap.parse_args()
    a.chunks = [int(c) for c in a.chunks.split(",")]
    if not a.no_compiled_loops:  # as the commands run (pneujax.enable_compiled_cpu_loops)
        import pneujax

        pneujax.enable_compiled_cpu_loops()
    jax.config.update("jax_enable_x64", True)
    prm = PlantParams.test_bed()
    for controller in a.controllers.split(","):
        bench(controller, a, prm)


if __name__ == "__main__":
    main()
