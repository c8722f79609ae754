"""Monitoring a record: window estimates through the change detector."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, is_number
from ..identification import AlgebraicEstimator, outside_bounds, parameter_bounds
from ._detector import ChangeDetector, ChangeEvent, DetectorSettings

__all__ = ["Monitor", "MonitorResult", "monitor"]


@dataclass
class MonitorResult:
    """What :func:`monitor` found.

    Parameters
    ----------
    names : list of str
        Parameter names.
    windows : list of dict
        Per window: ``t_start``, ``t_end``, ``used`` (False: not ready,
        non-physical or rejected), ``parameters`` {name: estimate} and
        ``mean`` and ``std`` {name: the baseline's mean and window-to-window
        std in effect at that window, None while a baseline is being
        learnt}, and ``statistic``, the largest ``|T|`` the window's test
        gave (None when not tested).
    events : list of ChangeEvent
        Detected changes, in time order.
    threshold : float
        The detector's threshold on ``|T|``.
    settings : DetectorSettings
        The detector's settings.
    """

    names: list
    windows: list
    events: list
    threshold: float
    settings: DetectorSettings

    def as_dict(self) -> dict:
        """The JSON form (``msd-casadi monitor --out``).

        Returns
        -------
        dict
        """
        return {
            "names": list(self.names),
            "threshold": self.threshold,
            "false_alarms_per_hour": self.settings.false_alarms_per_hour,
            "baseline_windows": self.settings.baseline,
            "longest_run": self.settings.longest,
            "windows": self.windows,
            "events": [e.as_dict() for e in self.events],
        }

    def track(self, name) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The track of one parameter over the windows.

        Parameters
        ----------
        name : str
            Parameter name.

        Returns
        -------
        tuple of numpy.ndarray
            ``(t_mid, estimate, std)``: window mid-times (s), estimates (NaN
            where a window was not used) and the baseline std in effect (NaN
            while learning).
        """
        if name not in self.names:
            raise InputError(f"no parameter {name!r} (the model has {', '.join(self.names)})")
        t = np.array([0.5 * (w["t_start"] + w["t_end"]) for w in self.windows])
        est = np.array([w["parameters"][name] if w["used"] else np.nan for w in self.windows])
        sd = np.array([np.nan if w["std"] is None else w["std"][name] for w in self.windows])
        return t, est, sd


class Monitor:
    """Window-by-window identification and change detection, chunk by chunk.

    For a long record, or a live acquisition, given in consecutive chunks.  Each :meth:`feed` identifies the windows of one chunk (the chunk starts
    a window; a chunk that is not a whole number of windows ends with a
    short one, which is identified too) and steps the detector with them,
    in time order; the detector's state carries over from chunk to chunk.
    Consecutive chunks should share their boundary sample (the last of one
    is the first of the next), as windows do.

    Parameters
    ----------
    window : float
        Estimation window, s.
    model : Model, optional
        Default: the chain of the first chunk's ``y.shape[1]`` carriages.
    settings : EstimatorSettings or str, optional
        Estimator settings (default preset).
    detector : DetectorSettings, optional
        False-alarm rate, baseline and longest run.
    """

    def __init__(self, window, model=None, settings=None, detector=None):
        if not (is_number(window) and window > 0):
            raise InputError(f"window must be a length in s > 0, got {window!r}")
        self.window = float(window)
        self._model, self._settings = model, settings
        self._detector_settings = detector or DetectorSettings()
        self._est = self._det = None
        self.windows: list = []
        self.events: list = []

    def feed(self, t, y, u) -> list:
        """Identify the windows of one chunk and test them.

        Parameters
        ----------
        t, y, u : array_like
            The chunk (uniform times in s on the record's clock, positions in
            m, forces in N).

        Returns
        -------
        list of ChangeEvent
            The events the chunk's windows declared.
        """
        t = np.asarray(t, dtype=float)
        y = np.asarray(y, dtype=float)
        if self._est is None:
            self._est = AlgebraicEstimator(self._model, window=self.window, settings=self._settings)
        est = self._est
        est.fit(t, y, u, verdict=False, record_every=max(1, y.shape[0]))
        names = list(est.model.names)
        if self._det is None:
            self._det = ChangeDetector(names, window=self.window, settings=self._detector_settings)
            self._names = names
            self._lower, self._strict = parameter_bounds(est.model)
        det, t0, new = self._det, float(t[0]), []
        for w in est.windows_:
            theta = w.theta
            physical = bool(
                np.isfinite(theta).all() and not outside_bounds(theta, self._lower, self._strict)
            )
            used = bool(w.ready and physical and not w.rejected)
            if est.settings.method == "efficient":  # one estimator in the baseline: the IV steps
                used = used and w.source == "efficient"
            base = det.baseline
            ev: ChangeEvent | None = det.step(t0 + w.t_start, t0 + w.t_end, theta, usable=used)
            self.windows.append(
                {
                    "t_start": t0 + float(w.t_start),
                    "t_end": t0 + float(w.t_end),
                    "used": used,
                    "parameters": {n: float(v) for n, v in zip(names, theta)},
                    "mean": None if base is None else dict(zip(names, base[0].tolist())),
                    "std": None if base is None else dict(zip(names, base[1].tolist())),
                    "statistic": det.statistic,
                }
            )
            if ev is not None:
                new.append(ev)
        self.events += new
        return new

    def result(self) -> MonitorResult:
        """Everything fed so far.

        Returns
        -------
        MonitorResult
        """
        if self._det is None:
            raise InputError("nothing fed yet: call feed(t, y, u) with a chunk of the record")
        det = self._det
        return MonitorResult(self._names, self.windows, self.events, det.threshold, det.settings)


def monitor(t, y, u, window, model=None, settings=None, detector=None) -> MonitorResult:
    """Identify every window of a record and detect parameter changes.

    Parameters
    ----------
    t, y, u : array_like
        The record (uniform times in s, positions in m, forces in N).
    window : float
        Estimation window, s.
    model : Model, optional
        Default: the chain of ``y.shape[1]`` carriages.
    settings : EstimatorSettings or str, optional
        Estimator settings (default preset).
    detector : DetectorSettings, optional
        False-alarm rate, baseline and longest run.

    Returns
    -------
    MonitorResult

    Examples
    --------
    A 5 % loss of k3 at t = 25 s in a 6-DOF chain (0.5 s windows, 10 um
    noise): found in the second window after the change, on k3 alone.

    >>> import msd_casadi as msd
    >>> from msd_casadi.monitoring import monitor
    >>> from msd_casadi.plant import Change
    >>> rec = msd.benchmark_record(duration=27.0, noise_y=1e-5, oversample=1,
    ...                            changes=[Change("k3", -0.05, at=25.0)])
    >>> res = monitor(rec.t, rec.y, rec.u, window=0.5)
    >>> [(e.t_detect, {k: round(v, 3) for k, v in e.parameters.items()}) for e in res.events]
    [(26.0, {'k3': -0.05})]
    """
    mon = Monitor(window, model=model, settings=settings, detector=detector)
    mon.feed(t, y, u)
    return mon.result()
