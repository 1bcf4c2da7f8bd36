"""``pneujax export``: the generated C gives the simulator's command sample for sample.

For every controller (PID, SMC, NPID, GPI and an extended NPID with a gain schedule, PVA and
Coulomb feedforward and a 60-coefficient spline, with non-trivial tables and coefficients), the
module is built with the system's C compiler under ``-std=c99 -Wall -Wextra -Werror -pedantic``,
loaded with ctypes, and fed the measurements that the controller of a closed-loop
``pneujax.simulate`` run on ``PlantParams.test_bed()`` (sensor noise and quantisation on) saw:

* open loop, over the whole 20 s run: float64 max |Δu| ≤ 1e-9 V (built to fuse multiply-adds
  exactly when XLA does, :func:`pneujax.export._verify.xla_arithmetic_flags`: the suite's XLA
  does not, XLA's default does; where the C and XLA disagree the GPI's observer amplifies the
  last bit to 0.05 V on yd2);
* closed loop (the C controller in the loop with the JAX plant, one sample at a time): the RMSE
  of the first :data:`CL_SAMPLES` samples (2 s, to keep the suite short; the whole 20 s run is
  experiments/export_check.py) equals the simulator's over the same samples within 1e-6 mm.

One simulate run per controller (module fixture); one compiled closed loop for all of them.
Skipped cleanly when there is no C compiler.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pneujax import PlantParams, simulate
from pneujax._simulate import reference_arrays
from pneujax.cli import main
from pneujax.controllers import (
    CONTROLLERS,
    Controller,
    PIDGains,
    flatten_gains,
    reference_gains,
    replace_leaves,
)
from pneujax.controllers._base import gain_table
from pneujax.controllers.pid import PID_GAIN_FIELDS
from pneujax.export import UnsupportedPrimitive, export_controller
from pneujax.export._verify import (
    closed_loop,
    compile_module,
    find_cc,
    measured_inputs,
    open_loop_commands,
)
from pneujax.gains_io import gains_document

pytestmark = pytest.mark.skipif(find_cc() is None, reason="no C compiler (cc/gcc/clang)")

EXTENDED = "npid@y8+pva+coulomb+spline60"
NAMES = ("pid", "smc", "npid", "gpi", EXTENDED)
CL_SAMPLES = 1334
"""Closed-loop samples checked in the suite (2 s at 1.5 ms)."""


def _gains(name, trajectory="yd1"):
    """The thesis' gains of ``trajectory``; for the extended controller, tables varied by ±20 %
    over the stroke and a spline, PVA and Coulomb terms that are not zero (seeded)."""
    g = reference_gains(name, trajectory)
    if name != EXTENDED:
        return g
    rng = np.random.default_rng(24)
    vals = {}
    for path, leaf in flatten_gains(g).items():
        a = np.asarray(leaf, float)
        if path.startswith("base.table.") and a.ndim == 1:
            vals[path] = a * rng.uniform(0.8, 1.2, a.shape)
    vals["ff.spline"] = rng.uniform(-0.5, 0.5, 60)
    vals.update({"ff.k_v": 2.0, "ff.k_a": 0.5, "ff.k_j": 0.1, "ff.fc_ff": 0.3})
    return replace_leaves(g, vals)


@pytest.fixture(scope="module")
def plant():
    return PlantParams.test_bed()


@pytest.fixture(scope="module", params=NAMES)
def case(request, plant, tmp_path_factory):
    """``(name, gains, simulate result, measurements, reference)`` of one 20 s yd1 run."""
    name = request.param
    gains = _gains(name)
    res = simulate(name, gains, "yd1", plant)
    ref, _ = reference_arrays("yd1")
    return name, gains, res, measured_inputs(res, plant), np.asarray(ref)


def _build(name, gains, dtype, tmp_path):
    folder = tmp_path / dtype
    folder.mkdir()
    return compile_module(export_controller(name, gains, dtype=dtype), str(folder))


def test_float64_open_loop_matches_simulate_over_20_s(case, tmp_path):
    name, gains, res, meas, ref = case
    assert meas.shape == (13333, 3) and np.any(meas[:, 1] != np.asarray(res.p1))  # noise on
    c = _build(name, gains, "float64", tmp_path)
    u = open_loop_commands(c, meas, ref)
    du = np.max(np.abs(u - np.asarray(res.u)))
    assert du <= 1e-9, f"{name}: max |du| = {du:.3g} V"
    assert np.ptp(np.asarray(res.u)) > 0.1  # the commands compared are not constant


def test_gpi_yd2_matches_with_xla_arithmetic(plant, tmp_path):
    """The trajectory on which the GPI's observer amplifies an unfused multiply-add most."""
    gains = _gains("gpi", "yd2")
    res = simulate("gpi", gains, "yd2", plant)
    c = _build("gpi", gains, "float64", tmp_path)
    u = open_loop_commands(c, measured_inputs(res, plant), np.asarray(reference_arrays("yd2")[0]))
    assert np.max(np.abs(u - np.asarray(res.u))) <= 1e-9


