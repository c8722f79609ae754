"""Parameter changes during a simulation: a schedule of steps and ramps.

A :class:`Change` multiplies one parameter by ``1 + relative`` from time
``at`` on, at once (``ramp = 0``) or linearly over ``ramp`` seconds.  The
plant's state (positions and velocities) is continuous across a change; the
simulation stays exact between the instants where the parameters change
(:func:`~msd_casadi.plant.simulate` discretises each constant stretch
exactly, and a ramp sample by sample).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, is_number

__all__ = ["Change", "parse_change", "theta_schedule"]


@dataclass(frozen=True)
class Change:
    """One parameter change of a simulated plant.

    Parameters
    ----------
    parameter : str
        Parameter name of the model (``"k3"``).
    relative : float
        Relative change: the parameter becomes ``(1 + relative)`` times its
        value before the change (-0.05: a 5 % loss); > -1.
    at : float
        Start of the change, s (the record's time).
    ramp : float, default 0
        Duration of a linear ramp, s (0: a step at ``at``).

    Examples
    --------
    >>> from msd_casadi.plant import Change
    >>> Change("k3", -0.05, at=25.0)
    Change(parameter='k3', relative=-0.05, at=25.0, ramp=0.0)
    """

    parameter: str
    relative: float
    at: float
    ramp: float = 0.0

    def __post_init__(self):
        for name in ("relative", "at", "ramp"):
            v = getattr(self, name)
            if not (is_number(v) and math.isfinite(v)):
                raise InputError(f"change of {self.parameter}: {name} must be a number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.relative <= -1.0:
            raise InputError(
                f"change of {self.parameter}: relative change {self.relative:g} would make it "
                "zero or negative (needs > -1)"
            )
        if self.ramp < 0 or self.at < 0:
            raise InputError(f"change of {self.parameter}: at and ramp must be >= 0")

    def factor(self, t) -> np.ndarray:
        """The multiplier ``1 + relative * progress(t)`` at times ``t``.

        Parameters
        ----------
        t : array_like
            Times, s.

        Returns
        -------
        numpy.ndarray
            The factor at each time (1 before ``at``, ``1 + relative`` after
            the ramp).
        """
        t = np.asarray(t, dtype=float)
        if self.ramp > 0:
            progress = np.clip((t - self.at) / self.ramp, 0.0, 1.0)
        else:
            progress = (t >= self.at).astype(float)
        return 1.0 + self.relative * progress


_CHANGE = re.compile(
    r"^\s*(?P<name>[A-Za-z_]\w*)\s*:\s*(?P<rel>[-+]?[0-9.eE+-]+?)\s*(?P<pct>%?)\s*@\s*"
    r"(?P<at>[0-9.eE+-]+?)\s*(?:\+\s*(?P<ramp>[0-9.eE+-]+))?\s*$"
)


def parse_change(text: str) -> Change:
    """A change from its command-line form ``NAME:REL[%]@AT[+RAMP]``.

    ``k3:-5%@25`` is a 5 % loss of k3 at t = 25 s; ``c2:0.3@10+2`` raises c2
    by 30 % over the two seconds from t = 10 s.

    Parameters
    ----------
    text : str
        The specification.

    Returns
    -------
    Change

    Raises
    ------
    InputError
        When the text does not have that form.

    Examples
    --------
    >>> from msd_casadi.plant import parse_change
    >>> parse_change("k3:-5%@25")
    Change(parameter='k3', relative=-0.05, at=25.0, ramp=0.0)
    >>> parse_change("c2:0.3@10+2").ramp
    2.0
    """
    m = _CHANGE.match(str(text))
    if not m:
        raise InputError(
            f"change {text!r} is not NAME:REL[%]@AT[+RAMP] (e.g. k3:-5%@25 or c2:0.3@10+2)"
        )
    try:
        rel = float(m["rel"]) / (100.0 if m["pct"] else 1.0)
        at = float(m["at"])
        ramp = float(m["ramp"]) if m["ramp"] else 0.0
    except ValueError:
        raise InputError(f"change {text!r}: cannot read its numbers") from None
    return Change(m["name"], rel, at, ramp)


def theta_schedule(model, theta, changes, t) -> np.ndarray:
    """True parameters at every time of ``t``.

    Changes of one parameter compound (each multiplies the value the
    parameter has at that time).

    Parameters
    ----------
    model : Model
        The model (its parameter names).
    theta : array_like (p,)
        Parameters before any change.
    changes : sequence of Change
        The schedule.
    t : array_like (N,)
        Times, s.

    Returns
    -------
    numpy.ndarray (N, p)
        The parameters in effect at each time.
    """
    t = np.asarray(t, dtype=float)
    th = np.broadcast_to(np.asarray(theta, dtype=float), (t.size, len(theta))).copy()
    names = list(model.names)
    for ch in changes:
        if not isinstance(ch, Change):
            raise InputError(f"changes must be Change objects, got {type(ch).__name__}")
        if ch.parameter not in names:
            raise InputError(
                f"change of {ch.parameter!r}: the model has no such parameter "
                f"(it has {', '.join(names)})"
            )
        th[:, names.index(ch.parameter)] *= ch.factor(t)
    return th
