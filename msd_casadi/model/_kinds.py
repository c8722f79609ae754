"""Kinds of parameters and their SI units, in one place.

A parameter's kind is the first letter of its name when that is ``m``
(mass, kg), ``c`` (damper, N s/m) or ``k`` (spring, N/m), the names every
model builder of the package gives; any other name is its own kind.
"""

from __future__ import annotations

__all__ = ["UNITS", "parameter_kind", "unit_of"]

#: SI unit of each kind of parameter.
UNITS = {"m": "kg", "c": "N s/m", "k": "N/m"}


def parameter_kind(name: str) -> str:
    """``"m"``, ``"c"`` or ``"k"`` for a mass, damper or spring; else the name."""
    return name[0] if name[:1] in UNITS else name


def unit_of(name: str) -> str:
    """SI unit of a parameter by its name (``"SI"`` when its kind is unknown)."""
    return UNITS.get(name[:1], "SI")
