"""``pneujax autotune`` from the command line: bad input, outputs, resume."""

from __future__ import annotations

import json

import pytest

from pneujax.cli import main
from pneujax.gains_io import load_gains


@pytest.fixture(autouse=True)
def _no_compile_cache_in_home(monkeypatch):
    """The CLI turns on JAX's persistent cache in ~/.cache; tests must not write there."""
    monkeypatch.setenv("PNEUJAX_NO_COMPILE_CACHE", "1")


SMALL = [
    "--controllers",
    "pid",
    "--trajectories",
    "yd3",
    "--steps",
    "2",
    "--starts",
    "1",
    "--duration",
    "0.3",
    "--nominal",  # one plant, gradient descent: the cheap path, and the resumable one
    "--method",
    "gradient",
]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--controllers", "lqr"], "unknown controller 'lqr'"),
        (["--controllers", "pid", "--trajectories", "yd9"], "unknown trajectory 'yd9'"),
        (["--controllers", "pid,pid"], "listed twice"),
    ],
)
def test_bad_names_exit_2_with_one_line_and_no_output(tmp_path, capsys, args, needle):
    out = tmp_path / "out"
    assert main(["autotune", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no staging folder left behind either


@pytest.mark.parametrize(
    "bad", [["--steps", "0"], ["--steps", "-3"], ["--lr", "nan"], ["--starts", "x"]]
)
def test_bad_numbers_are_usage_errors(tmp_path, capsys, bad):
    with pytest.raises(SystemExit) as exc:
        main(["autotune", *SMALL, *bad, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert not (tmp_path / "o").exists()


def test_output_folder_that_cannot_be_written(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["autotune", *SMALL, "--no-plots", "--out", str(blocker / "sub")]) == 2
    assert "cannot write output folder" in capsys.readouterr().err
    assert main(["autotune", *SMALL, "--no-plots", "--out", str(blocker)]) == 2
    assert blocker.read_text() == "not a folder"


DEFAULT_METHOD = ["--trajectories", "yd3", "--duration", "0.3", "--nominal", "--no-plots"]
"""The default method (the presets' hybrid) on a tiny nominal problem: the tests that tune with it
share its compiled programs (one shape per controller: y_d3, 0.3 s, the presets' 2 starts)."""


def test_small_run_writes_loadable_gains_tables_and_plots_then_resumes(
    tmp_path, capsys, monkeypatch
):
    import pneujax.cli.autotune as cli_autotune

    out = tmp_path / "run"
    real = cli_autotune.progress

    def interrupt_at_2(line):  # Ctrl-C right after CMA-ES generation 2 (one per dispatch; the
        real(line)  # gradient phase's 3 steps of this tiny problem are one dispatch)
        if "CMA-ES generation 2/" in line:
            raise KeyboardInterrupt

    monkeypatch.setattr(cli_autotune, "progress", interrupt_at_2)
    args = ["autotune", "--controllers", "pid", "--steps", "3", *DEFAULT_METHOD[:-1]]
    assert main([*args, "--out", str(out)]) == 130  # interrupted: best gains so far, checkpoint
    monkeypatch.setattr(cli_autotune, "progress", real)
    printed = capsys.readouterr().out
    assert "thesis Table 5.4 (experiment)" in printed
    names = {p.name for p in out.iterdir()}
    assert {
        "gains.json",
        "rmse.md",
        "rmse.csv",
        "history_pid.json",
        "loss_curves.png",
        "tracking_pid.png",
        "checkpoint",
    } <= names
    g = load_gains(out / "gains.json", "pid", "yd3")
    shared = load_gains(out / "gains.json", "pid", mode="shared")
    assert g.kp > 0 and shared.kp > 0
    hist = json.loads((out / "history_pid.json").read_text())
    done = hist["steps_done"]  # 2 CMA-ES generations
    assert len(hist["history"]) == done == 2 and hist["history"][-1]["phase"] == "cmaes"
    assert [r["phase_step"] for r in hist["history"]] == [1, 2]
    n_gen = hist["history"][-1]["phase_steps"]
    # Resume continues from the checkpoint of generation 2: the other generations, then the 3
    # gradient steps.
    assert main([*args, "--no-plots", "--resume", "--out", str(out)]) == 0
    hist = json.loads((out / "history_pid.json").read_text())
    assert hist["steps_done"] == n_gen + 3 and len(hist["history"]) == n_gen + 3
    assert [r["phase_step"] for r in hist["history"][:n_gen]] == list(range(1, n_gen + 1))
    assert hist["history"][-1]["phase"] == "gradient" and hist["history"][-1]["phase_step"] == 3
    # Resuming a different problem is refused.
    assert main([*args, "--starts", "3", "--no-plots", "--resume", "--out", str(out)]) == 2


def test_resume_without_checkpoint_writes_nothing(tmp_path, capsys):
    out = tmp_path / "X"
    assert main(["autotune", *SMALL, "--no-plots", "--resume", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "no checkpoint" in err and len(err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # neither X/, X/checkpoint/ nor a staging folder


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", b"\x80\x04K\x01."])
def test_unreadable_checkpoint_is_one_line_and_exit_2(tmp_path, capsys, content):
    out = tmp_path / "run"
    (out / "checkpoint").mkdir(parents=True)
    (out / "checkpoint" / "pid.npz").write_bytes(content)
    assert main(["autotune", *SMALL, "--no-plots", "--resume", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "checkpoint" in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert sorted(p.name for p in out.rglob("*")) == ["checkpoint", "pid.npz"]


def test_compile_cache_goes_to_the_user_cache_folder_and_can_be_turned_off(tmp_path, monkeypatch):
    import argparse

    import jax

    from pneujax.cli.autotune import NO_CACHE_ENV, enable_compile_cache

    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv(NO_CACHE_ENV, raising=False)
    try:
        assert enable_compile_cache(argparse.Namespace(no_compile_cache=True)) is None
        monkeypatch.setenv(NO_CACHE_ENV, "1")
        assert enable_compile_cache(argparse.Namespace(no_compile_cache=False)) is None
        assert jax.config.jax_compilation_cache_dir == before
        monkeypatch.delenv(NO_CACHE_ENV)
        path = enable_compile_cache(argparse.Namespace(no_compile_cache=False))
        assert path == tmp_path / "pneujax" / "jax" and path.is_dir()
        assert jax.config.jax_compilation_cache_dir == str(path)
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_ctrl_c_in_the_default_method_keeps_every_controller_and_resumes_bit_for_bit(
    tmp_path, capsys, monkeypatch
):
    # The default method (the presets' hybrid: SMC random starts, CMA-ES, gradient) on a tiny
    # nominal problem; Ctrl-C in the SMC's CMA-ES phase, after the PID finished.
    import pneujax.cli.autotune as cli_autotune

    small = ["--controllers", "pid,smc", "--steps", "2", *DEFAULT_METHOD]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(["autotune", *small, "--out", str(whole)]) == 0
    real = cli_autotune.progress

    def interrupt(line):
        real(line)
        if line.startswith("[smc] CMA-ES generation 3/"):
            raise KeyboardInterrupt

    monkeypatch.setattr(cli_autotune, "progress", interrupt)
    assert main(["autotune", *small, "--out", str(cut)]) == 130
    monkeypatch.setattr(cli_autotune, "progress", real)
    assert "interrupted by the user" in capsys.readouterr().out
    doc = json.loads((cut / "gains.json").read_text())
    assert {"pid", "smc"} <= set(json.dumps(doc).replace('"', " ").split())  # both written
    hist = json.loads((cut / "history_smc.json").read_text())
    assert hist["status"] == "interrupted" and hist["history"][-1]["phase"] == "cmaes"
    assert main(["autotune", *small, "--resume", "--out", str(cut)]) == 0
    assert (cut / "gains.json").read_bytes() == (whole / "gains.json").read_bytes()


def test_trajectory_file_and_plant_file(tmp_path, capsys):
    import numpy as np

    import pneujax as pj

    traj = tmp_path / "wave.csv"
    t = np.linspace(0.0, 0.5, 51)
    traj.write_text("t,y_d\n" + "".join(f"{a},{0.3 + 0.05 * np.sin(6.0 * a)}\n" for a in t))
    plant = tmp_path / "bench.json"
    pj.PlantParams.test_bed(M=7.0).save(plant)
    out = tmp_path / "o"
    # DEFAULT_METHOD's shapes (a 0.3 s run of one trajectory): the PID's programs are shared.
    argv = ["autotune", "--controllers", "pid", "--steps", "2", "--duration", "0.3", "--no-plots",
            "--trajectory-file", str(traj), "--plant", str(plant), "--nominal"]  # fmt: skip
    assert main([*argv, "--out", str(out)]) == 0
    rows = [ln for ln in (out / "rmse.md").read_text().splitlines() if ln.startswith("| pid |")]
    assert [r.split("|")[2].strip() for r in rows] == ["wave"]  # only the file's trajectory
    doc = json.loads((out / "gains.json").read_text())
    assert "wave" in json.dumps(doc)
    capsys.readouterr()
    # a file whose y_d leaves the stroke: exit 2, one line, nothing written
    traj.write_text("t,y_d\n0,0.3\n0.1,0.9\n")
    out2 = tmp_path / "o2"
    assert main([*argv, "--out", str(out2)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1 and not out2.exists()
