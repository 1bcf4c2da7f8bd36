"""The extended plant (issue 9): accuracy against an independent Radau solution, and each effect.

The reference (tests/_reference_plant.py) is plain numpy + scipy written from the equations of
docs/thesis_reading.md "Unmodelled effects" and shares no code with ``pneujax``. Horizons are
short windows of App. A's signals around a command reversal (the Radau reference costs ~10 ms per
sample), so that stick, dead band, spool and the delay are all crossed.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference_plant import TS as REF_TS
from _reference_plant import ReferencePlant, RefParams
from _reference_plant import rest_state as ref_rest_state

import pneujax as pj

EFFECTS = dict(
    Fc=15.0,
    Fs=20.0,
    vs=0.01,
    sigma0=1e5,
    sigma1=300.0,
    valve_wn=2 * np.pi * 100,
    valve_zeta=0.8,
    u_deadband=0.1,
    delay=2.0,
    c_supply=3e-8,
    c_leak=1e-11,
    c_leak_valve=5e-12,
)
"""Every plant effect on, at plausible values (docs/thesis_reading.md "Unmodelled effects")."""

P_ALL = pj.PlantParams(**EFFECTS)
REF_ALL = RefParams(**{**EFFECTS, "delay": int(EFFECTS["delay"])})

# (signal, start time s, samples): a window of 0.18 s around a command reversal of each App. A
# signal, started from rest (the piston reaches 0.05–0.35 m/s before the reversal).
WINDOWS = (
    ("u1", 0.40, 120),  # 1 Hz sine: +2.9 V falling through 0 at 0.5 s
    ("u2", 0.90, 120),  # 0.5 Hz sine: +0.8 V falling through 0 at 1 s
    ("u3", 4.90, 120),  # 0.1 Hz sine: 0.16 V falling through the 0.1 V dead band at 5 s
    ("u4", 0.45, 120),  # 1 Hz square: +5 V, −5 V at 0.5 s
    ("u5", 0.90, 120),  # 0.5 Hz square: +5 V, −5 V at 1 s
    ("u6", 9.90, 120),  # 0.1 Hz square: −5 V, +5 V at 10 s
)
MOVES = {"u1": 0.02, "u2": 0.01, "u3": 5e-5, "u4": 0.01, "u5": 0.02, "u6": 0.02}
"""Travel (m) the Radau solution makes in each window: u3's 0.16 V barely opens the valve past
the dead band, so the piston stays in presliding (≈ 0.14 mm), a stiction check of its own."""
Y0 = 0.38
N_SHORT, N_LONG = 120, 360
"""The two run lengths (samples) of this file: each open-loop length compiles once."""


def test_reference_timebase_is_the_plants():
    assert REF_TS == pj.TS


@pytest.fixture(scope="module")
def window_commands():
    return [pj.appendix_a_signal(name, t0 + np.arange(n) * pj.TS) for name, t0, n in WINDOWS]


@pytest.fixture(scope="module")
def radau_windows(window_commands):
    plant = ReferencePlant(REF_ALL)
    x0 = ref_rest_state(Y0, REF_ALL)
    return [plant.run(u, x0) for u in window_commands]


@pytest.fixture(scope="module")
def window_errors(window_commands, radau_windows):
    """Max abs error of (y m, v m/s, p1 Pa, p2 Pa) per window, default 2 substeps."""
    x0 = jnp.asarray(pj.rest_state(Y0, P_ALL))
    out = []
    for u, ref in zip(window_commands, radau_windows, strict=True):
        res = pj.open_loop(jnp.asarray(u), x0, P_ALL)
        traj = np.concatenate([np.asarray(res.x), np.asarray(res.x_final)[None]], axis=0)
        out.append(np.abs(traj[: len(ref), :4] - ref[:, :4]).max(axis=0))
    return np.array(out)


def test_reference_windows_stay_off_the_stops_and_move(radau_windows):
    for (name, _, n), ref in zip(WINDOWS, radau_windows, strict=True):
        assert len(ref) == n + 1, f"{name}: end-stop contact in the window"
        assert np.ptp(ref[:, 0]) > MOVES[name], f"{name}: the piston hardly moves"


@pytest.mark.parametrize("i, name", [(i, w[0]) for i, w in enumerate(WINDOWS)])
def test_all_effects_accuracy_against_radau(window_errors, i, name):
    e = window_errors[i]
    print(
        f"{name}: |Δy| {e[0] * 1e3:.5f} mm, |Δp1| {e[2] / 1e3:.4f} kPa, |Δp2| {e[3] / 1e3:.4f} kPa"
    )
    assert e[0] < 1e-4, f"{name}: position error {e[0] * 1e3:.4f} mm"
    assert e[2] < 1e3 and e[3] < 1e3, f"{name}: pressure errors {e[2]:.1f}, {e[3]:.1f} Pa"


ALONE = {
    # One effect at a time, exaggerated so that a wrong term would show far above the limits.
    "leaks": (dict(c_leak=2e-9, c_leak_valve=1e-9), "u3", 4.90, [Y0, 0.0, 2.6e5, 1.3e5]),
    "supply": (dict(c_supply=1e-8), "u4", 0.45, None),
    "dead band": (dict(u_deadband=1.0), "u1", 0.40, None),
    "spool": (dict(valve_wn=2 * np.pi * 20, valve_zeta=0.3), "u4", 0.45, None),
    "stribeck": (dict(Fc=30.0, Fs=45.0, vs=0.005, sigma0=1e6, sigma1=100.0), "u2", 0.90, None),
    "delay": (dict(delay=3, valve_wn=2 * np.pi * 80), "u6", 9.90, None),
}


@pytest.mark.parametrize("effect", list(ALONE))
def test_each_effect_alone_against_radau(effect):
    fields, name, t0, x0 = ALONE[effect]
    ref_p = RefParams(**fields)
    params = pj.PlantParams(**{k: float(v) for k, v in fields.items()})
    x0 = ref_rest_state(Y0, ref_p) if x0 is None else np.asarray(x0)
    u = pj.appendix_a_signal(name, t0 + np.arange(N_SHORT) * pj.TS)
    ref = ReferencePlant(ref_p).run(u, x0)
    assert len(ref) == N_SHORT + 1 and np.ptp(ref[:, 0]) > 0.01
    res = pj.open_loop(jnp.asarray(u), jnp.asarray(x0), params)
    traj = np.concatenate([np.asarray(res.x), np.asarray(res.x_final)[None]], axis=0)
    e = np.abs(traj - ref[:, :4]).max(axis=0)
    print(f"{effect}: |Δy| {e[0] * 1e3:.5f} mm, |Δp| {max(e[2], e[3]) / 1e3:.4f} kPa")
    assert e[0] < 1e-4, f"{effect}: position error {e[0] * 1e3:.4f} mm"
    assert e[2] < 1e3 and e[3] < 1e3, f"{effect}: pressure errors {e[2]:.1f}, {e[3]:.1f} Pa"


# ---------------------------------------------------------------------------------------------
# Stiction (issue 9's required test)

STICK = dict(Fc=15.0, Fs=20.0, vs=0.01, sigma0=1e5, sigma1=826.0)
"""LuGre only; σ1 = 2·0.7·sqrt(σ0 M) − Fv (the usual choice, ζ = 0.7: docs/thesis_reading.md
"Unmodelled effects")."""
N_STICK = N_LONG  # 0.54 s; the bristle mode (≈ 131 rad/s, ζ ≈ 0.7) settles in ≈ 0.05 s


def _preloaded(frac, p: RefParams):
    """At rest at y = Y0, valve closed, pressures giving a pneumatic force ``frac · Fs`` (N)."""
    p2 = 2.0e5
    p1 = p.patm + (p.A2 * (p2 - p.patm) + frac * p.Fs) / p.A1
    return np.array([Y0, 0.0, p1, p2])


def presliding_bound(force, p: RefParams):
    """Displacement (m) of a stuck piston under a slowly applied ``force < Fs`` (N).

    For ``|v| ≪ vs``, ``g = Fs`` and ``dz/dy = 1 − σ0 z / Fs``; from ``z = 0`` to the static
    deflection ``z = F/σ0`` this integrates to ``Δy = (Fs/σ0) ln(Fs / (Fs − F))`` (0.32 mm at
    ``F = 0.8 Fs``; ``→ F/σ0`` for ``F ≪ Fs``). A step load overshoots; 2× covers it.
    """
    return p.Fs / p.sigma0 * np.log(p.Fs / (p.Fs - abs(force)))


@pytest.fixture(scope="module")
def stick_runs():
    params = pj.PlantParams(**STICK)
    ref_p = RefParams(**STICK)
    fracs = np.array([0.8, -0.8, 1.3, -1.3])
    x0s = jnp.asarray(np.stack([_preloaded(f, ref_p) for f in fracs]))
    u = jnp.zeros(N_STICK)
    x = np.stack([np.asarray(pj.open_loop(u, x0, params).x) for x0 in x0s])
    return fracs, x, ref_p


def test_stiction_below_breakaway_holds_the_piston(stick_runs):
    fracs, x, p = stick_runs
    bound = 2.0 * presliding_bound(0.8 * p.Fs, p)
    for i in (0, 1):
        d = x[i, :, 0] - Y0
        print(
            f"{fracs[i]:+.1f} Fs: max |Δy| {np.abs(d).max() * 1e3:.4f} mm (bound {bound * 1e3:.3f})"
        )
        assert np.abs(d).max() < bound
        assert np.sign(d[-1]) == np.sign(fracs[i])  # presliding in the direction of the force
        tail = np.abs(x[i, -N_STICK // 3 :, 1])
        assert tail.max() < 1e-6 * np.abs(x[i, :, 1]).max() + 1e-9  # velocity has decayed
        assert np.ptp(x[i, -N_STICK // 3 :, 0]) < 1e-9  # no creep once stuck


def test_stiction_above_breakaway_slides(stick_runs):
    fracs, x, p = stick_runs
    bound = 2.0 * presliding_bound(0.8 * p.Fs, p)
    for i in (2, 3):
        d = x[i, :, 0] - Y0
        print(f"{fracs[i]:+.1f} Fs: slides {np.abs(d).max() * 1e3:.2f} mm")
        assert np.sign(d[-1]) == np.sign(fracs[i])
        assert np.abs(d).max() > 10 * bound, f"{fracs[i]} Fs: only {np.abs(d).max() * 1e3} mm"


def test_stiction_run_against_radau(stick_runs):
    fracs, x, p = stick_runs
    ref = ReferencePlant(p).run(np.zeros(N_STICK), _preloaded(fracs[0], p))
    assert len(ref) == N_STICK + 1
    err = np.abs(x[0, :, :4] - ref[:N_STICK, :4]).max(axis=0)
    assert err[0] < 1e-5, f"position {err[0] * 1e3:.5f} mm"  # 2 % of the presliding motion
    assert err[2] < 1e2 and err[3] < 1e2, err


def test_reference_with_effects_off_is_the_chapter2_reference():
    # The extended reference reduces to tests/test_integrator.py's (written separately).
    from test_integrator import radau_reference

    u = pj.appendix_a_signal("u4", 0.45 + np.arange(60) * pj.TS)
    x0 = ref_rest_state(Y0, RefParams())
    ours = ReferencePlant(RefParams()).run(u, x0)
    theirs = radau_reference(u, x0)
    assert np.abs(ours[:, 4]).max() == 0.0  # no bristle
    err = np.abs(ours[:, :4] - theirs).max(axis=0)
    assert np.all(err < [1e-9, 1e-8, 1.0, 1.0]), err


# ---------------------------------------------------------------------------------------------
# Neutral values: exactly the chapter-2 model

SNAPSHOT = np.load(pathlib.Path(__file__).with_name("data") / "chapter2_snapshot.npz")
NEUTRAL = {
    # Each effect switched off by its neutral value while its other fields are NOT at default.
    "friction": dict(Fc=0.0, Fs=0.0, vs=0.03, sigma0=3e5, sigma1=500.0),
    "spool": dict(valve_wn=0.0, valve_zeta=0.4),
    "dead band": dict(u_deadband=0.0),
    "delay": dict(delay=0.0),
    "supply": dict(c_supply=0.0),
    "leaks": dict(c_leak=0.0, c_leak_valve=0.0),
    "sensors": dict(y_quantum=0.0, p_noise=0.0, p_quantum=0.0),
}


def _open_runs(params):
    t = np.arange(SNAPSHOT["open_u1_x"].shape[0]) * pj.TS
    u = jnp.asarray(np.stack([pj.appendix_a_signal(n, t) for n in pj.APPENDIX_A_SIGNALS]))
    x0 = jnp.asarray(pj.rest_state(Y0, pj.PlantParams()))
    res = [pj.open_loop(ui, x0, params) for ui in u]
    return np.stack([np.asarray(r.x) for r in res]), np.stack([np.asarray(r.mdot) for r in res])


ROUND_OFF = dict(rtol=1e-12, atol=1e-9)
"""Against the base model's snapshot: XLA may order the extended program's floating-point
operations differently (measured: 1-ulp differences, 3e-11 Pa, on a few samples)."""


def _all_neutral():
    return {k: v for d in NEUTRAL.values() for k, v in d.items()}


@pytest.fixture(scope="module")
def default_open_runs():
    return _open_runs(pj.PlantParams())


def test_default_plant_is_the_chapter2_model_open_loop(default_open_runs):
    x, mdot = default_open_runs
    for i, name in enumerate(pj.APPENDIX_A_SIGNALS):
        np.testing.assert_allclose(x[i], SNAPSHOT[f"open_{name}_x"], **ROUND_OFF, err_msg=name)
        np.testing.assert_allclose(
            mdot[i], SNAPSHOT[f"open_{name}_mdot"], rtol=1e-12, atol=1e-18, err_msg=name
        )


@pytest.mark.parametrize("effect", list(NEUTRAL) + ["all"])
def test_neutral_values_are_bit_identical_to_the_default(default_open_runs, effect):
    fields = _all_neutral() if effect == "all" else NEUTRAL[effect]
    x, mdot = _open_runs(pj.PlantParams(**fields))
    np.testing.assert_array_equal(x, default_open_runs[0])
    np.testing.assert_array_equal(mdot, default_open_runs[1])


def test_neutral_values_are_the_chapter2_model_closed_loop():
    runs = {}
    for label, params in (
        ("default", pj.PlantParams()),
        ("neutral", pj.PlantParams(**_all_neutral())),
    ):
        for ctrl, traj in (("npid", "yd5"),):  # the most complex loop (one compilation)
            r = pj.simulate(ctrl, pj.thesis_gains(ctrl, traj), traj, params, duration=2.0)
            runs[label, ctrl, traj] = r
            for f in ("y", "u", "p1", "p2"):
                np.testing.assert_allclose(
                    np.asarray(getattr(r, f))[::5],
                    SNAPSHOT[f"closed_{ctrl}_{traj}_{f}"],
                    **ROUND_OFF,
                    err_msg=f"{label} {ctrl} {traj} {f}",
                )
    for (label, ctrl, traj), r in runs.items():
        if label == "neutral":
            d = runs["default", ctrl, traj]
            for f in ("y", "u", "p1", "p2"):
                np.testing.assert_array_equal(getattr(r, f), getattr(d, f))


# ---------------------------------------------------------------------------------------------
# Delay, dead band


def test_delay_shifts_the_response_by_whole_samples():
    # From rest with no pneumatic force (p1 = p2 = patm) nothing moves until the command
    # arrives, so every effect but the leaks (which would move it) may be on.
    fields = {k: v for k, v in EFFECTS.items() if k not in ("c_leak", "c_leak_valve")}
    x0 = jnp.asarray([Y0, 0.0, 101325.0, 101325.0])
    u = jnp.asarray(pj.appendix_a_signal("u1", np.arange(N_LONG) * pj.TS))
    runs = {
        d: np.asarray(pj.open_loop(u, x0, pj.PlantParams(**{**fields, "delay": float(d)})).x)
        for d in (0, 1, 2, 3)
    }
    assert np.ptp(runs[0][:, 0]) > 1e-3  # it moves
    for d in (1, 2, 3):
        np.testing.assert_array_equal(runs[d][:d], np.broadcast_to(np.asarray(x0), (d, 4)))
        np.testing.assert_array_equal(runs[d][d:], runs[0][:-d], err_msg=f"delay {d}")


@pytest.mark.parametrize("wn", [0.0, 2 * np.pi * 100])
def test_dead_band_blocks_small_commands(wn):
    params = pj.PlantParams(u_deadband=0.1, valve_wn=wn)
    x0 = jnp.asarray(pj.rest_state(Y0, params, p2=1.6e5))
    for u in (0.09, -0.09, 0.0):
        r = pj.open_loop(jnp.full(N_SHORT, u), x0, params)
        assert np.all(np.asarray(r.mdot) == 0.0), f"u = {u} V lets air through"
    for u in (0.12, -0.12):  # just past the band it flows
        r = pj.open_loop(jnp.full(N_SHORT, u), x0, params)
        assert np.abs(np.asarray(r.mdot)[-1]).min() > 1e-6, f"u = {u} V: no flow"


def test_dead_band_keeps_the_full_opening_conductance():
    x0 = jnp.asarray(pj.rest_state(Y0, pj.PlantParams(), p2=1.6e5))
    with_db = pj.open_loop(jnp.full(N_SHORT, 5.0), x0, pj.PlantParams(u_deadband=0.3))
    without = pj.open_loop(jnp.full(N_SHORT, 5.0), x0, pj.PlantParams())
    np.testing.assert_allclose(np.asarray(with_db.x), np.asarray(without.x), rtol=1e-12)
    # and halfway: opening (2.5 − 0.3)·5/4.7 V, i.e. 2.340 V of an ideal valve
    half = pj.open_loop(jnp.full(N_SHORT, 2.5), x0, pj.PlantParams(u_deadband=0.3))
    ideal = pj.open_loop(jnp.full(N_SHORT, 2.2 * 5 / 4.7), x0, pj.PlantParams())
    np.testing.assert_allclose(np.asarray(half.x), np.asarray(ideal.x), rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# Sensors


def test_quantised_measurement_has_straight_through_gradient():
    from pneujax.plant import measure, plant_init

    params = pj.PlantParams(y_quantum=1e-5, p_quantum=244.140625)
    exact = pj.PlantParams()
    x = jnp.asarray([0.3812345678, 0.1, 2.345678e5, 1.876543e5])

    def f(x, p):
        y, p1, p2 = measure(plant_init(x), p)
        return 3.0 * y + 1e-5 * p1 - 2e-5 * p2, (y, p1, p2)

    (val, meas), g = jax.value_and_grad(f, has_aux=True)(x, params)
    (_, meas0), g0 = jax.value_and_grad(f, has_aux=True)(x, exact)
    # Values on the grid, within half a quantum of the truth
    for m, m0, q in zip(meas, meas0, (1e-5, 244.140625, 244.140625), strict=True):
        assert abs(float(m) / q - round(float(m) / q)) < 1e-6
        assert abs(float(m) - float(m0)) <= q / 2 + 1e-12
        assert float(m) != float(m0)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(g0))
    np.testing.assert_array_equal(np.asarray(g), [3.0, 0.0, 1e-5, -2e-5])


def test_sensor_noise_is_seeded_by_the_key():
    params = pj.PlantParams(p_noise=500.0, p_quantum=244.140625, y_quantum=5e-6)
    g = pj.thesis_gains("npid", "yd3")

    def run(key):
        return np.asarray(pj.simulate("npid", g, "yd3", params, duration=2.0, key=key).u)

    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    a, b, c = run(k1), run(k1), run(k2)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    np.testing.assert_array_equal(run(None), run(jax.random.PRNGKey(0)))  # no key: key 0
    quiet = params.replace(p_noise=0.0)
    u1 = pj.simulate("npid", g, "yd3", quiet, duration=2.0, key=k1).u
    u2 = pj.simulate("npid", g, "yd3", quiet, duration=2.0, key=k2).u
    np.testing.assert_array_equal(np.asarray(u1), np.asarray(u2))  # no noise: key irrelevant
