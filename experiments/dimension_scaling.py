"""Where gradients win: the shipped gradient method against CMA-ES at n >= 64, at equal warm time.

Issue 23's measurement, as a user runs it: the gradient side is :func:`tuning.autotune` itself
(``method="gradient"``, ``time_budget`` = the budget, a warm second call: one short call of the
same shapes first compiles every program), not a private loop. Against it, pycma's full and
separable CMA-ES (``CMA_diagonal``) from the same start, σ0 0.5 in θ units, population
``4 + ⌊3 ln n⌋``, every generation one vmapped exact evaluation
(:meth:`tuning.objective.Problem.exact_loss`), bounds = the box, for the same wall time.

Problems (``PROBLEMS``; 10 s runs, 1 integrator substep, band 100, the tuner's θ coordinates):
learned-feedforward extensions (:mod:`pneujax.controllers.extend`) of the NPID (its 10 base gains
fixed at Table 5.3's, the ``ff.*`` leaves tuned) and of the PID (its 3 gains tuned too), on other
trajectories than y_d1 (what the presets and the previous version of this script were sized on)
and on :meth:`pneujax.PlantParams.test_bed` (sensor noise from the run's fixed key,
quantisation, LuGre friction):

========================  ===  ====  ==========
problem                   n    traj  plant
========================  ===  ====  ==========
npid+pva+coulomb+spline76  80  yd2   nominal
npid+pva+coulomb+spline156 160 yd3   nominal
npid+pva+coulomb+spline108 112 yd4   test_bed
pid+spline125              128 yd2   nominal
pid+spline61               64  yd6   test_bed
pid+spline125              128 yd5   test_bed
npid+pva+coulomb+spline156 160 yd1   test_bed
========================  ===  ====  ==========

The last two were added after the 190bc9b table below (held out: chosen before any run on
them, on trajectories no other row uses), to see whether the gradient's lead at n >= 128 on
the nominal plant holds on the test bed; the first five are as they were.

The loss: the exact RMSE of the best gains found, relative to the start's (the thesis' gains,
zero feedforward), on the tuning run itself (10 s, 1 substep); for the gradient it is
``TuneResult.rmse_per_trajectory / rmse_thesis`` with ``report_substeps = 1`` (the same run), for
CMA-ES the best told loss. Chatter weight 0 for all (the RMSE alone).

Gradient configurations (``--gradient``, comma list of ``GRADIENT_CONFIGS`` keys; each on top of
the base's preset with ``method="gradient"``, ``steps`` 30 as the schedule's length,
``time_budget`` = the budget so the steps are open-ended): ``preset`` (the default: the preset
as shipped, nothing overridden; now 4 starts at step scales 1, 4, 0.4, 1,
:mod:`tuning.presets`), ``adam`` (the presets' gradient phase
before :mod:`tuning.optim`: Adam at lr 0.2, the smoothing annealed from 0.3, no cap),
``capped`` (lr 0.05, each tuned leaf's step capped at 0.3 in θ, exact controllers) and
``capped-log`` (the same with the log-scale leaves at lr 0.2: what the presets of a learned
feedforward now run, :mod:`tuning.presets`; on the NPID rows, whose tuned leaves are all
linear, it is ``capped``, the same program), plus the variants the choice was made from (8 s,
1 seed, under load; see the end).

On the test-bed rows (``--heldout-keys K``, 8; 0: off) also the best gains' loss on sensor-noise
keys 1 … K, each relative to the start's on the same key, their mean (median over seeds), and
its ratios gradient / separable and / full, computed after each timed run: key 0 is the
one every method tunes and is judged on, and a gain that holds on other keys is one that does
not come from fitting key 0's noise (the round-5 note below). The PID reads no pressure sensor
and the encoder has no noise, so on the PID rows these equal the key-0 numbers.

Per problem and method: the median over seeds of the final loss [min–max], the ratios of the
medians gradient / separable and gradient / full, and the time the gradient (median over
seeds of the first record at or below the target) needs to reach full CMA-ES's median loss at
the budget (``—``: never within the budget). Methods run interleaved per seed (gradient, sep,
full, ...), so a slow spell of the machine hits all of them. Writes ``dimension_scaling.md``
and ``.csv`` into ``--out``.

Run from the repository root: ``PYTHONPATH=. python experiments/dimension_scaling.py`` (the
issue's run: 3 seeds, 20 s, seven problems; the five took 17 min alone at 190bc9b, so about
24 min alone, each problem about 3.5 min: 9 runs of 20 s and its warm-up). A short check:
``--problems 0 --seeds 1 --budget 3``.

**Measured** (``--seeds 3 --budget 20``, then named ``--gradient preset,capped``, where
``preset`` was the ``adam`` of today's script; 00:27–00:54 UTC, a 2-core CPU shared with four
other engineers' jobs, load average 11–20 throughout, so the counts move by up to 2x between
seeds; the methods ran interleaved per seed; the gradient's 20 s include its call's set-up,
warm-up steps and final report, CMA-ES's only its loop). Final loss, median over the seeds
(gradient records or CMA-ES generations, median):

======================  ===  ===========  ===========  ===========  ===========
problem                 n    adam         capped       sep CMA-ES   full CMA-ES
======================  ===  ===========  ===========  ===========  ===========
npid spline76 yd2       80   0.522 (112)  0.419 (116)  0.393 (370)  0.644 (65)
npid spline156 yd3      160  1.000 (91)   0.455 (110)  1.000 (265)  1.000 (51)
npid spline108 yd4 tb   112  1.000 (86)   0.881 (109)  0.907 (290)  1.000 (93)
pid+spline125 yd2       128  0.181 (111)  0.187 (115)  0.386 (433)  0.482 (103)
pid+spline61 yd6 tb     64   0.741 (127)  0.829 (102)  0.525 (325)  0.611 (84)
======================  ===  ===========  ===========  ===========  ===========

Spread [min–max] over the 3 seeds, same rows: adam 0 on every row (start 0 wins); capped
0.416–0.422, 0, 0, 0.186–0.193, 0.712–0.888; sep 0.392–0.396, 0, 0.869–0.969, 0.184–0.389,
0.519–0.562; full 0.634–0.699, 0, 0, 0.462–0.504, 0.582–0.618. Ratios of the medians, capped /
sep and capped / full: 1.07 / 0.65, 0.46 / 0.46, 0.97 / 0.88, 0.48 / 0.39, 1.58 / 1.36 (adam:
1.33 / 0.81, 1.00 / 1.00, 1.10 / 1.00, 0.47 / 0.37, 1.41 / 1.21). Time for capped to reach full
CMA-ES's 20 s median: 1.4, (1.0)*, (0.9)*, 5.6 (seeds 4.6, 9.0, 5.6), never (adam at n = 128:
4.7 s).

(*) full CMA-ES never left the start there: any first record reaches it.

Against the targets (gradient median ≤ 0.9x separable and ≤ 0.8x full on ≥ 4 of 5; at n ≥ 128
full CMA-ES's 20 s loss within 4 s): ``capped`` meets both ratios on 2 of 5 (n = 160 and 128),
meets the full ratio alone on n = 80 (0.65; 1.07x separable), and loses on the two test-bed rows
(0.97 / 0.88 on the NPID, 1.58 / 1.36 on the PID); ``adam`` meets them on 1 of 5. Time to full's
loss at n = 128: 5.6 s (``adam`` 4.7 s), not within 4 s. What ``capped`` changes: on the three
NPID rows (only linear feedforward leaves tuned) 0.52 → 0.42, 1.00 → 0.46, 1.00 → 0.88, the
first two above CMA-ES's reach; on the PID rows (3 log gains beside the spline) it is no better
than ``adam`` (0.187 against 0.181; 0.83 against 0.74), as its lr 0.05 also slows the PID's
gains. Hence ``capped-log`` (the log gains at lr 0.2, ``TuneConfig.log_learning_rate``), run on
the PID rows in a second run (``--problems 3,4 --gradient capped-log``, 00:55–01:03 UTC, load
average 16–18; the gradient got about half the records of the first run):

=====================  ===  =======================  ===================  ===================
problem                n    capped-log               sep CMA-ES           full CMA-ES
=====================  ===  =======================  ===================  ===================
pid+spline125 yd2      128  0.206 [0.198–0.218] (49)  0.405 [0.351–0.407]  0.491 [0.462–0.514]
pid+spline61 yd6 tb    64   0.643 [0.643–0.684] (48)  0.526 [0.526–0.562]  0.610 [0.561–0.619]
=====================  ===  =======================  ===================  ===================

capped-log / sep and / full: 0.51 / 0.42 and 1.22 / 1.05; time to full's 20 s loss at n = 128:
8.7 s (9.6, 8.5, 8.7). With the NPID rows of ``capped``, the preset's method now meets both
target ratios on 2 of 5 (n = 160, 128), the full-CMA-ES ratio alone on n = 80, and loses on both
test-bed rows (less than before on the PID's: 1.22x separable against 1.41x for ``adam``).
Not met: ≥ 4 of 5, and full CMA-ES's loss within 4 s at n ≥ 128.

The gradient's seeds differ only through the second start (``start_spread``
around the thesis' gains); on most rows start 0 (the thesis' gains) wins, so its spread is 0.
On the test bed's y_d4 the gradient follows the fixed key's noise in part
(``experiments/testbed_gradient.py``); the loss every method is judged on has that same key.

Development runs (8 s, 1 seed, load average 10–20; the first three rounds capped a member's
whole step, ``step_cap_groups="member"``, before the cap per leaf existed): on the test-bed
NPID (n = 112) lr 0.2 + cap 0.3 with smoothing 0.957 (6 s), exact 0.877, exact with 1 start
0.915, lr 0.03 uncapped 0.872, lr 0.05 + cap 0.875, lr 0.02 + cap 0.893, lr 0.05 + cap with
smoothing 0.952 (CMA-ES 0.977–1.0); npid spline76: lr 0.2 + cap exact 0.480 (sep 0.606);
pid+spline125: lr 0.2 + cap with smoothing 0.626, exact 0.507, lr 0.05 + cap exact 0.375 (sep
0.557); npid spline156: lr 0.05 + cap exact 0.960, the others 1.000; pid+spline61 test bed: lr
0.05 + cap exact 0.902 (per leaf 0.898), lr 0.2 + cap per leaf 0.846 (sep 0.593–0.596).

**Start step scales (the preset now, ``preset``).** Chosen at equal step counts (seed 0, a
count-bounded run of the tuner itself, the same open-ended path as here stopped after N
records; 05:20–06:00 UTC, load average 12–19; CPU time per step from ``time.process_time``):
four starts whose whole steps are 1, 4, 0.4 and 1 times the capped method's
(``TuneConfig.start_step_scales``), the random starts varying the base's gains only. Best loss
relative to the start after N steps, the old preset (2 starts at scale 1, random feedforward in
start 1) -> the new one:

========================  ===  ======================  ======================
problem                   n    old                     new
========================  ===  ======================  ======================
npid spline76 yd2         80   0.422 (100)             0.393 (100), 0.391 (130-200)
npid spline156 yd3        160  0.642 (80)              0.601 (80)
npid spline108 yd4 tb     112  0.881 (40-80, flat)     0.847 (40-100, flat)
pid+spline125 yd2         128  0.458 (20), 0.187 (80)  0.458 (20), 0.187 (80)
pid+spline61 yd6 tb       64   0.684 (80)              0.557 (70), 0.473 (100)
========================  ===  ======================  ======================

On the test-bed PID, with the random starts as now, 2 starts at scale 1 against the new preset
at 100 steps: seed 0 0.624 against 0.473, seed 1 0.656 against 0.631 (CPU 103-104 against
107-125 ms a step). Variants tried on the way (same counts): on npid spline76 lr 0.1 0.417, lr
0.2 0.413, lr 0.1 cap 1 0.412, lr 0.2 cap 1 0.393, lr 0.3 cap 3 and lr 0.5 cap 1 stuck at 0.52
and 0.66 (every member worse after step 10), cosine from lr 0.2 0.428, 1 start 0.423 (86
against 111 ms CPU a step for 2), 4 and 8 random starts 0.421, scales (1, 4, 0.4, 8) 0.417 at
200; on npid spline108 tb lr 0.02 0.843, lr 0.1 cap 1 0.961, 4 random starts 0.881; on
pid+spline61 tb lr 0.1 cap 1 0.761 and lr 0.02 0.692 (80 steps), 4 random starts 0.473, 8
0.473, 4 at lr 0.2 cap 1 0.460. So the problems disagree on the step (the nominal NPID gains
from 4x, the test-bed NPID from 0.4x, the test-bed PID from more starts), and the portfolio
comes within 0.005 of each one's best variant on the first two and 0.013 on the third. Not
held out: chosen on these five problems, 1 seed.
Against the target, at counts: npid spline76's 0.391 is separable CMA-ES's 20 s 0.393 (the
target is 0.354) and npid spline108 tb's 0.847 is 0.93x separable's 0.907 (target 0.9x and
0.8 against full's 1.0): those two rows still miss.

At equal wall time (``--problems 3``, then ``4,0``, then ``1,2``, ``--seeds 3 --budget 20``,
the default ``preset``; one command at a time under ``nice``, 06:01–06:30 UTC, other
engineers' jobs on the 2-core CPU, load average 5–16; median over the seeds (median records or
generations)):

=====================  ===  ===========  ============  ===========  =====  ======
problem                n    preset       sep CMA-ES    full CMA-ES  / sep  / full
=====================  ===  ===========  ============  ===========  =====  ======
pid+spline125 yd2      128  0.189 (73)   0.381 (617)   0.462 (81)   0.50   0.41
pid+spline61 yd6 tb    64   0.497 (89)   0.522 (370)   0.477 (159)  0.95   1.04
npid spline76 yd2      80   0.391 (155)  0.390 (1206)  0.565 (289)  1.00   0.69
npid spline156 yd3     160  0.455 (120)  1.000 (823)   1.000 (162)  0.46   0.46
npid spline108 yd4 tb  112  0.847 (110)  0.779 (723)   0.949 (123)  1.09   0.89
=====================  ===  ===========  ============  ===========  =====  ======

Spread [min–max], same rows: preset 0.183–0.208, 0.457–0.631, 0.391–0.393, 0 (every seed the
same: with the base gains fixed the NPID rows' starts no longer differ by seed), 0; sep
0.185–0.403, 0.516–0.523, 0.390–0.390, 0, 0.772–0.780; full 0.445–0.491, 0.475–0.572,
0.464–0.634, 0, 0.949–0.994. Both target ratios are met on 2 of 5 (n = 128 and 160), as
before; the test-bed NPID's separable CMA-ES got 0.779 here against 0.907 in the last table
(its generations 290 -> 723 at the lower load), so its ratio went 0.97 -> 1.09 while the
gradient's loss went 0.881 -> 0.847.

Time to full CMA-ES's 20 s median loss at n = 128: 4.7 s (seeds 4.7, 8.7, 1.7; the target is
4 s); at a lower load (two 8 s calls of the same warm problem, seeds 0 and 1, load average
5.4, 06:23 UTC) 3.9 s and 3.2 s to its 0.462, first record at 0.3-0.5 s, 148-167 ms a step.
Against the last table: n = 128 0.48 / 0.39 -> 0.50 / 0.41 (the same), test-bed PID
1.58 / 1.36 -> 0.95 / 1.04, n = 80 1.07 / 0.65 -> 1.00 / 0.69; CMA-ES's own numbers moved
with the load (full CMA-ES on the test-bed PID 0.611 -> 0.477 with twice the generations).

Alone (the whole table in one command, ``--seeds 3 --budget 20``, 06:50–07:07 UTC at 190bc9b,
nothing else on the 2-core CPU; median over the seeds (median records or generations)):

=====================  ===  ===========  ============  ============  =====  ======
problem                n    preset       sep CMA-ES    full CMA-ES   / sep  / full
=====================  ===  ===========  ============  ============  =====  ======
npid spline76 yd2      80   0.391 (240)  0.390 (1115)  0.416 (1017)  1.00   0.94
npid spline156 yd3     160  0.455 (193)  1.000 (1036)  1.000 (983)   0.46   0.46
npid spline108 yd4 tb  112  0.847 (218)  0.758 (1100)  0.747 (1019)  1.12   1.13
pid+spline125 yd2      128  0.182 (196)  0.373 (1192)  0.385 (1057)  0.49   0.47
pid+spline61 yd6 tb    64   0.457 (263)  0.516 (1150)  0.465 (921)   0.89   0.98
=====================  ===  ===========  ============  ============  =====  ======

Spread [min–max]: preset 0.391, 0.455, 0.847, 0.181–0.184, 0.445–0.570; sep 0.390, 1.000,
0.745–0.779, 0.181–0.375, 0.510–0.516; full 0.403–0.423, 1.000, 0.740–0.818, 0.370–0.398,
0.449–0.520.
Alone, full CMA-ES makes about 1000 generations in 20 s on every row (81–289 under the load
above), and the full ratio gets harder: both targets are met on 2 of 5 (n = 160 and 128); the
test-bed PID meets the separable one (0.89) and misses the full one (0.98). Time to full
CMA-ES's 20 s loss: n = 128 2.2 s (seeds 2.2, 2.2, 0.8), n = 160 0.3 s: within 4 s at n ≥ 128.

**Round 5 (dimscale helper, 08:00–09:30 UTC, a 2-core CPU shared with three other helpers,
load average 5–7).** Nothing adopted: the preset is the one measured above.

*The two new test-bed rows* (``--problems 5,6 --seeds 3 --budget 20``, 08:19–08:27 UTC, load
average 5–7, so the counts are about half of an idle run's):

=====================  ===  =================  =================  =================  =====  ======
problem                n    preset             sep CMA-ES         full CMA-ES        / sep  / full
=====================  ===  =================  =================  =================  =====  ======
pid+spline125 yd5 tb   128  0.649 (90)         0.648 (580)        0.654 (133)        1.00   0.99
npid spline156 yd1 tb  160  0.782 (73)         0.794 (507)        1.000 (118)        0.98   0.78
=====================  ===  =================  =================  =================  =====  ======

Spread [min–max], same rows: preset 0.648–0.897, 0.782 (every seed the same); sep
0.647–0.648, 0.778–0.822; full 0.652–0.839, 0.951–1.000.
Time to full CMA-ES's 20 s median: 9.8 s (seeds 9.6, 10.1, never) and 0.7 s. So at n >= 128
on the test bed the gradient ties separable CMA-ES (both rows) and beats full CMA-ES on the
NPID only: its lead on the nominal rows (0.46-0.49x) does not carry over. On pid+spline125
yd5 all three methods end within 1 % of each other (0.648-0.654) on 7 of 9 runs: a level
they share.

*The n = 80 row's plateau is a level CMA-ES converges to too.* Separable CMA-ES from the same
start for 3000 generations (seed 0, counts: the same bits at any load; best loss at generation
250, 500, 1000, 1250-3000): 0.4071, 0.3905, 0.3899, 0.3898. The gradient's best at 140-160
steps is 0.3913 (a one-off check, pycma as in :func:`run_cma`, by counts). Its targets (<= 0.9x
separable's 0.390, <= 0.8x full's 0.416: 0.351 and 0.333) are below what separable CMA-ES
reaches in 3000 generations (about 60 s alone), so no method tested meets them there: the row
measures a tie at a shared optimum, not a gap.

*The test-bed PID row (n = 64, y_d6) is a matter of basins.* The same check there (seed 0,
pycma seed 1 as the table's seed 0): separable CMA-ES 0.5282, 0.5157, 0.5153 at generations
250, 1000, 1500-3000; full CMA-ES 0.5650, 0.5187, 0.5131 at 250, 1000, 2250-2500; the
gradient's seed 0 0.4566 at 120 steps. So the gradient already ends below where both
CMA-ES's converge from that seed, and the 20 s table's spread over seeds (gradient
0.445-0.570, full 0.449-0.520) is which basin a seed falls into: a median ratio of 0.8 there
needs a method that finds the better basins more often, not a faster descent.

*Variants of the gradient step, at equal step counts* (seed 0, the preset's settings plus
the variant, the tuner's own Gradient phase stepped N times, ``steps`` 30 as in the
budgeted runs; best loss relative to the start; code in commit 6a98f44, reverted after):

* **A step rejected when the exact loss rises** (``reject_tol``: an exact step above the
  member's best times ``1 + tol`` goes to the NaN rollback, back to the last accepted point
  at half the step; ``step_grow`` x1.5 per accepted step, up to 1). Test-bed NPID (n = 112,
  100 steps; preset 0.8473): tol 0 0.9425 (the forward and the reverse program's losses of
  the same point differ in their last bits, so tol 0 rejects a repeat of the best), tol 0 +
  grow 0.9257, tol 1e-6 + grow 0.9257, tol 0.15 0.8473. NPID n = 80 (160 steps; preset
  0.3913): tol 1e-6 + grow 0.4271, with a member held at 0.572 from step 20 to 100 (no step
  down to 1/2^20 of its size lowered the loss: a kink). The preset's members do go uphill
  (test-bed NPID: the scale-1 member from 0.887 at step 5 to 1.1-1.2 by step 50, the 0.4x one
  from 0.847 at step 40 to 1.03 at 50), but a descent kept monotone ends higher: the
  non-monotone path is what reaches the lower points.
* **A gradient averaged over sensor-noise keys** (``noise_keys`` 4: the gradient of the mean
  loss over keys 0-3 in one vmapped batch, the reported and best loss key 0's, the problem's
  own). Test-bed NPID at 100 steps: 0.8449 against 0.8473, at 1.5x the CPU a step (0.49
  against 0.32 s, under load): no gain at equal time. On the test-bed PID rows the key does
  not enter the loss (the PID reads no pressure sensor, and the encoder has no noise): the same
  bits as the preset.
* **Another step scale in the duplicate member.** With the base gains fixed (the NPID rows)
  every start is the same point, so start 3 (scale 1) repeats start 0; scales (1, 4, 0.4,
  0.15) on the test-bed NPID: 0.8473 (start 3 0.8475), the same.
* **A cosine decay of the rate** (``lr_schedule="cosine"``, over ``steps`` 30 to 0.1x, then
  constant): test-bed NPID 0.8624 at 100 steps, worse.

*Where CMA-ES's lead on the test bed comes from: key 0's noise.* Every method tunes on the
sensor noise of key 0 and is judged on it. The best gains on keys 1-7 (relative to the start's
on each key; a one-off check outside this script, counts, seed 0): the start 1.000; the
gradient's best at 60 steps 0.847 on key 0, 0.850 (0.849-0.851) on keys 1-7; a full CMA-ES run
of 1000 generations (about its 20 s alone) 0.747 on key 0, 0.943 (0.766-1.071) on keys 1-7. The
gradient from that CMA-ES endpoint (80 steps) stays at 0.747: a point of key 0's landscape that
its gradient does not leave either. So CMA-ES's extra 0.1 on the test-bed NPID y_d4 is a fit to
one noise realisation (a 108-coefficient feedforward can replay it), which a run on the plant,
whose noise never repeats, would not see; the gradient's gain holds on every key.

The table's test-bed NPID rows with the held-out keys (``--problems 2,6 --seeds 3 --budget
20``, the default ``--heldout-keys 8``, 08:34-08:41 UTC, load average 4-7: CMA-ES got
422-843 generations against about 1100 alone; key 0, then keys 1-8, median over the seeds):

=====================  ===  ===============  ===============  ===============  ==========
problem                n    preset           sep CMA-ES       full CMA-ES      / sep, full
=====================  ===  ===============  ===============  ===============  ==========
npid spline108 yd4 tb  112  0.847 / 0.850    0.844 / 0.982    0.994 / 1.114    1.00, 0.85
                                                                               0.87, 0.76
npid spline156 yd1 tb  160  0.782 / 0.785    0.788 / 0.831    1.000 / 1.000    0.99, 0.78
                                                                               0.94, 0.78
=====================  ===  ===============  ===============  ===============  ==========

(ratios: key 0 on the first line, keys 1-8 on the second). Spread over seeds on keys 1-8:
preset 0.850 and 0.785 (every seed), sep 0.974-1.063 and 0.831-0.884, full 1.000-1.163 and
1.000. Under this load, on keys 1-8 the y_d4 row meets both ratios (0.87, 0.76) where on key
0 it meets neither; alone, full CMA-ES's 1000 generations give 0.943 there, which would make
the full ratio 0.90. On y_d1 separable CMA-ES's gain holds on the other keys better (0.831),
and the ratio is 0.94.

What is still short: on key 0 (the issue's loss), 2 of 5 of the first five rows meet both
ratios (n = 160 and 128 nominal), 2 of 7 with the new rows (y_d1 tb meets the full one
alone). On 3 of the 5 rows that miss, the gradient ties the better CMA-ES at a level both
reach (n = 80; the two new test-bed rows); on the test-bed NPID y_d4 CMA-ES gets lower on key
0 by fitting its noise (above). The full table alone, with the held-out columns, is the
lead's run.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import pneujax  # noqa: E402

pneujax.enable_compiled_cpu_loops()  # as the CLI does: each simulation loop one CPU kernel

from pneujax import PlantParams  # noqa: E402
from tuning import autotune, make_space, preset  # noqa: E402
from tuning.cmaes import BAD, popsize_for  # noqa: E402
from tuning.objective import Problem, make_layout  # noqa: E402

NPID_FF = ("ff.k_v", "ff.k_a", "ff.k_j", "ff.fc_ff", "ff.spline")
PROBLEMS = (
    ("npid+pva+coulomb+spline76", NPID_FF, "yd2", "nominal"),
    ("npid+pva+coulomb+spline156", NPID_FF, "yd3", "nominal"),
    ("npid+pva+coulomb+spline108", NPID_FF, "yd4", "test_bed"),
    ("pid+spline125", None, "yd2", "nominal"),
    ("pid+spline61", None, "yd6", "test_bed"),
    # Added at 190bc9b+ (held out: chosen before any run on them, on trajectories no row
    # used, to see whether the gradient's lead at n >= 128 holds on the test bed too):
    ("pid+spline125", None, "yd5", "test_bed"),
    ("npid+pva+coulomb+spline156", NPID_FF, "yd1", "test_bed"),
)
PLANTS = {"nominal": PlantParams, "test_bed": PlantParams.test_bed}
GRADIENT_CONFIGS = {
    # What tuning.preset ships for the problem's controller, unchanged (the default: the
    # method a user calls; on these problems tuning.presets._extended's settings).
    "preset": {},
    # The gradient phase of the presets before tuning.optim (and of the base controllers'
    # presets now): Adam at lr 0.2, the smoothing annealed from 0.3, no cap.
    "adam": {"learning_rate": 0.2, "smoothing": 0.3, "step_cap": None},
    # The method chosen (8 s, 1-seed development runs of the variants below, under load):
    # Adam at lr 0.05, each tuned leaf's step capped at 0.3 in θ, no smoothing.
    "capped": {"learning_rate": 0.05, "step_cap": 0.3, "smoothing": 0.0},
    # The same with the log-scale leaves (a PID base's gains) at Adam's lr 0.2 (the NPID rows'
    # tuned leaves are all linear: there it is "capped", the same program).
    "capped-log": {
        "learning_rate": 0.05,
        "step_cap": 0.3,
        "smoothing": 0.0,
        "log_learning_rate": 0.2,
    },
    "cap": {"step_cap": 0.3},
    "cap-exact": {"step_cap": 0.3, "smoothing": 0.0},
    "cap-exact-1": {"step_cap": 0.3, "smoothing": 0.0, "n_starts": 1},
    "lr-exact-1": {"learning_rate": 0.03, "smoothing": 0.0, "n_starts": 1},
    "cap-cos": {"step_cap": 0.3, "lr_schedule": "cosine", "lr_warmup_steps": 5},
    "lr.05-cap-exact": {"learning_rate": 0.05, "step_cap": 0.3, "smoothing": 0.0},
    "lr.02-cap-exact": {"learning_rate": 0.02, "step_cap": 0.3, "smoothing": 0.0},
    "lr.05-cap": {"learning_rate": 0.05, "step_cap": 0.3},
    "lr.05-rowcap": {
        "learning_rate": 0.05,
        "step_cap": 0.3,
        "smoothing": 0.0,
        "step_cap_groups": "member",
    },
    "lr.2-leafcap": {"learning_rate": 0.2, "step_cap": 0.3, "smoothing": 0.0},
}
# Every configuration but "preset" as it was measured: 2 starts at one step size (the preset's
# before the start step scales; the random starts now vary the base's gains only).
for _name, _cfg in GRADIENT_CONFIGS.items():
    if _name != "preset":
        GRADIENT_CONFIGS[_name] = {"n_starts": 2, "start_step_scales": None, **_cfg}
CMA = ("cma_sep", "cma_full")
WARMUP_SEED = 10000


def gradient_config(controller: str, plant_name: str, variant: dict, args, seed: int, budget):
    """The :class:`tuning.TuneConfig` of a gradient run: the base's preset on this problem
    (nominal plant alone, no chatter penalty, 10 s runs, the report on the tuning run itself),
    ``method="gradient"``, the variant's fields, ``time_budget`` = ``budget``."""
    base = preset(controller, robust=False)
    cfg = dataclasses.replace(
        base, method="gradient", seed=seed, duration=args.duration, tune_duration=None,
        report_substeps=1, chatter_weight=0.0, time_budget=budget, steps=args.steps,
    )  # fmt: skip
    return dataclasses.replace(cfg, **variant)


