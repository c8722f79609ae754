"""Change detection on the sequence of window estimates.

Structural health monitoring asks whether, where and by how much the
parameters moved.  Every estimation window gives an estimate; under an
unchanged structure and stationary excitation the estimates of successive
windows are independent (disjoint data, white noise) draws around the
truth.  The detector

1. learns the healthy state from the first ``baseline`` usable windows: per
   parameter the mean ``mu_i`` and the window-to-window standard deviation
   ``s_i`` (the spread the data itself shows, noise and excitation
   included);
2. then tests every new window ``n``, for every parameter ``i`` and every
   run length ``L = 1 .. longest`` of the latest windows, the mean shift
   ``T = (mean_L - mu_i) / (s_i sqrt(1 / L + 1 / B))``.  Under no change and
   Gaussian window estimates ``T`` is exactly Student's t with ``B - 1``
   degrees of freedom (``B`` baseline windows), so the threshold follows
   from the user's false-alarm rate: with ``alpha`` the expected false alarms
   per window, ``P(|T| > h) = alpha / (p * longest)`` (a union bound over the
   parameters and the run lengths: the rate is at most the setting);
3. declares an event when two consecutive windows cross the threshold (a
   window that straddles the change may cross first, with part of the
   shift); the changed elements are those beyond the threshold in the
   latest window, their sizes ``theta / mu - 1`` from it, and the change
   time is interpolated in the window before (its estimate mixes the two
   states in about the proportion of its samples on each side);
4. learns the new state as a new baseline after an event.

Windows that are not ready, implausible or rejected are skipped (counted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, is_number
from ._functions import detector_functions
from ._student import t_two_sided_inverse

__all__ = ["ChangeDetector", "ChangeEvent", "DetectorSettings"]

_SECONDS_PER_HOUR = 3600.0


@dataclass(frozen=True)
class DetectorSettings:
    """Settings of :class:`ChangeDetector`.

    Parameters
    ----------
    false_alarms_per_hour : float, default 0.01
        Expected false alarms per hour of monitoring of an unchanged
        structure (an upper bound: the threshold is derived from it).
    baseline : int, default 40
        Usable windows that define the healthy state (and again after every
        event); at least 4.
    longest : int, default 8
        Longest run of windows averaged by the test (longer runs detect
        smaller changes later).
    """

    false_alarms_per_hour: float = 0.01
    baseline: int = 40
    longest: int = 8

    def __post_init__(self):
        f = self.false_alarms_per_hour
        if not (is_number(f) and 0 < f < 1e6):
            raise InputError(f"false_alarms_per_hour must be a rate > 0, got {f!r}")
        for name, low in (("baseline", 4), ("longest", 1)):
            v = getattr(self, name)
            if not (is_number(v) and int(v) == v and v >= low):
                raise InputError(f"{name} must be an integer >= {low}, got {v!r}")
        if self.longest >= self.baseline:
            raise InputError(
                f"longest ({self.longest}) must be shorter than the baseline ({self.baseline})"
            )


@dataclass
class ChangeEvent:
    """A detected change.

    Parameters
    ----------
    t_detect : float
        End of the window whose test declared the event, s.
    t_change : float
        Estimated time of the change, s.
    parameters : dict
        Changed parameter -> relative change (``-0.05``: 5 % lower).
    statistic : float
        Largest ``|T|`` of the declaring window.
    threshold : float
        The threshold it crossed.
    """

    t_detect: float
    t_change: float
    parameters: dict
    statistic: float
    threshold: float

    def as_dict(self) -> dict:
        """JSON-ready form.

        Returns
        -------
        dict
        """
        return {
            "t_detect": self.t_detect,
            "t_change": self.t_change,
            "parameters": dict(self.parameters),
            "statistic": self.statistic,
            "threshold": self.threshold,
        }


@dataclass
class _Window:
    t_start: float
    t_end: float
    theta: np.ndarray


@dataclass
class ChangeDetector:
    """Sequential change detector over window estimates (module docstring).

    Parameters
    ----------
    names : sequence of str
        Parameter names, in the order of the estimates.
    window : float
        Window length, s (sets the false alarms per window).
    settings : DetectorSettings, optional
        False-alarm rate, baseline and longest run (defaults).
    skipped : int, default 0
        Count of windows skipped as unusable (updated by :meth:`step`).
    statistic : float or None
        Largest ``|T|`` of the last tested window (None before the first
        test, and for a window not tested).
    statistic2 : float or None
        Its square, as the Function (and the generated C) computes it.

    Examples
    --------
    >>> import numpy as np
    >>> from msd_casadi.monitoring import ChangeDetector
    >>> det = ChangeDetector(["m", "c", "k"], window=0.5)
    >>> rng = np.random.default_rng(0)
    >>> theta = np.array([1.0, 2.0, 100.0])
    >>> events = []
    >>> for n in range(80):
    ...     true = theta * (1, 1, 0.95 if n >= 60 else 1)
    ...     ev = det.step(0.5 * n, 0.5 * (n + 1), true * (1 + 1e-3 * rng.standard_normal(3)))
    ...     events += [ev] if ev else []
    >>> [(e.t_detect, {k: round(v, 3) for k, v in e.parameters.items()}) for e in events]
    [(31.0, {'k': -0.05})]
    """

    names: list
    window: float
    settings: DetectorSettings = field(default_factory=DetectorSettings)
    skipped: int = 0
    statistic: float | None = None
    statistic2: float | None = None

    def __post_init__(self):
        self.names = list(self.names)
        if not (is_number(self.window) and self.window > 0):
            raise InputError(f"window must be a length in s > 0, got {self.window!r}")
        s = self.settings
        alpha = s.false_alarms_per_hour * self.window / _SECONDS_PER_HOUR
        self.alpha_window = min(alpha, 0.5)
        p = len(self.names)
        self.threshold = t_two_sided_inverse(self.alpha_window / (p * s.longest), s.baseline - 1)
        #: the threshold on T^2, as the C compares it
        self.threshold2 = self.threshold * self.threshold
        fns = detector_functions(p, s.baseline)
        self._welford = fns["monitor_welford"]
        self._t2 = fns["monitor_t2"].map(p)
        self._recent: list[_Window] = []
        self._reset_baseline()
        self._crossed = False
        self._last_before = None  # the last window consistent with the baseline

    def _reset_baseline(self):
        p = len(self.names)
        self._mean, self._m2, self._n = np.zeros(p), np.zeros(p), 0
        self._ready = False

    def _learn(self, w):
        self._n += 1
        mean, m2 = self._welford(self._mean, self._m2, float(self._n), w.theta)
        self._mean, self._m2 = np.asarray(mean).ravel(), np.asarray(m2).ravel()
        if self._n == self.settings.baseline:
            self._ready = True
            self._last_before = w

    @property
    def ready(self) -> bool:
        """True once the baseline is learnt (tests run).

        Returns
        -------
        bool
        """
        return self._ready

    @property
    def baseline(self):
        """The current baseline's mean and std per parameter.

        Returns
        -------
        tuple of numpy.ndarray or None
            ``(mean, std)``, None while the baseline is being learnt.
        """
        if not self._ready:
            return None
        return self._mean.copy(), np.sqrt(self._m2 / (self.settings.baseline - 1))

    def step(self, t_start, t_end, theta, usable=True) -> ChangeEvent | None:
        """Take one window's estimate.

        Parameters
        ----------
        t_start, t_end : float
            The window's first and last sample times, s.
        theta : array_like (p,)
            Its estimate.
        usable : bool, default True
            False for a window that is not ready, non-physical or rejected
            (it is skipped and counted).

        Returns
        -------
        ChangeEvent or None
            The event this window declares, if any.
        """
        theta = np.asarray(theta, dtype=float)
        self.statistic = self.statistic2 = None
        if not usable or theta.shape != (len(self.names),) or not np.isfinite(theta).all():
            self.skipped += 1
            return None
        w = _Window(float(t_start), float(t_end), theta)
        if not self._ready:
            self._learn(w)
            return None
        self._recent = (self._recent + [w])[-self.settings.longest :]
        stat = self._statistic()
        self.statistic2 = float(stat.max())
        self.statistic = float(np.sqrt(self.statistic2))
        crossed = stat.max() > self.threshold2
        event = None
        if crossed and self._crossed:
            event = self._event(stat)
        elif not crossed:
            self._last_before = w
        self._crossed = crossed and event is None
        return event

    def _statistic(self) -> np.ndarray:
        """``T^2`` per run length (rows) and parameter (columns), from the
        Function the C is generated from (the running sums added in the same
        order as the C)."""
        total = np.zeros(len(self.names))
        rows = []
        for count, w in enumerate(reversed(self._recent), 1):  # latest first
            total = total + w.theta
            rows.append(np.asarray(self._t2(total, float(count), self._mean, self._m2)).ravel())
        return np.array(rows)

    def _event(self, stat) -> ChangeEvent:
        latest = self._recent[-1]
        one = stat[0]
        changed = np.flatnonzero(one > self.threshold2)
        if changed.size == 0:  # only the averaged runs cross: the largest run's view
            changed = np.array([int(np.argmax(stat.max(axis=0)))])
        shift = latest.theta / self._mean - 1.0
        parameters = {self.names[i]: float(shift[i]) for i in changed}
        t_change = self._change_time(changed, latest)
        event = ChangeEvent(
            t_detect=latest.t_end,
            t_change=t_change,
            parameters=parameters,
            statistic=float(np.sqrt(stat.max())),
            threshold=self.threshold,
        )
        # learn the new state: the windows after the change start the new
        # baseline (fewer than B of them: longest < baseline)
        after = [w for w in self._recent if w.t_start >= t_change]
        self._recent = []
        self._reset_baseline()
        for w in after:
            self._learn(w)
        self._crossed = False
        return event

    def _change_time(self, changed, latest) -> float:
        """Interpolated in the first window after the last unchanged one."""
        later = [w for w in self._recent if w.t_start >= self._last_before.t_end - 1e-12]
        first = later[0] if later else latest
        if first is latest:
            return first.t_start
        i = changed[int(np.argmax(np.abs(latest.theta[changed] - self._mean[changed])))]
        full = latest.theta[i] - self._mean[i]
        part = first.theta[i] - self._mean[i]
        share = min(1.0, max(0.0, part / full)) if full != 0 and math.isfinite(part) else 0.0
        # the window's estimate is about (1 - share) before + share after
        return first.t_end - share * (first.t_end - first.t_start)
