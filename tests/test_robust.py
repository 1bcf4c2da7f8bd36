"""Robust objective: Latin hypercube strata, risk measures against numpy, the uncertainty file's
validation (library and CLI), and the ensemble loss = the risk of separate runs."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from pneujax import PlantParams, reference_arrays, thesis_gains, tracking_rmse
from pneujax.cli import main
from tuning import make_space
from tuning.objective import Problem, make_layout
from tuning.robust import (
    DEFAULT_RANGES,
    draw_ensemble,
    fit_ranges,
    latin_hypercube,
    load_ranges,
    nominal_plant,
    risk,
)


def test_latin_hypercube_uses_every_stratum_once_per_column():
    u = latin_hypercube(7, 3, seed=2)
    assert u.shape == (7, 3) and np.all((0 <= u) & (u < 1))
    for k in range(3):
        assert sorted(np.floor(u[:, k] * 7).astype(int)) == list(range(7))
    assert not np.allclose(u[:, 0], u[:, 1])  # columns paired by independent permutations


def test_ensemble_draws_only_existing_fields_within_their_ranges():
    e = draw_ensemble(6, seed=0)
    assert set(e.factors) == {f for f in DEFAULT_RANGES if f in PlantParams._field_names} | {"Fs"}
    np.testing.assert_array_equal(e.factors["Fs"], e.factors["Fc"])  # Fs follows Fc
    for f, fac in e.factors.items():
        lo, hi = DEFAULT_RANGES["Fc" if f == "Fs" else f]
        assert np.all((fac >= lo) & (fac <= hi)), f
        np.testing.assert_allclose(
            np.asarray(getattr(e.params, f)), getattr(nominal_plant(), f) * fac
        )
    again = draw_ensemble(6, seed=0)
    np.testing.assert_array_equal(again.factors["M"], e.factors["M"])  # common random numbers


def test_large_ensemble_keeps_static_above_coulomb_friction():
    # 32 draws put some Coulomb factors above Fs/Fc of the test bed (1.49): a Coulomb level above
    # the breakaway force is not a plant (PlantParams refuses it), so Fs follows Fc.
    nom = nominal_plant()
    assert 1.5 * nom.Fc > nom.Fs  # the draw below would cross Fs if Fs stayed put
    e = draw_ensemble(32, seed=1_000_003)
    assert e.factors["Fc"].max() * nom.Fc > nom.Fs
    assert np.all(np.asarray(e.params.Fs) >= np.asarray(e.params.Fc))


def test_risk_measures():
    r = jnp.asarray([1.0, 4.0, 2.0, 3.0])
    assert float(risk(r, "mean")) == pytest.approx(2.5)
    assert float(risk(r, "cvar", alpha=0.5)) == pytest.approx(3.5)  # worst half
    assert float(risk(r, "cvar", alpha=0.0)) == pytest.approx(2.5)
    w = float(risk(r, "worst", temperature=0.1))
    assert 2.5 < w < 4.0
    assert float(risk(r, "worst", temperature=1e-3)) == pytest.approx(4.0, rel=1e-2)
    with pytest.raises(ValueError, match="risk measure"):
        risk(r, "median")


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"Mass": [0.9, 1.1]}', "unknown uncertain field 'Mass'"),
        ('{"M": [1.2, 0.8]}', "lo <= hi"),
        ('{"M": [0.9, NaN]}', "finite"),
        ('{"M": 3}', "two numbers"),
        ("not json", "cannot read"),
    ],
)
def test_bad_uncertainty_file_is_refused(tmp_path, capsys, text, needle):
    f = tmp_path / "u.json"
    f.write_text(text)
    with pytest.raises(ValueError, match=needle):
        load_ranges(f)
    out = tmp_path / "out"
    args = ["autotune", "--controllers", "pid", "--uncertainty", str(f), "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["u.json"]


def test_toml_file_overrides_and_removes_defaults(tmp_path):
    f = tmp_path / "u.toml"
    f.write_text("M = [0.9, 1.1]\nps = []\n")
    r = load_ranges(f)
    assert r["M"] == (0.9, 1.1) and "ps" not in r and r["Fv"] == DEFAULT_RANGES["Fv"]


def _same_ranges(got: dict, want: dict) -> bool:
    return sorted(got) == sorted(want) and all(got[f] == pytest.approx(want[f]) for f in want)


def test_fit_ranges_box_the_standard_errors_and_hold_unfitted_fields():
    plant = nominal_plant().replace(M=6.0, Fv=200.0)
    # M: 3 x 0.1 / 6 = 5 %; Fv: 3 x 2 / 200 = 3 %, under a 4 % floor; Fc: not identifiable
    r = fit_ranges(plant, {"M": 0.1, "Fv": 2.0, "Fc": None}, sigmas=3.0, floor=0.04)
    assert _same_ranges(r, {"M": (1 / 1.05, 1.05), "Fv": (1 / 1.04, 1.04), "Fc": (0.5, 1.5)})
    assert DEFAULT_RANGES["Fc"] == (0.5, 1.5)
    e = draw_ensemble(16, seed=3, ranges=r, nominal=plant)
    assert set(e.factors) == {"M", "Fv", "Fc", "Fs"}  # V10, ps, ...: held at the file's values
    m = np.asarray(e.params.M)
    assert np.all((m >= 6.0 / 1.05) & (m <= 6.0 * 1.05)) and m.max() - m.min() > 0.4
    assert float(e.params.V10) == float(plant.V10)
    for bad, match in (({"sigmas": 0.0}, "sigmas"), ({"floor": -0.1}, "floor")):
        with pytest.raises(ValueError, match=match):
            fit_ranges(plant, {"M": 0.1}, **bad)
    with pytest.raises(ValueError, match="'Mass'"):
        fit_ranges(plant, {"Mass": 0.1})


def test_cli_draws_a_fitted_plant_from_its_standard_errors(tmp_path, capsys):
    from pneujax.cli import build_parser
    from pneujax.cli.autotune_args import robust_changes
    from pneujax.plant_io import save_plant

    plant = nominal_plant().replace(M=6.0)
    fitted = save_plant(tmp_path / "fit.json", plant, stderr={"M": 0.06, "Fv": None})
    hand = save_plant(tmp_path / "hand.json", plant)
    none = save_plant(tmp_path / "none.json", plant, stderr={"M": None})  # nothing identified
    (tmp_path / "u.json").write_text('{"V10": [0.9, 1.1]}')

    def changes(*argv):
        return robust_changes(build_parser().parse_args(["autotune", *argv]))

    assert "uncertainty" not in changes()  # the default command: the generic set
    assert "uncertainty" not in changes("--plant", str(hand))
    assert "uncertainty" not in changes("--plant", str(none))
    assert "uncertainty" not in changes("--plant", str(fitted), "--plant-uncertainty", "generic")
    # M: 3 x 0.06 / 6 = 3 %; Fv was not identifiable: its generic range
    got = changes("--plant", str(fitted))["uncertainty"]
    assert _same_ranges(got, {"M": (1 / 1.03, 1.03), "Fv": (1 / 3, 1.5)})
    got = changes("--plant", str(fitted), "--fit-sigmas", "1", "--fit-floor", "0.02")
    assert got["uncertainty"]["M"] == pytest.approx((1 / 1.02, 1.02))
    got = changes("--plant", str(fitted), "--uncertainty", str(tmp_path / "u.json"))
    assert sorted(got["uncertainty"]) == ["Fv", "M", "V10"]  # merged over the fit's set
    out = tmp_path / "out"
    for argv, needle in (
        (["--plant", str(hand), "--plant-uncertainty", "fit"], "needs a --plant file with"),
        (["--fit-sigmas", "2"], "--fit-sigmas needs"),
        (["--plant", str(fitted), "--nominal", "--fit-floor", "0"], "--fit-floor"),
    ):
        assert main(["autotune", "--controllers", "pid", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_ensemble_loss_is_the_risk_of_separate_runs():
    ens = draw_ensemble(3, seed=5)
    space = make_space("pid", ["yd3"], band=10.0)
    p = Problem(
        space,
        ["yd3"],
        make_layout(1, 1, 0),
        duration=0.3,
        substeps=1,
        ensemble=ens,
        risk_measure="mean",
    )
    theta = p.thesis_theta() + 0.2
    loss, _, rmse = p.value_and_grad(jnp.asarray(theta), 0.0)
    g = thesis_gains("pid", "yd3")._replace(
        **{f: float(np.exp(v)) for f, v in zip(space.fields, theta[0], strict=True)}
    )
    ref, y0 = reference_arrays("yd3", duration=0.3)
    runs = []
    for e in range(3):
        nominal = nominal_plant()
        prm = nominal.replace(
            **{f: float(getattr(nominal, f) * ens.factors[f][e]) for f in ens.factors}
        )
        # one run at a time: test_heldout_table_is_separate_runs_through_the_search_program's
        # program (the same call), not one of its own
        runs.append(float(tracking_rmse("pid", g, ref, y0, prm, substeps=1)))
    assert float(rmse[0]) == pytest.approx(np.mean(runs), rel=1e-10)
    assert float(loss[0]) == pytest.approx(np.mean(runs) / p.thesis_rmse[0], rel=1e-10)


SHARDED = """
import json
import jax
import numpy as np
jax.config.update("jax_enable_x64", True)
from tuning import make_space
from tuning.objective import Problem, make_layout
from tuning.robust import draw_ensemble
ens = draw_ensemble(4, seed=5)  # 2 plants per device
assert ens.mesh is not None and ens.mesh.devices.size == 2
assert len(ens.params.M.sharding.device_set) == 2 and not ens.params.M.is_fully_replicated
p = Problem(make_space("pid", ["yd2"], band=10.0), ["yd2"], make_layout(1, 2, 0), duration=0.3,
            substeps=1, grad_method="forward", ensemble=ens, risk_measure="cvar", alpha=0.5)
