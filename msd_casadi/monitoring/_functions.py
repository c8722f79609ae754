"""The detector's arithmetic as CasADi Functions, for Python and the C.

:class:`~msd_casadi.monitoring.ChangeDetector` evaluates these Functions and
the generated C (:func:`msd_casadi.codegen.generate_monitor`) is written from
the same ones, so the two compute the same numbers (bit for bit in double).

``monitor_welford(mean[p], m2[p], n, x[p]) -> mean_next, m2_next``
    Welford's update of the baseline with one window's estimate ``x``
    (``n``: the count including ``x``).
``monitor_t2(total, count, mean, m2) -> T2``
    ``T^2`` of one parameter for the mean ``total / count`` of its latest
    ``count`` windows against the baseline ``mean``, in units of the standard
    error ``s sqrt(1 / count + 1 / B)``, ``s^2 = m2 / (B - 1)``.  Squared: no
    square root in the C, the threshold is compared squared.  One scalar
    Function, called for every parameter and run length (in a loop in the C,
    mapped in Python), keeps the C small.
"""

from __future__ import annotations

from functools import cache

import casadi as ca

__all__ = ["detector_functions"]

#: Smallest baseline variance used (a constant parameter would otherwise
#: divide by zero; the smallest normal float, so that float C works too).
VAR_FLOOR = 1.1754943508222875e-38


@cache
def detector_functions(p: int, baseline: int) -> dict:
    """The Functions of a detector of ``p`` parameters (module docstring).

    Parameters
    ----------
    p : int
        Parameters.
    baseline : int
        Baseline windows B.

    Returns
    -------
    dict
        ``{"monitor_welford": Function, "monitor_t2": Function}``.
    """
    mean, m2, x = ca.SX.sym("mean", p), ca.SX.sym("m2", p), ca.SX.sym("x", p)
    n = ca.SX.sym("n")
    delta = x - mean
    mean_next = mean + delta / n
    welford = ca.Function(
        "monitor_welford",
        [mean, m2, n, x],
        [mean_next, m2 + delta * (x - mean_next)],
        ["mean", "m2", "n", "x"],
        ["mean_next", "m2_next"],
    )
    total, count, mu, s2 = (ca.SX.sym(name) for name in ("total", "count", "mean", "m2"))
    var = s2 / (baseline - 1)
    var = ca.if_else(var > VAR_FLOOR, var, VAR_FLOOR)
    d = total / count - mu
    t2 = ca.Function(
        "monitor_t2",
        [total, count, mu, s2],
        [d * d / (var * (1.0 / count + 1.0 / baseline))],
        ["total", "count", "mean", "m2"],
        ["T2"],
    )
    return {"monitor_welford": welford, "monitor_t2": t2}
