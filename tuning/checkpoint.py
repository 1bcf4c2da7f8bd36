"""Saving and resuming a tuning run, atomically (a crash never leaves a half-written file)."""

from __future__ import annotations

import os
import pickle
import tempfile
from pathlib import Path

import jax

from .autotune import TuneState


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_state(path: str | os.PathLike, state: TuneState, key: dict) -> None:
    """Save ``state`` with a ``key`` describing the problem (checked on resume)."""
    payload = {"key": key, "state": jax.device_get(state)}
    atomic_write_bytes(path, pickle.dumps(payload))


def load_state(path: str | os.PathLike, key: dict) -> TuneState:
    """Load a state saved by :func:`save_state`; ``ValueError`` if it belongs to another problem."""
    with open(path, "rb") as f:
        payload = pickle.load(f)
    if payload.get("key") != key:
        raise ValueError(
            f"checkpoint {str(path)!r} is for a different run {payload.get('key')}, not {key}"
        )
    return payload["state"]