theta = np.vstack([p.thesis_theta(), p.thesis_theta() + 0.2])
sharded = p.value_and_grad(theta, 0.3)  # smoothed: no saturation, a non-zero gradient
assert all(x.is_fully_replicated for x in sharded)
whole = jax.tree.map(lambda x: jax.numpy.asarray(np.asarray(x)), ens.params)  # uncommitted
# the same plants on one device:
single = p.value_and_grad(theta, 0.3, (*p.data[:2], whole, *p.data[3:]))
print(json.dumps([[np.asarray(x).tolist() for x in r] for r in (sharded, single)]))
"""


def test_sharded_ensemble_gives_the_losses_of_an_unsharded_one():
    # Two CPU devices in a subprocess: the plants split 2 + 2; CVaR_0.5 (the worst two of four)
    # needs plants of both devices. Loss, gradient and RMSE equal the one-device computation.
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    flags = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0"
    # LLVM -O0: a third less compile time. Merged, not replaced: the compiled-loop option of
    # tests/conftest.py stays on.
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip())
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(  # the timeout only detects a hang (a loaded 2-core CI machine is slow)
        [sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0, out.stderr[-3000:]
    sharded, single = json.loads(out.stdout.strip().splitlines()[-1])
    for a, b in zip(sharded, single, strict=True):
        np.testing.assert_allclose(np.array(a), np.array(b), rtol=1e-13, atol=0)
    assert np.all(np.isfinite(np.array(sharded[1]))) and np.any(np.array(sharded[1]) != 0)


def test_heldout_table_is_separate_runs_through_the_search_program():
    """The held-out report's rows equal one simulation at a time (nominal plant and each
    held-out plant), its plants fed to the search's forward metrics program in chunks of the
    tuning ensemble's size (2: the held-out 3 plants take two chunks, the last padded), and it
    builds no program the search did not."""
    import dataclasses

    from pneujax import programs
    from pneujax import reference_arrays as refs_of
    from tuning.objective import search_evaluator
    from tuning.presets import preset
    from tuning.robust import heldout_table

    trajs, nominal = ("yd3", "yd1"), nominal_plant()
    cfg = dataclasses.replace(preset("pid"), ensemble=2, duration=0.3, tune_duration=None,
                              substeps=1)  # fmt: skip
    ens = draw_ensemble(2, cfg.ensemble_seed, cfg.uncertainty, nominal)
    space = make_space("pid", trajs, cfg.band)
    Problem.from_config(space, trajs, make_layout(2, 1, 0), cfg, nominal, ens)  # builds it
    held = draw_ensemble(3, seed=11, ranges=cfg.uncertainty, nominal=nominal)
    g = thesis_gains("pid", "yd1")
    sets = {
        "thesis": {t: thesis_gains("pid", t) for t in trajs},
        "x": {"yd1": g._replace(kp=g.kp * 1.5)},
    }
    with programs.recording() as rec:
        rows = heldout_table("pid", sets, trajs, held, nominal, substeps=1, duration=0.3,
                             evaluator=search_evaluator("pid", trajs, cfg))  # fmt: skip
    assert rec.records == []
    assert [(r["trajectory"], r["gains"]) for r in rows] == [
        ("yd3", "thesis"), ("yd1", "thesis"), ("yd1", "x")
    ]  # fmt: skip
    for row in rows:
        gains = sets[row["gains"]][row["trajectory"]]
        ref, y0 = refs_of(row["trajectory"], duration=0.3)

        def one(prm, gains=gains, ref=ref, y0=y0):
            return float(tracking_rmse("pid", gains, ref, y0, prm, substeps=1))

        r = [
            one(
                nominal.replace(
                    **{f: float(np.asarray(getattr(held.params, f))[e]) for f in held.factors}
                )
            )  # fmt: skip
            for e in range(held.n)
        ]
        np.testing.assert_allclose(row["nominal"], one(nominal), rtol=1e-12)
        np.testing.assert_allclose(row["mean"], np.mean(r), rtol=1e-12)
        np.testing.assert_allclose(row["p90"], np.percentile(r, 90), rtol=1e-12)
        np.testing.assert_allclose(row["worst"], max(r), rtol=1e-12)
