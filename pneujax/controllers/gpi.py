"""GPI observer-based controller (active disturbance rejection), the future work of thesis ch. 6.

After Sira-Ramírez, Luviano-Juárez, Ramírez-Neria & Zurita-Bustamante, *Active Disturbance
Rejection Control of Dynamic Systems: A Flatness Based Approach* (Butterworth-Heinemann, 2017),
ch. 2–3 (GPI observers, "ultra-local" models), and Sira-Ramírez & Agrawal, *Differentially Flat
Systems* (Marcel Dekker, 2004) for the flatness of the chain. The extended-state observer with a
single disturbance state (``m = 1``) is Han's / Gao's linear ADRC (Gao, "Scaling and bandwidth
parameterization based control tuning", ACC 2003), whose bandwidth parametrisation
(``(s + ω)^n`` for both the controller and the observer) is used here.

Derivation (the plant model of thesis ch. 2, :mod:`pneujax.dynamics`):

* Mechanics (2.5): ``M ÿ = A1 (p1 − patm) − A2 (p2 − patm) − Fv ẏ``. Differentiating once,
  ``M y⃛ = A1 ṗ1 − A2 ṗ2 − Fv ÿ``.
* Chamber laws (2.24) (chamber 2 with the physical sign, ``docs/thesis_reading.md``, "Chamber 2
  sign"): ``ṗ1 = γ/V1 (ṁ1 R T − p1 A1 ẏ)``, ``ṗ2 = γ/V2 (ṁ2 R T + p2 A2 ẏ)``.
* The valve's mass flows are ``ṁ_i = C(u) ρ0 p_u ψ(·)`` with ``C(u) = c_valve·u``: linear in
  ``u`` at fixed pressures, with the flow gain ``γ̄`` of (2.49) (:func:`pneujax.gamma_bar`).

Together ``y⃛ = b(x)·u + φ(t)`` with the input gain ``b(x) = γ̄(x, u) c_valve / M`` (m/s³ per V)
and everything else in the lumped disturbance
``φ = (b_p(x) ẏ − Fv ÿ − Ḟ_friction)/M`` (``b_p`` of (2.50): the pneumatic stiffness), plus the
error of using a constant ``b0`` for ``b(x)``: ``φ += (b(x) − b0) u``. The approximation is that
``b`` is replaced by a constant nominal ``b0``: on ``PlantParams()`` at rest (chamber pressures
in force balance, supply 2 bar gauge), ``γ̄ c_valve / M`` is 236 (``u > 0``) and 229 (``u < 0``)
m/s³/V at mid stroke and 420–580 at 8 cm from either end (``test_bed()``: 224/217 mid stroke);
the default ``b0 = 230`` m/s³/V is the mid-stroke value. ``b(x)`` is what gain scheduling on
``y`` (``"gpi@y8"``) can follow.

The GPI observer (extended state observer) models ``φ`` as a polynomial of degree ``m − 1``
(``φ^(m) ≈ 0``; the "ultra-local model" of the book) and estimates the chain
``z = [y, ẏ, ÿ, φ, φ', …, φ^(m−1)]`` (``N = 3 + m`` states) from the measured position alone::

    ż_1 = z_2 + l_{N−1} ẽ            ẽ = y − z_1
    ż_2 = z_3 + l_{N−2} ẽ
    ż_3 = z_4 + b0 u + l_{N−3} ẽ
    ż_j = z_{j+1} + l_{N−j} ẽ        j = 4 … N−1
    ż_N = l_0 ẽ

The estimation error obeys ``ẽ^(N) + l_{N−1} ẽ^(N−1) + … + l_0 ẽ = φ^(m)``; the ``l_i`` are the
coefficients of ``(s + ω_o)^N`` (all observer poles at ``−ω_o``). The control law is the flat
output's tracking law with disturbance cancellation::

    u = sat( [y⃛_d − k_2 (z_3 − ÿ_d) − k_1 (z_2 − ẏ_d) − k_0 (z_1 − y_d) − z_4] / b0 )

so that with ``z`` exact the tracking error ``e = y − y_d`` obeys
``e⃛ + k_2 ë + k_1 ė + k_0 e = 0``: ``k`` are the coefficients of ``(s + ω_c)^3`` (``k_2 = 3 ω_c``,
``k_1 = 3 ω_c²``, ``k_0 = ω_c³``). By the separation principle the linear closed loop on the
ideal chain ``y⃛ = b0 u`` has the poles ``−ω_c`` (×3) and ``−ω_o`` (×N)
(tests/test_gpi.py checks this on the discretised loop). The feedforward ``y⃛_d / b0`` is the
flatness-based nominal input; velocity/acceleration terms are in the law already, so an added
PVA feedforward (:mod:`pneujax.controllers.extend`) only changes what the observer must cancel.

Discretisation (a real-time loop at ``dt``, as the NPID's observer): ``u_k`` from ``z_k`` and the
reference at sample ``k``; then ``z_{k+1} = z_k + dt · ż(z_k, y_k, u_k)`` (forward Euler) with the
*saturated* ``u_k`` (the command the valve gets: no windup). Forward Euler maps the observer's
eigenvalue ``−ω_o`` to ``1 − ω_o dt`` exactly, so the discrete observer is stable for
``ω_o dt < 2`` and free of oscillation for ``ω_o dt < 1`` (``ω_o < 667`` 1/s at 1.5 ms).

Bounded states (not in the literature; :mod:`pneujax.controllers._base`, issue 11): after each
update ``|z_1 − y| ≤ observer_band`` (1 m), ``|z_2| ≤ velocity`` (1000 m/s); ``z_3`` and ``z_4``
are kept so that their terms in the command are at most ``u_factor · u_max``:
``|k_2 z_3 / b0|``, ``|z_4 / b0|``; the disturbance's derivatives ``z_j`` (``j > 4``) so that one
step adds at most that bound to ``z_{j−1}``: ``|dt z_j| ≤ bound(z_{j−1})``. With random gains
the Euler observer diverges for ``ω_o dt > 2``; the bounds keep it finite.

Default gains (:data:`GPI_DEFAULT`): ``ω_c = 40`` 1/s, ``ω_o = 200`` 1/s (``5 ω_c``, within the
usual observer/controller ratio of 3–10), ``b0 = 230`` m/s³/V, the same for every trajectory:
chosen by hand once, from ω_c ∈ {10, 20, 30, 40, 50, 60, 80, 120} × ratio {3, 5, 8}, on the
nominal test-bed plant (``PlantParams.test_bed()``: 1 sample of delay, a 147 Hz spool, a 0.47 V
dead band, LuGre friction), where ``ω_o`` above ≈ 400 1/s makes the loop oscillate through the
delay and ``ω_c`` below 20 1/s lets the disturbance through. RMSE on 20 s, 2 substeps, against
the thesis' NPID gains on the same plant (mm): y_d1 0.30 vs 2.09, y_d2 1.17 vs 3.63, y_d3 0.74
vs 2.14, y_d4 0.51 vs 2.43, y_d5 254.2 vs 253.8, y_d6 8.91 vs 12.03.
"""

