"""Desired trajectories y_d1..y_d6 of thesis ch. 5 and the RMSE of (5.7).

The equations (5.1)–(5.6) were lost from the OCR of the thesis. The six trajectories here are a
**reconstruction** from the text (``docs/thesis_reading.md``, "Trajectories": two sine
frequencies, wide and fine amplitudes, two square waves switching every 2.5 s), centred at
L/2 = 0.38 m, 20 s each. Every built-in reference carries ``reconstructed=True``. The registry is
plain data: :func:`register_reference` adds or replaces entries, :func:`registered` does so for
the duration of a ``with`` block only, and :meth:`Reference.from_samples` builds one from
measured samples.

Each reference gives ``y_d`` and its first three derivatives, which the controllers of ch. 3 use
(SMC: ÿ_d and y⃛_d in (3.8); the cascade NPID: ẏ_d). Square waves have zero derivatives
everywhere except at their jumps, where none exists; they are reported as 0.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Reference:
    """A desired position trajectory.

    Attributes:
        name: Registry key, e.g. ``"yd1"``.
        fn: ``t (s, numpy array) -> (y_d, ẏ_d, ÿ_d, y⃛_d)`` in m, m/s, m/s², m/s³.
        duration: Length of a run, s.
        y0: Piston start position, m (the run starts at rest there).
        description: Human-readable formula.
        reconstructed: True when the trajectory is a reconstruction of a formula lost from the
            thesis (``docs/thesis_reading.md``, "Trajectories"), not the thesis' own equation.
    """

    name: str
    fn: Callable
    duration: float = 20.0
    y0: float | None = None
    description: str = ""
    reconstructed: bool = False

    def __post_init__(self):
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(
                f"Reference {self.name!r}: duration must be > 0 s, got {self.duration}"
            )

    def start_position(self) -> float:
        """Initial piston position, m (``y0`` or ``y_d(0)``)."""
        return float(self.fn(np.zeros(1))[0][0]) if self.y0 is None else float(self.y0)

    def sample(self, dt: float, duration: float | None = None):
        """Samples ``[y_d, ẏ_d, ÿ_d, y⃛_d]`` at ``k·dt``, shape ``(n, 4)``.

        ``n = round(duration / dt)``: 13,333 samples (0 … 19.9985 s) for 20 s at 1.5 ms.
        """
        duration = self.duration if duration is None else duration
        if not (np.isfinite(duration) and duration > 0):
            raise ValueError(f"duration must be > 0 s, got {duration}")
        n = int(round(duration / dt))
        t = np.arange(n) * dt
        cols = [np.broadcast_to(np.asarray(c, dtype=float), t.shape) for c in self.fn(t)]
        return jnp.asarray(np.stack(cols, axis=-1))

    @classmethod
    def from_samples(
        cls, name: str, y_d, dt: float, y0: float | None = None, description: str = "user samples"
    ) -> Reference:
        """A reference from samples of ``y_d`` (m) every ``dt`` s, held between samples.

        Derivatives come from repeated central differences (``numpy.gradient``).
        """
        y_d = np.asarray(y_d, dtype=float)
        if y_d.ndim != 1 or y_d.size < 4 or not np.all(np.isfinite(y_d)):
            raise ValueError(f"Reference {name!r}: y_d must be a finite 1-D array of >= 4 samples")
        d1 = np.gradient(y_d, dt)
        d2 = np.gradient(d1, dt)
        d3 = np.gradient(d2, dt)
        table = np.stack([y_d, d1, d2, d3])

        def fn(t):
            k = np.clip(np.floor(np.asarray(t) / dt + 1e-9).astype(int), 0, y_d.size - 1)
            return tuple(table[:, k])

        return cls(name, fn, duration=y_d.size * dt, y0=y0, description=description)

    @classmethod
    def from_csv(
        cls, path, name: str | None = None, dt: float = 1.5e-3, stroke: float | None = None
    ) -> Reference:
        """A reference from a CSV file with the header ``t,y_d`` (s, m).

        ``t`` must be strictly increasing; its first sample is the run's time 0 (a file that
        starts at ``t = 2 s`` is shifted). The samples are resampled to the controller sample
        time ``dt`` by linear interpolation at ``t0 + k·dt`` for every ``k·dt`` within the file's
        span (a file already sampled at ``dt`` is reproduced exactly), then held between samples
        and differentiated as in :meth:`from_samples`. The piston starts at rest at the first
        ``y_d``.

        Args:
            path: The CSV file.
            name: Registry name; default the file's stem (``moves.csv`` → ``"moves"``).
            dt: Controller sample time, s (default the bench's 1.5 ms).
            stroke: Every ``y_d`` must lie in ``[0, stroke]`` (m); default the stroke ``L`` of
                :class:`pneujax.PlantParams` (0.76 m); ``math.inf`` allows any ``y_d >= 0``.

        Raises:
            ValueError: one line naming the file and the row (rows counted as in the file,
                header = 1): unreadable file, a header other than ``t,y_d``, a cell that is not
                a finite number, ``t`` not strictly increasing, ``y_d`` outside ``[0, stroke]``,
                or a span shorter than 4 samples.
        """
        import csv
        import os

        where = f"trajectory file {os.fspath(path)!r}"
        try:
            with open(path, newline="", encoding="utf-8") as f:
                rows = [r for r in csv.reader(f) if any(c.strip() for c in r)]
        except (OSError, UnicodeDecodeError, csv.Error) as err:
            raise ValueError(f"cannot read {where}: {err}") from None
        if not rows or [c.strip() for c in rows[0]] != ["t", "y_d"]:
            got = ",".join(c.strip() for c in rows[0]) if rows else "nothing"
            raise ValueError(f"{where}: the header must be 't,y_d', got {got!r}")
        data = np.empty((len(rows) - 1, 2))
        for i, row in enumerate(rows[1:]):
            if len(row) != 2:
                raise ValueError(f"{where}: row {i + 2} has {len(row)} cells, expected 2")
            for j, cell in enumerate(row):
                try:
                    data[i, j] = float(cell)
                except ValueError:
                    data[i, j] = np.nan
                if not np.isfinite(data[i, j]):
                    col = ("t", "y_d")[j]
                    raise ValueError(
                        f"{where}: row {i + 2}, column {col}: not a finite number {cell.strip()!r}"
                    )
        t, y = data[:, 0], data[:, 1]
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            raise ValueError(f"{where}: t is not strictly increasing at row {bad[0] + 3}")
        if stroke is None:
            from .params import PlantParams

            stroke = float(PlantParams().L)
        out = np.flatnonzero((y < 0) | (y > stroke))
        if out.size:
            raise ValueError(
                f"{where}: row {out[0] + 2}: y_d={float(y[out[0]])!r} m is outside the stroke "
                f"[0, {stroke}] m"
            )
        n = int(np.floor((t[-1] - t[0]) / dt * (1 + 1e-12))) + 1 if t.size else 0
        if n < 4:
            raise ValueError(f"{where}: spans {n} sample(s) of {dt} s; need at least 4")
        y_d = np.interp(t[0] + np.arange(n) * dt, t, y)
        name = os.path.splitext(os.path.basename(os.fspath(path)))[0] if name is None else name
        return cls.from_samples(
            name, y_d, dt, y0=float(y_d[0]), description=f"from {os.fspath(path)}"
        )


def sine(center: float, amplitude: float, freq: float) -> Callable:
    """``center + amplitude sin(2π f t)`` and its three derivatives (m, Hz)."""
    w = 2 * np.pi * freq

    def fn(t):
        s, c = np.sin(w * t), np.cos(w * t)
        return (
            center + amplitude * s,
            amplitude * w * c,
            -amplitude * w**2 * s,
            -amplitude * w**3 * c,
        )

    return fn


def square(low: float, high: float, half_period: float) -> Callable:
    """Square wave starting at ``high`` for ``half_period`` s, then ``low``, and so on (m, s)."""

    def fn(t):
        high_phase = np.mod(np.floor(np.asarray(t) / half_period + 1e-9), 2) == 0
        z = np.zeros_like(np.asarray(t, dtype=float))
        return (np.where(high_phase, high, low), z, z, z)

    return fn


def _builtin() -> dict[str, Reference]:
    c = 0.38
    refs = [
        Reference("yd1", sine(c, 0.30, 0.1), description="0.38 + 0.30 sin(2π·0.1 t)"),
        Reference("yd2", sine(c, 0.30, 0.2), description="0.38 + 0.30 sin(2π·0.2 t)"),
        Reference("yd3", sine(c, 0.03, 0.1), description="0.38 + 0.03 sin(2π·0.1 t)"),
        Reference("yd4", sine(c, 0.03, 0.2), description="0.38 + 0.03 sin(2π·0.2 t)"),
        Reference(
            "yd5",
            square(0.10, 0.66, 2.5),
            y0=0.10,
            description="square 0.10/0.66 m, high first, 2.5 s half period, start 0.10 m",
        ),
        Reference(
            "yd6",
            square(0.355, 0.405, 2.5),
            y0=0.355,
            description="square 0.355/0.405 m, high first, 2.5 s half period, start 0.355 m",
        ),
    ]
    return {r.name: dataclasses.replace(r, reconstructed=True) for r in refs}


REFERENCES: dict[str, Reference] = _builtin()
"""The registry: name → :class:`Reference`. ``yd1``..``yd6`` are the thesis' six, reconstructed."""

THESIS_TRAJECTORIES = ("yd1", "yd2", "yd3", "yd4", "yd5", "yd6")


def register_reference(ref: Reference, overwrite: bool = False) -> None:
    """Add ``ref`` to the registry (``overwrite=True`` to replace an existing name)."""
    if ref.name in REFERENCES and not overwrite:
        raise ValueError(f"reference {ref.name!r} exists; pass overwrite=True to replace it")
    REFERENCES[ref.name] = ref


@contextlib.contextmanager
def registered(*refs: Reference, overwrite: bool = False):
    """Register ``refs`` for the duration of a ``with`` block; on leaving it (normally or by an
    exception) the registry is exactly as it was before, including any reference registered
    inside the block (the ``pneujax`` command wraps each call in ``registered()``, so a
    ``--trajectory-file`` never leaks into the next call)::

        with registered(Reference.from_csv("mine.csv")):
            simulate("pid", gains, "mine")

    Raises:
        ValueError: a name that exists already, unless ``overwrite`` (nothing is registered).
    """
    saved = dict(REFERENCES)
    try:
        for ref in refs:
            register_reference(ref, overwrite=overwrite)
        yield REFERENCES
    finally:
        REFERENCES.clear()
        REFERENCES.update(saved)


def get_reference(name: str | Reference) -> Reference:
    """Look up a reference by name (``ValueError`` listing the valid names if unknown)."""
    if isinstance(name, Reference):
        return name
    if name not in REFERENCES:
        raise ValueError(f"unknown trajectory {name!r}; valid: {list(REFERENCES)}")
    return REFERENCES[name]


def rmse(y, y_d, axis=-1):
    """Root mean square tracking error of (5.7), in the unit of ``y`` (m here; ×1e3 for mm)."""
    e = jnp.asarray(y) - jnp.asarray(y_d)
    return jnp.sqrt(jnp.mean(e * e, axis=axis))
