"""Controllers of ch. 3 against hand-computed samples, smoothing surrogates, registry and tables."""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pneujax as pj
from pneujax.controllers import (
    CONTROLLERS,
    NPID,
    PID,
    SMC,
    SMC_TABLE_COLUMNS,
    SMOOTHING_SCALES,
    NPIDGains,
    PIDGains,
    SMCGains,
    get_controller,
    make_pid,
    smooth_clip,
    smooth_sign,
    thesis_gains,
)
from pneujax.controllers.npid import npid_terms


def arr(*v):
    return jnp.asarray(v, dtype=jnp.float64)


def run_steps(ctrl, gains, meas_seq, ref_seq, dt, smoothing=0.0):
    state = ctrl.init(gains, meas_seq[0], ref_seq[0], dt)
    us, states = [], [state]
    for m, r in zip(meas_seq, ref_seq, strict=True):
        u, state = ctrl.step(gains, state, m, r, dt, smoothing)
        us.append(float(u))
        states.append(state)
    return us, states


# --- PID (3.1) -------------------------------------------------------------------------------


def test_pid_hand_computed():
    g = PIDGains(kp=2.0, ki=3.0, kd=0.5)
    dt = 0.01
    ys, yds = (0.30, 0.32, 0.35), (0.40, 0.41, 0.43)
    meas = [arr(y, 2e5, 2e5) for y in ys]
    refs = [arr(yd, 0.0, 0.0, 0.0) for yd in yds]
    us, states = run_steps(PID, g, meas, refs, dt)
    e0, e1, e2 = -0.10, -0.09, -0.08
    # k = 0: I_0 = 0, e_{-1} = e_0 so d_0 = 0.
    assert us[0] == pytest.approx(-(2.0 * e0))
    # k = 1: I_1 = e_0 dt, d_1 = (e_1 - e_0)/dt = 1.
    assert us[1] == pytest.approx(-(2.0 * e1 + 3.0 * (e0 * dt) + 0.5 * 1.0))
    # k = 2: I_2 = (e_0 + e_1) dt, d_2 = (e_2 - e_1)/dt = 1.
    assert us[2] == pytest.approx(-(2.0 * e2 + 3.0 * (e0 + e1) * dt + 0.5 * 1.0))
    assert float(states[3].integral) == pytest.approx((e0 + e1 + e2) * dt)
    assert float(states[3].e_prev) == pytest.approx(e2)


def test_pid_derivative_filter_and_saturation():
    tau, dt = 0.02, 0.01
    g = PIDGains(kp=0.0, ki=0.0, kd=1.0, tau_d=tau)
    meas = [arr(y, 2e5, 2e5) for y in (0.0, 0.01, 0.01)]
    refs = [arr(0.0, 0.0, 0.0, 0.0)] * 3
    us, _ = run_steps(PID, g, meas, refs, dt)
    d1 = (0.01 - 0.0) / (tau + dt)  # backward Euler of τ ḋ + d = ė
    d2 = (tau * d1 + 0.0) / (tau + dt)
    assert us == pytest.approx([0.0, -d1, -d2])
    # Saturation to ±u_max.
    g = PIDGains(kp=1000.0, ki=0.0, kd=0.0, u_max=5.0)
    for y, expected in ((0.1, -5.0), (-0.1, 5.0)):
        m, r = arr(y, 2e5, 2e5), arr(0.0, 0.0, 0.0, 0.0)
        u, _ = PID.step(g, PID.init(g, m, r, dt), m, r, dt, 0.0)
        assert float(u) == expected


def test_pid_anti_windup_option():
    aw = make_pid(anti_windup=True)
    assert aw.name == "pid_aw" and "pid_aw" not in CONTROLLERS
    g = PIDGains(kp=1000.0, ki=10.0, kd=0.0)
    m, r, dt = arr(0.1, 2e5, 2e5), arr(0.0, 0.0, 0.0, 0.0), 0.01
    _, s_plain = PID.step(g, PID.init(g, m, r, dt), m, r, dt, 0.0)
    _, s_aw = aw.step(g, aw.init(g, m, r, dt), m, r, dt, 0.0)
    assert float(s_plain.integral) == pytest.approx(0.1 * dt)  # winds up (the thesis' law)
    assert float(s_aw.integral) == 0.0  # frozen: saturated low and e > 0 pushes further down


# --- SMC (3.2)-(3.8) -------------------------------------------------------------------------


