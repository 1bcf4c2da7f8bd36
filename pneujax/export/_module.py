"""The C module of one controller: structs, ``init``/``step``, tuned gains and a README.

:func:`export_controller` traces the controller's own ``init(gains, meas, ref, dt)`` and
``step(gains, state, meas, ref, dt, 0)`` (smoothing 0: the exact law,
:mod:`pneujax.controllers._base`) with :func:`jax.make_jaxpr` at the export's dtype, ``dt``
fixed, and lowers both jaxprs with :mod:`pneujax.export._lower`. Nothing of a control law is
written here: the C is the jaxpr.

The module (``pneujax_<name>.h`` / ``.c``, ``<name>`` the controller's name made a C
identifier, ``@`` and ``+`` → ``_``):

* ``pneujax_<name>_gains``: one field per gains leaf, named as the leaf's path in ``gains.json``
  with ``.`` → ``_`` (``base.table.kp`` → ``base_table_kp``), arrays flattened row-major; unit
  and path in a comment;
* ``pneujax_<name>_state``: one field per leaf of the controller's state pytree (the extended
  controllers' sample counter ``k`` of the feedforward spline, ``t_k = k·dt``, included);
* ``void pneujax_<name>_tuned_gains(pneujax_<name>_gains *g)``: fills ``g`` with the exported
  values (a ``static const`` table inside the function);
* ``void pneujax_<name>_init(const gains *g, state *s, const T meas[3], const T ref[4])`` and
  ``T pneujax_<name>_step(const gains *g, state *s, const T meas[3], const T ref[4])`` with
  ``T`` = ``double`` or ``float``, ``meas = [y, p1, p2]`` (m, Pa abs., Pa abs.) and
  ``ref = [y_d, ẏ_d, ÿ_d, y⃛_d]`` (m, m/s, m/s², m/s³); ``step`` returns ``u`` (V about the valve's
  5 V offset, saturated) and updates ``*s``, as the controller's ``step`` does.

No allocation, no global variable, only ``<math.h>``; C99, warning-free under
``-std=c99 -Wall -Wextra -Werror -pedantic``.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._timing import TS
from ..controllers import get_controller, leaf_paths
from ._lower import Atom, Emitter, c_type, literal

DTYPES = ("float64", "float32")
"""Export dtypes: the C type of every real value (``double`` / ``float``)."""


class ExportedModule(NamedTuple):
    """The text of an exported controller module.

    Attributes:
        name: The C identifier part, ``pneujax_<name>_step``.
        controller: The controller's canonical name.
        dtype: ``"float64"`` or ``"float32"``.
        dt: Sample time fixed in the module, s.
        header: ``pneujax_<name>.h``.
        source: ``pneujax_<name>.c``.
        readme: ``README.txt``.
        gain_fields: ``((c_field, gains.json path, shape, unit), ...)``.
        state_fields: ``((c_field, path, shape), ...)``.
    """

    name: str
    controller: str
    dtype: str
    dt: float
    header: str
    source: str
    readme: str
    gain_fields: tuple
    state_fields: tuple

    @property
    def files(self) -> dict[str, str]:
        """``{file name: text}`` of the three files."""
        return {
            f"pneujax_{self.name}.h": self.header,
            f"pneujax_{self.name}.c": self.source,
            "README.txt": self.readme,
        }


def c_identifier(text: str) -> str:
    """``text`` as a C identifier: every run of characters other than ``[A-Za-z0-9_]`` → ``_``
    (``"npid@y8+pva"`` → ``"npid_y8_pva"``); a leading digit gets a ``_``."""
    out = re.sub(r"[^A-Za-z0-9_]+", "_", text).strip("_") or "x"
    return "_" + out if out[0].isdigit() else out


def _fields(paths, leaves, what: str):
    names = [c_identifier(p) for p in paths]
    if len(set(names)) != len(names):
        raise ValueError(f"{what} paths {list(paths)} do not give distinct C names {names}")
    return names


def _state_doc(state) -> dict[str, str]:
    """``{path: first line of its Attributes entry}`` from the state classes' docstrings."""
    out = {}

    def walk(node, prefix):
        if hasattr(node, "_fields"):
            doc = type(node).__doc__ or ""
            for f in node._fields:
                sub = getattr(node, f)
                path = f"{prefix}{f}"
                m = re.search(rf"^\s+{re.escape(f)}: (.+)$", doc, re.M)
                if not hasattr(sub, "_fields") and m:
                    out[path] = m.group(1).strip()
                walk(sub, path + ".")

    walk(state, "")
    return out


