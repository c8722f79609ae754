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
    """Kind of a parameter from its name: ``"m"``, ``"c"``, ``"k"`` or the name itself.

    Parameters
    ----------
    name : str
        Parameter name, as in :attr:`Model.names`.

    Returns
    -------
    str
        ``"m"``, ``"c"`` or ``"k"`` for a mass, damper or spring (the first
        letter of the name); any other name is its own kind.

    Examples
    --------
    >>> from msd_casadi.model import parameter_kind
    >>> parameter_kind("k3"), parameter_kind("offset")
    ('k', 'offset')
    """
    return name[0] if name[:1] in UNITS else name


def unit_of(name: str) -> str:
    """SI unit of a parameter by its name.

    Parameters
    ----------
    name : str
        Parameter name, as in :attr:`Model.names`.

    Returns
    -------
    str
        ``"kg"``, ``"N s/m"`` or ``"N/m"`` (see :data:`UNITS`); ``"SI"`` when
        the kind is unknown.

    Examples
    --------
    >>> from msd_casadi.model import unit_of
    >>> unit_of("c2"), unit_of("offset")
    ('N s/m', 'SI')
    """
    return UNITS.get(name[:1], "SI")