def test_smc_hand_computed():
    g = SMCGains(phi=2.0, k_s=3.0, lam=4.0, n0=10.0, d2=5.0, d1=20.0)
    dt = 0.1
    meas = [arr(y, 2e5, 2e5) for y in (0.50, 0.52, 0.53)]
    refs = [arr(0.40, 0.1, 0.2, 0.3), arr(0.41, 0.1, 0.2, 0.3), arr(0.42, 0.1, 0.0, 0.0)]
    us, states = run_steps(SMC, g, meas, refs, dt)
    # k = 0: at rest, v = a = 0; s = (0 - 0.2) + 8 (0 - 0.1) + 16 (0.1) = 0.6, sat(0.3) = 0.3.
    u_eq0 = (0.3 + 0 + 0 - 8 * (0 - 0.2) - 16 * (0 - 0.1)) / 10
    assert us[0] == pytest.approx(u_eq0 - 3.0 * 0.3)
    # k = 1: v = 0.2, a = 2; s = 1.8 + 0.8 + 1.76 = 4.36 > φ, sat = 1.
    u_eq1 = (0.3 + 5 * 2.0 + 20 * 0.2 - 8 * (2.0 - 0.2) - 16 * (0.2 - 0.1)) / 10
    assert us[1] == pytest.approx(u_eq1 - 3.0)
    # k = 2: v = 0.1, a = -1; s = -1 + 0 + 16 (0.11) = 0.76, sat = 0.38.
    u_eq2 = (0.0 + 5 * (-1.0) + 20 * 0.1 - 8 * (-1.0) - 16 * 0.0) / 10
    assert us[2] == pytest.approx(u_eq2 - 3.0 * 0.38)
    assert float(states[3].y_prev) == pytest.approx(0.53)
    assert float(states[3].v_prev) == pytest.approx(0.1)


def test_smc_output_saturates():
    g = SMCGains(phi=1.0, k_s=100.0, lam=4.0)
    m, r = arr(0.5, 2e5, 2e5), arr(0.3, 0.0, 0.0, 0.0)
    u, _ = SMC.step(g, SMC.init(g, m, r, 1.5e-3), m, r, 1.5e-3, 0.0)
    assert float(u) == -5.0


# --- cascade NPID (3.9)-(3.25) ---------------------------------------------------------------

NPID_G = NPIDGains(
    k_beta_f=2.0, k_beta_y=3.0, k_gamma_f=0.5, k_gamma_y=0.25, k_py=10.0, lam_y=4.0,
    lam_z=5.0, k_d=6.0, kappa=1.0, k_pf=0.01, A1=1e-3, A2=5e-4, patm=1e5, u_max=5.0,
)  # fmt: skip


def test_npid_hand_computed_and_state_evolution():
    g, dt = NPID_G, 0.01
    meas = [arr(0.20, 2e5, 2.5e5), arr(0.21, 2e5, 2.4e5), arr(0.22, 2.1e5, 2.4e5)]
    refs = [arr(0.25, 0.1, 0, 0), arr(0.26, 0.1, 0, 0), arr(0.27, 0.1, 0, 0)]
    us, st = run_steps(NPID, g, meas, refs, dt)
    e = math.exp(-0.01)
    # init: ŷ = y(0), s_d(0) = s_y(0) = -ẏ_d + λ_y (y - y_d) = -0.1 + 4 (-0.05) = -0.3.
    assert float(st[0].y_hat) == 0.20
    assert float(st[0].s_d) == pytest.approx(-0.3)
    # k = 0: z = 0, ŷ' = 0.1 + 0.2 - 0.3 = 0, s_y1 = 0, s_o = 0 → x_fd = 0;
    # x_f = 1e-3 (1e5) - 5e-4 (1.5e5) = 25 N, s_f = 25, u = -0.25 V.
    assert us[0] == pytest.approx(-0.25)
    assert float(st[1].y_hat) == pytest.approx(0.20)
    assert float(st[1].int_z) == 0.0
    assert float(st[1].sigma_y) == 0.0  # k_βy·0 + sign(0) = 0
    assert float(st[1].sigma_f) == pytest.approx(0.01 * (2 * 25 + 1))
    assert float(st[1].s_d) == pytest.approx(-0.3 * e)
    # k = 1: z = 0.01, ŷ - y_d = -0.06, s_d = -0.3 e.
    sd1 = -0.3 * e
    yhat_dot1 = 0.1 + 4 * 0.06 + sd1 + 6 * 5 * 0.0 + 5 * 0.01 + 6 * 0.01
    s_y1_1 = yhat_dot1 - 0.1 - 4 * 0.06 - sd1  # = 0.11
    yr1 = 0.1 + 4 * 0.06 + sd1 - 0.25 * 0.0
    yo1 = yhat_dot1 - 5 * 0.01
    s_o1 = yo1 - yr1  # = 0.06
    x_fd1 = -10 * s_o1
    x_f1 = 1e-3 * 1e5 - 5e-4 * 1.4e5  # 30 N
    sigma_f1 = 0.01 * (2 * 25 + 1)
    s_f1 = (x_f1 - x_fd1) + 0.5 * sigma_f1
    assert s_y1_1 == pytest.approx(0.11) and s_o1 == pytest.approx(0.06)
    assert us[1] == pytest.approx(-0.01 * s_f1)
    y_hat2 = 0.20 + dt * yhat_dot1
    sigma_y2 = dt * (3 * 0.11 + 1)
    sigma_f2 = sigma_f1 + dt * (2 * (x_f1 - x_fd1) + 1)
    assert float(st[2].y_hat) == pytest.approx(y_hat2)
    assert float(st[2].int_z) == pytest.approx(dt * 0.01)
    assert float(st[2].sigma_y) == pytest.approx(sigma_y2)
    assert float(st[2].sigma_f) == pytest.approx(sigma_f2)
    # k = 2: all integrals now enter.
    sd2 = -0.3 * e * e
    z2 = 0.22 - y_hat2
    eh2 = y_hat2 - 0.27
    int_z2 = dt * 0.01
    yhat_dot2 = 0.1 - 4 * eh2 + sd2 + 6 * 5 * int_z2 + 5 * z2 + 6 * z2
    s_y1_2 = yhat_dot2 - 0.1 + 4 * eh2 - sd2
    yr2 = 0.1 - 4 * eh2 + sd2 - 0.25 * sigma_y2
    s_o2 = (yhat_dot2 - 5 * z2) - yr2
    x_f2 = 1e-3 * 1.1e5 - 5e-4 * 1.4e5  # 40 N
    dx_f2 = x_f2 + 10 * s_o2
    s_f2 = dx_f2 + 0.5 * sigma_f2
    assert us[2] == pytest.approx(-0.01 * s_f2)
    assert float(st[3].sigma_y) == pytest.approx(sigma_y2 + dt * (3 * s_y1_2 + 1))
    assert float(st[3].y_hat) == pytest.approx(y_hat2 + dt * yhat_dot2)
    assert float(st[3].int_z) == pytest.approx(int_z2 + dt * z2)
    terms = npid_terms(g, st[2], meas[2], refs[2], dt)
    assert float(terms.s_y1) == pytest.approx(s_y1_2)
    assert float(terms.x_f) == pytest.approx(40.0)