def test_float64_closed_loop_rmse_matches_simulate(case, plant, tmp_path):
    name, gains, res, _, ref = case
    c = _build(name, gains, "float64", tmp_path)
    cl = closed_loop(c, "yd1", plant, samples=CL_SAMPLES)
    y = np.asarray(res.y)[:CL_SAMPLES]
    rmse = float(np.sqrt(np.mean((y - ref[:CL_SAMPLES, 0]) ** 2)))
    assert abs(cl.rmse - rmse) * 1e3 <= 1e-6, f"{name}: {cl.rmse * 1e3} vs {rmse * 1e3} mm"
    np.testing.assert_allclose(cl.y, y, rtol=0, atol=1e-9)


def test_float32_module_builds_and_runs(case, tmp_path):
    name, gains, res, meas, ref = case
    c = _build(name, gains, "float32", tmp_path)
    assert "double" not in c.module.source.split("pneujax_" + c.module.name + "_init")[1]
    u = open_loop_commands(c, meas, ref)
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= 5.0
    # float32 rounding moves u, but the command follows the float64 law's (1 V is loose).
    assert np.median(np.abs(u - np.asarray(res.u))) < 1.0


def test_struct_fields_named_as_in_gains_json(tmp_path):
    m = export_controller(EXTENDED, _gains(EXTENDED))
    doc = gains_document({EXTENDED: {"per_trajectory": {"yd1": _gains(EXTENDED)}}})
    paths = list(doc["controllers"][EXTENDED]["per_trajectory"]["yd1"])
    assert [p for _, p, _, _ in m.gain_fields] == paths
    assert "base_table_k_py[8]" in m.header and "ff_spline[60]" in m.header
    assert any(n == "k" for n, _, _ in m.state_fields)  # the spline's sample counter
    units = dict(doc["controllers"][EXTENDED]["units"])
    for n, p, _, unit in m.gain_fields:
        assert unit == units[p]


