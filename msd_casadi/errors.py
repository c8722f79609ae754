"""Exceptions with messages that name the problem, and the conversions of
user input that raise them.

Every error a user can cause -- a bad argument, bad data, bad settings -- is
an :class:`InputError` (a :class:`ValueError`) with a one-line message naming
the problem in plain numbers.  :class:`NotReadyError` is the one named
subclass: the input is well formed but does not determine an estimate.

Errors that remain :class:`RuntimeError` are internal invariant failures (a
bug of the package), and say so where they are raised.
"""

from __future__ import annotations

import numpy as np

__all__ = ["InputError", "NotReadyError", "as_floats", "is_number"]


class InputError(ValueError):
    """Bad input: wrong shape, NaN/Inf, non-uniform time, a bad setting...

    Too short a record or a setting out of range is one too.  The message is one line naming the problem, suitable to show a user as
    is; the command line prints it and exits with code 2.  A subclass of
    ``ValueError``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> try:
    ...     msd.chain(0)
    ... except msd.InputError as exc:
    ...     print(exc)
    the chain needs an integer number of carriages >= 1, got 0
    """


class NotReadyError(InputError):
    """The data do not determine an estimate (the status ``not_ready``).

    The window never excited every parameter: its normal matrix never became
    well enough conditioned.  Raised where an estimate is asked for that does not exist, e.g.
    :func:`~msd_casadi.analysis.window_sensitivity` on a record whose
    window estimate is not finite.  (The streaming and batch estimators do
    not raise it: they report ``status`` ``"not_ready"`` and NaN, DESIGN.md
    section 3.)

    A subclass of :class:`InputError` because the cause is the data given;
    catch it first to tell the two apart (the command line exits with 3 for
    it, 2 for other input errors).

    Parameters
    ----------
    message : str
        What is missing, in plain numbers.
    reason : str, default "insufficient_excitation"
        The not_ready reason code.

    Attributes
    ----------
    reason : str
        The not_ready reason code (:class:`~msd_casadi.status.Reason` value,
        e.g. ``"insufficient_excitation"``); it also ends the message.
    """

    def __init__(self, message: str, reason: str = "insufficient_excitation"):
        self.reason = str(reason)
        self.detail = message
        super().__init__(f"{message} (not_ready: {self.reason})")

    def __reduce__(self):  # pickles whole through worker processes
        return (type(self), (self.detail, self.reason))


def as_floats(value, name: str) -> np.ndarray:
    """Convert ``value`` to a float array, or raise an error naming it.

    Parameters
    ----------
    value : array_like
        Numbers of any shape.
    name : str
        The argument's name, for the message.

    Returns
    -------
    numpy.ndarray
        ``value`` as floats.

    Raises
    ------
    InputError
        When ``value`` is not numbers.
    """
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        text = repr(value)
        text = text if len(text) <= 40 else text[:37] + "..."
        raise InputError(f"{name} must be numbers, got {text}") from None


def is_number(value) -> bool:
    """Tell whether ``value`` is a finite real scalar.

    Parameters
    ----------
    value : object
        Anything.

    Returns
    -------
    bool
        True for a finite int or float (bools and numpy scalars included).
    """
    return isinstance(value, (int, float, np.integer, np.floating)) and bool(np.isfinite(value))
