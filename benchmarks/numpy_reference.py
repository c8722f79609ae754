"""Independent plain-numpy reference of the package's batch estimator (n-DOF chain).

Written by hand from DESIGN.md sections 2-3 and the discretisation documented
in ``msd_casadi/identification/``; it shares no code with the package (no CasADi).
For a record ``t (N,), y (N, n), u (N, n)`` and one window starting at the
first sample:

* time is normalised by ``T``: ``h = dt / T``, ``tau_k = k h``;
* the integral chains ``I(tau^k x)``, ``I^2(tau^k x)`` (k = 0, 1, 2) and
  ``I(tau^2 u)``, ``I^2(tau^2 u)`` are computed level by level, each level a
  cumulative sum over the whole record (``np.cumsum``) of quadrature
  increments of the level below:

  - ``"trapezoid"``: ``z[k+1] = z[k] + h/2 (g[k+1] + g[k])``;
  - ``"am4"``: fourth-order Adams-Moulton,
    ``z[k+1] = z[k] + h (9 g[k+1] + 19 g[k] - 5 g[k-1] + g[k-2]) / 24`` for
    ``k >= 3``; the first three increments come from the cubic through
    samples 0..3 (``h/24 (9, 19, -5, 1)``, ``(-1, 13, 13, -1)``,
    ``(1, -5, 19, 9)``), as the package's start-up does.

  Because every level's integrand is known over the whole record once the
  level below is, nothing here needs a per-sample Python loop.  The record is
  processed in chunks of samples (vectorised within a chunk; each running sum
  and the last three integrand samples carried into the next chunk), which
  keeps the working set in cache and gives the same result to round-off as
  whole-record arrays (``chunk >= N``), only faster.
* channels ``a = tau^2 x - 4 I(tau x) + 2 I^2(x)``, ``b = I(tau^2 x) - 2 I^2(tau x)``,
  ``d = I^2(tau^2 x)``, ``q = I^2(tau^2 u)``; row i of the chain's regressor
  has ``a_i / T^2`` at m_i, ``b_i / T`` at c_i, ``d_i - d_{i-1}`` at k_i and
  ``d_i - d_{i+1}`` at k_{i+1} (``d_{-1} = d_n = 0``), and ``Q_i = q_i``;
* normal equations ``A = h sum_k P_k^T P_k``, ``b = h sum_k P_k^T Q_k`` over the
  samples ``k >= 3`` (am4: the package starts accumulating after its
  start-up) or ``k >= 1`` (trapezoid), accumulated in chunks of samples;
* ``A theta = b`` solved after Jacobi equilibration with ``np.linalg.solve``.

Theta is ordered ``[m_1..m_n, c_1..c_n, k_1..k_{n+1}]`` (SI units).
"""

from __future__ import annotations

import numpy as np

__all__ = ["integrate", "chain_normal_equations", "solve", "fit_reference"]

AM4 = np.array([9.0, 19.0, -5.0, 1.0]) / 24.0  # new, n, n-1, n-2
CUBIC_START = (
    np.array(
        [
            [9.0, 19.0, -5.0, 1.0],  # int_{t0}^{t1} of the cubic
            [-1.0, 13.0, 13.0, -1.0],  # int_{t1}^{t2}
            [1.0, -5.0, 19.0, 9.0],
        ]
    )
    / 24.0
)  # int_{t2}^{t3}
FIRST_ACCUMULATED = {"am4": 3, "trapezoid": 1}


def integrate(g: np.ndarray, h: float, quadrature: str = "am4", carry=None):
    """Running integral of samples ``g`` (axis 0) at spacing ``h``.

    ``carry=None``: ``g`` starts at the first sample of the window (at least
    4 rows), where the integral is 0.  Otherwise ``carry`` is the value
    returned with the previous rows of the same record, and ``g`` continues
    them.  Returns ``(z, carry)``, ``z`` the integral at the rows of ``g``."""
    if carry is None:
        if g.shape[0] < 4:
            raise ValueError("a window needs at least 4 samples")
        inc = np.empty_like(g)
        inc[0] = 0.0
        if quadrature == "am4":  # cubic through samples 0..3 for the first 3 steps
            inc[1:4] = np.tensordot(CUBIC_START, g[:4], axes=(1, 0))
            _am4(g[1:], inc[4:])
            inc[1:] *= h
        else:
            _trapezoid(g, inc[1:], h)
        np.cumsum(inc, axis=0, out=inc)
        return inc, (g[-3:], inc[-1])
    tail, z_last = carry
    ge = np.concatenate([tail, g])  # 3 samples before g, then g
    inc = np.empty((g.shape[0] + 1,) + g.shape[1:])
    if quadrature == "am4":
        _am4(ge, inc[1:])
        inc[1:] *= h
    else:
        _trapezoid(ge[2:], inc[1:], h)
    inc[0] = z_last  # the running sum continues from the last value, sample by sample
    np.cumsum(inc, axis=0, out=inc)
    return inc[1:], (ge[-3:], inc[-1])


