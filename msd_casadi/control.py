"""Flatness-based control: differential parametrisation, gains, GPI controller.

For a model ``M(theta) x'' + C(theta) x' + K(theta) x = B u`` whose input
matrix ``B`` is square and invertible, the positions are flat outputs
(the seed paper's eq. (3), for any topology):

    x = [y, y'],    u = B^-1 (M y'' + C y' + K y).

Two controllers are built from this, both as named CasADi Functions built
from the model's own expressions ``model.M``, ``model.C``, ``model.K``,
``model.B`` and ``model.theta``:

* **flatness controller** (eqs. (4)-(5), measured velocities; the reference
  case)::

      u = B^-1 (M v + C y' + K y),   v = y*'' - k1 (y' - y*') - k0 (y - y*)

  so that with exact parameters ``e'' + k1 e' + k0 e = 0`` (``e = y - y*``).

* **GPI controller** (positions only; the product controller).  The velocity
  is reconstructed by integrating the model once::

      v_hat = M^-1 ( int_0^t (B u - K y) dsigma - C (y - y(0)) )

  which equals ``y' - y'(0)`` with exact parameters: it differs from the
  velocity by a constant (the unknown initial velocity).  The control law::

      u = B^-1 (M w + C v_hat + K y)
      w = y*'' - k2 (v_hat - y*') - k1 (y - y*) - k0 int_0^t (y - y*) dsigma

  gives, with exact parameters, ``y'' = w + M^-1 C (v_hat - y')``, and since
  ``v_hat - y'`` is constant, differentiating once::

      e''' + k2 e'' + k1 e' + k0 e = 0

  per channel: the integral action rejects the reconstruction's offset.
  (DESIGN.md section 4 writes ``b2, b1, b0`` for ``k2, k1, k0``.)

  ``integrals = q > 1`` adds the iterated integrals of the error,
  ``w = ... - k(q-1) int e - ... - k0 int^q e``, and the error dynamics
  become of order ``q + 2``.  Why one might: with wrong stiffnesses the
  reconstruction drifts like ``M^-1 dK int y``, a ramp while a carriage holds
  a position, which one integral turns into a steady error
  ``k2 M^-1 dK y / k0``; two integrals reject it (see :mod:`msd_casadi.demo`).

Bumpless parameter change (:func:`gpi_transfer_function`): shifting the
innermost error integral so that new parameters give the force the old ones
gave; used by :class:`GPIController` and the adaptive-like loop.

Parameter-free integrals.  The controller state keeps ``int u``, ``int y``
and ``int (y - y*)`` and applies ``B``, ``K(theta)`` to them only when the
force is computed (``int (B u - K y) = B int u - K int y`` because ``K`` is
constant).  So the parameters the controller uses can change on-line (the
adaptive-like switch of :mod:`msd_casadi.closedloop`) and the velocity
reconstruction is at once the one of the new parameters, as if they had
been used from ``t = 0``.

Sampling.  The controller runs at the sample time ``h`` with the force held
constant between samples (zero-order hold): ``int u`` is accumulated
exactly (``h u_k`` per sample), ``int y`` and ``int e`` with the trapezoidal
rule.  The continuous design is used as is, which is sound while the fastest
closed-loop pole is slow against the sample rate: gains with
``max |pole| h > MAX_POLE_DT`` are refused.

Bad input.  Every Function has a ``status`` output: 1 when all inputs are
finite, 0 otherwise, and then the force is NaN and the state unchanged
(never a silently wrong force).  The Python wrappers turn status 0, a wrong
vector length or unphysical parameters into :class:`~msd_casadi.errors.InputError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import InputError
from .estimator import _model_key
from .model import Model

__all__ = ["Flatness", "Gains", "hurwitz_gains", "gpi_gains", "flat_gains",
           "GPIController", "FlatnessController", "gpi_function", "gpi_transfer_function",
           "flat_function", "closed_loop_poles", "MAX_POLE_DT"]

#: Largest accepted ``|pole| * h`` (fastest closed-loop pole times the sample
#: time): beyond it the sampled loop departs visibly from the continuous design.
MAX_POLE_DT = 0.1

#: Finite-value test used inside the Functions (NaN fails every comparison).
_BIG = 1e300


def _finite(*exprs):
    """1 if every entry of the expressions is finite, else 0 (symbolic)."""
    ok = ca.SX(1)
    for ex in exprs:
        for j in range(ex.numel()):
            ok = ok * ca.if_else(ca.fabs(ex[j]) < _BIG, 1, 0)
    return ok


def _check_flat(model: Model) -> np.ndarray:
    """Inverse of B, or InputError if the positions are not flat outputs."""
    n, m = model.n, model.n_inputs
    B = model.B
    if m != n or np.linalg.matrix_rank(B) < n or np.linalg.cond(B) > 1e12:
        raise InputError(f"the positions are flat outputs only when B is square and invertible; "
                         f"this model has B of shape {B.shape} and rank {np.linalg.matrix_rank(B)}")
    return np.linalg.inv(B)


# -- flatness ------------------------------------------------------------------------
class Flatness:
    """Differential parametrisation of a model whose positions are flat outputs.

    Parameters
    ----------
    model : Model
        Any topology with a square, invertible input matrix ``B``.

    Attributes
    ----------
    reverse : casadi.Function
        ``msd_flat_reverse(theta, y, dy, ddy) -> x, u``: state ``[y, y']`` and
        input ``u = B^-1 (M y'' + C y' + K y)`` from the flat outputs and
        their first two derivatives (eq. (3)).
    forward : casadi.Function
        ``msd_flat_forward(theta, x, u) -> y, dy, ddy``: flat outputs and
        derivatives from the state and the input (``y'' = M^-1 (B u - C y' - K y)``).

    Raises
    ------
    InputError
        If ``B`` is not square and invertible.

    Examples
    --------
    >>> import numpy as np, msd_casadi as msd
    >>> flat = msd.Flatness(msd.chain(2))
    >>> theta = [1.0, 2.0, 0.5, 0.5, 100.0, 200.0, 100.0]
    >>> x, u = flat.reverse(theta, [0.01, 0.0], [0.0, 0.0], [0.0, 0.0])
    >>> np.round(np.array(u).ravel(), 6).tolist()
    [3.0, -2.0]
    """

    def __init__(self, model: Model):
        self.Binv = _check_flat(model)
        self.model = model
        n, th = model.n, model.theta
        y, dy, ddy = ca.SX.sym("y", n), ca.SX.sym("dy", n), ca.SX.sym("ddy", n)
        u = ca.mtimes(ca.DM(self.Binv), ca.mtimes(model.M, ddy) + ca.mtimes(model.C, dy)
                      + ca.mtimes(model.K, y))
        self.reverse = ca.Function("msd_flat_reverse", [th, y, dy, ddy], [ca.vertcat(y, dy), u],
                                   ["theta", "y", "dy", "ddy"], ["x", "u"])
        x, uu = ca.SX.sym("x", 2 * n), ca.SX.sym("u", model.n_inputs)
        acc = ca.solve(model.M, ca.mtimes(ca.DM(model.B), uu) - ca.mtimes(model.C, x[n:])
                       - ca.mtimes(model.K, x[:n]))
        self.forward = ca.Function("msd_flat_forward", [th, x, uu], [x[:n], x[n:], acc],
                                   ["theta", "x", "u"], ["y", "dy", "ddy"])

    def inputs(self, theta, Y) -> np.ndarray:
        """Inputs along a flat-output trajectory.

        Parameters
        ----------
        theta : array_like (p,)
        Y : array_like (>=3, N, n)
            ``Y[j]`` is the j-th time derivative of the flat outputs at N
            instants (as returned by :meth:`Reference.evaluate`).

        Returns
        -------
        numpy.ndarray (N, m)
            Forces in N.
        """
        th = _check_theta(self.model, theta)
        Y = np.asarray(Y, dtype=float)
        if Y.ndim != 3 or Y.shape[0] < 3 or Y.shape[2] != self.model.n:
            raise InputError(f"Y must be (>=3, N, {self.model.n}) (derivatives 0..2), "
                             f"got shape {Y.shape}")
        N = Y.shape[1]
        f = self.reverse.map(N)
        _, u = f(th, Y[0].T, Y[1].T, Y[2].T)
        return np.array(u).T

    def states(self, Y) -> np.ndarray:
        """States ``[y, y']`` from flat outputs and derivatives.

        ``Y`` is (>=2, N, n) (a trajectory: returns (N, 2n)) or (>=2, n) (one
        instant, e.g. ``Reference.evaluate(0.0)``: returns (2n,))."""
        Y = np.asarray(Y, dtype=float)
        if Y.ndim not in (2, 3) or Y.shape[0] < 2 or Y.shape[-1] != self.model.n:
            raise InputError(f"Y must be (>=2, [N,] {self.model.n}), got shape {Y.shape}")
        return np.concatenate([Y[0], Y[1]], axis=-1)


# -- gains -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Gains:
    """Controller gains of every channel, from closed-loop poles.

    Attributes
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
        return self.k.shape[0]

    @property
    def n(self) -> int:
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
    """
    P = np.asarray(poles, dtype=complex)
    if P.ndim == 1:
        P = np.broadcast_to(P, (n, P.size))
    if P.ndim != 2 or P.shape != (n, order):
        raise InputError(f"expected {order} poles (or {n} rows of {order}), got shape "
                         f"{np.shape(poles)}")
    if not np.all(np.isfinite(P)):
        raise InputError("poles contain NaN or Inf")
    k = np.zeros((order, n))
    for i, row in enumerate(P):
        for pole in row:
            if pole.real >= 0:
                raise InputError(f"pole {pole:g} of channel {i + 1} is not in the open left half "
                                 "plane: the closed loop would be unstable")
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
            raise InputError(f"complex pole {p:g} of channel {i + 1} has no conjugate "
                             f"{np.conj(p):g}: the gains would not be real")
        left.pop(match[0])


def _pair(zeta, omega_n):
    if zeta is None or omega_n is None:
        raise InputError("give either poles or both zeta and omega_n")
    if not (np.isfinite(zeta) and zeta > 0):
        raise InputError(f"zeta must be positive (zeta <= 0 is not stable), got {zeta!r}")
    if not (np.isfinite(omega_n) and omega_n > 0):
        raise InputError(f"omega_n must be positive, got {omega_n!r}")
    root = np.sqrt(complex(zeta**2 - 1.0))
    return [-zeta * omega_n + omega_n * root, -zeta * omega_n - omega_n * root]


def gpi_gains(poles=None, *, zeta=None, omega_n=None, real_pole=None, n: int,
              integrals: int = 1) -> Gains:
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
        if not (np.isfinite(real_pole) and real_pole > 0):
            raise InputError(f"real_pole p must be positive (the pole is at -p), got {real_pole!r}")
        poles = [-float(real_pole)] * q + _pair(zeta, omega_n)
    return hurwitz_gains(poles, q + 2, n)


def _integrals(q):
    if int(q) != q or q < 1:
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
    """
    if poles is None:
        poles = _pair(zeta, omega_n)
    return hurwitz_gains(poles, 2, n)


def _check_gains(gains: Gains, order: int, n: int, dt: float | None):
    if not isinstance(gains, Gains):
        raise InputError("gains must be a Gains object (see gpi_gains, flat_gains)")
    if gains.order != order or gains.n != n:
        raise InputError(f"gains are of order {gains.order} for {gains.n} channels; this "
                         f"controller needs order {order} for {n} channels")
    if dt is not None and gains.fastest * dt > MAX_POLE_DT:
        raise InputError(f"the fastest closed-loop pole, {gains.fastest:.4g} rad/s, is too fast for "
                         f"the sample time {dt:g} s (|pole| dt = {gains.fastest * dt:.3g} > "
                         f"{MAX_POLE_DT}); sample faster or choose slower poles")


def _check_theta(model: Model, theta) -> np.ndarray:
    try:
        th = np.asarray(theta, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("theta must be a numeric vector") from None
    if th.size != model.n_params:
        raise InputError(f"theta has {th.size} entries, the model has {model.n_params} "
                         f"parameters {model.names}")
    if not np.all(np.isfinite(th)):
        raise InputError("theta contains NaN or Inf")
    M = model.matrices(th)[0]
    if np.any(np.diag(M) <= 0):
        raise InputError(f"theta gives a non-positive mass ({np.diag(M).min():g} kg): refused")
    return th


def _vector(name, v, size):
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a numeric vector") from None
    if a.size != size:
        raise InputError(f"{name} has {a.size} entries, expected {size}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or Inf; no force computed")
    return a


def _ref(ref, n):
    try:
        R = np.asarray(ref, dtype=float)
    except (TypeError, ValueError):
        raise InputError("ref must be a numeric array") from None
    if R.ndim != 2 or R.shape[0] < 3 or R.shape[1] != n:
        raise InputError(f"ref must be (>=3, {n}): reference and its first two derivatives, "
                         f"got shape {R.shape}")
    if not np.all(np.isfinite(R[:3])):
        raise InputError("ref contains NaN or Inf; no force computed")
    return R[:3]


# -- controllers -------------------------------------------------------------------
_FN_CACHE: dict = {}




def _layout(n, m, q):
    """Slices of the GPI state: int u (m), int y (n), the q iterated
    integrals of e (n each, innermost last), last y, last e, y(0) (n each),
    started flag (1)."""
    off = [0]
    sizes = [m, n] + [n] * q + [n, n, n, 1]
    for sz in sizes:
        off.append(off[-1] + sz)
    sl = [slice(a, b) for a, b in zip(off[:-1], off[1:])]
    return dict(Su=sl[0], Sy=sl[1], Se=sl[2:2 + q], y_last=sl[2 + q], e_last=sl[3 + q],
                y_init=sl[4 + q], started=sl[5 + q], size=off[-1])


def gpi_function(model: Model, integrals: int = 1) -> ca.Function:
    """The GPI controller step as a CasADi Function.

    ``msd_gpi_step(xi, y, r, dr, ddr, u_ext, theta, k, h) -> u, xi_next, v_hat, e, status``

    Inputs: controller state ``xi`` (``(5 + q) n + 1`` entries for ``q``
    integrals of the error: ``int u``, ``int y``, ``int e .. int^q e``, last
    ``y``, last ``e``, ``y(0)``, started flag; all zeros is the initial
    state), measured positions ``y`` (m), reference ``r, dr, ddr`` (m, m/s,
    m/s^2), known additive force ``u_ext`` (N, e.g. an excitation; it is
    added to ``u`` and enters the reconstruction), parameters ``theta``,
    gains ``k`` (``(q + 2) x n``, rows as :attr:`Gains.k`), sample time
    ``h`` (s).  Outputs: force ``u`` to hold until the next sample (N), next
    state, reconstructed velocity ``v_hat`` (m/s, offset by the unknown
    initial velocity), error ``e = y - r`` (m), ``status`` (1 ok, 0
    non-finite input: then ``u`` is NaN and ``xi_next = xi``).

    With ``q`` integrals the control law is
    ``w = y*'' - k(q+1) (v_hat - y*') - k(q) e - k(q-1) int e - ... - k0 int^q e``
    and, with exact parameters, ``e^(q+2) + k(q+1) e^(q+1) + ... + k0 e = 0``.
    """
    q = _integrals(integrals)
    key = ("gpi", q, _model_key(model))
    fn = _FN_CACHE.get(key)
    if fn is not None:
        return fn
    Binv = ca.DM(_check_flat(model))
    B = ca.DM(model.B)
    n, m, th = model.n, model.n_inputs, model.theta
    M, C, K = model.M, model.C, model.K
    L = _layout(n, m, q)
    xi = ca.SX.sym("xi", L["size"])
    Su, Sy = xi[L["Su"]], xi[L["Sy"]]
    Se = [xi[sl] for sl in L["Se"]]
    y_last, e_last, y_init = xi[L["y_last"]], xi[L["e_last"]], xi[L["y_init"]]
    started = xi[L["started"]]
    y, r, dr, ddr = (ca.SX.sym(nm, n) for nm in ("y", "r", "dr", "ddr"))
    u_ext = ca.SX.sym("u_ext", m)
    k = ca.SX.sym("k", q + 2, n)
    h = ca.SX.sym("h")
    ok = _finite(xi, y, r, dr, ddr, u_ext, th, ca.vec(k), h)

    e = y - r
    y0 = ca.if_else(started, y_init, y)
    Sy_n = Sy + started * h * (y_last + y) / 2
    Se_n, below_old, below_new = [], e_last, e
    for j in range(q):  # trapezoid on every level: int^(j+1) e from int^j e
        Se_n.append(Se[j] + started * h * (below_old + below_new) / 2)
        below_old, below_new = Se[j], Se_n[j]
    v_hat = ca.solve(M, ca.mtimes(B, Su) - ca.mtimes(K, Sy_n) - ca.mtimes(C, y - y0))
    kr = [k[j, :].T for j in range(q + 2)]
    w = ddr - kr[q + 1] * (v_hat - dr) - kr[q] * e
    for j in range(q):
        w = w - kr[q - 1 - j] * Se_n[j]
    u = ca.mtimes(Binv, ca.mtimes(M, w) + ca.mtimes(C, v_hat) + ca.mtimes(K, y)) + u_ext
    xi_next = ca.vertcat(Su + h * u, Sy_n, *Se_n, y, e, y0, 1)
    fn = ca.Function("msd_gpi_step", [xi, y, r, dr, ddr, u_ext, th, k, h],
                     [ca.if_else(ok, u, ca.DM.nan(m)), ca.if_else(ok, xi_next, xi), v_hat, e, ok],
                     ["xi", "y", "r", "dr", "ddr", "u_ext", "theta", "k", "h"],
                     ["u", "xi_next", "v_hat", "e", "status"])
    _FN_CACHE[key] = fn
    return fn


def gpi_transfer_function(model: Model, integrals: int = 1) -> ca.Function:
    """Bumpless change of the GPI controller's parameters, as a CasADi Function.

    ``msd_gpi_transfer(xi, y, r, dr, ddr, u_ext, theta_old, theta_new, k, h)
    -> xi_new, du_naive, status``

    Returns the controller state ``xi_new`` with its innermost integral of
    the error, ``int^q e``, shifted so that the step with ``theta_new`` from
    ``xi_new`` gives exactly the force the step with ``theta_old`` from
    ``xi`` gives (same measurement and reference).  ``u`` depends on that
    integral through ``-B^-1 M diag(k0)`` and on nothing else's future, so
    the shift is ``diag(k0)^-1 M^-1 B (u_new - u_old)``.  ``du_naive =
    u_new - u_old`` is the force step an immediate switch without transfer
    would cause.  ``status`` is 0 (and ``xi_new = xi``) on non-finite input.

    The rest of the state (``int u``, ``int y``) does not depend on the
    parameters, so the velocity reconstruction of the new parameters is
    used at once.  With exact new parameters the tracking error then
    continues along its error dynamics from its current (continuous) value
    and derivatives: the transfer itself causes no transient.
    """
    q = _integrals(integrals)
    key = ("gpi_transfer", q, _model_key(model))
    fn = _FN_CACHE.get(key)
    if fn is not None:
        return fn
    step = gpi_function(model, q)
    n, m, p = model.n, model.n_inputs, model.n_params
    L = _layout(n, m, q)
    xi = ca.SX.sym("xi", L["size"])
    y, r, dr, ddr = (ca.SX.sym(nm, n) for nm in ("y", "r", "dr", "ddr"))
    u_ext = ca.SX.sym("u_ext", m)
    th_old, th_new = ca.SX.sym("theta_old", p), ca.SX.sym("theta_new", p)
    k = ca.SX.sym("k", q + 2, n)
    h = ca.SX.sym("h")
    u_old, _, _, _, ok_old = step(xi, y, r, dr, ddr, u_ext, th_old, k, h)
    u_new, _, _, _, ok_new = step(xi, y, r, dr, ddr, u_ext, th_new, k, h)
    M_new = ca.substitute(model.M, model.theta, th_new)
    du = u_new - u_old
    shift = ca.solve(M_new, ca.mtimes(ca.DM(model.B), du)) / k[0, :].T
    inner = L["Se"][-1]
    xi_new = ca.vertcat(xi[:inner.start], xi[inner] + shift, xi[inner.stop:])
    ok = ok_old * ok_new * _finite(shift)
    fn = ca.Function("msd_gpi_transfer", [xi, y, r, dr, ddr, u_ext, th_old, th_new, k, h],
                     [ca.if_else(ok, xi_new, xi), du, ok],
                     ["xi", "y", "r", "dr", "ddr", "u_ext", "theta_old", "theta_new", "k", "h"],
                     ["xi_new", "du_naive", "status"])
    _FN_CACHE[key] = fn
    return fn


def flat_function(model: Model) -> ca.Function:
    """The flatness controller (measured velocities) as a CasADi Function.

    ``msd_flat_step(y, dy, r, dr, ddr, theta, k) -> u, status``:
    ``u = B^-1 (M v + C y' + K y)``, ``v = y*'' - k1 (y' - y*') - k0 (y - y*)``
    (eqs. (4)-(5)), gains ``k`` (2 x n, rows ``k0, k1`` as :attr:`Gains.k`);
    ``status`` 1 ok, 0 non-finite input (``u`` NaN).  With exact parameters
    and velocities, ``e'' + k1 e' + k0 e = 0`` (the paper's eq. (6)).
    """
    key = ("flat", _model_key(model))
    fn = _FN_CACHE.get(key)
    if fn is not None:
        return fn
    Binv = ca.DM(_check_flat(model))
    n, th = model.n, model.theta
    y, dy, r, dr, ddr = (ca.SX.sym(nm, n) for nm in ("y", "dy", "r", "dr", "ddr"))
    k = ca.SX.sym("k", 2, n)
    ok = _finite(y, dy, r, dr, ddr, th, ca.vec(k))
    v = ddr - k[1, :].T * (dy - dr) - k[0, :].T * (y - r)
    u = ca.mtimes(Binv, ca.mtimes(model.M, v) + ca.mtimes(model.C, dy) + ca.mtimes(model.K, y))
    fn = ca.Function("msd_flat_step", [y, dy, r, dr, ddr, th, k],
                     [ca.if_else(ok, u, ca.DM.nan(model.n_inputs)), ok],
                     ["y", "dy", "r", "dr", "ddr", "theta", "k"], ["u", "status"])
    _FN_CACHE[key] = fn
    return fn


class GPIController:
    """GPI output-feedback tracking controller (positions and forces only).

    Parameters
    ----------
    model : Model
        Any topology with square, invertible ``B``.
    gains : Gains
        Gains of order ``q + 2`` for ``q`` integrals of the error
        (:func:`gpi_gains`; order 3, one integral, is DESIGN.md's controller).
    dt : float
        Sample time h, s (the force is held between samples).
    theta : array_like (p,)
        Parameters the controller uses (changeable with :meth:`set_theta` or
        per call).
    bumpless : bool, default True
        When the parameters change between two samples, shift the integral
        of the error so that the new parameters give the force the old ones
        would have given (:func:`gpi_transfer_function`): no force step.

    Attributes
    ----------
    function : casadi.Function
        ``msd_gpi_step`` (see :func:`gpi_function`).
    transfer : casadi.Function
        ``msd_gpi_transfer`` (see :func:`gpi_transfer_function`).
    state : numpy.ndarray
        Controller state ``xi`` (zeros before the first sample).
    v_hat : numpy.ndarray
        Reconstructed velocity at the last sample, m/s (offset by the unknown
        initial velocity).
    du_naive : numpy.ndarray
        At the last parameter change, the force step an immediate switch
        without transfer would have caused, N.

    Examples
    --------
    >>> import numpy as np, msd_casadi as msd
    >>> model = msd.chain(6)
    >>> ctrl = msd.GPIController(model, msd.gpi_gains(zeta=1, omega_n=30, real_pole=30, n=6),
    ...                          dt=1e-4, theta=msd.BENCHMARK_THETA)
    >>> u = ctrl.update(np.zeros(6), np.zeros((3, 6)))   # at rest on a zero reference
    >>> float(np.abs(u).max())
    0.0
    """

    def __init__(self, model: Model, gains: Gains, dt: float, theta, bumpless: bool = True):
        if not (np.isfinite(dt) and dt > 0):
            raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
        if not isinstance(gains, Gains) or gains.order < 3:
            raise InputError("GPI gains must be a Gains object of order >= 3 (see gpi_gains)")
        _check_gains(gains, gains.order, model.n, dt)
        self.model = model
        self.gains = gains
        self.integrals = gains.order - 2
        self.dt = float(dt)
        self.theta = _check_theta(model, theta)
        self.bumpless = bool(bumpless)
        self.function = gpi_function(model, self.integrals)
        self.transfer = gpi_transfer_function(model, self.integrals)
        self.reset()

    def reset(self):
        """Back to the initial state (before the first sample)."""
        self.state = np.zeros(self.function.size1_in(0))
        self.v_hat = np.zeros(self.model.n)
        self.du_naive = None
        self._theta_last = None

    def set_theta(self, theta):
        """Parameters used from the next sample on (checked; bumpless if enabled)."""
        self.theta = _check_theta(self.model, theta)

    def _call(self, y, ref, theta, u_ext):
        n, m = self.model.n, self.model.n_inputs
        y = _vector("y", y, n)
        R = _ref(ref, n)
        th = self.theta if theta is None else _check_theta(self.model, theta)
        ue = np.zeros(m) if u_ext is None else _vector("u_ext", u_ext, m)
        k = self.gains.k
        xi, du = self.state, None
        last = self._theta_last
        if self.bumpless and last is not None and not np.array_equal(last, th):
            xi, du, ok = self.transfer(xi, y, R[0], R[1], R[2], ue, last, th, k, self.dt)
            if int(ok) != 1:  # pragma: no cover - inputs were checked above
                raise InputError("non-finite input to the controller; no force computed")
            du = np.array(du).ravel()
        out = self.function(xi, y, R[0], R[1], R[2], ue, th, k, self.dt)
        if int(out[4]) != 1:  # pragma: no cover - inputs were checked above
            raise InputError("non-finite input to the controller; no force computed")
        return out, th, du

    def force(self, y, ref, theta=None, u_ext=None) -> np.ndarray:
        """The force :meth:`update` would return, without changing the state."""
        return np.array(self._call(y, ref, theta, u_ext)[0][0]).ravel()

    def update(self, y, ref, theta=None, u_ext=None) -> np.ndarray:
        """One sample: measured positions in, force to hold until the next sample out.

        Parameters
        ----------
        y : array_like (n,)
            Measured positions, m.
        ref : array_like (>=3, n)
            Reference and its first two derivatives at this sample
            (m, m/s, m/s^2), e.g. ``Reference.evaluate(t)``.
        theta : array_like (p,), optional
            Parameters for this sample (default the controller's).
        u_ext : array_like (m,), optional
            Known additive force (N), applied with ``u`` and included in the
            velocity reconstruction.

        Returns
        -------
        numpy.ndarray (m,)
            Force in N, including ``u_ext``.

        Raises
        ------
        InputError
            Wrong length, NaN/Inf, or non-positive masses in theta; the state
            is left unchanged.
        """
        out, th, du = self._call(y, ref, theta, u_ext)
        self.state = np.array(out[1]).ravel()
        self.v_hat = np.array(out[2]).ravel()
        if du is not None:
            self.du_naive = du
        self._theta_last = th
        return np.array(out[0]).ravel()


class FlatnessController:
    """Flatness-based tracking controller with measured velocities (eqs. (4)-(5)).

    The reference case for the GPI controller: it needs ``y'``.

    Parameters
    ----------
    model : Model
    gains : Gains
        Second-order gains (:func:`flat_gains`).
    theta : array_like (p,)
    dt : float, optional
        Sample time, s, only to check the gains against it.
    """

    def __init__(self, model: Model, gains: Gains, theta, dt: float | None = None):
        _check_gains(gains, 2, model.n, dt)
        self.model = model
        self.gains = gains
        self.theta = _check_theta(model, theta)
        self.function = flat_function(model)

    def update(self, y, dy, ref, theta=None) -> np.ndarray:
        """Force in N from positions ``y`` (m), velocities ``dy`` (m/s) and the
        reference ``ref`` (>=3, n); raises InputError on bad input."""
        n = self.model.n
        y, dy = _vector("y", y, n), _vector("dy", dy, n)
        R = _ref(ref, n)
        th = self.theta if theta is None else _check_theta(self.model, theta)
        u, ok = self.function(y, dy, R[0], R[1], R[2], th, self.gains.k)
        if int(ok) != 1:  # pragma: no cover - inputs were checked above
            raise InputError("non-finite input to the controller; no force computed")
        return np.array(u).ravel()


def closed_loop_poles(model: Model, theta_plant, theta_control, gains: Gains) -> np.ndarray:
    """Poles of the continuous-time GPI closed loop (plant with ``theta_plant``,
    controller with ``theta_control``), rad/s.

    The closed loop has the plant state ``[x, x']`` and the controller's
    ``int u``, ``int y`` and the ``q - 1`` further integrals of ``y`` (the
    integrals of ``e`` move with those of ``y`` for a constant reference):
    ``(3 + q) n`` poles.  The quantity ``M x' + C x + K int x - B int u`` is
    constant along every trajectory (it is the plant equation integrated
    once), whatever the controller: it gives ``n`` poles at 0 that no
    feedback moves and that do not show in the tracking error.  They are
    removed: the ``(2 + q) n`` poles returned are the ones that matter, and
    with ``theta_control = theta_plant`` they are the requested ``gains.poles``.

    Returns
    -------
    numpy.ndarray ((2 + q) n,), complex
        Sorted by real part, largest first (the first one decides stability).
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
