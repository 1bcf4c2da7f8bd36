"""Independent plain numpy + scipy reference of the extended plant (issue 9).

Shares no code with ``pneujax``: every equation is written out again here from
docs/thesis_reading.md ("Plant model", "Unmodelled effects"), and
the continuous-time system is integrated with ``scipy.integrate.solve_ivp(method="Radau")``,
sample by sample with the (delayed, saturated) command held over each sample (ZOH), as the
reference of tests/test_integrator.py does for the chapter-2 model.

State (SI units): ``y`` (m), ``v`` (m/s), ``p1``, ``p2`` (Pa absolute), ``z`` (m, LuGre bristle
deflection), ``s`` (V, spool position), ``s_dot`` (V/s).

Equations (docs/thesis_reading.md "Plant model", "Chamber 2 sign", "Unmodelled effects"):

* LuGre friction, on iff ``max(Fc, Fs) > 0``: ``g(v) = Fc + (Fs' − Fc) exp(−(v/vs)²)`` with
  ``Fs' = Fs`` if ``Fs > 0`` else ``Fc``; ``ż = v − σ0 |v| z / g(v)``;
  ``F_fric = σ0 z + σ1 ż + Fv v`` (off: ``z ≡ 0``, ``F_fric = Fv v``).
* ``M ÿ = A1 (p1 − patm) − A2 (p2 − patm) − F_fric``; free flight (the runs stop at the first
  end-stop contact).
* Spool (``valve_wn > 0``): ``s̈ = wn² (u_d − s) − 2 ζ wn ṡ`` (solved in closed form over each
  sample, :meth:`ReferencePlant.spool`; it does not depend on the rest of the state); opening
  ``o = deadband(clip(s, ±u_max))``; without spool ``o = deadband(u_d)``;
  ``deadband(x) = sign(x) max(|x| − u_db, 0) u_max / (u_max − u_db)``.
* ISO 6358 flow (2.26)–(2.29) with the C¹ laminar branch above ``b_lam``, both directions, at
  conductance ``C = c_valve |o|`` on the exhaust path and
  ``C_eff = C / sqrt(1 + (C / c_supply)²)`` on the supply path (``c_supply = 0``: ``C``).
* Laminar leaks into chamber 1: ``ρ0 [c_leak (p2 − p1) + c_lv (ps − p1) + c_lv (patm − p1)]``,
  chamber 2 likewise.
* ``ṗ1 = γ/V1 (RT ṁ1 − p1 A1 v)``, ``ṗ2 = γ/V2 (RT ṁ2 + p2 A2 v)``,
  ``V1 = V10 + A1 y``, ``V2 = V20 + A2 (L − y)``.
* Delay: at sample ``k`` the valve sees the command of sample ``k − delay`` (0 before t = 0).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.integrate import solve_ivp

TS = 1.5e-3  # s, App. A
ATOL = (1e-11, 1e-9, 1e-2, 1e-2, 1e-12)
"""Absolute tolerances of the integrated y, v, p1, p2, z (m, m/s, Pa, Pa, m).

