"""Elements of a lumped mechanical network: springs and dampers between
carriages or to ground."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError, is_number

__all__ = ["GROUND", "Element"]

#: Index used for the ground (the fixed frame) in :class:`Element`.
GROUND = -1


@dataclass(frozen=True)
class Element:
    """A spring or a damper between two carriages, or a carriage and ground.

    Parameters
    ----------
    kind : {"spring", "damper"}
        Spring (force proportional to the relative position, N/m) or viscous
        damper (force proportional to the relative velocity, N s/m).
    a, b : int
        Carriage indices (0-based) of the two ends; :data:`GROUND` (-1) for
        the fixed frame.  ``a != b`` and at most one end is ground.
    value : float or None
        Known value in SI units, or ``None`` if the element is to be
        identified.
    name : str, optional
        Parameter name used when the element is unknown (default ``c<i>`` or
        ``k<i>``, numbered in the order of the topology's elements).

    Raises
    ------
    InputError
        Unknown kind, both ends on the same carriage, or a non-finite value.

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
        if self.kind not in ("spring", "damper"):
            raise InputError(f"element kind must be 'spring' or 'damper', got {self.kind!r}")
        if self.a == self.b:
            raise InputError(f"{self.kind} {self.name or ''} connects carriage {self.a} to itself")
        if self.value is not None and not is_number(self.value):
            raise InputError(
                f"{self.kind} {self.name or ''} has the value {self.value!r}, "
                "not a finite number (or None: unknown)"
            )
