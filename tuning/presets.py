"""Default tuning settings per controller: what ``pneujax autotune`` runs without options, and
what :func:`tuning.autotune` runs without a ``config``.

A preset stops by its counts (explore samples, CMA-ES generations, gradient steps), never by
the clock: the same seed gives the same gains on every machine, cold or warm cache, idle or
busy. ``time_budget`` is an option the user asks for.

``effort`` (``pneujax autotune --effort X``, :func:`tuning.tune_robust`'s ``effort``) scales
those counts (:func:`scale_counts`): ``effort=3`` runs three times the CMA-ES generations,
gradient steps and random explore points of the preset, ``effort=0.5`` half, each rounded to the
nearest integer and at least 1 (an explore phase that is off stays off). Only counts change,
never an array's shape (the population, the members, the run lengths): a run at any effort
compiles the same programs as the default, and spends the extra time searching."""

from __future__ import annotations

import dataclasses
import math

from .autotune import TuneConfig
from .robust import DEFAULT_ENSEMBLE

# What `pneujax autotune` runs (all three controllers, six 20 s trajectories, both modes):
#
# * Robust: an ensemble of DEFAULT_ENSEMBLE (8) plants drawn around PlantParams.test_bed()
#   (tuning.robust), CVaR_0.75 of their RMSEs (the worst two). Measured on 32 held-out plants
#   (the robust_heldout.md of a default run, then with a 120 s budget, before the counts were
#   resized): tuned per-trajectory p90 RMSE 0.014-0.64x the thesis' gains' on the sines (above
#   0.5 only for the PID on y_d2), 0.17-0.99x on the square waves.
# * method "hybrid": CMA-ES generations, then Adam steps of 0.2 in log-gain from CMA-ES's
#   best and from the thesis' gains (n_starts=2; start 0 anneals a smoothing of sign/saturation,
#   which found SMC optima on y_d3/y_d4 100x below CMA-ES's). With a time budget (an option)
#   the explore and CMA-ES phases get hybrid_fraction of it (NPID 3/4: CMA-ES needs ~10 s of
#   20 s to converge there, PID and SMC ~5 s), and experiments/tuner_comparison.py compares the
#   preset with CMA-ES alone at equal time.
# * SMC only: random points per member before CMA-ES (explore_samples; 60 then, 21 now, 3
#   batches of the population of 7). Measured at 20 s
#   (experiments/tuner_comparison.py, nominal plant, 5 seeds, loss / CMA-ES's per cell): SMC
#   y_d3 0.97 -> 0.008 and y_d4 0.99 -> 0.023 with them; on the NPID they cost CMA-ES time
#   (y_d3 1.004 -> 1.167) and on the PID they change nothing (geomean 1.000 -> 1.001): random
#   points in the box are mostly unstable for the cascade NPID (none of 100 below half the
#   thesis' loss on the sines) and no better than CMA-ES for the PID.
# * tune_duration 10 s (one period of the slowest sine, two of the square waves): half the cost
#   of an evaluation; every reported number is over the whole 20 s run.
# * 1 integrator substep while tuning (2 for every reported number); a box of 100x around the
#   thesis' gains (with 30x the PID's kd sat at the box edge on the ideal plant).
#
# Chatter penalty (TuneConfig.chatter_weight; PID: none, and the cheaper RMSE-only scan). First
# chosen by benchmarks/chatter_weight.py on the ideal plant (4 s runs, 20 steps; max over
# trajectories of tuned/thesis RMS of Δu): SMC w=0: 8.0, 0.1: 0.72; NPID w=0: 14.5, 0.1: 2.43,
# 1: 0.65, with the SMC reading "notes". On the robust default (test-bed ensemble, SMC reading
# "swapped") the tuned per-trajectory gains chatter less than the thesis' ones on every
# trajectory: SMC 0.46-0.92x (w = 0.1), NPID 0.05-0.14x (w = 1).
#
# Counts (no clock: every machine gives the same gains). Sized so that the default command (all
# three controllers, robust, held-out report, plots) takes about 3 min on a cold 2-core CPU: the
# earlier counts (10 generations, 15 steps, SMC 60 random points = 9 batches) took 231 s of
# tuning without a budget, plus compilation. A CMA-ES generation or a random batch costs about
# half a gradient step (24 simulations x 8 plants through reverse mode against 84 x 8 forward;
# timed one phase step at a time, under load, tuning/driver records), the NPID's about 1.4x
# the PID's. Estimate: 6 generations and 4 steps (SMC: 3 random batches first) are about 1/3
# of the old tuning work, ~75 s, leaving ~80 s for the cold compilation (6 programs per
# controller, compiled once per process) and ~25 s for the held-out report and plots.
_COMMON = dict(
    learning_rate=0.2,
    n_starts=2,
    band=100.0,
    substeps=1,
    method="hybrid",
    cma_generations=6,
    steps=4,
    ensemble=DEFAULT_ENSEMBLE,
    tune_duration=10.0,
)
_PRESETS = {
    "pid": TuneConfig(**_COMMON),
    "smc": TuneConfig(**_COMMON, chatter_weight=0.1, explore_samples=21),
    "npid": TuneConfig(**_COMMON, chatter_weight=1.0, hybrid_fraction=0.75),
    # GPI (ch. 6's future work; pneujax.controllers.gpi): 3 bandwidth-type gains like the PID,
    # observer-based like the NPID, so the NPID's chatter penalty: without one a tuner is free
    # to raise the observer bandwidth ω_o until the command chatters through the valve's noise
    # and delay (the GPI default's own note: ω_o above ~400 1/s oscillates on the test bed).
    # Not measured yet at these counts (the lead's bench run, issue 18 item 4).
    "gpi": TuneConfig(**_COMMON, chatter_weight=1.0),
}
_PRESETS["gpi_full"] = _PRESETS["gpi"]

