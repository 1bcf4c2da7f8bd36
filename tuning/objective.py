"""The batched tuning objective: every (gain set, trajectory) simulation in one vmapped call.

A *member* is one gain set being optimised: per-trajectory members see one trajectory each
(like Tables 5.1–5.3), shared members see all of them. A *simulation* is one (member,
trajectory) pair. All simulations of all members and random starts run in **one** vmapped,
jit-compiled computation of the exact closed loop (:func:`pneujax.tracking_rmse`).

Member losses are normalised RMSEs, ``Σ_j w_j RMSE_j / RMSE_j(thesis)`` with ``w_j = 1`` for a
per-trajectory member and ``1/n_traj`` for a shared member (``docs/thesis_reading.md``, "Loss
normalisation": the plain mean is dominated by the ≈ 240 mm of unavoidable lag on y_d5).
Members are independent, so the gradient of the sum of member losses with respect to all gain
sets is each member's own gradient.

Gradient methods (``grad_method``):

* ``"reverse"`` (default): reverse mode through the scan with the scan body rematerialised
  (``jax.checkpoint``), so the backward pass stores one carry per sample instead of the
  intermediate arrays of the body. 3.8× (PID, SMC) and 2.7× (NPID) one forward run on the
  6-trajectory, 20 s problem (benchmarks/gradient_cost.py).
* ``"forward"``: forward-mode sensitivities, one tangent per tuned gain, all carried in the same
  scan as the values (``jax.jacfwd`` per simulation): no stored residuals at all. 3.5× for the
  PID (3 gains), but 7.9× for the SMC and 9.5× for the NPID (10 gains).

Compilation. Every jitted function is pure and cached at module level (``functools.lru_cache``)
on a hashable :class:`Spec` (controller, tuned fields, layout sizes, substeps, gradient method,
chatter weight, risk settings, ensemble axes): all arrays (references, initial positions,
plants, base gains, the thesis' normalisers) arrive as arguments (:attr:`Problem.data`), as in
:mod:`pneujax.grid`. Two problems with the same spec share the compiled programs, so a second
identical :func:`tuning.autotune` call in one process compiles nothing. Every forward run
(the search's exact evaluations, the thesis' normalisers and nominal caps, the report, the
validation pick and the held-out report) is rows of (gain set, trajectory) through one forward
metrics program per controller, which holds both the search's and the report's substep counts
(:func:`row_outputs`); the pick's and the report's plants are its data, fed in chunks of the
tuning ensemble's size (:class:`Evaluator`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pneujax import TS, programs, stack_references, tracking_rmse
from pneujax.controllers import (
    extension_of,
    get_controller,
    leaf_paths,
    reference_gains,
    replace_leaves,
)
from pneujax.params import PlantParams
from pneujax.references import get_reference

from .metrics import loss_terms
from .robust import check_risk, risk
from .space import GainSpace

GRAD_METHODS = ("reverse", "forward")


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which member and trajectory each simulation belongs to (static numpy data).

    The only place that knows how members are numbered: members are ``[per-trajectory × n_per
    (start-major), shared × n_shared]``, i.e. per-trajectory start ``r`` on trajectory ``j`` is
    member ``r·n_traj + j`` and shared start ``r`` is member ``n_per·n_traj + r``.

    Attributes:
        n_traj: Number of trajectories.
        n_per: Per-trajectory starts.
        n_shared: Shared starts.
        n_members: Number of gain sets optimised together.
        sim_member: Member index of each simulation, ``(S,)``.
        sim_traj: Trajectory index of each simulation, ``(S,)``.
        sim_weight: Weight of each simulation's normalised RMSE in its member's loss, ``(S,)``.
        member_traj: Trajectory of each per-trajectory member, −1 for a shared one, ``(M,)``.
        member_start: Start index ``r`` of each member (0: the thesis' gains), ``(M,)``.
    """

    n_traj: int
    n_per: int
    n_shared: int
    n_members: int
    sim_member: np.ndarray
    sim_traj: np.ndarray
    sim_weight: np.ndarray
    member_traj: np.ndarray
    member_start: np.ndarray

    def per_trajectory_members(self, j: int) -> np.ndarray:
        """Members (one per start) that tune trajectory ``j`` alone."""
        return np.flatnonzero(self.member_traj == j)

    def shared_members(self) -> np.ndarray:
        """Members that tune one gain set for all trajectories."""
        return np.arange(self.n_per * self.n_traj, self.n_members)

    def sims_of(self, member: int) -> np.ndarray:
        """Simulations of one member (one per trajectory it sees)."""
        return np.flatnonzero(self.sim_member == member)

    def member_loss(self, sim_rmse, norm_rmse):
        """Member losses ``(M,)``: ``Σ w_s RMSE_s / norm_rmse[traj_s]`` per member (jnp; numpy
        in, numpy out, with no JAX dispatch), from simulation RMSEs ``(S,)`` and a normalising
        RMSE per trajectory."""
        if isinstance(sim_rmse, np.ndarray) and isinstance(norm_rmse, np.ndarray):
            contrib = self.sim_weight * sim_rmse / norm_rmse[self.sim_traj]
            return np.bincount(self.sim_member, weights=contrib, minlength=self.n_members)
        contrib = jnp.asarray(self.sim_weight) * sim_rmse / norm_rmse[self.sim_traj]
        return jax.ops.segment_sum(contrib, jnp.asarray(self.sim_member), self.n_members)

    def best_summary(self, best) -> tuple[float, float]:
        """``(mean over trajectories of the best per-trajectory loss, best shared loss)`` from
        per-member losses (NaN where a mode is not tuned)."""
        best = np.asarray(best, dtype=float)
        per = np.nan
        if self.n_per:
            per = float(
                np.mean([best[self.per_trajectory_members(j)].min() for j in range(self.n_traj)])
            )
        shared = float(best[self.shared_members()].min()) if self.n_shared else np.nan
        return per, shared


def make_layout(n_traj: int, n_per: int, n_shared: int) -> Layout:
    """The :class:`Layout` of ``n_per`` per-trajectory and ``n_shared`` shared starts."""
    member, traj, weight = [], [], []
    for r in range(n_per):
        for j in range(n_traj):
            member.append(r * n_traj + j)
            traj.append(j)
            weight.append(1.0)
    base = n_per * n_traj
    for r in range(n_shared):
        for j in range(n_traj):
            member.append(base + r)
            traj.append(j)
            weight.append(1.0 / n_traj)
    member_traj = [j for _ in range(n_per) for j in range(n_traj)] + [-1] * n_shared
    member_start = [r for r in range(n_per) for _ in range(n_traj)] + list(range(n_shared))
    return Layout(
        n_traj,
        n_per,
        n_shared,
        base + n_shared,
        np.array(member, dtype=int),
        np.array(traj, dtype=int),
        np.array(weight),
        np.array(member_traj, dtype=int),
        np.array(member_start, dtype=int),
    )


