"""Flatness: the differential parametrisation and the flatness controller
(measured velocities, the reference case)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError
from ..model import Model
from ._common import _FN_CACHE, _check_flat, _check_theta, _finite, _ref, _vector
from ._gains import Gains, _check_gains

__all__ = ["Flatness", "FlatnessController", "flat_function"]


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
        u = ca.mtimes(
            ca.DM(self.Binv),
            ca.mtimes(model.M, ddy) + ca.mtimes(model.C, dy) + ca.mtimes(model.K, y),
        )
        self.reverse = ca.Function(
            "msd_flat_reverse",
            [th, y, dy, ddy],
            [ca.vertcat(y, dy), u],
            ["theta", "y", "dy", "ddy"],
            ["x", "u"],
        )
        x, uu = ca.SX.sym("x", 2 * n), ca.SX.sym("u", model.n_inputs)
        acc = ca.solve(
            model.M,
            ca.mtimes(ca.DM(model.B), uu) - ca.mtimes(model.C, x[n:]) - ca.mtimes(model.K, x[:n]),
        )
        self.forward = ca.Function(
            "msd_flat_forward",
            [th, x, uu],
            [x[:n], x[n:], acc],
            ["theta", "x", "u"],
            ["y", "dy", "ddy"],
        )

    def inputs(self, theta, Y) -> np.ndarray:
        """Inputs along a flat-output trajectory.

        Parameters
        ----------
        theta : array_like (p,)
            Parameters of the model, SI units.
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
            raise InputError(
                f"Y must be (>=3, N, {self.model.n}) (derivatives 0..2), got shape {Y.shape}"
            )
        N = Y.shape[1]
        f = self.reverse.map(N)
        _, u = f(th, Y[0].T, Y[1].T, Y[2].T)
        return np.array(u).T

    def states(self, Y) -> np.ndarray:
        """States ``[y, y']`` from flat outputs and derivatives.

        Parameters
        ----------
        Y : array_like (>=2, N, n) or (>=2, n)
            Flat outputs and their derivatives (rows 0 and 1 are used) along
            a trajectory of N instants, or at one instant (e.g.
            ``Reference.evaluate(0.0)``).

        Returns
        -------
        numpy.ndarray (N, 2n) or (2n,)
            Positions (m) and velocities (m/s).
        """
        Y = np.asarray(Y, dtype=float)
        if Y.ndim not in (2, 3) or Y.shape[0] < 2 or Y.shape[-1] != self.model.n:
            raise InputError(f"Y must be (>=2, [N,] {self.model.n}), got shape {Y.shape}")
        return np.concatenate([Y[0], Y[1]], axis=-1)


# -- gains -----------------------------------------------------------------------------


def flat_function(model: Model) -> ca.Function:
    """The flatness controller (measured velocities) as a CasADi Function.

    ``u = B^-1 (M v + C y' + K y)``, ``v = y*'' - k1 (y' - y*') - k0 (y - y*)``
    (eqs. (4)-(5)).  With exact parameters and velocities,
    ``e'' + k1 e' + k0 e = 0`` (the paper's eq. (6)).

    Parameters
    ----------
    model : Model
        Any topology with a square, invertible ``B``.

    Returns
    -------
    casadi.Function
        ``msd_flat_step(y, dy, r, dr, ddr, theta, k) -> u, status``: gains
        ``k`` (2 x n, rows ``k0, k1`` as :attr:`Gains.k`); ``status`` 1 ok,
        0 non-finite input (then ``u`` is NaN).  Built once per model
        structure.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.control import flat_function
    >>> print(flat_function(msd.chain(1)))
    msd_flat_step:(y,dy,r,dr,ddr,theta[3],k[2])->(u,status) SXFunction
    """
    key = ("flat", model.key())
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
    fn = ca.Function(
        "msd_flat_step",
        [y, dy, r, dr, ddr, th, k],
        [ca.if_else(ok, u, ca.DM.nan(model.n_inputs)), ok],
        ["y", "dy", "r", "dr", "ddr", "theta", "k"],
        ["u", "status"],
    )
    _FN_CACHE[key] = fn
    return fn


class FlatnessController:
    """Flatness-based tracking controller with measured velocities (eqs. (4)-(5)).

    The reference case for the GPI controller: it needs ``y'``.

    Parameters
    ----------
    model : Model
        Any topology with a square, invertible ``B``.
    gains : Gains
        Second-order gains (:func:`flat_gains`).
    theta : array_like (p,)
        Parameters the controller uses (changeable per call of
        :meth:`update`).
    dt : float, optional
        Sample time, s, only to check the gains against it.

    Attributes
    ----------
    function : casadi.Function
        ``msd_flat_step`` (see :func:`flat_function`).
    """

    def __init__(self, model: Model, gains: Gains, theta, dt: float | None = None):
        _check_gains(gains, 2, model.n, dt)
        self.model = model
        self.gains = gains
        self.theta = _check_theta(model, theta)
        self.function = flat_function(model)

    def update(self, y, dy, ref, theta=None) -> np.ndarray:
        """Force from measured positions and velocities and the reference.

        Parameters
        ----------
        y : array_like (n,)
            Measured positions, m.
        dy : array_like (n,)
            Measured velocities, m/s.
        ref : array_like (>=3, n)
            Reference and its first two derivatives (m, m/s, m/s^2), e.g.
            ``Reference.evaluate(t)``.
        theta : array_like (p,), optional
            Parameters for this call (default the controller's).

        Returns
        -------
        numpy.ndarray (m,)
            Force, N.

        Raises
        ------
        InputError
            Wrong length, NaN/Inf, or non-positive masses in ``theta``.

        Examples
        --------
        One carriage 10 mm off a zero reference, at rest:

        >>> import numpy as np
        >>> import msd_casadi as msd
        >>> model, theta = msd.chain(1), [1.0, 0.5, 200.0]
        >>> gains = msd.flat_gains(zeta=1.0, omega_n=10.0, n=1)
        >>> ctrl = msd.FlatnessController(model, gains, theta)
        >>> ctrl.update([0.01], [0.0], np.zeros((3, 1))).tolist()  # -k0 m y + k y
        [1.0]
        """
        n = self.model.n
        y, dy = _vector("y", y, n), _vector("dy", dy, n)
        R = _ref(ref, n)
        th = self.theta if theta is None else _check_theta(self.model, theta)
        u, ok = self.function(y, dy, R[0], R[1], R[2], th, self.gains.k)
        if int(ok) != 1:  # pragma: no cover - inputs were checked above
            raise InputError("non-finite input to the controller; no force computed")
        return np.array(u).ravel()
