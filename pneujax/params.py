"""Plant parameters of the test bed of thesis App. A, as docs/thesis_reading.md reads it.

Every field is a pytree leaf, so plant parameters can be vmapped (parameter studies, robustness)
and differentiated (identification). Decisions taken where the thesis is ambiguous are fields with
documented defaults, never constants hidden in code.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._pytree import check_finite, fields_of, pytree_dataclass, show

P_ATM = 101325.0
"""Atmospheric pressure, Pa (DIN 1343)."""

MAX_DELAY = 8
"""Longest transport delay :attr:`PlantParams.delay` the plant's command buffer holds, samples
(12 ms at the thesis' 1.5 ms)."""


@pytree_dataclass
class PlantParams:
    """Parameters of the differential pneumatic piston (thesis ch. 2, App. A).

    Attributes:
        A1: Piston area on the chamber-1 side, m² (App. A: 5.0265e-4).
        A2: Annular area on the chamber-2 (rod) side, m² (App. A: 4.5357e-4).
        M: Moving mass, kg (5.8).
        V10: Dead volume of chamber 1 including tubes, m³ (1.5e-5).
        V20: Dead volume of chamber 2 including tubes, m³ (1.35e-5).
        L: Stroke, m (0.76). End stops at ``y = 0`` and ``y = L``.
        Fv: Viscous friction coefficient, N·s/m (240; App. A prints the unit as N·m/s).
        gamma: Heat-capacity ratio of air, dimensionless (1.4) — the polytropic exponent of
            (2.24)–(2.25).
        R: Specific gas constant of air, J/(kg·K) (287.05).
        T: Air temperature, K (293.15).
        rho0: Air density at normal conditions, kg/m³ (1.204), the ρ of (2.26) with
            sqrt(T0/T) = 1 as the thesis assumes.
        patm: Atmospheric pressure, Pa absolute (101325).
        ps: Supply pressure, Pa **absolute**. The thesis says "p_s = 2·10⁵ Pa"; it is read as 2 bar
            gauge (docs/thesis_reading.md "Supply pressure"), i.e. 3.01325e5 Pa absolute
            (default). Pass ``ps=2e5`` for the literal absolute reading.
        b: Critical pressure ratio of the ISO 6358 flow function, dimensionless. Default 0.528
            from (2.29); App. A prints 0.582 (most likely a transposition).
        b_lam: Pressure ratio above which the flow function is replaced by a C¹ laminar
            (polynomial) branch that reaches zero at ratio 1 with finite slope (0.999). Must lie
            in (b, 1).
        c_valve: Sonic conductance per volt of valve command, m³/(s·Pa·V). App. A's
            ``C(u) = 0.8 u`` read as 0.8 dm³/(s·bar) per volt = 0.8e-8 (docs/thesis_reading.md
            "Valve unit"), i.e. 4e-8 m³/(s·Pa) at full opening.
        u_max: Valve command saturation, V (5: the 0–10 V command minus the 5 V offset of
            Remark 1).

    Unmodelled effects (not in the thesis' model; every one is **off** at its default, so
    ``PlantParams()`` is exactly the chapter-2 / App. A model; :meth:`test_bed` turns them on):

    Attributes:
        Fc: Coulomb (running) friction level of the LuGre model, N (0: no LuGre friction).
        Fs: Breakaway (static) friction level, N. 0 means "equal to ``Fc``" (no Stribeck peak);
            otherwise it must be ``>= Fc``. LuGre (Canudas de Wit et al. 1995): bristle
            deflection ``z`` (m) with ``ż = v − σ0 |v| z / g(v)``, ``g(v) = Fc + (Fs − Fc)
            exp(−(v/vs)²)``, friction force ``σ0 z + σ1 ż + Fv v`` (N). Friction is on iff
            ``max(Fc, Fs) > 0``.
        vs: Stribeck velocity, m/s (> 0; 0.01).
        sigma0: Bristle stiffness σ0, N/m (> 0; 1e5). Sets the presliding displacement
            ``F/σ0`` of a stuck piston.
        sigma1: Bristle damping σ1, N·s/m (>= 0; 0). The usual choice is
            ``2 ζ sqrt(σ0 M) − Fv`` with ζ ≈ 0.7 (docs/thesis_reading.md "Unmodelled effects").
        valve_wn: Natural frequency of the spool, rad/s; 0 (default) is an ideal valve whose
            opening follows the command at once. Spool: ``s̈ = wn² (u − s) − 2 ζ wn ṡ``, in volts
            of equivalent command, integrated exactly over each substep (zero-order hold).
        valve_zeta: Damping ratio of the spool, dimensionless (> 0; 0.8).
        u_deadband: Overlap / dead band of the spool around its centre, V, in [0, u_max): the
            opening is ``sign(s) max(|s| − u_deadband, 0) u_max / (u_max − u_deadband)``, so the
            full opening keeps its conductance ``c_valve u_max``.
        delay: Transport delay between the command and the valve, in whole samples (an
            integer-valued float leaf, 0 … :data:`MAX_DELAY`). Not differentiable.
        c_supply: Sonic conductance of the supply line and regulator, m³/(s·Pa) (the unit of
            ``C(u) = c_valve·u``), in series with the valve's supply path:
            ``1/C_eff² = 1/C(u)² + 1/c_supply²`` (two turbulent orifices in series; exact for
            incompressible flow, an approximation for air). 0 (default): ideal supply.
        c_leak: Laminar leak across the piston seal, chamber 1 ↔ chamber 2, m³/(s·Pa):
            ``ṁ = ρ0 c_leak (p_from − p_to)`` (0: none).
        c_leak_valve: Laminar internal leak of the valve, m³/(s·Pa): each chamber leaks to the
            supply and to the atmosphere with ``ρ0 c_leak_valve Δp`` whatever the spool
            position (0: none). With it a chamber connected to the supply never quite reaches
            ``ps``.
        y_quantum: Encoder quantum, m (0: exact position measurement). The measurement is
            ``q round(y/q)``; its derivative is taken as 1 (straight-through): ``round`` has a
            zero derivative almost everywhere, which would cut the loop's sensitivity to the
            gains.
        p_noise: Pressure-sensor noise, Pa: standard deviation of white Gaussian noise added to
            each pressure measurement at each sample (0: none). Drawn from the simulation's key.
        p_quantum: Pressure-sensor quantum, Pa (0: exact); e.g. a 12-bit converter over 10 bar:
            1e6/4096 ≈ 244 Pa. Applied after the noise, straight-through like ``y_quantum``.
    """

    A1: Any = 5.0265e-4
    A2: Any = 4.5357e-4
    M: Any = 5.8
    V10: Any = 1.5e-5
    V20: Any = 1.35e-5
    L: Any = 0.76
    Fv: Any = 240.0
    gamma: Any = 1.4
    R: Any = 287.05
    T: Any = 293.15
    rho0: Any = 1.204
    patm: Any = P_ATM
    ps: Any = 3.01325e5
    b: Any = 0.528
    b_lam: Any = 0.999
    c_valve: Any = 0.8e-8
    u_max: Any = 5.0
    Fc: Any = 0.0
    Fs: Any = 0.0
    vs: Any = 0.01
    sigma0: Any = 1e5
    sigma1: Any = 0.0
    valve_wn: Any = 0.0
    valve_zeta: Any = 0.8
    u_deadband: Any = 0.0
    delay: Any = 0.0
    c_supply: Any = 0.0
    c_leak: Any = 0.0
    c_leak_valve: Any = 0.0
    y_quantum: Any = 0.0
    p_noise: Any = 0.0
    p_quantum: Any = 0.0

    def __post_init__(self) -> None:
        name = type(self).__name__
        vals = {}
        for field, value in fields_of(self):
            arr = check_finite(name, field, value)
            if arr is not None:
                vals[field] = arr
        positive = (
            "A1",
            "A2",
            "M",
            "V10",
            "V20",
            "L",
            "gamma",
            "R",
            "T",
            "rho0",
            "patm",
            "c_valve",
            "u_max",
            "vs",
            "sigma0",
            "valve_zeta",
        )
        for field in positive:
            if field in vals and np.any(vals[field] <= 0):
                raise ValueError(f"{name}.{field} must be > 0, got {show(vals[field])}")
        non_negative = (
            "Fv",
            "Fc",
            "Fs",
            "sigma1",
            "valve_wn",
            "u_deadband",
            "delay",
            "c_supply",
            "c_leak",
            "c_leak_valve",
            "y_quantum",
            "p_noise",
            "p_quantum",
        )
        for field in non_negative:
            if field in vals and np.any(vals[field] < 0):
                raise ValueError(f"{name}.{field} must be >= 0, got {show(vals[field])}")
        if "Fs" in vals and "Fc" in vals and np.any((vals["Fs"] > 0) & (vals["Fs"] < vals["Fc"])):
            raise ValueError(
                f"{name}.Fs must be 0 (no Stribeck peak) or >= Fc={show(vals['Fc'])} N, "
                f"got {show(vals['Fs'])}"
            )
        if "delay" in vals and np.any(
            (vals["delay"] != np.round(vals["delay"])) | (vals["delay"] > MAX_DELAY)
        ):
            raise ValueError(
                f"{name}.delay must be a whole number of samples in 0..{MAX_DELAY}, "
                f"got {show(vals['delay'])}"
            )
        if "u_deadband" in vals and "u_max" in vals and np.any(vals["u_deadband"] >= vals["u_max"]):
            raise ValueError(
                f"{name}.u_deadband must be < u_max={show(vals['u_max'])} V, "
                f"got {show(vals['u_deadband'])}"
            )
        if "ps" in vals and "patm" in vals and np.any(vals["ps"] <= vals["patm"]):
            raise ValueError(
                f"{name}.ps must exceed patm={show(vals['patm'])} Pa (absolute), "
                f"got {show(vals['ps'])}"
            )
        if "b" in vals and np.any((vals["b"] <= 0) | (vals["b"] >= 1)):
            raise ValueError(f"{name}.b must lie in (0, 1), got {show(vals['b'])}")
        if (
            "b_lam" in vals
            and "b" in vals
            and np.any((vals["b_lam"] <= vals["b"]) | (vals["b_lam"] >= 1))
        ):
            raise ValueError(
                f"{name}.b_lam must lie in (b, 1) = ({show(vals['b'])}, 1), "
                f"got {show(vals['b_lam'])}"
            )

    @classmethod
    def test_bed(cls, **changes: Any) -> PlantParams:
        """The plant with every unmodelled effect on, calibrated to Table 5.4.

        Provenance: ``experiments/calibrate_table_5_4.py`` (issue 9). Adam through the simulator on
        the mean squared log ratio of simulated to experimental RMSE (Table 5.4) with the thesis'
        gains, on the 12 PID and NPID cells (the 6 SMC cells held out); 150 steps, 10 s runs at 1
        substep, every parameter boxed to a published range (see the script's docstring;
        docs/thesis_reading.md "Unmodelled effects"); the delay (whole samples) by an outer search
        over 1–3 samples (1 won). ``sigma1`` is not fitted but set by ``2·0.7·sqrt(σ0 M) − Fv``;
        ``y_quantum`` (5 µm) stays at its start value (its straight-through derivative is 0) and
        ``p_quantum`` is a 12-bit converter over 10 bar. Values rounded to 4 significant digits.

        Result, exact controllers, 20 s, 2 substeps (`python experiments/calibrate_table_5_4.py
        --evaluate ...`): 12 of 18 cells within a factor 2 of Table 5.4 (9 of the 12 fitted
        cells, 3 of the 6 held-out SMC cells), against 10 of 18 for ``PlantParams()``. Several
        parameters end at their bounds (``u_deadband``, ``valve_wn``, ``c_supply``): the bench
        is harder to control than any plant inside the published ranges, and the PID's wide
        sines (19–22 mm on the bench, 8–9 mm here) resist every parameter.

        Args:
            **changes: Fields to override (validated), e.g. ``test_bed(M=7.0)``.
        """
        fitted = dict(
            Fc=13.38,
            Fs=19.96,
            vs=7.511e-3,
            sigma0=8.318e5,
            sigma1=2871.0,
            Fv=204.3,
            valve_wn=924.2,
            valve_zeta=0.7046,
            u_deadband=0.4741,
            delay=1.0,
            c_supply=9.060e-8,
            c_leak=1.997e-11,
            c_leak_valve=1.438e-11,
            y_quantum=5e-6,
            p_noise=348.1,
            p_quantum=1e6 / 4096,
        )
        unknown = set(changes) - set(cls._field_names)
        if unknown:
            raise ValueError(
                f"unknown PlantParams field(s) {sorted(unknown)}; valid: {list(cls._field_names)}"
            )
        fitted.update(changes)
        return cls(**fitted)

    @classmethod
    def load(cls, path) -> PlantParams:
        """Read a ``pneujax-plant/1`` file, e.g. the ``params.json`` of ``pneujax fit``
        (:func:`pneujax.plant_io.load_plant`: fields it omits take their defaults)."""
        from .plant_io import load_plant

        return load_plant(path)

    def save(self, path, stderr=None, meta=None):
        """Write this plant as a ``pneujax-plant/1`` file, atomically
        (:func:`pneujax.plant_io.save_plant`)."""
        from .plant_io import save_plant

        return save_plant(path, self, stderr, meta)

    @classmethod
    def axes(cls, default=None, **fields) -> PlantParams:
        """A ``vmap`` ``in_axes`` spec with this structure: ``default`` for every field, and the
        given axis for the named ones, e.g. ``PlantParams.axes(M=0, Fv=0)``.

        Built without validation (an axis of 0 or ``None`` is not a parameter value).
        """
        unknown = set(fields) - set(cls._field_names)
        if unknown:
            raise ValueError(
                f"unknown PlantParams field(s) {sorted(unknown)}; valid: {list(cls._field_names)}"
            )
        leaves = [fields.get(name, default) for name in cls._field_names]
        obj = object.__new__(cls)
        for name, value in zip(cls._field_names, leaves, strict=True):
            object.__setattr__(obj, name, value)
        return obj

    def replace(self, **changes: Any) -> PlantParams:
        """Return a copy with some fields changed (validated)."""
        unknown = set(changes) - set(self._field_names)
        if unknown:
            raise ValueError(
                f"unknown PlantParams field(s) {sorted(unknown)}; valid: {list(self._field_names)}"
            )
        kwargs = {f: getattr(self, f) for f in self._field_names}
        kwargs.update(changes)
        return PlantParams(**kwargs)