def _comment(text: str) -> str:
    return text.replace("*/", "* /").replace("``", "")


def _input_atoms(prefix: str, names, leaves, dtype: str):
    out = []
    for n, leaf in zip(names, leaves, strict=True):
        shape = np.shape(leaf)
        a = np.empty(shape, dtype=object)
        for i, idx in enumerate(np.ndindex(shape)):
            a[idx] = Atom(f"{prefix}{n}[{i}]" if shape else f"{prefix}{n}", dtype)
        out.append(a)
    return out


def _vector(name: str, n: int, dtype: str):
    a = np.empty((n,), dtype=object)
    for i in range(n):
        a[i] = Atom(f"{name}[{i}]", dtype)
    return a


def _body(em: Emitter, outs, state_names, ret: bool) -> list[str]:
    """Statements of a function: the computation, then the state writes (after every read of
    the old state) and the return."""
    writes, needed = [], set()
    for n, val in zip(state_names, outs[1:] if ret else outs, strict=True):
        flat = list(np.asarray(val, dtype=object).flat)
        for i, a in enumerate(flat):
            if not re.fullmatch(r"t[0-9]+", a.text):  # a literal or an input: bind it first
                a = em.assign(a.text, a.dtype)
            needed.add(a.text)
            writes.append(f"s->{n}{f'[{i}]' if val.ndim else ''} = {a.text};")
    tail = []
    if ret:
        u = np.asarray(outs[0], dtype=object).item()
        if not re.fullmatch(r"t[0-9]+", u.text):
            u = em.assign(u.text, u.dtype)
        needed.add(u.text)
        tail = [f"return {u.text};"]
    return em.statements(needed) + writes + tail


