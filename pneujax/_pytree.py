"""Frozen dataclasses that are JAX pytrees, with validation only on concrete values.

Every float field is a leaf, so ``jax.grad``, ``vmap`` and optax see it. Unflattening (inside
``jit``/``vmap``/``grad``) bypasses ``__init__``: validation runs when a user builds the object
from concrete numbers, never on tracers.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from typing import Any, TypeVar

import jax
import numpy as np

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass registered as a pytree (all fields are leaves)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = tuple(f.name for f in dataclasses.fields(cls))

    def flatten_with_keys(obj):
        return [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in names], None

    def flatten(obj):
        return [getattr(obj, n) for n in names], None

    def unflatten(_, leaves):
        obj = object.__new__(cls)
        for n, v in zip(names, leaves, strict=True):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    cls._field_names = names  # type: ignore[attr-defined]
    return cls


def concrete_values(value: Any) -> np.ndarray | None:
    """Return ``value`` as a float numpy array, or ``None`` if it is a tracer / not numeric."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None


def fields_of(obj) -> Iterator[tuple[str, Any]]:
    for name in obj._field_names:
        yield name, getattr(obj, name)


def check_finite(cls_name: str, name: str, value: Any) -> np.ndarray | None:
    """Raise ``ValueError`` naming the field if a concrete value is NaN or infinite."""
    arr = concrete_values(value)
    if arr is None:
        return None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{cls_name}.{name} must be finite, got {_show(value)}")
    return arr


def _show(value: Any) -> str:
    arr = np.asarray(value)
    if arr.ndim == 0:
        v = float(arr)
        return repr(v) if not math.isnan(v) else "nan"
    return np.array2string(arr, threshold=6)


show = _show
