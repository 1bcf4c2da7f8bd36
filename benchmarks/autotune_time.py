"""Wall time of ``pneujax autotune`` on its defaults (all three controllers, six 20 s
trajectories, both modes), including compilation and the PNG plots.

Run: ``python benchmarks/autotune_time.py [--out results/autotune_bench]``. Prints the total
and, from the written histories, the optimisation time per controller; the target of issue 4 is
about three minutes on a 2-core laptop CPU.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/autotune_bench")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "pneujax.cli", "autotune", "--out", args.out],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    total = time.perf_counter() - t0
    for c in ("pid", "smc", "npid"):
        h = json.loads((Path(args.out) / f"history_{c}.json").read_text())
        print(
            f"{c:<5} optimisation {h['wall_s']:6.1f} s  ({h['steps_done']} steps, "
            f"{h['nan_events']} rejected)"
        )
    print(
        f"total wall time of `pneujax autotune` (defaults, incl. compile and plots): {total:.1f} s"
    )
    print((Path(args.out) / "rmse.md").read_text())


if __name__ == "__main__":
    main()