def test_generic_primitives_against_jax(tmp_path):
    """Primitives the thesis' laws do not all use (max/min with NaN, round, integer_pow < 0,
    clamp, a clipped gather, reductions), as a controller: C against JAX on random inputs."""
    table = jnp.linspace(-1.0, 2.0, 7)

    def step(gains, state, meas, ref, dt, smoothing):
        y = meas[0] - ref[0]
        i = jnp.clip(jnp.floor(meas[1]).astype(jnp.int32), -3, 9)
        v = (
            jnp.maximum(y, state.e_prev) * jnp.minimum(meas[2], 1.0)
            + jnp.round(meas[1] * 3.3)
            + jax.lax.integer_pow(meas[2] + 3.0, -2)
            + jax.lax.clamp(-0.5, y, 0.5)
            + table.at[i].get(mode="clip")
            + jnp.sum(jnp.stack([meas[0], meas[1], meas[2]]) ** 2)
            + jnp.max(ref) * gains.kp
        )
        return v, state._replace(e_prev=y, integral=state.integral + jnp.sign(y))

    def init(gains, meas, ref, dt):
        base = CONTROLLERS["pid"].init(gains, meas, ref, dt)
        return base._replace(d_prev=meas[1])

    ctrl = Controller("probe", PIDGains, **gain_table(PIDGains, PID_GAIN_FIELDS), init=init,
                      step=step)  # fmt: skip
    gains = PIDGains(2.0, 0.0, 0.0)
    c = compile_module(export_controller(ctrl, gains), str(tmp_path))
    rng = np.random.default_rng(0)
    meas = rng.uniform(-4, 4, (50, 3))
    meas[5, 0] = np.nan  # max/min propagate NaN
    ref = rng.uniform(-1, 1, (50, 4))
    u_c = open_loop_commands(c, meas, ref)
    s = init(gains, meas[0], ref[0], 1.5e-3)
    for k in range(50):
        u, s = step(gains, s, jnp.asarray(meas[k]), jnp.asarray(ref[k]), 1.5e-3, 0)
        np.testing.assert_allclose(u_c[k], float(u), rtol=1e-14, atol=1e-14, equal_nan=True)


def _cond_controller():
    def step(gains, state, meas, ref, dt, smoothing):
        u = jax.lax.cond(meas[0] > ref[0], lambda: -gains.kp, lambda: gains.kp)
        return u, state

    base = CONTROLLERS["pid"]
    return Controller("cond_pid", PIDGains, base.gain_units, base.tunable, base.init, step)


def test_unknown_primitive_is_named():
    with pytest.raises(UnsupportedPrimitive, match="'cond'"):
        export_controller(_cond_controller(), PIDGains(1.0, 0.0, 0.0))


# --------------------------------------------------------------------------------------- CLI


def _gains_file(path, name, trajectory="yd1"):
    doc = gains_document({name: {"per_trajectory": {trajectory: _gains(name)}}})
    path.write_text(json.dumps(doc))
    return path


def test_cli_export_gains_file_builds_and_says_where_from(tmp_path, capsys):
    gfile = _gains_file(tmp_path / "gains.json", "npid")
    out = tmp_path / "ctrl"
    argv = ["export", "--controller", "npid", "--gains", str(gfile), "--trajectory", "yd1"]
    assert main([*argv, "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["README.txt", "pneujax_npid.c",
                                                     "pneujax_npid.h"]  # fmt: skip
    readme = (out / "README.txt").read_text()
    assert str(gfile) in readme and "sha256" in readme and "pneujax source: " in readme
    assert "0.0015 s" in readme and "p1 (Pa absolute" in readme
    m = export_controller("npid", _gains("npid"))
    assert (out / "pneujax_npid.c").read_text() == m.source  # the file's gains are the values


def test_cli_export_thesis_gains_by_default(tmp_path, capsys):
    out = tmp_path / "ctrl"
    assert main(["export", "--controller", "pid", "--trajectory", "yd3", "--dtype", "float32",
                 "--out", str(out)]) == 0  # fmt: skip
    from pneujax.export._module import ExportedModule

    text = {p.name: p.read_text() for p in out.iterdir()}
    m = ExportedModule("pid", "pid", "float32", 1.5e-3, text["pneujax_pid.h"],
                       text["pneujax_pid.c"], text["README.txt"],
                       export_controller("pid", _gains("pid")).gain_fields,
                       export_controller("pid", _gains("pid")).state_fields)  # fmt: skip
    (tmp_path / "build").mkdir()
    c = compile_module(m, str(tmp_path / "build"), opt="-O0", match_xla=False)  # CFLAGS alone
    g = reference_gains("pid", "yd3")
    assert [c.gains.kp, c.gains.ki, c.gains.kd] == [float(np.float32(x)) for x in g[:3]]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--controller", "npid", "--gains", "PIDFILE"], "no gains for 'npid'"),
        (["--controller", "pid", "--trajectory", "yd9"], "unknown trajectory 'yd9'"),
        (["--controller", "pid", "--out", "FILE"], "is not a folder"),
        (["--controller", "cond_pid", "--gains", "CONDFILE"], "'cond'"),
        (["--controller", "pid", "--mode", "shared"], "--mode shared needs a gains file"),
    ],
)
def test_cli_export_bad_input_exit_2_nothing_written(tmp_path, capsys, monkeypatch, extra,
                                                     message):  # fmt: skip
    monkeypatch.setitem(CONTROLLERS, "cond_pid", _cond_controller())
    pid_file = _gains_file(tmp_path / "pid.json", "pid")
    cond_file = tmp_path / "cond.json"
    doc = json.loads(pid_file.read_text())
    doc["controllers"]["cond_pid"] = doc["controllers"].pop("pid")
    cond_file.write_text(json.dumps(doc))
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    out = tmp_path / "ctrl"
    subs = {"PIDFILE": str(pid_file), "CONDFILE": str(cond_file), "FILE": str(blocker)}
    extra = [subs.get(a, a) for a in extra]
    argv = ["export", *extra] + ([] if "--out" in extra else ["--out", str(out)])
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no staging folder left


