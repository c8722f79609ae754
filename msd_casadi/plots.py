"""Figures of the estimator's output (labelled axes, SI units)."""

from __future__ import annotations

import numpy as np

from .errors import InputError, as_floats
from .model import UNITS, unit_of

__all__ = ["plot_estimates", "plot_sensitivity", "UNITS", "unit_of"]


def plot_estimates(estimator, truth=None, path=None, title=None):
    """Figure of an estimator's estimates against time.

    One panel per kind of parameter (masses, dampers, springs, others), true
    values dashed, and a last panel with the conditioning figure ``rcond``
    and the readiness threshold.

    Parameters
    ----------
    estimator : AlgebraicEstimator
        A fitted estimator (its ``history_`` is drawn).
    truth : array_like (p,), optional
        True parameters, drawn dashed.
    path : str or os.PathLike, optional
        Save the figure there (PNG at 120 dpi) and close it.
    title : str, optional
        Title of the first panel.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (closed if saved).

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.plots import plot_estimates
    >>> rec = msd.benchmark_record(duration=0.05)
    >>> est = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u)
    >>> fig = plot_estimates(est, truth=rec.theta)
    >>> len(fig.axes)  # masses, dampers, springs, rcond
    4
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    H = getattr(estimator, "history_", None)
    if H is None:
        raise InputError("plot_estimates needs a fitted estimator: call fit(t, y, u) first")
    names = estimator.model.names
    groups = [(k, [i for i, nm in enumerate(names) if nm[:1] == k]) for k in "mck"]
    groups = [g for g in groups if g[1]]
    other = [i for i, nm in enumerate(names) if nm[:1] not in "mck"]
    if other:
        groups.append(("other", other))
    fig, axes = plt.subplots(len(groups) + 1, 1, figsize=(8, 2.4 * (len(groups) + 1)), sharex=True)
    labels = {"m": "mass", "c": "damping", "k": "stiffness", "other": "parameter"}
    for ax, (key, idx) in zip(axes, groups):
        for i in idx:
            (line,) = ax.plot(H["t_theta"], H["theta"][:, i], lw=1.0, label=names[i])
            if truth is not None:
                ax.axhline(truth[i], color=line.get_color(), ls="--", lw=0.8)
        if truth is not None:
            lo, hi = np.min(np.asarray(truth)[idx]), np.max(np.asarray(truth)[idx])
            pad = 0.5 * (hi - lo) + 0.25 * abs(hi)
            ax.set_ylim(lo - pad, hi + pad)
        unit = unit_of(names[idx[0]]) if key != "other" else "SI"
        ax.set_ylabel(f"{labels[key]} [{unit}]")
        ax.legend(ncol=min(len(idx), 7), fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    ax = axes[-1]
    rc = np.where(H["rcond"] > 0, H["rcond"], np.nan)
    ax.semilogy(H["t"], rc, color="k", lw=1.0, label="rcond")
    ax.axhline(estimator.min_rcond, color="r", ls=":", lw=1.0, label="readiness threshold")
    ax.set_ylabel("rcond [-]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    axes[0].set_title(title or "On-line algebraic estimates (dashed: true values)")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig


def plot_sensitivity(
    names,
    value,
    pred_std,
    mc_std=None,
    crlb_std=None,
    samples=None,
    param=None,
    centre=None,
    path=None,
    runs=0,
):
    """Figure of the relative standard deviation per parameter, and one histogram.

    Left: predicted relative std, Monte Carlo std with its 95 % interval and
    the Cramer-Rao bound, per parameter (log scale).  Right: a histogram of
    one parameter's Monte Carlo estimates against the predicted normal
    density.

    Parameters
    ----------
    names : sequence of str
        Parameter names.
    value : array_like (p,)
        Reference values the std are relative to (e.g. the truth).
    pred_std : array_like (p,)
        Predicted standard deviations, SI units.
    mc_std : array_like (p,), optional
        Monte Carlo standard deviations.
    crlb_std : array_like (p,), optional
        Cramer-Rao bound standard deviations.
    samples : array_like, optional
        Monte Carlo estimates of ``param`` (the histogram).
    param : str, optional
        Parameter of the histogram (none: the right panel is left empty).
    centre : float, optional
        Centre of the predicted density (default ``value`` of ``param``).
    path : str or os.PathLike, optional
        Save the figure there (PNG at 110 dpi) and close it.
    runs : int, default 0
        Number of Monte Carlo runs (for the interval and the legend).

    Returns
    -------
    matplotlib.figure.Figure
        The figure (closed if saved).
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if param is not None and param not in list(names):
        raise InputError(f"param {param!r} is not a parameter ({', '.join(names)})")
    value = np.abs(as_floats(value, "value"))
    x = np.arange(len(names))
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [2.2, 1]})
    ax.semilogy(x - 0.12, pred_std / value, "o", color="C0", label="predicted (CasADi AD)")
    if mc_std is not None:
        rel = mc_std / value
        half = 1.96 / np.sqrt(2.0 * max(runs - 1, 1))  # relative standard error of a std
        ax.errorbar(
            x + 0.12,
            rel,
            yerr=[rel * (1 - 1 / (1 + half)), rel * half],
            fmt="s",
            color="C1",
            ms=4,
            capsize=2,
            label=f"Monte Carlo ({runs} runs, 95 %)",
        )
    if crlb_std is not None:
        ax.semilogy(
            x, np.asarray(crlb_std) / value, "_", color="k", ms=14, mew=2, label="Cramer-Rao bound"
        )
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=60, fontsize=8)
    ax.set_xlabel("parameter")
    ax.set_ylabel("relative standard deviation [-]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("Standard deviation of the estimate")
    if param is not None:
        j = list(names).index(param)
        unit = unit_of(param)
        if samples is not None:
            s = np.asarray(samples, dtype=float)
            s = s[np.isfinite(s)]
            axh.hist(
                s,
                bins=max(10, int(np.sqrt(s.size))),
                density=True,
                color="C1",
                alpha=0.6,
                label="Monte Carlo",
            )
        c = centre if centre is not None else value[j]
        sd = pred_std[j]
        g = np.linspace(c - 4 * sd, c + 4 * sd, 200)
        axh.plot(
            g,
            np.exp(-0.5 * ((g - c) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)),
            color="C0",
            label="predicted normal",
        )
        axh.set_xlabel(f"{param} [{unit}]")
        axh.set_ylabel(f"density [1/({unit})]")
        axh.legend(fontsize=8)
        axh.grid(alpha=0.3)
        axh.set_title(f"Estimates of {param}")
    else:
        axh.set_axis_off()
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def plot_monitor(result, parameters=None, truth=None, path=None):
    """Figure of monitored parameter tracks, their bands and the events.

    One panel per parameter: the estimate of every used window, the band
    +-2 std around the baseline mean (the window-to-window spread the
    detector learnt; blank while it learns), and vertical lines at each
    event's estimated change time (dashed) and detection time (solid).

    Parameters
    ----------
    result : MonitorResult
        From :func:`msd_casadi.monitoring.monitor`.
    parameters : sequence of str, optional
        Parameters to draw (default: those named by the events, else the
        first three).
    truth : tuple (t, theta_t), optional
        True parameters over time (e.g. ``rec.t, rec.theta_t`` of a
        simulation with changes), drawn dashed.
    path : str or os.PathLike, optional
        Save the figure there (PNG at 120 dpi) and close it.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = list(result.names)
    if parameters is None:
        parameters = list(dict.fromkeys(k for e in result.events for k in e.parameters))
        parameters = parameters or names[:3]
    for p in parameters:
        if p not in names:
            raise InputError(f"no parameter {p!r} (the model has {', '.join(names)})")
    fig, axes = plt.subplots(len(parameters), 1, figsize=(8, 2.6 * len(parameters)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, parameters):
        t, est, sd = result.track(name)
        mean = _baseline_means(result, name)
        ax.plot(t, est, ".", ms=3, color="C0", label=f"{name}, window estimates")
        ax.fill_between(t, mean - 2 * sd, mean + 2 * sd, color="C0", alpha=0.2, label="+-2 std")
        if truth is not None:
            tt, th = truth
            ax.plot(tt, np.asarray(th)[:, names.index(name)], "k--", lw=0.8, label="true")
        for k, ev in enumerate(result.events):
            ax.axvline(ev.t_change, color="r", ls="--", lw=0.8, label="change" if k == 0 else None)
            ax.axvline(ev.t_detect, color="r", lw=1.0, label="detected" if k == 0 else None)
        ax.set_ylabel(f"{name} [{unit_of(name)}]")
        ax.legend(fontsize=7, loc="lower left")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(f"Monitoring: {len(result.events)} event(s)")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig


def _baseline_means(result, name):
    """The baseline mean in effect at every window (NaN while learning)."""
    i = result.names.index(name)
    out = np.full(len(result.windows), np.nan)
    for k, w in enumerate(result.windows):
        if w.get("mean") is not None:
            out[k] = w["mean"][result.names[i]]
    return out
