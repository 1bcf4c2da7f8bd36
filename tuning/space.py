"""The search space: which gain leaves are tuned, their coordinates ``θ``, inside a box.

The tuner works on one flat vector ``θ`` of ``P`` entries per member, the tuned leaves of the
gains pytree one after the other (a leaf of shape ``(K,)`` takes ``K`` entries, in C order):

* a **log** leaf (a positive gain: every plain controller's gains, scheduled knot values) has
  ``θ = log(gain)``, projected onto ``[log(lo), log(hi)]``; the default box is a band of a
  factor ``band`` on either side of the thesis' gains (Tables 5.1–5.3): ``[g/band, g·band]``;
  over several trajectories, around the smallest and largest thesis value;
* a **linear** leaf (a signed feedforward gain or spline coefficient,
  :func:`pneujax.controllers.gain_specs`) has ``θ = value / s`` with ``s = (hi − lo) / 10``, the
  box's width over 10: its box is 10 wide in ``θ``, about as wide as a log leaf's at band 100
  (ln 10⁴ ≈ 9.2), so one step size (Adam's, CMA-ES's ``σ``) suits both. The box is the leaf's
  absolute default box (``GainSpec.box``, in the leaf's unit) unless ``bounds`` overrides it.

A plain controller's space (scalar log leaves only) is what it was before vector leaves existed,
so plain controllers tune bit for bit as before (tests/test_tune_extended.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pneujax.controllers import (
    extension_of,
    flatten_gains,
    gain_specs,
    get_controller,
    reference_gains,
    replace_leaves,
)

DEFAULT_BAND = 10.0
"""Default half-width of the box, as a factor on the thesis' gains."""

