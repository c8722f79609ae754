"""Analysis of an identification experiment: predicted error bars (CasADi
Jacobians of the window estimate), Monte Carlo, the Cramer-Rao bound,
output-error refinement and sensitivity tables."""

from ._accuracy import assert_accuracy
from ._assess import (
    FIT_FLOOR,
    FIT_RATIO_LIMIT,
    STD_BUDGET,
    ErrorBars,
    Mode,
    Validation,
    error_bars,
    fit_percent,
    h1_frf,
    model_frf,
    modes,
    reported_window,
    validate,
    window_jacobians,
    window_span,
)
from ._crlb import OutputErrorModel, crlb
from ._experiment import Experiment
from ._groups import group_max
from ._montecarlo import MonteCarloResult, monte_carlo, run_seed
from ._refine import RefineResult, initial_state, refine
from ._sensitivity import (
    Prediction,
    WindowSensitivity,
    ar1_acf,
    predict,
    window_estimate_function,
    window_sensitivity,
)
from ._tables import (
    anti_alias_table,
    format_sensitivity_table,
    quantization_table,
    sensitivity_table,
    unmodelled_spring,
)

__all__ = [
    "assert_accuracy",
    "FIT_FLOOR",
    "FIT_RATIO_LIMIT",
    "STD_BUDGET",
    "ErrorBars",
    "Mode",
    "Validation",
    "error_bars",
    "fit_percent",
    "h1_frf",
    "model_frf",
    "modes",
    "reported_window",
    "validate",
    "window_jacobians",
    "window_span",
    "OutputErrorModel",
    "crlb",
    "Experiment",
    "group_max",
    "MonteCarloResult",
    "monte_carlo",
    "run_seed",
    "RefineResult",
    "initial_state",
    "refine",
    "Prediction",
    "WindowSensitivity",
    "ar1_acf",
    "predict",
    "window_estimate_function",
    "window_sensitivity",
    "format_sensitivity_table",
    "quantization_table",
    "sensitivity_table",
    "unmodelled_spring",
    "anti_alias_table",
]
