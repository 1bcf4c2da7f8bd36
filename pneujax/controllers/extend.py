"""Controller extensions: feedforward and gain scheduling for any controller, and their names.

Both build a new :class:`Controller` from a base one; the new gains are a pytree holding the base's
gains, and each extended controller starts (:func:`extend_gains`) from the base's gains with the
feedforward at 0 and flat schedules, so that at the start it reproduces the base bit for bit
(smoothing 0; tests/test_feedforward.py, tests/test_schedule.py).

**Feedforward** (:func:`with_feedforward`), gains :class:`FeedforwardGains` ``(base, ff)``:
``u = sat(u_base + u_ff)``, ``u_max`` from ``ff.u_max`` (5 V), with

* ``"pva"``: ``k_v ẏ_d + k_a ÿ_d + k_j y⃛_d`` (V), the velocity/acceleration/jerk feedforward of
  Ning & Bone's PVA controller for pneumatic servos (the thesis cites them for the SMC);
* ``"coulomb"``: ``Fc_ff · tanh(ẏ_d / ε)`` (V), a friction compensation on the desired velocity
  (ch. 5 blames the PID's residual error on Coulomb friction); ``ε`` = ``eps_v`` (m/s, fixed);
* ``"spline<N>"`` / ``"pwl<N>"``: a learned ``u_ff(t)`` (V), a uniform cubic (``spline``) or
  linear (``pwl``, hat functions) B-spline with ``N`` coefficients over ``[0, t_end]``
  (``t_end``: the trajectory's duration, s, fixed; held at its end value beyond): iterative
  learning control in simulation, per trajectory. The time ``t_k = k·dt`` comes from a sample
  counter in the state.

``u_base`` is already saturated by the base, so the sum is saturated twice; with the hard clip
(smoothing 0) and ``u_ff = 0`` that is the base's command exactly. With smoothing ``σ > 0`` the
second soft clip moves ``u`` by at most ``σ ln 2`` V. An observer-based base (GPI, NPID) sees its
own command, not the sum: a GPI observer then estimates the feedforward as part of the
disturbance and cancels it over its bandwidth (the GPI's law has the flat feedforward
``y⃛_d / b0`` already).

**Gain scheduling** (:func:`with_schedule`), gains :class:`ScheduledGains` ``(table, L)``: each
*tunable* field of the base's gains becomes a piecewise-linear function of the measured piston
position ``y`` with ``K`` knots ``y_i = i L/(K − 1)`` over the stroke ``[0, L]`` (``y`` clipped
to it), the knot values an array leaf of shape ``(K,)``; with ``split_sign`` a ``(2, K)`` table,
row 0 used while ``ẏ_d >= 0`` and row 1 while ``ẏ_d < 0``. The other fields stay scalars. The
interpolation is ``c_i + w (c_{i+1} − c_i)``, exact on a flat table. The reason to schedule: the
chamber volumes change the pneumatic stiffness and the valve's gain along the stroke (the GPI's
``b`` is 230 m/s³/V at mid stroke and 420–580 near the ends, :mod:`pneujax.controllers.gpi`).

**Names** (:func:`parse_controller_name`, used by :func:`pneujax.controllers.get_controller`):
``base[@y<K>[s]][+pva][+coulomb][+spline<N>|+pwl<N>]``, e.g. ``"npid+pva+coulomb+spline64"``,
``"npid@y8"``, ``"gpi@y8s+pva"``. The schedule applies to the base's gains, the feedforward
is added on top (its gains are not scheduled). Terms may come in any order; the controller's
``name`` is the canonical spelling (terms in the order above), and one name always gives the same
:class:`Controller` object (so it is a stable static jit argument).

**Leaf specifications** (:func:`gain_specs`): per leaf of any controller's gains, its dotted path
(``"base.table.kp"``), unit, tunability, shape, search scale (``"log"`` for positive gains,
``"linear"`` for signed feedforward / spline coefficients) and a default box (``relative``:
multiples of the start value, 0.01–100 for log gains; absolute in the leaf's unit for linear ones)
— what a tuner needs to build its space.
"""

from __future__ import annotations