DU_FLOOR = 1e-3
"""Floor of the thesis' chatter in the loss's normaliser, V: a thesis command that never changes
(0 V chatter) would divide by zero (``docs/thesis_reading.md``, "Loss normalisation")."""


def normalised_loss(rmse, du, rmse_thesis, du_thesis, weight: float):
    """The tuning loss of one simulation, written once for every caller (jnp; works on numpy):
    ``RMSE/RMSE_thesis + λ · Δu_RMS / max(Δu_RMS_thesis, DU_FLOOR)`` (RMSE (5.7) in m, Δu_RMS
    in V, :mod:`tuning.metrics`; λ = ``weight``, 0: the plain RMSE ratio)."""
    loss = rmse / rmse_thesis
    if weight > 0:
        xp = np if isinstance(du_thesis, np.ndarray) else jnp  # numpy stays numpy: no dispatch
        loss = loss + weight * du / xp.maximum(du_thesis, DU_FLOOR)
    return loss


def start_gains(controller, trajectory: str, run_duration: float | None = None):
    """The gains a tuning of ``controller`` on ``trajectory`` starts from:
    :func:`pneujax.controllers.reference_gains`, with a learned feedforward's span ``t_end`` set
    to the run length ``run_duration`` (s) when one is given: a spline over a longer span than
    the run would have coefficients that no sample sees (zero gradient, never tuned)."""
    gains = reference_gains(controller, trajectory)
    if run_duration is None or extension_of(controller) is None:
        return gains
    if "ff.t_end" not in leaf_paths(gains):
        return gains
    return replace_leaves(gains, {"ff.t_end": float(run_duration)})


@dataclasses.dataclass(frozen=True)
class Spec:
    """The static structure of a :class:`Problem`: the cache key of its compiled functions.

    Attributes:
        controller: Controller name.
        field_index: Leaf indices of the tuned leaves in the controller's gains pytree.
        n_traj, n_per, n_shared: Layout sizes (:func:`make_layout`).
        substeps: Integrator substeps per sample of the tuning loss.
        grad_method: ``"reverse"`` or ``"forward"``.
        dt: Sample time, s.
        chatter_weight: λ of :func:`normalised_loss`.
        risk: ``(measure, alpha, temperature)`` over an ensemble, or None (one plant).
        uncertain: The ensemble's batched plant fields (vmap axis 0), or None (one plant).
        replicated: ``out_shardings`` of every jitted call (a sharded ensemble), or None.
        front: The simulation's RMSE is ``(1 − w)·RMSE_nominal + w·risk``, plus the
            constraint penalty of :func:`constrained_rmse` (a point of the robust front,
            :mod:`tuning.front`); ``w``, ``μ``, the caps and the nominal plant are data (the
            plants slot of :attr:`Problem.data` is :class:`FrontData`), so every weight and
            constraint shares one program.
        shapes: Shape of each tuned leaf, or None (a plain space: scalar log leaves).
        factors: Per tuned leaf, ``s`` of ``value = s·θ`` (linear leaf) or 0.0 (log leaf,
            ``value = exp(θ)``), or None (a plain space); :class:`tuning.space.GainSpace`.
        metric_substeps: The substep counts the forward metrics program holds (sorted; the
            count a call runs is data, :func:`row_outputs`): a search's and its report's, so
            that one program serves both; ``()``: the count of each call alone. Not part of
            the spec's equality (the gradient programs do not depend on it): it keys the
            forward metrics program beside the spec (:func:`_rows_fn`).
    """

    controller: str
    field_index: tuple
    n_traj: int
    n_per: int
    n_shared: int
    substeps: int
    grad_method: str
    dt: float
    chatter_weight: float
    risk: tuple | None
    uncertain: tuple | None
    replicated: object = None
    front: bool = False
    shapes: tuple | None = None
    factors: tuple | None = None
    metric_substeps: tuple = dataclasses.field(default=(), compare=False)

    @property
    def layout(self) -> Layout:
        return _layout(self.n_traj, self.n_per, self.n_shared)


@lru_cache(maxsize=64)
def _layout(n_traj: int, n_per: int, n_shared: int) -> Layout:
    return make_layout(n_traj, n_per, n_shared)


_REPORT_SECONDS: dict = {}
"""Measured wall seconds of a report evaluation per (spec, substeps, shape)."""


def _jit(spec: Spec, fn, name: str):
    """``fn`` as the recorded program ``tuning.<name>[<controller>]``
    (:func:`pneujax.programs.jit`), with replicated outputs when the ensemble is sharded."""
    name = f"tuning.{name}[{spec.controller}]"
    if spec.replicated is None:
        return programs.jit(fn, name=name)
    return programs.jit(fn, name=name, out_shardings=spec.replicated)


class FrontData(NamedTuple):
    """The plants slot of a front problem's :attr:`Problem.data` (all data, none static).

    Attributes:
        ensemble: The ensemble's plants (batched fields, :class:`tuning.robust.Ensemble`).
        nominal: The nominal plant.
        weight: ``w`` of ``(1 − w)·RMSE_nominal + w·risk``, ``()``.
        constraint_weight: ``μ`` of the constraint penalty, ``()`` (0: none).
        limits: Per trajectory ``(RMSE_ref m, RMSE cap m, Δu_RMS cap V)``, ``(T, 3)``
            (:func:`constrained_rmse`; caps ``inf`` when ``μ = 0``).
    """

    ensemble: object
    nominal: object
    weight: object
    constraint_weight: object
    limits: object


def constraint_excess(rmse_nominal, du_nominal, rmse_cap, du_cap):
    """``relu(RMSE_nom/RMSE_cap − 1) + relu(Δu_nom/Δu_cap − 1)``: the relative excess of the
    nominal plant's RMSE (m) and chatter (Δu RMS, V) over their caps; exactly 0 inside the caps
    (jnp; works on numpy too)."""
    over_r = rmse_nominal / rmse_cap - 1.0
    over_du = du_nominal / du_cap - 1.0
    return jnp.where(over_r > 0, over_r, 0.0) + jnp.where(over_du > 0, over_du, 0.0)


