"""Robust tuning objective: an ensemble of plants around the nominal one, and a risk measure.

Uncertainty set. Each uncertain :class:`~pneujax.params.PlantParams` field is the nominal value
times a factor in ``[lo, hi]`` (:data:`DEFAULT_RANGES`, overridable by a TOML/JSON file,
:func:`load_ranges`). A field enters the set only if ``PlantParams`` has it (the friction and
valve fields of the extended plant arrive with it); a field whose nominal value is 0 (e.g. the
ideal valve's ``valve_wn = 0``) stays 0.

A fitted plant (a ``pneujax fit`` plant file, whose ``stderr`` says how well the log pinned each
fitted field) has an uncertainty set of its own, :func:`fit_ranges`: each fitted field within
``±K`` of its standard errors (a box in log space, with a floor on its half-width), the fields the
fit did not estimate held at the file's values. The generic set describes a plant one has not
measured; around a fitted plant it spends the search on plants the log rules out (own-bench
measurement in :func:`fit_ranges`).

Draws. ``n`` plants by Latin hypercube sampling (numpy, seeded): every factor's range is cut into
``n`` equal strata in log space and each stratum is used once, with the strata of different
fields paired by independent random permutations. The same draws are used throughout a tuning
run (common random numbers), and a held-out report uses fresh draws (another seed).

Risk measures over the ensemble's RMSEs ``r_e`` of one simulation (:func:`risk`):

* ``"mean"``: ``mean_e r_e``;
* ``"cvar"``: CVaR_α, the mean of the worst ``⌈(1 − α) n⌉`` plants (α = 0.75 by default: the
  worst quarter);
* ``"worst"``: a smoothed maximum ``m τ log mean_e exp(r_e / (m τ))`` with ``m`` the ensemble
  mean (held constant in the gradient, so the measure is scale-free) and temperature τ = 0.1;
  it lies between the mean and the maximum and tends to the maximum as τ → 0.

The default is ``"cvar"``: it is smooth almost everywhere (a sort), it weighs the bad plants the
issue is about (30 % more mass, a third of the friction) without being driven by one plant, and
it is the standard coherent risk measure. (Not yet chosen by a measurement of the three.)

Devices. The ensemble axis is vmapped. With several devices (``jax.devices()``: the local ones, or
every process's in a ``jax.distributed`` run) whose count divides ``n``, its leaves are global
arrays (``jax.Array``) sharded over a 1-D mesh of all devices (:attr:`Ensemble.mesh`), so the
vmapped simulations split across them. Every process draws the same Latin hypercube from the same
seed and builds its own shards (``jax.make_array_from_callback``).
:class:`tuning.objective.Problem` passes the plants as arguments of its jitted calls and asks for
fully replicated outputs (:attr:`Ensemble.replicated`), so the losses, gradients and RMSEs that
host code reads are the same in every process. Padding the ensemble by repeating plants would bias
the risk, so a count that does not divide ``n`` is refused in a multi-process run (``ValueError``
naming both numbers) and, with one process, leaves the plants unsharded on the default device.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pneujax.params import PlantParams

DEFAULT_RANGES = {
    "M": (0.7, 1.3),
    "Fv": (1 / 3, 1.5),
    "Fc": (0.5, 1.5),
    "c_valve": (0.8, 1.2),
    "valve_wn": (0.7, 1.3),
    "V10": (0.5, 2.0),
    "V20": (0.5, 2.0),
    "ps": (0.9, 1.1),
}
"""Default uncertainty set, ``{field: (lo, hi)}`` factors on the nominal value.

