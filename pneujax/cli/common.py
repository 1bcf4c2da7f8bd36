"""Helpers shared by the subcommands: argument checks, output folders, atomic writes."""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

from ..controllers import CONTROLLERS, get_controller
from ..references import REFERENCES, THESIS_TRAJECTORIES


class CLIError(Exception):
    """A bad command-line input: reported as one line, exit code 2."""


def parse_names(text: str, valid, what: str) -> list[str]:
    """Comma-separated names, each checked against ``valid`` (``"all"`` means all of them)."""
    valid = list(valid)
    if text.strip() == "all":
        return valid
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise CLIError(f"no {what} given; valid: {', '.join(valid)}")
    for n in names:
        if n not in valid:
            raise CLIError(f"unknown {what} {n!r}; valid: {', '.join(valid)}")
    if len(set(names)) != len(names):
        raise CLIError(f"{what} listed twice in {text!r}")
    return names


def parse_controllers(text: str) -> list[str]:
    """Comma-separated controller names (``"all"``: the registry), each a registry name or an
    extended one (``"npid@y8+pva+spline64"``, :mod:`pneujax.controllers.extend`), checked with
    :func:`pneujax.controllers.get_controller` and returned in canonical spelling."""
    if text.strip() == "all":
        return list(CONTROLLERS)
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise CLIError(f"no controller given; valid: {', '.join(CONTROLLERS)}")
    out = []
    for n in names:
        try:
            out.append(get_controller(n).name)
        except ValueError as err:
            raise CLIError(str(err)) from None
    if len(set(out)) != len(out):
        raise CLIError(f"controller listed twice in {text!r}")
    return out


def parse_trajectories(text: str, thesis_only: bool = False) -> list[str]:
    """Comma-separated trajectory names; ``"all"`` is the thesis' six (never the trajectories a
    program registered, e.g. from ``--trajectory-file``)."""
    if text.strip() == "all":
        return list(THESIS_TRAJECTORIES)
    return parse_names(text, THESIS_TRAJECTORIES if thesis_only else REFERENCES, "trajectory")


def positive_int(text: str) -> int:
    """argparse type: an integer > 0 (argparse reports a bad one with exit code 2)."""
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {v}")
    return v


def float_type(minimum: float | None = None, strict: bool = False):
    """An argparse type: a finite float ``>= minimum`` (``> minimum`` when ``strict``), parsed
    by :func:`pneujax._numbers.parse_float` (argparse reports a bad one with exit code 2)."""
    import argparse

    from .._numbers import parse_float

    def parse(text: str) -> float:
        try:
            return parse_float(text, "value", minimum=minimum, strict=strict)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err).removeprefix("value: ")) from None

    return parse


positive_float = float_type(0.0, strict=True)
"""argparse type: a finite float > 0."""

nonnegative_float = float_type(0.0)
"""argparse type: a finite float >= 0."""


class OutputDir:
    """An output folder written all-or-nothing.

    Files are written into a hidden staging folder next to the target; :meth:`commit` moves them
    into the target folder, and :meth:`discard` removes the staging folder (on an error), so a
    failed run leaves no partial output. The target's parent must be writable: that is checked
    up front, before any computation. As a context manager it commits when the block ends
    normally and discards on any exception (``KeyboardInterrupt`` included)::

        with OutputDir(args.out) as out:
            out.write_text("rmse.md", text)
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise CLIError(f"output folder {str(self.path)!r} exists and is not a folder")
        parent = self.path.parent if str(self.path.parent) else Path(".")
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.stage = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
        except OSError as err:
            raise CLIError(f"cannot write output folder {str(self.path)!r}: {err}") from None
        if self.path.exists() and not os.access(self.path, os.W_OK):
            self.discard()
            raise CLIError(f"cannot write output folder {str(self.path)!r}: permission denied")

    def file(self, name: str) -> Path:
        """Path of ``name`` inside the staging folder."""
        p = self.stage / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_json(self, name: str, obj) -> Path:
        p = self.file(name)
        p.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
        return p

    def write_text(self, name: str, text: str) -> Path:
        p = self.file(name)
        p.write_text(text, encoding="utf-8")
        return p

    def __enter__(self) -> OutputDir:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.commit()
        else:
            self.discard()
        return False  # never swallow the exception

    def commit(self) -> Path:
        """Move every staged file into the target folder (created if needed); once only."""
        if not self.stage.exists():  # already committed or discarded
            return self.path
        self.path.mkdir(parents=True, exist_ok=True)
        for src in sorted(self.stage.rglob("*")):
            if src.is_file():
                dst = self.path / src.relative_to(self.stage)
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
        shutil.rmtree(self.stage, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)


def progress(line: str) -> None:
    """One progress line on stderr (overwritten in place on a terminal)."""
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line[:150].ljust(150))
    else:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()


def progress_done() -> None:
    if sys.stderr.isatty():
        sys.stderr.write("\n")
        sys.stderr.flush()
