"""pneujax: a differentiable JAX simulator of a differential pneumatic piston and its controllers.

Plant of J. Weist's thesis ch. 2 / App. A, the three controllers of ch. 3, and closed-loop
simulation that jit-compiles, vmaps and differentiates.

Precision: the library never changes JAX's configuration. Simulations are meant to run in
float64; enable it once at the start of your program::

    import jax
    jax.config.update("jax_enable_x64", True)

(or set the environment variable ``JAX_ENABLE_X64=1``). The ``pneujax`` command does this in its
``main``.

Speed on CPU: the library changes no environment variable either. Call
:func:`pneujax.enable_compiled_cpu_loops` once at the start of your program, before any JAX
computation: it sets the XLA option that compiles each simulation loop into a single kernel, 4-6×
faster on CPU. A program that runs many simulations on CPU without it gets one
:class:`CompiledLoopsHint` warning. See :mod:`pneujax._xla`.
"""

from ._observability import (
    OBSERVABILITY_CASES,
    OBSERVABILITY_SENSORS,
    ObservabilityResult,
    ObservabilityScales,
    lie_derivatives,
    observability,
)
from ._open_loop import OpenLoopResult, open_loop, rest_state
from ._simulate import (
    STATUS_BOUNDED,
    STATUS_NONFINITE,
    STATUS_OK,
    LoopOptions,
    Metrics,
    SimResult,
    reference_arrays,
    rollout,
    simulate,
    stack_references,
    tracking_metrics,
    tracking_rmse,
)
from ._timing import TS
from ._xla import CompiledLoopsHint, compiled_cpu_loops, enable_compiled_cpu_loops
from .controllers import (
    CONTROLLERS,
    THESIS_RMSE_MM,
    Controller,
    NPIDGains,
    PIDGains,
    SMCGains,
    get_controller,
    thesis_gains,
)
from .dynamics import b_coefficient, chamber_volumes, dynamics, gamma_bar, piston_force
from .fit import FitResult, fit_plant
from .grid import GridResult, GridSpec, evaluate_grid, grid_points, parse_grid_spec
from .integrator import INTEGRATORS, advance, rk4_step, ros2_step
from .logs import Log, load_log
from .params import MAX_DELAY, P_ATM, PlantParams
from .plant import PlantState, measure, plant_init, plant_step, valve_opening
from .plant_io import load_plant, save_plant
from .references import (
    REFERENCES,
    THESIS_TRAJECTORIES,
    Reference,
    get_reference,
    register_reference,
    rmse,
)
from .signals import APPENDIX_A_SIGNALS, appendix_a_signal
from .status import RESULTS
from .valve import flow_function, mass_flows, orifice_flow

__all__ = [
    "APPENDIX_A_SIGNALS",
    "CONTROLLERS",
    "CompiledLoopsHint",
    "Controller",
    "FitResult",
    "GridResult",
    "GridSpec",
    "INTEGRATORS",
    "Log",
    "LoopOptions",
    "MAX_DELAY",
    "Metrics",
    "NPIDGains",
    "OBSERVABILITY_CASES",
    "OBSERVABILITY_SENSORS",
    "ObservabilityResult",
    "ObservabilityScales",
    "OpenLoopResult",
    "PIDGains",
    "P_ATM",
    "PlantParams",
    "PlantState",
    "REFERENCES",
    "RESULTS",
    "STATUS_BOUNDED",
    "STATUS_NONFINITE",
    "STATUS_OK",
    "Reference",
    "SMCGains",
    "SimResult",
    "THESIS_RMSE_MM",
    "THESIS_TRAJECTORIES",
    "TS",
    "advance",
    "appendix_a_signal",
    "b_coefficient",
    "chamber_volumes",
    "compiled_cpu_loops",
    "dynamics",
    "enable_compiled_cpu_loops",
    "evaluate_grid",
    "fit_plant",
    "flow_function",
    "gamma_bar",
    "get_controller",
    "get_reference",
    "grid_points",
    "mass_flows",
    "lie_derivatives",
    "load_log",
    "load_plant",
    "observability",
    "open_loop",
    "orifice_flow",
    "parse_grid_spec",
    "piston_force",
    "plant_init",
    "plant_step",
    "measure",
    "valve_opening",
    "reference_arrays",
    "register_reference",
    "rest_state",
    "save_plant",
    "rk4_step",
    "rmse",
    "rollout",
    "ros2_step",
    "simulate",
    "stack_references",
    "thesis_gains",
    "tracking_metrics",
    "tracking_rmse",
]
