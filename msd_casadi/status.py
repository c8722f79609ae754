"""One status vocabulary for Python, JSON, the CLI and the generated C.

:class:`Status` is the status of an estimate (DESIGN.md section 6).  Each
member carries the three spellings of the same state:

* Python: the enum member itself (``est.status_``, ``StepResult.status``);
* JSON and the CLI: ``member.value``, a lower-case string (``"ok"``);
* C: ``member.code``, the integer of the ``<PREFIX>_<NAME>`` macro of the
  generated ``<prefix>_config.h`` (``MSD_OK`` is 0).

The integers are the C codes, so a numpy array of codes (the estimator's
``history_["status"]``) compares with the members directly
(``history["status"] == Status.OK.code``).

``BAD_INPUT`` exists in C only: Python raises :class:`~msd_casadi.InputError`
instead of returning it, and the CLI exits with :data:`EXIT_CODES`
``["bad_input"]``.

``Reason`` holds the reason codes that go with ``not_ready`` (the JSON
``reason_codes``).
"""

from __future__ import annotations

import enum

from .errors import InputError, is_number

__all__ = ["Status", "Reason", "EXIT_CODES"]


class Status(enum.Enum):
    """Status of an estimate, with its JSON string (``value``), its C code
    (``code``) and a one-line description (``doc``, also the comment of the C
    macro)."""

    OK = ("ok", 0, "an estimate is available")
    NOT_READY = ("not_ready", 1, "no estimate yet (normal matrix not well conditioned)")
    BAD_INPUT = ("bad_input", -1, "NaN/Inf or out-of-range argument; nothing changed")

    def __new__(cls, text: str, code: int, doc: str):
        obj = object.__new__(cls)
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
        """The member of a C status code (:class:`~msd_casadi.InputError` for
        any other value)."""
        for member in cls:
            if is_number(code) and member.code == code:
                return member
        codes = ", ".join(f"{m.code} ({m.value})" for m in cls)
        raise InputError(f"no status has the C code {code!r}; the codes are {codes}")


class Reason(enum.Enum):
    """Why an estimate is ``not_ready`` (JSON ``reason_codes``)."""

    UNIDENTIFIABLE = "unidentifiable"
    NO_INPUT = "no_input"
    NO_MOTION = "no_motion"
    INSUFFICIENT_EXCITATION = "insufficient_excitation"
    NUMERICAL = "numerical"

    def __str__(self) -> str:
        return self.value


#: Exit codes of the command line, by outcome (DESIGN.md section 6).
EXIT_CODES = {"ok": 0, "bug": 1, "bad_input": 2, "not_ready": 3, "implausible": 4, "mismatch": 4}
