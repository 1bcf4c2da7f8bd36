"""The robust product from Python (``tuning.tune_robust``) against the command, and ``effort``.

The runs reuse the shapes of the other CLI tests (PID, yd3, 0.3 s runs, 1 start, a 2-plant
ensemble; test_user_files.py, test_cli_autotune.py), so they compile no program of their own.
"""

from __future__ import annotations

import dataclasses
import logging

import jax
import numpy as np
import pytest

import pneujax as pj
import tuning
from pneujax.cli import main
from pneujax.cli.autotune_outputs import write_outputs
from pneujax.cli.common import OutputDir
from pneujax.status import RESULTS
from tuning.presets import EFFORT_COUNTS, preset, scale_counts


@pytest.fixture(autouse=True)
def _no_compile_cache_in_home(monkeypatch):
    """The CLI turns on JAX's persistent cache in ~/.cache; tests must not write there."""
    monkeypatch.setenv("PNEUJAX_NO_COMPILE_CACHE", "1")


def test_library_entry_writes_the_commands_files_bit_for_bit(tmp_path, capsys, pid_cli_robust):
    """The same run through ``pneujax autotune`` and through ``tuning.tune_robust`` plus the
    command's writers: gains.json and every table, byte for byte. The robust path: the w = 1
    job, the constrained job, the front's pick on validation plants, the held-out report. The
    library run is the suite's shared one (conftest ``pid_cli_robust``), on the plant the
    command reads from its file."""
    bench = tmp_path / "bench.json"
    plant = pj.PlantParams.test_bed(M=7.0)
    plant.save(bench)
    cli = tmp_path / "cli"
    argv = ["autotune", "--controllers", "pid", "--trajectories", "yd3", "--plant", str(bench),
            "--method", "gradient", "--steps", "1", "--starts", "1", "--duration", "0.3",
            "--ensemble", "2", "--heldout", "2", "--validation", "3", "--no-plots",
            "--out", str(cli)]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err

    res, seen = pid_cli_robust.res, pid_cli_robust.seen
    assert pj.PlantParams.load(bench) == pid_cli_robust.kw["params"]
    assert res.status == RESULTS.successful
    assert [k for k in res.jobs] == [("pid", 1.0), ("pid", "constrained")]
    assert ("pid", True) in seen and ("pid_constrained", False) in seen  # steps, then the end
    assert sorted(p.name for p in pid_cli_robust.checkpoint_dir.iterdir()) == [
        "pid.npz", "pid_constrained.npz"]  # fmt: skip
    lib = tmp_path / "lib"
    out = OutputDir(lib)
    write_outputs(out, res, f"plant file {bench}", plots=False)
    out.commit()
    for name in ("gains.json", "rmse.md", "rmse.csv", "pareto.md", "pareto.csv",
                 "robust_heldout.md", "robust_heldout.csv"):  # fmt: skip
        assert (lib / name).read_bytes() == (cli / name).read_bytes(), name
    # The result's own fields say what the files say: the pick is gains.json's.
    (row,) = res.front
    picked = res.picks["pid"]["yd3"]
    assert picked is row["candidates"][row["pick"].index].gains
    loaded = pj.gains_io.load_gains(lib / "gains.json", "pid", "yd3")
    assert [float(x) for x in loaded] == [float(x) for x in picked]
    assert {r["gains"] for r in res.heldout} >= {"thesis", "tuned robust w=1", "pick (gains.json)"}


_PREFETCH_RUN = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
import pneujax as pj
pj.enable_compiled_cpu_loops()  # as the suite's conftest does, before any computation
from pneujax import programs
from tuning.product import plan_robust, prefetch_items, run_plan
plan = plan_robust(["pid"], ["yd3"], params=pj.PlantParams.test_bed(M=7.0), method="gradient",
                   steps=1, n_starts=1, duration=0.3, ensemble=2, n_heldout=2, n_validation=3)
with programs.recording() as ahead:
    pf = programs.prefetch(prefetch_items(plan))
    pf.join()
with programs.recording() as rec:
    res = run_plan(plan, background_compile=False)
json.dump({"errors": pf.errors, "ahead": len(ahead.records), "ahead_used": len(ahead.used),
           "built": [r.name for r in rec.records], "used": len(rec.used),
           "gains": {t: [float(x) for x in g] for t, g in res.picks["pid"].items()},
           "heldout": [[r["gains"], r["p90"]] for r in res.heldout]}, sys.stdout)
