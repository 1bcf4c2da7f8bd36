"""The thesis' gains (Tables 5.1–5.3) and experimental RMSE (Table 5.4) as data.

Tables are stored as printed (rows per trajectory, columns in the printed order); the mapping of
columns to gain fields is one constant per table. Readings of garbled OCR cells (NOTES.md):

* Table 5.2's header is lost. Its columns (2500 or 3500 | 120 | 4) are read as
  ``φ`` (boundary layer, m/s²), ``k_s`` (V), ``λ`` (rad/s): :data:`SMC_TABLE_COLUMNS`.
* Table 5.3: the first column's cells "5.", "Ð." and "𝒟" are read as 5; the κ column's "1̄" and
  "−1̄" as κ = 1.
"""

from __future__ import annotations

import numpy as np

from ..references import THESIS_TRAJECTORIES, get_reference
from .extend import DEFAULT_DURATION, extend_gains, extension_of
from .gpi import GPI_DEFAULT, gpi_full_gains
from .npid import NPID, NPIDGains
from .pid import PID, PIDGains
from .smc import SMCGains

PID_TABLE_COLUMNS = PID.tunable
"""Table 5.1's columns: the PID's tunable gains ``kp, ki, kd`` (V/m, V/(m·s), V·s/m), the order of
both (pneujax.controllers.pid.PID_GAIN_FIELDS is their one home)."""

TABLE_5_1 = {
    "yd1": (65.0, 0.5, 0.05),
    "yd2": (100.0, 0.5, 0.05),
    "yd3": (65.0, 0.5, 0.05),
    "yd4": (65.0, 0.5, 0.05),
    "yd5": (150.0, 0.5, 0.2),
    "yd6": (150.0, 0.5, 0.2),
}

SMC_TABLE_READINGS = {
    "notes": ("phi", "k_s", "lam"),
    "swapped": ("phi", "lam", "k_s"),
}
"""Readings of Table 5.2's lost header, the only place the column mapping is made.

* ``"swapped"`` (**default**): φ = 2500/3500 (m/s²), λ = 120 (rad/s), k_s = 4 (V).
* ``"notes"`` (NOTES.md's first reading): φ = 2500/3500, k_s = 120 (V), λ = 4 (rad/s).

Why the default is ``"swapped"``: the calibration of ``PlantParams.test_bed()`` to Table 5.4
held the SMC cells out (``experiments/calibrate_table_5_4.py``), and on the calibrated plant the
held-out cells support the swapped reading: mean squared log ratio to Table 5.4 of 0.38 against
1.55 (3 of 6 cells within a factor 2 with either). With the ``"notes"`` reading the SMC does not
leave its start on the calibrated plant (RMSE = amplitude/√2 on every sine, no chatter), and on
``PlantParams()`` it runs a limit cycle near top speed (147–227 mm on every trajectory: k_s =
120 V with the ``d1·ẏ/n0`` term of (3.8), positive velocity feedback of ≈ 2.1 V per m/s); the
swapped reading chatters, as chapter 5 says the bench's SMC did (RMS of Δu 1.9 V against 0.05 V
for the PID and NPID). Pass ``smc_reading="notes"`` for the other reading.
"""

SMC_DEFAULT_READING = "swapped"
"""The reading :func:`thesis_gains` uses unless told otherwise (see :data:`SMC_TABLE_READINGS`)."""

SMC_TABLE_COLUMNS = SMC_TABLE_READINGS[SMC_DEFAULT_READING]
"""The default reading of Table 5.2's columns: φ (m/s²), λ (rad/s), k_s (V)."""

TABLE_5_2 = {
    "yd1": (2500.0, 120.0, 4.0),
    "yd2": (3500.0, 120.0, 4.0),
    "yd3": (2500.0, 120.0, 4.0),
    "yd4": (3500.0, 120.0, 4.0),
    "yd5": (3500.0, 120.0, 4.0),
    "yd6": (3500.0, 120.0, 4.0),
}

NPID_TABLE_COLUMNS = NPID.tunable
"""Table 5.3's columns: kβf, kβy, kγf, kγy, kpy, λy, λz, kd, κ, kpf. They are the cascade NPID's
tunable gains, in the order of both (:class:`NPIDGains` lists Table 5.3's columns first;
pneujax.controllers.npid.NPID_GAIN_FIELDS is their one home)."""

_NPID_FINE = (5.0, 150.0, 0.01, 0.03)
_NPID_SQUARE = (15.0, 15.0, 5e-5, 5e-7)
_NPID_TAIL = (200.0, 125.0, 350.0, 1.0, 0.025)

TABLE_5_3 = {
    "yd1": (*_NPID_FINE, 50.0, *_NPID_TAIL),
    "yd2": (*_NPID_FINE, 95.0, *_NPID_TAIL),
    "yd3": (*_NPID_FINE, 50.0, *_NPID_TAIL),
    "yd4": (*_NPID_FINE, 50.0, *_NPID_TAIL),
    "yd5": (*_NPID_SQUARE, 100.0, *_NPID_TAIL),
    "yd6": (*_NPID_SQUARE, 80.0, *_NPID_TAIL),
}

