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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--out", default=None, help="output folder of the run (default: a temp dir)")
    ap.add_argument("--json", default=None, help="write the program record here")
    ap.add_argument("--threshold", type=float, default=0.5, help="XLA seconds that count")
    args = ap.parse_args(argv)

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
