"""Plant files (pneujax-plant/1), logs (CSV t,u,y,p1,p2), trajectory files and the CLI inputs."""

import argparse
import json
import math

import numpy as np
import pytest

import pneujax as pj
from pneujax.cli.common import CLIError
from pneujax.cli.inputs import (
    add_plant_arg,
    add_trajectory_file_arg,
    load_plant_arg,
    load_trajectory_file_arg,
)
from pneujax.logs import Log, estimate_noise, load_log, quantum, save_log
from pneujax.plant_io import FORMAT, load_plant, plant_document, read_plant, save_plant

# ----------------------------------------------------------------------------- plant files


def test_save_load_round_trip_every_field(tmp_path):
    params = pj.PlantParams(M=6.25, Fv=123.5, c_valve=0.71e-8)
    path = save_plant(tmp_path / "p.json", params, stderr={"M": 0.01, "Fv": None}, meta={"a": 1})
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["format"] == FORMAT
    assert sorted(doc["params"]) == sorted(pj.PlantParams._field_names)
    assert doc["stderr"] == {"M": 0.01, "Fv": None} and doc["meta"] == {"a": 1}
    back = load_plant(path)
    for f in pj.PlantParams._field_names:
        assert float(getattr(back, f)) == float(getattr(params, f))
    assert read_plant(path)[1] == {"M": 0.01, "Fv": None}
    assert read_plant(save_plant(tmp_path / "q.json", params))[1] is None  # not fitted
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left


def test_missing_fields_take_defaults(tmp_path):
    (tmp_path / "p.json").write_text(json.dumps({"format": FORMAT, "params": {"M": 7.0}}))
    back = load_plant(tmp_path / "p.json")
    assert float(back.M) == 7.0 and float(back.Fv) == float(pj.PlantParams().Fv)


def test_save_rejects_batched_or_nonfinite(tmp_path):
    with pytest.raises(ValueError, match="PlantParams.M must be a finite scalar"):
        save_plant(tmp_path / "p.json", pj.PlantParams(M=np.array([5.0, 6.0])))
    with pytest.raises(ValueError, match="unknown PlantParams field"):
        plant_document(pj.PlantParams(), stderr={"Mass": 1.0})
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "content, match",
    [
        ("{not json", "cannot read plant file"),
        (json.dumps({"format": "pneujax-gains/1", "params": {}}), "not a pneujax-plant/1 file"),
        (json.dumps({"format": FORMAT}), "'params' must be an object"),
        (json.dumps({"format": FORMAT, "params": {"Mass": 1.0}}), r"unknown .*\['Mass'\]"),
        (json.dumps({"format": FORMAT, "params": {"M": "heavy"}}), "params.M must be a finite"),
        ('{"format": "pneujax-plant/1", "params": {"M": NaN}}', "params.M must be a finite"),
        (json.dumps({"format": FORMAT, "params": {"M": True}}), "params.M must be a finite"),
        (json.dumps({"format": FORMAT, "params": {"M": -1.0}}), "PlantParams.M must be > 0"),
        (json.dumps({"format": FORMAT, "params": {}, "stderr": {"X": 1}}), r"\['X'\] in 'stderr'"),
        (json.dumps({"format": FORMAT, "params": {}, "stderr": {"M": -1}}), "stderr.M must be"),
        (json.dumps({"format": FORMAT, "params": {}, "stderr": {"M": "a"}}), "stderr.M must be"),
    ],
)
def test_load_plant_errors_name_file_and_value(tmp_path, content, match):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=match) as err:
        load_plant(path)
    assert "bad.json" in str(err.value) and "\n" not in str(err.value)


def test_load_plant_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read plant file"):
        load_plant(tmp_path / "absent.json")


# ----------------------------------------------------------------------------- logs


def _csv(path, header, rows):
    path.write_text(header + "\n" + "\n".join(",".join(str(c) for c in r) for r in rows) + "\n")
    return path


def _rows(n=30, dt=1.5e-3):
    return [[k * dt, 0.1, 0.3 + 1e-4 * k, 2e5, 2e5] for k in range(n)]


