"""Closed-loop simulation: plant + discrete controller in one jit-compiled ``lax.scan``.

Timing (sampled-data loop, as on the test bed, :mod:`pneujax._timing`): at sample ``k`` the
controller measures the plant state at ``t_k = k·dt`` (``meas = [y, p1, p2]``), computes ``u_k``,
and ``u_k`` is held over ``[t_k, t_k + dt)`` (zero-order hold) while the plant is integrated
(:func:`pneujax.advance`).
The run starts at rest at the reference's start position with the chamber pressures in force
balance (:func:`pneujax.rest_state`). The RMSE (5.7) is over the ``n`` samples
``e_k = y_k − y_d,k``.

Three entry points, all pure and jit-compiled (controller name, ``substeps``, ``integrator`` and
``unroll`` are static), vmappable over gains, reference samples + start positions and plant
parameters, and differentiable in the gains (and the plant parameters). :func:`rollout` and
:func:`tracking_rmse` are recorded programs (:func:`pneujax.programs.jit`) wrapped to count runs
for the one-time :class:`pneujax.CompiledLoopsHint` (the program is their ``__wrapped__``):

* :func:`simulate` — user-facing: takes a reference name / :class:`Reference`, returns
  :class:`SimResult` with the traces;
* :func:`rollout` — the same on explicit arrays ``(ref_samples, y0)``;
* :func:`tracking_rmse` — only the RMSE, accumulated in the scan carry (no traces stored): the cheap
  objective for tuners and grids.

Gradients: the scan body is wrapped in ``jax.checkpoint`` (per sample only the carry and what the
controller's ``checkpoint_policy`` names are stored, :data:`CHECKPOINT_POLICIES`: the valve-law
partials, or for the PID and the NPID the valve's conductance function; the rest is recomputed in
the backward pass), and the plant's state equations and reservoir limiter have hand-written
derivative rules. On CPU (with
:func:`pneujax.enable_compiled_cpu_loops`) ``jax.value_and_grad`` of the RMSE costs 2.7–3.9
forward runs at 1 substep (benchmarks/gradient_cost.py); the plain scan stores every residual and
costs ~10.
A derivative guard on the scan carry (``grad_guard``, :mod:`pneujax._guard`) keeps each carry
leaf's adjoint at most 1e50 in max-abs, so that a finite RMSE always has a finite gradient: it
is the true gradient bit for bit below that bound and a truncated one on chattering, locally
unstable loops whose true derivative overflows. ``jax.grad`` needs the default ``"reverse"``;
``jax.jvp``/``jacfwd`` need ``grad_guard="forward"`` (or ``"none"``).
Value checks (``smoothing ≥ 0``, ``dt > 0``) need concrete numbers and are done by
:func:`simulate`; structure checks (gains type, shapes, names) by all three.

Failure handling: if the plant state, the controller state or ``u`` becomes NaN/inf at some
sample, the run is flagged (``status = STATUS_NONFINITE``) and its RMSE is NaN; in
:func:`rollout` / :func:`simulate` its traces are held at their last finite values from that
sample on (masked after the scan, not frozen inside it, which keeps the reverse pass as cheap as
:func:`tracking_rmse`'s). A bad member never stops a vmapped batch.

The plant (:mod:`pneujax.plant`): the command passes through the plant's transport delay, spool
and dead band, and the controller measures ``[y, p1, p2]`` through the plant's sensors (encoder
quantum, pressure noise and quantum), all set in :class:`PlantParams` and off by default. The
pressure-sensor noise is drawn from ``key`` (key 0 without one).

This module is private (diffrax's layout): its public names are re-exported by :mod:`pneujax`
(``pneujax.simulate``, ``pneujax.rollout``, ``pneujax.tracking_rmse``, ``pneujax.SimResult``,
``pneujax.stack_references``, ``pneujax.reference_arrays``, ``pneujax.STATUS_OK``,
``pneujax.STATUS_NONFINITE``, ``pneujax.STATUS_BOUNDED``, ``pneujax.LoopOptions``). The sample
time :data:`pneujax.TS` and the timing convention live in :mod:`pneujax._timing`.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import programs
from ._guard import GUARD_BOUND, check_guard, guard
from ._open_loop import rest_state
from ._pytree import concrete_values
from ._timing import TS
from ._xla import counts_runs
from .controllers import Controller, get_controller
from .dynamics import VALVE_PARTIALS, piston_force
from .integrator import check_integrator
from .params import PlantParams
from .plant import (
    default_key,
    measure,
    plant_init,
    plant_step,
    pressure_noise,
    spool_discretisation,
)
from .references import Reference, get_reference
from .status import RESULTS
from .valve import VALVE_RATES

STATUS_OK = int(RESULTS.successful)
"""Status of a run that stayed finite (:data:`pneujax.status.RESULTS.successful`)."""
STATUS_NONFINITE = int(RESULTS.nonfinite)
"""Status of a run whose state or command became NaN/inf (RMSE is NaN)."""
STATUS_BOUNDED = int(RESULTS.bounded)
"""Status of a finite run in which a controller state reached the bound that keeps it finite
(``Controller.at_bound``, :data:`pneujax.controllers.STATE_BOUNDS`): the controller diverged
and was held; its RMSE is that of the bounded run."""


class LoopOptions(NamedTuple):
    """The static (compile-time) options of the closed-loop scan, in one hashable object.

    Attributes:
        substeps: Integrator steps per sample (>= 1).
        integrator: ``"ros2"`` or ``"rk4"`` (:data:`pneujax.INTEGRATORS`).
        unroll: ``lax.scan`` unroll factor (speed only).
        record: True stores the traces of every sample (and freezes a failed run at its last
            finite state, :func:`rollout`); False accumulates only the squared error
            (:func:`tracking_rmse`).
        checkpoint: Rematerialise the scan body in reverse mode (False: the plain scan, kept for
            the gradient-cost benchmark).
        grad_guard: Derivative guard on the scan carry, ``"reverse"`` (default), ``"forward"``
            (for ``jax.jvp``/``jacfwd``) or ``"none"`` (:mod:`pneujax._guard`): keeps the
            carry's adjoint (tangent) at most ``guard_bound`` in max-abs, so that a finite RMSE
            always has a finite gradient; identical to the true derivative below the bound.
        guard_bound: That bound, in the carry's units per unit of the loss
            (:data:`pneujax._guard.GUARD_BOUND`, 1e50).
        chunks: With ``n_valid``: 0 skips each sample past it with its own ``lax.cond``;
            ``C > 0`` runs the scan as ``C`` chunks, each under one unbatched ``lax.cond``
            (:func:`_chunked_scan`). Measured on the ``2T`` s arrays of a ``T`` s run, in CPU
            time against the plain ``T`` s run (benchmarks/prefix_cost.py --cpu-time, PID and
            NPID): ``value_and_grad`` 1.8–2.0× per sample, 1.4–1.8× in 8 or 20 chunks;
            forward 1.1× and 1.2–1.3×.
    """

    substeps: int = 2
    integrator: str = "ros2"
    unroll: int = 1
    record: bool = False
    checkpoint: bool = True
    grad_guard: str = "reverse"
    guard_bound: float = GUARD_BOUND
    chunks: int = 0


class SimResult(NamedTuple):
    """Closed-loop traces at the sample instants (leading batch axes under ``vmap``).

    Attributes:
        t: Sample instants ``k·dt``, s, shape ``(n,)``.
        y: Piston position at ``t_k``, m.
        y_d: Desired position, m.
        u: Command computed at ``t_k`` and held over ``[t_k, t_k + dt)``, V.
        p1: Chamber-1 pressure, Pa absolute.
        p2: Chamber-2 pressure, Pa absolute.
        x_f: Pneumatic force (2.46) from the true pressures and plant areas, N.
        y_hat: Observer estimate ŷ_k (m) for the cascade NPID; for controllers without an
            observer, the measured ``y`` (so ``z = 0``), never NaN.
        z: Observation error ``z = y − ŷ`` (3.9), m (0 without observer).
        v: True piston velocity, m/s.
        rmse: RMSE (5.7) of ``y − y_d`` over the ``n`` samples, m (NaN if the run failed).
        status: :data:`STATUS_OK` (0), :data:`STATUS_NONFINITE` (1) or :data:`STATUS_BOUNDED`
            (2: finite, but a controller state was held at its bound), int32.
    """

    t: jax.Array
    y: jax.Array
    y_d: jax.Array
    u: jax.Array
    p1: jax.Array
    p2: jax.Array
    x_f: jax.Array
    y_hat: jax.Array
    z: jax.Array
    v: jax.Array
    rmse: jax.Array
    status: jax.Array

    @property
    def rmse_mm(self):
        """RMSE in mm (Table 5.4's unit)."""
        return self.rmse * 1e3

    @property
    def error(self):
        """Tracking error ``Δy = y − y_d``, m."""
        return self.y - self.y_d

    @property
    def du_rms(self):
        """RMS of the per-sample command change, ``sqrt(mean_{k≥1} (u_k − u_{k−1})²)``, V:
        valve wear and chatter (as :class:`Metrics`)."""
        du = jnp.diff(self.u, axis=-1)
        return jnp.sqrt(jnp.mean(du * du, axis=-1))

    @property
    def ok(self):
        """True where the run stayed finite (:data:`STATUS_OK` or :data:`STATUS_BOUNDED`)."""
        return self.status != STATUS_NONFINITE


CHECKPOINT_POLICIES = ("valve", "rates", "nothing", "plant-valve", "plant-rates", "plant-nothing")
"""Valid :attr:`pneujax.controllers.Controller.checkpoint_policy` values: what the closed-loop
scan rematerialises in reverse mode, and what it stores per sample for the backward pass.

What is stored besides the carry:

* ``"valve"``: the valve-law partials of every call of the state equations
  (:data:`pneujax.dynamics.VALVE_PARTIALS`: ``ṁ_i``, ``∂ṁ_i/∂p_i`` and their derivatives in
  ``p_i`` and ``u``, 10 per call, 40 per sample at 2 substeps);
* ``"rates"``: only the conductance function and its two derivatives per chamber
  (:data:`pneujax.valve.VALVE_RATES`: ``φ``, ``∂φ/∂p``, ``∂²φ/∂p²``, 6 per call); the ports,
  flows and slopes are recomputed from them (a few multiplications);
* ``"nothing"``: the carry only (``jax.checkpoint_policies.nothing_saveable``).

Without a prefix the whole sample (measurement, controller, plant) is rematerialised. With
``"plant-"`` only the plant step is, under that policy, and the residuals of the measurement and
the controller step are stored as they are (a few per sample for the PID).

All give the same gradient up to rounding (the same arithmetic, fused differently by XLA); the
forward run does not depend on the policy.
"""


def checkpoint_policy(name: str):
    """``(scope, policy)`` of a :data:`CHECKPOINT_POLICIES` name: ``scope`` is ``"sample"`` or
    ``"plant"`` (what ``jax.checkpoint`` wraps) and ``policy`` its ``jax.checkpoint`` policy.

    Raises:
        ValueError: ``name`` is not one of :data:`CHECKPOINT_POLICIES`.
    """
    if name not in CHECKPOINT_POLICIES:
        raise ValueError(f"unknown checkpoint_policy {name!r}; valid: {list(CHECKPOINT_POLICIES)}")
    scope, _, kind = name.rpartition("-")
    policies = jax.checkpoint_policies
    if kind == "valve":
        policy = policies.save_only_these_names(VALVE_PARTIALS)
    elif kind == "rates":
        policy = policies.save_only_these_names(VALVE_RATES)
    else:
        policy = policies.nothing_saveable
    return scope or "sample", policy


def _all_finite(tree) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


def _loop(
    ctrl: Controller,
    gains,
    ref_samples,
    y0,
    params,
    dt,
    smoothing,
    meas_noise,
    key=None,
    *,
    options: LoopOptions,
    n_valid=None,
):
    """The scan shared by :func:`rollout`, :func:`tracking_rmse` and :func:`tracking_metrics`.

    ``n_valid`` (traced int, or None: all ``n``): only the first ``n_valid`` samples are run and
    counted; the scan skips the others with a ``lax.cond`` on an unbatched predicate (it stays a
    branch under ``vmap``), so a run of any shorter length is the same program. The pressure
    noise of sample ``k`` does not depend on ``n`` (JAX's partitionable threefry), so the
    prefix is the shorter run itself.

    Returns ``(rmse, du_rms, bad, status, out)``: ``out`` holds the per-sample traces when
    ``options.record``, else None.
    """
    substeps, integrator, unroll = options.substeps, options.integrator, options.unroll
    dtype = ref_samples.dtype
    n = ref_samples.shape[0]
    # The plant state is a PlantState of scalars: no stacking or indexing per sample, which
    # keeps the reverse-mode program small (see pneujax.integrator.ros2_step).
    state0 = plant_init(rest_state(y0, params), dtype)
    key = default_key() if key is None else key
    p_xi = pressure_noise(key, n, params, dtype)
    n0 = None if meas_noise is None else meas_noise[0]
    cs0 = ctrl.init(gains, measure(state0, params, p_xi[0], n0), ref_samples[0], dt)
    spool = spool_discretisation(params, dt / substeps)
    zero = jnp.zeros((), dtype)
    scope, policy = checkpoint_policy(ctrl.checkpoint_policy)
    step_plant = plant_step
    if options.checkpoint and scope == "plant":
        # Rematerialise the plant step only: the controller's (few) residuals are stored.
        step_plant = jax.checkpoint(
            plant_step, prevent_cse=False, policy=policy, static_argnums=(4, 5)
        )

    def body(carry, inp):
        x, cs, sq, sq_du, u_prev, bad, hit = carry
        started = u_prev[1]
        u_prev = u_prev[0]
        ref_k, extra_k, xi_k = inp
        meas = measure(x, params, xi_k, extra_k)
        y_hat = x.y if ctrl.y_hat is None else ctrl.y_hat(cs)
        u, cs_new = ctrl.step(gains, cs, meas, ref_k, dt, smoothing)
        x_new = step_plant(x, u, params, dt, substeps, integrator, spool)
        e = x.y - ref_k[0]
        du = jnp.where(started, u - u_prev, 0.0)  # no change before the first command
        now_bad = bad | ~(jnp.isfinite(u) & _all_finite((x_new, cs_new)))
        if ctrl.at_bound is not None:
            hit = hit | ctrl.at_bound(gains, cs_new, meas)
        # A failed run is only flagged (its RMSE is NaN); rollout masks its traces after the
        # scan. Not freezing the state inside the scan keeps the reverse pass small.
        out = (jnp.stack(x.x), u, y_hat, now_bad) if options.record else None
        return (x_new, cs_new, sq + e * e, sq_du + du * du, (u, True), now_bad, hit), out

    xs = (ref_samples, meas_noise, p_xi)
    false = jnp.zeros((), bool)
    carry0 = (state0, cs0, zero, zero, (zero, false), false, false)
    # Rematerialise each sample in reverse mode: storing every residual of the body costs ~10
    # forward runs on CPU (memory traffic), recomputing them ~4 (benchmarks/gradient_cost.py).
    if options.checkpoint and scope == "sample":
        # prevent_cse=False: inside a scan the CSE barrier is not needed (JAX docs), and without
        # it XLA can fuse the recomputation with the backward pass.
        # What each sample stores for the backward pass is the controller's choice
        # (Controller.checkpoint_policy, measured per controller: docs/gradient_cost.md).
        body = jax.checkpoint(body, prevent_cse=False, policy=policy)
    if options.grad_guard != "none":
        # Identity forward; in reverse mode λ_k of the carry is rescaled if it exceeds the bound
        # (pneujax._guard), leaf by leaf, outside the rematerialised body.
        inner = body

        def body(carry, inp):
            return inner(guard(carry, options.grad_guard, options.guard_bound), inp)

    count, count_du = n, max(n - 1, 1)
    if options.chunks and not options.record:
        n_valid = jnp.asarray(n if n_valid is None else n_valid)
        cut = options.grad_guard != "forward"
        carry, _ = _chunked_scan(body, carry0, xs, n_valid, options.chunks, unroll, cut)
        (_, _, sq, sq_du, _, bad, hit), out = carry, None
        count = n_valid.astype(dtype)
        count_du = jnp.maximum(count - 1, 1)
    elif n_valid is not None:
        if options.record:
            raise ValueError("n_valid is for the traceless runs (tracking_rmse/metrics)")
        n_valid = jnp.asarray(n_valid)
        xs = (*xs, jnp.arange(n, dtype=n_valid.dtype))
        counted = body

        def body(carry, inp):
            return jax.lax.cond(
                inp[3] < n_valid, lambda c: counted(c, inp[:3]), lambda c: (c, None), carry
            )

        count = n_valid.astype(dtype)
        count_du = jnp.maximum(count - 1, 1)
    if not (options.chunks and not options.record):
        (_, _, sq, sq_du, _, bad, hit), out = jax.lax.scan(body, carry0, xs, unroll=unroll)
    rmse = jnp.where(bad, jnp.nan, jnp.sqrt(sq / count))
    du_rms = jnp.where(bad, jnp.nan, jnp.sqrt(sq_du / count_du))
    status = jnp.where(bad, STATUS_NONFINITE, jnp.where(hit, STATUS_BOUNDED, STATUS_OK))
    return rmse, du_rms, bad, status.astype(jnp.int32), out


@jax.custom_vjp
def _cut(carry, consts, valid):
    """Identity; in reverse mode the cotangents are zeroed where ``not valid`` (a select, so a
    non-finite partial of a masked sample cannot reach the gradient as ``0·inf``)."""
    return carry, consts


def _cut_fwd(carry, consts, valid):
    return (carry, consts), valid


def _cut_bwd(valid, cts):
    zero = jax.tree_util.tree_map(lambda c: jnp.where(valid, c, jnp.zeros_like(c)), cts)
    return (*zero, None)


_cut.defvjp(_cut_fwd, _cut_bwd)


def _chunked_scan(body, carry0, xs, n_valid, chunks: int, unroll: int = 1, cut: bool = True):
    """``lax.scan(body, carry0, xs)`` over the first ``n_valid`` samples only, as ``chunks``
    chunks of ``L = ceil(n / chunks)`` samples.

    Each chunk runs under one unbatched ``lax.cond`` on ``chunk start < n_valid`` (its other
    branch is the identity on the carry), so the chunks past ``n_valid`` are not run; the
    nested loops and the per-sample masks still cost 1.4–1.8× the plain run's
    ``value_and_grad`` (:class:`LoopOptions`, benchmarks/prefix_cost.py). Inside a running
    chunk, a sample ``k >= n_valid`` (the last chunk's tail, and the padding up to
    ``chunks·L``) keeps the carry: ``where(k < n_valid, body(c), c)``. Its body still runs (at
    most ``L − 1`` samples), on inputs cut from the reverse-mode derivative (``cut``: the
    cotangents of the carry and of every differentiable value ``body`` closes over, through
    ``jax.closure_convert``, zeroed by a select there, and nothing in the forward pass), so that
    a non-finite partial there cannot reach the gradient (``0·inf``): the prefix's value and
    gradient are those of its own run. ``cut=False`` for forward mode (``jax.jvp``), where the
    select on the carry already keeps them apart.

    ``body(carry, x) -> (carry, None)``; ``n_valid`` a traced int in ``[0, n]``. Returns
    ``(carry, None)``.
    """
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    length = -(-n // chunks)
    pad = chunks * length - n

    def split(a):  # (n, ...) -> (chunks, L, ...), padded with the last sample
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((chunks, length) + a.shape[1:])

    xs_c = jax.tree_util.tree_map(split, xs)
    x0 = jax.tree_util.tree_map(lambda a: a[0], xs)
    flat, consts = jax.closure_convert(lambda c, x: body(c, x)[0], carry0, x0)
    index = jnp.arange(chunks * length, dtype=n_valid.dtype).reshape(chunks, length)

    def sample(carry, inp):
        x, k = inp
        valid = k < n_valid
        if cut:
            c_in, k_in = _cut(carry, tuple(consts), valid)
        else:  # forward mode: the select below already keeps a masked sample's tangent out
            c_in, k_in = carry, consts
        new = flat(c_in, x, *k_in)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), new, carry), None

    def chunk(carry, inp):
        def run(c):
            return jax.lax.scan(sample, c, inp, unroll=unroll)[0]

        return jax.lax.cond(inp[1][0] < n_valid, run, lambda c: c, carry), None

    return jax.lax.scan(chunk, carry0, (xs_c, index))


