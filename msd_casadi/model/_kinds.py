"""Kinds of parameters and their SI units, in one place.

A parameter's kind is the longest of the prefixes below that its name
starts with: ``m`` (mass, kg), ``c`` (viscous damper, N s/m), ``k``
(spring, N/m), ``q`` (cubic spring, N/m^3), ``fc`` (Coulomb friction, N)
and ``fo`` (constant force offset, N), the names every model builder of
the package gives (and a model file must keep); any other name is its own
kind.
"""

from __future__ import annotations

__all__ = ["UNITS", "KIND_OF_ELEMENT", "parameter_kind", "unit_of"]

#: SI unit of each kind of parameter.
UNITS = {
    "m": "kg",
    "c": "N s/m",
    "k": "N/m",
    "q": "N/m^3",
    "fc": "N",
    "fo": "N",
}

#: The parameter kind (name prefix) of each kind of element.
KIND_OF_ELEMENT = {
    "mass": "m",
    "damper": "c",
    "spring": "k",
    "cubic_spring": "q",
    "coulomb": "fc",
    "offset": "fo",
}


def parameter_kind(name: str) -> str:
    """Kind of a parameter from its name: the longest prefix of :data:`UNITS` it starts with.

    Parameters
    ----------
    name : str
        Parameter name, as in :attr:`Model.names`.

    Returns
    -------
    str
        ``"m"``, ``"c"``, ``"k"``, ``"q"``, ``"fc"`` or ``"fo"`` for a mass,
        damper, spring, cubic spring, Coulomb friction or offset; any other
        name is its own kind.

    Examples
    --------
    >>> from msd_casadi.model import parameter_kind
    >>> parameter_kind("k3"), parameter_kind("fc1"), parameter_kind("offset")
    ('k', 'fc', 'offset')
    """
    for prefix in sorted(UNITS, key=len, reverse=True):
        if name.startswith(prefix):
            return prefix
    return name


def unit_of(name: str) -> str:
    """SI unit of a parameter by its name.

    Parameters
    ----------
    name : str
        Parameter name, as in :attr:`Model.names`.

    Returns
    -------
    str
        The unit of its kind (:data:`UNITS`); ``"SI"`` when the kind is
        unknown.

    Examples
    --------
    >>> from msd_casadi.model import unit_of
    >>> unit_of("c2"), unit_of("q1"), unit_of("offset")
    ('N s/m', 'N/m^3', 'SI')
    """
    return UNITS.get(parameter_kind(name), "SI")
