"""Figures of ``msd-casadi identify --report DIR``: the identified model against its record.

Four PNG files (labelled axes, SI units): ``simulation.png`` (simulated and
measured positions, fit % per output), ``residual_acf.png`` (autocorrelation of
the simulation error with its 99 % band), ``frf.png`` (measured H1 and the
model's FRF, magnitude and phase), ``convergence.png`` (every parameter against
time with the reported estimate's +-2 std band).
"""

from __future__ import annotations

import os

import numpy as np

from .model import unit_of

__all__ = ["REPORT_FIGURES", "write_report"]

#: The files :func:`write_report` writes, in its folder.
REPORT_FIGURES = ("simulation.png", "residual_acf.png", "frf.png", "convergence.png")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def write_report(folder, est, t, y, validation, bars=None) -> list[str]:
    """Write the four figures of an identified record into ``folder``.

    Parameters
    ----------
    folder : str or os.PathLike
        Output folder (created if missing).
    est : AlgebraicEstimator
        The fitted estimator (its ``history_`` gives the convergence figure).
    t, y : array_like
        Sample times (s) and measured positions (m) the validation ran on.
    validation : Validation
        :func:`msd_casadi.analysis.validate` of the estimate on ``t, y``.
    bars : ErrorBars, optional
        :func:`msd_casadi.analysis.error_bars` of the estimate (the bands of
        the convergence figure; none without).

    Returns
    -------
    list of str
        The paths written, in the order of :data:`REPORT_FIGURES`.
    """
    plt = _plt()
    os.makedirs(folder, exist_ok=True)
    paths = [os.path.join(folder, name) for name in REPORT_FIGURES]
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float).reshape(t.size, -1)
    for draw, path in zip((_simulation, _acf, _frf, _convergence), paths):
        fig = draw(plt, est, t - t[0], y, validation, bars)
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return paths


#: Per sensor kind: the plotted scale, its unit and the FRF's unit.
_KIND_UNITS = {"y": (1e3, "mm", "m/N"), "v": (1e3, "mm/s", "m/s/N"), "a": (1.0, "m/s^2", "m/s^2/N")}


def _channels(est, n):
    """Per measured column: its name (y1, a4...) and the kind's units."""
    model = est.model
    if not model.sensed:
        return [(f"y{i + 1}", *_KIND_UNITS["y"]) for i in range(n)]
    out = []
    for j in model.measured:
        kind = model.sensors[j].lower()
        out.append((f"{kind}{j + 1}", *_KIND_UNITS[kind]))
    return out


def _simulation(plt, est, t, y, v, bars):
    n = y.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.8 * n + 1), sharex=True, squeeze=False)
    for i, (ax, (name, scale, unit, _)) in enumerate(zip(axes[:, 0], _channels(est, n))):
        ax.plot(t, scale * y[:, i], lw=0.8, label="measured")
        ax.plot(t, scale * v.y_sim[:, i], lw=0.8, ls="--", label="simulated")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.set_title(
            f"{name}: fit {v.fit[i]:.2f} % (noise allows {v.fit_noise[i]:.2f} %)", fontsize=9
        )
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time from the first sample [s]")
    fig.suptitle("identified model simulated from the least-squares initial state")
    fig.tight_layout()
    return fig


def _acf(plt, est, t, y, v, bars):
    n = y.shape[1]
    lags = np.arange(v.acf.shape[0])
    dt = float(t[1] - t[0])
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.6 * n + 1), sharex=True, squeeze=False)
    for i, (ax, ch) in enumerate(zip(axes[:, 0], _channels(est, n))):
        ax.vlines(1e3 * dt * lags[1:], 0, v.acf[1:, i], lw=1.2)
        ax.axhspan(-v.acf_band, v.acf_band, color="C1", alpha=0.25, label="99 % band (white)")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"{ch[0]} error\nautocorr. [-]", fontsize=8)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("lag [ms]")
    fig.suptitle("autocorrelation of the simulation error")
    fig.tight_layout()
    return fig


def _frf(plt, est, t, y, v, bars):
    from .analysis import modes

    n, m = v.H.shape[1], v.H.shape[2]
    pairs = [(i, i if m == n else 0) for i in range(n)]
    fig, axes = plt.subplots(2, n, figsize=(max(3.2 * n + 1, 6.5), 5.5), sharex=True, squeeze=False)
    # up to 3x the fastest mode, and at least 10 samples per period
    ms = modes(est.model, est.theta_)
    top = 1.0 / (10 * float(t[1] - t[0]))
    if ms:
        top = min(top, 3 * ms[-1].frequency)
    shown = v.f <= top
    measured = 0
    for col, (i, j) in enumerate(pairs):
        Hm, H = v.H_model[shown, i, j], v.H[shown, i, j]
        f = v.f[shown]
        ok = np.isfinite(H) & (v.coherence[shown, i] >= 0.5)
        measured += int(ok.sum())
        ax, axp = axes[0, col], axes[1, col]
        ax.loglog(f, np.abs(Hm), label="model")
        ax.loglog(f[ok], np.abs(H[ok]), ".", ms=3, label="measured H1 (coherence >= 0.5)")
        axp.semilogx(f, np.degrees(np.angle(Hm)))
        axp.semilogx(f[ok], np.degrees(np.angle(H[ok])), ".", ms=3)
        name, _, _, frf_unit = _channels(est, n)[i]
        ax.set_title(f"{name} / u{j + 1}", fontsize=9)
        axp.set_xlabel("frequency [Hz]")
        ax.set_ylabel(f"|H| [{frf_unit}]")
        axp.set_ylabel("phase [deg]")
    axes[0, 0].legend(fontsize=8)
    title = "frequency response: measured (H1, Welch) and identified model"
    if not measured:
        title += "\n(no measured H1: the forces are not independent at any frequency)"
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _convergence(plt, est, t, y, v, bars):
    H = est.history_
    names = est.model.names
    p = len(names)
    cols = min(p, 4)
    rows = -(-p // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.0 * rows + 0.8), squeeze=False)
    th = est.theta_
    for j, ax in enumerate(axes.ravel()):
        if j >= p:
            ax.set_visible(False)
            continue
        ax.plot(H["t"], H["theta"][:, j], lw=0.8)
        if bars is not None:
            s = bars.std[j]
            ax.axhspan(th[j] - 2 * s, th[j] + 2 * s, color="C1", alpha=0.3, label="+-2 std")
        ax.axhline(th[j], color="C1", lw=0.8)
        # the start-up transient is far off: show the reported value's neighbourhood
        half = max(8 * (bars.std[j] if bars is not None else 0.0), 0.05 * abs(th[j]))
        if half > 0:
            ax.set_ylim(th[j] - half, th[j] + half)
        ax.set_title(f"{names[j]} [{unit_of(names[j])}]", fontsize=9)
        ax.tick_params(labelsize=7)
        if j >= p - cols:
            ax.set_xlabel("time [s]", fontsize=8)
    fig.suptitle("estimates against time, reported estimate +-2 predicted std")
    fig.tight_layout()
    return fig