DEFAULT_EFFORT = 1.0
"""The default ``effort``: the preset counts above as they are. The counts are sized for the
default command's time on a 2-core CPU; they will be resized (this constant stays 1) once the
number of compiled programs drops (issue 22)."""
EFFORT_COUNTS = ("cma_generations", "steps", "explore_samples")
"""The :class:`TuneConfig` fields ``effort`` scales: counts of the search, no shape."""


def scale_counts(config: TuneConfig, effort: float) -> TuneConfig:
    """``config`` with its counts (:data:`EFFORT_COUNTS`) times ``effort``, each rounded to
    the nearest integer and at least 1; an ``explore_samples`` of 0 (no exploration) stays 0.
    ``effort`` 1 returns ``config`` itself.

    Raises:
        ValueError: ``effort`` is not a finite number > 0.
    """
    _check_effort(effort)
    if effort == 1:
        return config
    changes = {}
    for name in EFFORT_COUNTS:
        n = getattr(config, name)
        if n > 0:
            changes[name] = _scaled_count(n, effort)
    return dataclasses.replace(config, **changes)


def _check_effort(effort) -> None:
    """ValueError unless ``effort`` is a finite number > 0 (not a bool)."""
    if isinstance(effort, bool) or not (
        isinstance(effort, int | float) and math.isfinite(effort) and effort > 0
    ):
        raise ValueError(f"effort must be a finite number > 0, got {effort!r}")


def _scaled_count(n: int, factor: float) -> int:
    """``n · factor`` rounded to the nearest integer (halves up), at least 1."""
    return max(1, int(math.floor(n * factor + 0.5)))


