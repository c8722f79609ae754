"""One status vocabulary for Python, JSON, the CLI and the generated C.

:class:`Status` is the status of an estimate (DESIGN.md section 6).  Each
member carries the three spellings of the same state:

* Python: the enum member itself (``est.status_``, ``StepResult.status``);
* JSON and the CLI: ``member.value``, a lower-case string (``"ok"``);
* C: ``member.code``, the integer of the ``<PREFIX>_<NAME>`` macro of the
  generated ``<prefix>_config.h`` (``MSD_OK`` is 0).

A member is also its string (``Status.OK == "ok"``, and ``json.dumps``
writes the string).  The integers are the C codes, so a numpy array of codes (the estimator's
``history_["status"]``) compares with the members directly
(``history["status"] == Status.OK.code``).

``BAD_INPUT`` exists in C only: Python raises :class:`~msd_casadi.InputError`
instead of returning it, and the CLI exits with :data:`EXIT_CODES`
``["bad_input"]``.

``Reason`` holds the reason codes (the JSON ``reason_codes``) that say why an
estimate is ``not_ready``, ``implausible`` or ``mismatch``.  An
``implausible`` or ``mismatch`` estimate is still reported (its numbers are
there), but it must not be used without looking at the reasons.
"""

from __future__ import annotations

import enum

from .errors import InputError, is_number

__all__ = ["Status", "Reason", "EXIT_CODES"]


class Status(str, enum.Enum):
    """Status of an estimate, with its JSON string, C code and description.

    Each member has ``value``, its JSON string; ``code``, the integer of its
    C macro; and ``doc``, a one-line description (also the comment of the C
    macro).

    Examples
    --------
    >>> from msd_casadi.status import Status
    >>> Status.OK.value, Status.OK.code, str(Status.NOT_READY)
    ('ok', 0, 'not_ready')
    >>> Status("not_ready") is Status.NOT_READY
    True
    """

    OK = ("ok", 0, "an estimate is available")
    NOT_READY = ("not_ready", 1, "no estimate yet (normal matrix not well conditioned)")
    IMPLAUSIBLE = ("implausible", 2, "an estimate exists but is non-physical (e.g. a mass <= 0)")
    MISMATCH = ("mismatch", 3, "an estimate exists but the model cannot explain the data")
    BAD_INPUT = ("bad_input", -1, "NaN/Inf or out-of-range argument; nothing changed")

    def __new__(cls, text: str, code: int, doc: str):
        obj = str.__new__(cls, text)
        obj._value_ = text
        obj.code = code
        obj.doc = doc
        return obj

    def __str__(self) -> str:
        return self.value

    @property
    def ok(self) -> bool:
        """True for :attr:`OK` only."""
        return self is Status.OK

    @classmethod
    def from_code(cls, code: int) -> Status:
        """The member of a C status code.

        Parameters
        ----------
        code : int
            The C status code (``MSD_OK`` is 0).

        Returns
        -------
        Status
            The member with that code.

        Raises
        ------
        InputError
            If no member has that code.

        Examples
        --------
        >>> from msd_casadi.status import Status
        >>> Status.from_code(-1)
        <Status.BAD_INPUT: 'bad_input'>
        """
        if is_number(code):
            member = _BY_CODE.get(int(code)) if int(code) == code else None
            if member is not None:
                return member
        codes = ", ".join(f"{m.code} ({m.value})" for m in cls)
        raise InputError(f"no status has the C code {code!r}; the codes are {codes}")


#: Status by C code (the per-sample lookup of the streaming estimator).
_BY_CODE = {member.code: member for member in Status}


class Reason(str, enum.Enum):
    """Why an estimate is not ``ok``: the JSON ``reason_codes``.

    The first five go with ``not_ready``; ``non_physical`` and
    ``beyond_bandwidth`` with ``implausible``; ``residual`` and ``outlier``
    with ``mismatch``.

    Examples
    --------
    >>> from msd_casadi.status import Reason
    >>> [str(r) for r in Reason][:2]
    ['unidentifiable', 'no_input']
    """

    UNIDENTIFIABLE = "unidentifiable"
    NO_INPUT = "no_input"
    NO_MOTION = "no_motion"
    INSUFFICIENT_EXCITATION = "insufficient_excitation"
    NUMERICAL = "numerical"
    NON_PHYSICAL = "non_physical"
    BEYOND_BANDWIDTH = "beyond_bandwidth"
    RESIDUAL = "residual"
    OUTLIER = "outlier"

    @property
    def status(self) -> Status:
        """The status this reason goes with."""
        if self in (Reason.NON_PHYSICAL, Reason.BEYOND_BANDWIDTH):
            return Status.IMPLAUSIBLE
        if self in (Reason.RESIDUAL, Reason.OUTLIER):
            return Status.MISMATCH
        return Status.NOT_READY

    def __str__(self) -> str:
        return self.value


#: Exit codes of the command line, by outcome (DESIGN.md section 6).
EXIT_CODES = {"ok": 0, "bug": 1, "bad_input": 2, "not_ready": 3, "implausible": 4, "mismatch": 4}
