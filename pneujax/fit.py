"""Plant identification from a recorded run: weighted least squares with multiple shooting.

Problem (thesis App. A names parameter estimation as the model's missing step). Given a log
(:class:`pneujax.logs.Log`: the applied command ``u`` and the measured ``y``, and optionally
``p1``, ``p2``), find the chosen :class:`pneujax.PlantParams` fields ``θ`` minimising

    Σ_signals Σ_k ((ŝ_k(θ, x0) − s_k) / σ_s)²  +  w_c Σ_j ‖(x_end,j − x0,j+1) / σ_x‖²

* **Weights** ``1/σ_s``: the white-noise std of each measured signal, estimated from the data
  by :func:`pneujax.logs.estimate_noise` (high-pass residuals, floored by the quantisation noise
  ``q/√12``) unless given in ``noise``.
* **Multiple shooting**: the log is cut into segments of ``segment_s`` seconds; each segment is
  simulated open loop (:func:`pneujax.open_loop`, vmapped over segments) from its own initial
  state ``x0,j = [y, ẏ, p1, p2]`` (and the LuGre bristle deflection ``z`` on the extended plant
  of :mod:`pneujax.plant`; see :func:`_simulate_segment`), which is estimated with the
  parameters. Start guesses: ``y``
  and the pressures from the measurements at the segment's first sample (unmeasured pressures
  from one simulation of the whole log with the start parameters), ``ẏ`` from a least-squares
  line through the measured positions ``±velocity_window`` samples around it. The position
  drifts in open loop (an integrator), so a long log simulated in one piece drifts away from
  the data; short segments do not.
* **Continuity as a penalty**, not a constraint: the defect between segment ``j``'s simulated
  end state and segment ``j+1``'s initial state is a residual scaled by ``σ_x`` (the noise std of
  ``y``, ``p1``, ``p2``, and ``σ_y/dt`` for ``ẏ``; 1 kPa for an unmeasured pressure) times
  ``sqrt(continuity_weight)``. With weight 1 a defect of one noise std costs as much as one
  measurement residual of one noise std: a soft link that lets the optimiser pass through
  discontinuous iterates (the point of multiple shooting) while a model that fits makes the
  defects vanish. Raise ``continuity_weight`` to approach hard constraints.
* **Parametrisation**: a field that starts positive is fitted in log space,
  ``value = start·exp(θ)`` (stays positive; ``θ`` is a relative change). A field that starts at
  0 (or below) needs ``scales={field: s}`` and is fitted linearly, ``value = start + s·θ``.
  Segment states are fitted as ``x0 = guess + σ_x·δ``. The fitted fields' indices are data, not
  structure: fits of any ``k`` fields with one log shape share one compilation.
* **Solver** (``solver``): ``"lm"`` (default) is Levenberg–Marquardt as MINPACK implements
  it (``scipy.optimize.least_squares(method="lm", x_scale="jac")``), fed with the JAX residuals
  and a block Jacobian: each segment's Jacobian comes from ``jax.jacfwd`` over only the fields
  and its own 4 initial states (``k + 4`` tangent lanes per segment) instead of all ``k + 4S``
  unknowns. ``"optimistix"`` is optimistix' ``LevenbergMarquardt`` (dense forward-mode
  Jacobian, rebuilt for every trial step, all inside one jit), ``"lbfgs"`` optax' L-BFGS on
  the same cost, ``"trf"`` scipy's trust-region reflective method on the sparse Jacobian.
  Measured on one synthetic closed-loop problem (``benchmarks/fit_time.py --compare``: 3 s log,
  M, Fv, c_valve from ``PlantParams()``, chapter-2 plant, 2 CPU cores shared with other jobs):
  ``"lm"`` 18 Jacobians, 39 s first call (compilation included), 4.5 s warm, s² = 0.781081;
  ``"optimistix"`` 33 steps, 188 s / 37 s, the same s²; ``"lbfgs"`` 60 steps, 206 s / 15 s,
  s² = 1.116 (stopped on a small change of the cost far from the optimum: Fv 21 stderr off).
  On a 20 s log ``"lm"`` and ``"trf"`` took 47 and 51 s warm (equal within the machine's
  noise). ``"lm"`` is the default: it uses the least-squares structure (unlike L-BFGS) and the
  block sparsity of the multiple-shooting Jacobian (unlike optimistix).
* **Standard errors**: Gauss–Newton covariance ``s² (JᵀJ)⁻¹`` of the whitened residuals with the
  residual variance ``s² = Σ r² / (m − P)`` (m residuals, P unknowns including segment states;
  the fields' block of the full inverse, so the uncertainty of the segment states is accounted
  for). Log-space fields are propagated to their unit: ``stderr = value · stderr(θ)``. They
  assume white residuals and a model that fits: model error is not in them (a log simulated
  with 2 integrator substeps and fitted with 1 put M 80 stderr off), and on logs with stick
  phases (LuGre friction) they came out optimistic by some tens of percent (tests/test_fit.py).
* **Identifiability** (:data:`IDENTIFIABILITY`): a field is reported NOT identifiable, with a
  reason, when (1) its Jacobian column is ~0 (``‖J_f‖ < zero_tol``: the signals do not depend on
  it), (2) the column-normalised Jacobian is rank deficient (singular value below ``rcond`` × the
  largest) and the field takes part in a null direction (``|v_f| > 0.1``; "confounded with ..."),
  or (3) its relative stderr exceeds ``max_rel_stderr``. Such a field is reset to its start value
  and the others are refitted without it; its stderr is ``None`` (never a made-up number).

The fit expects float64 (``jax.config.update("jax_enable_x64", True)``); the ``pneujax``
command turns it on.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._open_loop import open_loop, rest_state
from .logs import Log, estimate_noise
from .params import PlantParams
from .status import RESULTS

DEFAULT_SEGMENT_S = 0.5
"""Default segment length, s: long enough that each segment holds several valve reversals and
pressure transients (which carry the information on M, Fv and c_valve), short enough that an
open-loop segment does not drift far from the data."""

IDENTIFIABILITY = {"zero_tol": 1e-6, "rcond": 1e-6, "null_component": 0.1, "max_rel_stderr": 0.5}
"""Defaults of the identifiability tests (see the module docstring): ``zero_tol`` on the
whitened Jacobian column norm per unit of θ (log-space: per factor e), ``rcond`` on the singular
values, ``null_component`` on the null vectors, ``max_rel_stderr`` on stderr/|value|."""

SOLVERS = ("lm", "trf", "optimistix", "lbfgs")
_COLUMN = {"y": 0, "p1": 2, "p2": 3}
"""Column of each measured signal in the state ``[y, ẏ, p1, p2]``."""
UNMEASURED_PRESSURE_SCALE = 1e3
"""State scale (and continuity scale) of a pressure that the log does not measure, Pa."""


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_plant`.

    Attributes:
        params: Fitted plant parameters (fields not fitted, or not identifiable, at their start
            values).
        start: The start parameters.
        fields: The fields asked for, in order.
        stderr: ``{field: standard error}`` in the field's unit; ``None`` if not identifiable.
        identifiable: ``{field: bool}``.
        reasons: ``{field: why not identifiable}`` for the fields that are not.
        rms: Residual RMS per measured signal in its unit (m, Pa), over all samples.
        noise: The noise std used as weight per signal (m, Pa).
        cost: Final sum of squared whitened residuals divided by the degrees of freedom
            (``s²``, ≈ 1 when the model fits to the noise level).
        iterations: Optimiser steps (summed over refits).
        wall_s: Wall time of the whole fit, s (compilation included).
        status: How the fit ended (:class:`pneujax.status.RESULTS`): ``successful`` (the last
            solve met its tolerance), ``max_steps`` (it used all of ``max_steps``),
            ``nonfinite`` (a residual became NaN/inf) or ``interrupted`` (Ctrl-C).
        solver: The solver, one of :data:`SOLVERS`.
        t: Sample instants of the log, s, shape ``(n,)``.
        measured: ``{signal: samples}`` of the log.
        simulated: ``{"y","v","p1","p2": samples}``: the segments' simulations, side by side.
        segment_starts: First sample index of each segment, shape ``(S,)``.
        x0: Fitted initial state ``[y, ẏ, p1, p2]`` (m, m/s, Pa, Pa) of each segment, plus the
            bristle deflection ``z`` (m) on the extended plant, shape ``(S, N_STATES)``.
    """

    params: PlantParams
    start: PlantParams
    fields: tuple[str, ...]
    stderr: dict
    identifiable: dict
    reasons: dict
    rms: dict
    noise: dict
    cost: float
    iterations: int
    wall_s: float
    status: RESULTS
    solver: str
    t: np.ndarray
    measured: dict
    simulated: dict
    segment_starts: np.ndarray
    x0: np.ndarray

    def value(self, field: str) -> float:
        """Fitted value of ``field`` (its unit)."""
        return float(getattr(self.params, field))

    @property
    def converged(self) -> bool:
        """Whether the fit ended ``successful`` (the last solve met its tolerance)."""
        return self.status == RESULTS.successful