def export_controller(
    controller,
    gains,
    *,
    dt: float = TS,
    dtype: str = "float64",
    provenance: str = "",
) -> ExportedModule:
    """Generate the C99 module of ``controller`` with ``gains`` (module docstring).

    Args:
        controller: A controller name (extended ones included) or :class:`Controller`.
        gains: Its gains pytree (the values written into ``..._tuned_gains``).
        dt: Sample time fixed at export, s (the thesis' 1.5 ms).
        dtype: ``"float64"`` (``double``) or ``"float32"`` (``float``).
        provenance: Lines for README.txt: where the gains came from (file, mode, trajectory,
            commit).

    Returns:
        :class:`ExportedModule`.

    Raises:
        ValueError: gains of another controller, a bad dtype or ``dt``.
        UnsupportedPrimitive: the law uses a primitive the generator does not know (a
            ``ValueError``; its message names the primitive).
    """
    ctrl = get_controller(controller)
    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; valid: {list(DTYPES)}")
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a number > 0 s, got {dt!r}")
    if not isinstance(gains, ctrl.gains_type):
        raise ValueError(
            f"controller {ctrl.name!r} takes {ctrl.gains_type.__name__}, got {type(gains).__name__}"
        )
    dt = float(dt)
    gains = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype=dtype), gains)
    gpaths = leaf_paths(gains)
    gleaves = jax.tree_util.tree_leaves(gains)
    gnames = _fields(gpaths, gleaves, "gains")
    units = dict(ctrl.gain_units)
    meas = jnp.zeros((3,), dtype)
    ref = jnp.zeros((4,), dtype)
    ft = c_type(dtype)

    def init_fn(g, m, r):
        return ctrl.init(g, m, r, dt)

    def step_fn(g, s, m, r):
        return ctrl.step(g, s, m, r, dt, 0)

    state = jax.eval_shape(init_fn, gains, meas, ref)
    spaths = leaf_paths(state)
    sleaves = jax.tree_util.tree_leaves(state)
    snames = _fields(spaths, sleaves, "state")
    state0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), state)
    init_j = jax.make_jaxpr(init_fn)(gains, meas, ref)
    step_j = jax.make_jaxpr(step_fn)(gains, state0, meas, ref)

    g_atoms = _input_atoms("g->", gnames, gleaves, dtype)
    s_atoms = [
        a
        for n, leaf in zip(snames, sleaves, strict=True)
        for a in _input_atoms("s->", [n], [np.zeros(leaf.shape)], np.dtype(leaf.dtype).name)
    ]
    m_atoms, r_atoms = _vector("meas", 3, dtype), _vector("ref", 4, dtype)

    em = Emitter()
    outs = em.run(init_j.jaxpr, init_j.consts, [*g_atoms, m_atoms, r_atoms])
    init_body = _body(em, outs, snames, ret=False)
    em = Emitter()
    outs = em.run(step_j.jaxpr, step_j.consts, [*g_atoms, *s_atoms, m_atoms, r_atoms])
    step_body = _body(em, outs, snames, ret=True)

    cname = c_identifier(ctrl.name)
    gt, st = f"pneujax_{cname}_gains", f"pneujax_{cname}_state"
    guard = f"PNEUJAX_{cname.upper()}_H"
    gain_fields = tuple(
        (n, p, tuple(np.shape(v)), units.get(p, "")) for n, p, v in zip(gnames, gpaths, gleaves,
                                                                           strict=True)
    )  # fmt: skip
    sdoc = _state_doc(state)
    state_fields = tuple(
        (n, p, tuple(leaf.shape)) for n, p, leaf in zip(snames, spaths, sleaves, strict=True)
    )

    def decl(t, n, shape):
        size = int(np.prod(shape)) if shape else 0
        return f"{t} {n}[{size}];" if shape else f"{t} {n};"

    h = [
        f"/* pneujax_{cname}.h: controller {ctrl.name!r} {ctrl.equations}, exported by",
        " * 'pneujax export' from pneujax's own init/step (smoothing 0). Generated: do not edit;",
        " * see README.txt. */",
        f"#ifndef {guard}",
        f"#define {guard}",
        "",
        "/* Sample time fixed at export, s. */",
        f"#define PNEUJAX_{cname.upper()}_DT {literal(dt, 'float64').text}",
        "",
        "/* Gains: one field per leaf of gains.json (path in the comment), arrays row-major. */",
        "typedef struct {",
    ]
    for n, p, shape, unit in gain_fields:
        shp = f" shape {shape}," if shape else ""
        h.append(f"    {decl(ft, n, shape):<32} /* {p}:{shp} {unit or '-'} */")
    h += [
        f"}} {gt};",
        "",
        "/* Controller state (set by init, updated by step). */",
        "typedef struct {",
    ]
    for n, p, shape in state_fields:
        leaf_t = c_type(sleaves[snames.index(n)].dtype)
        doc = _comment(sdoc.get(p, ""))
        h.append(f"    {decl(leaf_t, n, shape):<32} /* {p}{': ' + doc if doc else ''} */")
    h += [
        f"}} {st};",
        "",
        "/* Fill *g with the exported (tuned) gains. */",
        f"void pneujax_{cname}_tuned_gains({gt} *g);",
        "",
        "/* meas = [y (m), p1 (Pa abs.), p2 (Pa abs.)], ref = [y_d (m), dy_d (m/s), ddy_d (m/s^2),",
        " * dddy_d (m/s^3)], at the sample instant. init: the state at the first sample. */",
        f"void pneujax_{cname}_init(const {gt} *g, {st} *s, const {ft} meas[3], "
        f"const {ft} ref[4]);",
        "",
        "/* One sample: returns u (V, about the valve's 5 V offset, saturated) and updates *s. */",
        f"{ft} pneujax_{cname}_step(const {gt} *g, {st} *s, const {ft} meas[3], "
        f"const {ft} ref[4]);",
        "",
        f"#endif /* {guard} */",
        "",
    ]

    def init_value(leaf):
        a = np.asarray(leaf)
        if a.ndim == 0:
            return literal(a, dtype).text
        return "{" + ", ".join(literal(x, dtype).text for x in a.ravel()) + "}"

    c = [
        f"/* pneujax_{cname}.c: generated by 'pneujax export' (do not edit; see README.txt). */",
        "#include <math.h>",
        "",
        f'#include "pneujax_{cname}.h"',
        "",
        f"void pneujax_{cname}_tuned_gains({gt} *g)",
        "{",
        f"    static const {gt} tuned = {{",
    ]
    c += [f"        .{n} = {init_value(v)}," for n, v in zip(gnames, gleaves, strict=True)]
    c += ["    };", "    *g = tuned;", "}", ""]
    sig = f"(const {gt} *g, {st} *s, const {ft} meas[3], const {ft} ref[4])"
    c += [
        f"void pneujax_{cname}_init{sig}",
        "{",
        "    (void)g;",
        "    (void)meas;",
        "    (void)ref;",
    ]
    c += [f"    {line}" for line in init_body] + ["}", ""]
    c += [
        f"{ft} pneujax_{cname}_step{sig}",
        "{",
        "    (void)g;",
        "    (void)meas;",
        "    (void)ref;",
    ]
    c += [f"    {line}" for line in step_body] + ["}", ""]

    readme = _readme(ctrl, cname, dtype, dt, gain_fields, state_fields, sdoc, provenance)
    return ExportedModule(
        name=cname,
        controller=ctrl.name,
        dtype=dtype,
        dt=dt,
        header="\n".join(h),
        source="\n".join(c),
        readme=readme,
        gain_fields=gain_fields,
        state_fields=state_fields,
    )


