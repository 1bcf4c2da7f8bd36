"""Controller extensions: names, start gains that reproduce the base bit for bit, gains files,
and gradients of every new parameter against central differences."""

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pneujax as pj
from pneujax.controllers import (
    FeedforwardGains,
    ScheduledGains,
    extend_gains,
    flatten_gains,
    gain_specs,
    get_controller,
    leaf_paths,
    reference_gains,
    replace_leaves,
    thesis_gains,
    with_feedforward,
    with_schedule,
)
from pneujax.controllers.extend import bspline_value, schedule_value
from pneujax.gains_io import gains_document, load_gains

DURATION = 0.3
"""Closed-loop start checks, s."""
GRAD_DURATION = 0.3
"""Gradient check, s (was 0.5: compilation, not the run, is what costs)."""


def test_names_parse_to_one_canonical_controller():
    a = get_controller("npid+spline64+coulomb+pva")
    assert a.name == "npid+pva+coulomb+spline64"
    assert a is get_controller("npid+pva+coulomb+spline64")
    assert a is with_feedforward("npid", pva=True, coulomb=True, spline=64)
    assert with_schedule("npid", knots=8, split_sign=True) is get_controller("npid@y8s")
    assert get_controller("gpi@y4+pwl6").name == "gpi@y4+pwl6"
    assert isinstance(reference_gains("npid@y8s", "yd3"), ScheduledGains)
    assert isinstance(reference_gains("pid+pva", "my_file_trajectory"), FeedforwardGains)


@pytest.mark.parametrize(
    "bad, match",
    [
        ("foo+pva", "unknown controller 'foo'"),
        ("npid+pva+pva", "repeated"),
        ("npid+jerk", "unknown feedforward term"),
        ("npid@y1", "knots must be"),
        ("npid@x8", "bad schedule"),
        ("npid+spline3", "needs 4"),
        ("npid+spline8+pwl8", "more than one"),
        ("npidd", "unknown controller"),
    ],
)
def test_bad_names_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        get_controller(bad)


def test_specs_say_unit_tunability_shape_scale_and_box():
    specs = {s.path: s for s in gain_specs("npid@y4s+pva+coulomb+spline8")}
    assert tuple(specs) == leaf_paths(reference_gains("npid@y4s+pva+coulomb+spline8", "yd1"))
    kp = specs["base.table.k_py"]
    assert (kp.unit, kp.tunable, kp.shape, kp.scale, kp.relative) == (
        "N·s/m",
        True,
        (2, 4),
        "log",
        True,
    )
    assert specs["base.table.A1"].shape == () and not specs["base.table.A1"].tunable
    sp = specs["ff.spline"]
    assert (sp.unit, sp.tunable, sp.shape, sp.scale, sp.relative) == (
        "V",
        True,
        (8,),
        "linear",
        False,
    )
    assert specs["ff.k_v"].unit == "V·s/m" and specs["ff.k_v"].box[0] < 0 < specs["ff.k_v"].box[1]
    assert not specs["ff.t_end"].tunable and not specs["ff.eps_v"].tunable
    ctrl = get_controller("npid@y4s+pva+coulomb+spline8")
    assert ctrl.tunable == tuple(p for p, s in specs.items() if s.tunable)
    n = sum(int(np.prod(s.shape)) for s in specs.values() if s.tunable)
    assert n == 10 * 8 + 3 + 1 + 8