def run_gradient(prob, variant, args, seed, budget):
    """``(curve [(s, best loss)], final loss, records, wall s, best gains)`` of one
    ``tuning.autotune`` call."""
    controller, fields, traj, plant_name = prob
    cfg = gradient_config(controller, plant_name, variant, args, seed, budget)
    curve, t0 = [], time.perf_counter()

    def on_record(rec):
        curve.append((time.perf_counter() - t0, float(np.min(rec["best"]))))

    res = autotune(
        controller, (traj,), mode="per_trajectory", config=cfg, fields=fields,
        params=PLANTS[plant_name](), callback=on_record,
    )  # fmt: skip
    final = res.rmse_per_trajectory[traj] / res.rmse_thesis[traj]
    curve.append((res.wall_s, final))
    return curve, final, len(res.history), res.wall_s, res.per_trajectory[traj]


def cma_problem(prob, args):
    controller, fields, traj, plant_name = prob
    space = make_space(controller, (traj,), band=100.0, fields=fields)
    layout = make_layout(1, popsize_for(space.size), 0)
    return Problem(space, (traj,), layout, PLANTS[plant_name](), duration=args.duration, substeps=1)


def run_cma(p: Problem, budget, seed, diagonal):
    """``(curve, final loss, generations, wall s, best gains)`` of pycma for ``budget`` s (the
    start's gains where no candidate beat them)."""
    import cma

    lo, hi = p.space.log_lo, p.space.log_hi
    opts = {"bounds": [list(lo), list(hi)], "popsize": p.layout.n_members, "verbose": -9}
    opts["seed"] = seed + 1
    if diagonal:
        opts["CMA_diagonal"] = True
    t0 = time.perf_counter()
    es = cma.CMAEvolutionStrategy(np.clip(p.thesis_theta()[0], lo, hi), 0.5, opts)
    best, curve, gens = np.inf, [], 0
    best_x = p.thesis_theta()[0]
    while time.perf_counter() - t0 < budget:
        x = np.asarray(es.ask())
        loss = np.asarray(p.exact_loss(x))
        told = np.where(np.isfinite(loss), loss, BAD)
        es.tell(list(x), list(told))
        i = int(np.argmin(told))
        if told[i] < min(best, 1.0):
            best_x = x[i]
        best, gens = min(best, float(told[i])), gens + 1
        curve.append((time.perf_counter() - t0, best))
    wall = time.perf_counter() - t0
    return curve, min(best, 1.0), gens, wall, p.space.gains_with(p.base_gains[0], best_x)


