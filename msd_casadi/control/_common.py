"""Checks and symbolic helpers shared by the controllers."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError
from ..model import Model

__all__ = ["MAX_POLE_DT"]


#: Largest accepted ``|pole| * h`` (fastest closed-loop pole times the sample
#: time): beyond it the sampled loop departs visibly from the continuous design.
MAX_POLE_DT = 0.1

#: Finite-value test used inside the Functions (NaN fails every comparison).
_BIG = 1e300


def _finite(*exprs):
    """1 if every entry of the expressions is finite, else 0 (symbolic)."""
    ok = ca.SX(1)
    for ex in exprs:
        for j in range(ex.numel()):
            ok = ok * ca.if_else(ca.fabs(ex[j]) < _BIG, 1, 0)
    return ok


def _check_flat(model: Model) -> np.ndarray:
    """Inverse of B, or InputError if the positions are not flat outputs."""
    n, m = model.n, model.n_inputs
    B = model.B
    if m != n or np.linalg.matrix_rank(B) < n or np.linalg.cond(B) > 1e12:
        raise InputError(
            f"the positions are flat outputs only when B is square and invertible; "
            f"this model has B of shape {B.shape} and rank {np.linalg.matrix_rank(B)}"
        )
    return np.linalg.inv(B)


# -- flatness ------------------------------------------------------------------------


def _check_theta(model: Model, theta) -> np.ndarray:
    try:
        th = np.asarray(theta, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("theta must be a numeric vector") from None
    if th.size != model.n_params:
        raise InputError(
            f"theta has {th.size} entries, the model has {model.n_params} parameters {model.names}"
        )
    if not np.all(np.isfinite(th)):
        raise InputError("theta contains NaN or Inf")
    M = model.matrices(th)[0]
    if np.any(np.diag(M) <= 0):
        raise InputError(f"theta gives a non-positive mass ({np.diag(M).min():g} kg): refused")
    return th


def _vector(name, v, size):
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a numeric vector") from None
    if a.size != size:
        raise InputError(f"{name} has {a.size} entries, expected {size}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or Inf; no force computed")
    return a


def _ref(ref, n):
    try:
        R = np.asarray(ref, dtype=float)
    except (TypeError, ValueError):
        raise InputError("ref must be a numeric array") from None
    if R.ndim != 2 or R.shape[0] < 3 or R.shape[1] != n:
        raise InputError(
            f"ref must be (>=3, {n}): reference and its first two derivatives, got shape {R.shape}"
        )
    if not np.all(np.isfinite(R[:3])):
        raise InputError("ref contains NaN or Inf; no force computed")
    return R[:3]


# -- controllers -------------------------------------------------------------------
_FN_CACHE: dict = {}
