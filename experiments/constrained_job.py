"""One controller's constrained job of a robust run (:data:`tuning.jobs.CONSTRAINED`), alone, on a
few trajectories, with :class:`tuning.TuneConfig` changes, judged like
``experiments/constrained_baseline.py``: the tuned gains' p90 RMSE over the 32 held-out plants of
``robust_heldout.md`` and their nominal RMSE and chatter (Δu RMS over ``max(thesis', 20 mV)``),
each × the thesis' gains', whole runs at 2 substeps. Prints one JSON line.

The numbers behind :data:`tuning.presets.EFFORT_SPLIT` and the NPID's
:func:`tuning.presets.constrained_overrides` (counts-based: the same bits at any load)::

    python experiments/constrained_job.py --controller npid --effort 5 --set chatter_weight=1.0
    python experiments/constrained_job.py --controller npid --effort 5
    python experiments/constrained_job.py --controller npid --effort 5 \
        --set cma_generations=60 --set steps=5

(the job's config is the preset at ``--effort`` with the constrained job's changes, then the
``--set`` ones: the effort split is not applied, so ``--effort 5`` is 30 generations and 20
steps.) Each trajectory's CMA-ES draws from numpy's global generator (pycma seeds it), so a job
on two trajectories is not the same bits as those trajectories' cells of a six-trajectory run.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import pneujax  # noqa: E402

pneujax.enable_compiled_cpu_loops()  # as the CLI does

from pneujax.controllers import reference_gains  # noqa: E402
from tuning import autotune  # noqa: E402
from tuning.front import CHATTER_FLOOR, evaluate_candidates  # noqa: E402
from tuning.jobs import CONSTRAINED, DEFAULT_CONSTRAINT_WEIGHT, job_config  # noqa: E402
from tuning.presets import constrained_overrides, preset  # noqa: E402
from tuning.robust import HELDOUT_SEED_OFFSET, draw_ensemble, nominal_plant  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--controller", default="npid")
    ap.add_argument("--trajectories", default="yd1,yd2")
    ap.add_argument("--effort", type=float, default=5.0)
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE (a Python literal)")
    args = ap.parse_args(argv)
    cfg = preset(args.controller, effort=args.effort)
    constraint = (DEFAULT_CONSTRAINT_WEIGHT, cfg.constraint_margin)
    cfg = job_config(cfg, CONSTRAINED, constraint, constrained_overrides(args.controller))
    changes = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep or not hasattr(cfg, name):
            ap.error(f"--set {item!r}: give FIELD=VALUE with a TuneConfig field")
        changes[name] = ast.literal_eval(value)
    cfg = dataclasses.replace(cfg, **changes)
    trajectories = args.trajectories.split(",")
    t0 = time.perf_counter()
    res = autotune(args.controller, trajectories, mode="per_trajectory", config=cfg)
    wall = time.perf_counter() - t0
    nominal = nominal_plant()
    held = draw_ensemble(32, HELDOUT_SEED_OFFSET, None, nominal, shard=False)
    out = {"set": args.set, "effort": args.effort, "wall_s": round(wall, 1), "cells": {}}
    for t in trajectories:
        sets = [("thesis", None, reference_gains(args.controller, t)),
                ("tuned", None, res.per_trajectory[t])]  # fmt: skip
        c = {x.label: x for x in evaluate_candidates(args.controller, sets, t, held, nominal)}
        th, tu = c["thesis"], c["tuned"]
        out["cells"][t] = {
            "p90_x": round(tu.val_p90 / th.val_p90, 4),
            "nominal_x": round(tu.nominal / th.nominal, 4),
            "chatter_x": round(tu.chatter / max(th.chatter, CHATTER_FLOOR), 3),
        }
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