def heldout_fn(p: Problem, keys: int):
    """``gains -> RMSE (keys,)``: the run of ``gains`` on the problem's trajectory and plant
    (10 s, 1 substep, as tuned) with sensor-noise keys ``1 … keys`` (``jax.random.PRNGKey``;
    key 0 is the problem's own, :func:`pneujax.plant.default_key`), one vmapped program."""
    refs, y0, params = p.data[0][0], p.data[1][0], p.params
    ks = np.arange(1, keys + 1)

    def rmse(gains):
        def one(k):
            return pneujax.tracking_rmse(
                p.ctrl.name, gains, refs, y0, params, p.dt, 1, key=jax.random.PRNGKey(k)
            )

        return jax.vmap(one)(ks)

    return jax.jit(rmse)


def time_to(curve, target):
    for s, b in curve:
        if b <= target:
            return s
    return np.nan


def label(prob):
    controller, _, traj, plant_name = prob
    return controller, traj, plant_name


def run_problem(prob, args):
    """``{method: [(curve, final, count, wall)] per seed}``, methods interleaved per seed."""
    grads = {f"gradient:{g}": GRADIENT_CONFIGS[g] for g in args.gradient}
    pop = cma_problem(prob, args)
    t = time.perf_counter()
    for g, variant in grads.items():  # compile every program of the call: a count-bounded
        # call first (it waits for its programs however loaded the machine), then a short
        # budgeted one (the budget's own path)
        run_gradient(prob, {**variant, "steps": 2}, args, WARMUP_SEED, None)
        run_gradient(prob, variant, args, WARMUP_SEED, args.warmup)
    run_cma(pop, 0.1, WARMUP_SEED, False)
    print(f"  warm-up {time.perf_counter() - t:.1f} s", flush=True)
    heldout, start = None, None
    if args.heldout_keys and prob[3] != "nominal":  # the plants with sensor noise
        heldout = heldout_fn(pop, args.heldout_keys)
        start = np.asarray(heldout(pop.space.gains_with(pop.base_gains[0], pop.thesis_theta()[0])))
    runs = {m: [] for m in [*grads, *CMA]}
    for s in range(args.seeds):
        for m in runs:
            if m in grads:
                out = run_gradient(prob, grads[m], args, s, args.budget)
            else:
                out = run_cma(pop, args.budget, s, m == "cma_sep")
            # outside the timed run: the best gains on the held-out noise keys, relative to
            # the start's on the same keys (mean over keys)
            keys = (
                np.nan if heldout is None else float(np.mean(np.asarray(heldout(out[4])) / start))
            )
            out = (*out[:4], keys)
            runs[m].append(out)
            print(f"  {m} seed {s}: {out[1]:.4f} ({out[2]} records, {out[3]:.1f} s), "
                  f"held-out keys {keys:.4f}", flush=True)  # fmt: skip
    return runs


