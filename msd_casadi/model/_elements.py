"""Elements of a lumped mechanical network: springs and dampers between
carriages or to ground, and forces that are nonlinear in the motion but
linear in their parameter (cubic springs, Coulomb friction, offsets)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError, is_number
from ._kinds import KIND_OF_ELEMENT, parameter_kind

__all__ = ["GROUND", "Element", "ELEMENT_KINDS", "NONLINEAR_KINDS"]

#: Index used for the ground (the fixed frame) in :class:`Element`.
GROUND = -1

#: Kinds of element between two carriages (or a carriage and ground).
ELEMENT_KINDS = ("spring", "damper", "cubic_spring", "coulomb", "offset")

#: The kinds whose force is nonlinear in the motion (linear in the parameter):
#: ``q (x_a - x_b)^3``, ``F_c sign(x_a' - x_b')`` and a constant force on ``a``.
NONLINEAR_KINDS = ("cubic_spring", "coulomb", "offset")


@dataclass(frozen=True)
class Element:
    """An element between two carriages, or a carriage and ground.

    The force the element exerts on end ``a`` is, with ``r = x_a - x_b``
    (``x`` of the ground = 0), ``-f`` and on end ``b`` it is ``+f``, where
    ``f`` is ``k r`` (spring), ``c r'`` (damper), ``q r^3`` (cubic spring),
    ``F_c sign(r')`` (Coulomb friction; the estimator takes the sign from
    the measured positions, ``sign(r[k] - r[k-1])``) or ``f_0`` (offset: a
    constant force on carriage ``a`` alone, ``b`` must be ground).  In the
    equations of motion ``M x'' + C x' + K x + N(theta) w(x) = B u`` the
    last three are the columns of ``N`` and the signals ``w``.

    Parameters
    ----------
    kind : {"spring", "damper", "cubic_spring", "coulomb", "offset"}
        Spring (N/m), viscous damper (N s/m), cubic spring (N/m^3),
        Coulomb friction (N) or constant force offset (N).
    a, b : int
        Carriage indices (0-based) of the two ends; :data:`GROUND` (-1) for
        the fixed frame.  ``a != b`` and at most one end is ground.
    value : float or None
        Known value in SI units, or ``None`` if the element is to be
        identified.
    name : str, optional
        Parameter name used when the element is unknown (default ``c<i>``,
        ``k<i>``, ``q<i>``, ``fc<i>`` or ``fo<i>``, numbered in the order of
        the topology's elements of that kind).  It must start with its
        kind's prefix (:data:`~msd_casadi.model.KIND_OF_ELEMENT`): the
        units, the physical bounds and the tables read the kind from it.

    Raises
    ------
    InputError
        Unknown kind, both ends on the same carriage, an offset with two
        carriages, a name without its kind's prefix, or a non-finite value.

    Examples
    --------
    >>> from msd_casadi.model import GROUND, Element
    >>> Element("spring", 0, GROUND, value=1000.0)
    Element(kind='spring', a=0, b=-1, value=1000.0, name=None)
    """

    kind: str
    a: int
    b: int
    value: float | None = None
    name: str | None = None

    def __post_init__(self):
        if self.kind not in ELEMENT_KINDS:
            raise InputError(
                f"element kind must be one of {', '.join(map(repr, ELEMENT_KINDS))}, "
                f"got {self.kind!r}"
            )
        if self.kind == "offset" and GROUND not in (self.a, self.b):
            raise InputError(
                f"offset {self.name or ''} acts on one carriage: give the other end as ground"
            )
        prefix = KIND_OF_ELEMENT[self.kind]
        if self.name is not None and parameter_kind(self.name) != prefix:
            raise InputError(
                f"the {self.kind} named {self.name!r}: the name of a {self.kind} must start "
                f"with {prefix!r} (e.g. {prefix}1), the prefix that gives its unit and bounds"
            )
        if self.a == self.b:
            raise InputError(f"{self.kind} {self.name or ''} connects carriage {self.a} to itself")
        if self.value is not None and not is_number(self.value):
            raise InputError(
                f"{self.kind} {self.name or ''} has the value {self.value!r}, "
                "not a finite number (or None: unknown)"
            )
