"""Cost of one value-and-gradient evaluation of the tuning loss relative to one forward run.

Problem (issue 4): one gain set of each controller, the six thesis trajectories, 20 s each
(13,334 samples), the mean RMSE as loss. For each controller and gradient method it prints the
best-of-N wall time and its ratio to the forward evaluation. All methods of a controller are
timed **interleaved** (one call of each per round, best of the rounds), so that a slow spell of
the machine hits them all alike:

* ``forward-only``: ``tracking_rmse`` alone (the reference, ratio 1). Caveat, measured: XLA
  fuses the controller into the inlined plant step and recomputes it there; with the plant behind
  a real loop boundary (a ``fori_loop`` with a traced trip count, which reverse mode cannot
  differentiate) the forward run takes 5.0 / 5.3 / 7.6 ms instead of 5.8 / 5.7 / 17.5 ms (PID /
  SMC / NPID, 1 substep), so against that faster forward the ratios would be ~4.3 / 4.1 / 5.9;
* ``reverse-ckpt``: ``jax.value_and_grad`` through the rematerialised scan (the tuner's
  ``grad_method="reverse"``);
* ``reverse-unguarded``: the same without the derivative guard on the scan carry
  (``grad_guard="none"``, :mod:`pneujax._guard`): the guard's cost in reverse mode;
* ``reverse-naive``: the same through the plain scan (every residual stored);
* ``forward-ckpt`` / ``forward``: forward-mode sensitivities (``jax.jacfwd``, one tangent per tuned
  gain; the tuner's ``grad_method="forward"``), with and without the rematerialised body.

``--compare-xla`` runs the same table a second time in a child process with
``PNEUJAX_NO_XLA_FLAGS=1``, i.e. without the XLA option that compiles each loop into one CPU
kernel (see ``pneujax._xla``), and prints the speed-up of each entry.

``--public-api`` (issue 11) times the public entry point instead, at :func:`pneujax.simulate`'s
defaults (2 substeps, 20 s): the loss is the mean of six ``simulate(c, g_j, y_dj).rmse`` calls,
one per thesis trajectory with its own thesis gains (log-gains, one parameter vector per
trajectory); the forward reference is that loss alone, and the methods are
``simulate-grad`` (``jax.value_and_grad`` of it), ``simulate-grad-unguarded`` (the same with
``grad_guard="none"``) and ``tracking_rmse-grad`` (value and gradient of the same loss through the
traceless :func:`pneujax.tracking_rmse`, for comparison; its ratio is also to simulate's forward).
Measured (2-core CPU shared with other jobs, best of 3, ``--public-api --repeats 3``): simulate-grad
5.9x / 3.7x / 3.9x its forward (PID / SMC / NPID; forward 28 / 30 / 37 ms), unguarded 5.8 / 3.5 /
3.4x, through tracking_rmse 5.3 / 3.4 / 3.6x: simulate's stored traces cost nothing in reverse
(the unused outputs are dead code), the guard 2–13 % (noise of the same order).

Issue 23 reported 7.0x / 5.7x (PID / NPID) against the 5.9x / 3.9x above and asked what raised
it. Nothing in the code did: from the commit that measured 5.9 / 3.9 (53d4a3e) to 385cd0c the
simulation path (``pneujax/_simulate.py``, ``_guard.py``, ``integrator.py``, ``dynamics.py``,
``plant.py``, ``valve.py``, the PID and NPID) changed only by renames (``method`` →
``integrator``) and docstrings. Both commits run in turn on one 2-core machine under a load
average of 7–9 (``--public-api --controllers pid,npid --methods
simulate-grad,simulate-grad-unguarded --repeats 5``, a git worktree of 53d4a3e in /tmp; order
old, new, old, new), simulate-grad / forward:

========  ======  ======  ======  ======
commit    53d4a3e 385cd0c 53d4a3e 385cd0c
PID       6.35x   8.33x   14.58x  5.14x
NPID      4.06x   5.34x   3.75x   4.02x
========  ======  ======  ======  ======

The same code spans 6.4–14.6x (PID) and 3.8–4.1x (NPID) from one run to the next (the PID's
forward reference, 17–64 ms, is what load moves most): the reported rise is inside that spread.
Whether the ratio is ≤ 5x needs a quiet machine; no change was made for it (none could be
judged at this noise).

Issue 23 item 2, a turn later (method helper): ``--public-api`` also offers
``simulate-grad-unroll2`` / ``-unroll4`` (the same gradient with ``lax.scan`` unrolled 2 or 4
samples per iteration; run only when named). Measured once, 01:05–01:19 UTC, load average
16–18 (four other engineers' jobs and this helper's tests beside it), ``--public-api
--controllers pid,npid --methods simulate-grad,simulate-grad-unroll2 --repeats 5``:
simulate-grad 7.98x (PID, forward 37 ms) and 4.97x (NPID, 57 ms); unrolled by 2, 12.3x and
10.6x. Unrolling doubles the reverse pass's cost, so nothing changed; the checkpoint policy and
the guard's residuals were not tried this turn (no quiet machine to judge a 10-20 % change on).

Issue 23 item 2, gradcost helper (docs/gradient_cost.md has the table): ``--public-api`` now
times a second forward reference, ``forward-tracking_rmse`` (the same loss through
:func:`pneujax.tracking_rmse`, no traces), and every ratio is to the faster of the two forwards,
so that the denominator is the fastest forward measured in the run (on the PID, simulate's
forward took 1.01-1.20x tracking_rmse's). ``--clock process`` times by the process's CPU time
instead of the wall clock: on this 2-core machine at a load average of ~30 one run gave the
PID's value_and_grad 16.4x its forward by the wall clock and 4.1x by CPU time (a scratch form of
``benchmarks/checkpoint_policies.py``): a long call is preempted more often than a short one, so
the wall-clock ratio grows with the load. Checkpoint policies and ``_split_transpose``:
``benchmarks/checkpoint_policies.py``.

Issue 23 item 2, forward mode (fwdgrad helper; docs/gradient_cost.md has the table):
``--public-api`` also offers, when named, ``simulate-jacfwd`` (value and gradient of the same
loss by forward mode: one ``jax.jacfwd`` per trajectory over that trajectory's P log-gains,
``grad_guard="forward"``), ``simulate-jacfwd-unguarded`` (the same with ``grad_guard="none"``:
the forward guard's cost). A third, ``jax.value_and_grad`` through a ``custom_jvp`` whose rule
computes that forward Jacobian (``simulate(..., sensitivity="forward")``, built on the branch
r4-fwdgrad and not shipped: it did not win), is in the numbers below. Measured 05:17–05:45 UTC
under load (load average 6 → 17, four other helpers), ``--public-api --controllers
pid,npid[,smc] --methods simulate-grad,simulate-jacfwd[,simulate-jacfwd-unguarded] --repeats
5``: by CPU time (``--clock process``) PID reverse 5.15x, jacfwd 4.95x, unguarded 4.91x, through
the branch's ``sensitivity="forward"`` 5.21x; NPID 4.06x, 5.93x, 4.87x, 6.27x. By the wall clock
PID 6.11x against jacfwd 6.67x, NPID 5.76x against 9.48x, SMC 9.36x against 9.17x; a second wall
run (05:55-06:05, load 9-15): PID 5.99x, 5.59x, 4.98x, 5.96x; NPID 5.19x, 8.13x, 6.40x, 8.72x.
Forward mode does not win: equal for 3 gains within the noise, dearer for 10; reverse mode stays
the only one.

Issue 23 item 2, vgratio helper (docs/gradient_cost.md has the tables): the checkpoint policy
is the controller's (``Controller.checkpoint_policy``): the NPID now runs ``"rates"`` and the PID
``"plant-rates"``. By CPU time under load (6 trajectories, benchmarks/checkpoint_policies.py):
NPID 4.18x -> 3.85x, PID 5.25x -> 4.86x.

Run: ``python benchmarks/gradient_cost.py [--substeps 1] [--repeats 10] [--controllers pid,smc]
[--public-api] [--clock process]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

METHODS = ("reverse-ckpt", "reverse-unguarded", "reverse-naive", "forward-ckpt", "forward")
PUBLIC_METHODS = ("simulate-grad", "simulate-grad-unguarded", "tracking_rmse-grad")
PUBLIC_EXTRA = (
    "simulate-grad-unroll2", "simulate-grad-unroll4", "simulate-jacfwd",
    "simulate-jacfwd-unguarded",
)  # fmt: skip
"""``--public-api`` methods run only when named: the scan unrolled 2 or 4 samples per step, and
forward mode (``jax.jacfwd`` per trajectory, guarded or not)."""


def measure(args) -> dict:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    from pneujax import (
        PlantParams,
        compiled_cpu_loops,
        stack_references,
        thesis_gains,
        tracking_rmse,
    )
    from pneujax.controllers import get_controller
    from pneujax.references import THESIS_TRAJECTORIES

    params = PlantParams()
    refs, y0 = stack_references(THESIS_TRAJECTORIES, duration=args.duration)
    refs, y0 = jnp.tile(refs, (args.replicas, 1, 1)), jnp.tile(y0, args.replicas)
    n_sim, n = refs.shape[0], refs.shape[1]
    table = {
        "header": f"{n_sim} simulations ({len(THESIS_TRAJECTORIES)} trajectories x "
        f"{args.replicas}) x {args.duration:g} s ({n} samples), {args.substeps} substep(s), "
        f"float64, {jax.devices()[0].platform}, best of {args.repeats} interleaved rounds, "
        f"compiled CPU loops: {compiled_cpu_loops()}",
        "rows": [],
    }
    for name in args.controllers.split(","):
        ctrl = get_controller(name)
        base = [thesis_gains(name, t) for t in THESIS_TRAJECTORIES] * args.replicas
        base = jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs), *base)
        idx = [ctrl.gain_names.index(f) for f in ctrl.tunable]
        theta0 = jnp.log(jnp.asarray([float(base[i][0]) for i in idx]))

        def gains_of(theta, base=base, idx=idx, ctrl=ctrl):
            leaves = list(base)
            for k, i in enumerate(idx):
                leaves[i] = jnp.full(n_sim, jnp.exp(theta[k]))
            return ctrl.gains_type(*leaves)

        def loss(theta, ckpt=True, guard="reverse", name=name, gains_of=gains_of):
            def one(g, rf, y):
                return tracking_rmse(
                    name, g, rf, y, params, substeps=args.substeps, checkpoint=ckpt,
                    grad_guard=guard,
                )  # fmt: skip

            return jnp.mean(jax.vmap(one)(gains_of(theta), refs, y0))

        fns = {
            "forward-only": jax.jit(loss),
            "reverse-ckpt": jax.jit(jax.value_and_grad(loss)),
            "reverse-unguarded": jax.jit(
                jax.value_and_grad(lambda th, f=loss: f(th, True, "none"))
            ),
            "reverse-naive": jax.jit(jax.value_and_grad(lambda th, f=loss: f(th, False))),
            "forward-ckpt": jax.jit(
                jax.jacfwd(lambda th, f=loss: (f(th, True, "forward"),) * 2, has_aux=True)
            ),
            "forward": jax.jit(
                jax.jacfwd(lambda th, f=loss: (f(th, False, "forward"),) * 2, has_aux=True)
            ),
        }
        chosen = ["forward-only"] + [m for m in args.methods.split(",") if m]
        _interleaved(fns, chosen, theta0, args, table, name, len(idx))
    return table


def measure_public(args) -> dict:
    """The ``--public-api`` table: value-and-gradient through ``pneujax.simulate(...).rmse``."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from pneujax import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    from pneujax import compiled_cpu_loops
    from pneujax.references import THESIS_TRAJECTORIES

    table = {
        "header": f"mean of {len(THESIS_TRAJECTORIES)} simulate(...).rmse at simulate's defaults "
        f"(2 substeps, {args.duration:g} s), float64, {jax.devices()[0].platform}, best of "
        f"{args.repeats} interleaved rounds ({args.clock} clock), ratios to the faster forward, "
        f"compiled CPU loops: {compiled_cpu_loops()}",
        "rows": [],
    }
    for name in args.controllers.split(","):
        theta0, loss_sim, loss_trm = public_losses(name, THESIS_TRAJECTORIES, args.duration)
        fns = {
            "forward-only": jax.jit(loss_sim),
            "forward-tracking_rmse": jax.jit(loss_trm),
            "simulate-grad": jax.jit(jax.value_and_grad(loss_sim)),
            "simulate-grad-unguarded": jax.jit(
                jax.value_and_grad(lambda th, f=loss_sim: f(th, "none"))
            ),
            "tracking_rmse-grad": jax.jit(jax.value_and_grad(loss_trm)),
            "simulate-grad-unroll2": jax.jit(
                jax.value_and_grad(lambda th, f=loss_sim: f(th, "reverse", 2))
            ),
            "simulate-grad-unroll4": jax.jit(
                jax.value_and_grad(lambda th, f=loss_sim: f(th, "reverse", 4))
            ),
            "simulate-jacfwd": jax.jit(lambda th, f=loss_sim: _jacfwd_rows(f, th)),
            "simulate-jacfwd-unguarded": jax.jit(
                lambda th, f=loss_sim: _jacfwd_rows(f, th, "none")
            ),
        }
        chosen = ["forward-only", "forward-tracking_rmse"]
        chosen += [m for m in args.methods.split(",") if m in fns and m not in chosen]
        _interleaved(fns, chosen, theta0, args, table, name, theta0.shape[1], FORWARDS)
    return table