from __future__ import annotations

from math import comb
from typing import Any, NamedTuple

import jax.numpy as jnp

from .._select import clip
from ._base import STATE_BOUNDS, Controller, GainField, beyond, gain_bound, gain_table, saturate_u

CHAIN_ORDER = 3
"""Order ``n`` of the input-to-position chain ``y⃛ = b u + φ`` (valve → pressure → force → y)."""

DEFAULT_DISTURBANCE_ORDER = 2
"""Default ``m``: the observer models ``φ`` as a ramp (``φ'' ≈ 0``), a 5th-order GPI observer."""


class GPIGains(NamedTuple):
    """Bandwidth parametrisation of the GPI controller (module docstring).

    Attributes:
        omega_c: Closed-loop bandwidth ω_c, 1/s: the tracking error's poles at ``−ω_c`` (×3).
        omega_o: Observer bandwidth ω_o, 1/s: the observer's poles at ``−ω_o`` (×(3 + m)).
        b0: Nominal input gain of ``y⃛ = b0 u + φ``, m/(s³·V).
        u_max: Output saturation, V (5).
    """

    omega_c: Any = 40.0
    omega_o: Any = 200.0
    b0: Any = 230.0
    u_max: Any = 5.0


GPI_GAIN_FIELDS = (
    GainField("omega_c", "1/s", tunable=True),
    GainField("omega_o", "1/s", tunable=True),
    GainField("b0", "m/(s³·V)", tunable=True),
    GainField("u_max", "V"),
)
"""Unit and tunability of every field of :class:`GPIGains`, in field order."""

