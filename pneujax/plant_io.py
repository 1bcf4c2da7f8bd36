"""Plant files: the JSON that ``pneujax fit`` writes and ``--plant FILE`` / ``load_plant`` read.

Format ``pneujax-plant/1``::

    {"format": "pneujax-plant/1",
     "params": {"A1": 5.0265e-4, "M": 6.1, ...},      every PlantParams field, SI units
     "stderr": {"M": 0.02, "Fv": 3.1, "V20": null},  fitted fields only; null = not identifiable
     "meta": {...}}                                  free-form (the fit's settings, say)

Units are those of :class:`pneujax.PlantParams` (SI: m, kg, Pa absolute, N·s/m, m³/(s·Pa·V)).
The file is written with every field, so it is self-contained; a file that lacks a field (an
older file, or one written by hand) takes that field's default (so the extended plant's effects,
which default to "off", stay off when an older file is read).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from typing import Any

import numpy as np

from .params import PlantParams

FORMAT = "pneujax-plant/1"


def _number(value: Any) -> bool:
    return (
        not isinstance(value, bool)
        and isinstance(value, (int, float))
        and math.isfinite(float(value))
    )


def plant_document(params: PlantParams, stderr: dict | None = None, meta: dict | None = None):
    """The JSON document (a dict) of a plant file; see the module docstring.

    Args:
        params: Plant parameters with concrete scalar leaves (not batched, not traced).
        stderr: ``{field: standard error or None}`` in the field's unit, for the fitted fields;
            ``None`` (JSON null) or a non-finite value marks a field that was not identifiable.
        meta: Free-form JSON-serialisable information (stored under ``"meta"``).

    Raises:
        ValueError: a leaf that is not a finite scalar, or an unknown field in ``stderr``.
    """
    if not isinstance(params, PlantParams):
        raise ValueError(f"params must be a PlantParams, got {type(params).__name__}")
    values = {}
    for name in PlantParams._field_names:
        arr = np.asarray(getattr(params, name), dtype=float)
        if arr.shape != () or not np.isfinite(arr):
            raise ValueError(f"PlantParams.{name} must be a finite scalar to be saved, got {arr}")
        values[name] = float(arr)
    doc: dict[str, Any] = {"format": FORMAT, "params": values}
    if stderr is not None:
        unknown = sorted(set(stderr) - set(PlantParams._field_names))
        if unknown:
            raise ValueError(f"stderr names unknown PlantParams field(s) {unknown}")
        doc["stderr"] = {
            k: (float(v) if v is not None and math.isfinite(float(v)) else None)
            for k, v in stderr.items()
        }
    if meta is not None:
        doc["meta"] = meta
    return doc


def save_plant(path, params: PlantParams, stderr: dict | None = None, meta: dict | None = None):
    """Write a ``pneujax-plant/1`` file atomically (temporary file + ``os.replace``).

    A reader never sees a half-written file, and a failed write leaves any old file in place.
    Arguments as :func:`plant_document`. Returns the path.
    """
    text = json.dumps(plant_document(params, stderr, meta), indent=2, allow_nan=False) + "\n"
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_plant(path) -> PlantParams:
    """Read a ``pneujax-plant/1`` file into :class:`PlantParams` (:func:`read_plant` without
    the standard errors)."""
    return read_plant(path)[0]


def read_plant(path) -> tuple[PlantParams, dict | None]:
    """Read a ``pneujax-plant/1`` file: its :class:`PlantParams` and its ``stderr`` section.

    Fields missing from the file take their :class:`PlantParams` defaults (an extended-plant
    effect that a file does not mention is off). ``meta`` is not read.

    Returns:
        ``(params, stderr)``: ``stderr`` is ``{field: standard error in the field's unit, or
        None where not identifiable}`` for the fitted fields, or None when the file has no
        ``stderr`` section (a plant written by hand, not fitted).

    Raises:
        ValueError: one line naming the file and the problem: unreadable file or bad JSON, wrong
            ``format`` tag, unknown field (named), a value that is not a finite number, a
            standard error that is neither null nor a finite number >= 0, or a value that
            :class:`PlantParams` rejects (e.g. ``M <= 0``).
    """
    where = f"plant file {os.fspath(path)!r}"
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read {where}: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{where} is not a {FORMAT} file (format: {got!r})")
    values = doc.get("params")
    if not isinstance(values, dict):
        raise ValueError(f"{where}: 'params' must be an object of field: number")
    valid = PlantParams._field_names
    for section, names in (("params", values), ("stderr", doc.get("stderr") or {})):
        if not isinstance(names, dict):
            raise ValueError(f"{where}: {section!r} must be an object of field: number")
        unknown = sorted(set(names) - set(valid))
        if unknown:
            raise ValueError(
                f"{where}: unknown PlantParams field(s) {unknown} in {section!r}; "
                f"valid: {list(valid)}"
            )
    for name, value in values.items():
        if not _number(value):
            raise ValueError(f"{where}: params.{name} must be a finite number, got {value!r}")
    stderr = doc.get("stderr")
    for name, value in (stderr or {}).items():
        if value is not None and not (_number(value) and float(value) >= 0):
            raise ValueError(
                f"{where}: stderr.{name} must be null or a finite number >= 0, got {value!r}"
            )
    try:
        params = PlantParams(**{k: float(v) for k, v in values.items()})
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    if stderr is None:
        return params, None
    return params, {k: (None if v is None else float(v)) for k, v in stderr.items()}