def test_npid_uses_piston_force_of_gains_areas():
    g = thesis_gains("npid", "yd1")
    p = pj.PlantParams()
    m = arr(0.3, 2.3e5, 1.9e5)
    t = npid_terms(g, NPID.init(g, m, arr(0.3, 0, 0, 0), 1.5e-3), m, arr(0.3, 0, 0, 0), 1.5e-3)
    assert float(t.x_f) == pytest.approx(float(pj.piston_force(2.3e5, 1.9e5, p)))


# --- smoothing surrogates --------------------------------------------------------------------


def test_smooth_sign_and_clip():
    x = jnp.linspace(-3.0, 3.0, 13)
    np.testing.assert_array_equal(smooth_sign(x, 0.0, 1.0), jnp.sign(x))
    np.testing.assert_allclose(smooth_sign(x, 0.5, 2.0), jnp.tanh(x / 1.0))
    np.testing.assert_array_equal(smooth_clip(x, -1.0, 1.0, 0.0, 1.0), jnp.clip(x, -1, 1))
    w = 0.1
    soft = smooth_clip(x, -1.0, 1.0, w, 1.0)
    assert float(jnp.max(jnp.abs(soft - jnp.clip(x, -1, 1)))) <= w * math.log(2) + 1e-12
    # A traced smoothing of 0 gives the exact value and NaN-free gradients (double where).
    for f in (lambda x, s: smooth_sign(x, s, 1e-3), lambda x, s: smooth_clip(x, -1.0, 1.0, s, 1.0)):
        for s0 in (0.0, 0.3):
            gx, gs = jax.vmap(jax.grad(f, argnums=(0, 1)), in_axes=(0, None))(x, jnp.asarray(s0))
            assert bool(jnp.all(jnp.isfinite(gx))) and bool(jnp.all(jnp.isfinite(gs)))
        np.testing.assert_array_equal(jax.jit(f)(x, 0.0), f(x, 0.0))
    assert set(SMOOTHING_SCALES) == {"u", "smc_sat", "s_y1", "dx_f"}


@pytest.mark.parametrize("name", ["pid", "smc", "npid"])
def test_smoothing_zero_is_exact_and_small_smoothing_is_close(name):
    ctrl = CONTROLLERS[name]
    g = thesis_gains(name, "yd1")
    dt = 1.5e-3
    meas = [arr(0.38 + 0.001 * k, 2.2e5 + 1e3 * k, 2.1e5) for k in range(4)]
    refs = [arr(0.38 + 0.002 * k, 0.1, 0.05, 0.0) for k in range(4)]
    exact, _ = run_steps(ctrl, g, meas, refs, dt, 0.0)
    traced, _ = run_steps(ctrl, g, meas, refs, dt, jnp.asarray(0.0))
    close, _ = run_steps(ctrl, g, meas, refs, dt, 1e-6)
    assert traced == exact
    np.testing.assert_allclose(close, exact, atol=1e-4)