# The constrained job (tuning.jobs.CONSTRAINED: the risk with the nominal RMSE and chatter held
# at the thesis' gains' by caps) of a controller, as changes to its preset:
# * NPID: no chatter penalty (chatter_weight 0): the cap already holds the nominal chatter, and
#   the preset's λ = 1 on top made the search trade tracking for chatter below the cap (0.82-
#   0.86x the thesis' Δu RMS). Measured on the NPID's constrained job alone at effort 5, y_d1
#   and y_d2 (experiments/constrained_job.py; held-out p90 x the thesis'): 0.084 / 0.104 with λ = 1,
#   0.067 / 0.077 with λ = 0 (nominal 0.90 / 0.92 -> 0.76 / 0.79, chatter 0.93 / 0.80 of the
#   thesis'); the plain constrained baseline (experiments/constrained_baseline.py, no chatter
#   penalty either) 0.041 / 0.076. In the default command (effort 1) the NPID's picks then
#   have held-out p90 0.05-0.91x the thesis' (y_d2 1.009x before), nominal 0.54-0.92x: 18 of
#   18 cells at or under the thesis' for all three controllers, 9 of 12 sines at or under 0.8x
#   (the PID's and SMC's gains.json unchanged). The SMC keeps its λ = 0.1: its thesis' gains
#   chatter at about 1.9 V, so its cap would let the search drive the valve bang-bang.
_CONSTRAINED = {"npid": {"chatter_weight": 0.0}}

# Where an effort above 1 goes (EFFORT_SPLIT), per controller: the picks on the sines are the
# constrained job's (16 of 18 cells at effort 5), and the w = 1 job's gains are mostly not
# admissible (nominal above the thesis'). So the w = 1 job (and any front weight) runs at effort
# ``1 + (effort - 1) * w1``, and the constrained job's counts are the preset's times ``1 +
# (effort - 1) * f`` per count field ``f``. NPID: w1 = 0.25, CMA-ES generations 3, gradient
# steps 0.25 (at effort 5: w = 1 job 12 generations and 8 steps, constrained job 78 and 8,
# against 30 and 20 each). Measured on the constrained job alone at effort 5 (λ = 0, y_d1 and
# y_d2, held-out p90 x the thesis'): 30 generations + 20 steps 0.067 / 0.077, 60 + 5 (the same
# simulations) 0.047 / 0.076; at generation 30 CMA-ES was still gaining (the w = 1 job's best
# loss fell 27 % from generation 20 to 30) while 20 gradient steps gained 8 %. Work: a
# constrained generation runs 42 rows x 9 plants x 20 s, a w = 1 generation 84 x 8 x 10 s, and
# a gradient step about two generations; in those units the split costs 134 against 149 for
# the uniform effort 5. The whole NPID at effort 5 (``pneujax autotune --controllers npid
# --effort 5``, with the λ = 0 above; against experiments/constrained_baseline.py with
# --generations npid=429, its count alone in 45 s): the picks' held-out p90 0.038 / 0.076 /
# 0.033 / 0.032 x the thesis' on y_d1-y_d4 against the baseline's 0.041 / 0.075 / 0.035 / 0.034
# (3 of 4; 0.066 / 0.899 / 0.085 / 0.097 at the uniform effort 5 without λ = 0), nominal
# 0.30-0.89x on all six. PID and SMC, the same split (``--controllers pid,smc --effort 5``,
# against the baseline's 604 and 633 generations): PID 0.146 / 0.724 / 0.048 / 0.073 against
# 0.817 / 0.812 / 0.822 / 0.833 (4 of 4; 3 of 4 uniform: y_d2 0.872), SMC 0.031 / 0.279 /
# 0.012 / 0.028 against 0.055 / 0.266 / 0.055 / 0.051 (3 of 4, as uniform); held-out p90 and
# nominal <= the thesis' on all 12 cells. The whole ``pneujax autotune --effort 5`` gives those
# gains bit for bit (10 of 12 sines against the baseline; 18 of 18 cells at or under the thesis'
# held-out p90 and nominal RMSE), in 441 s on the loaded 2-core CPU (load average 5-10, 12
# programs compiled, 277 s of it in the background). At effort <= 1 every job runs the preset at
# ``effort`` (the default command's counts do not move). GPI: not measured, uniform.
_SPLIT = {"w1": 0.25, "cma_generations": 3.0, "steps": 0.25}
EFFORT_SPLIT = {"pid": _SPLIT, "smc": _SPLIT, "npid": _SPLIT}
"""``{controller: {"w1": share, count field: factor}}``: how an effort above 1 is spread over a
controller's jobs (the comment above; :func:`effort_split`)."""