def _readme(ctrl, cname, dtype, dt, gain_fields, state_fields, sdoc, provenance) -> str:
    ft = c_type(dtype)
    lines = [
        f"pneujax_{cname}: the controller {ctrl.name!r} {ctrl.equations} as C99",
        "=" * 60,
        "",
        "Generated by 'pneujax export' from the controller's own init/step in pneujax (their",
        "jaxpr at smoothing 0, the exact law, lowered equation by equation): no hand-written law.",
        "",
        "Source",
        "------",
        provenance.strip() or "(not given)",
        "",
        "Interface",
        "---------",
        f"  pneujax_{cname}.h, pneujax_{cname}.c; only <math.h>, no allocation, no globals.",
        f"  Real type: {ft} ({dtype}).",
        f"  Sample time: {dt:g} s, fixed (call step once per sample; also PNEUJAX_"
        f"{cname.upper()}_DT).",
        "",
        f"  pneujax_{cname}_gains g;  pneujax_{cname}_tuned_gains(&g);   /* the exported gains */",
        f"  pneujax_{cname}_state s;",
        f"  pneujax_{cname}_init(&g, &s, meas, ref);       /* once, at the first sample */",
        f"  u = pneujax_{cname}_step(&g, &s, meas, ref);   /* every sample, also the first */",
        "",
        "  Inputs, at the sample instant k*dt:",
        "    meas[3] = { y (m, piston position, 0 at the chamber-1 end stop),",
        "                p1 (Pa absolute, chamber 1), p2 (Pa absolute, chamber 2) }",
        "    ref[4]  = { y_d (m), dy_d/dt (m/s), d2y_d/dt2 (m/s^2), d3y_d/dt3 (m/s^3) }",
        "  Output: u (V) about the valve's 5 V offset (apply 5 + u V to a 0-10 V valve), already",
        "  saturated to the u_max in the gains; hold it until the next sample (zero-order hold).",
        "  Timing as in pneujax's simulator: measure at t_k, compute u_k, apply it over",
        "  [t_k, t_k + dt).",
        "",
        "Gains (struct field <- gains.json path: unit)",
        "---------------------------------------------",
    ]
    for n, p, shape, unit in gain_fields:
        shp = f" [{'x'.join(map(str, shape))}, row-major]" if shape else ""
        lines.append(f"  {n} <- {p}{shp}: {unit or '-'}")
    lines += ["", "State (set by init, updated by step; do not write it)", "-" * 54]
    for n, p, shape in state_fields:
        shp = f" [{'x'.join(map(str, shape))}]" if shape else ""
        doc = sdoc.get(p, "").replace("``", "")
        lines.append(f"  {n}{shp}: {doc}" if doc else f"  {n}{shp}")
    if any(p.endswith("k") and p.split(".")[-1] == "k" for _, p, _ in state_fields):
        lines += [
            "  The feedforward's time is t_k = k*dt from the sample counter k in the state",
            "  (0 at init, +1 per step), as in the simulator: call step exactly once per sample.",
        ]
    lines += [
        "",
        "Build",
        "-----",
        f"  cc -std=c99 -Wall -Wextra -Werror -pedantic -O2 -c pneujax_{cname}.c",
        "  (link with -lm). The module was checked against pneujax's simulator sample for sample",
        "  (tests/test_export.py, experiments/export_check.py).",
        "  Arithmetic: XLA (the simulator, at its default level) fuses a*b + c into one FMA where",
        "  the CPU has it; C99 rounds the product and the sum unless built with",
        "  -ffp-contract=fast (and -mfma on x86-64). Both are correct, but high-gain observers",
        "  amplify the last bit: the GPI drifts by up to 0.05 V from the simulator over 20 s",
        "  without FMA, 0 V with it. Float32 loses more (measured: SMC, GPI); prefer double.",
        "",
    ]
    return "\n".join(lines)
