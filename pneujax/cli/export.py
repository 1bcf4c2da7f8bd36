"""``pneujax export``: a controller with its tuned gains as a self-contained C99 module.

Writes into ``--out`` (all or nothing):

* ``pneujax_<name>.h``, ``pneujax_<name>.c`` — gains struct (filled by
  ``pneujax_<name>_tuned_gains``), state struct, ``pneujax_<name>_init(gains, state, meas, ref)``
  and ``pneujax_<name>_step(gains, state, meas, ref) -> u`` (:mod:`pneujax.export`), generated
  from the controller's own ``init``/``step`` at smoothing 0 with the sample time ``--dt`` fixed;
* ``README.txt`` — inputs, outputs and units, the sample time, the gains (file, mode,
  trajectory) and the pneujax commit the module came from.

Gains: ``--gains FILE`` (a ``pneujax-gains/1`` file from ``pneujax autotune``; ``--mode``
``per_trajectory`` takes the ``--trajectory`` entry, ``shared`` the shared set), or without it the
thesis' gains of ``--trajectory`` (:func:`pneujax.controllers.reference_gains`; an extended
controller's start gains). Bad input — a gains file for another controller, an unknown
trajectory, an output folder that cannot be written, a law the generator cannot lower (the
primitive is named) — is one line on stderr, exit code 2, and nothing written.
"""

from __future__ import annotations

import hashlib
import os
import subprocess

from .._timing import TS
from .common import OutputDir, parse_controllers, parse_trajectories, positive_float
from .inputs import load_gains_arg


def add_parser(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write a controller with its gains as a C99 module (.h, .c, README.txt)",
        description="Generate C99 source of a controller's exact law (from its own init/step) "
        "with the gains of a gains file or the thesis', for a real-time target.",
    )
    p.add_argument(
        "--controller",
        required=True,
        help="controller name: pid, smc, npid, gpi or an extended one (npid@y8+pva+spline64)",
    )
    p.add_argument(
        "--gains",
        default=None,
        metavar="FILE",
        help="gains JSON from 'pneujax autotune' (default: the thesis' gains of --trajectory)",
    )
    p.add_argument(
        "--trajectory",
        default="yd1",
        help="trajectory whose gains are exported (default yd1)",
    )
    p.add_argument(
        "--mode",
        default="per_trajectory",
        choices=["per_trajectory", "shared"],
        help="which gain set of the gains file (default per_trajectory)",
    )
    p.add_argument(
        "--dtype",
        default="float64",
        choices=["float64", "float32"],
        help="C real type: float64 (double, default) or float32 (float)",
    )
    p.add_argument(
        "--dt",
        type=positive_float,
        default=TS,
        help=f"sample time fixed in the module, s (default {TS:g})",
    )
    p.add_argument("--out", default="ctrl", help="output folder (default ctrl)")
    p.set_defaults(run=run)


def _commit() -> str:
    """The git commit of the pneujax source in use (``+dirty`` with local changes), or its
    version when it is not a git checkout."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(
            ["git", "-C", here, "describe", "--always", "--dirty", "--abbrev=40"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        out = None
    if out is not None and out.returncode == 0 and out.stdout.strip():
        return f"git {out.stdout.strip()}"
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"pneujax {version('pneujax')} (not a git checkout)"
    except PackageNotFoundError:
        return "unknown (not a git checkout)"


def _load(args, controller: str):
    """``(gains, provenance lines)`` of ``--gains`` / ``--mode`` / ``--trajectory``."""
    gains = load_gains_arg(args, controller, args.trajectory)
    if args.gains is None:
        return gains, [
            f"Gains: the thesis' gains of {args.trajectory} (pneujax.controllers.reference_gains;"
            " no --gains file)."
        ]
    with open(args.gains, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    what = f"trajectory {args.trajectory}" if args.mode == "per_trajectory" else "shared set"
    return gains, [
        f"Gains file: {os.path.abspath(args.gains)}",
        f"  sha256 {digest}",
        f"  entry: controllers[{controller!r}], {args.mode} ({what})",
    ]


def run(args) -> int:
    from ..export import export_controller

    (controller,) = parse_controllers(args.controller)
    (trajectory,) = parse_trajectories(args.trajectory)
    args.trajectory = trajectory
    gains, lines = _load(args, controller)
    with OutputDir(args.out) as out:
        prov = [
            f"Controller: {controller}",
            *lines,
            f"Reference the gains were tuned for: {trajectory}",
            f"pneujax source: {_commit()}",
            f"Command: pneujax export --controller {controller}"
            + (f" --gains {args.gains}" if args.gains else "")
            + f" --trajectory {trajectory} --mode {args.mode} --dtype {args.dtype}"
            f" --dt {args.dt:g} --out {args.out}",
        ]
        module = export_controller(
            controller, gains, dt=args.dt, dtype=args.dtype, provenance="\n".join(prov)
        )
        for name, text in module.files.items():
            out.write_text(name, text)
    print(
        f"wrote {out.path}/pneujax_{module.name}.h, .c, README.txt ({args.dtype}, dt {args.dt:g} s)"
    )
    return 0