def _mask_after_failure(xs, u, y_hat, bad_k):
    """Traces of a failed run held at their last finite values from the failing sample on.

    ``bad_k[k]`` is set from the first sample ``k*`` whose step produced a non-finite value;
    ``x_{k*}`` (the state before that step) is the last finite state and ``u_{k* − 1}`` the last
    finite command.
    """
    n = u.shape[0]
    k_bad = jnp.where(jnp.any(bad_k), jnp.argmax(bad_k), n)
    idx = jnp.arange(n)
    keep_x = idx <= k_bad
    keep_u = idx < k_bad
    kx = jnp.minimum(k_bad, n - 1)
    ku = jnp.maximum(jnp.minimum(k_bad, n) - 1, 0)
    xs = jnp.where(keep_x[:, None], xs, xs[kx])
    y_hat = jnp.where(keep_x, y_hat, y_hat[kx])
    u = jnp.where(keep_u, u, u[ku])
    return xs, u, y_hat


def _prepare(controller, gains, ref_samples, options: LoopOptions):
    """Structure checks shared by :func:`rollout` and :func:`tracking_rmse`.

    Returns:
        ``(ctrl, ref_samples)``: the :class:`Controller` and the samples as an array.
    """
    ctrl = get_controller(controller)
    check_integrator(options.integrator, options.substeps)
    check_guard(options.grad_guard)
    checkpoint_policy(ctrl.checkpoint_policy)
    ref_samples = jnp.asarray(ref_samples)
    _check_inputs(ctrl, gains, ref_samples)
    return ctrl, ref_samples


