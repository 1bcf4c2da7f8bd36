"""Plant parameters of the test bed of thesis App. A (and NOTES.md readings).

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
        ps: Supply pressure, Pa **absolute**. The thesis says "p_s = 2·10⁵ Pa"; NOTES.md reads it as
            2 bar gauge, i.e. 3.01325e5 Pa absolute (default). Pass ``ps=2e5`` for the literal
            absolute reading.
        b: Critical pressure ratio of the ISO 6358 flow function, dimensionless. Default 0.528
            from (2.29); App. A prints 0.582 (most likely a transposition).
        b_lam: Pressure ratio above which the flow function is replaced by a C¹ laminar
            (polynomial) branch that reaches zero at ratio 1 with finite slope (0.999). Must lie
            in (b, 1).
        c_valve: Sonic conductance per volt of valve command, m³/(s·Pa·V). App. A's
            ``C(u) = 0.8 u`` read as 0.8 dm³/(s·bar) per volt = 0.8e-8 (NOTES.md), i.e.
            4e-8 m³/(s·Pa) at full opening.
        u_max: Valve command saturation, V (5: the 0–10 V command minus the 5 V offset of
            Remark 1).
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
        )
        for field in positive:
            if field in vals and np.any(vals[field] <= 0):
                raise ValueError(f"{name}.{field} must be > 0, got {show(vals[field])}")
        if "Fv" in vals and np.any(vals["Fv"] < 0):
            raise ValueError(f"{name}.Fv must be >= 0, got {show(vals['Fv'])}")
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
