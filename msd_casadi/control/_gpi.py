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
adaptive-like switch of :mod:`msd_casadi.control`) and the velocity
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

import casadi as ca
import numpy as np

from ..errors import InputError, is_number
from ..model import Model
from ._common import _FN_CACHE, _check_flat, _check_theta, _finite, _ref, _vector
from ._gains import Gains, _check_gains, _integrals

__all__ = [
    "GPIController",
    "gpi_core_function",
    "gpi_function",
    "gpi_shift_function",
    "gpi_transfer_function",
]


def _layout(n, m, q):
    """Slices of the GPI state: int u (m), int y (n), the q iterated
    integrals of e (n each, innermost last), last y, last e, y(0) (n each),
    started flag (1)."""
    off = [0]
    sizes = [m, n] + [n] * q + [n, n, n, 1]
    for sz in sizes:
        off.append(off[-1] + sz)
    sl = [slice(a, b) for a, b in zip(off[:-1], off[1:])]
    return dict(
        Su=sl[0],
        Sy=sl[1],
        Se=sl[2 : 2 + q],
        y_last=sl[2 + q],
        e_last=sl[3 + q],
        y_init=sl[4 + q],
        started=sl[5 + q],
        size=off[-1],
    )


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

    Parameters
    ----------
    model : Model
        Any topology with a square, invertible ``B``.
    integrals : int, default 1
        ``q``, the number of integrals of the tracking error.

    Returns
    -------
    casadi.Function
        ``msd_gpi_step``, built once per model structure and ``q``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.control import gpi_function
    >>> print(gpi_function(msd.chain(1)))
    msd_gpi_step:(xi[7],y,r,dr,ddr,u_ext,theta[3],k[3],h)->(u,xi_next[7],v_hat,e,status) SXFunction
    """
    q = _integrals(integrals)
    key = ("gpi", q, model.key())
    fn = _FN_CACHE.get(key)
    if fn is not None:
        return fn
    ins, (u, xi_next, v_hat, e) = _gpi_step(model, q)
    ok = _finite(*ins[:7], ca.vec(ins[7]), ins[8])
    m = model.n_inputs
    fn = ca.Function(
        "msd_gpi_step",
        ins,
        [ca.if_else(ok, u, ca.DM.nan(m)), ca.if_else(ok, xi_next, ins[0]), v_hat, e, ok],
        ["xi", "y", "r", "dr", "ddr", "u_ext", "theta", "k", "h"],
        ["u", "xi_next", "v_hat", "e", "status"],
    )
    _FN_CACHE[key] = fn
    return fn


def gpi_core_function(model: Model, integrals: int = 1) -> ca.Function:
    """The GPI step without its input check, for the generated C.

    ``msd_gpi_core(xi, y, r, dr, ddr, u_ext, theta, k, h) -> u, xi_next``:
    the expressions of :func:`gpi_function`'s ``u`` and ``xi_next`` where its
    ``status`` is 1 (the same operations, so the same bits).  The C wrapper
    checks the inputs' finiteness itself (a loop instead of one comparison
    per input in the kernel) and refuses the step when one is not.

    Parameters
    ----------
    model : Model
        Any topology with a square, invertible ``B``.
    integrals : int, default 1
        ``q``, the number of integrals of the tracking error.

    Returns
    -------
    casadi.Function
        ``msd_gpi_core``, built once per model structure and ``q``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.control import gpi_core_function
    >>> print(gpi_core_function(msd.chain(1)))
    msd_gpi_core:(xi[7],y,r,dr,ddr,u_ext,theta[3],k[3],h)->(u,xi_next[7]) SXFunction
    """
    q = _integrals(integrals)
    key = ("gpi_core", q, model.key())
    fn = _FN_CACHE.get(key)
    if fn is None:
        ins, (u, xi_next, _, _) = _gpi_step(model, q)
        fn = ca.Function(
            "msd_gpi_core",
            ins,
            [u, xi_next],
            ["xi", "y", "r", "dr", "ddr", "u_ext", "theta", "k", "h"],
            ["u", "xi_next"],
        )
        _FN_CACHE[key] = fn
    return fn


def _gpi_step(model: Model, q: int):
    """Inputs ``[xi, y, r, dr, ddr, u_ext, theta, k, h]`` and the step's
    ``(u, xi_next, v_hat, e)`` before the input check (:func:`gpi_function`)."""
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
    return [xi, y, r, dr, ddr, u_ext, th, k, h], (u, xi_next, v_hat, e)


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

    Parameters
    ----------
    model : Model
        Any topology with a square, invertible ``B``.
    integrals : int, default 1
        ``q``, the number of integrals of the tracking error.

    Returns
    -------
    casadi.Function
        ``msd_gpi_transfer``, built once per model structure and ``q``.
    """
    q = _integrals(integrals)
    key = ("gpi_transfer", q, model.key())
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
    xi_new, du, shift = _shift(model, q, xi, u_old, u_new, th_new, k)
    ok = ok_old * ok_new * _finite(shift)
    fn = ca.Function(
        "msd_gpi_transfer",
        [xi, y, r, dr, ddr, u_ext, th_old, th_new, k, h],
        [ca.if_else(ok, xi_new, xi), du, ok],
        ["xi", "y", "r", "dr", "ddr", "u_ext", "theta_old", "theta_new", "k", "h"],
        ["xi_new", "du_naive", "status"],
    )
    _FN_CACHE[key] = fn
    return fn


