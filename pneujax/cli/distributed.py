"""Multi-process runs of a command with JAX's multi-controller runtime (``jax.distributed``).

Every process runs the same command; JAX then sees the devices of all processes, and
:func:`pneujax.evaluate_grid` shards each chunk of grid points over all of them: each process
evaluates its own part, and the results are gathered (``multihost_utils.process_allgather``) so
that every process holds the whole grid. Only process 0 writes output.

Two ways to start:

* explicit: ``--coordinator HOST:PORT --num-processes N --process-id I`` in each process (all
  three, the same ``HOST:PORT`` and ``N`` everywhere, ``I`` = 0..N-1, process 0 listening on
  ``PORT``);
* detected: inside a job step of SLURM (``srun``, ``SLURM_NTASKS > 1``) or Open MPI
  (``mpirun``, ``OMPI_COMM_WORLD_SIZE > 1``) with none of the three flags,
  ``jax.distributed.initialize()`` is called without arguments and JAX reads them from the
  cluster environment.

``--init-timeout`` (s, default 60) bounds the wait for the other processes; an unreachable
coordinator, a wrong process count or a missing process then ends every process with exit code 2
and one line on stderr, before anything is written. On CPU the processes talk over gloo (TCP),
JAX's default CPU collectives (``jax_cpu_collectives_implementation``).

Start-up supervision. When ``jax.distributed`` cannot connect, XLA's coordination client does not
raise: it aborts the process (``LOG(FATAL)``, exit 134, a C++ stack trace on stderr; measured with
jax 0.10.2). So :func:`supervise` runs the command in a child process and watches its start-up:
the child reports on a pipe once ``jax.distributed.initialize`` succeeded and the processes
agreed on the flags (:func:`init_distributed`); until then its stderr is held back. If the child
dies or stays silent past ``--init-timeout`` plus :data:`STARTUP_GRACE_S`, the parent kills it,
prints one line and exits 2; after the report the child's output streams through and its exit
code is the command's. A wrong ``--num-processes`` that JAX does not notice (only process 0's
count reaches the coordinator) is caught by an all-gather of every process's flags right after
initialisation: then every process exits 2.

Use in a subcommand (``pneujax simulate`` and ``pneujax autotune`` do this)::

    from .distributed import add_distributed_args, init_distributed

    def add_parser(sub):
        p = sub.add_parser(...)
        add_distributed_args(p)

    def run(args):
        dist = init_distributed(args)   # before any JAX computation; CLIError on bad input
        ...
        if dist.is_writer:              # process 0 only
            ...write...
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
import zlib
from typing import NamedTuple

from .common import CLIError, positive_float, positive_int

DEFAULT_INIT_TIMEOUT_S = 60.0
"""Default of ``--init-timeout``: seconds to wait for the coordinator and all processes."""

STARTUP_GRACE_S = 120.0
"""Seconds a supervised child may take beyond ``--init-timeout`` to report (Python and JAX
import, compiling the agreement all-gather) before it is killed."""

CHILD_ENV = "PNEUJAX_DISTRIBUTED_CHILD"
"""Set in a supervised child: the file descriptor on which it reports a successful start."""


class Distributed(NamedTuple):
    """Where this process stands in a (possibly one-process) run.

    Attributes:
        process_id: This process, 0..num_processes-1.
        num_processes: Processes in the run (1: no ``jax.distributed``).
        source: ``"single"``, ``"flags"`` or the detected cluster (``"SLURM"``, ``"Open MPI"``).
    """

    process_id: int = 0
    num_processes: int = 1
    source: str = "single"

    @property
    def is_writer(self) -> bool:
        """True on process 0, the only one that writes output."""
        return self.process_id == 0


def _nonnegative_int(text: str) -> int:
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def add_distributed_args(parser, description: str | None = None) -> None:
    """Add ``--coordinator``, ``--num-processes``, ``--process-id`` and ``--init-timeout``
    (``description``: what several processes do in this command, shown by ``--help``)."""
    g = parser.add_argument_group(
        "multi-process runs (jax.distributed; detected automatically under SLURM / Open MPI)",
        description,
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        default=None,
        help="address of process 0, which listens on PORT (same in every process)",
    )
    g.add_argument("--num-processes", type=positive_int, default=None, help="number of processes N")
    g.add_argument("--process-id", type=_nonnegative_int, default=None, help="this process, 0..N-1")
    g.add_argument(
        "--init-timeout",
        type=positive_float,
        default=DEFAULT_INIT_TIMEOUT_S,
        help=f"seconds to wait for all processes (default {DEFAULT_INIT_TIMEOUT_S:g})",
    )


def detect_cluster(environ=None) -> str | None:
    """Name of the cluster launcher whose environment describes several processes, else None.

    SLURM: the variables JAX's SLURM detection reads (``SLURM_JOB_ID``, ``SLURM_STEP_NODELIST``,
    ``SLURM_NTASKS``, ``SLURM_PROCID``, ``SLURM_LOCALID``) with ``SLURM_NTASKS > 1``. Open MPI:
    ``OMPI_MCA_orte_hnp_uri`` with ``OMPI_COMM_WORLD_SIZE > 1``.
    """
    env = os.environ if environ is None else environ

    def count(name):
        try:
            return int(env.get(name, "1"))
        except ValueError:
            return 1

    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
    if all(v in env for v in slurm) and count("SLURM_NTASKS") > 1:
        return "SLURM"
    if "OMPI_MCA_orte_hnp_uri" in env and count("OMPI_COMM_WORLD_SIZE") > 1:
        return "Open MPI"
    return None


def parse_coordinator(text: str) -> tuple[str, int]:
    """``HOST:PORT`` → ``(host, port)``; CLIError naming the bad value."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host:
        raise CLIError(f"--coordinator must be HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise CLIError(f"--coordinator port {port!r} is not an integer (in {text!r})") from None
    if not 0 < p < 65536:
        raise CLIError(f"--coordinator port must be in 1..65535, got {p}")
    return host, p


def check_distributed_args(args) -> Distributed | None:
    """Validate the flags without touching JAX; the :class:`Distributed` they ask for.

    Returns:
        None when no flag is given (single process, or a detected cluster).

    Raises:
        CLIError: only some of the three flags, a bad ``HOST:PORT``, or ``--process-id`` not
            below ``--num-processes``.
    """
    given = {
        "--coordinator": args.coordinator,
        "--num-processes": args.num_processes,
        "--process-id": args.process_id,
    }
    if all(v is None for v in given.values()):
        return None
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise CLIError(
            f"multi-process runs need --coordinator, --num-processes and --process-id; "
            f"missing {', '.join(missing)}"
        )
    parse_coordinator(args.coordinator)
    if args.process_id >= args.num_processes:
        raise CLIError(
            f"--process-id must be in 0..{args.num_processes - 1} for --num-processes "
            f"{args.num_processes}, got {args.process_id}"
        )
    return Distributed(args.process_id, args.num_processes, "flags")


def init_distributed(args) -> Distributed:
    """Start ``jax.distributed`` as the flags or the cluster environment ask (module doc).

    Call it before any JAX computation. Sets ``jax_cpu_collectives_implementation`` to
    ``"gloo"`` if it is unset (the command may set JAX options; the library never does).

    Returns:
        :class:`Distributed` (one process when neither flags nor a cluster are present).

    Raises:
        CLIError: bad flags (:func:`check_distributed_args`), or the processes did not all
            connect within ``--init-timeout`` (unreachable coordinator, wrong counts).
    """
    wanted = check_distributed_args(args)
    cluster = detect_cluster() if wanted is None else None
    if wanted is None and cluster is None:
        return Distributed()
    import jax

    if jax.config.values.get("jax_cpu_collectives_implementation") is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    timeout = max(1, int(round(args.init_timeout)))
    kwargs = {"initialization_timeout": timeout}
    if wanted is not None:
        kwargs.update(
            coordinator_address=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
        )
    try:
        jax.distributed.initialize(**kwargs)
    except Exception as err:  # JAX raises RuntimeError / ValueError for some bad input
        where = args.coordinator if wanted is not None else f"the {cluster} environment"
        msg = " ".join(str(err).split())[:300]
        raise CLIError(
            f"jax.distributed.initialize ({where}) failed within {timeout} s: {msg}"
        ) from None
    if wanted is not None:
        _check_agreement(wanted, args.coordinator)
    _report_started()
    return Distributed(
        jax.process_index(), jax.process_count(), wanted.source if wanted else cluster
    )


def _check_agreement(wanted: Distributed, coordinator: str) -> None:
    """All-gather every process's ``(--num-processes, --process-id, coordinator)``; CLIError in
    every process if they disagree with each other or with what JAX set up."""
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    mine = np.array([wanted.num_processes, wanted.process_id, zlib.crc32(coordinator.encode())])
    every = np.asarray(multihost_utils.process_allgather(mine)).reshape(-1, 3)
    n, ids = jax.process_count(), sorted(int(i) for i in every[:, 1])
    if set(every[:, 0]) != {n} or ids != list(range(n)) or len(set(every[:, 2])) != 1:
        raise CLIError(
            f"the {n} connected processes disagree: --num-processes "
            f"{sorted(set(int(v) for v in every[:, 0]))}, --process-id {ids}"
            + ("" if len(set(every[:, 2])) == 1 else ", different --coordinator")
        )


def agree_on_input(error: CLIError | None, dist: Distributed) -> None:
    """Raise in every process if the input was refused in any of them.

    For checks whose outcome may differ between processes (a file that one host cannot read,
    process 0's output folder): a process that went on alone would wait for the others in its
    first collective. With several processes this is an all-gather of one flag, so every process
    must call it at the same point.

    Raises:
        CLIError: ``error`` itself in the process that had it; in the others, one line naming
            the processes that refused the input.
    """
    if dist.num_processes > 1:
        import numpy as np
        from jax.experimental import multihost_utils

        every = np.asarray(multihost_utils.process_allgather(np.array([error is not None])))
        bad = [int(i) for i in np.flatnonzero(every.reshape(-1))]
        if error is None and bad:
            raise CLIError(
                f"process {', '.join(map(str, bad))} refused the input (see its error line)"
            )
    if error is not None:
        raise error


def _report_started() -> None:
    """In a supervised child: tell the parent that start-up succeeded (closes the pipe)."""
    fd = os.environ.pop(CHILD_ENV, None)
    if fd is not None:
        os.write(int(fd), b"1")
        os.close(int(fd))


def wants_distributed(args) -> bool:
    """Whether this run goes through ``jax.distributed`` (flags given, or a cluster detected)."""
    return check_distributed_args(args) is not None or detect_cluster() is not None


def is_supervised() -> bool:
    """True in the child process that :func:`supervise` started."""
    return CHILD_ENV in os.environ


def supervise_if_needed(args) -> int | None:
    """In a multi-process run's parent: :func:`supervise` this command and return its exit
    code; else (one process, or already the supervised child) None, and the caller goes on.

    Call it after the cheap input checks and before any JAX computation. ``args.argv`` (set by
    ``pneujax.cli.main``) and ``args.command`` give the command line to re-run.
    """
    if is_supervised() or not wants_distributed(args):
        return None
    return supervise(list(args.argv), args, args.command)


def supervise(argv: list[str], args, command: str) -> int:
    """Run ``python -m pneujax.cli argv`` as a child and watch its start-up (module doc).

    Returns:
        The child's exit code once it reported a successful start; 2 (after one line on stderr)
        if it died or stayed silent before that; 130 on Ctrl-C.
    """
    read_fd, write_fd = os.pipe()
    env = dict(os.environ, **{CHILD_ENV: str(write_fd)})
    proc = subprocess.Popen(
        [sys.executable, "-m", "pneujax.cli", *argv],
        env=env,
        pass_fds=(write_fd,),
        stderr=subprocess.PIPE,
    )
    os.close(write_fd)
    held: list[bytes] = []
    started = threading.Event()
    lock = threading.Lock()

    def pump():  # hold stderr back until the start is reported, then pass it through
        for line in iter(proc.stderr.readline, b""):
            with lock:
                if started.is_set():
                    sys.stderr.buffer.write(line)
                    sys.stderr.buffer.flush()
                else:
                    held.append(line)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    deadline = time.monotonic() + args.init_timeout + STARTUP_GRACE_S
    try:
        report, ready = b"", []
        while time.monotonic() < deadline:
            ready, _, _ = select.select([read_fd], [], [], 1.0)
            if ready:
                report = os.read(read_fd, 1)
                break
        os.close(read_fd)
        if report != b"1":
            return _failed_start(proc, thread, held, command, timed_out=not ready)
        with lock:
            started.set()
            for line in held:
                sys.stderr.buffer.write(line)
            sys.stderr.buffer.flush()
        code = proc.wait()
        thread.join(timeout=5)
        return code
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)  # the child stops as on Ctrl-C
        try:
            return proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            return 130


def _failed_start(proc, thread, held, command: str, timed_out: bool) -> int:
    """One line for a child that did not start: its own CLI error, or JAX's fatal status."""
    if timed_out:
        proc.kill()
    try:
        code = proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        code = proc.wait()
    thread.join(timeout=5)
    text = [b.decode(errors="replace").strip() for b in held]
    own = [t for t in text if t.startswith(f"pneujax {command}:")]
    if code == 2 and own:  # the child's own one-line error (bad input seen after the fork)
        print(own[-1], file=sys.stderr)
        return 2
    status = next((t for t in text if "absl::Status" in t or "Status:" in t), "")
    status = status.split("absl::Status:")[-1].strip() or (text[-1] if text else "")
    why = "timed out" if timed_out else f"exited with {code}"
    print(
        f"pneujax {command}: error: multi-process start-up failed ({why}: {status[:200]}); "
        "check --coordinator, --num-processes and --process-id and that every process runs",
        file=sys.stderr,
    )
    return 2