import collections
import re
from functools import cache
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._select import clip
from ._base import Controller, saturate_u

FF_TERMS = ("pva", "coulomb")
"""Feedforward terms without a size (plus ``spline<N>`` / ``pwl<N>``)."""

MAX_KNOTS = 4096
"""Largest spline / schedule size a name may ask for."""

DEFAULT_DURATION = 20.0
"""``t_end`` (s) of a learned feedforward when the trajectory's duration is unknown (the thesis'
runs are 20 s)."""

STROKE = 0.76
"""Default stroke ``L`` of a schedule, m (App. A)."""

LOG_BOX = (0.01, 100.0)
"""Default box of a positive gain: multiples of its start value (the NaN fuzz's range)."""


class GainSpec(NamedTuple):
    """What a tuner needs to know about one leaf of a gains pytree.

    Attributes:
        path: Dotted path of the leaf, e.g. ``"kp"``, ``"base.table.kp"``, ``"ff.spline"``.
        unit: SI unit.
        tunable: Whether a tuner varies it by default.
        shape: The leaf's shape (``()`` for a scalar).
        scale: ``"log"`` (positive gain, searched in log space) or ``"linear"`` (signed).
        box: Default search box ``(lo, hi)``.
        relative: True if ``box`` is in multiples of the start value (log gains), False if it
            is absolute, in ``unit``.
    """

    path: str
    unit: str
    tunable: bool
    shape: tuple[int, ...]
    scale: str
    box: tuple[float, float]
    relative: bool


# ---------------------------------------------------------------------------------------------
# Feedforward

# Absolute boxes of the feedforward gains: at the box's edge each term alone is ±5 V at about a
# tenth of the fast wide sine y_d2's peak (ẏ 0.38 m/s, ÿ 0.47 m/s², y⃛ 0.60 m/s³).
_FF_FIELDS = {
    "pva": (
        ("k_v", "V·s/m", True, (-100.0, 100.0)),
        ("k_a", "V·s²/m", True, (-100.0, 100.0)),
        ("k_j", "V·s³/m", True, (-100.0, 100.0)),
    ),
    "coulomb": (
        ("fc_ff", "V", True, (-5.0, 5.0)),
        ("eps_v", "m/s", False, (1e-3, 0.1)),
    ),
    "spline": (
        ("spline", "V", True, (-5.0, 5.0)),
        ("t_end", "s", False, (0.0, np.inf)),
    ),
}
_FF_DEFAULTS = {"k_v": 0.0, "k_a": 0.0, "k_j": 0.0, "fc_ff": 0.0, "eps_v": 0.01}


class FeedforwardGains(NamedTuple):
    """Gains of a controller with feedforward.

    Attributes:
        base: The base controller's gains.
        ff: The feedforward's gains, a NamedTuple with the fields of the terms asked for:
            ``k_v`` (V·s/m), ``k_a`` (V·s²/m), ``k_j`` (V·s³/m) for ``pva``; ``fc_ff`` (V),
            ``eps_v`` (m/s, fixed, default 0.01) for ``coulomb``; ``spline`` (V, shape (N,)) and
            ``t_end`` (s, fixed) for ``spline<N>``/``pwl<N>``; always ``u_max`` (V, 5).
    """

    base: Any
    ff: Any


class FeedforwardState(NamedTuple):
    """State of a controller with feedforward.

    Attributes:
        base: The base controller's state.
        k: Sample counter (float, exact for ``k < 2**24`` even in float32), so ``t_k = k·dt``.
    """

    base: Any
    k: Any


@cache
def _ff_type(fields: tuple[str, ...]) -> type:
    """One NamedTuple class per field set, stored in this module (so it pickles)."""
    name = "FF_" + "_".join(fields)
    cls = collections.namedtuple(name, fields)
    cls.__module__ = __name__
    cls.__qualname__ = name
    globals()[name] = cls
    return cls


def _ff_fields(terms: tuple[str, ...], spline: int) -> tuple:
    rows = []
    for term in ("pva", "coulomb"):
        if term in terms:
            rows.extend(_FF_FIELDS[term])
    if spline:
        rows.extend(_FF_FIELDS["spline"])
    rows.append(("u_max", "V", False, (0.0, np.inf)))
    return tuple(rows)