def effort_split(controller: str, effort: float) -> tuple[float, dict]:
    """``(effort of the w = 1 and front jobs, {count field: count} of the constrained job)``
    for a run at ``effort`` (:data:`EFFORT_SPLIT`); ``(effort, {})`` for a controller without a
    split, or at ``effort <= 1``.

    Raises:
        ValueError: ``effort`` is not a finite number > 0.
    """
    _check_effort(effort)
    split = EFFORT_SPLIT.get(controller)
    if split is None or effort <= 1:
        return effort, {}
    base, extra = preset(controller), effort - 1
    counts = {
        f: _scaled_count(getattr(base, f), 1 + extra * k)
        for f, k in split.items()
        if f != "w1" and getattr(base, f) > 0
    }
    return 1 + extra * split["w1"], counts


def constrained_overrides(controller: str) -> dict:
    """The :class:`TuneConfig` changes of ``controller``'s constrained job over its preset
    (the comment above; :func:`tuning.jobs.job_config`); ``{}`` for a controller without any.
    An extended name takes its base's."""
    out = _CONSTRAINED.get(controller)
    if out is None:
        try:
            ext = _extension(controller)
        except ValueError:
            ext = None
        out = None if ext is None else _CONSTRAINED.get(ext.base)
    return dict(out or {})


def _extension(controller):
    """The :func:`pneujax.controllers.extension_of` of an extended name (one with ``+`` or
    ``@``); None for any other. ValueError for a malformed extended name."""
    if not (isinstance(controller, str) and ("+" in controller or "@" in controller)):
        return None
    from pneujax.controllers import extension_of

    return extension_of(controller)


# Extended controllers (pneujax.controllers.extend: "<base>[@y<K>[s]][+pva][+coulomb]
# [+spline<N>]"): the base's preset, with
# * the whole run as the tuning loss when there is a learned feedforward (tune_duration None):
#   the spline spans the trajectory's 20 s, and a 10 s loss would leave the coefficients of its
#   second half untouched (zero gradient) and untuned in the reported run;
# * no random exploration: random points in a box of tens to hundreds of entries (the spline's
#   ±5 V per coefficient) are almost all worse than the start, and at n >= 64 the hybrid is the
#   gradient phase alone anyway (TuneConfig.hybrid_gradient_min, tuning.autotune.search_plan).
# The step size is in θ units: 0.2 is 0.2 in log-gain, and 0.2 V for a spline coefficient (its
# box of ±5 V is 10 wide in θ, tuning.space).
# * With a learned feedforward, the gradient phase is Adam with each tuned leaf's step capped
#   at 0.3 in θ (TuneConfig.step_cap, tuning.optim: the spline's coefficients together move at
#   most 0.3 per step, a scalar leaf keeps Adam's step), lr 0.05 for the linear leaves (the
#   feedforward) and 0.2 for the log ones (a base's gains, log_learning_rate), on the exact
#   controllers (smoothing 0: the smoothed steps see the exact loss only every eval_every
#   steps). Why: Adam's first step has norm lr·√n, 2.1 at lr 0.2 and n = 112, where the
#   test-bed loss is back above the start from ~0.4 on (experiments/testbed_gradient.py).
#   Measured with tuning.autotune(method="gradient") itself (experiments/dimension_scaling.py,
#   3 seeds, 20 s warm, a loaded 2-core CPU), against the old lr 0.2 + smoothing: NPID
#   feedforward n = 80/160/112 (test bed) 0.522/1.000/1.000 -> 0.419/0.455/0.881 (same run);
#   the PID rows (log gains at 0.2, a second run) n = 128 0.181 -> 0.206 with half the steps
#   (load), n = 64 test bed 0.741 -> 0.643. Not measured below n = 64 (a hybrid's gradient
#   phase there runs the same settings).
# * 4 starts with step scales 1, 4, 0.4, 1 (TuneConfig.start_step_scales: each start's whole
#   step, rate and cap, times its factor), the random starts varying the base's gains only
#   (tuning.phases.initial_theta: a feedforward starts at zero in every start). Why: the
#   problems disagree on the step that pays, and members are cheap (2 -> 4: +15 % CPU a step).
#   Measured at equal step counts (seed 0; the problems of experiments/dimension_scaling.py;
#   loss relative to the start, 2 starts at scale 1 -> this): NPID feedforward n = 80 nominal
#   y_d2 0.422 -> 0.393 at 100 steps; n = 112 test bed y_d4 0.881 -> 0.847 (both flat from
#   step 40 to 80); n = 160 nominal y_d3 0.642 -> 0.601 at 80; PID + spline n = 64 test bed
#   y_d6 0.684 at 80 -> 0.557 at 70 and 0.473 at 100; n = 128 nominal y_d2 the same 0.458 at
#   step 20 (the first step below full CMA-ES's 20 s loss in both). Chosen on these problems
#   (1 seed): not held out.