def default_start() -> PlantParams:
    """The start preset: ``PlantParams.test_bed()`` where it exists, else ``PlantParams()``."""
    test_bed = getattr(PlantParams, "test_bed", None)
    return test_bed() if callable(test_bed) else PlantParams()


# ---------------------------------------------------------------------------------------------
# The residual function (built once per static structure, so repeated fits reuse compilations)


_TREEDEF = jax.tree_util.tree_structure(PlantParams())

try:  # the extended plant (issue 9): internal states z (LuGre), spool, delay line
    from . import plant as _plant
except ImportError:  # the chapter-2 plant: the state is [y, ẏ, p1, p2]
    _plant = None

N_STATES = 4 if _plant is None else 5
"""Segment initial states estimated: ``[y, ẏ, p1, p2]``, plus the LuGre bristle deflection
``z`` (m) on the extended plant."""
HISTORY = 1 if _plant is None else int(_plant.MAX_DELAY)
"""Logged commands before each segment handed to it (the extended plant's delay line)."""


def _simulate_segment(u, x0, hist, params, dt, substeps):
    """States ``(n, 4)`` at the samples and the final state ``(N_STATES,)`` of one segment.

    Chapter-2 plant: :func:`pneujax.open_loop` from ``x0 = [y, ẏ, p1, p2]``. Extended plant:
    the same loop over :func:`pneujax.plant.plant_step` from the full plant state, where the
    bristle deflection ``z = x0[4]`` is estimated with the segment, the delay line holds the
    logged commands before the segment (``hist``, newest first; 0 before ``t = 0``), and the
    spool starts at rest at the command the valve saw one sample before (an approximation whose
    error decays with the spool's time constant 1/(ζ ω_n), ~1 ms at 150 Hz).
    """
    if _plant is None:
        sim = open_loop(u, x0, params, dt=dt, substeps=substeps)
        return sim.x, sim.x_final
    from ._select import clip

    d = jnp.clip(jnp.asarray(params.delay).astype(jnp.int32), 0, HISTORY - 1)
    s0 = jax.lax.dynamic_index_in_dim(hist, d, keepdims=False)
    state = _plant.PlantState(x0[0], x0[1], x0[2], x0[3], x0[4], s0, 0.0 * s0, hist)
    spool = _plant.spool_discretisation(params, dt / substeps)

    def body(st, uk):
        new = _plant.plant_step(st, uk, params, dt, substeps, "ros2", spool)
        return new, jnp.stack([st.y, st.v, st.p1, st.p2])

    final, xs = jax.lax.scan(body, state, clip(u, -params.u_max, params.u_max))
    return xs, jnp.stack([final.y, final.v, final.p1, final.p2, final.z])


