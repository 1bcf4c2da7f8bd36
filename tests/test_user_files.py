"""A user's own files end to end, plots on: ``--trajectory-file`` in ``autotune`` and
``simulate``, ``--plant`` (and ``--preset``) in all three commands, ``pneujax fit`` on
tests/test_fit.py's generated log; and the plots' ensemble band against a loop over the plants.

Runs are short (0.3-1.2 s, one gradient step, two-plant ensembles): compilation dominates.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import pneujax as pj
from pneujax import programs
from pneujax.cli import main
from pneujax.logs import save_log
from pneujax.references import REFERENCES
from tuning.product import PROGRAM_BUDGET


@pytest.fixture(autouse=True)
def _no_compile_cache_in_home(monkeypatch):
    """The CLI turns on JAX's persistent cache in ~/.cache; tests must not write there."""
    monkeypatch.setenv("PNEUJAX_NO_COMPILE_CACHE", "1")


@pytest.fixture
def wave(tmp_path):
    """A 0.6 s trajectory file of the user's, named ``wave``."""
    path = tmp_path / "wave.csv"
    t = np.linspace(0.0, 0.6, 61)
    path.write_text("t,y_d\n" + "".join(f"{a},{0.3 + 0.05 * np.sin(6.0 * a)}\n" for a in t))
    return path


@pytest.fixture
def bench(tmp_path):
    """A plant file: the test bed, 20 % heavier."""
    path = tmp_path / "bench.json"
    pj.PlantParams.test_bed(M=7.0).save(path)
    return path


def _registry_untouched():
    assert set(REFERENCES) == set(pj.THESIS_TRAJECTORIES)


def test_autotune_robust_with_trajectory_and_plant_files_writes_gains_and_plots(
    tmp_path, wave, bench, capsys
):
    out = tmp_path / "tune"
    argv = ["autotune", "--controllers", "pid", "--trajectory-file", str(wave), "--plant",
            str(bench), "--method", "gradient", "--steps", "1", "--starts", "1", "--duration",
            "0.3", "--ensemble", "2", "--heldout", "2", "--validation", "3",
            "--out", str(out)]  # fmt: skip
    with programs.recording() as rec:
        assert main(argv) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    _registry_untouched()
    # The program budget (issue 22): every program the robust run of one controller uses,
    # built here or by an earlier test of this process, is within tuning.PROGRAM_BUDGET; the
    # run's programs.json and its printed line count what it built.
    assert len(rec.used) <= PROGRAM_BUDGET, sorted(name for name, _ in rec.used)
    record = json.loads((out / "programs.json").read_text())
    assert record["n_programs"] == len(rec.records) == len(record["programs"])
    assert f"compiled {len(rec.records)} program" in printed
    names = {p.name for p in out.iterdir()}
    assert {"gains.json", "rmse.md", "tracking_pid.png", "loss_curves.png"} <= names
    assert {"pareto.md", "pareto.csv", "pareto.png"} <= names
    # The front's pick is what gains.json holds: its nominal RMSE in pareto.csv (the validation
    # evaluation) equals the held-out report's for the "pick (gains.json)" row (another path).
    import csv

    front = list(csv.DictReader(open(out / "pareto.csv")))
    # thesis, w=1, three segment points, and the constrained search (the default front)
    assert [r["gains"] for r in front][:2] == ["thesis", "w=1"] and len(front) == 6
    assert front[-1]["gains"] == "constrained"
    assert (out / "checkpoint" / "pid_constrained.npz").is_file()
    (picked,) = [r for r in front if r["pick"] in ("pick", "flag")]
    held = list(csv.DictReader(open(out / "robust_heldout.csv")))
    (row,) = [r for r in held if r["gains"] == "pick (gains.json)"]
    assert float(row["nominal"]) * 1e3 == pytest.approx(float(picked["nominal_mm"]), rel=1e-5)
    assert pj.gains_io.load_gains(out / "gains.json", "pid", "wave").kp > 0
    rmse_md = (out / "rmse.md").read_text()
    # The header says what the columns are and names the plant.
    assert "CVaR_0.75 of the RMSE over the 2-plant tuning ensemble" in rmse_md
    assert f"plant file {bench}" in rmse_md
    assert f"nominal plant (plant file {bench})" in (out / "robust_heldout.md").read_text()