LINEAR_WIDTH = 10.0
"""Width of a linear leaf's box in ``θ`` units (``θ = value · LINEAR_WIDTH / (hi − lo)``)."""


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Tuned leaves of one controller's gains, their coordinates and their box.

    Attributes:
        controller: Registry name (or an extended name, e.g. ``"npid+spline64"``).
        fields: Dotted paths of the tuned leaves (plain controllers: field names).
        lo: Lower bounds per entry of ``θ``, shape ``(P,)``, in the leaves' units.
        hi: Upper bounds, shape ``(P,)``.
        shapes: Shape of each tuned leaf (``()``: a scalar); default all scalars.
        scales: ``"log"`` or ``"linear"`` per tuned leaf; default all ``"log"``.
    """

    controller: str
    fields: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray
    shapes: tuple = None
    scales: tuple = None

    def __post_init__(self):
        if self.shapes is None:
            object.__setattr__(self, "shapes", ((),) * len(self.fields))
        if self.scales is None:
            object.__setattr__(self, "scales", ("log",) * len(self.fields))

    # -- layout of θ -----------------------------------------------------------------------
    @property
    def sizes(self) -> tuple[int, ...]:
        """Entries of ``θ`` per tuned leaf."""
        return tuple(math.prod(s) for s in self.shapes)

    @property
    def size(self) -> int:
        """``P``: entries of ``θ`` (the dimension of the search)."""
        return int(sum(self.sizes))

    @property
    def plain(self) -> bool:
        """Scalar log leaves only (the space of a plain controller)."""
        return all(s == () for s in self.shapes) and all(s == "log" for s in self.scales)

    @property
    def entry_names(self) -> tuple[str, ...]:
        """One name per entry of ``θ``: the path, with ``[i]`` (C order) for array leaves."""
        out = []
        for f, shape in zip(self.fields, self.shapes, strict=True):
            if shape == ():
                out.append(f)
            else:
                out.extend(f"{f}[{', '.join(map(str, i))}]" for i in np.ndindex(*shape))
        return tuple(out)

    def _per_entry(self, per_leaf) -> np.ndarray:
        return np.repeat(np.asarray(per_leaf, dtype=object), self.sizes)

    @property
    def is_log(self) -> np.ndarray:
        """Bool ``(P,)``: entries searched as ``log(value)``."""
        return self._per_entry([s == "log" for s in self.scales]).astype(bool)

    @property
    def factors(self) -> tuple[float, ...]:
        """Per tuned leaf: ``s`` of ``value = s·θ`` for a linear leaf, 0.0 for a log leaf (a
        static description of the map, what :class:`tuning.objective.Spec` holds)."""
        out, o = [], 0
        for n, scale in zip(self.sizes, self.scales, strict=True):
            out.append(0.0 if scale == "log" else float((self.hi[o] - self.lo[o]) / LINEAR_WIDTH))
            o += n
        return tuple(out)

    @property
    def scale_vector(self) -> np.ndarray:
        """``s`` per entry (1 for log entries)."""
        f = self._per_entry(self.factors).astype(float)
        return np.where(self.is_log, 1.0, f)

    def to_theta(self, values) -> np.ndarray:
        """``θ`` (``(..., P)``) of flat leaf values in their units."""
        v = np.asarray(values, dtype=float)
        if self.plain:
            return np.log(v)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.is_log, np.log(v), v / self.scale_vector)

    def from_theta(self, theta) -> np.ndarray:
        """Flat leaf values (``(..., P)``, their units) of ``θ``."""
        t = np.asarray(theta, dtype=float)
        if self.plain:
            return np.exp(t)
        return np.where(self.is_log, np.exp(t), t * self.scale_vector)

    @property
    def log_lo(self) -> np.ndarray:
        """Lower bound of the box in ``θ`` (log(lo) for log entries, lo/s for linear ones)."""
        return self.to_theta(self.lo)

    @property
    def log_hi(self) -> np.ndarray:
        """Upper bound of the box in ``θ``."""
        return self.to_theta(self.hi)

    theta_lo = log_lo
    theta_hi = log_hi

    # -- gains <-> flat values -------------------------------------------------------------
    def values(self, gains) -> np.ndarray:
        """The tuned leaves of a gains pytree as a flat float array ``(P,)``, their units."""
        if self.plain and extension_of(self.controller) is None:
            return np.array([float(getattr(gains, f)) for f in self.fields])
        flat = flatten_gains(gains)
        parts = [np.asarray(flat[f], dtype=float).reshape(-1) for f in self.fields]
        return np.concatenate(parts) if parts else np.zeros(0)

    def theta_of(self, gains) -> np.ndarray:
        """``θ`` ``(P,)`` of a gains pytree."""
        return self.to_theta(self.values(gains))

    def gains_with(self, gains, theta_row):
        """``gains`` with the tuned leaves set from one row of ``θ`` (``(P,)``): Python floats
        for scalar leaves, numpy arrays of the leaf's shape otherwise."""
        v = self.from_theta(theta_row)
        if self.plain and extension_of(self.controller) is None:
            return gains._replace(**{f: float(x) for f, x in zip(self.fields, v, strict=True)})
        out, o = {}, 0
        for f, shape, n in zip(self.fields, self.shapes, self.sizes, strict=True):
            out[f] = float(v[o]) if shape == () else v[o : o + n].reshape(shape)
            o += n
        return replace_leaves(gains, out)

    def at_edge(self, values, rtol: float = 1e-3) -> list[str]:
        """Names of the entries (:attr:`entry_names`) that sit at a bound of the box (within
        ``rtol`` of its width in ``θ``), from flat leaf values ``(P,)``."""
        v = self.to_theta(values)
        lo, hi = self.log_lo, self.log_hi
        span = hi - lo
        near = (v - lo < rtol * span) | (hi - v < rtol * span)
        return [f for f, n in zip(self.entry_names, near, strict=True) if n]


