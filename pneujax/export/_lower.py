"""Lower a jaxpr to C99 statements, equation by equation.

The jaxpr of a controller's ``step`` (or ``init``) at smoothing 0 holds scalars and small
fixed-size arrays only. Every value of the jaxpr is kept here as a numpy object array of
:class:`Atom` (one per element, in the value's shape): a C identifier, a literal or a struct
field. Structural primitives (``slice``, ``squeeze``, ``reshape``, ``broadcast_in_dim``,
``concatenate``, ``transpose``, static ``gather``/``scatter``/``dynamic_slice``) only rearrange
atoms and emit no code; arithmetic emits one ``const`` local per element. Indexing with a
runtime index (``jnp.take`` of a spline coefficient or a gain-table knot) emits a C array
access, bounds-checked as JAX's ``mode`` says (``fill``: the fill value, NaN, outside; ``clip``:
the clamped index), on the operand's own array (a struct field) or on a local copy.

Calls (``jit``/``pjit``, ``closed_call``, ``custom_jvp_call``, ``custom_vjp_call``, ``remat``)
are inlined. Anything else — a primitive this module does not know (``cond``, ``while``,
``dot_general``, a scatter at a runtime index, ...) — raises :class:`UnsupportedPrimitive`
naming it: no C is produced rather than wrong C.

Arithmetic follows XLA's semantics on CPU where C differs: ``max``/``min`` propagate NaN,
``sign(±0) = ±0``, ``round`` is to nearest even (``rint``), ``integer_pow`` is the same chain of
products (square-and-multiply) that JAX lowers it to. Transcendental functions come from
``<math.h>``; they may differ from XLA's by an ulp or so.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

__all__ = ["Atom", "Emitter", "UnsupportedPrimitive", "c_type"]


class UnsupportedPrimitive(ValueError):
    """The generator cannot lower a primitive (its name is in the message and ``.primitive``)."""

    def __init__(self, primitive: str, detail: str = ""):
        self.primitive = primitive
        msg = f"cannot export: the C generator does not know the JAX primitive {primitive!r}"
        super().__init__(msg + (f" ({detail})" if detail else ""))


_C_TYPES = {
    "float64": "double",
    "float32": "float",
    "int32": "int",
    "int64": "long long",
    "uint32": "unsigned int",
    "int8": "signed char",
    "uint8": "unsigned char",
    "bool": "int",
}


def c_type(dtype) -> str:
    """The C type of a numpy / JAX dtype (``bool`` → ``int``)."""
    name = np.dtype(dtype).name
    if name not in _C_TYPES:
        raise UnsupportedPrimitive("convert_element_type", f"dtype {name} has no C type here")
    return _C_TYPES[name]


class Atom:
    """One element of a value: C text, its dtype name and, for a literal, its Python value."""

    __slots__ = ("text", "dtype", "value")

    def __init__(self, text: str, dtype: str, value: Any = None):
        self.text = text
        self.dtype = dtype
        self.value = value

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"Atom({self.text!r}, {self.dtype})"


def _is_float(dtype: str) -> bool:
    return dtype in ("float64", "float32")


def literal(value, dtype: str) -> Atom:
    """A C literal of ``value`` as ``dtype`` (floats round-trip exactly, with ``f`` for float)."""
    dtype = np.dtype(dtype).name
    if dtype == "bool":
        v = bool(value)
        return Atom("1" if v else "0", dtype, v)
    if not _is_float(dtype):
        v = int(value)
        return Atom(str(v) if v >= 0 else f"({v})", dtype, v)
    v = float(np.asarray(value, dtype=dtype))
    f32 = dtype == "float32"
    if math.isnan(v):
        return Atom("NAN" if f32 else "((double)NAN)", dtype, v)
    if math.isinf(v):
        text = "HUGE_VALF" if f32 else "HUGE_VAL"
        return Atom(text if v > 0 else f"(-{text})", dtype, v)
    text = repr(v)
    if not any(c in text for c in ".e"):
        text += ".0"
    text += "f" if f32 else ""
    return Atom(text if v >= 0 and not text.startswith("-") else f"({text})", dtype, v)


_MATH = {
    "exp": "exp",
    "log": "log",
    "tanh": "tanh",
    "sqrt": "sqrt",
    "sin": "sin",
    "cos": "cos",
    "tan": "tan",
    "floor": "floor",
    "ceil": "ceil",
    "log1p": "log1p",
    "expm1": "expm1",
    "atan": "atan",
    "asin": "asin",
    "acos": "acos",
    "sinh": "sinh",
    "cosh": "cosh",
    "erf": "erf",
    "cbrt": "cbrt",
}
_BINARY = {"add": "+", "sub": "-", "mul": "*", "div": "/"}
_COMPARE = {"lt": "<", "le": "<=", "gt": ">", "ge": ">=", "eq": "==", "ne": "!="}
_BITWISE = {"and": "&", "or": "|", "xor": "^"}
_CALLS = ("jit", "pjit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call")
_CALLS += ("custom_vjp_call_jaxpr", "remat", "checkpoint", "custom_lin")
_IDENT = re.compile(r"\bt[0-9]+\b")


def _sub_jaxpr(eqn):
    """``(jaxpr, consts)`` of a call-like equation."""
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        sub = eqn.params.get(key)
        if sub is None:
            continue
        if hasattr(sub, "jaxpr") and hasattr(sub, "consts"):  # ClosedJaxpr
            return sub.jaxpr, list(sub.consts)
        if hasattr(sub, "eqns"):
            return sub, []
    raise UnsupportedPrimitive(eqn.primitive.name, "no inner jaxpr found")


class Emitter:
    """Lowers jaxprs into a list of C statements over named ``const`` locals ``t1, t2, ...``
    (float32 values use the ``f`` variants of ``<math.h>``, ``expf``...)."""

    def __init__(self):
        self.lines: list[tuple[str, set[str], set[str]]] = []  # (text, defines, uses)
        self._n = 0

    # -- bookkeeping ------------------------------------------------------------------------

    def fresh(self) -> str:
        self._n += 1
        return f"t{self._n}"

    def emit(self, text: str, defines: set[str]) -> None:
        uses = set(_IDENT.findall(text)) - defines
        self.lines.append((text, defines, uses))

    def assign(self, expr: str, dtype: str) -> Atom:
        """A new ``const`` local holding ``expr``."""
        name = self.fresh()
        self.emit(f"const {c_type(dtype)} {name} = {expr};", {name})
        return Atom(name, dtype)

    def statements(self, needed: set[str]) -> list[str]:
        """The statements that the names in ``needed`` depend on, in order (dead code dropped,
        so ``-Wunused`` stays quiet)."""
        keep = []
        live = set(needed)
        for text, defines, uses in reversed(self.lines):
            if not defines or defines & live:
                keep.append(text)
                live |= uses
        return list(reversed(keep))

    # -- jaxpr evaluation -------------------------------------------------------------------

    def run(self, jaxpr, consts, args):
        """Lower ``jaxpr`` with its constvars bound to ``consts`` (arrays) and invars to
        ``args`` (object arrays of :class:`Atom`); returns the outvars' object arrays."""
        env: dict = {}

        def read(v):
            if type(v).__name__ == "Literal":
                return self.const_array(np.asarray(v.val), v.aval.dtype)
            return env[v]

        for v, c in zip(jaxpr.constvars, consts, strict=True):
            env[v] = self.const_array(np.asarray(c), v.aval.dtype)
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eqn in jaxpr.eqns:
            ins = [read(v) for v in eqn.invars]
            outs = self.equation(eqn, ins)
            for v, o in zip(eqn.outvars, outs, strict=True):
                if type(v).__name__ != "DropVar":
                    env[v] = np.asarray(o, dtype=object).reshape(v.aval.shape)
        return [read(v) for v in jaxpr.outvars]

    def const_array(self, value: np.ndarray, dtype) -> np.ndarray:
        name = np.dtype(dtype).name
        out = np.empty(value.shape, dtype=object)
        for idx in np.ndindex(value.shape):
            out[idx] = literal(value[idx], name)
        return out

    def equation(self, eqn, ins):
        prim = eqn.primitive.name
        if prim in _CALLS:
            jaxpr, consts = _sub_jaxpr(eqn)
            return self.run(jaxpr, consts, ins)
        outs = [v.aval for v in eqn.outvars]
        dtype = np.dtype(outs[0].dtype).name
        handler = getattr(self, "_p_" + prim.replace("-", "_"), None)  # "scatter-add"
        if handler is not None:
            return handler(eqn, ins, outs, dtype)
        if prim in _MATH:
            return [self._map(lambda a: self._call(_MATH[prim], a), ins[0], dtype)]
        if prim in _BINARY:
            op = _BINARY[prim]
            return [self._zip(lambda a, b: f"{a.text} {op} {b.text}", ins, dtype, prim)]
        if prim in _COMPARE:
            op = _COMPARE[prim]
            return [self._zip(lambda a, b: f"{a.text} {op} {b.text}", ins, "bool", None)]
        if prim in _BITWISE:
            op = _BITWISE[prim]
            return [self._zip(lambda a, b: f"{a.text} {op} {b.text}", ins, dtype, None)]
        raise UnsupportedPrimitive(prim)

    # -- helpers ----------------------------------------------------------------------------

    def _call(self, fn: str, a: Atom) -> str:
        suffix = "f" if a.dtype == "float32" else ""
        return f"{fn}{suffix}({a.text})"

    def _map(self, f, x: np.ndarray, dtype: str) -> np.ndarray:
        out = np.empty(x.shape, dtype=object)
        for idx in np.ndindex(x.shape):
            out[idx] = self.assign(f(x[idx]), dtype)
        return out

    def _zip(self, f, ins, dtype: str, fold: str | None) -> np.ndarray:
        a, b = np.broadcast_arrays(*ins)
        out = np.empty(a.shape, dtype=object)
        for idx in np.ndindex(a.shape):
            x, y = a[idx], b[idx]
            folded = _fold(fold, x, y, dtype) if fold else None
            out[idx] = folded if folded is not None else self.assign(f(x, y), dtype)
        return out

    # -- primitives -------------------------------------------------------------------------

    def _p_neg(self, eqn, ins, outs, dtype):
        out = np.empty(ins[0].shape, dtype=object)
        for idx in np.ndindex(ins[0].shape):
            a = ins[0][idx]
            out[idx] = (
                literal(-a.value, dtype)
                if a.value is not None
                else self.assign(f"-{a.text}", dtype)
            )
        return [out]

    def _p_abs(self, eqn, ins, outs, dtype):
        if _is_float(dtype):
            return [self._map(lambda a: self._call("fabs", a), ins[0], dtype)]
        return [self._map(lambda a: f"{a.text} < 0 ? -{a.text} : {a.text}", ins[0], dtype)]

    def _p_sign(self, eqn, ins, outs, dtype):
        one, mone = literal(1, dtype).text, literal(-1, dtype).text
        # x for ±0 and NaN, as XLA's sign.
        return [
            self._map(
                lambda a: f"{a.text} > 0 ? {one} : ({a.text} < 0 ? {mone} : {a.text})",
                ins[0],
                dtype,
            )
        ]

    def _p_round(self, eqn, ins, outs, dtype):
        method = int(eqn.params.get("rounding_method", 0))
        fn = "rint" if method == 1 else "round"  # 1: to nearest even (jnp.round); 0: away
        return [self._map(lambda a: self._call(fn, a), ins[0], dtype)]

    def _p_rsqrt(self, eqn, ins, outs, dtype):
        one = literal(1, dtype).text
        return [self._map(lambda a: f"{one} / {self._call('sqrt', a)}", ins[0], dtype)]

    def _p_logistic(self, eqn, ins, outs, dtype):
        one = literal(1, dtype).text
        exp = "expf" if dtype == "float32" else "exp"
        return [self._map(lambda a: f"{one} / ({one} + {exp}(-{a.text}))", ins[0], dtype)]

    def _p_square(self, eqn, ins, outs, dtype):
        return [self._map(lambda a: f"{a.text} * {a.text}", ins[0], dtype)]

    def _p_is_finite(self, eqn, ins, outs, dtype):
        return [self._map(lambda a: f"isfinite({a.text}) ? 1 : 0", ins[0], "bool")]

    def _p_not(self, eqn, ins, outs, dtype):
        op = "!" if dtype == "bool" else "~"
        return [self._map(lambda a: f"{op}{a.text}", ins[0], dtype)]

    def _p_pow(self, eqn, ins, outs, dtype):
        return [self._zip(lambda a, b: self._call("pow", a)[:-1] + f", {b.text})", ins, dtype,
                          None)]  # fmt: skip

    def _p_atan2(self, eqn, ins, outs, dtype):
        return [self._zip(lambda a, b: self._call("atan2", a)[:-1] + f", {b.text})", ins, dtype,
                          None)]  # fmt: skip

    def _p_rem(self, eqn, ins, outs, dtype):
        if _is_float(dtype):
            return [self._zip(lambda a, b: self._call("fmod", a)[:-1] + f", {b.text})", ins,
                              dtype, None)]  # fmt: skip
        return [self._zip(lambda a, b: f"{a.text} % {b.text}", ins, dtype, None)]

    def _minmax(self, ins, dtype, op: str, prim: str):
        if _is_float(dtype):  # NaN-propagating, as XLA's max/min

            def f(a, b):
                return f"({a.text} != {a.text} || {a.text} {op} {b.text}) ? {a.text} : {b.text}"
        else:

            def f(a, b):
                return f"{a.text} {op} {b.text} ? {a.text} : {b.text}"

        return [self._zip(f, ins, dtype, prim)]

    def _p_max(self, eqn, ins, outs, dtype):
        return self._minmax(ins, dtype, ">", "max")

    def _p_min(self, eqn, ins, outs, dtype):
        return self._minmax(ins, dtype, "<", "min")

    def _p_clamp(self, eqn, ins, outs, dtype):  # clamp(lo, x, hi)
        lo, x, hi = ins
        (m,) = self._minmax([x, lo], dtype, ">", "max")
        return self._minmax([m, hi], dtype, "<", "min")

    def _p_integer_pow(self, eqn, ins, outs, dtype):
        y = int(eqn.params["y"])

        def power(a):
            if y == 0:
                return literal(1, dtype)
            acc, x, n = None, a, abs(y)
            while n > 0:  # square-and-multiply, as jax's lowering
                if n & 1:
                    acc = x if acc is None else self.assign(f"{acc.text} * {x.text}", dtype)
                n >>= 1
                if n > 0:
                    x = self.assign(f"{x.text} * {x.text}", dtype)
            if y < 0:
                acc = self.assign(f"{literal(1, dtype).text} / {acc.text}", dtype)
            return acc

        out = np.empty(ins[0].shape, dtype=object)
        for idx in np.ndindex(ins[0].shape):
            out[idx] = power(ins[0][idx])
        return [out]

    def _p_select_n(self, eqn, ins, outs, dtype):
        pred, *cases = ins
        arrs = np.broadcast_arrays(pred, *cases)
        pred, cases = arrs[0], arrs[1:]
        out = np.empty(pred.shape, dtype=object)
        for idx in np.ndindex(pred.shape):
            p = pred[idx]
            cs = [c[idx] for c in cases]
            if p.value is not None:
                out[idx] = cs[int(p.value)]
                continue
            if len(cs) == 2:
                expr = f"{p.text} ? {cs[1].text} : {cs[0].text}"
            else:
                expr = cs[-1].text
                for i in range(len(cs) - 2, -1, -1):
                    expr = f"{p.text} == {i} ? {cs[i].text} : ({expr})"
            out[idx] = self.assign(expr, dtype)
        return [out]

    def _p_convert_element_type(self, eqn, ins, outs, dtype):
        out = np.empty(ins[0].shape, dtype=object)
        for idx in np.ndindex(ins[0].shape):
            a = ins[0][idx]
            if a.dtype == dtype:
                out[idx] = a
            elif a.value is not None:
                out[idx] = literal(a.value, dtype)
            elif dtype == "bool":
                out[idx] = self.assign(f"{a.text} != 0", dtype)
            else:
                out[idx] = self.assign(f"({c_type(dtype)}){a.text}", dtype)
        return [out]

    def _identity(self, eqn, ins, outs, dtype):
        return [ins[0]]

    _p_copy = _identity
    _p_copy_p = _identity
    _p_reduce_precision = _identity

    def _p_optimization_barrier(self, eqn, ins, outs, dtype):
        return list(ins)

    # -- structure (no code) ----------------------------------------------------------------

    def _p_squeeze(self, eqn, ins, outs, dtype):
        return [ins[0].reshape(outs[0].shape)]

    def _p_reshape(self, eqn, ins, outs, dtype):
        return [ins[0].reshape(outs[0].shape)]

    _p_expand_dims = _p_reshape

    def _p_broadcast_in_dim(self, eqn, ins, outs, dtype):
        dims = eqn.params["broadcast_dimensions"]
        shape = outs[0].shape
        x = ins[0]
        expanded = [1] * len(shape)
        for i, d in enumerate(dims):
            expanded[d] = x.shape[i]
        return [np.broadcast_to(x.reshape(expanded), shape).copy()]

    def _p_slice(self, eqn, ins, outs, dtype):
        start, limit = eqn.params["start_indices"], eqn.params["limit_indices"]
        strides = eqn.params.get("strides") or (1,) * len(start)
        sl = tuple(slice(a, b, s) for a, b, s in zip(start, limit, strides, strict=True))
        return [ins[0][sl]]

    def _p_concatenate(self, eqn, ins, outs, dtype):
        return [np.concatenate(ins, axis=eqn.params["dimension"])]

    def _p_stack(self, eqn, ins, outs, dtype):
        return [np.stack(ins, axis=eqn.params["axis"])]

    def _p_split(self, eqn, ins, outs, dtype):
        cuts = np.cumsum(eqn.params["sizes"])[:-1]
        return list(np.split(ins[0], cuts, axis=eqn.params["axis"]))

    def _p_transpose(self, eqn, ins, outs, dtype):
        return [np.transpose(ins[0], eqn.params["permutation"])]

    def _p_rev(self, eqn, ins, outs, dtype):
        return [np.flip(ins[0], axis=tuple(eqn.params["dimensions"]))]

    def _p_iota(self, eqn, ins, outs, dtype):
        shape, dim = outs[0].shape, eqn.params["dimension"]
        vals = np.broadcast_to(
            np.arange(shape[dim]).reshape([-1 if i == dim else 1 for i in range(len(shape))]),
            shape,
        )
        return [self.const_array(np.asarray(vals), dtype)]

    def _reduce(self, eqn, ins, outs, dtype, combine):
        axes = tuple(eqn.params["axes"])
        x = np.moveaxis(ins[0], axes, tuple(range(-len(axes), 0)))
        x = x.reshape(x.shape[: x.ndim - len(axes)] + (-1,))
        out = np.empty(x.shape[:-1], dtype=object)
        for idx in np.ndindex(out.shape):
            acc = x[idx + (0,)]
            for j in range(1, x.shape[-1]):
                acc = combine([acc, x[idx + (j,)]])
            out[idx] = acc
        return [out]

    def _p_reduce_sum(self, eqn, ins, outs, dtype):
        return self._reduce(
            eqn, ins, outs, dtype, lambda ab: self.assign(f"{ab[0].text} + {ab[1].text}", dtype)
        )

    def _pair(self, ab, dtype, op, prim):
        a, b = (np.array(x, dtype=object) for x in ab)
        return self._minmax([a, b], dtype, op, prim)[0].item()

    def _p_reduce_max(self, eqn, ins, outs, dtype):
        return self._reduce(eqn, ins, outs, dtype, lambda ab: self._pair(ab, dtype, ">", "max"))

    def _p_reduce_min(self, eqn, ins, outs, dtype):
        return self._reduce(eqn, ins, outs, dtype, lambda ab: self._pair(ab, dtype, "<", "min"))

    # -- indexing ---------------------------------------------------------------------------

    def _array_name(self, x: np.ndarray) -> str:
        """A C array whose element ``i`` is ``x.flat[i]``: the struct field it comes from when
        ``x`` is one whole field (``g->ff_spline[0..n-1]``), else a local copy."""
        flat = list(x.flat)
        m = re.fullmatch(r"(.+)\[0\]", flat[0].text) if flat else None
        if m is not None and all(a.text == f"{m.group(1)}[{i}]" for i, a in enumerate(flat)):
            return m.group(1)
        name = self.fresh()
        body = ", ".join(a.text for a in flat)
        self.emit(f"const {c_type(flat[0].dtype)} {name}[{len(flat)}] = {{{body}}};", {name})
        return name

    def _point_index(self, operand, idx_atoms, dims_map, mode, fill, dtype):
        """The element of ``operand`` at the index vector ``idx_atoms`` (over the operand dims
        ``dims_map``): static when every index is a literal, else a C array access."""
        shape = operand.shape
        strides = [int(np.prod(shape[d + 1 :])) for d in range(len(shape))]
        clip = "CLIP" in str(mode)
        promise = "PROMISE" in str(mode)
        if all(a.value is not None for a in idx_atoms):
            pos = [0] * len(shape)
            for a, d in zip(idx_atoms, dims_map, strict=True):
                pos[d] = int(a.value)
            if clip:
                pos = [min(max(p, 0), s - 1) for p, s in zip(pos, shape, strict=True)]
            elif any(p < 0 or p >= s for p, s in zip(pos, shape, strict=True)):
                return literal(fill, dtype)
            return operand[tuple(pos)]
        arr = self._array_name(operand)
        terms, checks = [], []
        for a, d in zip(idx_atoms, dims_map, strict=True):
            i = a.text
            if clip:
                i = self.assign(
                    f"{i} < 0 ? 0 : ({i} > {shape[d] - 1} ? {shape[d] - 1} : {i})", a.dtype
                ).text
            elif not promise:
                checks.append(f"{i} >= 0 && {i} < {shape[d]}")
            terms.append(f"{i} * {strides[d]}" if strides[d] != 1 else i)
        flat = " + ".join(terms)
        expr = f"{arr}[{flat}]"
        if checks:
            expr = f"({' && '.join(checks)}) ? {expr} : {literal(fill, dtype).text}"
        return self.assign(expr, dtype)

    def _p_gather(self, eqn, ins, outs, dtype):
        operand, indices = ins
        dn = eqn.params["dimension_numbers"]
        slice_sizes = tuple(eqn.params["slice_sizes"])
        if (
            dn.offset_dims
            or tuple(getattr(dn, "operand_batching_dims", ()))
            or any(s != 1 for s in slice_sizes)
            or tuple(sorted(dn.collapsed_slice_dims)) != tuple(range(operand.ndim))
        ):
            raise UnsupportedPrimitive("gather", "only point gathers (jnp.take of elements)")
        fill = eqn.params.get("fill_value")
        fill = float("nan") if fill is None and _is_float(dtype) else (fill or 0)
        mode = eqn.params.get("mode")
        out = np.empty(indices.shape[:-1], dtype=object)
        for idx in np.ndindex(out.shape):
            vec = list(indices[idx])
            out[idx] = self._point_index(operand, vec, dn.start_index_map, mode, fill, dtype)
        return [out]

    def _p_dynamic_slice(self, eqn, ins, outs, dtype):
        operand, *starts = ins
        sizes = eqn.params["slice_sizes"]
        if any(s.reshape(()).item().value is None for s in starts):
            if operand.ndim == 1 and sizes[0] == 1:
                s = starts[0].reshape(()).item()
                # XLA clamps the start into [0, n - size].
                return [np.array([self._point_index(operand, [s], (0,), "CLIP", 0, dtype)])]
            raise UnsupportedPrimitive("dynamic_slice", "runtime start of a multi-element slice")
        pos = [
            min(max(int(s.reshape(()).item().value), 0), n - k)
            for s, n, k in zip(starts, operand.shape, sizes, strict=True)
        ]
        sl = tuple(slice(p, p + k) for p, k in zip(pos, sizes, strict=True))
        return [operand[sl]]

    def _p_dynamic_update_slice(self, eqn, ins, outs, dtype):
        operand, update, *starts = ins
        if any(s.reshape(()).item().value is None for s in starts):
            raise UnsupportedPrimitive("dynamic_update_slice", "runtime start index")
        pos = [
            min(max(int(s.reshape(()).item().value), 0), n - k)
            for s, n, k in zip(starts, operand.shape, update.shape, strict=True)
        ]
        out = operand.copy()
        out[tuple(slice(p, p + k) for p, k in zip(pos, update.shape, strict=True))] = update
        return [out]

    def _scatter(self, eqn, ins, outs, dtype, combine):
        operand, indices, updates = ins
        dn = eqn.params["dimension_numbers"]
        if (
            dn.update_window_dims
            or tuple(getattr(dn, "operand_batching_dims", ()))
            or tuple(sorted(dn.inserted_window_dims)) != tuple(range(operand.ndim))
        ):
            raise UnsupportedPrimitive(eqn.primitive.name, "only point scatters (x.at[i].set)")
        out = operand.copy()
        for idx in np.ndindex(indices.shape[:-1]):
            vec = list(indices[idx])
            if any(a.value is None for a in vec):
                raise UnsupportedPrimitive(eqn.primitive.name, "scatter at a runtime index")
            pos = [0] * operand.ndim
            for a, d in zip(vec, dn.scatter_dims_to_operand_dims, strict=True):
                pos[d] = int(a.value)
            if any(p < 0 or p >= s for p, s in zip(pos, operand.shape, strict=True)):
                continue  # FILL_OR_DROP: dropped
            out[tuple(pos)] = combine(out[tuple(pos)], updates[idx])
        return [out]

    def _p_scatter(self, eqn, ins, outs, dtype):
        return self._scatter(eqn, ins, outs, dtype, lambda old, new: new)

    def _p_scatter_add(self, eqn, ins, outs, dtype):
        return self._scatter(
            eqn, ins, outs, dtype, lambda old, new: self.assign(f"{old.text} + {new.text}", dtype)
        )


def _fold(prim: str, a: Atom, b: Atom, dtype: str) -> Atom | None:
    """Constant folding of integer index arithmetic (both operands literals)."""
    if a.value is None or b.value is None or _is_float(dtype):
        return None
    x, y = int(a.value), int(b.value)
    ops = {"add": x + y, "sub": x - y, "mul": x * y, "max": max(x, y), "min": min(x, y)}
    return literal(ops[prim], dtype) if prim in ops else None
