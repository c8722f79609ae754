"""Student's t distribution: two-sided tail probability and its inverse.

Written from the definitions: ``P(|T| > x) = I_z(nu / 2, 1 / 2)`` with
``z = nu / (nu + x^2)`` and ``I`` the regularised incomplete beta function,
evaluated by its continued fraction (modified Lentz); the inverse by
bisection on ``log x``.  Accurate to ~1e-12 relative for the tail
probabilities down to 1e-300 the detector needs; checked against scipy in the
tests.
"""

from __future__ import annotations

import math

__all__ = ["t_two_sided", "t_two_sided_inverse"]


def _beta_fraction(a: float, b: float, z: float) -> float:
    """Continued fraction of the incomplete beta function (converges for
    ``z < (a + 1) / (a + b + 2)``)."""
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * z / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    f = d
    for m in range(1, 10_000):
        for num in (
            m * (b - m) * z / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * z / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            f *= c * d
        if abs(c * d - 1.0) < 1e-15:
            return f
    return f


def _reg_beta(a: float, b: float, z: float) -> float:
    """Regularised incomplete beta function ``I_z(a, b)``."""
    if z <= 0.0:
        return 0.0
    if z >= 1.0:
        return 1.0
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(z) + b * math.log1p(-z)
    )
    if z < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_fraction(a, b, z) / a
    return 1.0 - math.exp(log_front) * _beta_fraction(b, a, 1.0 - z) / b


def t_two_sided(x: float, nu: float) -> float:
    """``P(|T| > x)`` for Student's t with ``nu`` degrees of freedom.

    Parameters
    ----------
    x : float
        The bound.
    nu : float
        Degrees of freedom, > 0.

    Returns
    -------
    float
        The two-sided tail probability.

    Examples
    --------
    >>> from msd_casadi.monitoring import t_two_sided
    >>> round(t_two_sided(2.0, 10), 6)
    0.073388
    """
    x = abs(float(x))
    if nu <= 0:
        raise ValueError(f"degrees of freedom must be > 0, got {nu}")
    return _reg_beta(0.5 * nu, 0.5, nu / (nu + x * x))


def t_two_sided_inverse(p: float, nu: float) -> float:
    """The ``x`` with ``P(|T| > x) = p`` (0 < p < 1).

    Parameters
    ----------
    p : float
        Two-sided tail probability.
    nu : float
        Degrees of freedom, > 0.

    Returns
    -------
    float
        The bound ``x`` (relative accuracy ~1e-13).

    Examples
    --------
    >>> from msd_casadi.monitoring import t_two_sided_inverse
    >>> round(t_two_sided_inverse(0.05, 10), 4)
    2.2281
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"a tail probability must be in (0, 1), got {p}")
    lo, hi = -30.0, 30.0  # log x: P is 1 at x -> 0 and falls monotonically
    while t_two_sided(math.exp(hi), nu) > p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_two_sided(math.exp(mid), nu) > p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13:
            break
    return math.exp(0.5 * (lo + hi))