def _extended(base: TuneConfig, ext) -> TuneConfig:
    changes = {"explore_samples": 0}
    if ext.spline:
        changes.update(tune_duration=None, learning_rate=0.05, step_cap=0.3, smoothing=0.0,
                       log_learning_rate=0.2, n_starts=4,
                       start_step_scales=(1.0, 4.0, 0.4))  # fmt: skip
    return dataclasses.replace(base, **changes)


def preset(controller: str, robust: bool = True, effort: float = DEFAULT_EFFORT) -> TuneConfig:
    """A copy of the default :class:`TuneConfig` of ``controller``: robust (an ensemble of
    :data:`tuning.robust.DEFAULT_ENSEMBLE` plants around ``PlantParams.test_bed()``), or on the
    nominal plant alone with ``robust=False`` (``ensemble = 0``, the rest unchanged).

    ``effort``: a scale on the preset's counts, CMA-ES generations, gradient steps and explore
    points (:func:`scale_counts`; 1, :data:`DEFAULT_EFFORT`: as they are). It changes no
    array shape, so every effort compiles the same programs. Default counts (effort 1): 6
    CMA-ES generations and 4 gradient steps for every controller, plus 21 random points (3
    batches of the population of 7) for the SMC.

    ``controller``: ``"pid"``, ``"smc"``, ``"npid"``, ``"gpi"``, ``"gpi_full"`` or an extended
    name of one of them (``"npid@y8+pva+spline64"``: the base's preset, adapted as the comment
    above this function says).

    Raises:
        ValueError: no preset for that name (the message lists the valid bases), or an
            ``effort`` that is not a finite number > 0.
    """
    cfg = _PRESETS.get(controller)
    if cfg is None:
        try:
            ext = _extension(controller)
        except ValueError as err:
            raise ValueError(f"no tuning preset for {controller!r}: {err}") from None
        if ext is not None and ext.base in _PRESETS:
            cfg = _extended(_PRESETS[ext.base], ext)
    if cfg is None:
        raise ValueError(
            f"no tuning preset for {controller!r}; valid: {list(_PRESETS)} and their extended "
            "names (base[@y<K>[s]][+pva][+coulomb][+spline<N>])"
        )
    return scale_counts(dataclasses.replace(cfg, ensemble=cfg.ensemble * robust), effort)