def constrained_rmse(rmse_mix, rmse_nominal, du_nominal, limits, constraint_weight):
    """A front simulation's RMSE-equivalent (m), with the nominal constraints as an exact
    penalty:

        r = RMSE_mix + μ · RMSE_ref · (relu(RMSE_nom/RMSE_cap − 1) + relu(Δu_nom/Δu_cap − 1))

    ``RMSE_mix = (1 − w)·RMSE_nominal + w·risk``; ``limits = (RMSE_ref, RMSE_cap, Δu_cap)``
    with ``RMSE_ref`` the thesis' gains' ``RMSE_mix``, so that the normalised loss
    (:func:`normalised_loss`) is ``RMSE_mix/RMSE_mix(thesis) + μ·excess`` (+ the chatter
    term): the risk ratio the search minimises plus ``μ`` times the relative excess of the
    nominal plant's RMSE and Δu RMS over their caps (:func:`constraint_excess`). For ``μ``
    above the constraints' Lagrange multipliers the penalty is exact: the constrained optimum
    minimises it. ``μ = 0`` is the plain front."""
    ref, cap_r, cap_du = limits[..., 0], limits[..., 1], limits[..., 2]
    excess = constraint_excess(rmse_nominal, du_nominal, cap_r, cap_du)
    return rmse_mix + constraint_weight * ref * excess


def constraint_limits(rmse_ref, rmse_nominal, du_nominal, margin: float) -> np.ndarray:
    """``limits`` of :func:`constrained_rmse` ``(T, 3)`` from the thesis' gains' numbers per
    trajectory: ``RMSE_ref`` (m), and caps ``(1 − margin)·RMSE_nom`` (m) and ``(1 − margin)·
    max(Δu_nom, CHATTER_FLOOR)`` (V), the rule of :func:`tuning.front.pick`: a point the
    search keeps inside the caps can pass the pick. ``margin`` in ``[0, 1)`` keeps the search
    that much inside: it tunes a shorter run at fewer substeps than the pick judges."""
    from .front import CHATTER_FLOOR

    keep = 1.0 - float(margin)
    cap_du = keep * np.maximum(np.asarray(du_nominal, float), CHATTER_FLOOR)
    return np.stack(
        [np.asarray(rmse_ref, float), keep * np.asarray(rmse_nominal, float), cap_du], axis=-1
    )


# -- traceable pieces: pure functions of (spec, arrays) --------------------------------------
# data = (refs (T, n, 4), y0 (T,), plants, base gains (T,), rmse_thesis (T,), du_thesis (T,),
#         n_valid () [optional: the samples counted, None: all])


def _gains_at(spec: Spec, base, theta, traj):
    """Full gains: the base gains of trajectory index ``traj`` with the tuned leaves set from
    ``θ`` (``(..., P)``, matching ``traj``'s shape): ``exp(θ)`` for log leaves, ``s·θ`` for
    linear ones, each leaf's entries reshaped to its shape (:mod:`tuning.space`)."""
    leaves, treedef = jax.tree_util.tree_flatten(jax.tree_util.tree_map(lambda b: b[traj], base))
    if spec.shapes is None:  # a plain space: scalar log-gains
        values = jnp.exp(theta)
        for k, i in enumerate(spec.field_index):
            leaves[i] = values[..., k]
        return jax.tree_util.tree_unflatten(treedef, leaves)
    o = 0
    for i, shape, factor in zip(spec.field_index, spec.shapes, spec.factors, strict=True):
        n = math.prod(shape)
        seg = theta[..., o : o + n]
        value = jnp.exp(seg) if factor == 0.0 else seg * factor
        leaves[i] = value.reshape(value.shape[:-1] + tuple(shape))
        o += n
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _n_valid(data):
    """Samples counted per run (:attr:`Problem.metrics_data`'s 7th entry), or None (all)."""
    return data[6] if len(data) > 6 else None


def _one(spec: Spec, plants, gains, ref, y0, smoothing, substeps, chatter, grad_guard="reverse",
         traj=0, n_valid=None, full=False):  # fmt: skip
    """``(RMSE m, Δu_RMS V)`` of one simulation (Δu 0 unless ``chatter``); on an ensemble, the
    risk of the RMSEs over its plants and their mean chatter; on a front, the RMSE-equivalent
    of :func:`constrained_rmse` (``traj``: the simulation's trajectory index, for its limits).
    ``grad_guard``: the loop's derivative guard (:mod:`pneujax._guard`), ``"forward"`` under
    ``jax.jacfwd``. ``full``: the six fields of :class:`RowOutputs` instead (one row's)."""

    def run(params, chatter=chatter):
        if chatter:
            return loss_terms(
                spec.controller, gains, ref, y0, params, spec.dt, substeps, smoothing, grad_guard,
                n_valid,
            )  # fmt: skip
        r = tracking_rmse(
            spec.controller, gains, ref, y0, params, spec.dt, substeps, smoothing,
            grad_guard=grad_guard, n_valid=n_valid,
        )  # fmt: skip
        return r, jnp.zeros_like(r)

    if spec.uncertain is None:
        r, du = run(plants)
        return (r, du, r[None], du[None], r, du) if full else (r, du)
    front = spec.front and isinstance(plants, FrontData)  # else: the plain risk over plants
    if front:  # (1 − w)·nominal + w·risk (tuning.front), w, μ traced: one program
        plants, nominal, w, mu, limits = plants
    axes = PlantParams.axes(None, **{f: 0 for f in spec.uncertain})
    r, du = jax.vmap(run, in_axes=(axes,))(plants)
    measure, alpha, temperature = spec.risk
    r_risk, du_mean = risk(r, measure, alpha, temperature), jnp.mean(du)
    if front:
        r_nom, du_nom = run(nominal, chatter=True)
        # w = 1 is the plain risk exactly, whatever the nominal run gives
        mix = jnp.where(w == 1.0, r_risk, (1.0 - w) * r_nom + w * r_risk)
        value = constrained_rmse(mix, r_nom, du_nom, limits[traj], mu)
        return (value, du_mean, r, du, r_nom, du_nom) if full else (value, du_mean)
    if full:
        nan = jnp.full_like(r_risk, jnp.nan)
        return r_risk, du_mean, r, du, nan, nan
    return r_risk, du_mean


