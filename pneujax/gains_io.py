"""Gains files: the JSON that ``pneujax autotune`` writes and ``pneujax simulate`` reads.

Format ``pneujax-gains/1``::

    {"format": "pneujax-gains/1",
     "controllers": {
        "pid": {"per_trajectory": {"yd1": {"kp": 80.1, "ki": 0.4, ...}, ...},
                "shared": {"kp": ..., ...},
                "units": {"kp": "V/m", ...}}}}

Every entry holds all fields of the controller's gains (tuned or not), so a file is
self-contained.
"""

from __future__ import annotations

import json
import math
import os

from .controllers import get_controller

FORMAT = "pneujax-gains/1"
GAIN_MODES = ("per_trajectory", "shared")


def gains_to_dict(gains) -> dict:
    """A gains NamedTuple as ``{field: float}``."""
    return {k: float(v) for k, v in gains._asdict().items()}


def gains_from_dict(controller: str, values: dict):
    """Build a controller's gains from ``{field: float}`` (``ValueError`` on a bad field/value)."""
    ctrl = get_controller(controller)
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
        controller: ``"pid"``, ``"smc"`` or ``"npid"``.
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