_TABLES = {
    "pid": (PIDGains, PID_TABLE_COLUMNS, TABLE_5_1),
    "smc": (SMCGains, SMC_TABLE_COLUMNS, TABLE_5_2),
    "npid": (NPIDGains, NPID_TABLE_COLUMNS, TABLE_5_3),
}

THESIS_RMSE_MM = {
    "pid": {
        "yd1": 19.369,
        "yd2": 22.259,
        "yd3": 10.343,
        "yd4": 7.098,
        "yd5": 245.301,
        "yd6": 10.449,
    },
    "smc": {
        "yd1": 13.756,
        "yd2": 94.943,
        "yd3": 14.619,
        "yd4": 8.893,
        "yd5": 327.969,
        "yd6": 22.126,
    },
    "npid": {"yd1": 1.435, "yd2": 2.139, "yd3": 2.227, "yd4": 2.252, "yd5": 223.702, "yd6": 8.887},
}
"""Table 5.4: experimental RMSE (5.7) on the test bed, mm, ``[controller][trajectory]``."""


def thesis_gains(controller: str, trajectory: str, smc_reading: str = SMC_DEFAULT_READING):
    """The thesis' gains of ``controller`` for ``trajectory`` as a gains pytree.

    Args:
        controller: ``"pid"`` (Table 5.1), ``"smc"`` (Table 5.2) or ``"npid"`` (Table 5.3).
        trajectory: ``"yd1"`` .. ``"yd6"``.
        smc_reading: Reading of Table 5.2's lost header, a key of :data:`SMC_TABLE_READINGS`
            (only used for ``"smc"``; default :data:`SMC_DEFAULT_READING`, ``"swapped"``).

    Returns:
        :class:`PIDGains`, :class:`SMCGains` or :class:`NPIDGains` of Python floats; fields not in
        the table keep their defaults (identified model, piston areas, ``u_max = 5`` V).

    Raises:
        ValueError: unknown controller or trajectory (the message lists the valid names).
    """
    name = getattr(controller, "name", controller)
    ext = extension_of(name)
    if ext is not None:
        base = thesis_gains(ext.base, trajectory, smc_reading)
        return extend_gains(name, base, get_reference(trajectory).duration)
    if name in _DEFAULTS:
        _check_trajectory(trajectory)
        return _DEFAULTS[name]()
    if name not in _TABLES:
        raise ValueError(
            f"unknown controller {controller!r}; valid: {list(_TABLES) + list(_DEFAULTS)}"
        )
    _check_trajectory(trajectory)
    if smc_reading not in SMC_TABLE_READINGS:
        raise ValueError(
            f"unknown SMC table reading {smc_reading!r}; valid: {list(SMC_TABLE_READINGS)}"
        )
    cls, columns, table = _TABLES[name]
    if name == "smc":
        columns = SMC_TABLE_READINGS[smc_reading]
    return cls(**dict(zip(columns, table[trajectory], strict=True)))


def _check_trajectory(trajectory):
    if trajectory not in THESIS_TRAJECTORIES:
        raise ValueError(
            f"no thesis gains for trajectory {trajectory!r}; valid: {list(THESIS_TRAJECTORIES)}"
        )


def _gpi_full_default():
    full = gpi_full_gains(GPI_DEFAULT)
    return full._replace(k=np.asarray(full.k), ell=np.asarray(full.ell))


_DEFAULTS = {"gpi": lambda: GPI_DEFAULT, "gpi_full": _gpi_full_default}
"""Controllers the thesis has no table for (its ch. 6 future work): one documented default for
every trajectory (:data:`pneujax.controllers.gpi.GPI_DEFAULT`)."""


REFERENCE_FALLBACK = "yd1"
"""The thesis trajectory whose gains stand in for a trajectory the thesis has no gains for."""


def reference_gains(controller: str, trajectory: str, fallback: str = REFERENCE_FALLBACK):
    """The gains a tuner starts from and normalises by on ``trajectory``: the thesis' gains
    (:func:`thesis_gains`) for ``yd1`` .. ``yd6``, and those of ``fallback`` (default ``yd1``,
    the wide slow sine) for any other trajectory, e.g. one read with ``--trajectory-file``.
    The GPI has one default for all (:data:`pneujax.controllers.gpi.GPI_DEFAULT`). An extended
    controller starts from its base's gains with the feedforward at 0 and flat schedules
    (:func:`pneujax.controllers.extend_gains`); a learned feedforward spans the trajectory's
    duration if it is registered, else 20 s.
    """
    t = trajectory if trajectory in THESIS_TRAJECTORIES else fallback
    ext = extension_of(getattr(controller, "name", controller))
    if ext is None:
        return thesis_gains(controller, t)
    try:
        duration = get_reference(trajectory).duration
    except ValueError:
        duration = DEFAULT_DURATION
    return extend_gains(ext.name, thesis_gains(ext.base, t), duration)