def test_log_csv_round_trip(tmp_path):
    rows = _rows()
    log = load_log(_csv(tmp_path / "a.csv", "t,u,y,p1,p2", rows))
    assert log.signals == ("y", "p1", "p2") and log.n == 30
    assert log.dt == pytest.approx(1.5e-3, rel=1e-12)
    save_log(tmp_path / "b.csv", log)
    back = load_log(tmp_path / "b.csv")
    np.testing.assert_allclose(back.y, log.y, rtol=1e-9)
    only_y = load_log(_csv(tmp_path / "c.csv", "y,t,u", [[r[2], r[0], r[1]] for r in rows]))
    assert only_y.signals == ("y",) and only_y.p1 is None
    np.testing.assert_allclose(only_y.y, log.y)


def test_log_errors(tmp_path):
    good = _rows()
    cases = [
        ("t,u,p1", good, "missing column.*y"),
        ("t,u,y,p3", [r[:4] for r in good], "unknown column 'p3'"),
        ("t,u,y,y", [r[:4] for r in good], "repeated"),
        ("t,u,y", [r[:3] for r in good[:10]], "too few samples"),
    ]
    bad = [list(r[:3]) for r in good]
    bad[7][2] = "nan"
    cases.append(("t,u,y", bad, "column y has a non-finite value nan at row 9"))
    bad = [list(r[:3]) for r in good]
    bad[5][0] = bad[4][0]
    cases.append(("t,u,y", bad, "t is not strictly increasing at row 7"))
    bad = [list(r[:3]) for r in good]
    bad[5][0] = bad[5][0] + 0.5e-3
    cases.append(("t,u,y", bad, "not uniformly sampled at row 7"))
    bad = [list(r[:3]) for r in good]
    bad[3][1] = "open"
    cases.append(("t,u,y", bad, "row 5, column u: not a number"))
    for i, (header, rows, match) in enumerate(cases):
        path = _csv(tmp_path / f"bad{i}.csv", header, rows)
        with pytest.raises(ValueError, match=match) as err:
            load_log(path)
        assert f"bad{i}.csv" in str(err.value)
    with pytest.raises(ValueError, match="cannot read log"):
        load_log(tmp_path / "absent.csv")


def test_noise_estimates():
    rng = np.random.default_rng(1)
    t = np.arange(4000) * 1.5e-3
    smooth = 0.4 + 0.2 * np.sin(2 * np.pi * 0.5 * t)
    noisy = smooth + 3e-5 * rng.standard_normal(t.size)
    assert estimate_noise(noisy) == pytest.approx(3e-5, rel=0.1)
    assert quantum(noisy) == 0.0
    q = 1e-5  # a slow signal (< q per sample) that sits still between steps
    slow = 0.4 + 1e-4 * np.sin(2 * np.pi * 0.5 * t)
    quantised = q * np.round((slow + 1e-7 * rng.standard_normal(t.size)) / q)
    assert quantum(quantised) == pytest.approx(q, rel=1e-6)
    # Noise far below the quantum: the quantisation noise q/sqrt(12) is the floor.
    assert estimate_noise(quantised) == pytest.approx(q / math.sqrt(12), rel=1e-6)


def test_log_from_arrays_lengths():
    with pytest.raises(ValueError, match="column u has 29 samples, t has 30"):
        Log.from_arrays(np.arange(30.0), np.zeros(29), np.zeros(30))


# ----------------------------------------------------------------------------- trajectory files


def test_reference_from_csv_resamples_and_starts_at_rest(tmp_path):
    # Sampled every 10 ms from t = 2 s: shifted to 0 and interpolated to 1.5 ms.
    t = 2.0 + np.arange(101) * 0.01
    y = 0.3 + 0.1 * (t - 2.0)
    _csv(tmp_path / "ramp.csv", "t,y_d", zip(t, y, strict=True))
    ref = pj.Reference.from_csv(tmp_path / "ramp.csv")
    assert ref.name == "ramp" and ref.start_position() == pytest.approx(0.3)
    s = np.asarray(ref.sample(1.5e-3))
    k = np.arange(s.shape[0])
    assert s.shape[0] == 667  # floor(1.0 / 1.5e-3) + 1
    np.testing.assert_allclose(s[:, 0], 0.3 + 0.1 * k * 1.5e-3, atol=1e-12)
    np.testing.assert_allclose(s[5:-5, 1], 0.1, rtol=1e-6)
    assert ref.duration == pytest.approx(667 * 1.5e-3)