def _jacfwd_rows(loss_sim, theta, guard="forward"):
    """``(value, grad)`` of ``loss_sim`` by forward mode: one ``jax.jacfwd`` per trajectory row
    of ``theta`` (P tangents carried through that row's ``simulate``; the rows are independent,
    so the other rows' gains stay constant), ``grad_guard="forward"``."""
    import jax
    import jax.numpy as jnp

    def row(th_j, j):  # row j's term of the loss, rmse_j / n_rows
        r = loss_sim(theta.at[j].set(th_j), guard, 1, rows=(j,))
        return r, r

    grads, terms = [], []
    for j in range(theta.shape[0]):
        g, v = jax.jacfwd(row, has_aux=True)(theta[j], j)
        grads.append(g)
        terms.append(v)
    return jnp.sum(jnp.stack(terms)), jnp.stack(grads)


def public_losses(name: str, trajectories, duration: float, policy: str | None = None):
    """``(theta0 (T, P), loss_sim, loss_trm)`` of ``--public-api``: the mean over
    ``trajectories`` of ``simulate(name, g_j, y_dj).rmse`` (``loss_sim(theta, guard="reverse",
    unroll=1)``, simulate's defaults, nominal plant) and of the same runs through
    ``tracking_rmse`` (``loss_trm(theta)``), the tunable gains ``exp(theta[j])`` around the
    thesis' gains of each trajectory (``theta0``: those gains). ``policy``: run the controller
    with this ``checkpoint_policy`` instead of its own. Shared with
    benchmarks/checkpoint_policies.py."""
    import jax.numpy as jnp

    from pneujax import PlantParams, reference_arrays, simulate, thesis_gains, tracking_rmse
    from pneujax.controllers import get_controller

    params = PlantParams()
    arrays = [reference_arrays(t, duration=duration) for t in trajectories]
    ctrl = get_controller(name)
    if policy is not None:
        ctrl = ctrl._replace(checkpoint_policy=policy)
    base = [thesis_gains(name, t) for t in trajectories]
    idx = [ctrl.gain_names.index(f) for f in ctrl.tunable]
    theta0 = jnp.log(jnp.asarray([[float(b[i]) for i in idx] for b in base]))

    def gains_of(theta, j):
        leaves = list(base[j])
        for k, i in enumerate(idx):
            leaves[i] = jnp.exp(theta[j, k])
        return type(base[j])(*leaves)

    def loss_sim(theta, guard="reverse", unroll=1, rows=None):
        rows = range(len(trajectories)) if rows is None else rows
        r = [
            simulate(ctrl, gains_of(theta, j), trajectories[j], params, duration=duration,
                     grad_guard=guard, unroll=unroll).rmse
            for j in rows
        ]  # fmt: skip
        if len(r) == len(trajectories):
            return jnp.mean(jnp.stack(r))
        return jnp.sum(jnp.stack(r)) / len(trajectories)  # those rows' terms of the mean

    def loss_trm(theta):
        r = [
            tracking_rmse(ctrl, gains_of(theta, j), s, y, params) for j, (s, y) in enumerate(arrays)
        ]
        return jnp.mean(jnp.stack(r))

    return theta0, loss_sim, loss_trm