def test_spline_and_schedule_interpolants():
    c = jnp.asarray([1.0, 3.0, 2.0, 5.0])
    # hat functions: the knot values at the knots, linear between
    assert float(bspline_value(c, 0.5, 3.0, 1)) == pytest.approx(2.0)
    assert float(bspline_value(c, 2.0, 3.0, 1)) == pytest.approx(2.0)
    assert float(bspline_value(c, 9.0, 3.0, 1)) == pytest.approx(5.0)
    # a uniform cubic B-spline reproduces constants and straight lines (partition of unity)
    for t in (0.0, 0.7, 1.9, 3.0):
        assert float(bspline_value(jnp.full(6, 2.5), t, 3.0, 3)) == pytest.approx(2.5)
        line = jnp.arange(6.0)  # control points of the line s ↦ s − 1 … spacing 1
        h = 3.0 / 3
        assert float(bspline_value(line, t, 3.0, 3)) == pytest.approx(t / h + 1.0)
    assert float(schedule_value(c, 0.19, 0.76)) == pytest.approx(1.0 + 2.0 * 0.75)
    assert float(schedule_value(c, -1.0, 0.76)) == 1.0


START_CASES = [
    ("pid", "pid@y3s+pva+coulomb+spline6"),
    ("npid", "npid@y3+pva+coulomb+pwl6"),
    ("gpi", "gpi@y3s+pva+coulomb+spline6"),
]


@pytest.mark.parametrize("base, name", START_CASES)
def test_extended_start_steps_exactly_like_the_base(base, name):
    # Op by op (no XLA fusion): the extended law's command and the base's state are the
    # base's bit for bit, over a measured sequence that crosses knots and reverses ẏ_d.
    b_ctrl, e_ctrl = get_controller(base), get_controller(name)
    gb, ge = thesis_gains(base, "yd2"), thesis_gains(name, "yd2")
    ref = pj.reference_arrays("yd2", duration=0.03)[0]
    meas = [jnp.asarray([0.2 + 0.02 * k, 2.0e5 + 1e3 * k, 2.1e5 - 5e2 * k]) for k in range(20)]
    sb = b_ctrl.init(gb, meas[0], ref[0], pj.TS)
    se = e_ctrl.init(ge, meas[0], ref[0], pj.TS)
    for k, m in enumerate(meas):
        r = ref[k] * (1.0 if k < 10 else -1.0)
        ub, sb = b_ctrl.step(gb, sb, m, r, pj.TS, 0.0)
        ue, se = e_ctrl.step(ge, se, m, r, pj.TS, 0.0)
        assert float(ub) == float(ue), k
        inner = se.base.base if "@" in name else se.base
        for x, y in zip(
            jax.tree_util.tree_leaves(sb), jax.tree_util.tree_leaves(inner), strict=True
        ):
            assert np.array_equal(np.asarray(x), np.asarray(y)), k


@pytest.mark.parametrize(
    "base, name", [("npid", "npid+pva+coulomb+pwl6"), ("gpi", "gpi@y3s+pva+coulomb+spline6")]
)
def test_extended_start_reproduces_the_base_closed_loop(base, name):
    # Jitted closed loop. Bit for bit at XLA's default optimisation with feedforward only; the
    # step-by-step test above checks bit equality of every step. A whole jitted loop is another
    # program per controller, and XLA may fuse the base's arithmetic differently in each: a
    # scheduled gain is computed inside the loop instead of being a loop invariant (measured 1
    # ulp, 8.9e-16 V, on the NPID's command), and with XLA's optimiser mostly off, as the suite
    # runs it (tests/conftest.py), the feedforward-only loop too (measured 1 ulp, 5.6e-17 m, on
    # 3 of 200 positions). So 1e-12.
    # Both runs in one jitted program (two separate loops; one compilation instead of two),
    # 1 substep.
    params = pj.PlantParams()
    refs, y0 = pj.reference_arrays("yd2", duration=DURATION)

    @jax.jit
    def both(ga, gb):
        run = partial(pj.rollout, ref_samples=refs, y0=y0, params=params, substeps=1)
        return run(base, ga), run(name, gb)

    a, b = both(thesis_gains(base, "yd2"), thesis_gains(name, "yd2"))
    tol = 1e-12
    for f in ("u", "y", "y_hat"):
        np.testing.assert_allclose(
            np.asarray(getattr(b, f)), np.asarray(getattr(a, f)), rtol=tol, atol=tol
        )


