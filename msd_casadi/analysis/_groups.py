"""Figures per group of parameters (masses, dampers, springs)."""

from __future__ import annotations

import numpy as np

from ..model import Model, parameter_kind

__all__ = ["group_max"]


def group_max(names, values) -> dict:
    """Largest ``|value|`` over each group of parameters: ``{"m": .., "c": ..,
    "k": ..}`` for the masses, dampers and springs (other parameters under
    their own names).  ``names`` is a :class:`~msd_casadi.Model` or its
    parameter names, ``values`` one number per parameter."""
    if isinstance(names, Model):
        names = names.names
    out: dict = {}
    for nm, v in zip(names, np.abs(np.asarray(values, dtype=float).reshape(-1))):
        key = parameter_kind(nm)
        out[key] = max(out.get(key, 0.0), float(v))
    return out