def _check_inputs(ctrl: Controller, gains, ref_samples):
    if not isinstance(gains, ctrl.gains_type):
        raise ValueError(
            f"controller {ctrl.name!r} takes {ctrl.gains_type.__name__}, got {type(gains).__name__}"
        )
    if ref_samples.ndim != 2 or ref_samples.shape[-1] != 4:
        raise ValueError(
            f"ref_samples must have shape (n, 4) = [y_d, ẏ_d, ÿ_d, y⃛_d] per sample, got "
            f"{ref_samples.shape}"
        )


def _check_values(smoothing, dt):
    """Value checks, possible only outside jit (concrete numbers)."""
    s = concrete_values(smoothing)
    if s is not None and (not np.all(np.isfinite(s)) or np.any(s < 0)):
        raise ValueError(f"smoothing must be a finite float >= 0, got {smoothing!r}")
    d = concrete_values(dt)
    if d is not None and (not np.all(np.isfinite(d)) or np.any(d <= 0)):
        raise ValueError(f"dt must be > 0 s, got {dt!r}")


@counts_runs
@partial(
    programs.jit,
    name="simulate.rollout",
    static_argnames=("controller", "substeps", "integrator", "unroll", "grad_guard"),
)
def rollout(
    controller: str | Controller,
    gains,
    ref_samples,
    y0,
    params: PlantParams,
    dt=TS,
    substeps: int = 2,
    smoothing=0.0,
    integrator: str = "ros2",
    meas_noise=None,
    unroll: int = 1,
    key=None,
    grad_guard: str = "reverse",
) -> SimResult:
    """Closed-loop run on explicit arrays; pure, jit-compiled, vmappable, differentiable.

    Args:
        controller: Registry name (``"pid"``, ``"smc"``, ``"npid"``) or a :class:`Controller`.
        gains: Gains pytree of that controller (e.g. :func:`pneujax.thesis_gains`).
        ref_samples: Reference samples ``[y_d, ẏ_d, ÿ_d, y⃛_d]`` at ``k·dt``, shape ``(n, 4)``
            (:meth:`Reference.sample`).
        y0: Start position, m (rest, force balance).
        params: Plant parameters.
        dt: Sample time, s.
        substeps: Integrator steps per sample (static).
        smoothing: ≥ 0; 0 is the exact controller (see :mod:`pneujax.controllers._base`).
            Traced, so changing it does not recompile (values are checked by :func:`simulate`).
        integrator: ``"ros2"`` or ``"rk4"`` (static).
        meas_noise: Optional additive measurement noise ``[y, p1, p2]`` per sample (m, Pa, Pa),
            shape ``(n, 3)``, before the sensors' quantisation; ``None`` for none.
        unroll: ``lax.scan`` unroll factor (static; speed only).
        key: ``jax.random`` key of the pressure-sensor noise ``params.p_noise``; ``None`` uses
            :func:`pneujax.plant.default_key` (key 0), so a run is always deterministic.
        grad_guard: Derivative guard (static): ``"reverse"`` (default: ``jax.grad`` of a
            finite RMSE is finite), ``"forward"`` (pass it for ``jax.jvp`` / ``jacfwd``) or
            ``"none"`` (:class:`LoopOptions`, :mod:`pneujax._guard`).

    Returns:
        :class:`SimResult`. A run that failed (``status`` 1) has its traces held at their last
        finite values from the failing sample on.
    """
    options = LoopOptions(
        substeps=substeps, integrator=integrator, unroll=unroll, record=True, grad_guard=grad_guard
    )
    ctrl, ref_samples = _prepare(controller, gains, ref_samples, options)
    rmse, _, _, status, (xs, u, y_hat, bad_k) = _loop(
        ctrl, gains, ref_samples, y0, params, dt, smoothing, meas_noise, key, options=options
    )
    xs, u, y_hat = _mask_after_failure(xs, u, y_hat, bad_k)
    n = ref_samples.shape[0]
    y, v, p1, p2 = xs[:, 0], xs[:, 1], xs[:, 2], xs[:, 3]
    t = jnp.arange(n, dtype=ref_samples.dtype) * dt
    return SimResult(
        t=t,
        y=y,
        y_d=ref_samples[:, 0],
        u=u,
        p1=p1,
        p2=p2,
        x_f=piston_force(p1, p2, params),
        y_hat=y_hat,
        z=y - y_hat,
        v=v,
        rmse=rmse,
        status=status,
    )


