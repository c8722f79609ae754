"""Sensitivity tables: how the predicted bias and std change with the sample
time, window, estimator settings, ADC step or an unmodelled element."""

from __future__ import annotations

import time
from dataclasses import fields, replace

import numpy as np

from ..errors import InputError, as_floats
from ..identification import EstimatorSettings
from ..model import GROUND, Element, Topology
from ..plant import benchmark_record, multisine, simulate
from ._experiment import Experiment
from ._groups import group_max
from ._montecarlo import monte_carlo
from ._sensitivity import predict, window_estimate_function, window_sensitivity

__all__ = [
    "sensitivity_table",
    "format_sensitivity_table",
    "quantization_table",
    "unmodelled_spring",
    "anti_alias_table",
]


def sensitivity_table(experiment: Experiment, vary: str, values) -> list[dict]:
    """Predicted bias and std of the estimate as one setting of an experiment varies.

    Parameters
    ----------
    experiment : Experiment
        The experiment the other settings come from.
    vary : str
        A field of :class:`Experiment` (``"dt"``, ``"window"``,
        ``"quantization"``, ``"noise_y"``...) or of its estimator settings
        (``"extra_integrations"``, ``"filter_rate"``...).
    values : iterable
        Its values; one Jacobian per value of a setting the record or the
        estimator depends on, shared otherwise.

    Returns
    -------
    list of dict
        One row per value: ``{"value", "rel_bias": {m, c, k}, "rel_std":
        {m, c, k}, "seconds"}`` (maxima over each kind of parameter,
        :func:`group_max`).

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import format_sensitivity_table, sensitivity_table
    >>> rows = sensitivity_table(msd.Experiment(dof=2, window=0.2), "noise_y", [1e-5, 1e-4])
    >>> print(format_sensitivity_table(rows, "noise_y [m]"))
    | noise_y [m] | bias m | bias c | bias k | std m | std c | std k |
    |---|---|---|---|---|---|---|
    | 1e-05 | 1.50e-08 | 4.79e-07 | 1.92e-08 | 1.24e-03 | 2.13e-02 | 2.01e-03 |
    | 0.0001 | 1.50e-08 | 4.79e-07 | 1.92e-08 | 1.24e-02 | 2.13e-01 | 2.01e-02 |
    """
    settings = [f.name for f in fields(Experiment) if f.name != "settings"]
    # the prediction is method "equation-error"'s: the method's own fields do not vary
    settings += [
        f.name for f in fields(EstimatorSettings) if f.name not in ("method", "decimation")
    ]
    if vary not in settings:
        raise InputError(
            f"vary={vary!r} is not a field of the Experiment or an estimator setting "
            f"({', '.join(settings)})"
        )
    rows = []
    cache = {}
    for v in values:
        exp = experiment.replace(**{vary: v}).check()
        key = (exp.dt, exp.window, exp.settings.regressors_key(), exp.seed, exp.dof)
        t0 = time.perf_counter()
        pred = predict(exp, cache.get(key))
        cache[key] = pred.sensitivity
        rows.append(
            dict(
                value=v,
                rel_bias=group_max(pred.names, pred.rel_bias),
                rel_std=group_max(pred.names, pred.rel_std),
                seconds=time.perf_counter() - t0,
            )
        )
    return rows


