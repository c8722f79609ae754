"""Smooth rest-to-rest reference trajectories with analytic derivatives.

One segment moves a channel from its current value to ``target`` between
``t_start`` and ``t_end`` along the Bezier-type polynomial of DESIGN.md
section 4::

    psi(s) = s^5 (252 - 1050 s + 1800 s^2 - 1575 s^3 + 700 s^4 - 126 s^5),
    s = (t - t_start) / (t_end - t_start) clipped to [0, 1]

``psi(0) = 0``, ``psi(1) = 1`` and its derivatives of orders 1 to 4 vanish at
both ends: ``psi'(s) = 1260 s^4 (1 - s)^5`` (order 5 also vanishes at
``s = 1``), so a chain of segments is four times continuously
differentiable: the flatness-based force, which needs the second
derivative, and its first two derivatives are continuous.

A note on DESIGN.md section 4: this degree-10 polynomial is not symmetric
about ``s = 1/2`` (``psi(1/2) = 0.623``): the move is faster in its first
half; its largest velocity is ``psi'(4/9) ~ 2.60`` times the mean one.  The
symmetric polynomial with the same end conditions is the degree-9
``s^5 (126 - 420 s + 540 s^2 - 315 s^3 + 70 s^4)``; the package keeps the
design's.

Several segments per channel follow each other (a segment must start at or
after the end of the previous one on its channel); between and after the
segments the channel rests.

A :class:`Multisine` can be added to a reference as an identification
excitation: a sum of sines per channel switched on and off smoothly by the
same polynomial, so the reference stays rest-to-rest (all derivatives up
to order 4 continuous and zero outside the excitation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, as_floats, is_number

__all__ = ["PSI", "psi", "Segment", "Reference", "Multisine", "MAX_ORDER", "PSI_PEAK_RATE"]

#: Coefficients of psi(s), lowest power first.
PSI = np.array([0, 0, 0, 0, 0, 252, -1050, 1800, -1575, 700, -126], dtype=float)
#: Highest derivative order provided (the ones that vanish at both ends).
MAX_ORDER = 4
#: max psi'(s) = psi'(4/9) = 1260 (4/9)^4 (5/9)^5.
PSI_PEAK_RATE = 1260.0 * (4.0 / 9.0) ** 4 * (5.0 / 9.0) ** 5

_DERIVS = [np.polynomial.polynomial.polyder(PSI, j) if j else PSI for j in range(MAX_ORDER + 1)]


def psi(s, order: int = 0) -> np.ndarray:
    """The transition polynomial or its ``order``-th derivative (in s) at ``s``.

    Outside ``[0, 1]`` the polynomial is held at 0 or 1 and its derivatives are zero.

    Parameters
    ----------
    s : float or array_like
        Normalised time(s).
    order : int, default 0
        Derivative order, 0..:data:`MAX_ORDER`.

    Returns
    -------
    numpy.ndarray
        ``psi^(order)(s)``, the shape of ``s``.

    Examples
    --------
    >>> from msd_casadi.plant import psi
    >>> psi([0.0, 0.5, 1.0]).tolist(), float(psi(0.5, 1))
    ([0.0, 0.623046875, 1.0], 2.4609375)
    """
    if not (is_number(order) and int(order) == order and 0 <= order <= MAX_ORDER):
        raise InputError(f"derivative order must be 0..{MAX_ORDER}, got {order!r}")
    s = as_floats(s, "s")
    inside = (s > 0) & (s < 1)
    val = np.polynomial.polynomial.polyval(np.clip(s, 0.0, 1.0), _DERIVS[order])
    if order == 0:
        return np.where(s >= 1, 1.0, np.where(s <= 0, 0.0, val))
    return np.where(inside, val, 0.0)


@dataclass(frozen=True)
class Segment:
    """A rest-to-rest move of one channel to ``target`` during ``[t_start, t_end]``.

    Parameters
    ----------
    t_start, t_end : float
        Start and end of the move, s (``t_end > t_start``).
    target : float
        Position at the end of the move, m.

    Raises
    ------
    InputError
        A non-finite entry or ``t_end <= t_start``.
    """

    t_start: float
    t_end: float
    target: float

    def __post_init__(self):
        vals = (self.t_start, self.t_end, self.target)
        if not all(is_number(v) for v in vals):
            raise InputError(f"segment {vals} has a non-finite entry")
        if not self.t_end > self.t_start:
            raise InputError(
                f"segment ends at {self.t_end} s, not after its start {self.t_start} s"
            )


def _segment(spec, channel) -> Segment:
    """A Segment from ``(t_start, t_end, target)``."""
    vals = as_floats(spec, f"channel {channel + 1}: segment (t_start, t_end, target)")
    if vals.shape != (3,):
        raise InputError(
            f"channel {channel + 1}: a segment is (t_start, t_end, target), got {spec!r}"
        )
    return Segment(*map(float, vals))


class Multisine:
    """Smooth multisine excitation of the reference positions.

    ``d_i(t) = env(t) * sum_j a_i sin(2 pi f_j t + phi_ij)`` with the
    envelope ``env(t) = psi((t - t_on) / ramp) * (1 - psi((t - t_off + ramp) / ramp))``:
    zero before ``t_on`` and after ``t_off``, one in between the ramps, four
    times continuously differentiable.

    Parameters
    ----------
    amplitude : float or array_like (n,)
        Amplitude of each sine, m (per channel).
    frequencies : array_like
        Frequencies, Hz.
    t_on, t_off : float
        Start and end of the excitation, s (``t_off - t_on >= 2 ramp``).
    ramp : float
        Duration of the switch-on and switch-off ramps, s.
    n : int
        Number of channels.
    seed : int
        Seed of the random phases.

    Examples
    --------
    >>> from msd_casadi.plant import Multisine
    >>> ms = Multisine(0.002, [1.0, 3.0], t_on=0.0, t_off=1.0, ramp=0.2, n=2)
    >>> ms.evaluate([0.0, 0.5], order=1).shape  # (order + 1, N, n)
    (2, 2, 2)
    """

    def __init__(
        self, amplitude, frequencies, t_on: float, t_off: float, ramp: float, n: int, seed: int = 0
    ):
        if not (is_number(n) and int(n) == n and n >= 1):
            raise InputError(f"multisine needs an integer number of channels n >= 1, got {n!r}")
        amplitude = as_floats(amplitude, "multisine amplitude")
        if amplitude.size not in (1, n):
            raise InputError(f"multisine amplitude has {amplitude.size} entries for {n} channels")
        self.amplitude = np.broadcast_to(amplitude.reshape(-1), (n,)).copy()
        self.frequencies = as_floats(frequencies, "multisine frequencies").reshape(-1)
        if not (
            np.all(np.isfinite(self.amplitude))
            and np.all(np.isfinite(self.frequencies))
            and np.all(self.frequencies > 0)
        ):
            raise InputError("multisine amplitudes must be finite and frequencies positive")
        if not (
            is_number(ramp)
            and ramp > 0
            and is_number(t_on)
            and is_number(t_off)
            and t_off - t_on >= 2 * ramp
        ):
            raise InputError(
                f"multisine needs ramp > 0 and t_off - t_on >= 2 ramp, got "
                f"t_on={t_on}, t_off={t_off}, ramp={ramp}"
            )
        self.t_on, self.t_off, self.ramp, self.n = float(t_on), float(t_off), float(ramp), int(n)
        self.phases = np.random.default_rng(seed).uniform(0, 2 * np.pi, (n, self.frequencies.size))

    def _envelope(self, t, order):
        """Envelope and its derivatives 0..order: (order + 1, N)."""
        a = (t - self.t_on) / self.ramp
        b = (t - self.t_off + self.ramp) / self.ramp
        up = [psi(a, j) / self.ramp**j for j in range(order + 1)]
        down = [
            (1.0 - psi(b, 0)) if j == 0 else -psi(b, j) / self.ramp**j for j in range(order + 1)
        ]
        return np.array(
            [
                sum(_binom(j, i) * up[i] * down[j - i] for i in range(j + 1))
                for j in range(order + 1)
            ]
        )

    def evaluate(self, t, order: int = MAX_ORDER) -> np.ndarray:
        """The excitation and its time derivatives.

        Parameters
        ----------
        t : float or array_like (N,)
            Times, s.
        order : int, default 4
            Highest derivative.

        Returns
        -------
        numpy.ndarray (order + 1, N, n)
            ``[j]`` is the j-th derivative, m/s^j.
        """
        if not (is_number(order) and int(order) == order and 0 <= order <= MAX_ORDER):
            raise InputError(f"derivative order must be 0..{MAX_ORDER}, got {order!r}")
        t = np.atleast_1d(as_floats(t, "t"))
        env = self._envelope(t, order)
        w = 2 * np.pi * self.frequencies
        arg = w[None, None, :] * t[:, None, None] + self.phases[None, :, :]  # (N, n, F)
        # j-th derivative of sin(w t + phi) is w^j sin(w t + phi + j pi / 2)
        sines = [
            np.sum(w**j * np.sin(arg + j * np.pi / 2), axis=2) * self.amplitude
            for j in range(order + 1)
        ]
        return np.array(
            [
                sum(_binom(j, i) * env[i][:, None] * sines[j - i] for i in range(j + 1))
                for j in range(order + 1)
            ]
        )


def _binom(j, i):
    from math import comb

    return comb(j, i)


class Reference:
    """Reference positions of n channels made of rest-to-rest segments.

    Parameters
    ----------
    initial : array_like (n,)
        Rest position of every channel before its first segment, m.
    segments : sequence of sequences of Segment or (t_start, t_end, target)
        ``segments[i]`` lists the moves of channel i in time order.
    excitation : Multisine, optional
        Added to the segments (identification excitation).

    Examples
    --------
    >>> import msd_casadi as msd
    >>> ref = msd.Reference([0.0], [[(0.0, 1.0, 0.01)]])
    >>> Y = ref.evaluate([0.0, 0.5, 1.0])          # (5, 3, 1): derivatives 0..4
    >>> [round(float(v), 6) for v in Y[0, :, 0]], round(float(Y[1, 1, 0]), 6)
    ([0.0, 0.00623, 0.01], 0.024609)
    """

    def __init__(self, initial, segments: Sequence[Sequence], excitation: Multisine | None = None):
        y0 = as_floats(initial, "initial reference positions").reshape(-1)
        if not np.all(np.isfinite(y0)):
            raise InputError("initial reference positions contain NaN or Inf")
        if len(segments) != y0.size:
            raise InputError(f"{len(segments)} channel segment lists for {y0.size} channels")
        self.initial = y0
        self.segments: list[list[Segment]] = []
        for i, segs in enumerate(segments):
            chan = [s if isinstance(s, Segment) else _segment(s, i) for s in segs]
            for a, b in zip(chan, chan[1:]):
                if b.t_start < a.t_end:
                    raise InputError(
                        f"channel {i + 1}: segment starting at {b.t_start} s overlaps "
                        f"the previous one ending at {a.t_end} s"
                    )
            self.segments.append(chan)
        if excitation is not None and excitation.n != y0.size:
            raise InputError(f"the excitation has {excitation.n} channels, the reference {y0.size}")
        self.excitation = excitation

    @property
    def n(self) -> int:
        """Number of channels."""
        return self.initial.size

    @property
    def t_end(self) -> float:
        """End of the last segment or of the excitation (0 if none), s."""
        ends = [s.t_end for chan in self.segments for s in chan]
        if self.excitation is not None:
            ends.append(self.excitation.t_off)
        return max(ends, default=0.0)

    def evaluate(self, t, order: int = MAX_ORDER) -> np.ndarray:
        """Reference and its derivatives.

        Parameters
        ----------
        t : float or array_like (N,)
            Times, s.
        order : int, default 4
            Highest derivative (0..4).

        Returns
        -------
        numpy.ndarray (order + 1, N, n), or (order + 1, n) for a scalar ``t``
            ``[j]`` is the j-th derivative, in m/s^j.
        """
        if not (is_number(order) and int(order) == order and 0 <= order <= MAX_ORDER):
            raise InputError(f"derivative order must be 0..{MAX_ORDER}, got {order!r}")
        scalar = np.ndim(t) == 0
        tt = np.atleast_1d(as_floats(t, "t"))
        if not np.all(np.isfinite(tt)):
            raise InputError("t contains NaN or Inf")
        out = np.zeros((order + 1, tt.size, self.n))
        out[0] = self.initial
        for i, chan in enumerate(self.segments):
            prev = self.initial[i]
            for seg in chan:
                T = seg.t_end - seg.t_start
                s = (tt - seg.t_start) / T
                step = seg.target - prev
                for j in range(order + 1):
                    out[j, :, i] += step * psi(s, j) / T**j
                prev = seg.target
        if self.excitation is not None:
            out += self.excitation.evaluate(tt, order)
        return out[:, 0] if scalar else out

    def __call__(self, t, order: int = 2) -> np.ndarray:
        """Shorthand for :meth:`evaluate` with ``order=2`` (what the controllers take).

        Parameters
        ----------
        t : float or array_like (N,)
            Times, s.
        order : int, default 2
            Highest derivative.

        Returns
        -------
        numpy.ndarray
            As :meth:`evaluate`.
        """
        return self.evaluate(t, order)