class Metrics(NamedTuple):
    """What :func:`tracking_metrics` returns (leading batch axes under ``vmap``).

    Attributes:
        rmse: RMSE (5.7) of ``y − y_d``, m (NaN if the run failed).
        du_rms: RMS of the per-sample change of the command, ``sqrt(mean_{k≥1} (u_k −
            u_{k−1})²)``, V: a measure of valve wear and chattering (NaN if the run failed).
        status: :data:`STATUS_OK` (0), :data:`STATUS_NONFINITE` (1) or :data:`STATUS_BOUNDED`
            (2: finite, but a controller state was held at its bound), int32.
    """

    rmse: jax.Array
    du_rms: jax.Array
    status: jax.Array


_METRIC_STATICS = (
    "controller", "substeps", "integrator", "unroll", "checkpoint", "grad_guard", "chunks",
)  # fmt: skip


def _metrics(controller, gains, ref_samples, y0, params, dt, substeps, smoothing, integrator,
             meas_noise, unroll, checkpoint, key, grad_guard, n_valid=None,
             chunks=0) -> Metrics:  # fmt: skip
    """The traceless run behind :func:`tracking_metrics` and :func:`tracking_rmse` (whatever a
    caller does not use, XLA drops)."""
    options = LoopOptions(
        substeps=substeps, integrator=integrator, unroll=unroll, record=False,
        checkpoint=checkpoint, grad_guard=grad_guard, chunks=chunks,
    )  # fmt: skip
    ctrl, ref_samples = _prepare(controller, gains, ref_samples, options)
    rmse, du_rms, _, status, _ = _loop(
        ctrl, gains, ref_samples, y0, params, dt, smoothing, meas_noise, key, options=options,
        n_valid=n_valid,
    )  # fmt: skip
    return Metrics(rmse=rmse, du_rms=du_rms, status=status)