def format_sensitivity_table(rows, label: str) -> str:
    """Markdown table of :func:`sensitivity_table` (or of the other tables).

    Parameters
    ----------
    rows : list of dict
        Rows of :func:`sensitivity_table`, :func:`quantization_table` or
        :func:`unmodelled_spring`.
    label : str
        Heading of the first column (the varied setting).

    Returns
    -------
    str
        The table, one line per row, figures to three digits.
    """
    keys = [k for k in ("m", "c", "k") if k in rows[0]["rel_bias"]]
    groups = [c for c in ("rel_bias", "rel_std", "mc_std", "mc_rms", "first_order") if c in rows[0]]
    title = {
        "rel_bias": "bias",
        "rel_std": "std",
        "mc_std": "MC std",
        "mc_rms": "MC rms",
        "first_order": "1st-order bias",
    }
    cols = [f"{title[c]} {k}" for c in groups for k in keys]
    if "residual" in rows[0]:
        cols.append("fit residual")
    lines = [f"| {label} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for r in rows:
        vals = [r[c][k] for c in groups for k in keys]
        if "residual" in r:
            vals.append(r["residual"])
        lines.append(f"| {r['value']:g} | " + " | ".join(f"{v:.2e}" for v in vals) + " |")
    return "\n".join(lines)


def quantization_table(
    experiment: Experiment, steps, runs: int = 50, seed: int = 0, n_workers: int | None = None
) -> list[dict]:
    """Quantised positions: the white-noise model of quantisation against a Monte Carlo.

    The prediction models the ADC step q as white noise of variance
    q^2 / 12; the Monte Carlo quantises for real (random grid offset per run
    and channel, plus the experiment's own noise).

    Parameters
    ----------
    experiment : Experiment
        The experiment (its ``quantization`` is replaced by each step).
    steps : iterable of float
        ADC steps q, m.
    runs : int, default 50
        Monte Carlo runs per step.
    seed : int, default 0
        Master seed of the Monte Carlo.
    n_workers : int, optional
        Processes of the Monte Carlo (default: every core).

    Returns
    -------
    list of dict
        Rows as :func:`sensitivity_table` (without ``seconds``) plus
        ``mc_std`` and ``mc_rms`` (relative, max per kind) and ``ratio`` (MC
        std / predicted, per parameter).
    """

    rows = []
    sens = None
    for q in steps:
        exp = replace(experiment, quantization=float(q)).check()
        pred = predict(exp, sens)
        sens = pred.sensitivity
        mc = monte_carlo(exp, runs=runs, seed=seed, n_workers=n_workers, progress=False)
        rows.append(
            dict(
                value=q,
                rel_bias=group_max(pred.names, pred.rel_bias),
                rel_std=group_max(pred.names, pred.rel_std),
                mc_std=group_max(pred.names, mc.std / np.abs(pred.reference)),
                mc_rms=group_max(pred.names, mc.rel_rms),
                ratio=mc.std / pred.std,
            )
        )
    return rows


def unmodelled_spring(experiment: Experiment, k_extra, between=(1, 3)) -> list[dict]:
    """Bias of the chain's estimate when the plant has one more spring.

    The true plant is the chain plus a spring between two carriages, the
    estimate uses the chain model.  Benchmark experiments only.

    Parameters
    ----------
    experiment : Experiment
        A benchmark experiment (no ``record``).
    k_extra : iterable of float
        Stiffnesses of the unmodelled spring, N/m.
    between : tuple of int, default (1, 3)
        The carriages it connects, 0-based (default carriages 2 and 4).

    Returns
    -------
    list of dict
        For every stiffness: ``rel_bias`` (actual, from the simulated record,
        max per kind), ``first_order`` (the Jacobian applied to the change of
        the positions, ``Jy dy``, plus the noise-free bias), ``residual``
        (the estimator's relative fit residual, its model-error indicator),
        ``theta`` and ``theta_first_order``.

    Raises
    ------
    InputError
        With a user's record, or ``between`` not two different carriages.
    """

    k_extra = as_floats(k_extra, "k_extra").reshape(-1)
    exp = _equation_error(experiment.check(), "unmodelled_spring")
    if exp.record is not None:
        raise InputError("unmodelled_spring simulates the benchmark: no record may be given")
    n = int(exp.dof)
    a, b = between
    if not (0 <= a < n and 0 <= b < n and a != b):
        raise InputError(f"between={between!r}: two different carriages in 0..{n - 1}")
    truth = exp.true_theta()
    t, y0, u = exp.clean_record(windows=1)
    reg = exp.regressors()
    # the Jacobians of this very window, kept by predict between calls
    # (predict's record is clean_record() = clean_record(windows=1) here)
    sens = predict(exp).sensitivity
    x0 = benchmark_record(duration=2 * exp.dt, dt=exp.dt, seed=exp.seed, n=n, theta=truth).x0
    fn = window_estimate_function(reg, t.size)
    rows = []
    names = sens.names
    for k in k_extra:
        elements = [Element("damper", i, GROUND, name=f"c{i + 1}") for i in range(n)]
        elements += [
            Element("spring", i - 1 if i >= 1 else GROUND, i if i < n else GROUND, name=f"k{i + 1}")
            for i in range(n + 1)
        ]
        elements.append(Element("spring", a, b, value=float(k)))
        plant = Topology(n, elements=elements).build()
        rec = simulate(
            plant, truth, t, lambda tt: multisine(tt, n, seed=exp.seed), x0=x0, oversample=8
        )
        th, _, resid = fn(rec.x.T, u.T, exp.dt / exp.window, exp.window)
        th = np.array(th).ravel()
        fo = sens.theta + sens.first_order(dy=rec.x - y0)
        rows.append(
            dict(
                value=float(k),
                rel_bias=group_max(names, th / truth - 1),
                first_order=group_max(names, fo / truth - 1),
                residual=float(resid),
                theta=th,
                theta_first_order=fo,
            )
        )
    return rows


def anti_alias_table(experiment: Experiment, cutoffs) -> list[dict]:
    """Bias of the estimate when every measured signal passes a first-order low-pass.

    Sensor front ends (an accelerometer's anti-alias filter, a displacement
    sensor's bandwidth) low-pass the signal before it is sampled.  Each row
    filters the experiment's noise-free record with the exact sampled
    first-order low-pass at ``f_c`` (``y_k = g y_(k-1) + (1 - g) s_k``,
    ``g = exp(-2 pi f_c dt)``, started at the first sample) and estimates
    from it; the first-order prediction applies the estimate's Jacobian to
    the filter's change of the signals.

    Parameters
    ----------
    experiment : Experiment
        The experiment (its model's sensors say what is filtered: positions,
        velocities or accelerations).
    cutoffs : iterable of float
        Cut-off frequencies f_c, Hz.

    Returns
    -------
    list of dict
        Per cut-off: ``value`` (f_c), ``rel_bias`` (actual, from the filtered
        record, max per kind) and ``first_order`` (``theta + Jy dy``, max per
        kind).

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import anti_alias_table
    >>> exp = msd.Experiment(dof=2, window=0.3, model=msd.chain(2).with_sensors("aa"))
    >>> rows = anti_alias_table(exp, [2000.0, 500.0])
    >>> bool(rows[1]["rel_bias"]["c"] > rows[0]["rel_bias"]["c"] > 1e-4)
    True
    """
    cutoffs = as_floats(cutoffs, "cutoffs").reshape(-1)
    if not np.all(cutoffs > 0):
        raise InputError("cut-off frequencies must be > 0 Hz")
    exp = _equation_error(experiment.check(), "anti_alias_table")
    truth = exp.true_theta()
    if truth is None:
        raise InputError("anti_alias_table needs the true parameters (theta) for the bias")
    t, y0, u = exp.clean_record(windows=1)
    reg = exp.regressors()
    sens = window_sensitivity(reg, t, y0, u, T=exp.window)
    fn = window_estimate_function(reg, t.size)
    dt = float(t[1] - t[0])
    rows = []
    for fc in cutoffs:
        g = float(np.exp(-2 * np.pi * fc * dt))
        y = np.empty_like(y0)
        y[0] = y0[0]
        for k in range(1, y.shape[0]):
            y[k] = g * y[k - 1] + (1 - g) * y0[k]
        th = np.array(fn(y.T, u.T, dt / exp.window, exp.window)[0]).ravel()
        fo = sens.theta + sens.first_order(dy=y - y0)
        rows.append(
            dict(
                value=float(fc),
                rel_bias=group_max(sens.names, th / truth - 1),
                first_order=group_max(sens.names, fo / truth - 1),
            )
        )
    return rows


def _equation_error(exp, what: str):
    """``exp``, if its method is the one the Jacobian tables are of."""
    if exp.settings.method != "equation-error":
        raise InputError(
            f"{what} propagates through the Jacobians of method 'equation-error', not "
            f"{exp.settings.method!r}: use monte_carlo for the efficient method"
        )
    return exp
