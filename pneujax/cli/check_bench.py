"""``pneujax check-bench``: does the (fitted) plant still explain a run recorded on the bench?

Replays a log the user recorded with an exported controller (the format ``pneujax fit`` reads,
:mod:`pneujax.logs`: ``t,u,y,p1,p2``; the pressures are needed here) against the plant
``--plant`` / ``--preset`` and reports:

* **tracking**: the measured RMSE of ``y − y_d`` on the log next to the simulated RMSE of the
  same controller and gains on the same reference (``--trajectory`` or ``--trajectory-file``,
  sampled at the log's sample time, as many samples as the log), on the plant, with its sensors;
* **prediction**: from each logged sample ``k`` the plant integrates ``h`` samples with the
  logged commands ``u_k … u_{k+h−1}`` and its position is compared with the logged ``y_{k+h}``:
  the one-step-ahead error (``h = 1``) and the error over ``--horizon`` (0.1 s). The state at
  ``k``: ``y, p1, p2`` as logged; the unmeasured velocity from a *causal* least-squares line
  through the logged positions ``y_{k−w} … y_k`` (``w = --velocity-window``, 5; causal, so the
  positions being predicted are never used, unlike the centred window of the fit's start
  guess); the valve's delay line from the logged commands before ``k``; the spool at the
  command it was last given, at rest; the LuGre bristles at their steady state for that
  velocity (as :mod:`pneujax.fit` guesses a segment start). These unmeasured states and the
  sensors' quantum and noise give an error even with the true plant, so each figure is judged
  against the same statistic on the plant's **own** simulated run (its closed-loop run above,
  through its sensors): their ratio says whether the plant still predicts the bench.

  Over one sample (1.5 ms) the position moves by ``v·dt`` plus ``a·dt²/2`` of a few µm: the
  one-step error is dominated by the 5 µm encoder quantum and the velocity estimate, and barely
  sees a 20 % error in ``M`` or ``Fc`` (measured: ratio 0.93 on such a plant). Over 0.1 s it
  does (ratio 5.6). So the rule uses the horizon's ratio, and the one-step figure is reported.

The rule (configurable): the plant no longer explains the bench when the prediction error over
the horizon exceeds ``--max-prediction-ratio`` (default 2) times the plant's own, or when the
measured RMSE is more than ``--max-rmse-ratio`` (default 1.5) times the simulated one or less
than its inverse. Then one line starting ``the plant no longer explains the bench`` is printed
and the exit code is 1 (as ``cmp``), so that a script knows a re-fit (``pneujax fit``) is due;
otherwise 0. Bad input (a log without pressures, an unknown trajectory, a gains file for another
controller) is one line and exit code 2.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .common import CLIError, parse_controllers, parse_trajectories, positive_float, positive_int
from .inputs import (
    add_plant_arg,
    add_trajectory_file_arg,
    load_gains_arg,
    load_plant_arg,
    load_trajectory_file_arg,
    plant_label,
)


class BenchCheck(NamedTuple):
    """What :func:`check_log` finds (m).

    Attributes:
        rmse_measured: RMSE of the logged ``y − y_d``.
        rmse_simulated: RMSE of the simulated run on the plant.
        step_log: RMS one-step position prediction error on the log.
        step_self: The same on the plant's own simulated run.
        horizon_log: RMS prediction error over the horizon on the log.
        horizon_self: The same on the plant's own simulated run.
    """

    rmse_measured: float
    rmse_simulated: float
    step_log: float
    step_self: float
    horizon_log: float
    horizon_self: float

    @property
    def rmse_ratio(self) -> float:
        return self.rmse_measured / self.rmse_simulated

    @property
    def step_ratio(self) -> float:
        return self.step_log / self.step_self

    @property
    def horizon_ratio(self) -> float:
        return self.horizon_log / self.horizon_self

    def verdict(self, max_prediction_ratio: float, max_rmse_ratio: float) -> str | None:
        """None if the plant explains the log, else why not (one phrase)."""
        why = []
        if not self.horizon_ratio <= max_prediction_ratio:
            why.append(
                f"prediction error {self.horizon_ratio:.2f}x the plant's own "
                f"(limit {max_prediction_ratio:g}x)"
            )
        r = self.rmse_ratio
        if not (1.0 / max_rmse_ratio <= r <= max_rmse_ratio):
            why.append(f"measured RMSE {r:.2f}x the simulated (limit {max_rmse_ratio:g}x)")
        if not all(map(math.isfinite, self)):
            why.append("non-finite figures")
        return "; ".join(why) or None


def _causal_velocity(t, y, w: int) -> np.ndarray:
    """Least-squares slope (m/s) of ``y`` over ``k−w .. k`` at every ``k`` (fewer samples at the
    start; 0 at ``k = 0``)."""
    v = np.zeros_like(y)
    for k in range(1, y.size):
        lo = max(0, k - w)
        tt = t[lo : k + 1] - t[lo : k + 1].mean()
        yy = y[lo : k + 1]
        v[k] = float(np.sum(tt * (yy - yy.mean())) / np.sum(tt * tt))
    return v


def prediction_error(t, u, y, p1, p2, params, substeps: int = 2, window: int = 5,
                     horizon: int = 1) -> float:  # fmt: skip
    """RMS of ``y_{k+h} − ŷ_{k+h}`` (m) over ``k = window … n−1−h``: ``ŷ_{k+h}`` the plant's
    ``h = horizon`` samples from the logged state at ``k`` with the logged commands
    ``u_k … u_{k+h−1}`` (module docstring); ``horizon = 1`` is the one-step-ahead error."""
    import jax
    import jax.numpy as jnp

    from ..fit import _bristle
    from ..params import MAX_DELAY
    from ..plant import PlantState, plant_step, spool_discretisation

    t, u, y, p1, p2 = (np.asarray(a, float) for a in (t, u, y, p1, p2))
    dt = float(np.median(np.diff(t)))
    v = _causal_velocity(t, y, window)
    _, guess = _bristle(params)
    z = np.array([guess(float(x)) for x in v])
    n = y.size
    if n <= window + horizon:
        raise CLIError(f"the log has {n} samples, fewer than the window plus the horizon")
    hist = np.zeros((n, MAX_DELAY))
    for j in range(MAX_DELAY):  # u_hist[k] = [u_{k-1}, u_{k-2}, ...], 0 V before the log
        hist[j + 1 :, j] = u[: n - j - 1]
    d = int(round(float(params.delay)))
    s = hist[:, d] if d < MAX_DELAY else hist[:, -1]  # the command the spool was last given
    ks = np.arange(window, n - horizon)
    cols = (y, v, p1, p2, z, s, np.zeros(n), hist)
    state = PlantState(*(jnp.asarray(a[ks]) for a in cols))
    u_seq = jnp.asarray(np.stack([u[ks + i] for i in range(horizon)], axis=1))
    spool = spool_discretisation(params, dt / substeps)

    def run(x, us):
        def body(x, uk):
            return plant_step(x, uk, params, dt, substeps, "ros2", spool), None

        return jax.lax.scan(body, x, us)[0].y

    pred = np.asarray(jax.jit(jax.vmap(run))(state, u_seq))
    e = y[ks + horizon] - pred
    return float(np.sqrt(np.mean(e * e)))


def check_log(log, params, controller: str, gains, reference, substeps: int = 2,
              window: int = 5, horizon: int = 67) -> BenchCheck:  # fmt: skip
    """The figures of :class:`BenchCheck` for a :class:`pneujax.logs.Log` with pressures.

    Args:
        log: The bench's log.
        params: The plant (e.g. fitted).
        controller: The controller that ran on the bench.
        gains: Its gains.
        reference: The :class:`pneujax.Reference` it tracked.
        substeps: Integrator steps per sample.
        window: Samples of the causal velocity estimate.
        horizon: Samples of the longer prediction (67: 0.1 s at 1.5 ms).
    """
    import jax.numpy as jnp

    from .. import simulate
    from ..export._verify import measured_inputs

    dt, n = log.dt, log.n
    ref = np.asarray(reference.sample(dt, (n + 0.5) * dt))[:n]
    if ref.shape[0] < n:
        raise CLIError(f"reference {reference.name!r} gives {ref.shape[0]} samples, log has {n}")
    rmse_meas = float(np.sqrt(np.mean((log.y - ref[:, 0]) ** 2)))
    y0 = reference.start_position()
    res = simulate(controller, gains, (jnp.asarray(ref), y0), params, dt=dt, substeps=substeps)
    meas = measured_inputs(res, params)
    t = np.arange(n) * dt
    own = (t, np.asarray(res.u), meas[:, 0], meas[:, 1], meas[:, 2])
    bench = (log.t, log.u, log.y, log.p1, log.p2)
    figs = [
        prediction_error(*data, params, substeps, window, h)
        for h in (1, horizon)
        for data in (bench, own)
    ]
    return BenchCheck(rmse_meas, float(res.rmse), *figs)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "check-bench",
        help="check that the plant still explains a run recorded on the bench (exit 1: re-fit)",
        description="Replay a bench log (t,u,y,p1,p2) of an exported controller against the "
        "plant: measured vs simulated RMSE and the prediction error; exit 1 when the plant no "
        "longer explains the bench.",
    )
    p.add_argument("--log", required=True, metavar="CSV", help="bench log t,u,y,p1,p2 (s,V,m,Pa)")
    p.add_argument("--controller", required=True, help="the controller that ran (e.g. npid)")
    p.add_argument(
        "--gains",
        default=None,
        metavar="FILE",
        help="its gains JSON (default: the thesis' gains of --trajectory)",
    )
    p.add_argument(
        "--mode", default="per_trajectory", choices=["per_trajectory", "shared"],
        help="which gain set of the gains file (default per_trajectory)",
    )  # fmt: skip
    p.add_argument("--trajectory", default=None, help="the reference tracked (default yd1)")
    add_trajectory_file_arg(p)
    add_plant_arg(p, "the plant checked")
    p.add_argument(
        "--horizon", type=positive_float, default=0.1,
        help="prediction horizon of the rule, s (default 0.1)",
    )  # fmt: skip
    p.add_argument(
        "--max-prediction-ratio", type=positive_float, default=2.0,
        help="flag when the prediction error over the horizon on the log exceeds this many "
        "times the plant's own on its simulated run (default 2)",
    )  # fmt: skip
    p.add_argument(
        "--max-rmse-ratio", type=positive_float, default=1.5,
        help="flag when measured/simulated RMSE is above this or below its inverse (default 1.5)",
    )  # fmt: skip
    p.add_argument(
        "--velocity-window", type=positive_int, default=5,
        help="samples of the causal velocity estimate (default 5)",
    )  # fmt: skip
    p.add_argument("--substeps", type=positive_int, default=2, help="integrator substeps (2)")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..logs import load_log
    from ..references import get_reference

    (controller,) = parse_controllers(args.controller)
    params = load_plant_arg(args)
    files = load_trajectory_file_arg(args, params)
    if files and args.trajectory is not None:
        raise CLIError("give --trajectory or --trajectory-file, not both")
    if len(files) > 1:
        raise CLIError("check-bench takes one --trajectory-file")
    if files:
        reference, name = files[0], files[0].name
    else:
        (name,) = parse_trajectories(args.trajectory or "yd1")
        reference = get_reference(name)
    if args.max_rmse_ratio < 1:
        raise CLIError(f"--max-rmse-ratio must be >= 1, got {args.max_rmse_ratio:g}")
    try:
        log = load_log(args.log)
    except ValueError as err:
        raise CLIError(str(err)) from None
    if log.p1 is None or log.p2 is None:
        raise CLIError(f"{args.log}: the prediction needs the columns p1 and p2")
    gains = load_gains_arg(args, controller, name)
    h = max(1, int(round(args.horizon / log.dt)))
    chk = check_log(log, params, controller, gains, reference, args.substeps,
                    args.velocity_window, h)  # fmt: skip
    print(
        f"check-bench: {controller} on {name}, {plant_label(args)}, log {args.log} "
        f"({log.n} samples, {log.dt * 1e3:g} ms)"
    )
    print(
        f"  tracking RMSE: measured {chk.rmse_measured * 1e3:.4g} mm, simulated "
        f"{chk.rmse_simulated * 1e3:.4g} mm (ratio {chk.rmse_ratio:.3f}; limits "
        f"{1 / args.max_rmse_ratio:.3g}..{args.max_rmse_ratio:g})"
    )
    print(
        f"  one-step position prediction error (RMS): log {chk.step_log * 1e6:.4g} um, plant's "
        f"own run {chk.step_self * 1e6:.4g} um (ratio {chk.step_ratio:.3f})"
    )
    print(
        f"  prediction error over {h} samples ({h * log.dt:g} s): log {chk.horizon_log * 1e6:.4g}"
        f" um, plant's own run {chk.horizon_self * 1e6:.4g} um (ratio {chk.horizon_ratio:.3f};"
        f" limit {args.max_prediction_ratio:g})"
    )
    why = chk.verdict(args.max_prediction_ratio, args.max_rmse_ratio)
    if why is not None:
        print(f"the plant no longer explains the bench: {why}; re-fit it (pneujax fit)")
        return 1
    print("the plant explains the bench")
    return 0