def _runs(spec: Spec, data, gains, traj, smoothing):
    """``(RMSE (B,), Δu_RMS (B,))`` of a batch of gains, each on trajectory ``traj[i]``, at the
    tuning's substeps (chatter computed only when it is penalised)."""
    refs, y0, plants = data[:3]

    n_valid = _n_valid(data)

    def one(g, ref, y, t):
        return _one(spec, plants, g, ref, y, smoothing, spec.substeps, spec.chatter_weight > 0,
                    traj=t, n_valid=n_valid)  # fmt: skip

    return jax.vmap(one)(gains, refs[traj], y0[traj], jnp.asarray(traj))


def _sim_metrics(spec: Spec, theta, smoothing, data):
    lay = spec.layout
    gains = _gains_at(spec, data[3], theta[lay.sim_member], lay.sim_traj)
    return _runs(spec, data, gains, lay.sim_traj, smoothing)


def _member_loss(spec: Spec, data, sim_rmse, sim_du):
    lay = spec.layout
    t = lay.sim_traj
    loss = normalised_loss(sim_rmse, sim_du, data[4][t], data[5][t], spec.chatter_weight)
    return lay.member_loss(loss, jnp.ones(lay.n_traj))


def _loss_and_grad(spec: Spec, theta, smoothing, data):
    """``(member_loss (M,), grad (M, P), sim_rmse (S,))`` at log-gains ``theta``."""
    refs, y0, plants, base, rmse_thesis, du_thesis = data[:6]
    n_valid = _n_valid(data)
    lay = spec.layout
    if spec.grad_method == "reverse":

        def total(th):
            r, du = _sim_metrics(spec, th, smoothing, data)
            return jnp.sum(_member_loss(spec, data, r, du)), (r, du)

        (_, (r, du)), g = jax.value_and_grad(total, has_aux=True)(theta)
        return _member_loss(spec, data, r, du), g, r

    # Forward mode: per simulation, the Jacobian of its loss w.r.t. its member's P gains.
    def sim_fn(th_s, s_idx):
        j = jnp.asarray(lay.sim_traj)[s_idx]
        r, du = _one(
            spec, plants, _gains_at(spec, base, th_s, j), refs[j], y0[j], smoothing,
            spec.substeps, spec.chatter_weight > 0, grad_guard="forward", traj=j, n_valid=n_valid,
        )  # fmt: skip
        loss = normalised_loss(r, du, rmse_thesis[j], du_thesis[j], spec.chatter_weight)
        return loss, (r, du)

    th_sim = theta[lay.sim_member]
    jac, (r, du) = jax.vmap(jax.jacfwd(sim_fn, has_aux=True))(th_sim, jnp.arange(th_sim.shape[0]))
    g = jax.ops.segment_sum(
        jac * jnp.asarray(lay.sim_weight)[:, None], jnp.asarray(lay.sim_member), lay.n_members
    )
    return _member_loss(spec, data, r, du), g, r


def _exact_batch(spec: Spec, plants, gains, refs, y0, substeps: int, traj, n_valid=None):
    """Exact :class:`RowOutputs` of gains ``(B,)`` on references ``(B,)`` of trajectory indices
    ``traj`` ``(B,)`` (the first ``n_valid`` samples, None: all)."""

    def one(g, ref, y, t):
        return _one(spec, plants, g, ref, y, 0.0, substeps, True, traj=t, n_valid=n_valid,
                    full=True)  # fmt: skip

    return RowOutputs(*jax.vmap(one)(gains, refs, y0, jnp.asarray(traj)))


class RowOutputs(NamedTuple):
    """What the forward metrics program gives per row (:func:`row_outputs`): m and V.

    Attributes:
        rmse: The row's RMSE as the search sees it ``(B,)``: the plain run's, the risk over the
            ensemble, or a front's RMSE-equivalent (:func:`constrained_rmse`).
        du: Its Δu_RMS ``(B,)`` (the ensemble's mean).
        plant_rmse: RMSE on each plant of the ensemble slot ``(B, E)`` (the one plant: ``E =
            1``).
        plant_du: Δu_RMS on each of those plants ``(B, E)``.
        nominal_rmse: RMSE on a front's nominal plant ``(B,)`` (the one plant without an
            ensemble; NaN for a plain risk problem).
        nominal_du: Δu_RMS on it ``(B,)``.
    """

    rmse: object
    du: object
    plant_rmse: object
    plant_du: object
    nominal_rmse: object
    nominal_du: object


ROWS = 24
"""Rows (gain set, trajectory) per call of the forward metrics program (:func:`_rows_fn`): every
exact evaluation (a CMA-ES population, the gradient's exact checks, the reseed's cross
evaluation, the thesis' normalisers and their nominal numbers, the report, the validation pick
and the held-out report) goes through it in chunks of this many rows, the last chunk padded,
so that it is one compiled program per controller (for the search's and the report's substep
counts: :attr:`Spec.metric_substeps`), whatever the batch."""


def core_spec(spec: Spec) -> Spec:
    """``spec`` without what only the layout-bound programs need (layout sizes, chatter weight,
    the search's own substeps and gradient method): the key of the forward metrics program."""
    return dataclasses.replace(
        spec, n_per=0, n_shared=0, chatter_weight=0.0, substeps=0, grad_method="reverse"
    )


@lru_cache(maxsize=64)
def _rows_fn(spec: Spec, counts: tuple):
    """Jitted ``(theta (B, P), traj (B,), thesis (B,) bool, given (B,) bool, gains (B,), data,
    which ()) -> RowOutputs``: the exact run of each row's gains on its trajectory at
    ``counts[which]`` integrator substeps. A row's gains are its trajectory's base gains with
    the tuned leaves set from ``theta``; ``thesis``: the base gains themselves; ``given``: the
    row of ``gains`` (a gains pytree with leading axis ``B``), as they are (``theta`` ignored
    in both).

    ``counts`` (static, sorted) are the substep counts the program holds: with two (a
    search's and its report's), ``which`` is an unbatched ``lax.switch`` index, so one program
    serves both (its outputs are each count's own program's, bit for bit:
    benchmarks/metrics_substeps.py, tests/test_programs.py); with one, ``which`` is unused."""

    def rows(theta, traj, thesis, given, gains, data, which):
        def where(mask, a, b):
            return jax.tree_util.tree_map(
                lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (y.ndim - 1)), x, y),
                a, b,
            )  # fmt: skip

        base = jax.tree_util.tree_map(lambda b: b[traj], data[3])
        tuned = _gains_at(spec, data[3], theta, traj)
        run = where(given, gains, where(thesis, base, tuned))

        def at(substeps):
            return _exact_batch(spec, data[2], run, data[0][traj], data[1][traj], substeps,
                                traj, _n_valid(data))  # fmt: skip

        if len(counts) == 1:
            return at(counts[0])
        return jax.lax.switch(which, [partial(at, n) for n in counts])

    return _jit(spec, rows, "metrics")


