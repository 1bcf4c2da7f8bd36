"""The gradient phase's inner optimiser (tuning.optim): the default is optax.adam bit for bit, the
step cap bounds each member's step and keeps its direction, the cosine schedule follows its
formula, both work inside the per-member rollback, bad settings name the value, and the cap
reaches a tuning.autotune run."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from pneujax import thesis_gains
from tuning import TuneConfig, autotune, make_space
from tuning.optim import Method, build_injected, method_of, static_part
from tuning.phases import inner_optimizer
from tuning.rollback import reset_members, rollback_nonfinite


def _run(tx, grads, params):
    """Updates of ``tx`` for the successive ``grads``, params moving along (optax mixes its int32
    step count with floats: standard promotion, as the rollback calls it)."""
    state, out = tx.init(params), []
    for g in grads:
        with jax.numpy_dtype_promotion("standard"):
            u, state = tx.update(g, state, params)
        params = optax.apply_updates(params, u)
        out.append(np.asarray(u))
    return out


def _grads(k, m, p, seed=0):
    rng = np.random.default_rng(seed)
    return [jnp.asarray(rng.normal(size=(m, p)) * 10.0 ** rng.uniform(-3, 3, (m, 1)))
            for _ in range(k)]  # fmt: skip


def test_default_method_and_an_unbinding_cap_are_optax_adam_bit_for_bit():
    grads, params = _grads(6, 3, 7), jnp.zeros((3, 7))
    want = _run(optax.adam(0.2), grads, params)
    for method in (0.2, Method(0.2), Method(0.2, step_cap=1e9)):
        got = _run(build_injected(method), grads, params)
        for w, g in zip(want, got, strict=True):
            np.testing.assert_array_equal(g, w)
    got = _run(inner_optimizer(method_of(TuneConfig(learning_rate=0.2))), grads, params)
    np.testing.assert_array_equal(got[-1], want[-1])


def test_step_cap_bounds_each_member_and_keeps_its_direction():
    # Adam's first step is about lr per entry: norm lr*sqrt(P) = 2 at P = 100 (rows 0, 1); row 2
    # has one non-zero gradient entry, a step of norm 0.2, under the cap: unchanged.
    m, p, lr, cap = 3, 100, 0.2, 0.3
    grads = _grads(4, m, p, seed=1)
    grads = [g.at[2, 1:].set(0.0) for g in grads]
    ref = _run(optax.adam(lr), grads, jnp.zeros((m, p)))
    got = _run(build_injected(Method(lr, step_cap=cap)), grads, jnp.zeros((m, p)))
    assert np.linalg.norm(ref[0][0]) == pytest.approx(lr * math.sqrt(p), rel=1e-3)
    for r, g in zip(ref, got, strict=False):
        norms = np.linalg.norm(r, axis=1)
        np.testing.assert_allclose(g, r * np.minimum(1.0, cap / norms)[:, None], rtol=1e-12)
        assert np.all(np.linalg.norm(g, axis=1) <= cap * (1 + 1e-12))
    np.testing.assert_array_equal(got[0][2], ref[0][2])  # under the cap: Adam's own step


def test_a_leaf_cap_holds_each_column_group_to_the_cap_separately():
    # Groups: one scalar gain (its step ~lr = 0.2 < cap: Adam's own) and a 60-entry vector (lr·√60
    # = 1.5: capped to 0.3 by itself); a whole-row cap would give the scalar 0.3/√61 of its step.
    m, p, lr, cap = 2, 61, 0.2, 0.3
    grads = _grads(3, m, p, seed=3)
    ref = _run(optax.adam(lr), grads, jnp.zeros((m, p)))
    capped = Method(lr, step_cap=cap, groups=((0, 1), (1, 61)))
    got = _run(build_injected(capped), grads, jnp.zeros((m, p)))
    for r, g in zip(ref, got, strict=False):
        np.testing.assert_array_equal(g[:, 0], r[:, 0])
        vec = r[:, 1:] * np.minimum(1.0, cap / np.linalg.norm(r[:, 1:], axis=1))[:, None]
        np.testing.assert_allclose(g[:, 1:], vec, rtol=1e-12)
    space = make_space("pid+spline60", ("yd1",), band=100.0)
    groups = method_of(TuneConfig(step_cap=0.3), space).groups
    assert groups == ((0, 1), (1, 2), (2, 3), (3, 63)) and space.size == 63
    assert method_of(TuneConfig(step_cap=0.3, step_cap_groups="member"), space).groups is None
    with pytest.raises(ValueError, match="groups"):
        build_injected(Method(lr, step_cap=cap, groups=((0, 2), (3, 61))))


def test_log_learning_rate_scales_the_log_leaves_steps_only():
    # pid+spline60: 3 log gains then 60 linear coefficients. Uncapped, the gains step like Adam
    # at 0.2 and the coefficients like Adam at 0.05 (Adam's step is linear in its lr).
    space = make_space("pid+spline60", ("yd1",), band=100.0)
    m = method_of(TuneConfig(learning_rate=0.05, log_learning_rate=0.2), space)
    grads, params = _grads(3, 2, space.size, seed=4), jnp.zeros((2, space.size))
    fast, slow = _run(optax.adam(0.2), grads, params), _run(optax.adam(0.05), grads, params)
    for f, s, g in zip(fast, slow, _run(build_injected(m), grads, params), strict=True):
        np.testing.assert_allclose(g[:, :3], f[:, :3], rtol=1e-12)
        np.testing.assert_allclose(g[:, 3:], s[:, 3:], rtol=1e-12)
    ff = make_space("npid+pva", ("yd1",), band=100.0, fields=("ff.k_v", "ff.k_a"))
    assert method_of(TuneConfig(log_learning_rate=0.2), ff).column_scale is None  # all linear
    with pytest.raises(ValueError, match="log_learning_rate"):
        TuneConfig(log_learning_rate=-1.0).validate()


def test_start_step_scales_multiply_each_members_capped_step_by_its_starts_factor():
    # 4 members, starts 0, 1, 0, 1 (two trajectories' members, as a Layout orders them), scales
    # (1, 3): rows 1 and 3 step 3x the capped Adam step of the same gradients, rows 0 and 2 as it.
    m, p, lr, cap = 4, 50, 0.2, 0.3
    grads, params = _grads(3, m, p, seed=5), jnp.zeros((m, p))
    base = _run(build_injected(Method(lr, step_cap=cap)), grads, params)
    cfg = TuneConfig(learning_rate=lr, step_cap=cap, start_step_scales=(1.0, 3.0))
    meth = method_of(cfg, None, np.array([0, 1, 0, 1]))
    assert meth.row_scale == (1.0, 3.0, 1.0, 3.0)
    got = _run(build_injected(meth), grads, params)
    for b, g in zip(base, got, strict=True):
        np.testing.assert_array_equal(g[[0, 2]], b[[0, 2]])
        np.testing.assert_allclose(g[[1, 3]], 3.0 * b[[1, 3]], rtol=1e-12)
        assert np.all(np.linalg.norm(g[[1, 3]], axis=1) > cap)  # the cap scales with its start
    assert (
        method_of(dataclasses.replace(cfg, start_step_scales=(1.0,)), None, [0, 1]).row_scale
        is None
    )
    with pytest.raises(ValueError, match="start_step_scales"):
        TuneConfig(start_step_scales=(1.0, 0.0)).validate()


def test_a_constant_rate_keys_its_programs_by_nothing_the_step_count_sets():
    # The compiled steps are keyed by static_part(method): a constant-rate method must give one
    # key for every steps count (an effort, a short warm-up call), a cosine one per count.
    space = make_space("pid+spline60", ("yd1",), band=100.0)
    cfg = TuneConfig(learning_rate=0.05, step_cap=0.3, start_step_scales=(1.0, 4.0))
    keys = {static_part(method_of(dataclasses.replace(cfg, steps=k), space)) for k in (2, 30)}
    assert len(keys) == 1
    cos = dataclasses.replace(cfg, lr_schedule="cosine", lr_warmup_steps=1)
    keys = {static_part(method_of(dataclasses.replace(cos, steps=k), space)) for k in (2, 30)}
    assert len(keys) == 2


def test_cosine_schedule_follows_warmup_then_cosine_to_the_final_fraction():
    lr, warm, decay, final = 0.5, 3, 10, 0.1
    grads, params = _grads(14, 2, 5, seed=2), jnp.zeros((2, 5))
    direction = _run(optax.scale_by_adam(), grads, params)  # the un-scaled Adam direction
    got = _run(build_injected(Method(lr, schedule="cosine", warmup_steps=warm, decay_steps=decay,
                            final_fraction=final)), grads, params)  # fmt: skip
    for k, (d, g) in enumerate(zip(direction, got, strict=True)):
        if k < warm:
            rate = lr * k / warm
        elif k <= decay:
            c = 0.5 * (1 + math.cos(math.pi * (k - warm) / (decay - warm)))
            rate = lr * (final + (1 - final) * c)
        else:
            rate = lr * final
        # optax evaluates its schedules in float32 (its int32 step count): a relative 1e-7.
        np.testing.assert_allclose(g, -rate * d, rtol=1e-6, atol=1e-300)


def test_cap_and_schedule_work_inside_the_per_member_rollback():
    method = Method(0.2, step_cap=0.3, schedule="cosine", warmup_steps=1, decay_steps=5)
    inner = build_injected(method)
    tx = rollback_nonfinite(inner, shrink=0.5)
    params = jnp.zeros((3, 50))
    state = tx.init(params)
    g = jnp.ones((3, 50)).at[1, 0].set(jnp.nan)
    for _ in range(3):
        u, state = tx.update(g, state, params, value=jnp.zeros(3))
        params = optax.apply_updates(params, u)
    norms = np.linalg.norm(np.asarray(params), axis=1)
    assert norms[1] == 0.0  # the NaN member never moved
    assert 0.0 < norms[0] <= 2 * 0.3 * (1 + 1e-12)  # two steps after the zero warm-up one
    np.testing.assert_array_equal(params[0], params[2])
    state = reset_members(inner, state, jnp.asarray([False, True, False]), params)
    assert float(state.scale[1]) == 1.0


@pytest.mark.parametrize(
    "field,value",
    [("step_cap", 0.0), ("step_cap", float("nan")), ("lr_schedule", "linear"),
     ("lr_warmup_steps", -1), ("lr_warmup_steps", 2.5), ("lr_final_fraction", 1.5),
     ("step_cap_groups", "field")],
)  # fmt: skip
def test_bad_settings_name_the_value(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(TuneConfig(), **{field: value}).validate()
    with pytest.raises(ValueError, match="lr_warmup_steps"):  # the warm-up must end in time
        TuneConfig(steps=10, lr_schedule="cosine", lr_warmup_steps=10).validate()


def test_step_cap_reaches_the_tuner():
    # Three exact steps with each of the 3 gains' steps at most 0.01 in θ (the cap per leaf): the
    # tuned gains stay within 3·√3·0.01 of the start (uncapped, Adam moves each gain by about
    # lr = 0.05 per step: 0.26 in three).
    cfg = TuneConfig(steps=3, n_starts=1, duration=0.3, smoothing=0.0, reseed_at=0.0,
                     learning_rate=0.05, step_cap=0.01)  # fmt: skip
    res = autotune("pid", ["yd1"], mode="per_trajectory", config=cfg)
    space = make_space("pid", ["yd1"], band=cfg.band)
    start = space.theta_of(thesis_gains("pid", "yd1"))
    moved = np.linalg.norm(space.theta_of(res.per_trajectory["yd1"]) - start)
    assert moved <= 3 * math.sqrt(3) * 0.01 * (1 + 1e-9)
