"""Command-line inputs shared by the commands: the plant
(``--preset {test-bed,thesis}``, default ``test-bed``, or ``--plant FILE``, a ``pneujax-plant/1``
file, e.g. from ``pneujax fit``) and ``--trajectory-file CSV`` (the user's own desired
trajectory, columns ``t,y_d`` in s and m; ``simulate`` and ``autotune``), and the gains of
``--gains FILE`` / ``--mode`` (``export`` and ``check-bench``).

Each ``add_*`` adds the option to a parser; each ``load_*`` turns the parsed value into library
objects, raising :class:`CLIError` (one line, exit code 2) on a bad file. Load them before any
output folder is created, so that a bad file leaves nothing written.
"""

from __future__ import annotations

from .._timing import TS
from ..references import REFERENCES, Reference
from .common import CLIError

PRESETS = {"test-bed": "PlantParams.test_bed()", "thesis": "PlantParams()"}
"""``--preset`` names and the plant each stands for: ``test-bed`` is the App. A model with the
unmodelled effects on, calibrated to the bench's Table 5.4 (:meth:`PlantParams.test_bed`);
``thesis`` is the chapter-2 / App. A model exactly as printed (:class:`PlantParams`)."""

DEFAULT_PRESET = "test-bed"
"""The plant every command uses when neither ``--preset`` nor ``--plant`` is given (README,
"Which plant"): the one closest to the bench the thesis measured."""


def add_plant_arg(parser, what: str = "the plant simulated") -> None:
    """Add ``--preset {test-bed,thesis}`` and ``--plant FILE`` (which overrides the preset).

    Args:
        parser: An argparse (sub)parser.
        what: What the plant is for, in the help text (e.g. ``"the start values"``).
    """
    parser.add_argument(
        "--preset",
        default=DEFAULT_PRESET,
        choices=list(PRESETS),
        help=f"{what}: test-bed (PlantParams.test_bed(), the App. A model calibrated to the "
        "bench's Table 5.4 with its unmodelled effects; default) or thesis (PlantParams(), "
        "the App. A model as printed)",
    )
    parser.add_argument(
        "--plant",
        default=None,
        metavar="FILE",
        help=f"{what} from a pneujax-plant/1 JSON (e.g. written by 'pneujax fit'); overrides "
        "--preset",
    )


def preset_plant(name: str):
    """The :class:`PlantParams` of the ``--preset`` ``name`` (:data:`PRESETS`)."""
    from ..params import PlantParams

    if name not in PRESETS:
        raise CLIError(f"unknown --preset {name!r}; valid: {', '.join(PRESETS)}")
    return PlantParams.test_bed() if name == "test-bed" else PlantParams()


def load_plant_arg(args):
    """The :class:`PlantParams` of ``--plant`` if given, else of ``--preset`` (never None)."""
    return read_plant_arg(args)[0]


def read_plant_arg(args):
    """``(params, stderr)``: :func:`load_plant_arg`'s plant and the ``--plant`` file's standard
    errors (:func:`pneujax.plant_io.read_plant`; None for a preset or a file without them)."""
    from ..plant_io import read_plant

    path = getattr(args, "plant", None)
    if path is None:
        return preset_plant(getattr(args, "preset", DEFAULT_PRESET)), None
    try:
        return read_plant(path)
    except ValueError as err:
        raise CLIError(str(err)) from None


def plant_label(args) -> str:
    """How tables, plots and reports name the plant of ``args``: ``"plant file PATH"`` or
    ``"preset test-bed (PlantParams.test_bed())"``."""
    path = getattr(args, "plant", None)
    if path is not None:
        return f"plant file {path}"
    name = getattr(args, "preset", DEFAULT_PRESET)
    return f"preset {name} ({PRESETS[name]})"


def add_trajectory_file_arg(parser) -> None:
    """Add ``--trajectory-file CSV`` (repeatable)."""
    parser.add_argument(
        "--trajectory-file",
        action="append",
        default=[],
        metavar="CSV",
        help="a desired trajectory from a CSV with header t,y_d (s, m), resampled to the 1.5 ms "
        "sample time; named after the file's stem; repeat for several",
    )


def load_trajectory_file_arg(args, params=None, dt: float = TS) -> list[Reference]:
    """The references of ``--trajectory-file`` (in the order given; empty when none).

    Args:
        args: Parsed arguments.
        params: Plant parameters whose stroke ``L`` bounds ``y_d`` (default: ``--preset``'s).
        dt: Controller sample time, s.

    Raises:
        CLIError: a bad file, or a name (file stem) that is a built-in trajectory or is given
            twice.
    """
    stroke = float((params if params is not None else load_plant_arg(args)).L)
    refs = []
    for path in getattr(args, "trajectory_file", None) or []:
        try:
            ref = Reference.from_csv(path, dt=dt, stroke=stroke)
        except ValueError as err:
            raise CLIError(str(err)) from None
        builtin = REFERENCES.get(ref.name)
        if builtin is not None and builtin.reconstructed:
            raise CLIError(
                f"--trajectory-file {path!r}: its name {ref.name!r} is a built-in trajectory; "
                "rename the file"
            )
        if any(r.name == ref.name for r in refs):
            raise CLIError(f"--trajectory-file: two files are named {ref.name!r}")
        refs.append(ref)
    return refs


def load_gains_arg(args, controller: str, trajectory: str):
    """The gains of ``--gains FILE`` (a ``pneujax autotune`` gains JSON; ``--mode`` picks the
    per-trajectory or the shared set) for ``trajectory``, or with no file the thesis' gains of
    it (:func:`pneujax.controllers.reference_gains`: yd1's for a trajectory of the user's).
    Used by ``pneujax export`` and ``check-bench``.

    Raises:
        CLIError: ``--mode shared`` without a gains file.
        ValueError: a bad gains file (:func:`pneujax.gains_io.load_gains`).
    """
    if args.gains is None:
        if args.mode == "shared":
            raise CLIError("--mode shared needs a gains file (--gains FILE)")
        from ..controllers import reference_gains

        return reference_gains(controller, trajectory)
    from ..gains_io import load_gains

    return load_gains(args.gains, controller, trajectory, args.mode)