def summarise(prob, n, runs, args):
    controller, traj, plant_name = label(prob)
    row = {"controller": controller, "n": n, "trajectory": traj, "plant": plant_name}
    finals = {m: np.array([r[1] for r in rs]) for m, rs in runs.items()}
    for m, f in finals.items():
        row[m], row[f"{m}_min"], row[f"{m}_max"] = np.median(f), f.min(), f.max()
        row[f"{m}_count"] = int(np.median([r[2] for r in runs[m]]))
        row[f"{m}_keys"] = float(np.median([r[4] for r in runs[m]]))
    for m in runs:
        if not m.startswith("gradient"):
            continue
        for c in CMA:
            row[f"{m}/{c}"] = row[m] / row[c]
            row[f"{m}/{c}_keys"] = row[f"{m}_keys"] / row[f"{c}_keys"]
        times = [time_to(r[0], row["cma_full"]) for r in runs[m]]
        row[f"{m}_t_full"] = np.nanmedian(times) if np.any(np.isfinite(times)) else np.nan
        row[f"{m}_t_full_all"] = ";".join(f"{x:.1f}" for x in times)
    return row


def fmt(x, spec=".3f"):
    return "—" if x is None or not np.isfinite(x) else format(x, spec)


def table(rows, args) -> str:
    methods = [f"gradient:{g}" for g in args.gradient] + list(CMA)
    head = ["problem", "n"] + [f"{m} (count)" for m in methods]
    for g in args.gradient:
        head += [f"{g} / sep", f"{g} / full", f"{g}: s to full's {args.budget:g} s loss"]
    head += [f"{m} keys 1–{args.heldout_keys}" for m in methods]
    head += [f"{g} / sep, / full, keys 1–{args.heldout_keys}" for g in args.gradient]
    lines = [
        f"Final exact loss relative to the start (RMSE / RMSE of the thesis' gains, "
        f"{args.duration:g} s runs, 1 substep), median over {args.seeds} seed(s) [min–max], "
        f"{args.budget:g} s of warm wall time per run; count: median gradient records or "
        "CMA-ES generations.",
        "",
        "| " + " | ".join(head) + " |",
        "|---|---:|" + "---:|" * (len(head) - 2),
    ]
    for r in rows:
        cells = [f"`{r['controller']}` {r['trajectory']} {r['plant']}", str(r["n"])]
        for m in methods:
            cells.append(
                f"{fmt(r[m])} [{fmt(r[m + '_min'])}–{fmt(r[m + '_max'])}] ({r[m + '_count']})"
            )
        for g in args.gradient:
            m = f"gradient:{g}"
            cells += [fmt(r[f"{m}/cma_sep"], ".2f"), fmt(r[f"{m}/cma_full"], ".2f"),
                      f"{fmt(r[f'{m}_t_full'], '.1f')} ({r[f'{m}_t_full_all']})"]  # fmt: skip
        cells += [fmt(r[f"{m}_keys"]) for m in methods]
        for g in args.gradient:
            m = f"gradient:{g}"
            cells.append(
                f"{fmt(r[f'{m}/cma_sep_keys'], '.2f')}, {fmt(r[f'{m}/cma_full_keys'], '.2f')}"
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default=",".join(map(str, range(len(PROBLEMS)))),
                    help="indices into PROBLEMS (default all)")  # fmt: skip
    ap.add_argument("--gradient", default="preset", help=f"comma list of {list(GRADIENT_CONFIGS)}")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budget", type=float, default=20.0, help="warm seconds per run (20)")
    ap.add_argument("--warmup", type=float, default=3.0, help="the warm-up call's budget, s")
    ap.add_argument("--duration", type=float, default=10.0, help="run length, s (10)")
    ap.add_argument("--steps", type=int, default=30, help="gradient: TuneConfig.steps (30)")
    ap.add_argument("--heldout-keys", type=int, default=8,
                    help="test-bed rows: also the best gains' loss on sensor-noise keys 1..K "
                         "(8; 0: off), outside the timed runs")  # fmt: skip
    ap.add_argument("--out", default="results/dimension_scaling")
    args = ap.parse_args(argv)
    args.gradient = [g.strip() for g in args.gradient.split(",")]
    bad = [g for g in args.gradient if g not in GRADIENT_CONFIGS]
    if bad or args.seeds < 1 or args.budget <= 0 or args.heldout_keys < 0:
        raise SystemExit(f"bad --gradient {bad} / --seeds / --budget / --heldout-keys")
    rows = []
    for i in (int(x) for x in args.problems.split(",")):
        prob = PROBLEMS[i]
        n = make_space(prob[0], (prob[2],), band=100.0, fields=prob[1]).size
        print(f"== {label(prob)} n = {n}", flush=True)
        rows.append(summarise(prob, n, run_problem(prob, args), args))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "dimension_scaling.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    text = table(rows, args)
    (out / "dimension_scaling.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