def _params_of(phi, args):
    """PlantParams with the fitted fields (indices ``args["idx"]``, data, not structure) set."""
    phi = phi * args["free"]
    vals = jnp.where(args["is_log"], args["v0"] * jnp.exp(phi), args["v0"] + args["scale"] * phi)
    leaves = args["base"].at[args["idx"]].set(vals)
    return jax.tree_util.tree_unflatten(_TREEDEF, [leaves[i] for i in range(leaves.shape[0])])


@functools.lru_cache(maxsize=32)
def _problem(n_fields: int, signals: tuple, substeps: int):
    """Jitted functions of one problem structure; data, start values and the indices of the
    fitted fields are arguments, so fits of any ``n_fields`` fields share one compilation.

    Residual layout (whitened): segment by segment, signal by signal, sample by sample; then the
    ``(S−1)·4`` continuity defects. Unknowns: ``θ = (φ (n_fields,), δ (S, 4))``.
    """

    def segment(phi, delta_j, u_j, meas_j, mask_j, guess_j, hist_j, args):
        """One segment: its measurement residuals (ns·N,), scaled end state (ns,), states."""
        params = _params_of(phi, args)
        x0 = guess_j + args["sx"] * delta_j
        xs, x_final = _simulate_segment(u_j, x0, hist_j, params, args["dt"], substeps)
        r = [(xs[:, _COLUMN[s]] - meas_j[s]) / args["sigma"][s] * mask_j for s in signals]
        return jnp.concatenate(r), x_final / args["sx"] * args["wc"], xs

    def _vmapped(fn, theta, args):
        phi, delta = theta
        meas = {s: args[s] for s in signals}
        return jax.vmap(fn, in_axes=(None, 0, 0, 0, 0, 0, 0, None))(
            phi, delta, args["U"], meas, args["mask"], args["guess"], args["hist"], args
        )

    def evaluate(theta, args):
        """(whitened residuals (m,), simulated states (S, N, 4), segment initial states)."""
        r, end, xs = _vmapped(segment, theta, args)
        start_next = args["wc"] * (args["guess"][1:] / args["sx"] + theta[1][1:])
        res = jnp.concatenate([r.ravel(), (end[:-1] - start_next).ravel()])
        return res, xs, args["guess"] + args["sx"] * theta[1]

    def residuals(theta, args):
        return evaluate(theta, args)[0]

    def block_jacobian(theta, args):
        """Per-segment Jacobian blocks: (dr/dφ (S, ns·N, nf), dr/dδ_j (S, ns·N, 4),
        d end/dφ (S, 4, nf), d end/dδ_j (S, 4, 4)); d defect_j/dδ_{j+1} = −w_c·I."""
        jac = jax.jacfwd(lambda *a: segment(*a)[:2], argnums=(0, 1))
        (r_phi, r_d), (e_phi, e_d) = _vmapped(jac, theta, args)
        return r_phi, r_d, e_phi, e_d

    return residuals, jax.jit(evaluate), jax.jit(block_jacobian)


