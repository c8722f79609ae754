"""Identification: integral-chain regressors of the algebraic identity and the
on-line estimator (streaming, batch), all from the same CasADi Functions."""

from ._estimator import (
    DEFAULTS,
    NOT_READY,
    PLAIN,
    READY,
    AlgebraicEstimator,
    StepResult,
    WindowResult,
    _regressors,
    check_settings,
)
from ._regressors import MODULATIONS, QUADRATURES, Regressors

__all__ = [
    "AlgebraicEstimator",
    "StepResult",
    "WindowResult",
    "NOT_READY",
    "READY",
    "DEFAULTS",
    "PLAIN",
    "Regressors",
    "MODULATIONS",
    "QUADRATURES",
    "check_settings",
]
