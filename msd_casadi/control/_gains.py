"""Gains from Hurwitz polynomials, and the closed-loop poles of a design."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, is_number
from ..model import Model
from ._common import MAX_POLE_DT, _check_flat, _check_theta

__all__ = ["Gains", "hurwitz_gains", "gpi_gains", "flat_gains", "closed_loop_poles"]


@dataclass(frozen=True)
class Gains:
    """Controller gains of every channel, from closed-loop poles.

    Built by :func:`hurwitz_gains`, :func:`gpi_gains` or :func:`flat_gains`.

    Parameters
    ----------
    k : numpy.ndarray (order, n)
        ``k[j]`` multiplies ``s^j`` in the closed-loop characteristic
        polynomial ``s^order + k[order-1] s^(order-1) + ... + k[0]`` of each
        channel (for the GPI controller ``k0, k1, k2`` = DESIGN.md's
        ``b0, b1, b2``).
    poles : numpy.ndarray (n, order), complex
        The requested poles of each channel, rad/s.
    """

    k: np.ndarray
    poles: np.ndarray

    @property
    def order(self) -> int:
        """Order of the error dynamics (rows of :attr:`k`)."""
        return self.k.shape[0]

    @property
    def n(self) -> int:
        """Number of channels (columns of :attr:`k`)."""
        return self.k.shape[1]

    @property
    def fastest(self) -> float:
        """Largest pole magnitude, rad/s."""
        return float(np.max(np.abs(self.poles)))


def hurwitz_gains(poles, order: int, n: int) -> Gains:
    """Gains placing the poles of every channel.

    Parameters
    ----------
    poles : array_like (order,) or (n, order), complex
        Closed-loop poles in rad/s, the same for every channel or one row per
        channel.  Each must have a strictly negative real part; complex poles
        must come with their conjugates.
    order : int
        Order of the error dynamics (2: flatness controller, 3: GPI).
    n : int
        Number of channels.

    Returns
    -------
    Gains

    Raises
    ------
    InputError
        Wrong number of poles, non-finite, not in the open left half plane,
        or complex without its conjugate.

    Examples
    --------
    ``(s + 1)(s + 2) = s^2 + 3 s + 2``:

    >>> from msd_casadi.control import hurwitz_gains
    >>> hurwitz_gains([-1.0, -2.0], order=2, n=1).k.ravel().tolist()
    [2.0, 3.0]
    """
    if not (is_number(n) and int(n) == n and n >= 1):
        raise InputError(f"n (channels) must be an integer >= 1, got {n!r}")
    if not (is_number(order) and int(order) == order and order >= 1):
        raise InputError(f"order must be an integer >= 1, got {order!r}")
    n, order = int(n), int(order)
    try:
        P = np.asarray(poles, dtype=complex)
    except (TypeError, ValueError):
        raise InputError(f"poles must be numbers (rad/s), got {poles!r}") from None
    if P.ndim == 1:
        P = np.broadcast_to(P, (n, P.size))
    if P.ndim != 2 or P.shape != (n, order):
        raise InputError(
            f"expected {order} poles (or {n} rows of {order}), got shape {np.shape(poles)}"
        )
    if not np.all(np.isfinite(P)):
        raise InputError("poles contain NaN or Inf")
    k = np.zeros((order, n))
    for i, row in enumerate(P):
        for pole in row:
            if pole.real >= 0:
                raise InputError(
                    f"pole {pole:g} of channel {i + 1} is not in the open left half "
                    "plane: the closed loop would be unstable"
                )
        _check_conjugates(row, i)
        coeffs = np.poly(row)  # s^order + ... , highest first
        if np.max(np.abs(coeffs.imag)) > 1e-9 * np.max(np.abs(coeffs)):
            raise InputError(f"poles of channel {i + 1} do not give a real polynomial")
        k[:, i] = coeffs.real[1:][::-1]
    return Gains(k=k, poles=np.array(P))


def _check_conjugates(row, i):
    left = [p for p in row if abs(p.imag) > 1e-12 * max(1.0, abs(p))]
    while left:
        p = left.pop(0)
        match = [j for j, q in enumerate(left) if abs(q - np.conj(p)) <= 1e-9 * max(1.0, abs(p))]
        if not match:
            raise InputError(
                f"complex pole {p:g} of channel {i + 1} has no conjugate "
                f"{np.conj(p):g}: the gains would not be real"
            )
        left.pop(match[0])


def _pair(zeta, omega_n):
    if zeta is None or omega_n is None:
        raise InputError("give either poles or both zeta and omega_n")
    if not (is_number(zeta) and zeta > 0):
        raise InputError(f"zeta must be positive (zeta <= 0 is not stable), got {zeta!r}")
    if not (is_number(omega_n) and omega_n > 0):
        raise InputError(f"omega_n must be positive, got {omega_n!r}")
    root = np.sqrt(complex(zeta**2 - 1.0))
    return [-zeta * omega_n + omega_n * root, -zeta * omega_n - omega_n * root]


def gpi_gains(
    poles=None, *, zeta=None, omega_n=None, real_pole=None, n: int, integrals: int = 1
) -> Gains:
    """Gains of the GPI controller: ``(s + p)^q (s^2 + 2 zeta omega_n s + omega_n^2)``.

    Parameters
    ----------
    poles : array_like (q + 2,) or (n, q + 2), optional
        Closed-loop poles in rad/s (see :func:`hurwitz_gains`).
    zeta, omega_n, real_pole : float, optional
        Used when ``poles`` is None: damping ratio (> 0), natural frequency
        (rad/s, > 0) and ``p`` (rad/s, > 0; the real pole, at ``-p``, is
        repeated ``q`` times).
    n : int
        Number of channels.
    integrals : int, default 1
        ``q``, the number of integrals of the tracking error in the
        controller (1: DESIGN.md section 4, third-order error dynamics).

    Returns
    -------
    Gains
        ``k`` has rows ``k0 .. k(q+1)``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> g = msd.gpi_gains(zeta=1.0, omega_n=10.0, real_pole=10.0, n=1)
    >>> g.k[:, 0].tolist()
    [1000.0, 300.0, 30.0]
    """
    q = _integrals(integrals)
    if poles is None:
        if real_pole is None:
            raise InputError("give either poles or zeta, omega_n and real_pole")
        if not (is_number(real_pole) and real_pole > 0):
            raise InputError(f"real_pole p must be positive (the pole is at -p), got {real_pole!r}")
        poles = [-float(real_pole)] * q + _pair(zeta, omega_n)
    return hurwitz_gains(poles, q + 2, n)


def _integrals(q):
    if not (is_number(q) and int(q) == q and q >= 1):
        raise InputError(f"integrals must be an integer >= 1, got {q!r}")
    return int(q)


def flat_gains(poles=None, *, zeta=None, omega_n=None, n: int) -> Gains:
    """Gains of the flatness controller: ``s^2 + 2 zeta omega_n s + omega_n^2``.

    Parameters
    ----------
    poles : array_like (2,) or (n, 2), optional
        Closed-loop poles in rad/s.
    zeta, omega_n : float, optional
        Used when ``poles`` is None.
    n : int
        Number of channels.

    Returns
    -------
    Gains
        ``k`` has rows ``k0, k1`` (the paper's beta_0, beta_1).

    Examples
    --------
    >>> from msd_casadi.control import flat_gains
    >>> flat_gains(zeta=1.0, omega_n=10.0, n=1).k.ravel().tolist()
    [100.0, 20.0]
    """
    if poles is None:
        poles = _pair(zeta, omega_n)
    return hurwitz_gains(poles, 2, n)


def _check_gains(gains: Gains, order: int, n: int, dt: float | None):
    if not isinstance(gains, Gains):
        raise InputError("gains must be a Gains object (see gpi_gains, flat_gains)")
    if gains.order != order or gains.n != n:
        raise InputError(
            f"gains are of order {gains.order} for {gains.n} channels; this "
            f"controller needs order {order} for {n} channels"
        )
    if dt is not None and not (is_number(dt) and dt > 0):
        raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
    if dt is not None and gains.fastest * dt > MAX_POLE_DT:
        raise InputError(
            f"the fastest closed-loop pole, {gains.fastest:.4g} rad/s, is too fast for "
            f"the sample time {dt:g} s (|pole| dt = {gains.fastest * dt:.3g} > "
            f"{MAX_POLE_DT}); sample faster or choose slower poles"
        )


def closed_loop_poles(model: Model, theta_plant, theta_control, gains: Gains) -> np.ndarray:
    """Poles of the continuous-time GPI closed loop, plant and controller parameters apart.

    The closed loop has the plant state ``[x, x']`` and the controller's
    ``int u``, ``int y`` and the ``q - 1`` further integrals of ``y`` (the
    integrals of ``e`` move with those of ``y`` for a constant reference):
    ``(3 + q) n`` poles.  The quantity ``M x' + C x + K int x - B int u`` is
    constant along every trajectory (it is the plant equation integrated
    once), whatever the controller: it gives ``n`` poles at 0 that no
    feedback moves and that do not show in the tracking error.  They are
    removed: the ``(2 + q) n`` poles returned are the ones that matter, and
    with ``theta_control = theta_plant`` they are the requested ``gains.poles``.

    Parameters
    ----------
    model : Model
        Plant and controller model (``B`` square and invertible).
    theta_plant : array_like (p,)
        Parameters of the plant.
    theta_control : array_like (p,)
        Parameters the controller uses (e.g. nominal or identified ones).
    gains : Gains
        GPI gains, order ``q + 2`` (:func:`gpi_gains`).

    Returns
    -------
    numpy.ndarray ((2 + q) n,), complex
        Poles in rad/s, sorted by real part, largest first (the first one
        decides stability).

    Examples
    --------
    With exact parameters the poles are the designed ones, here a triple
    pole at -10 rad/s (which round-off splits by about 1e-4):

    >>> import numpy as np
    >>> import msd_casadi as msd
    >>> from msd_casadi.control import closed_loop_poles
    >>> theta = [1.0, 0.5, 200.0]
    >>> gains = msd.gpi_gains(zeta=1.0, omega_n=10.0, real_pole=10.0, n=1)
    >>> bool(np.allclose(closed_loop_poles(msd.chain(1), theta, theta, gains), -10.0, atol=1e-3))
    True
    """
    if not isinstance(gains, Gains) or gains.order < 3:
        raise InputError("GPI gains must be a Gains object of order >= 3 (see gpi_gains)")
    _check_gains(gains, gains.order, model.n, None)
    Binv = _check_flat(model)
    M, C, K = model.matrices(_check_theta(model, theta_plant))
    Mh, Ch, Kh = model.matrices(_check_theta(model, theta_control))
    B = model.B
    n, q = model.n, gains.order - 2
    kd = [np.diag(v) for v in gains.k]
    Mhi = np.linalg.inv(Mh)
    # state z = [x, x', Su, S1 = int y, S2 = int^2 y, ..., Sq]; reference zero, y(0) = 0.
    nz = (3 + q) * n
    blk = lambda j: slice(j * n, (j + 1) * n)  # noqa: E731
    x_, v_, su_ = blk(0), blk(1), blk(2)
    S = [blk(3 + j) for j in range(q)]
    # v_hat = Mh^-1 (B Su - Kh S1 - Ch x)
    V = np.zeros((n, nz))
    V[:, x_] = -Mhi @ Ch
    V[:, su_] = Mhi @ B
    V[:, S[0]] = -Mhi @ Kh
    # w = -k(q+1) v_hat - k(q) x - sum_j k(q-1-j) S_(j+1)
    W = -kd[q + 1] @ V
    W[:, x_] -= kd[q]
    for j in range(q):
        W[:, S[j]] -= kd[q - 1 - j]
    U = Binv @ (Mh @ W + Ch @ V)
    U[:, x_] += Binv @ Kh
    Mi = np.linalg.inv(M)
    A = np.zeros((nz, nz))
    A[x_, v_] = np.eye(n)
    A[v_] = Mi @ B @ U
    A[v_, x_] -= Mi @ K
    A[v_, v_] -= Mi @ C
    A[su_] = U
    A[S[0], x_] = np.eye(n)
    for j in range(1, q):
        A[S[j], S[j - 1]] = np.eye(n)
    ev = np.linalg.eigvals(A)
    keep = np.argsort(np.abs(ev))[n:]  # drop the n invariant poles at 0
    ev = ev[keep]
    return ev[np.argsort(-ev.real)]
