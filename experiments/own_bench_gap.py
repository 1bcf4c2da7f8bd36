"""Where the own bench's gap is (issue 22): for an ``experiments/own_bench.py`` run's folder,
the RMSE (mm) of the start gains, gains.json's pick and the w = 1 search's gains (gains.json's
shared set, a single trajectory) on the fitted plant, on the UNSEEN plant, and on each plant of
the 8-plant tuning ensembles drawn around the fitted plant: the generic set
(``tuning.robust.DEFAULT_RANGES``), its fitted fields alone, its other fields alone, and the
fit's own set (``tuning.robust.fit_ranges``). The runs are the search's (10 s, 1 substep) but
for the ``nominal s2`` columns (2 substeps, the report's).

Run::

    python experiments/own_bench_gap.py --out results/own_bench
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/own_bench", help="an own_bench.py --out folder")
    ap.add_argument("--seed", type=int, default=7, help="own_bench.py's --seed (the unseen plant)")
    a = ap.parse_args()
    out = Path(a.out)

    import pneujax as pj

    pj.enable_compiled_cpu_loops()
    import jax

    jax.config.update("jax_enable_x64", True)
    from own_bench import unseen_plant

    from pneujax.controllers import reference_gains
    from pneujax.gains_io import load_gains
    from pneujax.plant_io import read_plant
    from tuning.robust import DEFAULT_RANGES, draw_ensemble, fit_ranges, risk

    plant, _ = unseen_plant(a.seed)
    fitted, stderr = read_plant(out / "fit" / "params.json")
    ref = pj.Reference.from_csv(out / "mine.csv", dt=pj.TS)
    pick = load_gains(out / "tune" / "gains.json", "npid", "mine")
    shared = json.loads((out / "tune" / "gains.json").read_text())["controllers"]["npid"]["shared"]
    gains = {"start": reference_gains("npid", "mine"), "pick": pick,
             "w=1": type(pick)(**{k: shared[k] for k in pick._fields})}  # fmt: skip

    def rmse_mm(g, p, substeps=1):
        res = pj.simulate("npid", g, ref, p, substeps=substeps, duration=10.0)
        return float(res.rmse) * 1e3

    print("| gains | fitted, nominal | unseen | fitted, nominal s2 | unseen s2 |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, g in gains.items():
        row = [rmse_mm(g, fitted), rmse_mm(g, plant), rmse_mm(g, fitted, 2), rmse_mm(g, plant, 2)]
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in row) + " |")
    fit_fields = sorted(stderr or {})
    sets = {
        "generic": DEFAULT_RANGES,
        "generic, fitted fields only": {f: r for f, r in DEFAULT_RANGES.items() if f in fit_fields},
        "generic, other fields only": {
            f: r for f, r in DEFAULT_RANGES.items() if f not in fit_fields
        },
    }
    if stderr:
        sets["the fit's (fit_ranges)"] = fit_ranges(fitted, stderr)
    for label, ranges in sets.items():
        ens = draw_ensemble(8, 0, ranges, fitted, shard=False)
        print(f"\nensemble {label}, factors:")
        for f, v in ens.factors.items():
            print(f"  {f}: " + " ".join(f"{x:.3f}" for x in v))
        for name, g in gains.items():
            members = []
            for i in range(ens.n):
                values = {f: float(np.asarray(getattr(ens.params, f))[i]) for f in ens.factors}
                members.append(rmse_mm(g, fitted.replace(**values)))
            r = np.asarray(members)
            print(f"  {name}: members " + " ".join(f"{x:.1f}" for x in r)
                  + f"; CVaR_0.75 {float(risk(r)):.2f}, mean {r.mean():.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
