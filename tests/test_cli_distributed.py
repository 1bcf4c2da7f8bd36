"""``pneujax simulate --grid`` over several processes (jax.distributed, CPU collectives).

Two local CPU processes, one device each, evaluate a small grid; process 0's ``rmse.npz`` equals
a one-process run bit for bit (every simulation is computed alone, on a device batch of the same
layout). Bad flags exit with 2 and one line, write nothing and never hang (timeouts).
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pneujax import PlantParams
from pneujax.cli import main
from pneujax.cli.distributed import detect_cluster

ROOT = Path(__file__).resolve().parents[1]
GRID = [
    "simulate",
    "--controller",
    "pid",
    "--trajectories",
    "yd1,yd2",
    "--duration",
    "0.2",
    "--grid",
    "kp=50:150:3",
    "--grid",
    "ki=0.1:1:2",
    "--no-plots",
    "--chunk-size",
    "4",  # 6 points: two chunks, the last one padded
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(argv, xla_flags=""):
    """Start ``python -m pneujax.cli argv`` with one CPU device (returns the Popen)."""
    flags = f"--xla_force_host_platform_device_count=1 {xla_flags}".strip()
    env = dict(os.environ, XLA_FLAGS=flags)
    return subprocess.Popen(
        [sys.executable, "-m", "pneujax.cli", *argv],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc, timeout=100):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"process hung: {err[-2000:]}")
    return proc.returncode, out, err


def error_lines(err: str) -> list[str]:
    # Gloo / absl may log progress lines; the command's own error is the "pneujax" line.
    return [line for line in err.splitlines() if line.startswith("pneujax simulate:")]


def test_two_processes_equal_one_process_bitwise(tmp_path, capsys):
    port = free_port()
    dist = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--init-timeout", "60"]
    out2 = tmp_path / "two"
    procs = [cli([*GRID, "--out", str(out2), *dist, "--process-id", str(i)]) for i in (0, 1)]
    # An unreachable coordinator (nobody listens on this port): exit 2 after --init-timeout.
    lonely = tmp_path / "lonely"
    bad = cli(
        [*GRID, "--out", str(lonely), "--coordinator", f"127.0.0.1:{free_port()}"]
        + ["--num-processes", "2", "--process-id", "1", "--init-timeout", "3"]
    )
    out1 = tmp_path / "one"
    assert main([*GRID, "--out", str(out1)]) == 0  # the reference, in this process
    capsys.readouterr()
    results = [finish(p) for p in procs]
    for code, _, err in results:
        assert code == 0, err[-2000:]
    own = [[x for x in out.splitlines() if not x.startswith("[Gloo]")] for _, out, _ in results]
    assert own[0][-1].startswith("wrote") and own[1] == []  # only process 0 writes
    a, b = np.load(out2 / "rmse.npz"), np.load(out1 / "rmse.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        if k == "wall_s":  # the run's wall time: a measurement, not a result
            assert a[k].dtype == b[k].dtype and float(a[k]) > 0
            continue
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k
    assert bool(a["done"].all()) and np.isfinite(a["rmse"]).all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one", "two"]  # no staging left
    code, out, err = finish(bad, timeout=60)
    assert code == 2 and out == "", err
    lines = error_lines(err)
    assert len(lines) == 1 and "multi-process start-up failed" in lines[0], err
    assert not lonely.exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--num-processes", "2", "--process-id", "2", "--coordinator", "h:1"], "0..1"),
        (["--num-processes", "2", "--process-id", "0"], "missing --coordinator"),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
        (["--coordinator", "h:99999", "--num-processes", "2", "--process-id", "0"], "1..65535"),
    ],
)
@pytest.mark.parametrize("command", ["simulate", "autotune"])
def test_bad_flags_exit_2_one_line_nothing_written(tmp_path, capsys, extra, message, command):
    out = tmp_path / "x"
    assert main([*(GRID if command == "simulate" else TUNE), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and message in err, err
    assert list(tmp_path.iterdir()) == []


def test_flags_need_grid(tmp_path, capsys):
    argv = ["simulate", "--out", str(tmp_path / "x"), "--coordinator", "h:1"]
    argv += ["--num-processes", "2", "--process-id", "0"]
    assert main(argv) == 2
    assert "need --grid" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_cluster_detection():
    slurm = {
        "SLURM_JOB_ID": "7",
        "SLURM_STEP_NODELIST": "node[1-2]",
        "SLURM_NTASKS": "2",
        "SLURM_PROCID": "0",
        "SLURM_LOCALID": "0",
    }
    assert detect_cluster(slurm) == "SLURM"
    assert detect_cluster(dict(slurm, SLURM_NTASKS="1")) is None  # one task: no cluster run
    assert detect_cluster({"SLURM_JOB_ID": "7"}) is None  # an allocation, not a job step
    ompi = {"OMPI_MCA_orte_hnp_uri": "1;tcp://10.0.0.1:1", "OMPI_COMM_WORLD_SIZE": "4"}
    assert detect_cluster(ompi) == "Open MPI"
    assert detect_cluster({}) is None


# ----------------------------------------------------------------------------- autotune

TUNE = [
    "autotune",
    "--controllers",
    "pid",
    "--trajectories",
    "yd3",
    "--duration",
    "0.3",
    "--steps",
    "1",
    "--starts",
    "1",
    "--method",
    "gradient",
    "--ensemble",
    "2",  # one plant per process
    "--heldout",
    "2",
    "--validation",
    "3",
    "--constraint-weight",
    "0",  # no constrained search: what is checked is the equality of 1 and 2 processes
    "--time-budget",
    "3600",  # never reached, but every step's stop decision is then broadcast
    "--budget-caps-only",  # the counts end the run, so 1 and 2 processes take the same steps
    "--no-plots",
]
"""The robust run of the pid-cli group's shapes (tests/conftest.py: PID, y_d3, 0.3 s, 1 start,
2 plants; test_product.py, test_budget.py): the one-process reference, run in the pytest
process, builds no program of its own there."""


def test_robust_autotune_two_processes_equal_one_process(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PNEUJAX_NO_COMPILE_CACHE", "1")  # the children inherit it
    plant = tmp_path / "bench.json"
    PlantParams.test_bed(M=7.0).save(plant)  # the pid-cli group's plant file
    tune = [*TUNE, "--plant", str(plant)]

    def start(out, *extra):  # XLA at the suite's level: the children inherit its environment
        return cli([*tune, "--out", str(out), *extra])

    def dist(port, i):
        return ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", i]

    port, port_bad = free_port(), free_port()
    two, one = tmp_path / "two", tmp_path / "one"
    # Process 0 cannot write its output folder, process 1 could: both exit 2, neither hangs.
    # They run first, alone: five processes compiling at once on a 2-core CI machine made the
    # hang detection (a timeout, not a measurement) fire.
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    outs = [blocker / "sub", tmp_path / "never"]
    refused = [start(outs[i], *dist(port_bad, str(i))) for i in (0, 1)]
    refusals = [finish(p, timeout=600) for p in refused]
    for code, _, err in refusals:
        lines = [x for x in err.splitlines() if x.startswith("pneujax autotune:")]
        assert code == 2 and len(lines) == 1, err[-2000:]
    assert "cannot write output folder" in refusals[0][2]
    assert "process 0 refused the input" in refusals[1][2]
    procs = [start(two, *dist(port, str(i))) for i in (0, 1)]
    # The reference: one process, one device (the ensemble is not sharded), here, while the
    # two compile: its programs are the pid-cli group's, built already in this process.
    assert main([*tune, "--out", str(one)]) == 0, capsys.readouterr().err[-2000:]
    results = [finish(p, timeout=900) for p in procs]
    for code, _, err in results:
        assert code == 0, err[-2000:]
    own = [[x for x in out.splitlines() if not x.startswith("[Gloo]")] for _, out, _ in results]
    assert own[0][-1].startswith("tuned pid") and own[1] == []  # only process 0 prints
    assert not [x for x in results[1][2].splitlines() if x.startswith(("pneujax", "[pid]"))]
    for name in ("gains.json", "rmse.csv", "robust_heldout.csv"):
        assert (two / name).read_bytes() == (one / name).read_bytes(), name
    h2, h1 = (json.loads((d / "history_pid.json").read_text()) for d in (two, one))
    assert h2["steps_done"] == h1["steps_done"] == 1
    for r2, r1 in zip(h2["history"], h1["history"], strict=True):
        assert (r2["loss"], r2["best"]) == (r1["loss"], r1["best"])  # bitwise (JSON repr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.json", "file", "one", "two"]


def test_autotune_ensemble_must_split_over_the_devices_of_a_multiprocess_run(
    tmp_path, capsys, monkeypatch
):
    import jax

    monkeypatch.setattr(jax, "process_count", lambda: 2)  # as if 2 processes x 2 devices
    monkeypatch.setattr(jax, "devices", lambda: ["d0", "d1", "d2", "d3"])
    for flag, n, near in (("--ensemble", "6", "e.g. 4 or 8"), ("--heldout", "2", "e.g. 4)")):
        argv = [*TUNE, "--ensemble", "4", flag, n, "--out", str(tmp_path / "x")]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and f"{flag} {n}:" in err and near in err, err
        assert "4 devices of 2 processes" in err
    assert list(tmp_path.iterdir()) == []


def test_the_command_leaves_the_cluster_before_it_exits_past_background_builds(monkeypatch):
    # pneujax.cli.main ends the process with os._exit while builds a budget gave up on still
    # run; in a jax.distributed run it must first leave the cluster, or the other processes'
    # shutdown barrier waits for this one's heartbeat until it times out (exit 250).
    import jax

    import pneujax.cli as cli
    from pneujax import programs

    calls = []

    def fake_exit(code):
        calls.append(("exit", code))
        raise SystemExit(code)

    monkeypatch.setattr(cli, "_main", lambda argv, age: 0)
    monkeypatch.setattr(programs, "background_alive", lambda: True)
    monkeypatch.setattr(jax.distributed, "shutdown", lambda: calls.append("shutdown"))
    monkeypatch.setattr(os, "_exit", fake_exit)
    with pytest.raises(SystemExit):
        cli.main()
    assert calls == ["shutdown", ("exit", 0)]