def test_autotune_nominal_default_preset_is_the_test_bed(tmp_path, wave, capsys):
    out = tmp_path / "tune"
    # The default method on one 0.3 s trajectory, as tests/test_cli_autotune.py's DEFAULT_METHOD
    # runs it: the same programs (cache hits).
    argv = ["autotune", "--controllers", "pid", "--trajectory-file", str(wave), "--nominal",
            "--steps", "1", "--duration", "0.3", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    _registry_untouched()
    assert (out / "tracking_pid.png").stat().st_size > 0
    head = (out / "rmse.md").read_text().splitlines()[0]
    assert "the nominal plant, preset test-bed (PlantParams.test_bed())" in head
    # The start column is yd1's thesis gains on the test bed (the tuner's "before").
    row = next(ln for ln in (out / "rmse.md").read_text().splitlines() if "| wave |" in ln)
    ref = pj.Reference.from_csv(wave, dt=pj.TS)
    want = pj.simulate(
        "pid", pj.thesis_gains("pid", "yd1"), ref, pj.PlantParams.test_bed(), duration=0.3
    )
    assert float(row.split("|")[3]) == pytest.approx(float(want.rmse) * 1e3, abs=2e-3)


def test_simulate_trajectory_file_with_thesis_gains_and_plots(tmp_path, wave, bench, capsys):
    out = tmp_path / "sim"
    argv = ["simulate", "--trajectory-file", str(wave), "--plant", str(bench), "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    _registry_untouched()
    text = (out / "rmse.md").read_text()
    assert "yd1's for wave" in text and f"plant file {bench}" in text
    for kind in ("tracking", "error", "u", "pressures"):
        assert (out / f"wave_{kind}.png").stat().st_size > 0
    row = next(ln for ln in text.splitlines() if ln.startswith("| wave |"))
    ref = pj.Reference.from_csv(wave, dt=pj.TS)
    want = pj.simulate("pid", pj.thesis_gains("pid", "yd1"), ref, pj.PlantParams.test_bed(M=7.0))
    assert float(row.split("|")[2]) == pytest.approx(float(want.rmse) * 1e3, abs=1e-3)


def test_fit_on_a_log_then_simulate_on_the_fitted_plant(tmp_path, capsys):
    # tests/test_fit.py's log and fields (one log length, four fields): the fit's programs are
    # those of that file's fits (cache hits), not a shape of their own.
    from test_fit import closed_loop_log

    save_log(tmp_path / "log.csv", closed_loop_log(pj.PlantParams(M=6.5, Fv=200.0)))
    fit_out = tmp_path / "fit"
    argv = [
        "fit",
        str(tmp_path / "log.csv"),
        "--fit",
        "M,Fv,c_valve,u_max",
        "--preset",
        "thesis",
        "--max-steps",
        "5",
        "--noise",
        "y=1e-6,p1=100,p2=100",
        "--out",
        str(fit_out),
    ]
    assert main(argv) == 0, capsys.readouterr().err
    summary = (fit_out / "summary.md").read_text()
    assert "Start values and fields not fitted: preset thesis (PlantParams())." in summary
    assert (fit_out / "fit.png").stat().st_size > 0
    meta = json.loads((fit_out / "params.json").read_text())["meta"]
    assert meta["status"] in ("successful", "max_steps")
    assert meta["start_plant"] == "preset thesis (PlantParams())"
    sim_out = tmp_path / "sim"
    argv = ["simulate", "--trajectories", "yd3", "--duration", "0.3",
            "--plant", str(fit_out / "params.json"), "--out", str(sim_out)]  # fmt: skip
    assert main(argv) == 0
    assert (sim_out / "yd3_tracking.png").stat().st_size > 0


def test_a_failing_call_leaves_the_registry_as_it_was(tmp_path, wave, capsys):
    # Exit 2 after the file was registered (--gains-mode shared needs a gains file).
    argv = ["simulate", "--trajectory-file", str(wave), "--gains-mode", "shared", "--out",
            str(tmp_path / "o")]  # fmt: skip
    assert main(argv) == 2
    _registry_untouched()


def test_ensemble_band_equals_a_loop_over_the_plants():
    from pneujax.cli.plots import tracking_runs
    from tuning.robust import draw_ensemble

    nominal = pj.PlantParams.test_bed()
    ens = draw_ensemble(3, seed=5, nominal=nominal)
    gains = pj.thesis_gains("npid", "yd3")
    nom, err = tracking_runs("npid", gains, "yd3", nominal, ens, duration=0.3)
    assert err.shape == (3, nom.t.shape[0])
    np.testing.assert_allclose(
        nom.rmse, pj.simulate("npid", gains, "yd3", nominal, duration=0.3).rmse, rtol=1e-12
    )
    for i in range(3):
        plant_i = nominal.replace(
            **{f: float(getattr(nominal, f)) * float(x[i]) for f, x in ens.factors.items()}
        )
        one = pj.simulate("npid", gains, "yd3", plant_i, duration=0.3)
        np.testing.assert_allclose(err[i], np.asarray(one.error), rtol=1e-9, atol=1e-12)
    # A batched PlantParams gives the same band as the Ensemble.
    _, err2 = tracking_runs("npid", gains, "yd3", nominal, ens.params, duration=0.3)
    np.testing.assert_array_equal(err, err2)
