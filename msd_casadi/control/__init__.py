"""Flatness-based control: the differential parametrisation, gains, the GPI
output-feedback controller and the adaptive-like closed loop."""

from ._closedloop import (
    ClosedLoopResult,
    SwitchSettings,
    max_force_step,
    simulate_closed_loop,
    tracking_rms,
    zoh_discretize,
)
from ._common import MAX_POLE_DT
from ._flatness import Flatness, FlatnessController, flat_function
from ._gains import Gains, closed_loop_poles, flat_gains, gpi_gains, hurwitz_gains
from ._gpi import (
    GPIController,
    gpi_core_function,
    gpi_function,
    gpi_shift_function,
    gpi_transfer_function,
)

__all__ = [
    "ClosedLoopResult",
    "SwitchSettings",
    "max_force_step",
    "simulate_closed_loop",
    "tracking_rms",
    "zoh_discretize",
    "MAX_POLE_DT",
    "Flatness",
    "FlatnessController",
    "flat_function",
    "Gains",
    "closed_loop_poles",
    "flat_gains",
    "gpi_gains",
    "hurwitz_gains",
    "GPIController",
    "gpi_core_function",
    "gpi_function",
    "gpi_shift_function",
    "gpi_transfer_function",
]