def gpi_shift_function(model: Model, integrals: int = 1) -> ca.Function:
    """The state shift of the bumpless transfer, for the generated C.

    ``msd_gpi_shift(xi, u_old, u_new, theta_new, k) -> xi_new, status``: the
    expressions of :func:`gpi_transfer_function` after its two steps, with the
    forces of the old and new parameters as inputs (the C computes them with
    :func:`gpi_core_function`); ``status`` is 1 when the shift is finite.  With
    finite inputs, ``xi_new`` equals the transfer's, bit for bit.

    Parameters
    ----------
    model : Model
        Any topology with a square, invertible ``B``.
    integrals : int, default 1
        ``q``, the number of integrals of the tracking error.

    Returns
    -------
    casadi.Function
        ``msd_gpi_shift``, built once per model structure and ``q``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.control import gpi_shift_function
    >>> print(gpi_shift_function(msd.chain(1)))
    msd_gpi_shift:(xi[7],u_old,u_new,theta_new[3],k[3])->(xi_new[7],status) SXFunction
    """
    q = _integrals(integrals)
    key = ("gpi_shift", q, model.key())
    fn = _FN_CACHE.get(key)
    if fn is None:
        _check_flat(model)
        n, m, p = model.n, model.n_inputs, model.n_params
        xi = ca.SX.sym("xi", _layout(n, m, q)["size"])
        u_old, u_new = ca.SX.sym("u_old", m), ca.SX.sym("u_new", m)
        th_new, k = ca.SX.sym("theta_new", p), ca.SX.sym("k", q + 2, n)
        xi_new, _, shift = _shift(model, q, xi, u_old, u_new, th_new, k)
        fn = ca.Function(
            "msd_gpi_shift",
            [xi, u_old, u_new, th_new, k],
            [xi_new, _finite(shift)],
            ["xi", "u_old", "u_new", "theta_new", "k"],
            ["xi_new", "status"],
        )
        _FN_CACHE[key] = fn
    return fn


def _shift(model, q, xi, u_old, u_new, th_new, k):
    """``xi`` with its innermost error integral shifted so that ``th_new``
    gives ``u_old`` (see :func:`gpi_transfer_function`); also ``du`` and the shift."""
    L = _layout(model.n, model.n_inputs, q)
    M_new = ca.substitute(model.M, model.theta, th_new)
    du = u_new - u_old
    shift = ca.solve(M_new, ca.mtimes(ca.DM(model.B), du)) / k[0, :].T
    inner = L["Se"][-1]
    xi_new = ca.vertcat(xi[: inner.start], xi[inner] + shift, xi[inner.stop :])
    return xi_new, du, shift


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
        if not (is_number(dt) and dt > 0):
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
        """Set the parameters used from the next sample on (bumpless if enabled).

        Parameters
        ----------
        theta : array_like (p,)
            New parameters, SI units.

        Raises
        ------
        InputError
            Wrong length, NaN/Inf or non-positive masses; nothing changes.
        """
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
        """The force :meth:`update` would return, without changing the state.

        Parameters
        ----------
        y : array_like (n,)
            Measured positions, m.
        ref : array_like (>=3, n)
            Reference and its first two derivatives at this sample.
        theta : array_like (p,), optional
            Parameters for this sample (default the controller's).
        u_ext : array_like (m,), optional
            Known additive force, N.

        Returns
        -------
        numpy.ndarray (m,)
            Force in N, including ``u_ext``.
        """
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