def _assemble(blocks, free, wc):
    """The dense Jacobian (m, k_free + ns·S) from the blocks of ``block_jacobian``."""
    r_phi, r_d, e_phi, e_d = (np.asarray(b) for b in blocks)
    n_seg, nr, _ = r_phi.shape
    ns = r_d.shape[2]
    nff = int(np.count_nonzero(free))
    base = n_seg * nr
    jac = np.zeros((base + ns * (n_seg - 1), nff + ns * n_seg))
    jac[:base, :nff] = r_phi[:, :, free].reshape(base, nff)
    for j in range(n_seg):
        cols = slice(nff + ns * j, nff + ns * (j + 1))
        jac[j * nr : (j + 1) * nr, cols] = r_d[j]
        if j < n_seg - 1:
            rows = slice(base + ns * j, base + ns * (j + 1))
            jac[rows, :nff] = e_phi[j][:, free]
            jac[rows, cols] = e_d[j]
            jac[rows, nff + ns * (j + 1) : nff + ns * (j + 2)] = -wc * np.eye(ns)
    return jac


def _assemble_sparse(blocks, free, wc):
    """The Jacobian of :func:`_assemble` as a ``scipy.sparse`` CSR matrix (nnz ≈ m·(k + ns))."""
    from scipy import sparse

    r_phi, r_d, e_phi, e_d = (np.asarray(b) for b in blocks)
    n_seg, nr, _ = r_phi.shape
    ns = r_d.shape[2]
    nff = int(np.count_nonzero(free))
    base = n_seg * nr
    shape = (base + ns * (n_seg - 1), nff + ns * n_seg)
    rows, cols, vals = [], [], []

    def add(r0, c0, block):  # block (B, R, C) placed at rows r0[b] + i, cols c0[b] + j
        i = r0[:, None, None] + np.arange(block.shape[1])[None, :, None]
        j = c0[:, None, None] + np.arange(block.shape[2])[None, None, :]
        rows.append(np.broadcast_to(i, block.shape).ravel())
        cols.append(np.broadcast_to(j, block.shape).ravel())
        vals.append(block.ravel())

    seg = np.arange(n_seg)
    inner = seg[:-1]
    add(seg * nr, np.zeros(n_seg, int), r_phi[:, :, free])
    add(seg * nr, nff + ns * seg, r_d)
    add(base + ns * inner, np.zeros(inner.size, int), e_phi[:-1][:, :, free])
    add(base + ns * inner, nff + ns * inner, e_d[:-1])
    eye = np.broadcast_to(-wc * np.eye(ns), (inner.size, ns, ns))
    add(base + ns * inner, nff + ns * (inner + 1), eye)
    data = (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols)))
    return sparse.csr_matrix(data, shape=shape)


def _scipy_lm(theta, args, free, problem, rtol, atol, max_steps, solver="lm"):
    """MINPACK Levenberg–Marquardt (``solver="lm"``, dense) or the trust-region reflective
    method on the sparse Jacobian (``"trf"``, LSMR steps) of scipy, with the JAX residuals and
    block Jacobian.

    Returns ``(theta, Jacobian evaluations, status)``; after a Ctrl-C, the lowest-cost point
    evaluated so far with status ``interrupted``."""
    from scipy.optimize import least_squares

    _, evaluate, block_jacobian = problem
    nf = free.size
    n_seg = theta[1].shape[0]
    wc = float(args["wc"])

    def unpack(x):
        phi = np.zeros(nf)
        phi[free] = x[: np.count_nonzero(free)]
        states = x[np.count_nonzero(free) :].reshape(n_seg, -1)
        return (jnp.asarray(phi), jnp.asarray(states))

    x0 = np.concatenate([np.asarray(theta[0])[free], np.asarray(theta[1]).ravel()])
    best = [np.inf, x0]  # the lowest cost evaluated so far

    def fun(x):
        r = np.asarray(evaluate(unpack(x), args)[0])
        if float(r @ r) < best[0]:
            best[:] = [float(r @ r), np.array(x)]
        return r

    try:
        sol = least_squares(
            fun,
            x0,
            jac=lambda x: (_assemble if solver == "lm" else _assemble_sparse)(
                block_jacobian(unpack(x), args), free, wc
            ),
            method=solver,
            **({"tr_solver": "lsmr"} if solver == "trf" else {}),
            x_scale="jac",
            ftol=rtol,
            xtol=rtol,
            gtol=atol,
            max_nfev=max_steps,
        )
    except KeyboardInterrupt:
        return unpack(best[1]), 0, RESULTS.interrupted
    status = RESULTS.successful if sol.status > 0 else RESULTS.max_steps
    return unpack(sol.x), int(sol.njev), status


@functools.lru_cache(maxsize=32)
def _optimistix_solver(n_fields, signals, substeps, rtol, atol, max_steps):
    import optimistix as optx

    residuals = _problem(n_fields, signals, substeps)[0]
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)

    @jax.jit
    def solve(theta0, args):
        sol = optx.least_squares(
            residuals, solver, theta0, args=args, max_steps=max_steps, throw=False
        )
        return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful

    return solve