def make_space(
    controller: str,
    trajectories,
    band: float = DEFAULT_BAND,
    fields=None,
    bounds: dict | None = None,
) -> GainSpace:
    """Build the :class:`GainSpace` for ``controller`` around its thesis gains.

    Args:
        controller: ``"pid"``, ``"smc"``, ``"npid"``, ``"gpi"``, ``"gpi_full"`` or an extended
            name (``"npid@y8+pva+spline64"``, :mod:`pneujax.controllers.extend`).
        trajectories: Trajectory names whose thesis gains centre the box of the log leaves.
        band: Factor > 1: a log leaf's box is ``[min_j g_j / band, max_j g_j · band]`` per
            entry (the relative box of :func:`pneujax.controllers.gain_specs` at band 100).
        fields: Leaves to tune, by path (default: the controller's ``tunable``). A plain
            controller may list any of its fields (searched in log space, as positive gains).
        bounds: Optional ``{path: (lo, hi)}`` overriding the box of some leaves (every entry
            of an array leaf), in the leaf's unit.

    Raises:
        ValueError: unknown field, ``band <= 1``, a non-positive thesis gain of a log leaf, a
            linear leaf without a finite box, or a bad bound.
    """
    ctrl = get_controller(controller)
    if not (np.isfinite(band) and band > 1.0):
        raise ValueError(f"band must be a finite factor > 1, got {band!r}")
    fields = tuple(ctrl.tunable if fields is None else fields)
    unknown = [f for f in fields if f not in ctrl.gain_names]
    if unknown or not fields:
        raise ValueError(
            f"cannot tune {unknown or fields!r} for {ctrl.name!r}; valid: {list(ctrl.tunable)}"
        )
    if len(set(fields)) != len(fields):
        raise ValueError(f"a field is listed twice in {fields!r}")
    extended = extension_of(ctrl.name) is not None
    specs = {s.path: s for s in gain_specs(ctrl)}
    gains = [reference_gains(ctrl.name, t) for t in trajectories]
    flats = [flatten_gains(g) for g in gains]
    bounds = dict(bounds or {})
    for f in bounds:
        if f not in fields:
            raise ValueError(f"bound for {f!r}, which is not tuned; tuned: {list(fields)}")
    lo, hi, shapes, scales = [], [], [], []
    for f in fields:
        spec = specs[f]
        # A plain controller's fields are positive gains (the space before extensions existed).
        scale = spec.scale if (extended or spec.shape) else "log"
        table = np.stack([np.asarray(fl[f], dtype=float).reshape(-1) for fl in flats])
        if scale == "log":
            if np.any(table <= 0):
                raise ValueError(
                    f"log-parametrised tuning needs positive thesis gains, got {f}={table}"
                )
            f_lo, f_hi = table.min(axis=0) / band, table.max(axis=0) * band
        else:
            f_lo = np.full(table.shape[1], float(spec.box[0]))
            f_hi = np.full(table.shape[1], float(spec.box[1]))
        if f in bounds:
            b_lo, b_hi = bounds[f]
            ok = b_lo < b_hi and np.isfinite(b_lo) and np.isfinite(b_hi)
            if not (ok and (scale == "linear" or b_lo > 0)):
                want = "lo < hi, finite" if scale == "linear" else "0 < lo < hi"
                raise ValueError(f"bound for {f!r} must satisfy {want}, got ({b_lo}, {b_hi})")
            f_lo, f_hi = np.full_like(f_lo, b_lo), np.full_like(f_hi, b_hi)
        if scale == "linear" and not (np.all(np.isfinite(f_lo)) and np.all(np.isfinite(f_hi))):
            raise ValueError(f"{f!r} has no finite box; pass bounds={{{f!r}: (lo, hi)}}")
        lo.append(f_lo)
        hi.append(f_hi)
        shapes.append(tuple(spec.shape) if extended or spec.shape else ())
        scales.append(scale)
    return GainSpace(
        ctrl.name, fields, np.concatenate(lo), np.concatenate(hi), tuple(shapes), tuple(scales)
    )
