"""Identification: the estimator's settings, the integral-chain regressors of
the algebraic identity and the on-line estimator (streaming and batch), all
evaluated from the same CasADi Functions.

Strategy objects, one class per file and registered in one place each:
modulating functions (:data:`MODULATIONS`), chain layouts (chosen by the
modulation) and quadratures (:data:`QUADRATURES`).

After :meth:`AlgebraicEstimator.fit`, ``verdict_`` (:class:`Verdict`) says
whether the estimate can be used: ``ok``, ``not_ready``, ``implausible`` or
``mismatch``, with reasons and reason codes.
"""

from ._efficient import (
    FACTORIALS,
    IV_MIN_RCOND,
    MAX_STEP_NORM,
    SAFEGUARD_TOL,
    efficient_covariance,
    iv_functions,
)
from ._estimator import AlgebraicEstimator, StepResult
from ._layouts import ChainLayout
from ._modulation import MODULATIONS, Modulation, resolve_modulation
from ._quadrature import QUADRATURES, Quadrature
from ._regressors import Regressors, regressors_for
from ._runner import (
    FLOAT_MAX_WINDOW_STEPS,
    RCOND_FLOOR,
    RCOND_GROWTH,
    RCOND_REPLACE_FLOOR,
    RCOND_REPLACE_GROWTH,
    RCOND_REPLACE_MIN,
    REJECT_FACTOR,
    REJECT_FLOOR,
    REJECT_MEMORY,
    WindowResult,
    outside_bounds,
    parameter_bounds,
)
from ._settings import (
    METHODS,
    PRESETS,
    EstimatorSettings,
    add_arguments,
    from_arguments,
    settings_from,
)
from ._verdict import RESIDUAL_RATIO_LIMIT, Verdict, data_noise

__all__ = [
    "AlgebraicEstimator",
    "StepResult",
    "efficient_covariance",
    "iv_functions",
    "FACTORIALS",
    "IV_MIN_RCOND",
    "MAX_STEP_NORM",
    "SAFEGUARD_TOL",
    "WindowResult",
    "EstimatorSettings",
    "PRESETS",
    "METHODS",
    "settings_from",
    "add_arguments",
    "from_arguments",
    "Regressors",
    "regressors_for",
    "MODULATIONS",
    "Modulation",
    "resolve_modulation",
    "QUADRATURES",
    "Quadrature",
    "ChainLayout",
    "Verdict",
    "data_noise",
    "RESIDUAL_RATIO_LIMIT",
    "outside_bounds",
    "parameter_bounds",
    "RCOND_GROWTH",
    "RCOND_FLOOR",
    "REJECT_FACTOR",
    "REJECT_FLOOR",
    "REJECT_MEMORY",
    "RCOND_REPLACE_GROWTH",
    "RCOND_REPLACE_MIN",
    "RCOND_REPLACE_FLOOR",
    "FLOAT_MAX_WINDOW_STEPS",
]
