"""Figures of the estimator's output (labelled axes, SI units)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_estimates", "UNITS"]

#: Units of the parameters by the first letter of their names.
UNITS = {"m": "kg", "c": "N s/m", "k": "N/m"}


def unit_of(name: str) -> str:
    return UNITS.get(name[:1], "SI")


def plot_estimates(estimator, truth=None, path=None, title=None):
    """Estimates against time, one panel per kind of parameter, true values
    dashed, plus the conditioning figure.  Returns the matplotlib Figure
    (saved to ``path`` if given)."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    H = estimator.history_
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
            line, = ax.plot(H["t_theta"], H["theta"][:, i], lw=1.0, label=names[i])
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