# --- registry and thesis tables --------------------------------------------------------------


def test_registry_and_specs():
    assert set(CONTROLLERS) == {"pid", "smc", "npid", "gpi"}
    assert pj.CONTROLLERS is CONTROLLERS
    for name, ctrl in CONTROLLERS.items():
        assert get_controller(name) is ctrl and get_controller(ctrl) is ctrl
        assert ctrl.name == name
        assert ctrl.gain_names == ctrl.gains_type._fields
        assert set(ctrl.tunable) <= set(ctrl.gain_names)
        assert all(unit for _, unit in ctrl.gain_units)
        hash(ctrl)  # usable as a static jit argument
    assert NPID.y_hat is not None and PID.y_hat is None and SMC.y_hat is None
    assert SMC.units("phi") == "m/s²" and NPID.units("k_pf") == "V/N"
    # The thesis tables list exactly the tunable gains (one home: the controllers' field tables).
    assert pj.controllers.PID_TABLE_COLUMNS == ("kp", "ki", "kd") == PID.tunable
    assert pj.controllers.NPID_TABLE_COLUMNS == NPID.tunable == NPID.gain_names[:10]


def test_gain_table_must_list_the_fields_in_order():
    from pneujax.controllers._base import GainField, gain_table

    fields = (GainField("kp", "V/m", True), GainField("ki", "V/(m·s)"))

    class G(NamedTuple):
        kp: float
        ki: float

    assert gain_table(G, fields) == {
        "gain_units": (("kp", "V/m"), ("ki", "V/(m·s)")),
        "tunable": ("kp",),
    }
    with pytest.raises(ValueError, match="in order"):
        gain_table(G, fields[::-1])
    with pytest.raises(ValueError, match="in order"):
        gain_table(G, fields[:1])


def test_unknown_names_raise():
    with pytest.raises(ValueError, match=r"unknown controller 'lqr'.*'pid', 'smc', 'npid'"):
        get_controller("lqr")
    with pytest.raises(ValueError, match=r"unknown controller 'lqr'.*'pid'"):
        thesis_gains("lqr", "yd1")
    with pytest.raises(ValueError, match=r"'yd7'.*'yd1'.*'yd6'"):
        thesis_gains("pid", "yd7")


def test_thesis_tables():
    assert thesis_gains("pid", "yd1") == PIDGains(65.0, 0.5, 0.05)
    assert thesis_gains("pid", "yd2") == PIDGains(100.0, 0.5, 0.05)
    assert thesis_gains("pid", "yd5") == PIDGains(150.0, 0.5, 0.2)
    # Table 5.2 as printed: 2500/3500, 120, 4; the default ("swapped") reading is λ = 120,
    # k_s = 4 (pneujax.controllers.thesis.SMC_TABLE_READINGS), "notes" the other one.
    assert SMC_TABLE_COLUMNS == ("phi", "lam", "k_s")
    smc = {t: thesis_gains("smc", t) for t in pj.THESIS_TRAJECTORIES}
    assert [smc[t].phi for t in pj.THESIS_TRAJECTORIES] == [2500, 3500, 2500, 3500, 3500, 3500]
    assert all(s.k_s == 4 and s.lam == 120 for s in smc.values())
    notes = {t: thesis_gains("smc", t, smc_reading="notes") for t in pj.THESIS_TRAJECTORIES}
    assert all(s.k_s == 120 and s.lam == 4 for s in notes.values())
    assert (smc["yd1"].n0, smc["yd1"].d2, smc["yd1"].d1) == (12051, 10002.6, 25641)
    n1, n5, n6 = (thesis_gains("npid", t) for t in ("yd1", "yd5", "yd6"))
    assert n1[:10] == (5, 150, 0.01, 0.03, 50, 200, 125, 350, 1, 0.025)
    assert thesis_gains("npid", "yd2").k_py == 95
    assert thesis_gains("npid", "yd3").k_py == 50 and thesis_gains("npid", "yd4").k_py == 50
    assert n5[:10] == (15, 15, 5e-5, 5e-7, 100, 200, 125, 350, 1, 0.025)
    assert n6.k_py == 80 and n6.k_beta_f == 15
    assert n1.A1 == pj.PlantParams().A1 and n1.u_max == 5.0
    assert pj.THESIS_RMSE_MM["npid"]["yd1"] == 1.435
    assert pj.THESIS_RMSE_MM["smc"]["yd5"] == 327.969
    assert pj.THESIS_RMSE_MM["pid"]["yd6"] == 10.449
    assert all(set(v) == set(pj.THESIS_TRAJECTORIES) for v in pj.THESIS_RMSE_MM.values())
