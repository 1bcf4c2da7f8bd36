"""The three controllers of thesis ch. 3 as pure ``init``/``step`` pairs over pytrees.

* ``"pid"``: PID (3.1), :mod:`pneujax.controllers.pid`.
* ``"smc"``: sliding mode after Ning & Bone (3.2)–(3.8), :mod:`pneujax.controllers.smc`.
* ``"npid"``: cascade nonlinear PID with observer (3.9)–(3.25), :mod:`pneujax.controllers.npid`.
* ``"gpi"``: GPI observer-based controller (ADRC), the future work of ch. 6,
  :mod:`pneujax.controllers.gpi` (``"gpi_full"``: the same law with its full gains ``(k, l)``).

Any of them with feedforward and/or gain scheduling (:mod:`pneujax.controllers.extend`), by name
(``get_controller("npid@y8+pva+coulomb+spline64")``) or by :func:`with_feedforward` /
:func:`with_schedule`.

Contract (see :mod:`pneujax.controllers._base`): ``init(gains, meas, ref, dt) -> state`` and
``step(gains, state, meas, ref, dt, smoothing) -> (u, state)``, with ``meas = [y, p1, p2]``
(m, Pa, Pa), ``ref = [y_d, ẏ_d, ÿ_d, y⃛_d]``, ``dt`` in s (the thesis' ``Ts = 1.5e-3``) and
``smoothing ≥ 0`` (0: the exact law).
"""

from __future__ import annotations

from ._base import SMOOTHING_SCALES, Controller, saturate_u, smooth_clip, smooth_sign
from .extend import (
    Extension,
    FeedforwardGains,
    GainSpec,
    ScheduledGains,
    build_extended,
    extend_gains,
    extension_of,
    flatten_gains,
    gain_specs,
    leaf_paths,
    parse_extension,
    replace_leaves,
)
from .gpi import GPI, GPI_DEFAULT, GPI_FULL, GPIFullGains, GPIGains, GPIState, gpi_full_gains
from .npid import NPID, NPIDGains, NPIDState
from .pid import PID, PIDGains, PIDState, make_pid
from .smc import SMC, SMCGains, SMCState
from .thesis import (
    NPID_TABLE_COLUMNS,
    PID_TABLE_COLUMNS,
    SMC_TABLE_COLUMNS,
    SMC_TABLE_READINGS,
    TABLE_5_1,
    TABLE_5_2,
    TABLE_5_3,
    THESIS_RMSE_MM,
    reference_gains,
    thesis_gains,
)

CONTROLLERS: dict[str, Controller] = {"pid": PID, "smc": SMC, "npid": NPID, "gpi": GPI}
"""Registry: name → :class:`Controller` (the plain controllers; extended ones by name, below)."""

VARIANTS: dict[str, Controller] = {"gpi_full": GPI_FULL}
"""Plain controllers reachable by name but not listed as registry entries (array gains)."""


def parse_controller_name(name: str) -> Controller:
    """The controller a name spells: a registry name, or an extended one
    ``base[@y<K>[s]][+pva][+coulomb][+spline<N>|+pwl<N>]`` (:mod:`pneujax.controllers.extend`).
    One name always gives the same :class:`Controller` object; its ``name`` is the canonical
    spelling.

    Raises:
        ValueError: unknown base, term or a bad size; the message lists the valid names.
    """
    bases = {**CONTROLLERS, **VARIANTS}
    if isinstance(name, str) and name in bases:
        return bases[name]
    if isinstance(name, str) and ("+" in name or "@" in name):
        ext = parse_extension(name, bases)
        return build_extended(ext, bases[ext.base])
    raise ValueError(f"unknown controller {name!r}; valid: {list(CONTROLLERS)}")


def get_controller(name: str | Controller) -> Controller:
    """Look up a controller by name (a :class:`Controller` is returned as is).

    Raises:
        ValueError: unknown name; the message lists the valid names.
    """
    if isinstance(name, Controller):
        return name
    return parse_controller_name(name)


def with_feedforward(
    base: str | Controller,
    pva: bool = False,
    coulomb: bool = False,
    spline: int = 0,
    degree: int = 3,
) -> Controller:
    """``base`` with feedforward: PVA terms, a Coulomb term and/or a learned B-spline ``u_ff(t)``
    of ``spline`` coefficients (``degree`` 3: cubic, 1: linear); the same object as the name
    ``"<base>+pva+coulomb+spline<N>"`` gives.

    Raises:
        ValueError: no term asked for, a bad degree or size, or a base that is not a named one.
    """
    if degree not in (1, 3):
        raise ValueError(f"spline degree must be 1 or 3, got {degree!r}")
    if not (pva or coulomb or spline):
        raise ValueError("with_feedforward needs at least one of pva, coulomb, spline")
    name = get_controller(base).name
    name += "+pva" * bool(pva) + "+coulomb" * bool(coulomb)
    if spline:
        name += f"+{'spline' if degree == 3 else 'pwl'}{int(spline)}"
    return get_controller(name)


def with_schedule(base: str | Controller, knots: int = 8, split_sign: bool = False) -> Controller:
    """``base`` with each tunable gain scheduled piecewise linearly on ``y`` over ``knots`` knots
    (two tables by the sign of ``ẏ_d`` if ``split_sign``): the name ``"<base>@y<K>[s]"``.

    Raises:
        ValueError: a bad knot count, or a base that already has a schedule or feedforward.
    """
    name = get_controller(base).name
    if extension_of(name) is not None:
        raise ValueError(f"schedule the plain controller, not {name!r} (spell it base@y<K>+...)")
    return get_controller(f"{name}@y{int(knots)}" + ("s" if split_sign else ""))


__all__ = [
    "CONTROLLERS",
    "Extension",
    "FeedforwardGains",
    "GPI",
    "GPIFullGains",
    "GPIGains",
    "GPIState",
    "GPI_DEFAULT",
    "GPI_FULL",
    "GainSpec",
    "ScheduledGains",
    "VARIANTS",
    "extend_gains",
    "extension_of",
    "flatten_gains",
    "gain_specs",
    "gpi_full_gains",
    "leaf_paths",
    "parse_controller_name",
    "replace_leaves",
    "with_feedforward",
    "with_schedule",
    "Controller",
    "NPID",
    "NPIDGains",
    "NPIDState",
    "NPID_TABLE_COLUMNS",
    "PID",
    "PIDGains",
    "PIDState",
    "PID_TABLE_COLUMNS",
    "SMC",
    "SMCGains",
    "SMCState",
    "SMC_TABLE_COLUMNS",
    "SMC_TABLE_READINGS",
    "SMOOTHING_SCALES",
    "TABLE_5_1",
    "TABLE_5_2",
    "TABLE_5_3",
    "THESIS_RMSE_MM",
    "get_controller",
    "make_pid",
    "saturate_u",
    "smooth_clip",
    "smooth_sign",
    "reference_gains",
    "thesis_gains",
]
