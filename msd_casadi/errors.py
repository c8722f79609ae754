"""Exceptions with messages that name the problem."""

from __future__ import annotations

__all__ = ["InputError", "NotReadyError"]


class InputError(ValueError):
    """Bad input data: wrong shape, NaN/Inf, non-uniform time, too short...

    The message is one line naming the problem, suitable to show a user as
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


class NotReadyError(RuntimeError):
    """The data never excited the system enough for an estimate.

    The normal matrix never became well enough conditioned (the status
    ``not_ready``).  A subclass of ``RuntimeError``.
    """
