"""``pneujax check-bench``: a log from a plant 20 % off in ``M`` and ``Fc`` is flagged (exit 1,
one clear line), a log from the plant itself (other sensor-noise draws) is not (exit 0); bad
input is exit 2. Logs of 3 s of the NPID on yd1 with the thesis' gains, on the test bed."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from pneujax import PlantParams, simulate
from pneujax.cli import main
from pneujax.controllers import reference_gains
from pneujax.export._verify import measured_inputs
from pneujax.gains_io import gains_document
from pneujax.logs import Log, save_log
from pneujax.plant_io import save_plant

DURATION = 3.0


def _log(path, truth, seed, pressures=True):
    key = jax.random.PRNGKey(seed)
    res = simulate("npid", reference_gains("npid", "yd1"), "yd1", truth, duration=DURATION,
                   key=key)  # fmt: skip
    m = measured_inputs(res, truth, key)
    p = (m[:, 1], m[:, 2]) if pressures else (None, None)
    save_log(path, Log.from_arrays(np.asarray(res.t), np.asarray(res.u), m[:, 0], *p))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    plant = PlantParams.test_bed()
    save_plant(d / "params.json", plant)
    off = plant.replace(M=plant.M * 1.2, Fc=plant.Fc * 1.2)
    return {
        "plant": d / "params.json",
        "self": _log(d / "self.csv", plant, 11),
        "off": _log(d / "off.csv", off, 11),
        "nop": _log(d / "nop.csv", plant, 11, pressures=False),
    }


def _run(files, log, *extra):
    return main(["check-bench", "--plant", str(files["plant"]), "--log", str(files[log]),
                 "--controller", "npid", "--trajectory", "yd1", *extra])  # fmt: skip


def test_plant_20_percent_off_is_flagged(files, capsys):
    assert _run(files, "off") == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("the plant no longer explains the bench: prediction error")
    assert any("one-step position prediction error" in line for line in out)


def test_the_plant_itself_is_not_flagged(files, capsys):
    assert _run(files, "self") == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "the plant explains the bench"


def test_threshold_is_configurable(files, capsys):
    assert _run(files, "off", "--max-prediction-ratio", "1000", "--max-rmse-ratio", "1000") == 0
    assert _run(files, "self", "--max-rmse-ratio", "1.0", "--max-prediction-ratio", "0.5") == 1


@pytest.mark.parametrize(
    "log, extra, message",
    [
        ("nop", [], "needs the columns p1 and p2"),
        ("self", ["--trajectory", "yd9"], "unknown trajectory 'yd9'"),
        ("self", ["--gains", "PIDFILE"], "no gains for 'npid'"),
    ],
)
def test_bad_input_exit_2(files, tmp_path, capsys, log, extra, message):
    pid = tmp_path / "pid.json"
    pid.write_text(json.dumps(gains_document(
        {"pid": {"per_trajectory": {"yd1": reference_gains("pid", "yd1")}}})))  # fmt: skip
    extra = [str(pid) if a == "PIDFILE" else a for a in extra]
    argv = ["check-bench", "--plant", str(files["plant"]), "--log", str(files[log]),
            "--controller", "npid", *extra]  # fmt: skip
    if "--trajectory" not in extra:
        argv += ["--trajectory", "yd1"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