GPI_DEFAULT = GPIGains()
"""The default GPI gains, the same for every trajectory (module docstring, "Default gains")."""


class GPIFullGains(NamedTuple):
    """The full gains of the same law (what :func:`gpi_full_gains` returns for a bandwidth set).

    Attributes:
        k: ``(k_0, k_1, k_2)``, shape (3,), in 1/s³, 1/s², 1/s: the tracking polynomial
            ``s³ + k_2 s² + k_1 s + k_0``.
        ell: ``(l_0, …, l_{N−1})``, shape (N,), ``l_i`` in 1/s^(N−i): the observer polynomial
            ``s^N + l_{N−1} s^{N−1} + … + l_0``.
        b0: Nominal input gain, m/(s³·V).
        u_max: Output saturation, V.
    """

    k: Any
    ell: Any
    b0: Any = 230.0
    u_max: Any = 5.0


GPI_FULL_GAIN_FIELDS = (
    GainField("k", "1/s^(3-i)", tunable=True),
    GainField("ell", "1/s^(N-i)", tunable=True),
    GainField("b0", "m/(s³·V)", tunable=True),
    GainField("u_max", "V"),
)


class GPIState(NamedTuple):
    """State of the GPI observer at sample ``k``.

    Attributes:
        z: ``[ŷ, ŷ', ŷ'', φ̂, φ̂', …]``, shape (3 + m,), in m, m/s, m/s², m/s³, m/s⁴, …
    """

    z: Any


def hurwitz_coefficients(omega, order: int):
    """Coefficients ``(c_0, …, c_{order−1})`` of ``(s + ω)^order = s^order + Σ c_i s^i``:
    ``c_i = C(order, i) ω^(order − i)``."""
    return jnp.stack([comb(order, i) * omega ** (order - i) for i in range(order)])


def gpi_full_gains(gains: GPIGains, m: int = DEFAULT_DISTURBANCE_ORDER) -> GPIFullGains:
    """The full gains ``(k, l)`` of a bandwidth set: ``k`` of ``(s + ω_c)^3``, ``l`` of
    ``(s + ω_o)^(3 + m)`` (differentiable in the bandwidths)."""
    return GPIFullGains(
        k=hurwitz_coefficients(gains.omega_c, CHAIN_ORDER),
        ell=hurwitz_coefficients(gains.omega_o, CHAIN_ORDER + m),
        b0=gains.b0,
        u_max=gains.u_max,
    )


def _bounds(full: GPIFullGains, y, dt):
    """Half-widths of the bands of ``z`` (module docstring), shape (N,); ``z_1``'s around ``y``."""
    n = full.ell.shape[0]
    u_lim = STATE_BOUNDS["u_factor"] * full.u_max
    b4 = u_lim * jnp.abs(full.b0)
    b = [
        STATE_BOUNDS["observer_band"] + jnp.zeros_like(b4),
        STATE_BOUNDS["velocity"] + jnp.zeros_like(b4),
        gain_bound(full.k[2], b4),
        b4,
    ]
    for _ in range(4, n):
        b.append(b[-1] / dt)
    return jnp.stack(b)


def _law(full: GPIFullGains, state: GPIState, meas, ref, dt, smoothing):
    z = state.z
    n = z.shape[0]
    y = meas[0]
    k, ell = full.k, full.ell
    nominal = (
        ref[3] - k[2] * (z[2] - ref[2]) - k[1] * (z[1] - ref[1]) - k[0] * (z[0] - ref[0]) - z[3]
    )
    nonzero = full.b0 != 0
    inv_b0 = jnp.where(nonzero, 1.0 / jnp.where(nonzero, full.b0, 1.0), 0.0)
    u = saturate_u(nominal * inv_b0, full.u_max, smoothing)
    e = y - z[0]
    zdot = [z[j + 1] + ell[n - 1 - j] * e for j in range(n - 1)] + [ell[0] * e]
    zdot[2] = zdot[2] + full.b0 * u
    z_new = z + dt * jnp.stack(zdot)
    b = _bounds(full, y, dt)
    centre = jnp.zeros_like(z_new).at[0].set(y)
    return u, GPIState(z=clip(z_new, centre - b, centre + b))