@functools.lru_cache(maxsize=32)
def _lbfgs_solver(n_fields, signals, substeps, rtol, atol, max_steps):
    import optax
    import optax.tree_utils as otu

    residuals = _problem(n_fields, signals, substeps)[0]

    @jax.jit
    def solve(theta0, args):
        def cost(theta):
            r = residuals(theta, args)
            return 0.5 * jnp.sum(r * r)

        opt = optax.lbfgs()
        value_and_grad = optax.value_and_grad_from_state(cost)
        f0 = cost(theta0)

        def step(carry):
            theta, state, _ = carry
            value, grad = value_and_grad(theta, state=state)
            updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=cost)
            return optax.apply_updates(theta, updates), state, value

        def going(carry):
            _, state, prev = carry
            k = otu.tree_get(state, "count")
            value = otu.tree_get(state, "value")
            small = jnp.abs(prev - value) <= rtol * jnp.abs(value) + atol
            return (k == 0) | ((k < max_steps) & ~small)

        theta, state, _ = jax.lax.while_loop(going, step, (theta0, opt.init(theta0), f0))
        k = otu.tree_get(state, "count")
        return theta, k, k < max_steps

    return solve


# ---------------------------------------------------------------------------------------------
# Set-up helpers


def _velocity_guess(t, y, k, w):
    """Least-squares slope of ``y`` (m) over samples ``k−w .. k+w`` (clipped), m/s."""
    lo, hi = max(0, k - w), min(y.size, k + w + 1)
    tt, yy = t[lo:hi] - t[lo:hi].mean(), y[lo:hi]
    return float(np.sum(tt * (yy - yy.mean())) / np.sum(tt * tt))


def _bristle(params):
    """``(scale, guess)`` of the LuGre bristle deflection ``z`` (m) of a segment start: the
    scale is the steady deflection at the breakaway level ``max(Fc, Fs)/σ0`` (1 µm without
    friction), the guess the steady state ``sign(v)·g(v)/σ0`` at the guessed velocity (0 at rest,
    where the deflection is unknown)."""
    fc = float(getattr(params, "Fc", 0.0))
    fs = float(getattr(params, "Fs", 0.0)) or fc
    vs = float(getattr(params, "vs", 0.01))
    s0 = float(getattr(params, "sigma0", 1e5))
    level = max(fc, fs) / s0 if max(fc, fs) > 0 else 1e-6

    def guess(v):
        g = fc + (fs - fc) * math.exp(-((v / vs) ** 2))
        return math.copysign(g / s0, v) if v != 0 else 0.0

    return level, guess


def _check_fields(fields, start, scales):
    fields = tuple(fields)
    valid = PlantParams._field_names
    unknown = [f for f in fields if f not in valid]
    if unknown:
        raise ValueError(f"unknown PlantParams field(s) {unknown} to fit; valid: {list(valid)}")
    if not fields:
        raise ValueError("no fields to fit")
    if len(set(fields)) != len(fields):
        raise ValueError(f"a field is listed twice in {list(fields)}")
    scales = dict(scales or {})
    bad = sorted(set(scales) - set(fields))
    if bad:
        raise ValueError(f"scales given for field(s) {bad} that are not fitted")
    for f in fields:
        v = float(getattr(start, f))
        if v <= 0 and not (f in scales and math.isfinite(scales[f]) and scales[f] > 0):
            raise ValueError(
                f"field {f} starts at {v}: log-space fitting needs a positive start value; give "
                f"one in params or a linear scale scales={{{f!r}: ...}} (its unit)"
            )
    return fields, scales


