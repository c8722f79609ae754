"""Monitoring a record: window estimates through the change detector."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, is_number
from ..identification import AlgebraicEstimator, parameter_bounds
from ._detector import ChangeDetector, ChangeEvent, DetectorSettings

__all__ = ["MonitorResult", "monitor"]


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
    if not (is_number(window) and window > 0):
        raise InputError(f"window must be a length in s > 0, got {window!r}")
    est = AlgebraicEstimator(model, window=window, settings=settings)
    y_arr = np.asarray(y, dtype=float)
    est.fit(t, y_arr, u, verdict=False, record_every=max(1, y_arr.shape[0]))
    names = list(est.model.names)
    lower, strict = parameter_bounds(est.model)
    det = ChangeDetector(names, window=window, settings=detector or DetectorSettings())
    windows, events = [], []
    for w in est.windows_:
        physical = bool(
            np.isfinite(w.theta).all()
            and not np.where(strict, w.theta <= lower, w.theta < lower).any()
        )
        used = bool(w.ready and physical and not w.rejected)
        base = det.baseline
        ev: ChangeEvent | None = det.step(w.t_start, w.t_end, w.theta, usable=used)
        windows.append(
            {
                "t_start": float(w.t_start),
                "t_end": float(w.t_end),
                "used": used,
                "parameters": {n: float(v) for n, v in zip(names, w.theta)},
                "mean": None if base is None else {n: float(m) for n, m in zip(names, base[0])},
                "std": None if base is None else {n: float(s) for n, s in zip(names, base[1])},
                "statistic": det.statistic,
            }
        )
        if ev is not None:
            events.append(ev)
    return MonitorResult(names, windows, events, det.threshold, det.settings)