* ``M``: moved mass ±30 % (payload).
* ``Fv``: viscous friction a third to 1.5× (seals wear in and warm up; the issue's probe).
* ``Fc``: Coulomb friction ±50 % (extended plant only); the static friction ``Fs`` follows with the
  same factor (:data:`COUPLED`) unless the set gives ``Fs`` a range of its own.
* ``c_valve``: valve conductance ±20 % (unit-to-unit spread of proportional valves).
* ``valve_wn``: spool bandwidth ±30 % (extended plant only).
* ``V10``, ``V20``: dead volumes 0.5–2× (tubing length between valve and cylinder).
* ``ps``: supply pressure ±10 % (regulator setting and droop).
"""

COUPLED = {"Fs": "Fc"}
"""``{field: leader}``: a field without a range of its own that is scaled by its leader's factor.
The static friction follows the Coulomb friction, so that a draw keeps the bench's Stribeck ratio
``Fs/Fc`` (and ``Fs >= Fc``, which :class:`PlantParams` requires) instead of putting a Coulomb
level above the breakaway force."""

RISKS = ("mean", "cvar", "worst")
DEFAULT_RISK = "cvar"
DEFAULT_ALPHA = 0.75
DEFAULT_TEMPERATURE = 0.1
DEFAULT_ENSEMBLE = 8
HELDOUT_SEED_OFFSET = 1_000_003
"""Seed offset of the held-out draws (fresh plants, never used while tuning)."""


def nominal_plant() -> PlantParams:
    """The default nominal plant of the robust objective: ``PlantParams.test_bed()``, the plant
    calibrated to Table 5.4."""
    return PlantParams.test_bed()


def available_ranges(ranges: dict) -> dict:
    """The entries of ``ranges`` whose field exists in :class:`PlantParams`."""
    return {f: r for f, r in ranges.items() if f in PlantParams._field_names}


def validate_ranges(ranges: dict) -> dict:
    """Check ``{field: (lo, hi)}``: known field, finite ``0 < lo <= hi``. ``ValueError`` naming
    the bad entry."""
    if not isinstance(ranges, dict):
        raise ValueError(f"uncertainty ranges must be a table {{field: [lo, hi]}}, got {ranges!r}")
    out = {}
    for f, r in ranges.items():
        if f not in DEFAULT_RANGES and f not in PlantParams._field_names:
            raise ValueError(
                f"unknown uncertain field {f!r}; valid: {sorted(set(DEFAULT_RANGES))}"
                f" or a PlantParams field"
            )
        try:
            lo, hi = (float(x) for x in r)
        except (TypeError, ValueError):
            raise ValueError(f"range of {f!r} must be two numbers [lo, hi], got {r!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"range of {f!r} must be finite, got [{lo}, {hi}]")
        if not (0 < lo <= hi):
            raise ValueError(f"range of {f!r} must satisfy 0 < lo <= hi, got [{lo}, {hi}]")
        out[f] = (lo, hi)
    return out


def load_ranges(path: str | os.PathLike, base: dict | None = None) -> dict:
    """Uncertainty ranges from a TOML (``.toml``, tomllib) or JSON file: a table
    ``{field = [lo, hi]}`` of factors, merged over ``base`` (default :data:`DEFAULT_RANGES`;
    a fitted plant's :func:`fit_ranges`, say). A field set to an empty list is removed.
    ``ValueError`` for an unreadable file or a bad entry."""
    path = Path(path)
    try:
        text = path.read_bytes()
        if path.suffix.lower() == ".toml":
            import tomllib

            doc = tomllib.loads(text.decode("utf-8"))
        else:
            doc = json.loads(text.decode("utf-8"))
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read uncertainty file {str(path)!r}: {err}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"uncertainty file {str(path)!r} must hold a table {{field: [lo, hi]}}")
    removed = {f for f, r in doc.items() if isinstance(r, list) and not r}
    merged = {
        **(DEFAULT_RANGES if base is None else base),
        **validate_ranges({f: r for f, r in doc.items() if f not in removed}),
    }
    return {f: r for f, r in merged.items() if f not in removed}


DEFAULT_FIT_SIGMAS = 3.0
"""Half-width of a fitted field's range in :func:`fit_ranges`, in standard errors."""
DEFAULT_FIT_FLOOR = 0.01
"""Least relative half-width of a fitted field's range in :func:`fit_ranges` (±1 %)."""


def fit_ranges(
    params: PlantParams,
    stderr: dict,
    sigmas: float = DEFAULT_FIT_SIGMAS,
    floor: float = DEFAULT_FIT_FLOOR,
    generic: dict | None = None,
) -> dict:
    """The uncertainty set of a fitted plant, from the fit's standard errors.

    A fitted field ``f`` with value ``v`` and a finite standard error ``s`` (``pneujax fit``'s
    Gauss–Newton ``s² (JᵀJ)⁻¹``, :mod:`pneujax.fit`) gets the factor range
    ``[1/(1 + h), 1 + h]`` with the relative half-width ``h = max(sigmas · s/|v|, floor)``: a box
    of ``±sigmas`` standard errors in log space (the draws are log-uniform), which holds the
    marginals of the fit's ``±sigmas`` ellipsoid (its correlations are not used). ``floor``
    keeps a range open where the log pins a field tighter than the model's structure can be
    trusted. A fitted field that was not identifiable (``s`` is None) keeps its ``generic``
    range. A field the fit did not estimate (absent from ``stderr``) is held at its value: the
    plant file states it, and the fit's residuals were computed with it; merge ranges for such
    fields over this set with :func:`load_ranges` (``base=``) when they are in doubt.

    Why (own bench, ``experiments/own_bench.py``, seed 7): the fit put the four fields within
    1e-4 of the unseen plant's, so the start gains' RMSE is 12.39 mm on the fitted plant and on
    the unseen one alike. The generic set drawn around the fitted plant gave the start gains
    5.3–193 mm over its 8 plants (CVaR_0.75 112 mm from the two worst), and the w = 1 search
    that brought that CVaR to 39 mm made the nominal RMSE 24.1 mm. Tuned gains / start gains
    on the unseen plant, default counts: seed 7, 0.825 with the generic set, 0.873 with the
    generic ranges kept for the fields not fitted, 0.794 with this set; seed 8, 0.880 with the
    generic set, 0.712 with this one. With the NPID's constrained search at λ = 0 as well
    (:func:`tuning.presets.constrained_overrides`), seed 7, cold and alone: 0.741 with the
    default counts, 0.647 with ``--time-budget 60`` (0.939 before both changes).

    Args:
        params: The fitted plant (the values the widths are relative to).
        stderr: ``{field: standard error in the field's unit, or None}``, the plant file's
            ``stderr`` section.
        sigmas: Half-width in standard errors, > 0 (:data:`DEFAULT_FIT_SIGMAS`).
        floor: Least relative half-width, >= 0 (:data:`DEFAULT_FIT_FLOOR`).
        generic: Ranges of the fields that were not identifiable (default
            :data:`DEFAULT_RANGES`).

    Returns:
        ``{field: (lo, hi)}`` factor ranges, as :func:`draw_ensemble` takes.

    Raises:
        ValueError: ``sigmas`` or ``floor`` out of range, an unknown field, a negative
            standard error, or a fitted value of 0.
    """
    if not (math.isfinite(sigmas) and sigmas > 0):
        raise ValueError(f"fit sigmas must be a finite number > 0, got {sigmas!r}")
    if not (math.isfinite(floor) and floor >= 0):
        raise ValueError(f"fit floor must be a finite number >= 0, got {floor!r}")
    generic = DEFAULT_RANGES if generic is None else generic
    out = {}
    for f, s in sorted(stderr.items()):
        if f not in PlantParams._field_names:
            raise ValueError(f"stderr names unknown PlantParams field {f!r}")
        if s is None or not math.isfinite(float(s)):
            if f in generic:
                out[f] = tuple(generic[f])
            continue
        v = abs(float(getattr(params, f)))
        if float(s) < 0 or v == 0:
            raise ValueError(f"field {f!r}: stderr {s!r} of value {v!r} gives no relative range")
        h = max(sigmas * float(s) / v, floor)
        out[f] = (1.0 / (1.0 + h), 1.0 + h)
    return validate_ranges(out)


def latin_hypercube(n: int, d: int, seed: int) -> np.ndarray:
    """``(n, d)`` points in ``[0, 1)``: one per stratum ``[i/n, (i+1)/n)`` in every column."""
    rng = np.random.default_rng(seed)
    u = (np.arange(n)[:, None] + rng.uniform(size=(n, d))) / n
    for k in range(d):
        u[:, k] = u[rng.permutation(n), k]
    return u


@dataclasses.dataclass(frozen=True)
class Ensemble:
    """A fixed set of plants: ``params`` has a leading axis ``(n,)`` on the uncertain fields.

    Attributes:
        params: Batched :class:`PlantParams` (uncertain fields ``(n,)``, the others scalars).
        axes: The matching ``vmap`` ``in_axes`` (``PlantParams.axes``).
        factors: ``{field: (n,) factors}`` drawn.
        n: Number of plants.
        mesh: The 1-D device mesh (axis ``"plants"``) the uncertain fields are sharded over, or
            None (not sharded: one device, or a count that does not divide ``n``).
    """

    params: PlantParams
    axes: PlantParams
    factors: dict
    n: int
    mesh: jax.sharding.Mesh | None = None

    @property
    def replicated(self) -> jax.sharding.NamedSharding | None:
        """Fully replicated sharding on :attr:`mesh` (the ``out_shardings`` of a jitted call
        whose outputs host code reads), or None when the plants are not sharded."""
        if self.mesh is None:
            return None
        return jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec())


def draw_ensemble(
    n: int,
    seed: int = 0,
    ranges: dict | None = None,
    nominal: PlantParams | None = None,
    shard: bool = True,
) -> Ensemble:
    """``n`` plants by Latin hypercube sampling, log-uniform in each factor range, sharded over
    ``jax.devices()`` when their count divides ``n`` (module docstring).

    Raises:
        ValueError: ``n`` < 1, a bad range, or (several processes) a device count that does not
            divide ``n``.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"ensemble size must be a positive integer, got {n!r}")
    nominal = nominal_plant() if nominal is None else nominal
    ranges = available_ranges(validate_ranges(DEFAULT_RANGES if ranges is None else ranges))
    fields = sorted(ranges)
    u = latin_hypercube(n, len(fields), seed)
    factors = {}
    for k, f in enumerate(fields):
        lo, hi = ranges[f]
        factors[f] = lo * (hi / lo) ** u[:, k]
    for f, leader in COUPLED.items():
        if f not in factors and leader in factors and f in PlantParams._field_names:
            factors[f] = factors[leader]
    fields = sorted(factors)
    values = {f: float(getattr(nominal, f)) * factors[f] for f in fields}
    # numpy (an eager jnp.asarray compiles a program per shape); checked here
    params = nominal.replace(**{f: np.asarray(v, float) for f, v in values.items()})
    mesh = ensemble_mesh(n) if shard else None  # unsharded: every process holds all plants
    if mesh is not None:
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("plants"))

        def place(path, leaf):  # each process builds its own shards from the same draws
            v = values.get(path[-1].name)
            if v is None:
                return leaf
            return jax.make_array_from_callback(v.shape, sharding, lambda idx: v[idx])

        # Through the pytree, not replace(): PlantParams' checks would fetch the global values.
        params = jax.tree_util.tree_map_with_path(place, params)
    axes = PlantParams.axes(None, **{f: 0 for f in fields})
    return Ensemble(params, axes, factors, n, mesh)


def ensemble_mesh(n: int) -> jax.sharding.Mesh | None:
    """The mesh an ``n``-plant ensemble is sharded over: all of ``jax.devices()`` when there are
    several and they divide ``n``, else None (module docstring).

    Raises:
        ValueError: several processes (``jax.distributed``) and a device count that does not
            divide ``n`` (the error names the nearest multiples).
    """
    devices = jax.devices()
    d = len(devices)
    if d < 2:
        return None
    if n % d:
        if jax.process_count() > 1:
            lo, hi = (n // d) * d, (n // d + 1) * d
            near = f"{lo} or {hi}" if lo else f"{hi}"
            raise ValueError(
                f"an ensemble of {n} plants cannot be split over the {d} devices of "
                f"{jax.process_count()} processes; use a multiple of {d} (e.g. {near})"
            )
        return None
    return jax.sharding.Mesh(np.array(devices), ("plants",))


def risk(r, measure: str = DEFAULT_RISK, alpha: float = DEFAULT_ALPHA, temperature: float = 0.1):
    """Risk of ensemble RMSEs ``r`` ``(n,)`` (see the module docstring); NaN if any is NaN."""
    if measure == "mean":
        return jnp.mean(r)
    if measure == "cvar":
        k = max(1, math.ceil((1.0 - alpha) * r.shape[0]))
        return jnp.mean(jnp.sort(r)[-k:])
    if measure == "worst":
        m = jax.lax.stop_gradient(jnp.mean(r))
        tau = temperature * jnp.where(m > 0, m, 1.0)
        return tau * (jax.nn.logsumexp(r / tau) - jnp.log(r.shape[0]))
    raise ValueError(f"unknown risk measure {measure!r}; valid: {list(RISKS)}")


def check_risk(measure: str, alpha: float, temperature: float) -> None:
    """``ValueError`` for an unknown measure, ``alpha`` outside [0, 1) or ``temperature <= 0``."""
    if measure not in RISKS:
        raise ValueError(f"unknown risk measure {measure!r}; valid: {list(RISKS)}")
    if not (0 <= alpha < 1):
        raise ValueError(f"cvar alpha must be in [0, 1), got {alpha!r}")
    if not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"worst-case temperature must be > 0, got {temperature!r}")


def heldout_table(
    controller: str,
    gain_sets: dict,
    trajectories,
    ensemble: Ensemble,
    nominal: PlantParams | None = None,
    substeps: int = 2,
    duration=None,
    *,
    evaluator=None,
):
    """Per trajectory and gain set: RMSE (m) on the nominal plant and mean, p90 and worst over
    ``ensemble`` (held-out draws).

    Args:
        controller: Controller name.
        gain_sets: ``{label: {trajectory: gains}}``, e.g. thesis, nominally and robustly tuned.
        trajectories: Trajectory names.
        ensemble: Held-out plants (:func:`draw_ensemble` with a fresh seed; readable on this
            host: unsharded, or sharded over this process's devices only).
        nominal: Nominal plant (default :func:`nominal_plant`).
        substeps: Integrator substeps.
        duration: Run length, s (None: each trajectory's own).
        evaluator: The search's :class:`tuning.objective.Evaluator`, whose forward metrics
            program runs every (gain set, trajectory) row on the plants, in chunks; None: one
            of the controller's preset over ``trajectories``, the ensemble in one chunk.

    Returns:
        ``[{"controller", "trajectory", "gains", "nominal", "mean", "p90", "worst"}]`` (m).
    """
    from .objective import search_evaluator

    nominal = nominal_plant() if nominal is None else nominal
    trajectories = tuple(trajectories)
    if evaluator is None:
        from .presets import preset

        evaluator = dataclasses.replace(
            search_evaluator(controller, trajectories, preset(controller)), n_plants=None
        )
    index = {t: j for j, t in enumerate(evaluator.trajectories)}
    missing = [t for t in trajectories if t not in index]
    if missing:
        raise ValueError(f"trajectories {missing} are not among {list(index)}")
    cells = [(t, label, sets[t]) for t in trajectories for label, sets in gain_sets.items()
             if t in sets]  # fmt: skip
    if not cells:
        return []
    rmse, _ = evaluator.plant_metrics([g for _, _, g in cells], [index[t] for t, _, _ in cells],
                                      ensemble, nominal, substeps, duration)  # fmt: skip
    return [
        {
            "controller": controller,
            "trajectory": t,
            "gains": label,
            "nominal": float(rmse[i, 0]),
            "mean": float(np.mean(rmse[i, 1:])),
            "p90": float(np.percentile(rmse[i, 1:], 90)),
            "worst": float(np.max(rmse[i, 1:])),
        }
        for i, (t, label, _) in enumerate(cells)
    ]
