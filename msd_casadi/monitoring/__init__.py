"""Structural health monitoring: change detection on the window estimates.

:func:`monitor` (or :class:`Monitor`, chunk by chunk for long records)
identifies every window of a record and runs
:class:`ChangeDetector`, a sequential test on the window estimates against
a learnt healthy baseline whose threshold follows from the false-alarm rate
(:class:`DetectorSettings`); events name the changed elements, their size
and the time of the change.
"""

from ._detector import ChangeDetector, ChangeEvent, DetectorSettings
from ._functions import detector_functions
from ._monitor import Monitor, MonitorResult, monitor
from ._student import t_two_sided, t_two_sided_inverse

__all__ = [
    "ChangeDetector",
    "ChangeEvent",
    "DetectorSettings",
    "detector_functions",
    "Monitor",
    "MonitorResult",
    "monitor",
    "t_two_sided",
    "t_two_sided_inverse",
]