def gpi_init(gains, meas, ref, dt) -> GPIState:
    """``z(0) = [y(0), 0, …, 0]``: the piston at rest at its measured position, no disturbance."""
    n = _full(gains).ell.shape[0]
    y0 = meas[0]
    return GPIState(z=jnp.zeros((n,), dtype=jnp.result_type(y0)).at[0].set(y0))


def _full(gains) -> GPIFullGains:
    return gains if isinstance(gains, GPIFullGains) else gpi_full_gains(gains)


def gpi_step(gains, state: GPIState, meas, ref, dt, smoothing=0.0):
    """One sample of the GPI law (module docstring); ``u`` in V saturated to ±u_max."""
    return _law(_full(gains), state, meas, ref, dt, smoothing)


def gpi_at_bound(gains, state: GPIState, meas):
    """True if an observer state sits at its band (``dt`` enters only ``z_5``'s: taken as
    the thesis' 1.5 ms)."""
    full = _full(gains)
    b = _bounds(full, meas[0], 1.5e-3)
    centre = jnp.zeros_like(state.z).at[0].set(meas[0])
    return jnp.any(beyond(state.z - centre, b)[:4])


def gpi_y_hat(state: GPIState):
    """Observer estimate ŷ = z_1 (m)."""
    return state.z[0]


def make_gpi(m: int = DEFAULT_DISTURBANCE_ORDER, full: bool = False) -> Controller:
    """The GPI spec with a disturbance model of order ``m`` (>= 1; ``m = 1`` is the linear ESO).

    ``full=False`` (default): gains :class:`GPIGains` (bandwidths), named ``"gpi"`` for the
    default ``m = 2`` and ``"gpi<m>"`` otherwise. ``full=True``: gains :class:`GPIFullGains`
    (``k``, ``l`` arrays), named ``"gpi_full"`` / ``"gpi<m>_full"``.

    Raises:
        ValueError: ``m`` is not an integer >= 1.
    """
    if isinstance(m, bool) or not isinstance(m, int) or m < 1:
        raise ValueError(f"GPI disturbance order m must be an integer >= 1, got {m!r}")
    name = "gpi" if m == DEFAULT_DISTURBANCE_ORDER else f"gpi{m}"

    def init(gains, meas, ref, dt):
        if isinstance(gains, GPIFullGains):
            return gpi_init(gains, meas, ref, dt)
        return gpi_init(gpi_full_gains(gains, m), meas, ref, dt)

    def step(gains, state, meas, ref, dt, smoothing=0.0):
        f = gains if isinstance(gains, GPIFullGains) else gpi_full_gains(gains, m)
        return _law(f, state, meas, ref, dt, smoothing)

    def at_bound(gains, state, meas):
        f = gains if isinstance(gains, GPIFullGains) else gpi_full_gains(gains, m)
        return gpi_at_bound(f, state, meas)

    init.__name__, step.__name__, at_bound.__name__ = "gpi_init", "gpi_step", "gpi_at_bound"
    return Controller(
        name=name + ("_full" if full else ""),
        gains_type=GPIFullGains if full else GPIGains,
        **gain_table(
            GPIFullGains if full else GPIGains, GPI_FULL_GAIN_FIELDS if full else GPI_GAIN_FIELDS
        ),
        init=init,
        step=step,
        y_hat=gpi_y_hat,
        equations="(2.5), (2.24), (2.49); Sira-Ramírez et al. 2017",
        at_bound=at_bound,
    )


GPI = make_gpi()
"""The registry's ``"gpi"``: bandwidth gains, ``m = 2``."""

GPI_FULL = make_gpi(full=True)
"""``"gpi_full"``: the same law with its full gains ``(k, ell)``, ``m = 2`` (``ell``: 5 long)."""