def _am4(ge, out):
    """``out[j] = w0 ge[j+3] + w1 ge[j+2] + w2 ge[j+1] + w3 ge[j]`` (without h)."""
    K = out.shape[0]
    tmp = np.empty_like(out)
    np.multiply(ge[3 : 3 + K], AM4[0], out=out)
    for w, lag in zip(AM4[1:], (1, 2, 3)):
        np.multiply(ge[3 - lag : 3 - lag + K], w, out=tmp)
        out += tmp


def _trapezoid(ge, out, h):
    """``out[j] = h/2 (ge[j+1] + ge[j])``."""
    np.add(ge[1:], ge[:-1], out=out)
    out *= 0.5 * h


def chain_normal_equations(t, y, u, T: float = 1.0, quadrature: str = "am4", chunk: int = 1 << 14):
    """Normal matrix ``A`` (p x p) and vector ``b`` (p,) of the chain at the
    last sample of the record (one window from the first sample).

    The record is processed in chunks of ``chunk`` samples (vectorised within
    a chunk, the chains carried across chunks) so that the working set stays
    in cache; the result does not depend on ``chunk`` beyond round-off."""
    if quadrature not in FIRST_ACCUMULATED:
        raise ValueError(f"unknown quadrature {quadrature!r}")
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    N, n = y.shape
    if u.shape != (N, n):
        raise ValueError("the chain needs one force per carriage")
    chunk = max(int(chunk), 4)
    dt = (t[-1] - t[0]) / (N - 1)
    h = dt / T
    k0 = FIRST_ACCUMULATED[quadrature]
    G = np.zeros((n, 4, 4))  # per carriage: sum_k v v^T over the 4 nonzeros v of its row
    g = np.zeros((n, 4))  # per carriage: sum_k v q
    carry1 = carry2 = None
    for s in range(0, N, chunk):
        e = min(s + chunk, N)
        if N - e < 4 and e < N:  # never leave a chunk shorter than the start-up
            e = N
        tau = (np.arange(s, e) * h)[:, None]
        tau2 = tau * tau
        # level-1 integrands of the chains: x, tau x, tau^2 x, tau^2 u  -> (K, 4, n)
        f = np.stack([y[s:e], tau * y[s:e], tau2 * y[s:e], tau2 * u[s:e]], axis=1)
        I1, carry1 = integrate(f, h, quadrature, carry1)  # I(.)
        I2, carry2 = integrate(I1, h, quadrature, carry2)  # I^2(.)
        if s == 0:
            f, I1, I2 = f[k0:], I1[k0:], I2[k0:]  # accumulation starts at sample k0
        d = I2[:, 2]  # I^2(tau^2 x)
        # the four nonzeros of each row of P, at columns m_i, c_i, k_i, k_{i+1}
        V = np.empty(d.shape + (4,))
        V[..., 0] = (f[:, 2] - 4.0 * I1[:, 1] + 2.0 * I2[:, 0]) / T**2  # a(x) / T^2
        V[..., 1] = (I1[:, 2] - 2.0 * I2[:, 1]) / T  # b(x) / T
        V[..., 2] = d
        V[:, 1:, 2] -= d[:, :-1]  # d_i - d_{i-1}
        V[..., 3] = d
        V[:, :-1, 3] -= d[:, 1:]  # d_i - d_{i+1}
        q = I2[:, 3]  # I^2(tau^2 u) = Q
        G += np.einsum("kia,kib->iab", V, V)
        g += np.einsum("kia,ki->ia", V, q)
        if e == N:
            break
    # A = h sum_k P_k^T P_k, b = h sum_k P_k^T Q_k (chain rows scattered into p x p)
    p = 3 * n + 1
    A = np.zeros((p, p))
    bv = np.zeros(p)
    for i in range(n):
        cols = [i, n + i, 2 * n + i, 2 * n + i + 1]
        A[np.ix_(cols, cols)] += h * G[i]
        bv[cols] += h * g[i]
    return A, bv


def solve(A, b):
    """``A theta = b`` after Jacobi equilibration; returns ``(theta, cond)``
    with ``cond`` the 2-norm condition number of the equilibrated matrix."""
    sc = 1.0 / np.sqrt(np.maximum(np.diag(A), 1e-30))
    As = A * np.outer(sc, sc)
    return sc * np.linalg.solve(As, sc * b), float(np.linalg.cond(As))


def fit_reference(t, y, u, T: float = 1.0, quadrature: str = "am4", chunk: int = 1 << 14):
    """Final estimate of one window over the whole record; ``(theta, cond)``."""
    A, b = chain_normal_equations(t, y, u, T, quadrature, chunk)
    return solve(A, b)