def bspline_value(coef, t, t_end, degree: int):
    """``Σ c_i B_i(t)``: a uniform B-spline of ``degree`` 1 (hat functions at
    ``t_i = i t_end/(N − 1)``) or 3 (knot spacing ``h = t_end/(N − 3)``, the curve on
    ``[0, t_end]``), ``t`` clipped to ``[0, t_end]``. ``coef`` has shape (N,)."""
    n = coef.shape[0]
    segments = n - 1 if degree == 1 else n - 3
    s = clip(t / t_end, 0.0, 1.0) * segments
    i = jnp.minimum(jnp.floor(s), segments - 1)
    w = s - i
    i = i.astype(jnp.int32)
    if degree == 1:
        c0 = jnp.take(coef, i)
        return c0 + w * (jnp.take(coef, i + 1) - c0)
    w2, w3 = w * w, w * w * w
    basis = (
        (1.0 - w) ** 3 / 6.0,
        (3.0 * w3 - 6.0 * w2 + 4.0) / 6.0,
        (-3.0 * w3 + 3.0 * w2 + 3.0 * w + 1.0) / 6.0,
        w3 / 6.0,
    )
    return sum(b * jnp.take(coef, i + r) for r, b in enumerate(basis))


def _make_feedforward(base: Controller, terms: tuple[str, ...], spline: int, degree: int):
    ff_cls = _ff_type(tuple(f[0] for f in _ff_fields(terms, spline)))
    pva, coulomb = "pva" in terms, "coulomb" in terms

    def u_ff(ff, ref, t):
        out = 0.0
        if pva:
            out = out + ff.k_v * ref[1] + ff.k_a * ref[2] + ff.k_j * ref[3]
        if coulomb:
            out = out + ff.fc_ff * jnp.tanh(ref[1] / ff.eps_v)
        if spline:
            out = out + bspline_value(ff.spline, t, ff.t_end, degree)
        return out

    def init(gains, meas, ref, dt):
        bs = base.init(gains.base, meas, ref, dt)
        return FeedforwardState(base=bs, k=jnp.zeros_like(meas[0]))

    def step(gains, state, meas, ref, dt, smoothing=0.0):
        u_b, bs = base.step(gains.base, state.base, meas, ref, dt, smoothing)
        u = saturate_u(u_b + u_ff(gains.ff, ref, state.k * dt), gains.ff.u_max, smoothing)
        return u, FeedforwardState(base=bs, k=state.k + 1.0)

    y_hat = None if base.y_hat is None else (lambda state: base.y_hat(state.base))
    at_bound = None
    if base.at_bound is not None:

        def at_bound(gains, state, meas):
            return base.at_bound(gains.base, state.base, meas)

    return ff_cls, init, step, y_hat, at_bound


# ---------------------------------------------------------------------------------------------
# Gain scheduling


class ScheduledGains(NamedTuple):
    """Gains of a gain-scheduled controller.

    Attributes:
        table: The base's gains type; each tunable field is an array of knot values, shape
            ``(K,)`` (or ``(2, K)``: rows for ``ẏ_d >= 0`` and ``ẏ_d < 0``), the others scalars.
        L: Stroke the knots span, m (fixed; default 0.76, App. A).
    """

    table: Any
    L: Any = STROKE


class ScheduledState(NamedTuple):
    """State of a gain-scheduled controller.

    Attributes:
        base: The base controller's state.
        row: Table row used at the last sample (0.0 or 1.0; always 0.0 without a sign split).
    """

    base: Any
    row: Any


def schedule_value(knots, y, L):
    """Piecewise-linear interpolation of knot values (shape (K,)) at ``y`` (m) over
    ``y_i = i L/(K − 1)``, ``y`` clipped to ``[0, L]``: ``c_i + w (c_{i+1} − c_i)``."""
    k = knots.shape[-1]
    s = clip(y / L, 0.0, 1.0) * (k - 1)
    i = jnp.minimum(jnp.floor(s), k - 2)
    w = s - i
    i = i.astype(jnp.int32)
    c0 = jnp.take(knots, i)
    return c0 + w * (jnp.take(knots, i + 1) - c0)


