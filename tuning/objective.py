"""The batched tuning objective: every (gain set, trajectory) simulation in one vmapped call.

A *member* is one gain set being optimised: per-trajectory members see one trajectory each
(like Tables 5.1–5.3), shared members see all of them. A *simulation* is one (member,
trajectory) pair. All simulations of all members and random starts run in **one** vmapped,
jit-compiled computation of the exact closed loop (:func:`pneujax.tracking_rmse`).

Member losses are normalised RMSEs, ``Σ_j w_j RMSE_j / RMSE_j(thesis)`` with ``w_j = 1`` for a
per-trajectory member and ``1/n_traj`` for a shared member (NOTES.md: the plain mean is dominated
by the ≈ 240 mm of unavoidable lag on y_d5). Members are independent, so the gradient of the sum
of member losses with respect to all gain sets is each member's own gradient.

Gradient methods (``grad_method``):

* ``"reverse"`` (default): reverse mode through the scan with the scan body rematerialised
  (``jax.checkpoint``), so the backward pass stores one carry per sample instead of the
  intermediate arrays of the body. 3.8× (PID, SMC) and 2.7× (NPID) one forward run on the
  6-trajectory, 20 s problem (benchmarks/gradient_cost.py).
* ``"forward"``: forward-mode sensitivities, one tangent per tuned gain, all carried in the same
  scan as the values (``jax.jacfwd`` per simulation): no stored residuals at all. 3.5× for the
  PID (3 gains), but 7.9× for the SMC and 9.5× for the NPID (10 gains).
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pneujax import TS, stack_references, tracking_rmse
from pneujax.controllers import get_controller, reference_gains
from pneujax.params import PlantParams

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
        """Member losses ``(M,)``: ``Σ w_s RMSE_s / norm_rmse[traj_s]`` per member (jnp, works on
        numpy too), from simulation RMSEs ``(S,)`` and a normalising RMSE per trajectory."""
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


class Problem:
    """Everything static about one tuning problem, with its jitted evaluations.

    Args:
        space: The tuned fields and their box.
        trajectories: Trajectory names.
        layout: Member/simulation layout.
        params: Plant parameters (nominal by default).
        duration: Run length of the tuning loss, s (default: each reference's own, 20 s for
            the thesis' six).
        substeps: Integrator substeps per sample.
        grad_method: ``"reverse"`` or ``"forward"``.
        chatter_weight: Weight ``λ`` of the chatter penalty (>= 0): a simulation adds
            ``λ · Δu_RMS / Δu_RMS(thesis)`` to its normalised RMSE (:mod:`tuning.metrics`).
            0 (no penalty) runs the cheaper RMSE-only scan.
        ensemble: Optional :class:`tuning.robust.Ensemble`: every simulation then runs on all
            its plants (vmapped) and its RMSE is the ``risk_measure`` over them (chatter: the
            mean); the thesis' normalising RMSE is the same risk of the thesis' gains. Every
            RMSE this problem reports is then that risk RMSE.
        risk_measure, alpha, temperature: :func:`tuning.robust.risk`'s arguments.
        report_duration: Run length of :meth:`report_metrics`, s (default: ``duration``): the
            tuning loss may use the first part of each run only, every reported number uses
            the whole run.

    Devices. A sharded ensemble (:attr:`tuning.robust.Ensemble.mesh`, over every process's
    devices in a ``jax.distributed`` run) is passed as an argument of every jitted call (JAX
    refuses to close over an array on another process's devices), and the outputs are fully
    replicated on that mesh (:attr:`replicated`): every process reads the same losses,
    gradients and RMSEs, so host-side decisions (best updates, reseeding, CMA-ES) agree.
    Without an ensemble the plant is a constant of the computation and nothing is sharded.

    Inputs. Every jitted call takes :attr:`data` ``(refs, y0, plants)`` as an argument: the
    references are never closed-over constants, which XLA would fold at compile time (2–3 s
    per compilation and every simulation's samples baked into the program).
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
    ):
        if not (np.isfinite(chatter_weight) and chatter_weight >= 0):
            raise ValueError(f"chatter_weight must be a finite number >= 0, got {chatter_weight!r}")
        self.chatter_weight = float(chatter_weight)
        if grad_method not in GRAD_METHODS:
            raise ValueError(f"unknown grad_method {grad_method!r}; valid: {list(GRAD_METHODS)}")
        self.space = space
        self.ctrl = get_controller(space.controller)
        self.trajectories = tuple(trajectories)
        self.layout = layout
        self.params = PlantParams() if params is None else params
        self.substeps = substeps
        self.grad_method = grad_method
        self.dt = dt
        if ensemble is not None:
            check_risk(risk_measure, alpha, temperature)
        self.ensemble = ensemble
        self.plants = None if ensemble is None else ensemble.params
        """The ensemble's batched plants (the argument of every jitted call), or None."""
        self.replicated = None if ensemble is None else ensemble.replicated
        """``out_shardings`` of the jitted calls (None: not sharded, JAX's default)."""
        self._risk = partial(risk, measure=risk_measure, alpha=alpha, temperature=temperature)
        refs, y0 = stack_references(self.trajectories, dt, duration)
        self.refs, self.y0 = refs, y0
        # Thesis gains of each trajectory: the non-tuned fields of every simulation come from
        # them, and the normalisation of the loss is the thesis' RMSE.
        base = [reference_gains(self.ctrl.name, t) for t in self.trajectories]
        self.base = jax.tree_util.tree_map(lambda *xs: jnp.asarray(xs), *base)
        self.field_index = tuple(self.ctrl.gain_names.index(f) for f in space.fields)
        self._sim_member = jnp.asarray(layout.sim_member)
        self._sim_traj = jnp.asarray(layout.sim_traj)
        self._weight = jnp.asarray(layout.sim_weight)
        self._batch_fns = {}
        thesis_rmse, thesis_du = self._batch(self.base, refs, y0, substeps)
        self.thesis_rmse, self.thesis_chatter = np.asarray(thesis_rmse), np.asarray(thesis_du)
        if not np.all(np.isfinite(self.thesis_rmse)):
            bad = [
                t
                for t, r in zip(self.trajectories, self.thesis_rmse, strict=True)
                if not np.isfinite(r)
            ]
            raise ValueError(f"the thesis gains give a non-finite RMSE on {bad}")
        self._thesis = jnp.asarray(self.thesis_rmse)
        # A thesis command that never changes (0 V chatter) would divide by zero: floor 1 mV.
        self._thesis_du = jnp.asarray(np.maximum(self.thesis_chatter, 1e-3))
        self.data = (self._place(refs), self._place(y0), self.plants)
        """``(refs (T, n, 4), y0 (T,), plants)``: the argument of every jitted call."""
        self.report_data = self.data
        """:attr:`data` over the report's run length."""
        if report_duration is not None and report_duration != duration:
            r_refs, r_y0 = stack_references(self.trajectories, dt, report_duration)
            self.report_data = (self._place(r_refs), self._place(r_y0), self.plants)
        self._report_fns = {}
        self._value_and_grad_jit = self.jit(self.loss_and_grad)
        self._exact = self.jit(lambda theta, data: self._sim_metrics(theta, 0.0, data))
        self._cross = self.jit(lambda g, traj, data: self._runs(data, g, traj, 0.0))

    def _place(self, x):
        """``x`` as a fully replicated array on the ensemble's mesh when it is sharded (every
        process holds the same values), else unchanged."""
        if self.replicated is None:
            return x
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, self.replicated, lambda idx: x[idx])

    def jit(self, fn):
        """``jax.jit(fn)``, with replicated outputs when the ensemble is sharded."""
        if self.replicated is None:
            return jax.jit(fn)
        return jax.jit(fn, out_shardings=self.replicated)

    def value_and_grad(self, theta, smoothing, data=None):
        """Jitted :meth:`loss_and_grad`; ``data`` defaults to :attr:`data` (inside another
        jitted function, pass it in as that function's argument)."""
        return self._value_and_grad_jit(theta, smoothing, self.data if data is None else data)

    def exact_rmse(self, theta):
        """Exact RMSE (m) of every simulation, ``(S,)``."""
        return self._exact(theta, self.data)[0]

    def exact_loss(self, theta):
        """Exact member losses ``(M,)`` (with the chatter penalty) at log-gains ``theta``."""
        return self.member_loss(*self._exact(theta, self.data))

    def cross_rmse(self, theta_c):
        """Exact normalised loss terms of every candidate log-gain row on every trajectory,
        returned as an RMSE-equivalent ``(C, T)`` (m): ``RMSE + λ Δu/Δu_thesis · RMSE_thesis``,
        so that dividing by the thesis' RMSE gives the per-trajectory loss."""
        n_c, n_t = theta_c.shape[0], len(self.trajectories)
        cand = np.repeat(np.arange(n_c), n_t)
        traj = np.tile(np.arange(n_t), n_c)
        r, du = self._cross(self.gains_at(jnp.asarray(theta_c)[cand], traj), traj, self.data)
        r = (
            np.asarray(r)
            + self.chatter_weight
            * np.asarray(du / self._thesis_du[traj])
            * (self.thesis_rmse[traj])
        )
        return r.reshape(n_c, n_t)

    def report_metrics(self, theta, substeps: int):
        """Exact RMSE (m) and chatter Δu_RMS (V) of every simulation at ``substeps`` (the
        accuracy results are reported at, which may be finer than the tuning's) over the
        report's run length, and of the thesis' gains: ``(rmse (S,), du (S,), rmse_thesis
        (T,), du_thesis (T,))``."""
        fn = self._report_fn(substeps)
        return tuple(np.asarray(x) for x in fn(jnp.asarray(theta), self.report_data))

    def time_report(self, theta, substeps: int) -> float:
        """Compile :meth:`report_metrics` at ``substeps`` (once per problem) and return the wall
        seconds of one run of it, compilation excluded: what a time-budgeted tuner must keep
        for its final evaluation."""
        fn = self._report_fn(substeps)
        theta = jnp.asarray(theta)
        jax.block_until_ready(fn(theta, self.report_data))  # compiles (or reads the cache)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(theta, self.report_data))
        return time.perf_counter() - t0

    def _report_fn(self, substeps: int):
        """The jitted ``(theta, data) -> (rmse, du, rmse_thesis, du_thesis)`` at ``substeps``
        (one compilation per substep count and problem)."""
        if substeps not in self._report_fns:

            def report(theta, data):
                refs, y0, plants = data
                sims = self._sim_traj
                gains = self.gains_for_sims(theta)
                tuned = self._exact_batch(plants, gains, refs[sims], y0[sims], substeps)
                thesis = self._exact_batch(plants, self.base, refs, y0, substeps)
                return (*tuned, *thesis)

            self._report_fns[substeps] = self.jit(report)
        return self._report_fns[substeps]

    def _batch(self, gains, refs, y0, substeps: int):
        """Exact ``(RMSE (B,), Δu_RMS (B,))`` of a batch (on the ensemble: its risk / mean)."""
        fn = self._batch_fns.get(substeps)
        if fn is None:  # one jitted function per substeps: same shapes, one compilation

            def batch(gains, refs, y0, plants):
                return self._exact_batch(plants, gains, refs, y0, substeps)

            fn = self._batch_fns[substeps] = self.jit(batch)
        return fn(gains, refs, y0, self.plants)

    def _exact_batch(self, plants, gains, refs, y0, substeps: int):
        """Traceable exact ``(RMSE (B,), Δu_RMS (B,))`` of gains ``(B,)`` on references ``(B,)``."""
        one = partial(self._one, plants, smoothing=0.0, substeps=substeps, chatter=True)
        return jax.vmap(one)(gains, refs, y0)

    # -- gains ---------------------------------------------------------------------------
    def thesis_theta(self) -> np.ndarray:
        """log of the thesis gains' tuned fields per trajectory, ``(n_traj, P)``."""
        return np.log(
            np.stack(
                [self.space.values(reference_gains(self.ctrl.name, t)) for t in self.trajectories]
            )
        )

    def gains_at(self, log_values, traj):
        """Full gains: the thesis' gains of trajectory index ``traj`` (an int or an array) with the
        tuned fields set to ``exp(log_values)`` (``(..., P)``, matching ``traj``'s shape)."""
        values = jnp.exp(log_values)
        leaves = list(jax.tree_util.tree_map(lambda b: b[traj], self.base))
        for k, i in enumerate(self.field_index):
            leaves[i] = values[..., k]
        return self.ctrl.gains_type(*leaves)

    def gains_for_sims(self, theta):
        """Full gains pytree, batched over simulations, from member log-gains ``(M, P)``."""
        return self.gains_at(theta[self._sim_member], self._sim_traj)

    # -- evaluations ---------------------------------------------------------------------
    def _one(
        self, plants, gains, ref, y0, smoothing, substeps=None, chatter=None, grad_guard="reverse"
    ):
        """``(RMSE m, Δu_RMS V)`` of one simulation (chatter 0 when it is neither penalised nor
        asked for); on an ensemble (``plants``, batched), the risk of the RMSEs and the mean
        chatter. ``grad_guard``: the loop's derivative guard (:mod:`pneujax._guard`),
        ``"forward"`` under ``jax.jacfwd``."""
        sub = self.substeps if substeps is None else substeps
        with_du = self.chatter_weight > 0 if chatter is None else chatter

        def run(params):
            if with_du:
                return loss_terms(
                    self.ctrl.name, gains, ref, y0, params, self.dt, sub, smoothing, grad_guard
                )
            r = tracking_rmse(
                self.ctrl.name,
                gains,
                ref,
                y0,
                params,
                self.dt,
                sub,
                smoothing,
                grad_guard=grad_guard,
            )
            return r, jnp.zeros_like(r)

        if self.ensemble is None:
            return run(self.params)
        r, du = jax.vmap(run, in_axes=(self.ensemble.axes,))(plants)
        return self._risk(r), jnp.mean(du)

    def _runs(self, data, gains, traj, smoothing):
        """``(RMSE (B,), Δu_RMS (B,))`` of a batch of gains, each on trajectory ``traj[i]``."""
        refs, y0, plants = data
        return jax.vmap(partial(self._one, plants), (0, 0, 0, None))(
            gains, refs[traj], y0[traj], smoothing
        )

    def _sim_metrics(self, theta, smoothing, data):
        """``(RMSE (S,), Δu_RMS (S,))`` of every simulation."""
        return self._runs(data, self.gains_for_sims(theta), self._sim_traj, smoothing)

    def sim_loss(self, sim_rmse, sim_du):
        """Normalised loss of each simulation ``(S,)``: ``RMSE/RMSE_thesis + λ Δu/Δu_thesis``."""
        loss = sim_rmse / self._thesis[self._sim_traj]
        if self.chatter_weight > 0:
            loss = loss + self.chatter_weight * sim_du / self._thesis_du[self._sim_traj]
        return loss

    def member_loss(self, sim_rmse, sim_du=None):
        """Member losses ``(M,)`` from simulation RMSEs ``(S,)`` and chatter ``(S,)``
        (normalised by the thesis')."""
        du = jnp.zeros_like(sim_rmse) if sim_du is None else sim_du
        return self.layout.member_loss(self.sim_loss(sim_rmse, du), jnp.ones(len(self._thesis)))

    def loss_and_grad(self, theta, smoothing, data):
        """``(member_loss (M,), grad (M, P), sim_rmse (S,))`` at log-gains ``theta`` (traceable;
        ``data``: :attr:`data`, an argument so that neither the references nor a sharded
        ensemble is closed over)."""
        refs, y0, plants = data
        if self.grad_method == "reverse":

            def total(th):
                r, du = self._sim_metrics(th, smoothing, data)
                return jnp.sum(self.member_loss(r, du)), (r, du)

            (_, (r, du)), g = jax.value_and_grad(total, has_aux=True)(theta)
            return self.member_loss(r, du), g, r

        # Forward mode: per simulation, the Jacobian of its loss w.r.t. its member's P gains.
        def sim_fn(th_s, s_idx):
            j = self._sim_traj[s_idx]
            r, du = self._one(
                plants, self.gains_at(th_s, j), refs[j], y0[j], smoothing, grad_guard="forward"
            )
            loss = r / self._thesis[j]
            if self.chatter_weight > 0:
                loss = loss + self.chatter_weight * du / self._thesis_du[j]
            return loss, (r, du)

        th_sim = theta[self._sim_member]
        jac, (r, du) = jax.vmap(jax.jacfwd(sim_fn, has_aux=True))(
            th_sim, jnp.arange(th_sim.shape[0])
        )
        g = jax.ops.segment_sum(
            jac * self._weight[:, None], self._sim_member, self.layout.n_members
        )
        return self.member_loss(r, du), g, r
