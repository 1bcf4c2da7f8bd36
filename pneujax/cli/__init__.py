"""The ``pneujax`` command: a thin layer of argument parsing over the library.

``main`` turns float64 on and calls :func:`pneujax.enable_compiled_cpu_loops` (the library
itself never touches JAX's configuration or the environment), dispatches to a subcommand, and
turns every input error into one line on stderr and exit code 2 (no traceback). A call leaves the
trajectory registry (:data:`pneujax.references.REFERENCES`) as it found it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from .common import CLIError


def build_parser() -> argparse.ArgumentParser:
    from . import autotune, check_bench, export, simulate
    from . import fit as fit_cmd

    parser = argparse.ArgumentParser(
        prog="pneujax",
        description="Differentiable pneumatic piston simulator and controller auto-tuner "
        "(J. Weist's thesis, ch. 2-5).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    autotune.add_parser(sub)
    check_bench.add_parser(sub)
    export.add_parser(sub)
    fit_cmd.add_parser(sub)
    simulate.add_parser(sub)
    return parser


def _one_cpu_device_per_core() -> None:
    """Expose one XLA CPU device per core, so a gain grid is sharded over all of them.

    On CPU a single XLA device runs each elementwise loop on one core; the grid path shards its
    batch over ``jax.devices()`` (benchmarks/grid_throughput.py: 1.7-2.1x faster with 2 devices
    on 2 cores). Only takes effect before JAX's backend starts and if the user has not set the
    flag; on GPU machines the default devices stay the GPUs.
    """
    from .._xla import backend_started

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or backend_started():
        return
    n = os.cpu_count() or 1
    if n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def main(argv=None) -> int:
    """Entry point of the ``pneujax`` command; returns the exit code. As the command itself
    (``argv`` None: the process's own arguments) it ends the process once its work is done and
    written when builds that a ``--time-budget`` gave up on are still running on background
    threads (:func:`pneujax.programs.background_alive`): it flushes its output and exits
    without waiting for them (their programs would serve no later call). In a
    ``jax.distributed`` run it first leaves the cluster (``jax.distributed.shutdown``, a
    barrier of every process, which ``os._exit`` would skip: the other processes' own shutdown
    then waited for this one's heartbeat until it timed out, and exited 250)."""
    code = _main(argv, process_age() if argv is None else 0.0)
    if argv is None:
        from .. import programs

        if programs.background_alive():
            import os

            import jax

            sys.stdout.flush()
            sys.stderr.flush()
            jax.distributed.shutdown()  # nothing when no cluster was joined
            os._exit(code)
    return code


def process_age() -> float:
    """Seconds since this process started (Linux's ``/proc``; 0 where it cannot be read): the
    imports before :func:`main`, which a ``--time-budget`` of the command counts in."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


def _main(argv, age: float) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)  # argparse itself exits with 2 on a usage error
    args.started = time.perf_counter() - age  # when the command started (its budget's origin)
    args.argv = argv  # a multi-process run re-runs it in a supervised child (cli/distributed.py)
    if getattr(args, "grid", None):
        _one_cpu_device_per_core()
    from .. import enable_compiled_cpu_loops

    enable_compiled_cpu_loops()
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))
    from ..references import registered

    try:
        with registered():  # a --trajectory-file is registered for this call only
            return int(args.run(args) or 0)
    except (CLIError, ValueError) as err:
        print(f"pneujax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pneujax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