def _make_schedule(base: Controller, knots: int, split_sign: bool):
    fields = base.tunable

    def evaluate(gains, y, row):
        vals = {}
        for f in fields:
            table = getattr(gains.table, f)
            if split_sign:
                table = jnp.where(row > 0.5, table[1], table[0])
            vals[f] = schedule_value(table, y, gains.L)
        return gains.table._replace(**vals)

    def row_of(ref, like):
        if not split_sign:
            return jnp.zeros_like(like)
        return jnp.where(ref[1] < 0, 1.0, 0.0).astype(jnp.result_type(like))

    def init(gains, meas, ref, dt):
        row = row_of(ref, meas[0])
        return ScheduledState(base=base.init(evaluate(gains, meas[0], row), meas, ref, dt), row=row)

    def step(gains, state, meas, ref, dt, smoothing=0.0):
        row = row_of(ref, meas[0])
        u, bs = base.step(evaluate(gains, meas[0], row), state.base, meas, ref, dt, smoothing)
        return u, ScheduledState(base=bs, row=row)

    y_hat = None if base.y_hat is None else (lambda state: base.y_hat(state.base))
    at_bound = None
    if base.at_bound is not None:

        def at_bound(gains, state, meas):
            return base.at_bound(evaluate(gains, meas[0], state.row), state.base, meas)

    return init, step, y_hat, at_bound


# ---------------------------------------------------------------------------------------------
# Names

_SCHED_RE = re.compile(r"^y(\d+)(s?)$")
_SPLINE_RE = re.compile(r"^(spline|pwl)(\d+)$")


class Extension(NamedTuple):
    """The parsed form of a controller name (:func:`parse_controller_name`).

    Attributes:
        base: Registry name of the base controller.
        knots: Schedule knots ``K`` (0: no schedule).
        split_sign: Schedule split by the sign of ``ẏ_d``.
        terms: Feedforward terms among :data:`FF_TERMS`, in canonical order.
        spline: Spline coefficients ``N`` (0: none).
        degree: Spline degree, 3 (``spline<N>``) or 1 (``pwl<N>``).
    """

    base: str
    knots: int = 0
    split_sign: bool = False
    terms: tuple[str, ...] = ()
    spline: int = 0
    degree: int = 3

    @property
    def name(self) -> str:
        """The canonical spelling."""
        out = self.base
        if self.knots:
            out += f"@y{self.knots}" + ("s" if self.split_sign else "")
        out += "".join(f"+{t}" for t in self.terms)
        if self.spline:
            out += f"+{'spline' if self.degree == 3 else 'pwl'}{self.spline}"
        return out

    @property
    def schedule_part(self) -> Extension:
        """The scheduled base alone (no feedforward)."""
        return Extension(self.base, self.knots, self.split_sign)