With ``rtol = 1e-9`` the solution moved by < 2e-9 m and < 0.01 Pa against one with rtol 1e-11 and
100× smaller atol (u1 and u3 windows of tests/test_plant_effects.py, measured once), far below the
0.1 mm / 1 kPa accuracy limits checked."""


@dataclasses.dataclass(frozen=True)
class RefParams:
    """Plant parameters of the reference (App. A values; every effect off by default)."""

    A1: float = 5.0265e-4
    A2: float = 4.5357e-4
    M: float = 5.8
    V10: float = 1.5e-5
    V20: float = 1.35e-5
    L: float = 0.76
    Fv: float = 240.0
    gamma: float = 1.4
    RT: float = 287.05 * 293.15
    rho0: float = 1.204
    patm: float = 101325.0
    ps: float = 301325.0
    b: float = 0.528
    b_lam: float = 0.999
    c_valve: float = 0.8e-8
    u_max: float = 5.0
    Fc: float = 0.0
    Fs: float = 0.0
    vs: float = 0.01
    sigma0: float = 1e5
    sigma1: float = 0.0
    valve_wn: float = 0.0
    valve_zeta: float = 0.8
    u_deadband: float = 0.0
    delay: int = 0
    c_supply: float = 0.0
    c_leak: float = 0.0
    c_leak_valve: float = 0.0


class ReferencePlant:
    """Right-hand side and sample-by-sample Radau integration of the extended plant."""

    def __init__(self, p: RefParams):
        self.p = p
        b, bl = p.b, p.b_lam
        sub = math.sqrt(1.0 - ((bl - b) / (1.0 - b)) ** 2)
        slope = (bl - b) / (1.0 - b) ** 2 / sub  # −dψ/dr of the subsonic branch at b_lam
        s0 = 1.0 - bl
        # ψ = a s + c s² (s = 1 − r) matches value and slope of the subsonic branch at b_lam.
        self._lam_a, self._lam_c = np.linalg.solve([[s0, s0 * s0], [1.0, 2.0 * s0]], [sub, slope])
        self.lugre = max(p.Fc, p.Fs) > 0.0
        self.fs_eff = p.Fs if p.Fs > 0.0 else p.Fc

    # --- valve -----------------------------------------------------------------------------
    def psi(self, r):
        p = self.p
        if r <= p.b:
            return 1.0
        if r < p.b_lam:
            return math.sqrt(1.0 - ((r - p.b) / (1.0 - p.b)) ** 2)
        s = 1.0 - r
        return self._lam_a * s + self._lam_c * s * s

    def flow(self, p_from, p_to, c):
        """Mass flow from ``p_from`` to ``p_to`` (kg/s; negative when it runs backwards)."""
        if c == 0.0:
            return 0.0
        rho0 = self.p.rho0
        if p_from >= p_to:
            return c * rho0 * p_from * self.psi(p_to / p_from)
        return -c * rho0 * p_to * self.psi(p_from / p_to)

    def opening(self, x):
        """Valve opening o (V) from the spool position (or the command without spool)."""
        p = self.p
        x = min(max(x, -p.u_max), p.u_max)
        if p.u_deadband == 0.0:
            return x
        mag = max(abs(x) - p.u_deadband, 0.0) * p.u_max / (p.u_max - p.u_deadband)
        return math.copysign(mag, x)

    def chamber_flows(self, p1, p2, o):
        p = self.p
        c = p.c_valve * abs(o)
        c_sup = c if p.c_supply == 0.0 else c / math.sqrt(1.0 + (c / p.c_supply) ** 2)
        if o >= 0.0:
            m1, m2 = self.flow(p.ps, p1, c_sup), self.flow(p.patm, p2, c)
        else:
            m1, m2 = self.flow(p.patm, p1, c), self.flow(p.ps, p2, c_sup)
        lv = p.c_leak_valve
        m1 += p.rho0 * (p.c_leak * (p2 - p1) + lv * (p.ps - p1) + lv * (p.patm - p1))
        m2 += p.rho0 * (p.c_leak * (p1 - p2) + lv * (p.ps - p2) + lv * (p.patm - p2))
        return m1, m2

    # --- friction --------------------------------------------------------------------------
    def friction(self, v, z):
        """``(F_fric, ż)``: LuGre force (N) and bristle rate (m/s)."""
        p = self.p
        if not self.lugre:
            return p.Fv * v, 0.0
        g = p.Fc + (self.fs_eff - p.Fc) * math.exp(-((v / p.vs) ** 2))
        zdot = v - p.sigma0 * abs(v) * z / g
        return p.sigma0 * z + p.sigma1 * zdot + p.Fv * v, zdot

    # --- spool ------------------------------------------------------------------------------
    def spool(self, t, s0, sd0, u_d):
        """``(s, ṡ)`` at time ``t`` (s) into a sample with the command ``u_d`` (V) held, from
        ``(s0, ṡ0)``: the closed-form solution of ``ë + 2 ζ wn ė + wn² e = 0``, ``e = s − u_d``
        (integrated analytically so that Radau need not resolve the spool's oscillation)."""
        p = self.p
        w, zeta = p.valve_wn, p.valve_zeta
        e0, ed0 = s0 - u_d, sd0
        a = zeta * w
        if zeta < 1.0:
            wd = w * math.sqrt(1.0 - zeta * zeta)
            c, sn, ex = math.cos(wd * t), math.sin(wd * t), math.exp(-a * t)
            b = (ed0 + a * e0) / wd
            e = ex * (e0 * c + b * sn)
            ed = ex * (-a * (e0 * c + b * sn) + wd * (-e0 * sn + b * c))
        elif zeta == 1.0:
            ex = math.exp(-a * t)
            b = ed0 + a * e0
            e = ex * (e0 + b * t)
            ed = ex * (b - a * (e0 + b * t))
        else:
            r = w * math.sqrt(zeta * zeta - 1.0)
            r1, r2 = -a + r, -a - r
            c1 = (ed0 - r2 * e0) / (r1 - r2)
            c2 = e0 - c1
            e = c1 * math.exp(r1 * t) + c2 * math.exp(r2 * t)
            ed = r1 * c1 * math.exp(r1 * t) + r2 * c2 * math.exp(r2 * t)
        return u_d + e, ed

    # --- right-hand side -------------------------------------------------------------------
    def rhs(self, t, x, u_d, s0=0.0, sd0=0.0):
        """``d/dt (y, v, p1, p2, z)`` at ``t`` into a sample with ``u_d`` held (spool from
        ``(s0, ṡ0)`` at the start of the sample)."""
        p = self.p
        y, v, p1, p2, z = x
        o = self.opening(self.spool(t, s0, sd0, u_d)[0] if p.valve_wn > 0.0 else u_d)
        m1, m2 = self.chamber_flows(p1, p2, o)
        f_fric, zdot = self.friction(v, z)
        force = p.A1 * (p1 - p.patm) - p.A2 * (p2 - p.patm)
        v1, v2 = p.V10 + p.A1 * y, p.V20 + p.A2 * (p.L - y)
        return [
            v,
            (force - f_fric) / p.M,
            p.gamma / v1 * (p.RT * m1 - p1 * p.A1 * v),
            p.gamma / v2 * (p.RT * m2 + p2 * p.A2 * v),
            zdot,
        ]

    def delayed_commands(self, u):
        """The saturated command the valve sees at each sample (command k − delay)."""
        p = self.p
        u = np.clip(np.asarray(u, dtype=float), -p.u_max, p.u_max)
        d = int(p.delay)
        return np.concatenate([np.zeros(d), u])[: u.size]

    def run(self, u, x0, stop_at_contact=True, rtol=1e-9, atol=None):
        """States (n_ok + 1, 7) at the sample instants, up to the last sample before the first
        end-stop contact. ``x0``: ``[y, v, p1, p2]`` (bristle and spool at 0) or all 7."""
        x0 = np.asarray(x0, dtype=float)
        if x0.size == 4:
            x0 = np.concatenate([x0, np.zeros(3)])
        p = self.p

        def contact(t, x, *args):
            return min(x[0], p.L - x[0])

        contact.terminal = True
        if atol is None:
            atol = ATOL
        xs = [x0]
        for u_d in self.delayed_commands(u):
            s0, sd0 = xs[-1][5], xs[-1][6]
            sol = solve_ivp(
                self.rhs,
                (0.0, TS),
                xs[-1][:5],
                method="Radau",
                rtol=rtol,
                atol=atol,
                args=(float(u_d), s0, sd0),
                events=contact if stop_at_contact else None,
            )
            if sol.status == 1:
                break
            if not sol.success:
                raise RuntimeError(sol.message)
            if p.valve_wn > 0.0:
                spool = self.spool(TS, s0, sd0, float(u_d))
            else:
                spool = (float(u_d), 0.0)
            xs.append(np.concatenate([sol.y[:, -1], spool]))
        return np.array(xs)


def rest_state(y0, p: RefParams, p2=None):
    """``[y0, 0, p1, p2]`` in force balance ``A1 (p1 − patm) = A2 (p2 − patm)``."""
    p2 = 0.5 * (p.patm + p.ps) if p2 is None else p2
    return np.array([y0, 0.0, p.patm + p.A2 / p.A1 * (p2 - p.patm), p2])
