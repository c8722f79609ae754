"""msd_casadi: on-line algebraic identification of mass, damping and stiffness
in multi-DOF vibrating systems from position measurements, built on CasADi.

The model, the integral-chain regressors and the estimator are CasADi
expressions built once; the streaming estimator, the batch path and the
generated C are all evaluated from them.

Subpackages, in the order of the data flow: :mod:`~msd_casadi.model`,
:mod:`~msd_casadi.plant`, :mod:`~msd_casadi.identification`,
:mod:`~msd_casadi.control`, :mod:`~msd_casadi.analysis`,
:mod:`~msd_casadi.monitoring`, :mod:`~msd_casadi.codegen` (imported on demand).
"""

from ._version import __version__
from .analysis import (
    Experiment,
    MonteCarloResult,
    OutputErrorModel,
    Prediction,
    RefineResult,
    WindowSensitivity,
    assert_accuracy,
    crlb,
    group_max,
    initial_state,
    monte_carlo,
    predict,
    refine,
    window_sensitivity,
)
from .control import (
    ClosedLoopResult,
    Flatness,
    FlatnessController,
    Gains,
    GPIController,
    SwitchSettings,
    closed_loop_poles,
    flat_gains,
    gpi_gains,
    hurwitz_gains,
    simulate_closed_loop,
    tracking_rms,
)
from .errors import InputError, NotReadyError
from .identification import (
    PRESETS,
    AlgebraicEstimator,
    EstimatorSettings,
    Regressors,
    StepResult,
    WindowResult,
)
from .io import check_record, read_record, write_csv
from .model import GROUND, Element, Model, Topology, chain, load_model
from .plant import (
    BENCHMARK_THETA,
    Multisine,
    Record,
    Reference,
    Segment,
    benchmark_record,
    foh_discretize,
    multisine,
    random_chain_theta,
    simulate,
)
from .status import Reason, Status

__all__ = [
    "__version__",
    "Experiment",
    "MonteCarloResult",
    "OutputErrorModel",
    "Prediction",
    "RefineResult",
    "WindowSensitivity",
    "assert_accuracy",
    "crlb",
    "group_max",
    "initial_state",
    "monte_carlo",
    "predict",
    "refine",
    "window_sensitivity",
    "ClosedLoopResult",
    "Flatness",
    "FlatnessController",
    "Gains",
    "GPIController",
    "SwitchSettings",
    "closed_loop_poles",
    "flat_gains",
    "gpi_gains",
    "hurwitz_gains",
    "simulate_closed_loop",
    "tracking_rms",
    "InputError",
    "NotReadyError",
    "PRESETS",
    "EstimatorSettings",
    "Status",
    "Reason",
    "AlgebraicEstimator",
    "Regressors",
    "StepResult",
    "WindowResult",
    "check_record",
    "read_record",
    "write_csv",
    "GROUND",
    "Element",
    "Model",
    "Topology",
    "load_model",
    "chain",
    "BENCHMARK_THETA",
    "Multisine",
    "Record",
    "Reference",
    "Segment",
    "benchmark_record",
    "foh_discretize",
    "multisine",
    "random_chain_theta",
    "simulate",
]