def test_gains_file_round_trip(tmp_path):
    name = "npid@y3s+pva+spline5"
    g = reference_gains(name, "yd2")
    g = replace_leaves(g, {"ff.spline": np.linspace(-1, 1, 5), "ff.k_v": 3.5})
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(gains_document({name: {"per_trajectory": {"yd2": g}}})))
    back = load_gains(path, "npid@y3s+spline5+pva", "yd2")  # any spelling of the name
    for p, v in flatten_gains(g).items():
        assert np.array_equal(np.asarray(v), np.asarray(flatten_gains(back)[p])), p
    doc = json.loads(path.read_text())
    doc["controllers"][name]["per_trajectory"]["yd2"]["ff.spline"] = [0.0, 1.0]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="shape"):
        load_gains(path, name, "yd2")


def test_extend_gains_needs_an_extension():
    with pytest.raises(ValueError, match="not an extension"):
        extend_gains("npid", thesis_gains("npid", "yd1"))


def test_gradients_of_every_new_parameter_match_central_differences():
    # One controller carries every new parameter: the GPI's bandwidths and b0 (as knot tables,
    # split by the sign of ẏ_d), the PVA gains, the Coulomb level and cubic spline coefficients;
    # the linear spline shares its code path with the schedule's interpolation.
    name = "gpi@y3s+pva+coulomb+spline6"
    # Directional derivatives, one random direction per parameter group (and one over all):
    # jax.grad · d against (f(x + h d) − f(x − h d)) / 2h, small h (the RMSE is kinky). One
    # jitted program: the gradient at x0 and every ±h evaluation as one batch.
    ctrl = get_controller(name)
    refs, y0 = pj.reference_arrays("yd1", duration=GRAD_DURATION)
    params = pj.PlantParams()
    start = reference_gains(name, "yd1")
    rng = np.random.default_rng(0)
    specs = [s for s in gain_specs(ctrl) if s.tunable]
    x0 = {}
    for s in specs:
        v = np.asarray(flatten_gains(start)[s.path], dtype=float)
        if s.scale == "log":  # log-space parameter around the start, knots made unequal
            x0[s.path] = np.log(v) + 0.05 * rng.standard_normal(s.shape)
        else:
            x0[s.path] = 0.02 * rng.standard_normal(s.shape)
    scale = {s.path: s.scale for s in specs}

    def loss(x):
        leaves = {p: (jnp.exp(v) if scale[p] == "log" else v) for p, v in x.items()}
        return pj.tracking_rmse(ctrl, replace_leaves(start, leaves), refs, y0, params, substeps=1)

    groups = {"all": list(x0)}
    for p in x0:
        key = "schedule" if p.startswith("base.table") else p
        groups.setdefault(key, []).append(p)
    dirs = [
        {p: rng.standard_normal(x0[p].shape) if p in paths else np.zeros(x0[p].shape) for p in x0}
        for paths in groups.values()
    ]
    d = {p: jnp.asarray(np.stack([di[p] for di in dirs])) for p in x0}  # (groups, *shape)
    h = 1e-6

    @jax.jit
    def check(x0, d):
        grad = jax.grad(loss)(x0)
        g_dir = sum(jnp.sum(grad[p] * d[p], axis=tuple(range(1, d[p].ndim))) for p in x0)
        both = {p: jnp.concatenate([x0[p] + h * d[p], x0[p] - h * d[p]]) for p in x0}
        f = jax.lax.map(loss, both)  # a batch as a loop: compiles 2x faster than vmap here
        n = len(groups)
        return g_dir, (f[:n] - f[n:]) / (2 * h)

    g_dir, fd = check({p: jnp.asarray(v) for p, v in x0.items()}, d)
    for group, a, b in zip(groups, np.asarray(g_dir), np.asarray(fd), strict=True):
        np.testing.assert_allclose(a, b, rtol=5e-3, atol=1e-10, err_msg=group)