def parse_extension(name: str, bases) -> Extension:
    """Parse ``base[@y<K>[s]][+term]...`` (module docstring) into an :class:`Extension`.

    Args:
        name: The controller name.
        bases: The valid base names.

    Raises:
        ValueError: unknown base or term, a size out of range, or a repeated term.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"controller name must be a non-empty string, got {name!r}")
    head, *tail = name.split("+")
    base, _, sched = head.partition("@")
    if base not in bases:
        raise ValueError(f"unknown controller {base!r} in {name!r}; valid bases: {list(bases)}")
    knots, split = 0, False
    if sched:
        m = _SCHED_RE.match(sched)
        if m is None:
            raise ValueError(
                f"bad schedule {'@' + sched!r} in {name!r}; expected @y<K> or @y<K>s (K knots)"
            )
        knots, split = int(m.group(1)), bool(m.group(2))
        if not 2 <= knots <= MAX_KNOTS:
            raise ValueError(f"schedule knots must be 2..{MAX_KNOTS}, got {knots} in {name!r}")
    terms, spline, degree = [], 0, 3
    for t in tail:
        m = _SPLINE_RE.match(t)
        if m is not None:
            if spline:
                raise ValueError(f"more than one learned feedforward in {name!r}")
            spline, degree = int(m.group(2)), 3 if m.group(1) == "spline" else 1
            low = 4 if degree == 3 else 2
            if not low <= spline <= MAX_KNOTS:
                raise ValueError(
                    f"{m.group(1)} needs {low}..{MAX_KNOTS} coefficients, got {spline} in {name!r}"
                )
        elif t in FF_TERMS:
            if t in terms:
                raise ValueError(f"feedforward term {t!r} repeated in {name!r}")
            terms.append(t)
        else:
            raise ValueError(
                f"unknown feedforward term {t!r} in {name!r}; valid: pva, coulomb, spline<N>, "
                "pwl<N>"
            )
    terms = tuple(t for t in FF_TERMS if t in terms)
    return Extension(base, knots, split, terms, spline, degree)


@cache
def build_extended(ext: Extension, base: Controller) -> Controller:
    """The :class:`Controller` of a parsed name on the plain controller ``base`` (cached: one
    object per name, registered in :data:`_EXTENSIONS`)."""
    if ext.knots and (ext.terms or ext.spline):
        base = build_extended(ext.schedule_part, base)
    elif ext.knots:
        init, step, y_hat, at_bound = _make_schedule(base, ext.knots, ext.split_sign)
        specs = _schedule_specs(base, ext.knots, ext.split_sign)
        ctrl = Controller(
            name=ext.name,
            gains_type=ScheduledGains,
            gain_units=_units(specs),
            tunable=_tunable(specs),
            init=init,
            step=step,
            y_hat=y_hat,
            equations=base.equations + ", scheduled on y",
            at_bound=at_bound,
        )
        _EXTENSIONS[ext.name] = ext
        return ctrl
    _, init, step, y_hat, at_bound = _make_feedforward(base, ext.terms, ext.spline, ext.degree)
    specs = _ff_specs(base, ext)
    ctrl = Controller(
        name=ext.name,
        gains_type=FeedforwardGains,
        gain_units=_units(specs),
        tunable=_tunable(specs),
        init=init,
        step=step,
        y_hat=y_hat,
        equations=base.equations + ", with feedforward",
        at_bound=at_bound,
    )
    _EXTENSIONS[ext.name] = ext
    return ctrl


# ---------------------------------------------------------------------------------------------
# Specs and defaults


def _units(specs) -> tuple:
    return tuple((s.path, s.unit) for s in specs)


def _tunable(specs) -> tuple:
    return tuple(s.path for s in specs if s.tunable)


def base_specs(ctrl: Controller, shapes: dict | None = None) -> tuple[GainSpec, ...]:
    """Specs of a plain controller's fields: tunable ones log-scaled with a relative box."""
    shapes = shapes or {}
    out = []
    for f, unit in ctrl.gain_units:
        tun = f in ctrl.tunable
        out.append(
            GainSpec(
                path=f,
                unit=unit,
                tunable=tun,
                shape=tuple(shapes.get(f, ())),
                scale="log" if tun else "linear",
                box=LOG_BOX if tun else (-np.inf, np.inf),
                relative=tun,
            )
        )
    return tuple(out)


def _prefixed(prefix: str, specs) -> tuple:
    return tuple(s._replace(path=f"{prefix}.{s.path}") for s in specs)


def _schedule_specs(base: Controller, knots: int, split: bool) -> tuple:
    shape = (2, knots) if split else (knots,)
    specs = [s._replace(shape=shape) if s.tunable else s for s in _plain_specs(base)]
    stroke = GainSpec("L", "m", False, (), "linear", (0.0, np.inf), False)
    return (*_prefixed("table", specs), stroke)


def _ff_specs(base: Controller, ext: Extension) -> tuple:
    out = list(_prefixed("base", gain_specs(base)))
    for name, unit, tun, box in _ff_fields(ext.terms, ext.spline):
        shape = (ext.spline,) if name == "spline" else ()
        out.append(GainSpec(f"ff.{name}", unit, tun, shape, "linear", box, False))
    return tuple(out)


_PLAIN_SHAPES: dict[str, dict] = {"gpi_full": {"k": (3,), "ell": (5,)}}


def _plain_specs(ctrl: Controller) -> tuple:
    return base_specs(ctrl, _PLAIN_SHAPES.get(ctrl.name))


