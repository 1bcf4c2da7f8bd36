"""What the gradient sees on the test-bed plant: a line scan along it and its noise over keys.

Issue 23, item 3's first ask (measurement only). On :meth:`pneujax.PlantParams.test_bed` (sensor
noise drawn from the run's key, encoder and pressure quantisation, LuGre friction on) the
shipped gradient method made no progress on an extended NPID with ~100 feedforward parameters
while CMA-ES did. This script looks at the loss the tuner differentiates, without the tuner:

* **Problem.** One trajectory (``--trajectory``, y_d1), a ``--duration`` s run (10 s), 1
  substep, the exact controllers (no smoothing), the RMSE relative to the start's. Two
  controllers: the plain NPID (its ``tunable`` gains, log scale) and ``npid+pva+coulomb+
  spline96`` with the base's 10 gains fixed at Table 5.3's and the 100 feedforward parameters
  tuned (``ff.*``, linear scale), both in the tuner's ``θ`` coordinates
  (:func:`tuning.space.make_space`, band 100: ``θ = log g`` for a log leaf, ``θ = v / s`` with
  ``s`` the box's width over 10 for a linear one).
* **Plants.** ``test_bed()``, and ``smooth``: the same with the non-smooth effects off
  (``p_noise = p_quantum = y_quantum = 0``, ``Fc = Fs = 0``: no LuGre friction; the dead band,
  delay, spool and leaks stay).
* **(1) Line scan.** ``L(θ0 + α d)/L(θ0)`` for ``d = −g/|g|`` (``g``: the gradient at ``θ0`` with
  the sensor-noise key the tuner uses, key 0, :func:`pneujax.plant.default_key`), 41 ``α``
  from 1e-6 to 1e-1 (θ units; ``--alpha-max``), and the first-order prediction
  ``1 − α |g| / L0``. On ``test_bed()`` also the same scan with the loss averaged over
  ``--keys-avg`` keys (every point the same keys).
  A loss that is flat (exactly equal) at small ``α`` is piecewise flat; one whose decrease
  does not follow the prediction at small ``α`` has a gradient that is not its slope.
* **(2) Noise across keys.** ``g_k`` for ``--keys`` keys (0 … K−1): the cosine of each ``g_k``
  to their mean, ``|g_k| / |mean|``, and the cosine of key 0's gradient to the smooth plant's.

Every batch is one vmapped program (a flat vmap over ``(θ, key)`` pairs for the losses, one over
keys for the gradients); the plants are arguments, so the two plants share the programs.

Run from the repository root: ``PYTHONPATH=. python experiments/testbed_gradient.py`` (about
1–3 min on a loaded 2-core CPU; ``--duration 2 --keys 4`` for a quick check).

Measured (2-core CPU under load, default arguments, 21:58 UTC run, ~2 min; numbers of that run):

* **The gradient is not noisy across keys.** Over 16 sensor-noise keys the cosine of each
  key's gradient to the mean is ≥ 0.998 (NPID) and 1.000 (extended, n = 100); the norms agree
  within 0.93–1.13 (NPID) and 0.99–1.01 (extended). The start RMSE varies by 0.2 % over keys.
* **The gradient is a true descent direction on the test bed** at the scale a step takes: along
  ``−g/|g|`` the test-bed loss follows the first-order prediction from α ≈ 1e-3 on (extended:
  0.99509 vs 0.99523 at α = 1e-2, 0.95438 vs 0.95232 at α = 1e-1; NPID 0.98977 vs 0.98966 at
  1e-2), and still falls at α = 0.1 (the NPID's turns up after 7.5e-2).
* **The loss is not piecewise flat but rough at a small scale**: no two neighbouring scan points
  are equal (0/40), but below α ≈ 3e-4 a fixed key's loss jitters by about ±2e-4 relative
  (12–18 % of the points at α ≤ 1e-4 lie below L0 against 100 % on the smooth plant); averaging
  8 keys cuts the jitter to about ±5e-5 (47–65 % below L0).
* **Turning the plant's non-smooth effects off changes the problem**: the smooth plant's
  gradient has cosine 0.17 to the test bed's on the NPID gains (0.99 on the feedforward).

* **How far the line goes** (``--alpha-max 3 --points 21 --keys 2 --keys-avg 2``, 22:37 UTC):
  along ``−g/|g|`` the extended NPID's test-bed loss is lowest near α = 0.32 (0.881), 0.891 at
  0.68, then 22.5x the start at α = 1.42 and 107x at 3; the NPID's is 0.937 at 0.07, 0.97 at
  0.32, 1.09 at 0.68. Adam's first step moves every entry by about the learning rate, a step
  of norm ≈ lr·√n in θ: 0.2·√100 = 2 for the extended NPID at its preset's lr 0.2, past the
  blow-up at 1.4.

* **On the dimension-scaling table's test-bed problem it is another story** (issue 23's
  method work; ``--trajectory yd4 --spline 108 --extended-only --keys 8 --keys-avg 2 --points
  16 --alpha-max 3``, 00:15 UTC, load average ~18): ``npid+pva+coulomb+spline108`` on y_d4
  (the 3 cm sine, start RMSE 2.46 mm, the sensor noise and the 5 µm encoder step no longer
  small against it), n = 112. The gradient now *is* key-driven: cos(g_k, mean) over 8 keys
  min −0.87, median −0.07, max 0.92, |g_k|/|mean| median 1.5 (0.39–23.9). Along key 0's own
  −g/|g| the key-0 loss (what the tuner minimises: one fixed key) falls to 0.978 at α = 0.15
  and is back at 1.0007 at 0.41, 1.12 at 1.1; along Adam's first-step direction −sign(g)/√n
  ("tb adam dir") 0.987 at 0.15, 0.992 at 0.41, 1.04 at 1.1; the 8-key mean direction with the
  loss averaged over 2 keys 0.990 at 0.056. So the step that pays is ~0.15 in θ (norm), 14x
  below Adam's first step at the preset's lr 0.2 (0.2·√112 = 2.1), and the key-0 descent is
  partly a fit to key 0's noise (a direction the other keys do not share).

Reading: the gradient on ``test_bed()`` is usable as it is; it is neither noise-driven nor
zero. A no-progress run is then the method's doing, most likely its step size (a first step of
norm ~2 lands where the loss is 20-100x the start), not the gradient's. Of the three
remedies, smoothing the plant's own effects would tune another plant (cos 0.17 on the NPID
gains); averaging keys buys nothing for the direction (cos ≥ 0.998) and only lowers the exact
loss's jitter, which matters where steps are below ~1e-3 in θ or the best-so-far is decided by
differences under ~2e-4; the controllers' smooth surrogate is what to keep annealing, with a
step whose norm stays between the jitter scale (~1e-3 in θ) and where the line turns up (~0.3
here): e.g. a learning rate scaled as 1/√n, or a cap on the step's norm. (Adam's step follows
sign(g), not this line: the scale is the point, to be checked in the tuner itself.) Checked in
the tuner: ``experiments/dimension_scaling.py`` (``TuneConfig.step_cap``, :mod:`tuning.optim`).
Where the tracking error is as small as the sensor's effects (y_d4 above), one key's gradient
is partly noise: averaging keys in the loss would be the remedy there (not done: the tuner's
loss has one fixed key).

Checked in the tuner (round 5, ``experiments/dimension_scaling.py``'s docstring): a gradient
averaged over 4 keys (key 0's loss kept as the judged one) ends where the one-key gradient
does (0.845 against 0.847 at 100 steps, 1.5x the CPU a step), and the one-key gradient's
gain is not a fit to key 0: its best gains are 0.850 (0.849-0.851) of the start on keys 1-7
against 0.847 on key 0. It is CMA-ES's that is: a full CMA-ES run of 1000 generations ends
at 0.747 on key 0 and 0.943 (0.766-1.071) on keys 1-7.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import pneujax  # noqa: E402

pneujax.enable_compiled_cpu_loops()  # as the CLI does

from pneujax import PlantParams, reference_arrays, tracking_rmse  # noqa: E402
from pneujax.controllers import get_controller, reference_gains, replace_leaves  # noqa: E402
from tuning.space import make_space  # noqa: E402

EXT_FIELDS = ("ff.k_v", "ff.k_a", "ff.k_j", "ff.fc_ff", "ff.spline")


def smooth_plant(p: PlantParams) -> PlantParams:
    """``p`` with sensor noise, quantisation and LuGre friction off."""
    return p.replace(p_noise=0.0, p_quantum=0.0, y_quantum=0.0, Fc=0.0, Fs=0.0)


def make_case(name, fields, traj, duration):
    """``(θ0, loss_pairs, grads)``: the start and two jitted batch functions."""
    space = make_space(name, (traj,), band=100.0, fields=fields)
    base = reference_gains(name, traj)
    ctrl = get_controller(name)
    ref, y0 = reference_arrays(traj, duration=duration)
    is_log = jnp.asarray(space.is_log)
    scale = jnp.asarray(space.scale_vector)
    plain = space.plain and name == ctrl.name and "+" not in name

    def gains_of(theta):
        v = jnp.where(is_log, jnp.exp(theta), theta * scale)
        if plain:
            return base._replace(**{f: v[i] for i, f in enumerate(space.fields)})
        out, o = {}, 0
        for f, shape, n in zip(space.fields, space.shapes, space.sizes, strict=True):
            out[f] = v[o] if shape == () else v[o : o + n].reshape(shape)
            o += n
        return replace_leaves(base, out)

    def rmse(theta, key, params):
        return tracking_rmse(name, gains_of(theta), ref, y0, params, substeps=1, key=key)

    loss_pairs = jax.jit(jax.vmap(rmse, in_axes=(0, 0, None)))
    grads = jax.jit(jax.vmap(jax.value_and_grad(rmse), in_axes=(None, 0, None)))
    theta0 = jnp.asarray(np.clip(space.theta_of(base), space.log_lo, space.log_hi))
    return theta0, loss_pairs, grads, space.size


def cos(a, b):
    return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def scan_table(alphas, rows, pred):
    """Print the line scan: one column per plant / averaging."""
    names = list(rows)
    print(f"{'alpha':>9} " + " ".join(f"{n:>14}" for n in names) + f" {'1st-order tb':>14}")
    for i, a in enumerate(alphas):
        vals = " ".join(f"{rows[n][i]:14.9f}" for n in names)
        print(f"{a:9.2e} {vals} {pred[i]:14.9f}")


def flat_count(r):
    """Number of consecutive scan points with exactly equal loss."""
    return int(np.sum(np.diff(r) == 0.0))


def run(args):
    keys = jax.vmap(jax.random.key)(jnp.arange(args.keys))
    alphas = np.logspace(-6, np.log10(args.alpha_max), args.points)
    tb, sm = PlantParams.test_bed(), smooth_plant(PlantParams.test_bed())
    findings = []
    extended = f"npid+pva+coulomb+spline{args.spline}"
    cases = [("npid", "npid", None), ("extended", extended, EXT_FIELDS)]
    for label, name, fields in cases[1:] if args.extended_only else cases:
        t0 = time.perf_counter()
        theta0, loss_pairs, grads, n = make_case(name, fields, args.trajectory, args.duration)
        # (2) gradients over keys, both plants (the smooth plant has no noise: one key suffices,
        # the batch is the same program).
        v_tb, g_tb = (np.asarray(x) for x in grads(theta0, keys, tb))
        v_sm, g_sm = (np.asarray(x) for x in grads(theta0, keys[:1], sm))
        mean = g_tb.mean(axis=0)
        cosines = [cos(g, mean) for g in g_tb]
        ratios = np.linalg.norm(g_tb, axis=1) / np.linalg.norm(mean)
        print(f"\n== {label}: {name}, n = {n}, {args.trajectory}, {args.duration:g} s, 1 substep")
        print(f"start RMSE: test_bed key 0 {v_tb[0]:.6e} m (keys: {v_tb.min():.6e} .. "
              f"{v_tb.max():.6e}), smooth {v_sm[0]:.6e} m")  # fmt: skip
        print(f"gradient over {args.keys} keys (test_bed): cos(g_k, mean) "
              f"min {min(cosines):.3f} median {np.median(cosines):.3f} max {max(cosines):.3f}; "
              f"|g_k|/|mean| median {np.median(ratios):.2f} (min {ratios.min():.2f}, "
              f"max {ratios.max():.2f}); cos(g_0, g_smooth) {cos(g_tb[0], g_sm[0]):.3f}; "
              f"cos(mean, g_smooth) {cos(mean, g_sm[0]):.3f}")  # fmt: skip
        # (1) line scans along -g of key 0 (what the tuner sees), and along -g_smooth.
        rows, pred = {}, None
        for pl, params, g, k in (
            ("test_bed", tb, g_tb[0], None),
            ("tb adam dir", tb, np.sign(g_tb[0]), None),
            (f"tb {args.keys_avg}-key avg", tb, mean, args.keys_avg),
            ("smooth", sm, g_sm[0], None),
        ):
            d = -g / np.linalg.norm(g)  # "tb adam dir": -sign(g)/√n, Adam's first step
            th = theta0[None, :] + alphas[:, None] * d[None, :]
            if k is None:
                l0 = v_sm[0] if pl == "smooth" else v_tb[0]
                vals = np.asarray(loss_pairs(jnp.asarray(th), jnp.tile(keys[:1], len(alphas)),
                                             params))  # fmt: skip
            else:  # the mean gradient's direction, the loss averaged over k keys
                kk = jnp.tile(keys[:k], len(alphas))
                tt = jnp.repeat(jnp.asarray(th), k, axis=0)
                vals = np.asarray(loss_pairs(tt, kk, params)).reshape(len(alphas), k).mean(1)
                l0 = float(v_tb[:k].mean())
            rows[pl] = vals / l0
            if pl == "test_bed":
                pred = 1.0 - alphas * np.linalg.norm(g) / l0
        print("line scan L(theta0 + alpha d)/L0, d = -g/|g| (the column's own gradient):")
        scan_table(alphas, rows, pred)
        for pl, r in rows.items():
            best = int(np.argmin(r))
            small = alphas <= 1e-4
            slope_ok = np.mean(r[small] < 1.0)
            findings.append(
                f"{label} {pl}: best {r[best]:.6f} at alpha {alphas[best]:.1e}; points below "
                f"L0 at alpha <= 1e-4: {100 * slope_ok:.0f}%; exactly flat neighbours "
                f"{flat_count(r)}/{len(r) - 1}"
            )
        print(f"({time.perf_counter() - t0:.1f} s)")
    print("\nFindings:")
    for f in findings:
        print("  " + f)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="yd1")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--keys", type=int, default=16)
    ap.add_argument("--keys-avg", type=int, default=8)
    ap.add_argument("--points", type=int, default=41)
    ap.add_argument("--alpha-max", type=float, default=0.1, help="largest step, theta units")
    ap.add_argument("--spline", type=int, default=96, help="extended NPID's spline size (96)")
    ap.add_argument("--extended-only", action="store_true", help="skip the plain NPID")
    run(ap.parse_args())


if __name__ == "__main__":
    main()
