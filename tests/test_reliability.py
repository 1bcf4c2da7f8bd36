"""Reliability (issue 11): random gains at 0.01–100x the thesis' never give a NaN RMSE, a finite
RMSE has a finite gradient, the controllers' state bounds are never reached by the thesis' gains,
and a zero gain does not poison a bound's gradient. Short horizon (2.5 s), all sets vmapped."""

from __future__ import annotations

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pneujax
from pneujax import _guard as pneujax_guard
from pneujax import simulate, thesis_gains
from pneujax.controllers import get_controller
from pneujax.controllers._base import bound_by_gain

_spec = importlib.util.spec_from_file_location(
    "nan_fuzz", pathlib.Path(__file__).parents[1] / "experiments" / "nan_fuzz.py"
)
nan_fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(nan_fuzz)


@pytest.mark.parametrize("controller", ["pid", "smc", "npid"])
def test_random_gains_give_finite_rmse_and_finite_gradient(controller):
    # 128 sets per controller, 384 in all (the count), on 2.5 s of each trajectory. Seed 0
    # holds NPID set 34 (y_d5, κ 0.38, λ_z 12, k_d 694): bounded chattering whose true derivative
    # is 1e190 after 1.5 s and overflows (NaN gradient) by 2.5 s without the loop's derivative
    # guard (pneujax._guard); the guard keeps it finite.
    counts, rmse, grad = nan_fuzz.fuzz(controller, n=128, duration=2.5, seed=0)
    assert counts["nan_rmse"] == 0, counts
    assert counts["nan_grad"] == 0, counts
    assert np.all(rmse > 0)


def _replay(controller, gains, res):
    """Step the controller over the measurements of a recorded run; at_bound per sample."""
    ctrl = get_controller(controller)
    meas = jnp.stack([res.y, res.p1, res.p2], axis=1)
    ref = pneujax.reference_arrays("yd1", duration=3.0)[0]
    cs0 = ctrl.init(gains, tuple(meas[0]), ref[0], 1.5e-3)

    def body(cs, inp):
        m, r = inp
        m = (m[0], m[1], m[2])
        _, cs = ctrl.step(gains, cs, m, r, 1.5e-3, 0.0)
        return cs, ctrl.at_bound(gains, cs, m)

    _, hit = jax.lax.scan(body, cs0, (meas, ref))
    return np.asarray(hit)


@pytest.mark.parametrize("controller", ["pid", "npid"])
def test_thesis_gains_never_reach_the_state_bounds(controller):
    g = thesis_gains(controller, "yd1")
    res = simulate(controller, g, "yd1", duration=3.0, substeps=1)
    assert not _replay(controller, g, res).any()


@pytest.mark.parametrize("plant", ["chapter2", "test_bed"])
def test_no_thesis_run_is_flagged_bounded(plant):
    # Every trajectory through its first square-wave switch (2.5 s): y_d5 starts 0.56 m off, which
    # drives the NPID's internal velocities to ~100 m/s by design (a 10 m/s bound held it).
    P = pneujax.PlantParams() if plant == "chapter2" else pneujax.PlantParams.test_bed()
    refs, y0 = pneujax.stack_references(pneujax.THESIS_TRAJECTORIES, duration=3.0)
    for c in ("pid", "smc", "npid"):
        gs = [thesis_gains(c, t) for t in pneujax.THESIS_TRAJECTORIES]
        g = jax.tree_util.tree_map(lambda *a: jnp.asarray(a), *gs)
        m = jax.vmap(lambda g, r, y, c=c: pneujax.tracking_metrics(c, g, r, y, P, substeps=1))(
            g, refs, y0
        )
        assert np.all(np.asarray(m.status) == pneujax.STATUS_OK), (c, np.asarray(m.status))


def test_diverging_observer_is_bounded_finite_and_flagged():
    # Observer gains 100x: the forward-Euler observer is unstable (|1 + λ dt| > 1); before the
    # bounds its state overflowed and the RMSE was NaN.
    g = thesis_gains("npid", "yd1")
    g = g._replace(lam_z=g.lam_z * 100, k_d=g.k_d * 100, k_pf=g.k_pf * 30)
    res = simulate("npid", g, "yd1", duration=3.0, substeps=1)
    assert np.isfinite(float(res.rmse)) and bool(res.ok)
    assert np.all(np.isfinite(np.asarray(res.y_hat)))
    # |ŷ_k − y_{k−1}| <= 1 m (the band is around the last measurement; y moves < 1 mm per sample)
    assert np.max(np.abs(np.asarray(res.z))) <= 1.001
    assert _replay("npid", g, res).any()  # the state sits at a bound: a status can flag it


def test_zero_gain_bound_has_finite_gradient():
    f = lambda k: bound_by_gain(3.0, k, 10.0)  # noqa: E731
    assert float(f(0.0)) == 3.0 and float(f(10.0)) == 1.0
    assert np.isfinite(float(jax.grad(f)(0.0)))
    assert float(jax.grad(f)(10.0)) == pytest.approx(-10.0 / 100.0)


def _doubling_map(theta, guard_mode, bound=pneujax_guard.GUARD_BOUND, n=1100):
    """x_{k+1} = 2θ x_k mod 1: bounded, but the derivative grows like 2^k (2^1100 overflows),
    like the chattering closed loops of the fuzz. Returns x_n (in [0, 1))."""

    def body(x, _):
        x, flag = pneujax_guard.guard((x, jnp.isfinite(x)), guard_mode, bound)
        return jnp.where(flag, jnp.mod(2.0 * theta * x, 1.0), x), None

    x, _ = jax.lax.scan(body, jnp.asarray(0.3), None, length=n)
    return x


@pytest.mark.parametrize("mode", ["reverse", "forward"])
def test_guard_is_exact_below_its_bound_and_finite_above(mode):
    d = jax.grad if mode == "reverse" else jax.jacfwd
    theta = 1.0
    # 40 steps: adjoints ~2^40 = 1e12, below the bound: the same bits as the plain derivative.
    short = lambda m: float(d(lambda t: _doubling_map(t, m, n=40))(theta))  # noqa: E731
    assert short(mode) == short("none") and np.isfinite(short("none"))
    # 1100 steps: the plain derivative overflows (inf, then inf·0 = NaN); the guarded one is
    # finite and huge (each of the ~1000 samples past the bound contributes ≤ 2·B).
    assert not np.isfinite(float(d(lambda t: _doubling_map(t, "none"))(theta)))
    g = float(d(lambda t: _doubling_map(t, mode))(theta))
    assert np.isfinite(g) and 1e48 < abs(g) < 1e55
    # The forward value is the identity in every mode.
    assert float(_doubling_map(theta, mode)) == float(_doubling_map(theta, "none"))


def test_unknown_grad_guard_is_a_value_error():
    with pytest.raises(ValueError, match="grad_guard 'sideways'"):
        simulate("pid", thesis_gains("pid", "yd1"), "yd1", duration=0.1, grad_guard="sideways")
