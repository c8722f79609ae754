"""Figures per group of parameters (masses, dampers, springs)."""

from __future__ import annotations

import numpy as np

from ..model import Model, parameter_kind

__all__ = ["group_max"]


def group_max(names, values) -> dict:
    """Largest ``|value|`` over each group of parameters (masses, dampers, springs).

    Parameters
    ----------
    names : Model or sequence of str
        The model, or its parameter names.
    values : array_like (p,)
        One number per parameter (e.g. relative errors).

    Returns
    -------
    dict
        ``{"m": .., "c": .., "k": ..}``; parameters of another kind under
        their own names (:func:`~msd_casadi.model.parameter_kind`).

    Examples
    --------
    >>> from msd_casadi.analysis import group_max
    >>> group_max(["m1", "m2", "c1", "k1", "k2"], [0.1, -0.3, 2.0, 5.0, -7.0])
    {'m': 0.3, 'c': 2.0, 'k': 7.0}
    """
    if isinstance(names, Model):
        names = names.names
    out: dict = {}
    for nm, v in zip(names, np.abs(np.asarray(values, dtype=float).reshape(-1))):
        key = parameter_kind(nm)
        out[key] = max(out.get(key, 0.0), float(v))
    return out