@counts_runs
@partial(programs.jit, name="simulate.tracking_metrics", static_argnames=_METRIC_STATICS)
def tracking_metrics(
    controller: str | Controller,
    gains,
    ref_samples,
    y0,
    params: PlantParams,
    dt=TS,
    substeps: int = 2,
    smoothing=0.0,
    integrator: str = "ros2",
    meas_noise=None,
    unroll: int = 1,
    checkpoint: bool = True,
    key=None,
    grad_guard: str = "reverse",
    n_valid=None,
    chunks: int = 0,
) -> Metrics:
    """RMSE and command chatter of a closed-loop run without storing traces (:class:`Metrics`;
    arguments as :func:`tracking_rmse`)."""
    return _metrics(
        controller, gains, ref_samples, y0, params, dt, substeps, smoothing, integrator, meas_noise,
        unroll, checkpoint, key, grad_guard, n_valid, chunks,
    )  # fmt: skip


@counts_runs
@partial(programs.jit, name="simulate.tracking_rmse", static_argnames=_METRIC_STATICS)
def tracking_rmse(
    controller: str | Controller,
    gains,
    ref_samples,
    y0,
    params: PlantParams,
    dt=TS,
    substeps: int = 2,
    smoothing=0.0,
    integrator: str = "ros2",
    meas_noise=None,
    unroll: int = 1,
    checkpoint: bool = True,
    key=None,
    grad_guard: str = "reverse",
    n_valid=None,
    chunks: int = 0,
):
    """RMSE (5.7) of a closed-loop run, m, without storing traces (arguments as :func:`rollout`).

    ``n_valid`` (traced int, or None: every sample): the RMSE of the first ``n_valid`` samples
    only, the run of that length, in the program of the whole length (the later samples are
    skipped, not computed). ``chunks`` (static): 0 skips the later samples one ``lax.cond``
    each; ``C > 0`` in ``C`` chunks (:class:`LoopOptions`), the cheap way in reverse mode.

    ``checkpoint`` (static, default True) rematerialises the scan body in reverse mode; False
    gives the plain scan (for the gradient-cost benchmark). ``key``: the sensor-noise key and
    ``grad_guard`` the derivative guard (``"forward"`` for ``jax.jvp`` / ``jacfwd``), as in
    :func:`rollout`.

    The squared error is accumulated in the scan carry, so memory does not grow with the batch
    size in forward mode. NaN if the run became non-finite.
    """
    return _metrics(
        controller, gains, ref_samples, y0, params, dt, substeps, smoothing, integrator, meas_noise,
        unroll, checkpoint, key, grad_guard, n_valid, chunks,
    ).rmse  # fmt: skip