def metric_counts(spec: Spec, substeps: int) -> tuple:
    """``(counts, which)``: the substep counts of the forward metrics program a call at
    ``substeps`` runs through (:attr:`Spec.metric_substeps` when they hold it, else that count
    alone) and the index of ``substeps`` among them."""
    substeps = int(substeps)
    counts = tuple(spec.metric_substeps)
    if substeps not in counts:
        counts = (substeps,)
    return counts, counts.index(substeps)


def _stack_gains(rows, like):
    """Gains pytrees ``rows`` (a list) stacked leaf by leaf ``(B, ...)``, each leaf in the dtype
    of ``like``'s (the base gains ``(T, ...)``), so that every call has the same key."""
    return jax.tree_util.tree_map(
        lambda b, *xs: np.asarray(xs, dtype=b.dtype).reshape((len(xs),) + tuple(b.shape[1:])),
        like, *rows,
    )  # fmt: skip


def row_outputs(spec: Spec, data, theta, traj, substeps: int, thesis=None,
                gains=None) -> RowOutputs:  # fmt: skip
    """:class:`RowOutputs` (numpy) of rows ``(theta[i], traj[i])`` through the forward metrics
    program in chunks of :data:`ROWS` (all dispatched before the first is read);
    ``thesis[i]`` True: the trajectory's base gains instead of ``theta[i]``; ``gains``: a list
    of gains pytrees, one per row, run as they are (``theta`` may then be None)."""
    traj = np.asarray(traj, dtype=np.int32)
    n = traj.shape[0]
    base = data[3]
    given = gains is not None
    if theta is None:
        theta = np.zeros((n, _n_theta(spec)))
    theta = np.asarray(theta, float)
    if theta.shape[0] != n:
        raise ValueError(f"theta has {theta.shape[0]} rows for {n} trajectory indices")
    if given and len(gains) != n:
        raise ValueError(f"{len(gains)} gain sets for {n} trajectory indices")
    thesis = np.zeros(n, bool) if thesis is None else np.asarray(thesis, bool)
    flag = np.full(n, given)
    counts, which = metric_counts(spec, substeps)
    fn = _rows_fn(core_spec(spec), counts)
    which = np.int32(which)
    pending = []
    for start in range(0, n, ROWS):
        idx = np.minimum(np.arange(start, start + ROWS), n - 1)
        if given:
            rows = _stack_gains([gains[i] for i in idx], base)
        else:  # unused: zeros of the rows' shapes
            rows = jax.tree_util.tree_map(
                lambda b: np.zeros((ROWS,) + tuple(b.shape[1:]), b.dtype), base
            )
        pending.append(fn(theta[idx], traj[idx], thesis[idx], flag[idx], rows, data, which))
    parts = [[np.asarray(x) for x in out] for out in pending]
    return RowOutputs(*(np.concatenate([p[k] for p in parts])[:n] for k in range(6)))


def _n_theta(spec: Spec) -> int:
    """``P``, the length of a θ row of ``spec``."""
    if spec.shapes is None:
        return len(spec.field_index)
    return sum(math.prod(s) for s in spec.shapes)


def row_metrics(spec: Spec, data, theta, traj, substeps: int, thesis=None):
    """``(RMSE (B,) m, Δu_RMS (B,) V)`` (numpy) of rows ``(theta[i], traj[i])`` through the
    forward metrics program (:func:`row_outputs`: the rows' :attr:`RowOutputs.rmse` and
    :attr:`RowOutputs.du`); ``thesis[i]`` True: the trajectory's base gains instead of
    ``theta[i]``."""
    out = row_outputs(spec, data, theta, traj, substeps, thesis)
    return out.rmse, out.du


@dataclasses.dataclass(frozen=True)
class Evaluator:
    """Gain sets judged on a plant table (a nominal plant and an ensemble of any size) through a
    search's forward metrics program: the validation pick (:mod:`tuning.front`) and the held-out
    report (:func:`tuning.robust.heldout_table`) reuse the program that ran the search's exact
    evaluations, with their plants as data in chunks of the search ensemble's size (the last
    chunk padded by repeating a plant), instead of programs of their own.

    Attributes:
        spec: The search's :class:`Spec` (its :func:`core_spec` keys the program); its
            ``uncertain`` fields are replaced by the evaluated ensemble's.
        trajectories: The trajectory names rows index (the search's, in order: the
            references' shape is part of the program's key).
        n_plants: Plants per call (the search ensemble's size), or None: the evaluated
            ensemble's own size.
    """

    spec: Spec
    trajectories: tuple
    n_plants: int | None = None

    def plant_metrics(self, gains: list, traj, ensemble, nominal, substeps: int,
                      duration: float | None = None):  # fmt: skip
        """``(RMSE (B, 1 + n) m, Δu_RMS (B, 1 + n) V)`` (numpy) of gain sets ``gains[i]`` (full
        gains pytrees) on trajectory index ``traj[i]``, over ``duration`` s (None: the
        trajectories' own), at ``substeps``: column 0 on ``nominal``
        (:class:`~pneujax.params.PlantParams`), column ``1 + e`` on plant ``e`` of ``ensemble``
        (:class:`tuning.robust.Ensemble`; its plants must be readable on this host)."""
        traj = np.asarray(traj, dtype=np.int32)
        n_rows, n = traj.shape[0], ensemble.n
        spec = dataclasses.replace(
            self.spec, uncertain=tuple(sorted(ensemble.factors)), replicated=None, front=True
        )
        if spec.risk is None:  # any measure: the rows' risk values are not read
            spec = dataclasses.replace(spec, risk=("mean", 0.0, 0.1))
        per_call = self.n_plants or n
        refs, y0 = stack_references(self.trajectories, spec.dt, duration)
        n_t = len(self.trajectories)
        base = jax.tree_util.tree_map(
            lambda *xs: np.asarray(xs),
            *(start_gains(spec.controller, t) for t in self.trajectories),
        )
        ones = np.ones(n_t)
        free = np.tile(np.array([1.0, np.inf, np.inf]), (n_t, 1))
        n_valid = np.asarray(refs.shape[1], np.int32)
        rmse = np.empty((n_rows, 1 + n))
        du = np.empty((n_rows, 1 + n))
        for start in range(0, n, per_call):
            idx = np.minimum(np.arange(start, start + per_call), n - 1)
            chunk = jax.tree_util.tree_map(
                lambda ax, leaf, idx=idx: leaf if ax is None else np.asarray(leaf)[idx],
                ensemble.axes, ensemble.params, is_leaf=lambda x: x is None,
            )  # fmt: skip
            plants = FrontData(chunk, nominal, np.float64(1.0), np.float64(0.0), free)
            data = (refs, y0, plants, base, ones, ones, n_valid)
            out = row_outputs(spec, data, None, traj, substeps, gains=gains)
            keep = min(per_call, n - start)
            rmse[:, 1 + start : 1 + start + keep] = out.plant_rmse[:, :keep]
            du[:, 1 + start : 1 + start + keep] = out.plant_du[:, :keep]
            if start == 0:
                rmse[:, 0], du[:, 0] = out.nominal_rmse, out.nominal_du
        return rmse, du