FORWARDS = ("forward-only", "forward-tracking_rmse")
"""``--public-api``'s two forward references (the same loss through ``simulate`` and through the
traceless ``tracking_rmse``): each ratio is to the faster of them, measured in the same run."""


def _interleaved(fns, chosen, theta0, args, table, name, n_par, refs=("forward-only",)) -> None:
    """Best-of-``args.repeats`` interleaved wall times of ``fns[m](theta0)``, appended as rows
    with their ratio to the fastest of the forward references ``refs``."""
    import jax

    for m in chosen:
        jax.block_until_ready(fns[m](theta0))  # compile
    clock = time.process_time if args.clock == "process" else time.perf_counter
    best = {m: float("inf") for m in chosen}
    for _ in range(args.repeats):
        for m in chosen:
            t0 = clock()
            jax.block_until_ready(fns[m](theta0))
            best[m] = min(best[m], clock() - t0)
    ref = min(best[m] for m in refs)
    for m in chosen:
        table["rows"].append((name, m, n_par, best[m], best[m] / ref))


def print_table(table, speedup=None) -> None:
    print(f"# {table['header']}")
    extra = f" {'xla-opt speed-up':>17}" if speedup else ""
    print(f"{'controller':<10} {'method':<24} {'P':>2} {'time s':>9} {'ratio':>7}{extra}")
    for i, (name, m, p, t, r) in enumerate(table["rows"]):
        more = f" {speedup[i]:>16.1f}x" if speedup else ""
        print(f"{name:<10} {m:<24} {p:>2} {t:>9.4f} {r:>7.2f}{more}", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--substeps", type=int, default=1, help="integrator steps per sample")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--controllers", default="pid,smc,npid")
    ap.add_argument(
        "--methods",
        default=None,
        help=f"comma list of {METHODS} (default reverse-ckpt,forward-ckpt), or with "
        f"--public-api of {PUBLIC_METHODS} (default all)",
    )
    ap.add_argument(
        "--public-api",
        action="store_true",
        help="time value_and_grad through pneujax.simulate(...).rmse at its defaults",
    )
    ap.add_argument(
        "--replicas",
        type=int,
        default=1,
        help="simulate the six trajectories this many times over",
    )
    ap.add_argument(
        "--clock",
        choices=("wall", "process"),
        default="wall",
        help="time by the wall clock or by the process's CPU time (all its threads; steadier "
        "on a loaded machine, where a long call is preempted more often than a short one)",
    )
    ap.add_argument("--compare-xla", action="store_true", help="also time without the XLA option")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # child process mode
    args = ap.parse_args(argv)
    if args.methods is None:
        args.methods = ",".join(PUBLIC_METHODS) if args.public_api else "reverse-ckpt,forward-ckpt"
    table = measure_public(args) if args.public_api else measure(args)
    if args.json:
        print(json.dumps(table))
        return
    print_table(table)
    if args.compare_xla:
        child = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--compare-xla"]
        env = dict(os.environ, PNEUJAX_NO_XLA_FLAGS="1")
        env.pop("XLA_FLAGS", None)
        out = subprocess.run(
            [sys.executable, __file__, *child, "--json"],
            env=env,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        plain = json.loads(out.strip().splitlines()[-1])
        speedup = [p[3] / t[3] for p, t in zip(plain["rows"], table["rows"], strict=True)]
        print()
        print_table(plain, speedup)


if __name__ == "__main__":
    main()
