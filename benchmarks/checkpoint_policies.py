"""value_and_grad / forward of gradient_cost.py's ``--public-api`` loss under other checkpoint
policies, ``lax.scan(_split_transpose=True)`` and without the derivative guard (issue 23 item 2).

The loss is the mean of ``simulate(c, g_j, y_dj).rmse`` over the first ``--trajs`` thesis
trajectories (simulate's defaults: 2 substeps, 20 s), with the compiled-loop option. Each
variant is built ahead of time (``jit(...).lower(...).compile()``, after ``jax.clear_caches()``,
so that the nested jits are traced again) by swapping ``jax.checkpoint`` / ``jax.lax.scan`` as
seen from :mod:`pneujax._simulate` for one that applies the variant (this script only; the
library is not changed):

* ``cur``: the library's policy, ``save_only_these_names(VALVE_PARTIALS)``;
* ``nothing`` / ``everything`` / ``dots``: ``jax.checkpoint_policies.nothing_saveable`` /
  ``everything_saveable`` / ``dots_saveable`` (no dot products here: the same as nothing);
* ``off``: no ``jax.checkpoint`` at all (every residual stored);
* ``+split``: ``lax.scan(..., _split_transpose=True)``; ``+noguard``: ``grad_guard="none"``.

Each variant prints its value and first gradient row (bits to compare), then the best of
``--repeats`` interleaved rounds by the wall clock and by the process's CPU time, and each
ratio to ``simulate``'s forward and to the faster of it and ``tracking_rmse``'s.

Run: ``python benchmarks/checkpoint_policies.py [--controllers pid,npid] [--trajs 2]
[--variants cur,nothing,off,cur+split,cur+noguard] [--repeats 9]``
"""

from __future__ import annotations

import argparse
import time
import types


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="pid,npid")
    ap.add_argument("--variants", default="cur,nothing,off,cur+split,cur+noguard")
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
    from pneujax.dynamics import VALVE_PARTIALS
    from pneujax.references import THESIS_TRAJECTORIES

    trajs = THESIS_TRAJECTORIES[: args.trajs]
    cp = jax.checkpoint_policies
    policies = {
        "cur": lambda: cp.save_only_these_names(VALVE_PARTIALS),
        "nothing": lambda: cp.nothing_saveable,
        "everything": lambda: cp.everything_saveable,
        "dots": lambda: cp.dots_saveable,
    }
    now = {"policy": "cur", "split": False}

    def checkpoint(f, prevent_cse=True, policy=None):
        if now["policy"] == "off":
            return f
        return jax.checkpoint(f, prevent_cse=prevent_cse, policy=policies[now["policy"]]())

    def scan(f, init, xs, **kw):
        if now["split"]:
            kw["_split_transpose"] = True
        return jax.lax.scan(f, init, xs, **kw)

    class _Proxy(types.SimpleNamespace):
        def __init__(self, real, **kw):
            super().__init__(**kw)
            self._real = real

        def __getattr__(self, n):
            return getattr(self._real, n)

    sim.jax = _Proxy(jax, checkpoint=checkpoint, lax=_Proxy(jax.lax, scan=scan))

    for name in args.controllers.split(","):
        theta0, loss_sim, loss_trm = public_losses(name, trajs, args.duration)
        now.update(policy="cur", split=False)
        jax.clear_caches()
        fns = {
            "fwd-simulate": jax.jit(loss_sim).lower(theta0).compile(),
            "fwd-trm": jax.jit(loss_trm).lower(theta0).compile(),
        }
        for v in args.variants.split(","):
            pol, _, extra = v.partition("+")
            now.update(policy=pol, split=extra == "split")
            guard = "none" if extra == "noguard" else "reverse"
            jax.clear_caches()
            vg = jax.value_and_grad(lambda th, g=guard, f=loss_sim: f(th, g))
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


if __name__ == "__main__":
    main()
