"""Gain grids: specs, equality with single simulations, chunking, devices, NaN, interrupts."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import pneujax as pj
from pneujax.grid import (
    GridSpec,
    choose_chunk_size,
    evaluate_grid,
    grid_points,
    parse_grid_spec,
    parse_grid_specs,
)

DUR = 0.3
TRAJ = ("yd1", "yd5")
SPECS = ["kp=20:300:3:log", "kd=0.01:0.3:2:log"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def points():
    return grid_points(SPECS, "pid")


@pytest.fixture(scope="module")
def one_chunk(points):
    return evaluate_grid("pid", points, TRAJ, duration=DUR)


def test_spec_values_and_product_order():
    s = parse_grid_spec("kp=10:1000:3:log", "pid")
    assert s == GridSpec("kp", 10.0, 1000.0, 3, "log")
    np.testing.assert_allclose(s.values(), [10, 100, 1000])
    np.testing.assert_allclose(
        parse_grid_spec(" ki = 0:1:5 ", "pid").values(), np.linspace(0, 1, 5)
    )
    p = grid_points(["kp=1:2:2", "ki=10:30:3"], "pid")
    np.testing.assert_array_equal(p["kp"], [1, 1, 1, 2, 2, 2])  # first spec slowest (C order)
    np.testing.assert_array_equal(p["ki"], [10, 20, 30, 10, 20, 30])
    assert parse_grid_spec("lam=1:4:4", "smc").name == "lam"


@pytest.mark.parametrize(
    "spec, part",
    [
        ("kx=1:2:3", "unknown pid gain 'kx'"),
        ("phi=1:2:3", "unknown pid gain 'phi'"),
        ("kp=3:1:4", "reversed range"),
        ("kp=1:1:4", "empty or reversed range"),
        ("kp=1:2:0", "number of points must be >= 1, got 0"),
        ("kp=1:2:-3", "got -3"),
        ("kp=1:2:2.5", "'2.5' is not an integer"),
        ("kp=a:2:3", "lo in grid spec 'kp=a:2:3': 'a' is not a number"),
        ("kp=1:b:3", "hi in grid spec 'kp=1:b:3': 'b' is not a number"),
        ("kp=1:inf:3", "hi in grid spec 'kp=1:inf:3': 'inf' is not finite"),
        ("kp=0:2:3:log", "log range needs lo > 0"),
        ("kp=-1:2:3:log", "log range needs lo > 0"),
        ("kp=1:2:3:cubic", "unknown scale 'cubic'"),
        ("kp=1:2", "must be name=lo:hi:n"),
        ("kp", "must be name=lo:hi:n"),
        ("=1:2:3", "must be name=lo:hi:n"),
    ],
)
def test_bad_specs_raise_one_line(spec, part):
    with pytest.raises(ValueError) as err:
        parse_grid_spec(spec, "pid")
    msg = str(err.value)
    assert part in msg and "\n" not in msg
    assert repr(spec) in msg or "grid spec" in msg


def test_duplicated_gain_raises():
    with pytest.raises(ValueError, match="'kp' appears in more than one grid spec"):
        parse_grid_specs(["kp=1:2:3", "ki=1:2:3", "kp=3:4:2"], "pid")
    with pytest.raises(ValueError, match="no grid specs"):
        parse_grid_specs([], "pid")


def test_grid_equals_single_simulations(points, one_chunk):
    res = one_chunk
    assert res.rmse.shape == (6, 2) and res.done.all() and res.status == pj.RESULTS.successful
    assert res.dtype == "float64" and res.n_devices == len(jax.devices())
    for i in range(6):
        for j, t in enumerate(TRAJ):
            g = pj.thesis_gains("pid", t)._replace(kp=points["kp"][i], kd=points["kd"][i])
            ref = float(pj.simulate("pid", g, t, duration=DUR).rmse)
            assert res.rmse[i, j] == pytest.approx(ref, rel=1e-10)


def test_gains_pytree_input_and_base(one_chunk, points):
    """A batched gains pytree and a dict + one base give the single simulations too."""
    base = pj.thesis_gains("smc", "yd2")
    g = base._replace(lam=np.array([2.0, 6.0]), k_s=np.array([80.0, 150.0]))
    res = evaluate_grid("smc", g, ["yd2", "yd4"], duration=0.2)
    for i in range(2):
        gi = base._replace(lam=float(g.lam[i]), k_s=float(g.k_s[i]))
        for j, t in enumerate(["yd2", "yd4"]):
            ref = float(pj.simulate("smc", gi, t, duration=0.2).rmse)
            assert res.rmse[i, j] == pytest.approx(ref, rel=1e-10)
    # dict + per-trajectory base dict = the default thesis base
    base_d = {t: pj.thesis_gains("pid", t) for t in TRAJ}
    r2 = evaluate_grid("pid", points, TRAJ, duration=DUR, base=base_d)
    np.testing.assert_allclose(r2.rmse, one_chunk.rmse, rtol=1e-12)


def test_chunking_gives_the_same_results(points, one_chunk):
    calls = []
    res = evaluate_grid("pid", points, TRAJ, duration=DUR, chunk_size=4, callback=calls.append)
    assert res.chunk_size == 4 and [c.chunk for c in calls] == [1, 2]
    assert [c.done for c in calls] == [4, 6] and calls[-1].n_points == 6
    np.testing.assert_allclose(res.rmse, one_chunk.rmse, rtol=1e-10)


def test_nan_member_does_not_kill_the_batch(points, one_chunk):
    kp = points["kp"].copy()
    kp[2] = np.nan
    res = evaluate_grid("pid", {"kp": kp, "kd": points["kd"]}, TRAJ, duration=DUR)
    assert np.isnan(res.rmse[2]).all() and res.failed[2].all() and res.done.all()
    keep = np.arange(6) != 2
    np.testing.assert_allclose(res.rmse[keep], one_chunk.rmse[keep], rtol=1e-10)


def test_interrupt_keeps_partial_results(points, one_chunk):
    def stop_after_first(p):
        if p.chunk == 1:
            raise KeyboardInterrupt

    res = evaluate_grid(
        "pid",
        points,
        TRAJ,
        duration=DUR,
        chunk_size=4,
        callback=stop_after_first,
        trace_points=[0],
    )
    assert res.status == pj.RESULTS.interrupted and res.traces is None
    np.testing.assert_array_equal(res.done, [True] * 4 + [False] * 2)
    np.testing.assert_allclose(res.rmse[:4], one_chunk.rmse[:4], rtol=1e-10)
    assert np.isnan(res.rmse[4:]).all() and not res.failed.any()


def test_traces_of_chosen_points(points, one_chunk):
    res = evaluate_grid("pid", points, TRAJ, duration=DUR, trace_points=[1, 5])
    n = int(round(DUR / pj.TS))
    assert res.traces.y.shape == (2, 2, n)
    np.testing.assert_allclose(res.traces.rmse, one_chunk.rmse[[1, 5]], rtol=1e-10)
    with pytest.raises(ValueError, match="trace_points"):
        evaluate_grid("pid", points, TRAJ, duration=DUR, trace_points=[6])


def test_chunk_size_from_budget():
    n = 13334
    # default: capped for the cache, a multiple of the devices
    assert choose_chunk_size(100_000, 6, n, n_devices=2) % 2 == 0
    per = pj.grid.bytes_per_simulation(np.float64)
    small = 2 * 6 * n * 4 * 8 + 10 * 6 * per  # references + 10 points
    assert choose_chunk_size(100_000, 6, n, memory_budget=small) == 10
    small4 = 4 * 2 * 6 * n * 4 * 8 + 10 * 6 * per  # references on 4 devices + 10 points
    assert choose_chunk_size(100_000, 6, n, memory_budget=small4, n_devices=4) == 8
    assert choose_chunk_size(5, 6, n, chunk_size=3, n_devices=2) == 4
    with pytest.raises(ValueError, match="holds no chunk"):
        choose_chunk_size(10, 6, n, memory_budget=1e5)
    with pytest.raises(ValueError, match="chunk_size 50 needs"):
        choose_chunk_size(100, 6, n, memory_budget=small, chunk_size=50)


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown pid gain"):
        evaluate_grid("pid", {"lam": np.ones(2)}, TRAJ, duration=DUR)
    with pytest.raises(ValueError, match="one length"):
        evaluate_grid("pid", {"kp": np.ones(2), "ki": np.ones(3)}, TRAJ, duration=DUR)
    with pytest.raises(ValueError, match="takes SMCGains"):
        evaluate_grid("smc", pj.thesis_gains("pid", "yd1"), TRAJ, duration=DUR)
    with pytest.raises(ValueError, match="no gains for trajectory"):
        evaluate_grid("pid", {"kp": np.ones(2)}, TRAJ, base={"yd1": pj.thesis_gains("pid", "yd1")})


SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from pneujax.grid import evaluate_grid, grid_points
    pts = grid_points({specs!r}, "pid")
    r = evaluate_grid("pid", pts, {traj!r}, duration={dur!r}, chunk_size=3)
    print(json.dumps({{"n_devices": r.n_devices, "chunk": r.chunk_size, "rmse": r.rmse.tolist()}}))
    """
)


def test_two_cpu_devices_give_the_same_numbers(one_chunk):
    # Merged, not replaced: the compiled-loop option (tests/conftest.py) stays on.
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    code = SCRIPT.format(specs=SPECS, traj=list(TRAJ), dur=DUR)
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["n_devices"] == 2 and got["chunk"] == 4  # 3 padded to a multiple of 2
    np.testing.assert_allclose(np.array(got["rmse"]), one_chunk.rmse, rtol=1e-12)