"""


def test_background_compile_builds_what_the_run_calls_and_changes_nothing(pid_cli_robust):
    """In a fresh process (nothing built yet), the background builder's walk of a robust plan
    (the w = 1 and constrained jobs, the pick, the held-out report) builds every program the
    run then calls, running none: the run builds nothing more. And a run with the builder on,
    here, gives the same picks and held-out numbers, bit for bit. The shapes of the CLI tests
    (the persistent cache of the suite answers them); the run with the builder on is the
    suite's shared one (conftest ``pid_cli_robust``)."""
    import json
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _PREFETCH_RUN], capture_output=True, text=True,
                          timeout=900, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    fresh = json.loads(done.stdout)
    assert fresh["errors"] == [] and fresh["ahead_used"] == 0
    assert fresh["built"] == [] and fresh["ahead"] >= fresh["used"] > 0, fresh
    res = pid_cli_robust.res  # background_compile=True, the default
    assert {t: [float(x) for x in g] for t, g in res.picks["pid"].items()} == fresh["gains"]
    assert [[r["gains"], r["p90"]] for r in res.heldout] == fresh["heldout"]


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class _Ahead:
    """A background builder whose items up to ``ready`` are built; waiting for a later one
    takes the whole timeout (on the injected clock)."""

    def __init__(self, clock, ready):
        self.clock, self.ready, self.asked = clock, ready, []

    def wait(self, index, timeout=None):
        self.asked.append((index, timeout))
        if index <= self.ready:
            self.clock.t += 0.5  # the rest of its build
            return True
        self.clock.t += timeout
        return False


def test_a_budgeted_run_starts_no_later_job_whose_programs_are_not_built_within_its_share():
    """Compilation counts in the budget: a job after the w = 1 searches waits for its programs
    at most its share of what is left, and is not started (nor any after it) when they are
    not built in time: status ``time_budget``, and the clock does not pass the budget. The
    w = 1 searches always run (they make gains.json). Injected clock and search."""
    from tuning.product import _run_jobs

    plan = tuning.plan_robust(["pid", "smc"], ["yd3"], time_budget=100.0, duration=0.3)
    assert [j.name for j in plan.jobs] == ["pid", "smc", "pid_constrained", "smc_constrained"]
    clock = _Clock()
    shares = []

    def search(controller, trajectories, config, **_):
        shares.append(config.time_budget)
        clock.t += config.time_budget  # a budgeted search uses its share
        return type("R", (), {"status": RESULTS.time_budget})()

    for ready, n_run in ((2, 2), (3, 3), (4, 4)):  # item 0: the pick and report, 1-4: jobs
        clock.t, shares[:] = 100.0, []
        ahead = _Ahead(clock, ready)
        jobs, status = _run_jobs(plan, None, {}, None, budget=40.0, ahead=ahead, clock=clock,
                                 search=search)  # fmt: skip
        assert status == RESULTS.time_budget and len(jobs) == n_run
        assert [j for j, _ in jobs] == ["pid", "smc", "pid", "smc"][:n_run]
        assert [i for i, _ in ahead.asked] == [3, 4][: n_run - 1]  # the later jobs wait
        assert shares[:2] == [10.0, 10.0] and clock.t - 100.0 <= 40.0 + 1e-9
    assert ahead.asked[0][1] == pytest.approx(20.0 / 2)  # waited at most its share
    # Without a builder (background_compile off) every job runs on its share, as before.
    clock.t, shares[:] = 100.0, []
    jobs, status = _run_jobs(plan, None, {}, None, budget=40.0, clock=clock, search=search)
    assert len(jobs) == 4 and shares == [10.0, 10.0, 10.0, 10.0]


def test_plan_decides_the_jobs_and_checks_inputs():
    plan = tuning.plan_robust(["pid", "smc"], ["yd1"], front_weights=[0.5])
    assert [j.name for j in plan.jobs] == ["pid", "smc", "pid_w0.5", "smc_w0.5",
                                           "pid_constrained", "smc_constrained"]  # fmt: skip
    assert [j.mode for j in plan.jobs] == ["both"] * 2 + ["per_trajectory"] * 4
    cons = plan.jobs[-1].config
    assert (cons.constraint_weight, cons.tune_duration) == (10.0, None)
    assert plan.jobs[2].config.front_weight == 0.5
    nominal = tuning.plan_robust(["pid"], ["yd1"], robust=False)
    assert [j.name for j in nominal.jobs] == ["pid"] and not nominal.robust
    assert tuning.plan_robust(["pid"], ["yd1"], constraint_weight=0).jobs[-1].name == "pid"
    for bad, needle in [
        (dict(robust=False, front_weights=[0.5]), "front_weights"),
        (dict(robust=False, constraint_weight=3.0), "constraint_weight 3.0"),
        (dict(n_validation=0), "n_validation"),
        (dict(effort=0.0), "effort"),
        (dict(effort=float("nan")), "effort"),
        (dict(configs={"pid": preset("pid")}, effort=2.0), "effort"),
        (dict(time_budget=-1.0), "time_budget"),
        (dict(steps=0), "steps"),
        (dict(mode="sometimes"), "sometimes"),
    ]:
        with pytest.raises(ValueError, match=needle):
            tuning.plan_robust(["pid"], ["yd1"], **bad)