def gain_specs(controller) -> tuple[GainSpec, ...]:
    """Per-leaf :class:`GainSpec` of any controller's gains, in the pytree's leaf order.

    For a plain controller: its fields (tunable ones ``"log"`` with the box 0.01–100× the start
    value). For a scheduled one: ``table.<field>`` (knot arrays of the tunable fields) and ``L``.
    For one with feedforward: ``base.<...>`` and ``ff.<field>`` (``"linear"``, absolute boxes).
    """
    from . import get_controller

    ctrl = get_controller(controller)
    ext = _EXTENSIONS.get(ctrl.name)
    if ext is None:
        return _plain_specs(ctrl)
    if ext.terms or ext.spline:
        return _ff_specs(get_controller(ext.schedule_part.name), ext)
    return _schedule_specs(get_controller(ext.base), ext.knots, ext.split_sign)


_EXTENSIONS: dict[str, Extension] = {}
"""Canonical name → :class:`Extension` of every extended controller built so far."""


def extension_of(controller) -> Extension | None:
    """The :class:`Extension` of an extended controller (None for a plain one)."""
    name = getattr(controller, "name", controller)
    if isinstance(name, str) and name not in _EXTENSIONS and ("+" in name or "@" in name):
        from . import get_controller

        name = get_controller(name).name  # parse (ValueError on a bad name) and build
    return _EXTENSIONS.get(name)


def extend_gains(controller, base_gains, duration: float = DEFAULT_DURATION):
    """The start gains of an extended controller from its base's gains: feedforward 0, flat
    schedules (knot values all equal to the base's gain), ``t_end = duration`` (s).

    Raises:
        ValueError: ``controller`` is not an extended controller, or ``duration <= 0``.
    """
    ext = extension_of(controller)
    if ext is None:
        raise ValueError(f"{getattr(controller, 'name', controller)!r} is not an extension")
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be > 0 s, got {duration!r}")
    from . import get_controller

    gains = base_gains
    if ext.knots:
        base = get_controller(ext.base)
        shape = (2, ext.knots) if ext.split_sign else (ext.knots,)
        table = base_gains._replace(
            **{f: np.full(shape, float(getattr(base_gains, f))) for f in base.tunable}
        )
        gains = ScheduledGains(table=table, L=STROKE)
    if not (ext.terms or ext.spline):
        return gains
    fields = _ff_fields(ext.terms, ext.spline)
    vals = {}
    for name, *_ in fields:
        if name == "spline":
            vals[name] = np.zeros((ext.spline,))
        elif name == "t_end":
            vals[name] = float(duration)
        elif name == "u_max":
            vals[name] = float(_base_u_max(gains))
        else:
            vals[name] = _FF_DEFAULTS[name]
    ff_cls = _ff_type(tuple(f[0] for f in fields))
    return FeedforwardGains(base=gains, ff=ff_cls(**vals))


def _base_u_max(gains) -> Any:
    if isinstance(gains, ScheduledGains):
        return gains.table.u_max
    return gains.u_max


def leaf_paths(gains) -> tuple[str, ...]:
    """Dotted paths of a gains pytree's leaves, in leaf order (as in :func:`gain_specs`)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(gains)
    return tuple(".".join(getattr(k, "name", str(k)) for k in path) for path, _ in flat)


def flatten_gains(gains) -> dict:
    """``{path: leaf}`` of a gains pytree (paths as :func:`leaf_paths`)."""
    return dict(zip(leaf_paths(gains), jax.tree_util.tree_leaves(gains), strict=True))


def replace_leaves(gains, values: dict):
    """``gains`` with the leaves named in ``values`` (``{path: value}``) replaced.

    Raises:
        ValueError: a path that is not a leaf of ``gains``.
    """
    paths = leaf_paths(gains)
    unknown = sorted(set(values) - set(paths))
    if unknown:
        raise ValueError(f"unknown gain path(s) {unknown}; valid: {list(paths)}")
    leaves, treedef = jax.tree_util.tree_flatten(gains)
    leaves = [values.get(p, leaf) for p, leaf in zip(paths, leaves, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, leaves)
