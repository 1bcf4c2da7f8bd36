"""The ``pneujax`` command: a thin layer of argument parsing over the library.

``main`` turns float64 on (the library itself never touches JAX's configuration), dispatches to
a subcommand, and turns every input error into one line on stderr and exit code 2 (no
traceback).
"""

from __future__ import annotations

import argparse
import sys

from .common import CLIError


def build_parser() -> argparse.ArgumentParser:
    from . import autotune, simulate

    parser = argparse.ArgumentParser(
        prog="pneujax",
        description="Differentiable pneumatic piston simulator and controller auto-tuner "
        "(J. Weist's thesis, ch. 2-5).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    autotune.add_parser(sub)
    simulate.add_parser(sub)
    return parser


def main(argv=None) -> int:
    """Entry point of the ``pneujax`` command; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse itself exits with 2 on a usage error
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))
    try:
        return int(args.run(args) or 0)
    except (CLIError, ValueError) as err:
        print(f"pneujax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pneujax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