@pytest.mark.parametrize(
    "header, rows, match",
    [
        ("t,y", [[0, 0.3]] * 5, "header must be 't,y_d'"),
        ("t,y_d", [[k * 1e-3, 0.3] for k in range(3)], "need at least 4"),
        (
            "t,y_d",
            [[0, 0.3], [1e-3, 0.3], [1e-3, 0.3], [3e-3, 0.3]],
            "not strictly increasing at row 4",
        ),
        ("t,y_d", [[k * 1e-3, 0.3 if k != 2 else "nan"] for k in range(9)], "row 4, column y_d"),
        (
            "t,y_d",
            [[k * 1e-2, 0.3 if k != 3 else 0.9] for k in range(9)],
            "row 5: y_d=0.9 m is outside",
        ),
    ],
)
def test_reference_from_csv_errors(tmp_path, header, rows, match):
    path = _csv(tmp_path / "traj.csv", header, rows)
    with pytest.raises(ValueError, match=match) as err:
        pj.Reference.from_csv(path)
    assert "traj.csv" in str(err.value)


# ----------------------------------------------------------------------------- CLI inputs


def _parse(argv):
    p = argparse.ArgumentParser()
    add_plant_arg(p)
    add_trajectory_file_arg(p)
    return p.parse_args(argv)


def test_cli_inputs(tmp_path):
    args = _parse([])
    assert load_plant_arg(args).Fc == pj.PlantParams.test_bed().Fc  # the default preset
    assert load_trajectory_file_arg(args) == []
    save_plant(tmp_path / "plant.json", pj.PlantParams(M=9.0))
    t = np.arange(20) * 1.5e-3
    _csv(tmp_path / "mine.csv", "t,y_d", zip(t, 0.3 + 0 * t, strict=True))
    args = _parse(
        ["--plant", str(tmp_path / "plant.json"), "--trajectory-file", str(tmp_path / "mine.csv")]
    )
    assert float(load_plant_arg(args).M) == 9.0
    (ref,) = load_trajectory_file_arg(args)
    assert ref.name == "mine" and ref.duration == pytest.approx(20 * 1.5e-3)
    # The stroke of the given plant bounds y_d.
    with pytest.raises(CLIError, match="outside the stroke"):
        load_trajectory_file_arg(args, params=pj.PlantParams(L=0.2))


def test_cli_inputs_errors(tmp_path):
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(CLIError, match="bad.json"):
        load_plant_arg(_parse(["--plant", str(tmp_path / "bad.json")]))
    t = np.arange(20) * 1.5e-3
    _csv(tmp_path / "yd1.csv", "t,y_d", zip(t, 0.3 + 0 * t, strict=True))
    with pytest.raises(CLIError, match="built-in trajectory"):
        load_trajectory_file_arg(_parse(["--trajectory-file", str(tmp_path / "yd1.csv")]))
    (tmp_path / "a").mkdir()
    _csv(tmp_path / "a" / "m.csv", "t,y_d", zip(t, 0.3 + 0 * t, strict=True))
    _csv(tmp_path / "m.csv", "t,y_d", zip(t, 0.3 + 0 * t, strict=True))
    argv = [
        "--trajectory-file",
        str(tmp_path / "m.csv"),
        "--trajectory-file",
        str(tmp_path / "a" / "m.csv"),
    ]
    with pytest.raises(CLIError, match="two files are named 'm'"):
        load_trajectory_file_arg(_parse(argv))


def test_plant_params_load_and_save_methods_round_trip(tmp_path):
    from pneujax import PlantParams

    p = PlantParams.test_bed(M=6.5)
    path = tmp_path / "bench.json"
    p.save(path, stderr={"M": 0.1})
    assert PlantParams.load(path) == p
