"""msd_casadi: on-line algebraic identification of mass, damping and stiffness
in multi-DOF vibrating systems from position measurements, built on CasADi.

The model, the integral-chain regressors and the estimator are CasADi
expressions built once; the streaming estimator, the batch path and the
generated C are all evaluated from them.
"""

from .errors import InputError, NotReadyError
from .estimator import (DEFAULTS, NOT_READY, PLAIN, READY, AlgebraicEstimator, StepResult,
                        WindowResult, check_record)
from .examples import BENCHMARK_THETA, benchmark_record, random_chain_theta
from .io import read_record, write_csv
from .model import GROUND, Element, Model, Topology, chain
from .closedloop import ClosedLoopResult, SwitchSettings, simulate_closed_loop, tracking_rms
from .control import (FlatnessController, Flatness, Gains, GPIController, closed_loop_poles,
                      flat_gains, gpi_gains, hurwitz_gains)
from .reference import Multisine, Reference, Segment
from .regressors import Regressors
from .simulate import Record, foh_discretize, multisine, simulate
from .sensitivity import (Experiment, Prediction, WindowSensitivity, assert_accuracy, predict,
                          window_sensitivity)
from .montecarlo import MonteCarloResult, monte_carlo

__version__ = "0.1.0"

__all__ = [
    "AlgebraicEstimator", "StepResult", "WindowResult", "READY", "NOT_READY", "check_record",
    "DEFAULTS", "PLAIN",
    "InputError", "NotReadyError",
    "BENCHMARK_THETA", "benchmark_record", "random_chain_theta",
    "read_record", "write_csv",
    "GROUND", "Element", "Model", "Topology", "chain",
    "Regressors",
    "Flatness", "FlatnessController", "GPIController", "Gains", "closed_loop_poles",
    "flat_gains", "gpi_gains", "hurwitz_gains",
    "Multisine", "Reference", "Segment",
    "ClosedLoopResult", "SwitchSettings", "simulate_closed_loop", "tracking_rms",
    "Record", "foh_discretize", "multisine", "simulate",
    "Experiment", "Prediction", "WindowSensitivity", "assert_accuracy", "predict",
    "window_sensitivity", "MonteCarloResult", "monte_carlo",
]

# sensitivity of the estimates: Cramer-Rao bound and output-error refinement
from .crlb import OutputErrorModel, crlb, group_max  # noqa: E402
from .refine import RefineResult, initial_state, refine  # noqa: E402

__all__ += ["OutputErrorModel", "crlb", "group_max", "RefineResult", "initial_state", "refine"]