def test_constrained_jobs_take_their_preset_changes_unless_the_caller_sets_the_field():
    jobs = {j.name: j.config for j in tuning.plan_robust(["smc", "npid"], ["yd1"]).jobs}
    changes = tuning.presets.constrained_overrides("npid")
    assert changes and tuning.presets.constrained_overrides("pid") == {}
    for name, value in changes.items():
        assert getattr(jobs["npid_constrained"], name) == value
    assert jobs["npid"].chatter_weight == preset("npid").chatter_weight > 0  # w = 1: the preset
    assert jobs["smc_constrained"].chatter_weight == preset("smc").chatter_weight
    mine = tuning.plan_robust(["npid"], ["yd1"], chatter_weight=0.5).jobs
    assert [j.config.chatter_weight for j in mine] == [0.5, 0.5]
    given = tuning.plan_robust(["npid"], ["yd1"], configs={"npid": preset("npid")}).jobs
    assert given[-1].config.chatter_weight == preset("npid").chatter_weight
    job_config, cons = tuning.jobs.job_config, tuning.jobs.CONSTRAINED
    assert job_config(preset("pid"), cons, (10.0, 0.05)).tune_duration is None  # whole run
    assert job_config(preset("pid"), cons, (10.0, 0.05), {"tune_duration": 5.0}).tune_duration == 5


def test_effort_above_one_goes_to_the_constrained_job_as_the_split_says():
    split = tuning.presets.EFFORT_SPLIT["npid"]
    base = preset("npid")
    for effort in (0.5, 1.0):  # at or below 1: every job runs the preset at that effort
        assert tuning.presets.effort_split("npid", effort) == (effort, {})
        jobs = tuning.plan_robust(["npid"], ["yd1"], effort=effort).jobs
        assert all(j.config.cma_generations == preset("npid", effort=effort).cma_generations
                   for j in jobs)  # fmt: skip
    assert tuning.presets.effort_split("gpi", 5.0) == (5.0, {})  # no split: uniform
    w1, cons = (j.config for j in tuning.plan_robust(["npid"], ["yd1"], effort=5.0).jobs)
    assert w1.cma_generations == round(base.cma_generations * (1 + 4 * split["w1"]))
    assert w1.steps == round(base.steps * (1 + 4 * split["w1"]))
    assert cons.cma_generations == round(base.cma_generations * (1 + 4 * split["cma_generations"]))
    assert cons.steps == round(base.steps * (1 + 4 * split["steps"]))
    assert cons.band == w1.band and cons.ensemble == w1.ensemble  # counts only: no new shape
    # no more work than the uniform effort (a gradient step ~ two generations, the same units
    # for both jobs: tuning.presets' comment)
    work = sum(c.cma_generations + 2 * c.steps for c in (w1, cons))
    assert work <= 2 * 5 * (base.cma_generations + 2 * base.steps)
    for kw in (dict(robust=False), dict(constraint_weight=0.0)):  # no constrained job
        (alone,) = tuning.plan_robust(["npid"], ["yd1"], effort=5.0, **kw).jobs
        assert alone.config.cma_generations == preset("npid", effort=5.0).cma_generations
    mine = tuning.plan_robust(["npid"], ["yd1"], effort=5.0, cma_generations=7).jobs
    assert [j.config.cma_generations for j in mine] == [7, 7]  # the caller's field wins
    with pytest.raises(ValueError, match="effort"):
        tuning.presets.effort_split("npid", 0.0)


def test_effort_scales_the_counts_only():
    base = preset("smc")
    assert scale_counts(base, 1.0) is base
    for effort in (0.5, 2.0, 3.3):
        cfg = preset("smc", effort=effort)
        for name in EFFORT_COUNTS:
            assert getattr(cfg, name) == max(1, int(np.floor(getattr(base, name) * effort + 0.5)))
        same = {f.name for f in dataclasses.fields(cfg)} - set(EFFORT_COUNTS)
        assert all(getattr(cfg, f) == getattr(base, f) for f in same)
    tiny = preset("pid", effort=1e-3)
    assert (tiny.steps, tiny.cma_generations, tiny.explore_samples) == (1, 1, 0)  # off stays off
    for bad in (0, -1.0, float("inf"), float("nan"), True, "2"):
        with pytest.raises(ValueError, match="effort must be a finite number > 0"):
            preset("pid", effort=bad)


@pytest.mark.parametrize("bad", ["0", "-1", "nan", "x"])
def test_effort_option_is_checked(tmp_path, bad):
    with pytest.raises(SystemExit) as exc:
        main(["autotune", "--controllers", "pid", "--effort", bad, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert not (tmp_path / "o").exists()


def test_effort_compiles_no_program_the_default_does_not(caplog):
    """A run at another effort builds only programs a run at effort 1 built: the counts change,
    no shape does (JAX's own compile log, shapes included in each line). The hybrid preset:
    CMA-ES generations and gradient steps both scaled."""
    kw = dict(robust=False, duration=0.3)  # test_cli_autotune's Ctrl-C test's shapes

    def compiled(effort):
        caplog.clear()
        with caplog.at_level(logging.WARNING), jax.log_compiles():
            res = tuning.tune_robust(["pid"], ["yd3"], effort=effort, **kw)
        assert res.status == RESULTS.successful
        return res, {r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()}

    once, first = compiled(1.0)
    more, second = compiled(2.5)
    assert second <= first
    steps = [h["phase"] for h in more.jobs["pid", 1.0].history]
    assert steps.count("cmaes") == 15 and len(steps) - steps.count("cmaes") == 10
    assert len(once.jobs["pid", 1.0].history) == 6 + 4
