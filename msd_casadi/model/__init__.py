"""Symbolic models ``M(theta) x'' + C(theta) x' + K(theta) x + N(theta) w(x) = B u``:
elements, topologies, model files, the paper's chain and the :class:`Model`
every other part is derived from."""

from ._elements import ELEMENT_KINDS, GROUND, NONLINEAR_KINDS, Element
from ._file import load_model, model_from_dict
from ._kinds import KIND_OF_ELEMENT, UNITS, parameter_kind, unit_of
from ._model import NO_SENSOR, SENSOR_ORDER, Model, parse_sensors
from ._topology import Topology, chain

__all__ = [
    "GROUND",
    "ELEMENT_KINDS",
    "NONLINEAR_KINDS",
    "KIND_OF_ELEMENT",
    "Element",
    "Model",
    "NO_SENSOR",
    "SENSOR_ORDER",
    "parse_sensors",
    "Topology",
    "chain",
    "load_model",
    "model_from_dict",
    "UNITS",
    "parameter_kind",
    "unit_of",
]
