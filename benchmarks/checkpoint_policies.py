"""value_and_grad / forward of gradient_cost.py's ``--public-api`` loss under each checkpoint
policy, without ``jax.checkpoint``, with a two-level checkpoint, ``lax.scan(_split_transpose=True)``
and without the derivative guard (issue 23 item 2).

The loss is the mean of ``simulate(c, g_j, y_dj).rmse`` over the first ``--trajs`` thesis
trajectories (simulate's defaults: 2 substeps, 20 s), with the compiled-loop option. Each
variant is built ahead of time (``jit(...).lower(...).compile()``, after ``jax.clear_caches()``,
so that the nested jits are traced again). A variant is ``POLICY[+EXTRA]``:

* ``POLICY``: a :data:`pneujax._simulate.CHECKPOINT_POLICIES` name (``valve``, ``rates``,
  ``nothing``, and ``plant-valve`` / ``plant-rates`` / ``plant-nothing``, which rematerialise
  the plant step only), run as the controller with that ``checkpoint_policy``
  (``Controller._replace``),
  or ``own`` (the controller's own), or ``off``: no ``jax.checkpoint`` at all (every residual
  stored);
* ``+split``: ``lax.scan(..., _split_transpose=True)``; ``+noguard``: ``grad_guard="none"``;
  ``+chunkK``: a two-level checkpoint, an outer scan over chunks of K samples, each chunk
  rematerialised whole (only its start carry stored), the per-sample policy inside, and a plain
  scan over the ``n mod K`` samples left.

``off``, ``+split`` and ``+chunkK`` swap ``jax.checkpoint`` / ``jax.lax.scan`` as seen from
:mod:`pneujax._simulate` for one that applies them (this script only; the library is not
changed).

Each variant prints its value and first gradient row (bits to compare), then the best of
``--repeats`` interleaved rounds by the wall clock and by the process's CPU time, and each
ratio to ``simulate``'s forward and to the faster of it and ``tracking_rmse``'s.

Run: ``python benchmarks/checkpoint_policies.py [--controllers pid,npid] [--trajs 2]
[--variants valve,rates,nothing,plant-rates,off,valve+split,valve+noguard,valve+chunk199]
[--repeats 9]``
"""

from __future__ import annotations

import argparse
import time
import types


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="pid,npid")
    ap.add_argument("--variants", default="valve,rates,nothing,plant-rates")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--trajs", type=int, default=2, help="first N thesis trajectories")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    from gradient_cost import public_losses

    import pneujax._simulate as sim
    from pneujax.controllers import get_controller
    from pneujax.references import THESIS_TRAJECTORIES

    trajs = THESIS_TRAJECTORIES[: args.trajs]
    now = {"off": False, "split": False, "chunk": 0}

    def checkpoint(f, prevent_cse=True, policy=None, **kw):
        if now["off"]:
            return f
        return jax.checkpoint(f, prevent_cse=prevent_cse, policy=policy, **kw)

    def scan(f, init, xs, **kw):
        if now["split"]:
            kw["_split_transpose"] = True
        if now["chunk"] and getattr(xs[0], "ndim", 0) == 2:  # the closed loop's scan
            return _two_level_scan(f, init, xs, now["chunk"], **kw)
        return jax.lax.scan(f, init, xs, **kw)

    class _Proxy(types.SimpleNamespace):
        def __init__(self, real, **kw):
            super().__init__(**kw)
            self._real = real

        def __getattr__(self, n):
            return getattr(self._real, n)

    sim.jax = _Proxy(jax, checkpoint=checkpoint, lax=_Proxy(jax.lax, scan=scan))

    for name in args.controllers.split(","):
        print(f"# {name}: own checkpoint_policy {get_controller(name).checkpoint_policy!r}")
        theta0, loss_sim, loss_trm = public_losses(name, trajs, args.duration)
        now.update(off=False, split=False, chunk=0)
        jax.clear_caches()
        fns = {
            "fwd-simulate": jax.jit(loss_sim).lower(theta0).compile(),
            "fwd-trm": jax.jit(loss_trm).lower(theta0).compile(),
        }
        for v in args.variants.split(","):
            pol, _, extra = v.partition("+")
            chunk = int(extra[5:]) if extra.startswith("chunk") else 0
            now.update(off=pol == "off", split=extra == "split", chunk=chunk)
            guard = "none" if extra == "noguard" else "reverse"
            policy = None if pol in ("own", "off") else pol
            loss = public_losses(name, trajs, args.duration, policy)[1]
            jax.clear_caches()
            vg = jax.value_and_grad(lambda th, g=guard, f=loss: f(th, g))
            fns[v] = jax.jit(vg).lower(theta0).compile()
            val, grad = jax.block_until_ready(fns[v](theta0))
            print(f"# {name} {v}: value {float(val)!r} grad[0] {grad[0].tolist()}", flush=True)
        for m in ("fwd-simulate", "fwd-trm"):
            print(f"# {name} {m}: value {float(fns[m](theta0))!r}", flush=True)
        wall = {m: float("inf") for m in fns}
        cpu = dict(wall)
        for _ in range(args.repeats):
            for m, f in fns.items():
                c0, t0 = time.process_time(), time.perf_counter()
                jax.block_until_ready(f(theta0))
                wall[m] = min(wall[m], time.perf_counter() - t0)
                cpu[m] = min(cpu[m], time.process_time() - c0)
        w_ref = min(wall["fwd-simulate"], wall["fwd-trm"])
        c_ref = min(cpu["fwd-simulate"], cpu["fwd-trm"])
        for m in fns:
            w, c = wall[m], cpu[m]
            print(
                f"{name:<5} {m:<14} wall {w * 1e3:8.2f} ms {w / wall['fwd-simulate']:6.2f}"
                f" {w / w_ref:6.2f} | cpu {c * 1e3:8.2f} ms {c / cpu['fwd-simulate']:6.2f}"
                f" {c / c_ref:6.2f}",
                flush=True,
            )


def _two_level_scan(body, carry0, xs, length: int, unroll: int = 1, **kw):
    """``lax.scan(body, carry0, xs)`` as an outer scan over chunks of ``length`` samples, each
    chunk under ``jax.checkpoint(nothing_saveable)`` (only its start carry is stored; its
    backward pass recomputes the chunk with the per-sample policy inside), then a plain scan
    over the ``n mod length`` samples left."""
    import jax
    import jax.numpy as jnp

    tree = jax.tree_util
    n = tree.tree_leaves(xs)[0].shape[0]
    m = n // length
    split = m * length

    def chunk(carry, xc):
        return jax.lax.scan(body, carry, xc, unroll=unroll, **kw)

    nothing = jax.checkpoint_policies.nothing_saveable
    chunk = jax.checkpoint(chunk, prevent_cse=False, policy=nothing)
    head = tree.tree_map(lambda a: a[:split].reshape(m, length, *a.shape[1:]), xs)
    carry, ys = jax.lax.scan(chunk, carry0, head)
    ys = tree.tree_map(lambda a: a.reshape(split, *a.shape[2:]), ys)
    if split == n:
        return carry, ys
    tail = tree.tree_map(lambda a: a[split:], xs)
    carry, ys_t = jax.lax.scan(body, carry, tail, unroll=unroll, **kw)
    return carry, tree.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, ys_t)


if __name__ == "__main__":
    main()