def reference_arrays(reference: str | Reference, dt=TS, duration: float | None = None):
    """``(ref_samples (n, 4), y0)`` of a reference name or :class:`Reference`."""
    ref = get_reference(reference)
    return ref.sample(dt, duration), ref.start_position()


def stack_references(references, dt=TS, duration: float | None = None):
    """Stacked samples ``(B, n, 4)`` and start positions ``(B,)`` of several references.

    All must give the same number of samples (same duration); pass ``duration`` to force it.
    """
    pairs = [reference_arrays(r, dt, duration) for r in references]
    lengths = {int(s.shape[0]) for s, _ in pairs}
    if len(lengths) != 1:
        raise ValueError(f"references have different lengths {sorted(lengths)}; pass duration")
    # numpy: an eager jnp.stack compiles a program of its own per shape
    return np.stack([np.asarray(s) for s, _ in pairs]), np.asarray([y for _, y in pairs], float)


def simulate(
    controller: str | Controller,
    gains,
    reference,
    params: PlantParams | None = None,
    *,
    dt=TS,
    substeps: int = 2,
    duration: float | None = None,
    smoothing=0.0,
    integrator: str = "ros2",
    noise_std=None,
    key=None,
    unroll: int = 1,
    grad_guard: str = "reverse",
) -> SimResult:
    """Simulate the closed loop of ``controller`` with ``gains`` tracking ``reference``.

    Args:
        controller: ``"pid"``, ``"smc"``, ``"npid"`` or a :class:`Controller`.
        gains: The controller's gains pytree, e.g. ``pneujax.thesis_gains("pid", "yd1")``.
        reference: A registry name (``"yd1"``), a :class:`Reference`, or a pair
            ``(ref_samples (n, 4), y0)`` of arrays (what ``vmap`` over references batches).
        params: Plant parameters (default :class:`PlantParams`, the chapter-2 plant; the
            commands default to ``PlantParams.test_bed()``, ``--preset``); batched leaves
            under ``vmap``.
        dt: Sample time, s (the thesis' ``Ts = 1.5e-3``).
        substeps: Integrator steps per sample.
        duration: Length of the run, s (default: the reference's, 20 s); for an array pair, the
            samples are cut to ``round(duration/dt)``.
        smoothing: ≥ 0; 0 is the exact controller, > 0 the smooth surrogate for tuning.
        integrator: ``"ros2"`` or ``"rk4"``.
        noise_std: Optional extra measurement-noise standard deviations ``(σ_y, σ_p1, σ_p2)``
            in (m, Pa, Pa), white Gaussian per sample, added before the sensors' quantisation;
            needs ``key``. The plant's own sensor model (``params.y_quantum``,
            ``params.p_noise``, ``params.p_quantum``) always applies.
        key: ``jax.random`` key of all measurement noise: the pressure-sensor noise
            ``params.p_noise`` is drawn from it, ``noise_std`` from ``fold_in(key, 1)``. The
            same key gives the same run. **Without a key** the sensor noise of ``params`` is
            drawn from key 0 (:func:`pneujax.plant.default_key`): the run is still
            deterministic, and two calls without a key see the same noise. Pass different keys
            to see different noise realisations.
        unroll: ``lax.scan`` unroll factor (speed only).
        grad_guard: Derivative guard, as in :func:`rollout` (``"forward"`` for ``jax.jvp``).

    Returns:
        :class:`SimResult` (``rmse`` in m, ``rmse_mm`` in mm).

    Raises:
        ValueError: unknown controller / reference / integrator, gains of the wrong type, bad
            shapes, ``smoothing < 0``, ``dt <= 0``, or ``noise_std`` without ``key``.
    """
    get_controller(controller)
    check_integrator(integrator, substeps)
    check_guard(grad_guard)
    _check_values(smoothing, dt)
    params = PlantParams() if params is None else params
    if isinstance(reference, (str, Reference)):
        ref_samples, y0 = reference_arrays(reference, dt, duration)
    else:
        try:
            ref_samples, y0 = reference
        except (TypeError, ValueError):
            raise ValueError(
                "reference must be a name, a Reference or a pair (ref_samples, y0), got "
                f"{type(reference).__name__}"
            ) from None
        ref_samples = jnp.asarray(ref_samples)
        if duration is not None:
            ref_samples = ref_samples[: int(round(duration / dt))]
    meas_noise = None
    if noise_std is not None:
        if key is None:
            raise ValueError("noise_std needs a jax.random key")
        std = jnp.asarray(noise_std, dtype=ref_samples.dtype)
        if std.shape != (3,):
            raise ValueError(f"noise_std must be (σ_y, σ_p1, σ_p2), got shape {std.shape}")
        meas_noise = std * jax.random.normal(
            jax.random.fold_in(key, 1), (ref_samples.shape[0], 3), ref_samples.dtype
        )
    return rollout(
        controller,
        gains,
        ref_samples,
        y0,
        params,
        dt=dt,
        substeps=substeps,
        smoothing=smoothing,
        integrator=integrator,
        meas_noise=meas_noise,
        unroll=unroll,
        key=key,
        grad_guard=grad_guard,
    )