def search_evaluator(controller: str, trajectories, config, fields=None) -> Evaluator:
    """The :class:`Evaluator` of a search of ``controller`` on ``trajectories`` under
    :class:`tuning.autotune.TuneConfig` ``config`` tuning ``fields`` (None: the controller's
    tunable ones): the key its forward metrics program was built with (a robust search's),
    in chunks of its ensemble's size."""
    from .space import make_space

    trajectories = tuple(trajectories)
    space = make_space(controller, trajectories, config.band, fields)
    ctrl = get_controller(space.controller)
    spec = Spec(
        ctrl.name,
        tuple(ctrl.gain_names.index(f) for f in space.fields),
        len(trajectories),
        0,
        0,
        0,
        "reverse",
        float(TS),
        0.0,
        (config.risk, float(config.cvar_alpha), float(config.risk_temperature)),
        None,
        None,
        True,
        None if space.plain else tuple(space.shapes),
        None if space.plain else space.factors,
        _counts(config.substeps, config.report_substeps),
    )
    return Evaluator(core_spec(spec), trajectories, int(config.ensemble) or None)


def _counts(*substeps) -> tuple:
    """:attr:`Spec.metric_substeps` of a search at these substep counts (None: none)."""
    return tuple(sorted({int(n) for n in substeps if n is not None}))


# -- the compiled functions, one per spec (and substep count) --------------------------------


@lru_cache(maxsize=64)
def value_and_grad_fn(spec: Spec):
    """Jitted ``(theta, smoothing, data) -> (loss (M,), grad (M, P), rmse (S,))``."""
    return _jit(spec, partial(_loss_and_grad, spec), "value_and_grad")