def fit_plant(
    log: Log,
    fields,
    params: PlantParams | None = None,
    *,
    segment_s: float = DEFAULT_SEGMENT_S,
    noise: dict | None = None,
    continuity_weight: float = 1.0,
    solver: str = "lm",
    max_steps: int = 200,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    substeps: int = 2,
    velocity_window: int = 5,
    scales: dict | None = None,
    max_refits: int = 2,
    **identifiability,
) -> FitResult:
    """Estimate PlantParams ``fields`` from a recorded run; see the module docstring.

    The steps: check the settings (:func:`_settings`), cut the log into segments and guess
    their start states (:func:`_segments`), solve and drop non-identifiable fields
    (:func:`_solve_with_refits`), and collect the result (:func:`_result`).

    Args:
        log: The run (:class:`pneujax.logs.Log`, e.g. from :func:`pneujax.logs.load_log`).
        fields: Names of the PlantParams fields to estimate, e.g. ``("M", "Fv", "c_valve")``.
        params: Start values (and the values of every field not fitted); default
            :func:`default_start` (``PlantParams.test_bed()``, the plant every ``pneujax``
            command defaults to).
        segment_s: Multiple-shooting segment length, s (the last segment may be shorter).
        noise: ``{signal: std}`` (m, Pa) to override the estimate of some signals' noise.
        continuity_weight: Weight ``w_c`` of the continuity defects (≥ 0; 0 = independent
            segments).
        solver: ``"lm"`` (MINPACK Levenberg–Marquardt, JAX block Jacobian), ``"trf"``,
            ``"optimistix"`` (optimistix' Levenberg–Marquardt) or ``"lbfgs"`` (optax); see the
            module docstring.
        max_steps: Most optimiser steps per (re)fit (``"lm"``: residual evaluations).
        rtol, atol: Termination tolerances: ``"lm"``: ``ftol = xtol = rtol``, ``gtol = atol``
            of scipy; ``"optimistix"``: its ``rtol``/``atol``; ``"lbfgs"``: stop when the cost
            changes by less than ``rtol·cost + atol``.
        substeps: Integrator steps per sample of :func:`pneujax.open_loop`.
        velocity_window: Half width of the window (samples) of the start-velocity guess.
        scales: ``{field: scale}`` (field's unit) for fields fitted linearly (those starting at 0).
        max_refits: Most refits after dropping non-identifiable fields.
        **identifiability: Overrides of :data:`IDENTIFIABILITY` (``zero_tol``, ``rcond``,
            ``null_component``, ``max_rel_stderr``).

    Returns:
        :class:`FitResult`, whose ``status`` says how the fit ended: ``successful``,
        ``max_steps`` (the last solve used all its steps), ``nonfinite`` (a non-finite cost) or
        ``interrupted`` (Ctrl-C during an ``"lm"``/``"trf"`` solve: the best point evaluated so
        far, not refitted).

    Raises:
        ValueError: unknown or repeated field, a field starting at 0 without a scale, bad
            settings, a log shorter than two segments' worth of samples... (named in the message).
    """
    t_start = time.perf_counter()
    start, fields, scales, opts, seg, sigma = _settings(
        log, fields, params, scales, solver, identifiability, continuity_weight, segment_s, noise
    )
    layout = _segments(log, seg, start, substeps, velocity_window, sigma)
    args, lin = _problem_args(log, fields, start, scales, layout, sigma, continuity_weight)
    sol = _solve_with_refits(
        args, lin, fields, layout, substeps, solver, rtol, atol, max_steps, max_refits, opts
    )
    return _result(log, fields, start, lin, layout, sigma, args, sol, substeps, solver, t_start)


def _settings(log, fields, params, scales, solver, identifiability, wc, segment_s, noise):
    """Checked settings: ``(start plant, fields, scales, identifiability options, samples per
    segment, {signal: noise std})``; ``ValueError`` naming the first bad one."""
    if not isinstance(log, Log):
        raise ValueError(f"log must be a pneujax.logs.Log, got {type(log).__name__}")
    start = default_start() if params is None else params
    fields, scales = _check_fields(fields, start, scales)
    if solver not in SOLVERS:
        raise ValueError(f"unknown fit solver {solver!r}; valid: {list(SOLVERS)}")
    unknown = sorted(set(identifiability) - set(IDENTIFIABILITY))
    if unknown:
        raise ValueError(f"unknown identifiability option(s) {unknown}")
    opts = {**IDENTIFIABILITY, **identifiability}
    if not (math.isfinite(wc) and wc >= 0):
        raise ValueError(f"continuity_weight must be >= 0, got {wc}")
    seg = int(round(segment_s / log.dt))
    if seg < 2 or seg > log.n:
        raise ValueError(
            f"segment_s={segment_s} s gives {seg} samples per segment at dt={log.dt:g} s; it "
            f"must be at least 2 samples and at most the log's {log.n}"
        )
    sigma = {s: estimate_noise(getattr(log, s)) for s in log.signals}
    for s, v in (noise or {}).items():
        if s not in log.signals:
            raise ValueError(
                f"noise given for {s!r}, which the log does not measure: {log.signals}"
            )
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"noise[{s!r}] must be > 0, got {v}")
        sigma[s] = float(v)
    return start, fields, scales, opts, seg, sigma


class _Layout(NamedTuple):
    """The log cut into segments (the last one padded with ``u = 0`` and masked out beyond the
    log's end), and the start guesses of the segment states."""

    seg: int  # samples per segment
    n_seg: int
    starts: np.ndarray  # (S,) first sample of each segment
    pad: int  # padded samples at the end
    mask: np.ndarray  # (S, seg) 1 on logged samples
    guess: np.ndarray  # (S, N_STATES) start-state guesses
    hist: np.ndarray  # (S, HISTORY) commands before each segment, newest first
    sx: np.ndarray  # (N_STATES,) state scales
    signals: tuple  # the measured signals, in the log's order (the residual layout)

    def cut(self, x):
        """``(n,)`` samples → ``(S, seg)`` (zero padded)."""
        return np.concatenate([x, np.zeros(self.pad)]).reshape(self.n_seg, self.seg)


