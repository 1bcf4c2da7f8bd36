"""PlantParams: construction-time validation, and behaviour as a JAX pytree."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pneujax import PlantParams


@pytest.mark.parametrize(
    "field, value",
    [
        ("M", 0.0),
        ("M", -5.8),
        ("A1", -5.0265e-4),
        ("A2", 0.0),
        ("V10", -1.5e-5),
        ("V20", 0.0),
        ("L", -0.76),
        ("c_valve", -0.8e-8),
        ("u_max", 0.0),
        ("Fv", -240.0),
    ],
)
def test_non_positive_field_names_field_and_value(field, value):
    with pytest.raises(ValueError) as info:
        PlantParams(**{field: value})
    msg = str(info.value)
    assert f".{field} " in msg
    assert repr(value) in msg


def test_zero_viscous_friction_is_allowed():
    assert PlantParams(Fv=0.0).Fv == 0.0


@pytest.mark.parametrize("ps", [101325.0, 1.0e5, 2.0e4])
def test_supply_not_above_atmosphere_rejected(ps):
    with pytest.raises(ValueError) as info:
        PlantParams(ps=ps)
    msg = str(info.value)
    assert "ps" in msg and repr(ps) in msg


def test_literal_absolute_supply_reading_is_accepted():
    # docs/thesis_reading.md "Supply pressure": ps=2e5 Pa absolute is the other reading; it is
    # above patm, so valid.
    assert PlantParams(ps=2.0e5).ps == 2.0e5


@pytest.mark.parametrize("b", [0.0, 1.0, -0.1, 1.5])
def test_critical_ratio_outside_unit_interval_rejected(b):
    with pytest.raises(ValueError) as info:
        PlantParams(b=b)
    msg = str(info.value)
    assert ".b " in msg and repr(b) in msg


@pytest.mark.parametrize("b_lam", [0.5, 0.528, 1.0, 1.2])
def test_laminar_ratio_outside_b_to_one_rejected(b_lam):
    with pytest.raises(ValueError) as info:
        PlantParams(b_lam=b_lam)
    msg = str(info.value)
    assert "b_lam" in msg and repr(b_lam) in msg


def test_app_a_critical_ratio_is_accepted():
    assert PlantParams(b=0.582).b == 0.582


@pytest.mark.parametrize("field", ["M", "ps", "b", "Fv", "T"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_rejected(field, bad):
    with pytest.raises(ValueError) as info:
        PlantParams(**{field: bad})
    msg = str(info.value)
    assert f".{field} " in msg
    assert ("nan" if np.isnan(bad) else "inf") in msg


def test_batched_field_validated_elementwise():
    PlantParams(M=np.array([5.0, 6.0]))
    with pytest.raises(ValueError, match=r"PlantParams\.M"):
        PlantParams(M=np.array([5.0, -1.0]))


def test_replace_validates_and_rejects_unknown_fields():
    p = PlantParams()
    assert p.replace(M=7.0).M == 7.0
    assert p.M == 5.8  # frozen: replace returns a copy
    with pytest.raises(ValueError, match="M"):
        p.replace(M=-1.0)
    with pytest.raises(ValueError, match="mass"):
        p.replace(mass=1.0)


def test_defaults_are_the_app_a_and_notes_values():
    p = PlantParams()
    assert (p.A1, p.A2, p.M, p.V10, p.V20, p.L, p.Fv) == (
        5.0265e-4,
        4.5357e-4,
        5.8,
        1.5e-5,
        1.35e-5,
        0.76,
        240.0,
    )
    assert (p.gamma, p.R, p.T, p.rho0, p.patm) == (1.4, 287.05, 293.15, 1.204, 101325.0)
    assert p.ps == pytest.approx(101325.0 + 2.0e5)  # 2 bar gauge (docs/thesis_reading.md)
    assert p.b == 0.528
    assert p.c_valve * p.u_max == pytest.approx(4.0e-8)


def test_every_field_is_a_leaf():
    p = PlantParams()
    leaves, treedef = jax.tree_util.tree_flatten(p)
    assert len(leaves) == len(p._field_names) == 17 + len(EFFECT_FIELDS) + 3  # + vs, σ0, ζ
    q = jax.tree_util.tree_unflatten(treedef, leaves)
    assert q == p


def test_grad_with_respect_to_params():
    def f(p):
        return p.A1 * (p.ps - p.patm) / p.M + 0.0 * p.Fv

    g = jax.grad(f)(PlantParams())
    assert isinstance(g, PlantParams)
    assert float(g.A1) == pytest.approx((3.01325e5 - 101325.0) / 5.8)
    assert float(g.M) == pytest.approx(-5.0265e-4 * 2.0e5 / 5.8**2)
    assert float(g.ps) == pytest.approx(5.0265e-4 / 5.8)
    assert float(g.Fv) == 0.0
    assert float(g.gamma) == 0.0


def test_vmap_over_a_batched_field():
    masses = jnp.array([2.0, 5.8, 10.0])
    batched = PlantParams(M=masses)
    # An in_axes spec is built by unflattening (0 and None are not valid parameter values).
    treedef = jax.tree_util.tree_structure(batched)
    axes = jax.tree_util.tree_unflatten(
        treedef, [0 if f == "M" else None for f in PlantParams._field_names]
    )
    out = jax.vmap(lambda p: p.A1 * 1.0e5 / p.M, in_axes=(axes,))(batched)
    np.testing.assert_allclose(out, 5.0265e-4 * 1.0e5 / np.array([2.0, 5.8, 10.0]), rtol=1e-15)


def test_tree_map_and_tracers_do_not_trigger_validation():
    p = PlantParams()
    # Unflattening bypasses __init__: a negated copy (as optax updates may produce) is allowed...
    neg = jax.tree_util.tree_map(lambda v: -v, p)
    assert neg.M == -5.8
    # ...and tracers pass through jit / grad / vmap without a validation error.
    assert float(jax.jit(lambda q: q.M * 2.0)(p)) == pytest.approx(11.6)
    zeros = jax.tree_util.tree_map(lambda v: jnp.zeros(()), p)
    assert float(jax.jit(lambda q: q.b + q.b_lam)(zeros)) == 0.0


def test_axes_spec_vmaps_over_chosen_fields_only():
    from pneujax import PlantParams as PP

    batch = PP().replace(M=jnp.asarray([4.0, 5.8, 8.0]))
    spec = PP.axes(M=0)
    assert spec.M == 0 and spec.Fv is None
    got = jax.vmap(lambda p: p.M * p.Fv, in_axes=(spec,))(batch)
    np.testing.assert_allclose(np.asarray(got), np.array([4.0, 5.8, 8.0]) * 240.0)
    with pytest.raises(ValueError, match="Mass"):
        PP.axes(Mass=0)


EFFECT_FIELDS = (
    "Fc", "Fs", "sigma1", "valve_wn", "u_deadband", "delay", "c_supply", "c_leak",
    "c_leak_valve", "y_quantum", "p_noise", "p_quantum",
)  # fmt: skip


@pytest.mark.parametrize("field", EFFECT_FIELDS)
def test_unmodelled_effects_are_off_by_default_and_reject_negative_values(field):
    # Off means zero: the chapter-2 model (the neutral value of every effect of issue 9).
    assert float(getattr(PlantParams(), field)) == 0.0
    with pytest.raises(ValueError, match=rf"\.{field} must be >= 0, got -"):
        PlantParams(**{field: -1.0})


@pytest.mark.parametrize("field", ["vs", "sigma0", "valve_zeta"])
def test_effect_shapes_must_be_positive(field):
    with pytest.raises(ValueError, match=rf"\.{field} must be > 0"):
        PlantParams(**{field: 0.0})


def test_breakaway_below_coulomb_is_rejected_but_zero_means_no_peak():
    with pytest.raises(ValueError, match=r"Fs must be 0 .* or >= Fc=20.0 N, got 10.0"):
        PlantParams(Fc=20.0, Fs=10.0)
    assert float(PlantParams(Fc=20.0).Fs) == 0.0
    PlantParams(Fc=20.0, Fs=20.0)  # a flat (Coulomb-only) LuGre law


@pytest.mark.parametrize("delay", [0.5, 9.0, 2.0000001])
def test_delay_must_be_whole_samples_within_the_buffer(delay):
    with pytest.raises(ValueError, match=r"delay must be a whole number of samples in 0\.\.8"):
        PlantParams(delay=delay)


def test_dead_band_must_leave_part_of_the_stroke():
    with pytest.raises(ValueError, match=r"u_deadband must be < u_max=5.0 V, got 5.0"):
        PlantParams(u_deadband=5.0)
    PlantParams(u_deadband=4.9)


def test_test_bed_preset_turns_every_effect_on_and_takes_overrides():
    p = PlantParams.test_bed()
    for field in EFFECT_FIELDS:
        assert float(getattr(p, field)) > 0.0, field
    assert float(p.Fs) >= float(p.Fc)
    # published ranges it was calibrated within (docs/thesis_reading.md "Unmodelled effects"):
    # spool 80-150 Hz, 1-3 samples
    assert 2 * np.pi * 80 <= float(p.valve_wn) <= 2 * np.pi * 150
    assert 1 <= float(p.delay) <= 3
    assert float(PlantParams.test_bed(M=7.0).M) == 7.0
    with pytest.raises(ValueError, match="unknown PlantParams field"):
        PlantParams.test_bed(mass=7.0)
    with pytest.raises(ValueError, match=r"\.Fc must be >= 0"):
        PlantParams.test_bed(Fc=-1.0)