@pytest.mark.parametrize("name", ["gpi_full", "gpi@y8s+pva+pwl16"])
def test_array_gains_and_split_schedule_against_jitted_step(name, tmp_path):
    """Array gains (``gpi_full``) and a sign-split schedule with a linear spline (a runtime
    index into a table selected per sample): C against the jitted JAX step on random inputs
    near the reference."""
    from pneujax.controllers import get_controller

    ctrl, gains = get_controller(name), reference_gains(name, "yd1")
    c = compile_module(export_controller(name, gains), str(tmp_path))
    rng = np.random.default_rng(3)
    w, t = 2 * np.pi * 0.1, np.arange(300) * 1.5e-3
    ref = np.stack([0.38 + 0.3 * np.sin(w * t), 0.3 * w * np.cos(w * t),
                    -0.3 * w**2 * np.sin(w * t), -0.3 * w**3 * np.cos(w * t)], 1)  # fmt: skip
    meas = np.stack([ref[:, 0] + rng.normal(0, 1e-4, 300), *rng.normal(2e5, 1e3, (2, 300))], 1)
    u_c = open_loop_commands(c, meas, ref)
    step = jax.jit(lambda g, s, m, r: ctrl.step(g, s, m, r, 1.5e-3, 0))
    s = ctrl.init(gains, jnp.asarray(meas[0]), jnp.asarray(ref[0]), 1.5e-3)
    u_j = []
    for k in range(300):
        u, s = step(gains, s, jnp.asarray(meas[k]), jnp.asarray(ref[k]))
        u_j.append(float(u))
    assert np.max(np.abs(u_c - np.array(u_j))) <= 1e-9
    assert np.mean(np.abs(np.array(u_j)) < 4.99) > 0.1  # not only saturated commands


def test_cli_export_shared_gains(tmp_path, capsys):
    g = _gains("smc")._replace(k_s=3.0)
    doc = gains_document({"smc": {"per_trajectory": {}, "shared": g}})
    gfile = tmp_path / "gains.json"
    gfile.write_text(json.dumps(doc))
    out = tmp_path / "ctrl"
    assert main(["export", "--controller", "smc", "--gains", str(gfile), "--mode", "shared",
                 "--out", str(out)]) == 0  # fmt: skip
    assert "shared (shared set)" in (out / "README.txt").read_text()
    assert ".k_s = 3.0," in (out / "pneujax_smc.c").read_text()
