"""Exceptions with messages that name the problem."""

from __future__ import annotations

__all__ = ["InputError", "NotReadyError"]


class InputError(ValueError):
    """Bad input data: wrong shape, NaN/Inf, non-uniform time, too short...

    The message is one line naming the problem, suitable to show a user as is.
    """


class NotReadyError(RuntimeError):
    """The data never excited the system enough for an estimate (the normal
    matrix never became well enough conditioned)."""
