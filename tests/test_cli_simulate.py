"""``pneujax simulate``: RMSE table and plots, gains files, grids, bad input, interrupts."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pneujax as pj
from pneujax.cli import main
from pneujax.gains_io import gains_document

DUR = "0.2"
ROOT = Path(__file__).resolve().parents[1]


def rmse_mm(controller, gains, traj, params=None):
    """RMSE (mm) on ``params``, by default the commands' default plant (``--preset test-bed``)."""
    params = pj.PlantParams.test_bed() if params is None else params
    return 1e3 * float(pj.simulate(controller, gains, traj, params, duration=float(DUR)).rmse)


def test_thesis_gains_table_and_plots(tmp_path, capsys):
    out = tmp_path / "sim"
    code = main(["simulate", "--trajectories", "yd1,yd6", "--duration", DUR, "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "thesis Table 5.4, experiment [mm]" in text and "thesis Table 5.1" in text
    for t in ("yd1", "yd6"):
        row = next(line for line in text.splitlines() if line.startswith(f"| {t} |"))
        cells = [c.strip() for c in row.split("|")[1:-1]]
        assert float(cells[1]) == pytest.approx(
            rmse_mm("pid", pj.thesis_gains("pid", t), t), abs=1e-3
        )
        assert float(cells[2]) == pj.THESIS_RMSE_MM["pid"][t]
        for kind in ("tracking", "error", "u", "pressures"):
            png = out / f"{t}_{kind}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "rmse.md").read_text() in text
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # staging removed


def test_gains_json_shared_and_per_trajectory(tmp_path, capsys):
    per = {t: pj.thesis_gains("pid", t)._replace(kp=40.0 + i) for i, t in enumerate(["yd2", "yd3"])}
    shared = pj.thesis_gains("pid", "yd1")._replace(kp=90.0, ki=1.0)
    path = tmp_path / "gains.json"
    doc = gains_document({"pid": {"per_trajectory": per, "shared": shared}})
    path.write_text(json.dumps(doc))
    for mode in ("per_trajectory", "shared"):
        out = tmp_path / mode
        argv = [
            "simulate",
            "--gains",
            str(path),
            "--gains-mode",
            mode,
            "--trajectories",
            "yd2,yd3",
            "--duration",
            DUR,
            "--no-plots",
            "--out",
            str(out),
        ]
        assert main(argv) == 0
        rows = (out / "rmse.csv").read_text().splitlines()
        assert rows[0].startswith("trajectory,rmse_sim_mm,rmse_thesis_table_5_4_mm,ok,kp")
        for row in rows[1:]:
            t, e = row.split(",")[:2]
            g = per[t] if mode == "per_trajectory" else shared
            assert float(e) == pytest.approx(rmse_mm("pid", g, t), rel=1e-5)
    capsys.readouterr()


def test_integrator_flag_selects_the_integrator(tmp_path, capsys):
    out = tmp_path / "sim"
    argv = ["simulate", "--trajectories", "yd1", "--duration", DUR, "--no-plots"]
    assert main([*argv, "--integrator", "rk4", "--substeps", "16", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "; RK4, 16 substeps;" in text
    row = next(line for line in text.splitlines() if line.startswith("| yd1 |"))
    g, plant = pj.thesis_gains("pid", "yd1"), pj.PlantParams.test_bed()
    rk4 = pj.simulate("pid", g, "yd1", plant, duration=float(DUR), substeps=16, integrator="rk4")
    assert float(row.split("|")[2]) == pytest.approx(1e3 * float(rk4.rmse), abs=1e-3)
    with pytest.raises(SystemExit) as exc:  # argparse: exit code 2, before any output
        main([*argv, "--integrator", "euler", "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2 and "invalid choice: 'euler'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


BAD = [
    ["--grid", "kx=1:2:3"],
    ["--grid", "kp=3:1:4"],
    ["--grid", "kp=1:1:4"],
    ["--grid", "kp=1:2:0"],
    ["--grid", "kp=1:2:-2"],
    ["--grid", "kp=one:2:3"],
    ["--grid", "kp=1:2:x"],
    ["--grid", "kp=0:2:3:log"],
    ["--grid", "kp=1:2:3:cubic"],
    ["--grid", "kp=1:2"],
    ["--grid", "kp=1:2:3", "--grid", "kp=4:5:2"],
    ["--grid", "kp=1:2:3", "--grid", "ki=1:2:2", "--heatmap", "kp,kd"],
    ["--grid", "kp=1:2:3", "--heatmap", "kp"],
    ["--heatmap", "kp,ki"],
    ["--trajectories", "yd9"],
    ["--gains", "no/such/file.json"],
    ["--gains-mode", "shared"],
    ["--grid", "kp=1:2:3", "--memory-budget", "1e-5"],
]


@pytest.mark.parametrize("extra", BAD, ids=[" ".join(b) for b in BAD])
def test_bad_input_exit_2_one_line_no_output(tmp_path, capsys, extra):
    out = tmp_path / "results" / "sim"
    code = main(["simulate", "--duration", DUR, "--out", str(out), *extra])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("pneujax simulate: error:"), err
    assert "Traceback" not in err
    assert not out.exists()
    parent = out.parent
    assert not parent.exists() or not any(parent.iterdir())


def test_grid_writes_npz_csv_heatmaps(tmp_path, capsys):
    out = tmp_path / "grid"
    argv = [
        "simulate",
        "--trajectories",
        "yd1,yd5",
        "--duration",
        DUR,
        "--out",
        str(out),
        "--grid",
        "kp=20:300:3:log",
        "--grid",
        "ki=0.1:1:2",
        "--grid",
        "kd=0.05:0.2:2",
    ]
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert "best RMSE" in cap.out and "mean normalised" in cap.out
    assert "points/s" in cap.err
    z = np.load(out / "rmse.npz")
    assert z["rmse"].shape == (12, 2) and z["done"].all() and list(z["shape"]) == [3, 2, 2]
    assert list(z["gain_names"]) == ["kp", "ki", "kd"] and str(z["dtype"]) == "float64"
    i = 7  # kp index 1, ki index 1, kd index 1
    g = pj.thesis_gains("pid", "yd5")._replace(
        kp=z["axis_kp"][1], ki=z["axis_ki"][1], kd=z["axis_kd"][1]
    )
    assert z["gain_kp"][i] == z["axis_kp"][1] and z["gain_kd"][i] == z["axis_kd"][1]
    assert 1e3 * z["rmse"][i, 1] == pytest.approx(rmse_mm("pid", g, "yd5"), rel=1e-10)
    rows = (out / "rmse.csv").read_text().splitlines()
    assert rows[0] == "point,kp,ki,kd,trajectory,rmse_mm,done" and len(rows) == 1 + 24
    for name in ("yd1", "yd5", "mean_normalised"):
        assert (out / f"heatmap_{name}.png").read_bytes()[:4] == b"\x89PNG"


def test_interrupted_grid_writes_partial_results(tmp_path, capsys, monkeypatch):
    import pneujax.cli.simulate as cli_sim

    real = cli_sim.progress

    def fake_progress(line):
        real(line)
        if "chunk 1/" in line:
            raise KeyboardInterrupt  # Ctrl-C after the first chunk

    monkeypatch.setattr(cli_sim, "progress", fake_progress)
    out = tmp_path / "grid"
    argv = [
        "simulate",
        "--trajectories",
        "yd1",
        "--duration",
        DUR,
        "--out",
        str(out),
        "--grid",
        "kp=20:300:6:log",
        "--chunk-size",
        "2",
        "--no-plots",
    ]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted: 2/6 points done" in err
    z = np.load(out / "rmse.npz")
    np.testing.assert_array_equal(z["done"], [True, True, False, False, False, False])
    assert str(z["status"]) == "interrupted" and np.isfinite(z["rmse"][:2]).all()
    assert np.isnan(z["rmse"][2:]).all()
    rows = [r.split(",") for r in (out / "rmse.csv").read_text().splitlines()[1:]]
    assert [r[-1] for r in rows] == ["1", "1", "0", "0", "0", "0"]
    assert rows[2][-2] == "" and rows[0][-2] != ""


def test_float32_grid_close_to_float64(tmp_path):
    """--float32 (a subprocess: main() switches x64 off for the whole process)."""
    from pneujax.grid import evaluate_grid, grid_points

    spec = "kp=20:300:3:log"
    ref = evaluate_grid("pid", grid_points([spec], "pid"), ["yd1", "yd3"], duration=float(DUR),
                       params=pj.PlantParams.test_bed())  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = tmp_path / "g32"
    code = "import sys; from pneujax.cli import main; sys.exit(main(sys.argv[1:]))"
    argv = [
        "simulate",
        "--float32",
        "--trajectories",
        "yd1,yd3",
        "--duration",
        DUR,
        "--grid",
        spec,
        "--no-plots",
        "--out",
        str(out),
    ]
    r = subprocess.run(
        [sys.executable, "-c", code, *argv], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    z = np.load(out / "rmse.npz")
    assert str(z["dtype"]) == "float32"
    np.testing.assert_allclose(z["rmse"], ref.rmse, rtol=1e-3)


def test_plant_file_and_trajectory_file(tmp_path, capsys):
    # --plant: the run uses the file's plant (here the calibrated one, M changed).
    plant = pj.PlantParams.test_bed(M=7.0)
    plant_file = tmp_path / "bench.json"
    plant.save(plant_file)
    out = tmp_path / "sim"
    argv = ["simulate", "--trajectories", "yd1", "--duration", DUR, "--no-plots"]
    assert main([*argv, "--plant", str(plant_file), "--out", str(out)]) == 0
    row = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| yd1 |"))
    got = float(row.split("|")[2])
    want = 1e3 * float(pj.simulate("pid", pj.thesis_gains("pid", "yd1"), "yd1", plant,
                                   duration=float(DUR)).rmse)  # fmt: skip
    default = rmse_mm("pid", pj.thesis_gains("pid", "yd1"), "yd1")
    assert got == pytest.approx(want, abs=1e-3) and abs(want - default) > 1e-3
    # --trajectory-file: a user trajectory (t, y_d), run with shared gains from a gains file.
    traj = tmp_path / "ramp.csv"
    t = np.linspace(0.0, 0.3, 31)
    traj.write_text("t,y_d\n" + "".join(f"{a},{0.3 + 0.2 * a}\n" for a in t))
    gains = tmp_path / "gains.json"
    shared = pj.thesis_gains("pid", "yd1")
    gains.write_text(json.dumps(gains_document({"pid": {"per_trajectory": {}, "shared": shared}})))
    out2 = tmp_path / "sim2"
    code = main(["simulate", "--trajectory-file", str(traj), "--gains", str(gains),
                 "--gains-mode", "shared", "--no-plots", "--out", str(out2)])  # fmt: skip
    assert code == 0
    assert "| ramp |" in (out2 / "rmse.md").read_text()
    # bad input: exit 2, one line, nothing written
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "pneujax-plant/1", "params": {"M": -1}}')
    out3 = tmp_path / "sim3"
    assert main([*argv, "--plant", str(bad), "--out", str(out3)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "M" in err[0] and not out3.exists()
