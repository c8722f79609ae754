"""The plant side: exact sampled simulation (with parameter changes), excitation
signals, the benchmark case and reference trajectories."""

from ._benchmark import (
    BENCHMARK_THETA,
    INITIAL_POSITION_STD,
    INITIAL_VELOCITY_STD,
    benchmark_record,
    benchmark_theta,
    random_chain_theta,
)
from ._changes import Change, parse_change, theta_schedule
from ._excitation import multisine
from ._nonlinear import simulate_nonlinear
from ._reference import MAX_ORDER, PSI, PSI_PEAK_RATE, Multisine, Reference, Segment, psi
from ._simulate import Record, expm, foh_discretize, propagate_foh, sensor_signals, simulate

__all__ = [
    "BENCHMARK_THETA",
    "INITIAL_POSITION_STD",
    "INITIAL_VELOCITY_STD",
    "benchmark_record",
    "benchmark_theta",
    "random_chain_theta",
    "Change",
    "parse_change",
    "theta_schedule",
    "multisine",
    "MAX_ORDER",
    "PSI",
    "PSI_PEAK_RATE",
    "Multisine",
    "Reference",
    "Segment",
    "psi",
    "Record",
    "expm",
    "foh_discretize",
    "propagate_foh",
    "sensor_signals",
    "simulate",
    "simulate_nonlinear",
]
