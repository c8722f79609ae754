"""Symbolic models ``M(theta) x'' + C(theta) x' + K(theta) x = B u``: elements,
topologies, the paper's chain and the :class:`Model` every other part is
derived from."""

from ._elements import GROUND, Element
from ._kinds import UNITS, parameter_kind, unit_of
from ._model import Model
from ._topology import Topology, chain

__all__ = ["GROUND", "Element", "Model", "Topology", "chain", "UNITS", "parameter_kind", "unit_of"]
