"""Checkpoints are data only: a round trip is exact, and every malformed file is refused with a
one-line CheckpointError (never code execution). No simulation is run here."""

from __future__ import annotations

import io
import json
import pickle
import zipfile

import jax
import numpy as np
import pytest

from tuning import TuneConfig
from tuning.autotune import state_template
from tuning.checkpoint import CheckpointError, load_state, save_state

KEY = {"controller": "pid", "trajectories": ["yd1", "yd3"], "mode": "both", "seed": 0}


def _state(method="gradient"):
    cfg = TuneConfig(n_starts=2, method=method, cma_generations=3, explore_samples=7)
    s = state_template("pid", ["yd1", "yd3"], "both", cfg)
    rng = np.random.default_rng(0)
    grad = s.states[-1]
    shape = grad.carry.theta.shape
    injected = grad.carry.opt_state.inner  # optax.inject_hyperparams(adam): the rate is state
    adam = injected.inner_state[0]
    inner = injected._replace(
        inner_state=(adam._replace(mu=rng.normal(size=shape)), *injected.inner_state[1:]),
        hyperparams={**injected.hyperparams, "learning_rate": np.asarray(0.125)},
    )
    carry = grad.carry._replace(
        theta=rng.normal(size=shape),
        opt_state=grad.carry.opt_state._replace(inner=inner),
        best_loss=np.array([0.5, np.inf, 0.25, 1.0, 2.0, 3.0]),
    )
    states = (*s.states[:-1], grad._replace(done=np.asarray(4, np.int64), carry=carry))
    s = type(s)(phase=len(states) - 1, states=states, history=[{"step": 4, "best": [0.5, 1e300]}])
    return s, state_template("pid", ["yd1", "yd3"], "both", cfg)


def test_round_trip_is_exact(tmp_path):
    for method in ("gradient", "hybrid"):  # one phase; explore, CMA-ES and gradient
        s, template = _state(method)
        path = tmp_path / f"{method}.npz"
        save_state(path, s, KEY)
        back = load_state(path, KEY, template)
        assert back.phase == s.phase and back.history == s.history
        for a, b in zip(
            jax.tree_util.tree_leaves(back.states), jax.tree_util.tree_leaves(s.states), strict=True
        ):
            np.testing.assert_array_equal(a, b)
            assert np.asarray(a).dtype == np.asarray(b).dtype
        assert len(back.states) == (3 if method == "hybrid" else 1)


def _one_line_error(path, key=KEY, template=None):
    template = template or _state()[1]
    with pytest.raises(CheckpointError) as exc:
        load_state(path, key, template)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_truncated_foreign_and_pickled_files_are_refused(tmp_path):
    s, _ = _state()
    good = tmp_path / "good.npz"
    save_state(good, s, KEY)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    _one_line_error(truncated)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    _one_line_error(empty)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.arange(3))
    assert "not a pneujax checkpoint" in _one_line_error(foreign)
    # A pickle that would create a file when unpickled: refused, and it never runs.
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    evil = tmp_path / "evil.npz"
    evil.write_bytes(pickle.dumps(Evil()))
    _one_line_error(evil)
    assert not marker.exists()


def _float_array(src) -> str:
    """Member name of the first float array with at least one axis (the one the tests edit)."""
    with zipfile.ZipFile(src) as z:
        meta = json.loads(bytes(np.load(io.BytesIO(z.read("__meta__.npy")))).decode())
    k = next(i for i, a in enumerate(meta["arrays"]) if a["dtype"] == "<f8" and a["shape"])
    return f"a{k}.npy"


def _rewrite(src, dst, edit_meta=None, edit_array=None):
    target = _float_array(src)
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            raw = zin.read(item)
            if item == "__meta__.npy" and edit_meta is not None:
                meta = json.loads(bytes(np.load(io.BytesIO(raw))).decode())
                edit_meta(meta)
                buf = io.BytesIO()
                np.save(buf, np.frombuffer(json.dumps(meta).encode(), np.uint8))
                raw = buf.getvalue()
            if item == target and edit_array is not None:
                buf = io.BytesIO()
                np.save(buf, edit_array(np.load(io.BytesIO(raw))))
                raw = buf.getvalue()
            zout.writestr(item, raw)


@pytest.mark.parametrize(
    "edit_meta, edit_array, needle",
    [
        (lambda m: m.update(version=99), None, "version"),
        (lambda m: m["key"].update(seed=1), None, "different run"),
        (lambda m: m.update(key_sha256="0" * 64), None, "different run"),
        (lambda m: m.update(format="other"), None, "not a pneujax checkpoint"),
        (lambda m: m["arrays"][0].update(shape=[1, 1, 1]), None, "other arrays"),
        (None, lambda a: a + 1.0, "checksum"),
        (None, lambda a: a[:1], "shapes or dtypes"),
        (lambda m: m.update(extra=[1]), None, "state record"),
    ],
)
def test_tampered_checkpoints_are_refused(tmp_path, edit_meta, edit_array, needle):
    s, _ = _state()
    good = tmp_path / "good.npz"
    save_state(good, s, KEY)
    bad = tmp_path / "bad.npz"
    _rewrite(good, bad, edit_meta, edit_array)
    assert needle in _one_line_error(bad)


def test_checkpoint_of_another_problem_shape_is_refused(tmp_path):
    s, _ = _state()
    path = tmp_path / "pid.npz"
    save_state(path, s, KEY)
    other = state_template("pid", ["yd1", "yd3"], "both", TuneConfig(n_starts=3))
    assert "other arrays" in _one_line_error(path, template=other)


def test_key_with_tuples_matches_after_the_json_round_trip(tmp_path):
    s, template = _state()
    key = {**KEY, "uncertainty": [("M", (0.9, 1.1))]}
    save_state(tmp_path / "k.npz", s, key)
    assert load_state(tmp_path / "k.npz", key, template).states[-1].done == 4