class Problem:
    """Everything static about one tuning problem, and its evaluations.

    Args:
        space: The tuned fields and their box.
        trajectories: Trajectory names.
        layout: Member/simulation layout (:func:`make_layout`).
        params: Plant parameters (nominal by default).
        duration: Run length of the tuning loss, s (default: each reference's own, 20 s for
            the thesis' six).
        substeps: Integrator substeps per sample.
        grad_method: ``"reverse"`` or ``"forward"``.
        chatter_weight: Weight ``λ`` of the chatter penalty (>= 0; :func:`normalised_loss`).
            0 (no penalty) runs the cheaper RMSE-only scan.
        ensemble: Optional :class:`tuning.robust.Ensemble`: every simulation then runs on all
            its plants (vmapped) and its RMSE is the ``risk_measure`` over them (chatter: the
            mean); the thesis' normalising RMSE is the same risk of the thesis' gains. Every
            RMSE this problem reports is then that risk RMSE.
        risk_measure, alpha, temperature: :func:`tuning.robust.risk`'s arguments.
        report_duration: Run length of :meth:`report_metrics`, s (default: ``duration``): the
            tuning loss may use the first part of each run only, every reported number uses
            the whole run.
        front_weight: ``w`` in ``[0, 1]`` (needs an ensemble): every simulation's RMSE is then
            ``(1 − w)·RMSE on params + w·risk over the ensemble`` (m), a point of the robust
            front (:mod:`tuning.front`), normalised by the same mix of the thesis' gains. 1
            (the default) is the plain risk; every ``w < 1`` shares one compiled program.
        constraint_weight: ``μ >= 0`` (needs an ensemble): the nominal constraints of
            :func:`constrained_rmse` as an exact penalty, ``RMSE_mix/RMSE_mix(thesis) +
            μ·(relu(RMSE_nom/RMSE_cap − 1) + relu(Δu_nom/Δu_cap − 1))`` per simulation, the
            caps the thesis' gains' nominal RMSE and ``max(Δu RMS, CHATTER_FLOOR)``
            (:func:`constraint_limits`) over this problem's run. 0 (the default): no
            constraint. A front problem (``w < 1`` or ``μ > 0``) has ``w``, ``μ`` and the caps
            as data: every weight and constraint shares one compiled program.
        constraint_margin: Caps at ``1 − margin`` of the thesis' numbers, in ``[0, 1)``.
        report_substeps: The substep count the results will be reported at (None: only
            ``substeps`` known): the forward metrics program then holds both counts, one
            program for the search's exact evaluations and the report
            (:attr:`Spec.metric_substeps`); another count still works, through a program of
            its own.

    Compilation: the jitted functions are the module's cached ones for :attr:`spec`; every
    array is in :attr:`data` (module docstring).

    Devices. A sharded ensemble (:attr:`tuning.robust.Ensemble.mesh`, over every process's
    devices in a ``jax.distributed`` run) is an argument of every jitted call (JAX refuses to
    close over an array on another process's devices), and the outputs are fully replicated on
    that mesh: every process reads the same losses, gradients and RMSEs, so host-side decisions
    (best updates, reseeding, CMA-ES) agree.
    """

    def __init__(
        self,
        space: GainSpace,
        trajectories,
        layout: Layout,
        params: PlantParams | None = None,
        duration: float | None = None,
        substeps: int = 2,
        grad_method: str = "reverse",
        dt: float = TS,
        chatter_weight: float = 0.0,
        ensemble=None,
        risk_measure: str = "cvar",
        alpha: float = 0.75,
        temperature: float = 0.1,
        report_duration: float | None = None,
        front_weight: float = 1.0,
        constraint_weight: float = 0.0,
        constraint_margin: float = 0.0,
        report_substeps: int | None = None,
    ):
        if not (np.isfinite(front_weight) and 0.0 <= front_weight <= 1.0):
            raise ValueError(f"front_weight must be in [0, 1], got {front_weight!r}")
        if not (np.isfinite(constraint_weight) and constraint_weight >= 0):
            raise ValueError(
                f"constraint_weight must be a finite number >= 0, got {constraint_weight!r}"
            )
        if not (np.isfinite(constraint_margin) and 0.0 <= constraint_margin < 1.0):
            raise ValueError(f"constraint_margin must be in [0, 1), got {constraint_margin!r}")
        front = front_weight < 1.0 or constraint_weight > 0
        if front and ensemble is None:
            what = (
                f"front_weight {front_weight} < 1"
                if front_weight < 1.0
                else f"constraint_weight {constraint_weight} > 0"
            )
            raise ValueError(f"{what} needs an ensemble")
        if not (np.isfinite(chatter_weight) and chatter_weight >= 0):
            raise ValueError(f"chatter_weight must be a finite number >= 0, got {chatter_weight!r}")
        if grad_method not in GRAD_METHODS:
            raise ValueError(f"unknown grad_method {grad_method!r}; valid: {list(GRAD_METHODS)}")
        if ensemble is not None:
            check_risk(risk_measure, alpha, temperature)
        # Every robust problem is a front problem (w = 1, μ = 0: the plain risk, exactly): w, μ
        # and the caps are data, so the plain and the constrained searches share programs.
        front = ensemble is not None
        self.space = space
        self.ctrl = get_controller(space.controller)
        self.trajectories = tuple(trajectories)
        self.layout = layout
        self.params = PlantParams() if params is None else params
        self.chatter_weight = float(chatter_weight)
        self.substeps, self.grad_method, self.dt = substeps, grad_method, dt
        self.ensemble = ensemble
        self.spec = Spec(
            self.ctrl.name,
            tuple(self.ctrl.gain_names.index(f) for f in space.fields),
            layout.n_traj,
            layout.n_per,
            layout.n_shared,
            int(substeps),
            grad_method,
            float(dt),
            self.chatter_weight,
            None if ensemble is None else (risk_measure, float(alpha), float(temperature)),
            None if ensemble is None else tuple(sorted(ensemble.factors)),
            None if ensemble is None else ensemble.replicated,
            front,
            None if space.plain else tuple(space.shapes),
            None if space.plain else space.factors,
            _counts(substeps, report_substeps),
        )
        self.replicated = self.spec.replicated
        self.front_weight = float(front_weight)
        self.constraint_weight = float(constraint_weight)
        self.constraint_margin = float(constraint_margin)
        plants = self.params if ensemble is None else ensemble.params
        n_t = len(self.trajectories)
        if front:  # the thesis' own numbers first: no constraint (μ = 0, no caps)
            free = np.tile(np.array([1.0, np.inf, np.inf]), (n_t, 1))
            plants = FrontData(plants, self.params, np.float64(front_weight), np.float64(0), free)
        # Thesis gains of each trajectory: the non-tuned fields of every simulation come from
        # them, and the normalisation of the loss is the thesis' RMSE.
        run = report_duration if report_duration is not None else duration
        self.base_gains = tuple(start_gains(self.ctrl.name, t, run) for t in self.trajectories)
        """The start (thesis) gains of each trajectory, as simulated (:func:`start_gains`)."""
        base = jax.tree_util.tree_map(lambda *xs: np.asarray(xs), *self.base_gains)
        # One run length per trajectory set for the forward metrics program: a tuned prefix
        # shorter than the report's run is data (the samples counted, n_valid), so the exact
        # evaluations of a search of any length and the report share the arrays' shapes and
        # hence the program. The gradient program keeps arrays of the tuned length: with the
        # run length as data its value_and_grad costs 1.8-2.0x the plain run through one
        # lax.cond per sample and 1.4-1.8x through 20 chunks (CPU seconds,
        # benchmarks/prefix_cost.py --cpu-time), and a layout common to both jobs would double
        # the constrained job's simulations: the two jobs' steps programs stay apart.
        refs, y0 = stack_references(self.trajectories, dt, duration)
        r_refs, m_refs = refs, refs
        n_valid = np.asarray(refs.shape[1], np.int32)
        if report_duration is not None and report_duration != duration:
            r_refs = stack_references(self.trajectories, dt, report_duration)[0]
            if r_refs.shape[1] > refs.shape[1]:  # the tuned prefix of the report's run
                m_refs = r_refs
        n_whole = np.asarray(r_refs.shape[1], np.int32)
        ones = np.ones(n_t)
        # The thesis' rows do not depend on the layout (the metrics program's key does not):
        # their normalisers, and on a front their nominal numbers (the caps' source), in one go.
        thesis = row_outputs(
            self.spec, self._place((m_refs, y0, plants, base, ones, ones, n_valid)),
            np.zeros((n_t, space.size)), np.arange(n_t), int(substeps), np.ones(n_t, bool),
        )  # fmt: skip
        self.thesis_rmse, self.thesis_chatter = thesis.rmse, thesis.du
        if not np.all(np.isfinite(self.thesis_rmse)):
            bad = [
                t
                for t, r in zip(self.trajectories, self.thesis_rmse, strict=True)
                if not np.isfinite(r)
            ]
            raise ValueError(f"the thesis gains give a non-finite RMSE on {bad}")
        self.limits = None
        """Constrained problems: :func:`constraint_limits` ``(T, 3)`` (RMSE_ref m, RMSE cap m,
        Δu_RMS cap V per trajectory), else None."""
        if front and constraint_weight > 0:
            self.limits = constraint_limits(
                self.thesis_rmse, thesis.nominal_rmse, thesis.nominal_du, constraint_margin
            )
            plants = plants._replace(constraint_weight=np.float64(constraint_weight),
                                     limits=self.limits)  # fmt: skip
        norm = (self.thesis_rmse, self.thesis_chatter)
        self.data = self._place((refs, y0, plants, base, *norm))
        """``(refs (T, n, 4), y0 (T,), plants, base gains (T,), rmse_thesis (T,), du_thesis
        (T,))`` over the tuned run: the argument of the gradient program."""
        self.metrics_data = self._place((m_refs, y0, plants, base, *norm, n_valid))
        """:attr:`data` as the forward metrics program takes it: over the report's run when that
        is longer, with ``n_valid ()`` (the tuned run's samples, counted) appended."""
        self.report_data = self._place((r_refs, y0, plants, base, *norm, n_whole))
        """:attr:`data` over the report's run length (every sample counted)."""

    @classmethod
    def from_config(cls, space, trajectories, layout, config, params=None, ensemble=None):
        """The problem a :class:`tuning.autotune.TuneConfig` describes (the one place that
        reads its fields): tuning run length ``tune_duration`` (or ``duration``), reports over
        the whole run, ``substeps``, ``grad_method``, ``chatter_weight``, the risk settings
        (``risk``, ``cvar_alpha``, ``risk_temperature``) over ``ensemble``, and the front's
        ``front_weight``, ``constraint_weight`` and ``constraint_margin``.

        Raises:
            ValueError: ``tune_duration`` with trajectories of different lengths and no
                ``duration``.
        """
        trajectories = tuple(trajectories)
        tune, report = config.duration, None  # None: the tuning loss sees the whole run
        if config.tune_duration is not None:
            report = config.duration
            if report is None:
                own = {get_reference(t).duration for t in trajectories}
                if len(own) != 1:
                    raise ValueError(
                        f"trajectories have different durations {sorted(own)}; pass duration"
                    )
                report = own.pop()
            if config.tune_duration < report:
                tune = config.tune_duration
            else:  # the search sees the whole run
                report = None
        return cls(
            space,
            trajectories,
            layout,
            params,
            tune,
            config.substeps,
            config.grad_method,
            chatter_weight=config.chatter_weight,
            ensemble=ensemble,
            risk_measure=config.risk,
            alpha=config.cvar_alpha,
            temperature=config.risk_temperature,
            report_duration=report,
            front_weight=config.front_weight if ensemble is not None else 1.0,
            constraint_weight=config.constraint_weight if ensemble is not None else 0.0,
            constraint_margin=config.constraint_margin,
            report_substeps=config.report_substeps,
        )

    def _place(self, tree):
        """``tree``'s leaves as fully replicated arrays on the ensemble's mesh when it is
        sharded (every process holds the same values; the sharded plants stay as they are),
        else unchanged."""
        if self.replicated is None:
            return tree

        def place(x):
            if isinstance(x, jax.Array) and not x.is_fully_addressable:
                return x
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, self.replicated, lambda idx: x[idx])

        return jax.tree_util.tree_map(place, tree)

    def value_and_grad(self, theta, smoothing, data=None):
        """``(member_loss (M,), grad (M, P), sim_rmse (S,))`` at log-gains ``theta`` (jitted;
        ``data`` defaults to :attr:`data`)."""
        fn = value_and_grad_fn(self.spec)
        return fn(theta, smoothing, self.data if data is None else data)

    def loss_and_grad(self, theta, smoothing, data):
        """Traceable :meth:`value_and_grad` (inside another jitted function)."""
        return _loss_and_grad(self.spec, theta, smoothing, data)

    def exact_loss(self, theta):
        """Exact member losses ``(M,)`` (with the chatter penalty) at log-gains ``theta``
        (numpy; through the forward metrics program, :func:`row_metrics`)."""
        lay = self.layout
        theta = np.asarray(theta, float)
        r, du = row_metrics(self.spec, self.metrics_data, theta[lay.sim_member], lay.sim_traj,
                            self.substeps)  # fmt: skip
        loss = self.sim_loss(r, du) * lay.sim_weight
        return np.bincount(lay.sim_member, weights=loss, minlength=lay.n_members)

    def cross_rmse(self, theta_c):
        """Exact normalised loss of every candidate log-gain row on every trajectory, as an
        RMSE-equivalent ``(C, T)`` (m; divided by the thesis' RMSE it is the per-trajectory
        loss :func:`normalised_loss`)."""
        n_c, n_t = theta_c.shape[0], len(self.trajectories)
        cand = np.repeat(np.arange(n_c), n_t)
        traj = np.tile(np.arange(n_t), n_c)
        r, du = row_metrics(self.spec, self.metrics_data, np.asarray(theta_c, float)[cand], traj,
                            self.substeps)  # fmt: skip
        loss = normalised_loss(
            r, du, self.thesis_rmse[traj], self.thesis_chatter[traj], self.chatter_weight
        )
        return (np.asarray(loss) * self.thesis_rmse[traj]).reshape(n_c, n_t)

    def report_metrics(self, theta, substeps: int):
        """Exact RMSE (m) and chatter Δu_RMS (V) of every simulation at ``substeps`` (the
        accuracy results are reported at, which may be finer than the tuning's) over the
        report's run length, and of the thesis' gains: ``(rmse (S,), du (S,), rmse_thesis
        (T,), du_thesis (T,))``."""
        lay, n_t = self.layout, len(self.trajectories)
        theta = np.asarray(theta, float)
        rows = np.vstack([theta[lay.sim_member], np.zeros((n_t, theta.shape[1]))])
        traj = np.concatenate([lay.sim_traj, np.arange(n_t)])
        thesis = np.arange(traj.shape[0]) >= lay.sim_traj.shape[0]
        r, du = row_metrics(self.spec, self.report_data, rows, traj, substeps, thesis)
        s = lay.sim_traj.shape[0]
        return r[:s], du[:s], r[s:], du[s:]

    def time_report(self, theta, substeps: int) -> float:
        """Wall seconds of one run of :meth:`report_metrics` at ``substeps``, compilation
        excluded: what a time-budgeted tuner keeps for its final evaluation. Measured once
        per process and problem shape (the first call compiles, then times a second run)."""
        key = (self.spec, substeps, self.report_data[0].shape)
        if key not in _REPORT_SECONDS:
            self.report_metrics(theta, substeps)
            t0 = time.perf_counter()
            self.report_metrics(theta, substeps)
            _REPORT_SECONDS[key] = time.perf_counter() - t0
        return _REPORT_SECONDS[key]

    def sim_loss(self, sim_rmse, sim_du):
        """Normalised loss of each simulation ``(S,)`` (:func:`normalised_loss`)."""
        t = self.layout.sim_traj
        return normalised_loss(
            sim_rmse, sim_du, self.thesis_rmse[t], self.thesis_chatter[t], self.chatter_weight
        )

    # -- gains ---------------------------------------------------------------------------
    def thesis_theta(self) -> np.ndarray:
        """``θ`` of the thesis gains' tuned leaves per trajectory, ``(n_traj, P)`` (log of the
        gains for log leaves; an extension's feedforward starts at 0)."""
        return self.space.to_theta(
            np.stack(
                [self.space.values(reference_gains(self.ctrl.name, t)) for t in self.trajectories]
            )
        )

    def gains_at(self, theta, traj):
        """Full gains: the thesis' gains of trajectory index ``traj`` (an int or an array) with
        the tuned leaves set from ``θ`` (``exp(θ)`` for log leaves)."""
        return _gains_at(self.spec, self.data[3], theta, traj)
