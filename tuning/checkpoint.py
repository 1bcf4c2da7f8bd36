"""Saving and resuming a tuning run in a data-only format, atomically.

A checkpoint is one ``.npz`` file (numpy's zip of ``.npy`` arrays), read with
``numpy.load(..., allow_pickle=False)``: loading it can never run code (a pickle could). Besides
the arrays it holds one JSON document (member ``__meta__``, UTF-8 bytes) with

* ``format`` (:data:`FORMAT`) and ``version`` (:data:`VERSION`);
* ``key``, the description of the tuning problem (controller, trajectories, mode, starts, seed,
  box, duration, ...) and ``key_sha256``, its hash: a checkpoint resumes only the same problem;
* ``arrays``: name, shape and dtype of every array, in order, and ``sha256``, the hash of their
  bytes in that order (a changed or swapped array is detected);
* ``extra``: the JSON part of the state (the history).

:func:`load_checkpoint` rebuilds the state into the structure of a *template* (a state of the
same problem built without any simulation), so the file decides no types: names, shapes and
dtypes must match the template's exactly. Anything else (a truncated file, a pickle, another
program's ``.npz``, edited metadata or arrays, another problem) raises :class:`CheckpointError`
with a one-line message. The file is written via a temporary file and ``os.replace``, so a crash
never leaves a half-written checkpoint.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from pathlib import Path

import jax
import numpy as np

FORMAT = "pneujax-tune-checkpoint"
"""Format tag stored in every checkpoint."""
VERSION = 3
"""Version of the checkpoint layout; bumped whenever the saved state changes shape (3: the
gradient optimiser keeps its learning rate in its state, optax.inject_hyperparams)."""
_META = "__meta__"


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: unreadable, foreign, tampered or another problem."""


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


def key_hash(key: dict) -> str:
    """SHA-256 of the canonical JSON of a problem ``key``."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode("utf-8")).hexdigest()


def _as_json(key: dict) -> dict:
    """``key`` as it reads back from JSON (tuples become lists), for comparison."""
    return json.loads(json.dumps(key))


def _named_leaves(tree) -> list[tuple[str, np.ndarray]]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [(jax.tree_util.keystr(p), np.asarray(jax.device_get(x))) for p, x in leaves]


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for name, a in arrays:
        h.update(name.encode("utf-8"))
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _spec(arrays) -> list[dict]:
    return [{"name": n, "shape": list(a.shape), "dtype": a.dtype.str} for n, a in arrays]


def save_checkpoint(path: str | os.PathLike, tree, extra: dict, key: dict) -> None:
    """Save a pytree of arrays ``tree`` and a JSON-able dict ``extra`` for problem ``key``."""
    arrays = _named_leaves(tree)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "key": key,
        "key_sha256": key_hash(key),
        "arrays": _spec(arrays),
        "sha256": _digest(arrays),
        "extra": extra,
    }
    raw = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **{_META: raw}, **{f"a{i}": a for i, (_, a) in enumerate(arrays)})
    atomic_write_bytes(path, buf.getvalue())


def _one_line(err: BaseException) -> str:
    return " ".join(f"{type(err).__name__}: {err}".split())


def load_checkpoint(path: str | os.PathLike, template, key: dict):
    """Load what :func:`save_checkpoint` wrote, into the structure of ``template``.

    Args:
        path: The ``.npz`` file.
        template: A pytree of the expected structure, shapes and dtypes (values unused).
        key: The problem the checkpoint must belong to.

    Returns:
        ``(tree, extra)``: the arrays in ``template``'s structure (numpy) and the JSON part.

    Raises:
        CheckpointError: unreadable, truncated, foreign or tampered file, or another problem.
    """
    where = f"checkpoint {str(path)!r}"
    key = _as_json(key)
    try:
        with np.load(path, allow_pickle=False) as z:
            files = list(z.files)
            if _META not in files:
                raise CheckpointError(f"{where} is not a pneujax checkpoint (no metadata)")
            meta = json.loads(bytes(z[_META]).decode("utf-8"))
            loaded = {n: z[n] for n in files if n != _META}
    except CheckpointError:
        raise
    except Exception as err:  # BadZipFile, EOFError, OSError, pickled data, bad JSON, ...
        why = _one_line(err)
        raise CheckpointError(f"{where} is unreadable or not a checkpoint ({why})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{where} is not a pneujax checkpoint (format tag missing)")
    if meta.get("version") != VERSION:
        raise CheckpointError(
            f"{where} has format version {meta.get('version')!r}; this pneujax reads {VERSION}"
        )
    if meta.get("key") != key or meta.get("key_sha256") != key_hash(key):
        raise CheckpointError(f"{where} is for a different run {meta.get('key')}, not {key}")
    want = _named_leaves(template)
    spec = _spec(want)
    if meta.get("arrays") != spec:
        raise CheckpointError(f"{where} holds other arrays than this problem's state")
    if sorted(loaded) != sorted(f"a{i}" for i in range(len(want))):
        raise CheckpointError(f"{where} holds other array members than its metadata lists")
    arrays = [(s["name"], loaded[f"a{i}"]) for i, s in enumerate(spec)]
    if _spec(arrays) != spec:
        raise CheckpointError(f"{where}: array shapes or dtypes differ from its metadata")
    if _digest(arrays) != meta.get("sha256"):
        raise CheckpointError(f"{where}: array contents do not match their checksum (edited?)")
    extra = meta.get("extra")
    if not isinstance(extra, dict):
        raise CheckpointError(f"{where}: metadata has no state record")
    treedef = jax.tree_util.tree_structure(template)
    return jax.tree_util.tree_unflatten(treedef, [a for _, a in arrays]), extra


# -- the tuner's state -------------------------------------------------------------------------


def save_state(path: str | os.PathLike, state, key: dict) -> None:
    """Save a :class:`~tuning.driver.TuneState` (its arrays; the history as JSON) for ``key``."""
    save_checkpoint(path, state.arrays(), {"history": state.history}, key)


def load_state(path: str | os.PathLike, key: dict, template):
    """Load a :class:`~tuning.driver.TuneState` saved by :func:`save_state`.

    ``template`` is a state of the same problem (:func:`tuning.autotune.state_template`).
    Raises :class:`CheckpointError` (a ``ValueError``) for anything but a checkpoint of ``key``.
    """
    tree, extra = load_checkpoint(path, template.arrays(), key)
    history = extra.get("history")
    phase = int(tree["phase"])
    if not isinstance(history, list) or not 0 <= phase <= len(tree["states"]):
        raise CheckpointError(f"checkpoint {str(path)!r}: bad phase or history in its metadata")
    return type(template)(phase=phase, states=tuple(tree["states"]), history=history)
