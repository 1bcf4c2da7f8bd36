"""Desired trajectories (reconstructed y_d1..y_d6), registry, samples, and the RMSE of (5.7)."""

import math

import numpy as np
import pytest

from pneujax import REFERENCES, THESIS_TRAJECTORIES, Reference, get_reference, rmse
from pneujax.references import register_reference

SINES = {  # name: (amplitude m, frequency Hz), docs/thesis_reading.md, "Trajectories"
    "yd1": (0.30, 0.1),
    "yd2": (0.30, 0.2),
    "yd3": (0.03, 0.1),
    "yd4": (0.03, 0.2),
}


@pytest.mark.parametrize("name", list(SINES))
def test_sine_values_and_derivatives(name):
    amp, freq = SINES[name]
    fn = get_reference(name).fn
    t = np.linspace(0.0, 20.0, 157)
    y, d1, d2, d3 = (np.asarray(c) for c in fn(t))
    np.testing.assert_allclose(y, 0.38 + amp * np.sin(2 * math.pi * freq * t), rtol=1e-14)
    h = 1e-4
    for lower, higher in [(0, d1), (1, d2), (2, d3)]:
        fd = (np.asarray(fn(t + h)[lower]) - np.asarray(fn(t - h)[lower])) / (2 * h)
        np.testing.assert_allclose(higher, fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name, low, high", [("yd5", 0.10, 0.66), ("yd6", 0.355, 0.405)])
def test_square_waves_start_high_and_switch_every_2_5_s(name, low, high):
    ref = get_reference(name)
    t = np.array([0.0, 1.0, 2.499, 2.5, 3.0, 4.999, 5.0, 7.4, 7.5, 19.999])
    want = [high, high, high, low, low, low, high, high, low, low]
    y, d1, d2, d3 = ref.fn(t)
    np.testing.assert_array_equal(y, want)
    for d in (d1, d2, d3):
        np.testing.assert_array_equal(d, 0.0)


def test_start_positions():
    assert get_reference("yd5").start_position() == 0.10  # a step at t = 0 (docs/thesis_reading.md)
    assert get_reference("yd6").start_position() == 0.355
    for name in SINES:
        assert get_reference(name).start_position() == pytest.approx(0.38)


def test_builtins_are_marked_reconstructed_and_last_20_s():
    assert THESIS_TRAJECTORIES == ("yd1", "yd2", "yd3", "yd4", "yd5", "yd6")
    for name in THESIS_TRAJECTORIES:
        ref = REFERENCES[name]
        assert ref.reconstructed is True
        assert ref.duration == 20.0


def test_sample_shape_and_columns():
    ref = get_reference("yd2")
    s = np.asarray(ref.sample(1.5e-3))
    assert s.shape == (13333, 4)  # round(20 / 1.5e-3)
    t = np.arange(13333) * 1.5e-3
    np.testing.assert_allclose(s[:, 0], 0.38 + 0.30 * np.sin(2 * math.pi * 0.2 * t), rtol=1e-14)
    np.testing.assert_allclose(
        s[:, 1], 0.30 * 2 * math.pi * 0.2 * np.cos(2 * math.pi * 0.2 * t), rtol=1e-12, atol=1e-15
    )
    assert np.asarray(ref.sample(0.01, duration=1.0)).shape == (100, 4)
    with pytest.raises(ValueError, match="duration"):
        ref.sample(0.01, duration=0.0)


def test_rmse_hand_values():
    assert float(rmse(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 1.0]))) == pytest.approx(
        math.sqrt(5.0 / 3.0), rel=1e-15
    )
    # batched along the last axis, reference broadcast
    y = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, -1.0, 1.0, -1.0]])
    np.testing.assert_allclose(rmse(y, np.zeros(4)), [0.0, 1.0])
    # in mm as in Table 5.4: a constant 2 mm offset
    assert 1e3 * float(rmse(np.full(10, 0.382), np.full(10, 0.380))) == pytest.approx(2.0)


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError) as info:
        get_reference("yd7")
    msg = str(info.value)
    assert "'yd7'" in msg
    for name in THESIS_TRAJECTORIES:
        assert name in msg


def test_get_reference_passes_a_reference_through():
    ref = get_reference("yd3")
    assert get_reference(ref) is ref


def test_register_reference_refuses_silent_overwrite():
    ref = Reference(
        "test_ramp", lambda t: (0.1 + 0.01 * t, 0.01 + 0 * t, 0 * t, 0 * t), duration=5.0
    )
    try:
        register_reference(ref)
        assert get_reference("test_ramp") is ref
        with pytest.raises(ValueError, match="overwrite"):
            register_reference(ref)
        register_reference(ref, overwrite=True)
    finally:
        REFERENCES.pop("test_ramp", None)
    with pytest.raises(ValueError, match="yd1"):
        register_reference(REFERENCES["yd1"])


def test_reference_rejects_bad_duration():
    with pytest.raises(ValueError, match="duration"):
        Reference("bad", lambda t: (t, t, t, t), duration=-1.0)
    with pytest.raises(ValueError, match="duration"):
        Reference("bad", lambda t: (t, t, t, t), duration=float("nan"))


def test_from_samples_holds_and_differentiates():
    dt = 0.01
    k = np.arange(50)
    ramp = 0.2 + 0.05 * k * dt  # 0.05 m/s
    ref = Reference.from_samples("ramp", ramp, dt, y0=0.2)
    assert ref.duration == pytest.approx(0.5)
    assert ref.start_position() == 0.2
    y, d1, d2, d3 = (np.asarray(c) for c in ref.fn(np.array([0.0, 0.105, 0.2, 0.499, 7.0])))
    np.testing.assert_allclose(
        y, [0.2, 0.2 + 0.05 * 0.10, 0.2 + 0.05 * 0.20, 0.2 + 0.05 * 0.49, 0.2 + 0.05 * 0.49]
    )  # held, clamped after the last sample
    np.testing.assert_allclose(d1, 0.05, rtol=1e-9)
    np.testing.assert_allclose(d2, 0.0, atol=1e-9)
    np.testing.assert_allclose(d3, 0.0, atol=1e-6)
    # a parabola: second difference is exact in the interior
    quad = Reference.from_samples("quad", 0.5 * 2.0 * (k * dt) ** 2, dt)
    _, v, a, _ = quad.fn(np.array([0.2, 0.3]))
    np.testing.assert_allclose(v, [0.4, 0.6], rtol=1e-9)
    np.testing.assert_allclose(a, 2.0, rtol=1e-9)


@pytest.mark.parametrize("bad", [np.zeros((3, 4)), np.zeros(3), np.array([0.0, 1.0, np.nan, 2.0])])
def test_from_samples_rejects_bad_input(bad):
    with pytest.raises(ValueError, match="y_d"):
        Reference.from_samples("bad", bad, 0.01)


def test_registered_restores_the_registry_even_after_an_error():
    from pneujax.references import REFERENCES, Reference, register_reference, registered

    before = dict(REFERENCES)
    mine = Reference.from_samples("mine", [0.3, 0.31, 0.32, 0.33], 1.5e-3)
    with registered(mine):
        assert get_reference("mine") is mine
        register_reference(Reference.from_samples("other", [0.3] * 4, 1.5e-3))
    assert REFERENCES == before  # both gone: the block's own registration too
    with pytest.raises(RuntimeError), registered(mine):
        raise RuntimeError("boom")
    assert REFERENCES == before
    with pytest.raises(ValueError, match="exists"), registered(mine, mine):
        pass
    assert REFERENCES == before
