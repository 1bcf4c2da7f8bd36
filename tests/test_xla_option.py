"""The XLA option set at ``import pneujax`` (pneujax._xla): merging into XLA_FLAGS and when it
is left alone."""

import os

import pytest

from pneujax import _xla

OPT = f"{_xla.SMALL_LOOP_OPTION}={_xla.DEFAULT_THRESHOLD}"


def test_option_is_added_to_empty_and_unrelated_flags():
    assert _xla.with_small_loop_option("") == f"--xla_backend_extra_options={OPT}"
    assert (
        _xla.with_small_loop_option("--xla_a=1") == f"--xla_a=1 --xla_backend_extra_options={OPT}"
    )


def test_option_is_merged_into_existing_backend_extra_options():
    flags = "--xla_b=2 --xla_backend_extra_options=foo=1 --xla_c=3"
    assert (
        _xla.with_small_loop_option(flags)
        == f"--xla_b=2 --xla_backend_extra_options=foo=1,{OPT} --xla_c=3"
    )
    assert _xla.with_small_loop_option("--xla_backend_extra_options=", 5) == (
        f"--xla_backend_extra_options={_xla.SMALL_LOOP_OPTION}=5"
    )


def test_is_active_in_this_test_session():
    # conftest imports jax but runs nothing before pneujax is imported, so the option is set.
    if os.environ.get(_xla.OPT_OUT_ENV):
        pytest.skip(f"{_xla.OPT_OUT_ENV} is set")
    assert f"{_xla.SMALL_LOOP_OPTION}=" in os.environ.get("XLA_FLAGS", "")
    assert _xla.compiled_cpu_loops()


def test_left_alone_when_opted_out_already_set_or_backend_running(monkeypatch):
    # (The flags set here are never read: XLA reads XLA_FLAGS once, when its backend starts.)
    monkeypatch.setenv("XLA_FLAGS", "--xla_a=1")
    monkeypatch.setenv(_xla.OPT_OUT_ENV, "1")
    assert _xla.enable_compiled_cpu_loops() is False
    assert os.environ["XLA_FLAGS"] == "--xla_a=1"
    monkeypatch.delenv(_xla.OPT_OUT_ENV)
    monkeypatch.setenv("XLA_FLAGS", f"--xla_backend_extra_options={_xla.SMALL_LOOP_OPTION}=7")
    assert _xla.enable_compiled_cpu_loops() is False
    assert os.environ["XLA_FLAGS"].endswith("=7")  # the user's value wins
    import jax

    jax.numpy.zeros(1).block_until_ready()  # the backend is running (with the session's flags)
    monkeypatch.setenv("XLA_FLAGS", "--xla_a=1")
    assert _xla.enable_compiled_cpu_loops() is False
    assert os.environ["XLA_FLAGS"] == "--xla_a=1"