def _segments(log, seg, start, substeps, velocity_window, sigma) -> _Layout:
    """Segments of ``seg`` samples and their start guesses (module docstring): ``y`` and the
    pressures from the log at the segment's first sample (unmeasured pressures from one
    open-loop run of the whole log on ``start``), ``ẏ`` from a local line fit."""
    n_seg = -(-log.n // seg)
    starts = np.arange(n_seg) * seg
    signals, dt = log.signals, log.dt
    if "p1" in signals and "p2" in signals:
        p_sim = None
    else:
        x_rest = rest_state(float(log.y[0]), start)
        p_sim = np.asarray(open_loop(log.u, x_rest, start, dt=dt, substeps=substeps).x)
    guess = np.zeros((n_seg, N_STATES))
    hist = np.zeros((n_seg, HISTORY))
    z_level, z_guess = _bristle(start)
    for j, k in enumerate(starts):
        guess[j, 0] = log.y[k]
        guess[j, 1] = _velocity_guess(log.t, log.y, k, velocity_window)
        for c, s in ((2, "p1"), (3, "p2")):
            guess[j, c] = getattr(log, s)[k] if s in signals else p_sim[k, c]
        if N_STATES == 5:
            guess[j, 4] = z_guess(guess[j, 1])
        past = log.u[max(0, k - HISTORY) : k][::-1]
        hist[j, : past.size] = past
    scales = [
        sigma["y"],
        sigma["y"] / dt,
        sigma.get("p1", UNMEASURED_PRESSURE_SCALE),
        sigma.get("p2", UNMEASURED_PRESSURE_SCALE),
        z_level,
    ]
    pad = n_seg * seg - log.n
    mask = np.concatenate([np.ones(log.n), np.zeros(pad)]).reshape(n_seg, seg)
    sx = np.array(scales[:N_STATES])
    return _Layout(seg, n_seg, starts, pad, mask, guess, hist, sx, tuple(signals))


class _Linear(NamedTuple):
    """Parametrisation of the fitted fields: ``value = v0·exp(φ)`` where ``is_log``, else
    ``v0 + scale·φ``."""

    v0: np.ndarray
    is_log: np.ndarray
    scale: np.ndarray

    def values(self, phi) -> np.ndarray:
        return np.where(self.is_log, self.v0 * np.exp(phi), self.v0 + self.scale * phi)


def _problem_args(log, fields, start, scales, layout: _Layout, sigma, wc):
    """The data argument of the jitted problem (:func:`_problem`) and the fields'
    parametrisation."""
    v0 = np.array([float(getattr(start, f)) for f in fields])
    lin = _Linear(v0, v0 > 0, np.array([scales.get(f, 1.0) for f in fields]))
    names = PlantParams._field_names
    args = {
        "base": jnp.asarray([float(getattr(start, f)) for f in names]),
        "idx": jnp.asarray([names.index(f) for f in fields]),
        "v0": jnp.asarray(lin.v0),
        "is_log": jnp.asarray(lin.is_log),
        "scale": jnp.asarray(lin.scale),
        "free": jnp.ones(len(fields)),
        "guess": jnp.asarray(layout.guess),
        "sx": jnp.asarray(layout.sx),
        "wc": jnp.asarray(math.sqrt(wc)),
        "dt": jnp.asarray(log.dt),
        "U": jnp.asarray(layout.cut(log.u)),
        "hist": jnp.asarray(layout.hist),
        "mask": jnp.asarray(layout.mask),
        "sigma": {s: jnp.asarray(sigma[s]) for s in log.signals},
        **{s: jnp.asarray(layout.cut(getattr(log, s))) for s in log.signals},
    }
    return args, lin


class _Solution(NamedTuple):
    theta: tuple  # (φ (k,), δ (S, N_STATES))
    free: np.ndarray  # (k,) bool: fields still fitted
    reasons: dict  # {field: why not identifiable}
    iterations: int
    status: RESULTS
    se_theta: np.ndarray  # (k,) stderr of θ (NaN where not free)
    dof: int
    residuals: np.ndarray


def _solve_with_refits(
    args, lin, fields, layout, substeps, solver, rtol, atol, max_steps, max_refits, opts
) -> _Solution:
    """Solve; test identifiability (:func:`_analyse`); drop the fields that fail and solve
    again, at most ``max_refits`` times. ``args["free"]`` is updated in place."""
    signals = layout.signals
    problem = _problem(len(fields), signals, substeps)
    _, evaluate, block_jacobian = problem
    if solver not in ("lm", "trf"):
        make = _optimistix_solver if solver == "optimistix" else _lbfgs_solver
        solve = make(len(fields), signals, substeps, float(rtol), float(atol), int(max_steps))
    theta = (jnp.zeros(len(fields)), jnp.zeros((layout.n_seg, N_STATES)))
    free = np.ones(len(fields), bool)
    reasons: dict[str, str] = {}
    iterations = 0
    wc = float(args["wc"])
    for _ in range(max_refits + 1):
        args["free"] = jnp.asarray(free.astype(float))
        theta = (theta[0] * args["free"], theta[1])
        if solver in ("lm", "trf"):
            theta, steps, status = _scipy_lm(
                theta, args, free, problem, rtol, atol, max_steps, solver
            )
        else:
            theta, steps, converged = solve(theta, args)
            status = RESULTS.successful if bool(converged) else RESULTS.max_steps
        iterations += int(steps)
        r = np.asarray(evaluate(theta, args)[0])
        if not np.all(np.isfinite(r)):
            status = RESULTS.nonfinite
        jac = _assemble_sparse(block_jacobian(theta, args), free, wc)
        new, se_theta, dof = _analyse(
            jac, r, free, fields, lin.is_log, lin.v0, lin.scale, theta, opts
        )
        reasons.update(new)
        if not new or status == RESULTS.interrupted:
            break
        for f in new:
            free[fields.index(f)] = False
    return _Solution(theta, free, reasons, iterations, status, se_theta, dof, r)


def _result(log, fields, start, lin, layout, sigma, args, sol: _Solution, substeps, solver, t0):
    """The :class:`FitResult` of a solution: fitted values, stderr, simulated signals."""
    values = lin.values(np.asarray(sol.theta[0]) * sol.free)
    params = start.replace(**{f: float(values[i]) for i, f in enumerate(fields)})
    stderr = {}
    for i, f in enumerate(fields):
        if f in sol.reasons:
            stderr[f] = None
        else:
            se = sol.se_theta[i]
            stderr[f] = float(values[i] * se if lin.is_log[i] else lin.scale[i] * se)
    evaluate = _problem(len(fields), layout.signals, substeps)[1]
    _, xs, x0 = evaluate(sol.theta, args)
    xs = np.asarray(xs).reshape(layout.n_seg * layout.seg, 4)[: log.n]
    sim = {"y": xs[:, 0], "v": xs[:, 1], "p1": xs[:, 2], "p2": xs[:, 3]}
    measured = {s: getattr(log, s) for s in log.signals}
    rms = {s: float(np.sqrt(np.mean((sim[s] - measured[s]) ** 2))) for s in log.signals}
    r = sol.residuals
    return FitResult(
        params=params,
        start=start,
        fields=fields,
        stderr=stderr,
        identifiable={f: f not in sol.reasons for f in fields},
        reasons=sol.reasons,
        rms=rms,
        noise=sigma,
        cost=float(np.sum(r * r) / sol.dof),
        iterations=sol.iterations,
        wall_s=time.perf_counter() - t0,
        status=sol.status,
        solver=solver,
        t=log.t,
        measured=measured,
        simulated=sim,
        segment_starts=layout.starts,
        x0=np.asarray(x0),
    )


def _analyse(jac, r, free, fields, is_log, v0, scale, theta, opts):
    """Identifiability tests and stderr of θ for the free fields (see the module docstring).

    ``jac`` is the sparse whitened Jacobian (columns: the free fields, then the segment
    states). The tests work on the column-normalised Fisher (Gauss–Newton) matrix ``JᵀJ``, which
    is small (P × P) where ``J`` is not: its eigenvalues are the squared singular values of
    ``J``, so ratios of singular values below ~1e-8 are not resolved (``rcond`` ≥ 1e-7).

    Returns ``(new_reasons, stderr_theta (per field, NaN where not free), dof)``.
    """
    nf = len(fields)
    active = (np.asarray(abs(jac).sum(axis=1)).ravel() > 0) | (r != 0)
    dof = max(int(np.count_nonzero(active)) - jac.shape[1], 1)
    s2 = float(np.sum(r * r) / dof)
    fisher = np.asarray((jac.T @ jac).toarray())
    new: dict[str, str] = {}
    norms = np.sqrt(np.maximum(np.diag(fisher), 0.0))
    field_pos = {f: i for i, f in enumerate(np.asarray(fields)[free])}
    for f, i in field_pos.items():
        if norms[i] < opts["zero_tol"]:
            new[f] = (
                f"no effect on the simulated signals (Jacobian column norm {norms[i]:.2g} < "
                f"{opts['zero_tol']:g})"
            )
    safe = np.where(norms > 0, norms, 1.0)
    eig, vec = np.linalg.eigh(fisher / np.outer(safe, safe))
    sv = np.sqrt(np.maximum(eig, 0.0))  # singular values of the column-normalised J
    small = sv < opts["rcond"] * sv[-1]
    for k in np.flatnonzero(small):
        v = vec[:, k]
        involved = [f for f, i in field_pos.items() if abs(v[i]) > opts["null_component"]]
        for f in involved:
            if f not in new:
                others = [g for g in involved if g != f]
                new[f] = (
                    "Fisher matrix rank-deficient (singular value "
                    f"{sv[k] / sv[-1]:.1e} of the largest)"
                    + (f"; confounded with {', '.join(others)}" if others else "")
                )
    inv = np.where(small, 0.0, 1.0 / np.where(small, 1.0, eig))
    cov = s2 * ((vec * inv) @ vec.T) / np.outer(safe, safe)
    se = np.full(nf, np.nan)
    idx = np.flatnonzero(free)
    se[idx] = np.sqrt(np.maximum(np.diag(cov)[: idx.size], 0.0))
    phi = np.asarray(theta[0])
    for f, i in field_pos.items():
        if f in new:
            continue
        k = fields.index(f)
        if is_log[k]:
            rel = se[k]
        else:
            value = v0[k] + scale[k] * phi[k]
            rel = scale[k] * se[k] / abs(value) if value != 0 else math.inf
        if not rel <= opts["max_rel_stderr"]:
            new[f] = (
                f"relative standard error {rel:.0%} exceeds {opts['max_rel_stderr']:.0%} (the log "
                "hardly constrains it)"
            )
    return new, se, dof
