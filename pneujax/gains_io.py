"""Gains files: the JSON that ``pneujax autotune`` writes and ``pneujax simulate`` reads.

Format ``pneujax-gains/1``::

    {"format": "pneujax-gains/1",
     "controllers": {
        "pid": {"per_trajectory": {"yd1": {"kp": 80.1, "ki": 0.4, ...}, ...},
                "shared": {"kp": ..., ...},
                "units": {"kp": "V/m", ...}}}}

Every entry holds all fields of the controller's gains (tuned or not), so a file is
self-contained. An extended controller (``"npid@y8+pva+spline64"``,
:mod:`pneujax.controllers.extend`) is stored under its canonical name, its gains by dotted leaf
path (``"base.table.kp"``, ``"ff.spline"``) with array leaves as (nested) lists::

    "npid+pva+spline8": {"per_trajectory": {"yd1": {"base.k_py": 200.0, ...,
                                                     "ff.spline": [0.0, ...]}}, ...}
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .controllers import extension_of, flatten_gains, get_controller, reference_gains

FORMAT = "pneujax-gains/1"
GAIN_MODES = ("per_trajectory", "shared")


def gains_to_dict(gains) -> dict:
    """A gains pytree as ``{path: float}`` (``{field: float}`` for a flat NamedTuple); an array
    leaf becomes a (nested) list of floats."""
    out = {}
    for k, v in flatten_gains(gains).items():
        a = np.asarray(v, dtype=float)
        out[k] = float(a) if a.ndim == 0 else a.tolist()
    return out


def _leaf_value(name: str, path: str, v, shape):
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} gain {path} must be numbers, got {v!r}") from None
    if isinstance(v, bool) or a.shape != tuple(shape) or not np.all(np.isfinite(a)):
        raise ValueError(
            f"{name} gain {path} must be finite numbers of shape {tuple(shape)}, got {v!r}"
        )
    return float(a) if a.ndim == 0 else a


def _tree_from_dict(ctrl, values: dict):
    """Gains of a controller whose leaves are not all scalar fields, from ``{path: value}``."""
    template = reference_gains(ctrl.name, "yd1")
    flat = flatten_gains(template)
    unknown = sorted(set(values) - set(flat))
    missing = sorted(set(flat) - set(values))
    if unknown or missing:
        raise ValueError(
            f"{ctrl.name} gains: unknown {unknown}, missing {missing}; valid: {list(flat)}"
        )
    leaves = [_leaf_value(ctrl.name, p, values[p], np.shape(v)) for p, v in flat.items()]
    import jax

    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)


def gains_from_dict(controller: str, values: dict):
    """Build a controller's gains from ``{field: float}`` (``{path: value}`` for an extended
    controller or one with array leaves); ``ValueError`` on a bad field/value."""
    ctrl = get_controller(controller)
    if not isinstance(values, dict):
        raise ValueError(f"{ctrl.name} gains must be a JSON object, got {values!r}")
    if extension_of(ctrl) is not None or ctrl.name == "gpi_full":
        return _tree_from_dict(ctrl, values)
    unknown = sorted(set(values) - set(ctrl.gain_names))
    if unknown:
        raise ValueError(f"unknown {ctrl.name} gain(s) {unknown}; valid: {list(ctrl.gain_names)}")
    out = {}
    for k, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{ctrl.name} gain {k} must be a finite number, got {v!r}")
        out[k] = float(v)
    try:
        return ctrl.gains_type(**out)
    except TypeError as err:
        raise ValueError(f"incomplete {ctrl.name} gains {sorted(out)}: {err}") from None


def gains_document(entries: dict) -> dict:
    """``{controller: {"per_trajectory": {traj: gains}, "shared": gains|None}}`` → JSON dict."""
    doc = {"format": FORMAT, "controllers": {}}
    for name, entry in entries.items():
        ctrl = get_controller(name)
        item = {"units": dict(ctrl.gain_units)}
        item["per_trajectory"] = {
            t: gains_to_dict(g) for t, g in entry.get("per_trajectory", {}).items()
        }
        if entry.get("shared") is not None:
            item["shared"] = gains_to_dict(entry["shared"])
        doc["controllers"][ctrl.name] = item
    return doc


def load_gains(
    path: str | os.PathLike,
    controller: str,
    trajectory: str | None = None,
    mode: str = "per_trajectory",
):
    """Load one gain set from a gains file.

    Args:
        path: JSON file written by ``pneujax autotune`` (or by hand, same format).
        controller: ``"pid"``, ``"smc"``, ``"npid"``, ``"gpi"`` or an extended name.
        trajectory: Needed for ``mode="per_trajectory"``.
        mode: ``"per_trajectory"`` or ``"shared"``.

    Raises:
        ValueError: unreadable file, wrong format, or missing controller/trajectory/mode.
    """
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read gains file {str(path)!r}: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{str(path)!r} is not a {FORMAT} file")
    ctrl = get_controller(controller)
    entry = doc.get("controllers", {}).get(ctrl.name)
    if entry is None:
        raise ValueError(
            f"{str(path)!r} has no gains for {ctrl.name!r}; it has "
            f"{sorted(doc.get('controllers', {}))}"
        )
    if mode not in GAIN_MODES:
        raise ValueError(f"unknown gains mode {mode!r}; valid: {list(GAIN_MODES)}")
    if mode == "shared":
        if "shared" not in entry:
            raise ValueError(f"{str(path)!r} has no shared gains for {ctrl.name!r}")
        return gains_from_dict(ctrl.name, entry["shared"])
    per = entry.get("per_trajectory", {})
    if trajectory not in per:
        raise ValueError(
            f"{str(path)!r} has no {ctrl.name!r} gains for trajectory {trajectory!r}; it has "
            f"{sorted(per)}"
        )
    return gains_from_dict(ctrl.name, per[trajectory])
