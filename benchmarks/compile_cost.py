"""The programs a default robust ``pneujax autotune`` builds for one controller, and their seconds.

Runs the command's own job set for one controller (the w = 1 job, the constrained job, the front
pick on the validation plants, the held-out report, the plots) with the smallest counts (one
CMA-ES generation, two gradient steps so that the reseed runs, one random batch): counts do not
change shapes, so the programs are the default run's. The persistent compilation cache is off,
so every program is compiled cold. Prints each recorded program (name, key, trace / lower / XLA
seconds), then the totals, and the count of XLA compilations in JAX's own log
(``jax.log_compiles``) over 0.5 s, the issue's judge.

Usage::

    python benchmarks/compile_cost.py --controller pid [--out DIR] [--json FILE]
    python benchmarks/compile_cost.py --controller pid --options

``--options``: the XLA options table (docs/compile.md). The command's job set for the
controller at its **default** counts (so that each program's calls are a default run's, counted
by :attr:`pneujax.programs.Recorder.calls`), every program built on the main thread (its XLA
seconds are the default column's); then each program is lowered again from its first call's
arguments and compiled at each other option set of :data:`OPTION_SETS`, and each is run 3 times
(best). Per program and option set it prints the XLA
seconds, the run seconds and ``cost = XLA + calls x run``, the seconds it adds to a cold
default run. Every figure of one row is measured in the same process, one after the other.

Run it alone: its seconds are compile seconds of this machine at this load.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import sys
import tempfile
import time


class _Log(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.seconds = []

    def emit(self, record):
        m = re.search(r"Finished XLA compilation of (.*) in ([0-9.e-]+) sec", record.getMessage())
        if m:
            self.seconds.append((m.group(1), float(m.group(2))))


OPTION_SETS = {
    "default": None,
    "O1": {"xla_backend_optimization_level": 1},
    "O0": {"xla_backend_optimization_level": 0},
    "low": {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True},
}
"""XLA option sets compared by ``--options`` (``low`` is what ``JAX_DISABLE_MOST_OPTIMIZATIONS``
sets, the test suite's level)."""


def options_table(controller: str, out: str) -> int:
    """``--options`` (module docstring)."""
    import jax

    from pneujax import programs
    from pneujax.cli import main as cli_main

    first = {}  # (program, key) -> (args, kwargs) of its first call
    build = programs.Program._build

    def capture(self, key, args, kwargs, wait=True):
        first.setdefault((self, key), (args, kwargs))
        return build(self, key, args, kwargs, wait)

    programs.Program._build = capture
    t0 = time.perf_counter()
    with programs.recording() as rec:
        code = cli_main(["autotune", "--controllers", controller, "--out", out,
                         "--no-compile-cache", "--no-background-compile"])  # fmt: skip
    wall = time.perf_counter() - t0
    programs.Program._build = build
    calls = rec.calls
    built = {(r.name, r.key): r.compile_s for r in rec.records}
    print(f"default run of {controller}: exit {code}, {wall:.1f} s, {len(rec.records)} programs")
    names = list(OPTION_SETS)
    head = " ".join(f"{n + ' XLA':>9s} {n + ' run':>9s} {n + ' cost':>10s}" for n in names)
    print(f"{'program':26s} {'calls':>5s} {head}  key")
    totals = dict.fromkeys(names, 0.0)
    for (prog, key), (args, kwargs) in first.items():
        text = prog.key_text(key)
        n = calls.get((prog.name, text), 0)
        statics, dargs, dkwargs = prog._split(args, kwargs)
        lowered = prog.jitted.trace(*args, **kwargs).lower()
        row = []
        for name in names:
            opts = OPTION_SETS[name]
            t1 = time.perf_counter()
            exe = lowered.compile(compiler_options=opts)
            xla = time.perf_counter() - t1
            if opts is None:  # JAX answers this one from memory: the run's own XLA seconds
                xla = built.get((prog.name, text), xla)
            jax.block_until_ready(exe(*dargs, **dkwargs))
            run = float("inf")
            for _ in range(3):
                t1 = time.perf_counter()
                jax.block_until_ready(exe(*dargs, **dkwargs))
                run = min(run, time.perf_counter() - t1)
            cost = xla + n * run
            totals[name] += cost
            row.append(f"{xla:9.2f} {run:9.4f} {cost:10.2f}")
            del exe
        print(f"{prog.name:26s} {n:5d} {' '.join(row)}  {text[:60]}", flush=True)
    print("total cost (s): " + ", ".join(f"{n} {t:.1f}" for n, t in totals.items()))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--out", default=None, help="output folder of the run (default: a temp dir)")
    ap.add_argument("--json", default=None, help="write the program record here")
    ap.add_argument("--threshold", type=float, default=0.5, help="XLA seconds that count")
    ap.add_argument("--options", action="store_true", help="the XLA options table instead")
    args = ap.parse_args(argv)
    if args.options:
        return options_table(args.controller, args.out or tempfile.mkdtemp(prefix="options_"))

    import jax

    from pneujax import programs
    from pneujax.cli import main as cli_main
    from tuning import presets

    for name, cfg in list(presets._PRESETS.items()):  # smallest counts, same shapes
        small = {"cma_generations": 1, "steps": 2}
        if cfg.explore_samples:
            small["explore_samples"] = 1
        presets._PRESETS[name] = dataclasses.replace(cfg, **small)

    handler = _Log()
    log = logging.getLogger("jax")
    log.addHandler(handler)
    out = args.out or tempfile.mkdtemp(prefix="compile_cost_")
    t0 = time.perf_counter()
    with jax.log_compiles(), programs.recording() as rec:
        code = cli_main(
            ["autotune", "--controllers", args.controller, "--out", out, "--no-compile-cache"]
        )
    wall = time.perf_counter() - t0
    log.removeHandler(handler)

    recs = sorted(rec.records, key=lambda r: -r.compile_s)
    print(f"{'program':34s} {'trace':>6s} {'lower':>6s} {'XLA':>6s}  key")
    for r in recs:
        print(f"{r.name:34s} {r.trace_s:6.2f} {r.lower_s:6.2f} {r.compile_s:6.2f}  {r.key[:110]}")
    big = [s for _, s in handler.seconds if s > args.threshold]
    mine_big = [r for r in recs if r.compile_s > args.threshold]
    print(
        f"\nrecorded: {len(recs)} programs, trace {sum(r.trace_s for r in recs):.1f} s, "
        f"lower {sum(r.lower_s for r in recs):.1f} s, XLA {sum(r.compile_s for r in recs):.1f} s; "
        f"{len(mine_big)} over {args.threshold} s XLA"
    )
    print(
        f"JAX log: {len(handler.seconds)} XLA compilations, "
        f"{sum(s for _, s in handler.seconds):.1f} s; {len(big)} over {args.threshold} s "
        f"({sum(big):.1f} s)"
    )
    print("JAX log over the threshold:", ", ".join(f"{n} {t:.1f}" for n, t in handler.seconds
                                                   if t > args.threshold))  # fmt: skip
    print(programs.summary(wall, rec.records), f"(exit code {code})")
    if args.json:
        programs.write_record(args.json, rec.records, wall_s=wall)
    return 0


if __name__ == "__main__":
    sys.exit(main())
