"""The efficient on-line method: refined instrumental variables, window to window.

``method="efficient"`` (:class:`~msd_casadi.identification.EstimatorSettings`)
runs the algebraic estimator as it is and, beside it, one step of the
simplified refined instrumental variable method (SRIVC, the continuous-time
family of Young and Garnier) per window, with the estimated model's own
inverse dynamics as the prefilter (``benchmarks/README.md``, "Issue 11
research", for the study behind it; DESIGN.md §3).

For the model ``P(theta) x = M x'' + C x' + K x = B u`` and a prefilter model
``theta_hat`` (the estimate held when the window starts), every parameter's
regressor column is the response of the prefilter model to the force
``dP/dtheta_j y``::

    phi_j = P_hat^-1 [dM_j y'' + dC_j y' + dK_j y]
          = acc(dM_j y) + vel(dC_j y) + pos(dK_j y)

where ``acc``, ``vel`` and ``pos`` are the acceleration, velocity and
position of ``P_hat`` driven by that force.  So ``sum_j theta_j phi_j =
P_hat^-1 P y``, which is ``y`` itself when ``theta = theta_hat``: the equation
error is then the position noise, white, which is what makes the estimate
efficient (its fixed point is the output-error estimate).  The identity

    sum_j theta_j phi_j(y) - F c = P_hat^-1 (B u - P_0 y)

holds at the samples exactly: the forces are taken linear between samples
(first-order hold) and the prefilter is discretised exactly (the matrix
exponential's series to the precision of a double), ``P_0`` is the known part
of the model, and ``F`` (n x 2n) is the prefilter model's free response from
the 2n unit initial states: the window's unknown initial state is 2n nuisance
coefficients ``c``, whatever ``theta_hat``, so a window can start anywhere.
The instruments are the same columns with ``y`` replaced by the auxiliary
model's output ``x_hat`` (the prefilter model driven by ``u`` from the state
carried from the previous window), and ``F`` itself::

    G = sum_k Z_k^T R_k,   g = sum_k Z_k^T r_k,   G [theta; c] = g

with ``R = [phi(y), -F]``, ``Z = [phi(x_hat), F]`` and ``r`` the right-hand
side.  Every window also fits the auxiliary model's initial state by least
squares (``H = sum F^T F``, ``h = sum F^T (y - x_u)``) and carries it,
propagated, to the next window's start.

Window by window: the first window with an estimate held at its start is a
warm-up (the auxiliary model's state is fitted, the window reports the
algebraic estimate); from the next one on, each window's estimate is one IV
step from the estimate held at its start.  A step that is not conditioned,
not finite or not physical is not taken: the window keeps its algebraic
estimate (``WindowResult.source`` says which).

All of it is CasADi SX, built once per model: :meth:`IVFunctions.prefilter`
(the discretisation), ``init`` and ``step`` (per sample, fixed cost) and
``solve`` (once per window).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import InputError
from ..model import Model
from ._batch import live_block_function
from ._runner import outside_bounds

__all__ = ["IVFunctions", "EfficientStage", "iv_functions", "taylor_terms"]

#: Smallest conditioning figure (smallest over largest |R_ii| of the QR of
#: the equilibrated IV matrix) for which a step is taken.
IV_MIN_RCOND = 1e-10

#: Largest ``||A h||_1`` of the prefilter model the discretisation serves.
MAX_STEP_NORM = 4.0

_CACHE: dict = {}


def taylor_terms(rho: float) -> int:
    """Terms of the exponential's series for ``||A h||_1 = rho``.

    Parameters
    ----------
    rho : float
        1-norm of the prefilter model's state matrix times the sample time.

    Returns
    -------
    int
        The smallest multiple of 4 (at least 8) with ``rho^(N+1) / (N+1)!``
        below 1e-17 (the remainder of the series, relative).
    """
    N = 8
    while rho ** (N + 1) / math.factorial(N + 1) > 1e-17:
        N += 4
    return N


def _constant_jacobians(model: Model):
    """``dM/dtheta_j``, ``dC/dtheta_j``, ``dK/dtheta_j`` (p lists of n x n)
    and the known parts ``M(0)``, ``C(0)``, ``K(0)``, all numeric."""
    n, p, th = model.n, model.n_params, model.theta
    mats = (model.M, model.C, model.K)
    jac = ca.Function("msd_iv_jac", [th], [ca.jacobian(ca.vec(m), th) for m in mats])
    zero = ca.Function("msd_iv_known", [th], list(mats))
    J = [np.array(j) for j in jac(np.zeros(p))]
    d = [[J[a][:, j].reshape(n, n, order="F") for j in range(p)] for a in range(3)]
    known = [np.array(m) for m in zero(np.zeros(p))]
    return d, known


class IVFunctions:
    """The CasADi Functions of the efficient method for one linear model.

    Parameters
    ----------
    model : Model
        A linear model (no nonlinear elements), positions on every carriage.

    Attributes
    ----------
    groups : list of numpy.ndarray
        The distinct force patterns ``D`` (n x n): one prefilter bank is
        driven by ``D y`` (and one by ``D x_hat``) per pattern.
    n_state : int
        Length of the per-window state vector.
    n_par : int
        Length of the packed prefilter vector (:meth:`prefilter`).
    init, step, solve : casadi.Function
        ``init(y0, u0, P) -> S``, ``step(S, y, u, P) -> S``,
        ``solve(S) -> (theta, z_next, rcond, rcond_h)``.

    Raises
    ------
    InputError
        A nonlinear model, or one with carriages not measured by position.
    """

    def __init__(self, model: Model):
        if not model.is_linear:
            raise InputError(
                "method='efficient' supports linear models; this one has nonlinear elements "
                "(use method='equation-error')"
            )
        if model.sensed:
            raise InputError(
                "method='efficient' needs positions on every carriage (use "
                "method='equation-error' for velocities or accelerations)"
            )
        self.model = model
        n, p, m = model.n, model.n_params, model.n_inputs
        d, known = _constant_jacobians(model)
        self.groups: list[np.ndarray] = []
        self._cols = [[self._group(d[a][j]) for a in range(3)] for j in range(p)]
        self._known = [self._group(k) for k in known]
        self._instr = sorted({g for col in self._cols for g in col if g is not None})
        self.n, self.p, self.m = n, p, m
        self.q = p + 2 * n
        sizes = dict(
            xy=len(self.groups) * 2 * n,
            xx=len(self._instr) * 2 * n,
            xu=2 * n,
            F=4 * n * n,
            yp=n,
            up=m,
            xp=n,
            G=self.q * self.q,
            g=self.q,
            H=4 * n * n,
            h=2 * n,
        )
        self.layout, k = {}, 0
        for name, size in sizes.items():
            self.layout[name] = slice(k, k + size)
            k += size
        self.n_state = k
        self.n_par = 4 * n * n + 4 * n * n + 3 * n * n + 2 * n  # Phi, L0, L1, A21/A22/Minv, zc
        self._prefilters: dict = {}
        self._build()

    def _group(self, D) -> int | None:
        if not np.any(D):
            return None
        for i, g in enumerate(self.groups):
            if np.array_equal(g, D):
                return i
        self.groups.append(np.array(D, dtype=float))
        return len(self.groups) - 1

    # -- the packed prefilter --------------------------------------------------
    def _unpack_par(self, P):
        n = self.n
        sizes = [(2 * n, 2 * n), (2 * n, n), (2 * n, n), (n, n), (n, n), (n, n), (2 * n, 1)]
        out, k = [], 0
        for r, c in sizes:
            out.append(ca.reshape(P[k : k + r * c], r, c))
            k += r * c
        return out  # Phi, L0, L1, A21, A22, Minv, zc

    def prefilter(self, theta, h: float, zc) -> np.ndarray:
        """The packed prefilter of the model ``theta`` at sample time ``h``.

        Parameters
        ----------
        theta : array_like (p,)
            The prefilter model (physical: positive masses).
        h : float
            Sample time, s.
        zc : array_like (2n,)
            The auxiliary model's state at the window's start.

        Returns
        -------
        numpy.ndarray (n_par,)
            ``Phi = e^(A h)``, the first-order-hold input matrices ``L0``,
            ``L1``, the acceleration's ``A21 = -M^-1 K``, ``A22 = -M^-1 C``,
            ``M^-1``, and ``zc``, packed.

        Raises
        ------
        InputError
            The model's dynamics are too fast for the sample time
            (``||A h||_1`` over :data:`MAX_STEP_NORM`).
        """
        A = self.model.state_space(theta)[0]
        rho = float(np.abs(A).sum(axis=0).max() * h)
        if not rho <= MAX_STEP_NORM:
            raise InputError(
                f"the prefilter model's fastest dynamics are too fast for the sample time "
                f"(||A h|| = {rho:.3g} > {MAX_STEP_NORM:g})"
            )
        N = taylor_terms(rho)
        fn = self._prefilters.get(N)
        if fn is None:
            fn = self._prefilters[N] = self._prefilter_function(N)
        return np.array(fn(theta, h, zc)).ravel()

    def _prefilter_function(self, N: int) -> ca.Function:
        model, n = self.model, self.n
        th, h = model.theta, ca.SX.sym("h")
        zc = ca.SX.sym("zc", 2 * n)
        M, C, K = model.M, model.C, model.K
        if ca.is_equal(M, ca.diag(ca.diag(M)), 2) or M.sparsity().is_diag():
            Minv = ca.diag(1.0 / ca.diag(M))
        else:
            Minv = ca.inv(M)
        A21, A22 = -ca.mtimes(Minv, K), -ca.mtimes(Minv, C)
        A = ca.vertcat(ca.horzcat(ca.SX.zeros(n, n), ca.SX.eye(n)), ca.horzcat(A21, A22))
        Bf = ca.vertcat(ca.SX.zeros(n, n), Minv)
        Ah = A * h
        Pk = ca.SX.eye(2 * n)
        Phi, S1, S2 = (
            ca.SX.zeros(2 * n, 2 * n),
            ca.SX.zeros(2 * n, 2 * n),
            ca.SX.zeros(2 * n, 2 * n),
        )
        for k in range(N + 1):
            Phi += Pk / math.factorial(k)
            S1 += Pk / math.factorial(k + 1)
            S2 += Pk / math.factorial(k + 2)
            Pk = ca.mtimes(Pk, Ah)
        Gam = h * ca.mtimes(S1, Bf)  # int_0^h e^(A s) ds B
        Lam = h * ca.mtimes(S2, Bf)  # int_0^h e^(A s) (h - s) / h ds B
        parts = [Phi, Gam - Lam, Lam, A21, A22, Minv, zc]
        P = ca.vertcat(*[ca.vec(x) for x in parts])
        return ca.Function(f"msd_iv_prefilter{N}", [th, h, zc], [P], ["theta", "h", "zc"], ["P"])

    # -- per sample ----------------------------------------------------------------
    def _columns(self, xy, xx, fy, fx, A21, A22, Minv):
        """The regressor (n x p), the instruments (n x p) and the known part (n,)
        at a sample, from the banks' states and their forces."""
        n = self.n

        def out(xi, f, order):
            z, v = xi[:n], xi[n:]
            return [z, v, ca.mtimes(Minv, f) + ca.mtimes(A21, z) + ca.mtimes(A22, v)][order]

        order_of = (2, 1, 0)  # M: acceleration, C: velocity, K: position
        R, Z = [], []
        for col in self._cols:
            r, z = ca.SX.zeros(n), ca.SX.zeros(n)
            for a, g in enumerate(col):
                if g is not None:
                    r += out(xy[g], fy[g], order_of[a])
                    z += out(xx[g], fx[g], order_of[a])
            R.append(r)
            Z.append(z)
        known = ca.SX.zeros(n)
        for a, g in enumerate(self._known):
            if g is not None:
                known += out(xy[g], fy[g], order_of[a])
        return ca.horzcat(*R), ca.horzcat(*Z), known

    def _split(self, S):
        n, lay = self.n, self.layout
        xy = ca.reshape(S[lay["xy"]], 2 * n, len(self.groups))
        xx = ca.reshape(S[lay["xx"]], 2 * n, max(len(self._instr), 0))
        parts = {k: S[lay[k]] for k in ("xu", "yp", "up", "xp", "g", "h")}
        parts["F"] = ca.reshape(S[lay["F"]], 2 * n, 2 * n)
        parts["G"] = ca.reshape(S[lay["G"]], self.q, self.q)
        parts["H"] = ca.reshape(S[lay["H"]], 2 * n, 2 * n)
        parts["xy"] = [xy[:, g] for g in range(len(self.groups))]
        xx_of = {g: xx[:, i] for i, g in enumerate(self._instr)}
        parts["xx"] = [xx_of.get(g, ca.SX.zeros(2 * n)) for g in range(len(self.groups))]
        return parts

    def _pack(self, s) -> ca.SX:
        xx = [s["xx"][g] for g in self._instr]
        vals = dict(
            xy=ca.vertcat(*s["xy"]),
            xx=ca.vertcat(*xx) if xx else ca.SX.zeros(0),
            xu=s["xu"],
            F=ca.vec(s["F"]),
            yp=s["yp"],
            up=s["up"],
            xp=s["xp"],
            G=ca.vec(s["G"]),
            g=s["g"],
            H=ca.vec(s["H"]),
            h=s["h"],
        )
        return ca.vertcat(*[vals[k] for k in self.layout])

    def _accumulate(self, s, y, xh, Minv, A21, A22):
        n = self.n
        fy = [ca.mtimes(ca.DM(D), y) for D in self.groups]
        fx = [ca.mtimes(ca.DM(D), xh) for D in self.groups]
        R, Z, known = self._columns(s["xy"], s["xx"], fy, fx, A21, A22, Minv)
        Fp = s["F"][:n, :]
        xu = s["xu"][:n]
        Rf, Zf = ca.horzcat(R, -Fp), ca.horzcat(Z, Fp)
        s["G"] = s["G"] + ca.mtimes(Zf.T, Rf)
        s["g"] = s["g"] + ca.mtimes(Zf.T, xu - known)
        s["H"] = s["H"] + ca.mtimes(Fp.T, Fp)
        s["h"] = s["h"] + ca.mtimes(Fp.T, y - xu)

    def _build(self):
        n, m = self.n, self.m
        B = ca.DM(self.model.B)
        S = ca.SX.sym("S", self.n_state)
        P = ca.SX.sym("P", self.n_par)
        y, u = ca.SX.sym("y", n), ca.SX.sym("u", m)
        Phi, L0, L1, A21, A22, Minv, zc = self._unpack_par(P)

        # init: the window's first sample, every bank at rest, F = I
        s = self._split(ca.SX.zeros(self.n_state))
        s["F"] = ca.SX.eye(2 * n)
        s["yp"], s["up"], s["xp"] = y, u, zc[:n]
        self._accumulate(s, y, zc[:n], Minv, A21, A22)
        self.init = ca.Function("msd_iv_init", [y, u, P], [self._pack(s)], ["y", "u", "P"], ["S"])

        # step: the next sample
        s = self._split(S)

        def adv(xi, f0, f1):
            return ca.mtimes(Phi, xi) + ca.mtimes(L0, f0) + ca.mtimes(L1, f1)

        s["xu"] = adv(s["xu"], ca.mtimes(B, s["up"]), ca.mtimes(B, u))
        s["F"] = ca.mtimes(Phi, s["F"])
        xh = (s["xu"] + ca.mtimes(s["F"], zc))[:n]
        s["xy"] = [
            adv(s["xy"][g], ca.mtimes(ca.DM(D), s["yp"]), ca.mtimes(ca.DM(D), y))
            for g, D in enumerate(self.groups)
        ]
        s["xx"] = [
            adv(s["xx"][g], ca.mtimes(ca.DM(D), s["xp"]), ca.mtimes(ca.DM(D), xh))
            if g in self._instr
            else s["xx"][g]
            for g, D in enumerate(self.groups)
        ]
        s["yp"], s["up"], s["xp"] = y, u, xh
        self._accumulate(s, y, xh, Minv, A21, A22)
        self.step = ca.Function(
            "msd_iv_step", [S, y, u, P], [self._pack(s)], ["S", "y", "u", "P"], ["S_next"]
        )
        self.solve = self._solve_function()

    def _solve_function(self) -> ca.Function:
        p = self.p
        S = ca.SX.sym("S", self.n_state)
        s = self._split(S)
        w, rc = _qr_solve(s["G"], s["g"])
        z, rch = _qr_solve(s["H"], s["h"])
        z_next = ca.mtimes(s["F"], z) + s["xu"]
        return ca.Function(
            "msd_iv_solve",
            [S],
            [w[:p], z_next, rc, rch],
            ["S"],
            ["theta", "z_next", "rcond", "rcond_h"],
        )


def _qr_solve(G, g):
    """``G x = g`` by the QR factorisation of the Jacobi-equilibrated ``G``
    (``D = sqrt|diag G|``); also the conditioning figure ``min |R_ii| /
    max |R_ii|`` (0 when a diagonal is 0)."""
    q = G.shape[0]
    dg = ca.sqrt(ca.fabs(ca.diag(G)))
    d = ca.if_else(dg > 0, dg, 1.0)
    Gs = G / ca.mtimes(d, d.T)
    Q, R = ca.qr(Gs)
    c = ca.mtimes(Q.T, g / d)
    x = [None] * q
    for i in reversed(range(q)):
        acc = c[i]
        for j in range(i + 1, q):
            acc -= R[i, j] * x[j]
        x[i] = acc / R[i, i]
    diag = ca.fabs(ca.diag(R))
    rc = ca.mmin(diag) / ca.fmax(ca.mmax(diag), 1e-300)
    return ca.vertcat(*x) / d, rc


def iv_functions(model: Model) -> IVFunctions:
    """The :class:`IVFunctions` of a model, built once per model key.

    Parameters
    ----------
    model : Model
        A linear model with positions on every carriage.

    Returns
    -------
    IVFunctions
        Shared by every estimator of the same model.
    """
    key = model.key()
    fn = _CACHE.get(key)
    if fn is None:
        fn = _CACHE[key] = IVFunctions(model)
    return fn


class EfficientStage:
    """The IV step of every window, fed the samples the window runner sees.

    Parameters
    ----------
    model : Model
        The estimator's model.
    dt : float
        Sample time, s.
    bounds : tuple
        ``(lower, strict)`` of :func:`parameter_bounds`: a step outside them
        is not taken.

    Attributes
    ----------
    mode : {None, "warmup", "step"}
        What the current window does: nothing (no estimate held at its
        start), fit the auxiliary model's state, or take an IV step.
    steps_taken : int
        Windows whose estimate is an IV step.
    """

    def __init__(self, model: Model, dt: float, bounds, jit: bool = False):
        self.fn = iv_functions(model)
        self.model, self.dt = model, float(dt)
        self.lower, self.strict = bounds
        self.jit = jit
        self.mode: str | None = None
        self.zc: np.ndarray | None = None
        self.S: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.steps_taken = 0
        self._block = None

    def begin(self, y, u, held, continuous: bool):
        """Start a window at the sample ``(y, u)``; ``held`` the estimate held
        then (None: nothing), ``continuous`` whether the window starts where
        the last one ended (the carried state is forgotten otherwise)."""
        if not continuous:
            self.zc = None
        self.mode, self.S = None, None
        theta = None if held is None else _prefilter_model(self.model, held)
        if theta is None:
            self.zc = None
            return
        zc = np.zeros(2 * self.model.n) if self.zc is None else self.zc
        try:
            self.P = self.fn.prefilter(theta, self.dt, zc)
        except InputError:
            self.zc = None
            return
        self.mode = "warmup" if self.zc is None else "step"
        self.S = np.array(self.fn.init(y, u, self.P)).ravel()

    def feed(self, Y, U):
        """The window's next samples ``Y`` (K, n), ``U`` (K, m)."""
        if self.mode is None:
            return
        K = Y.shape[0]
        if K == 1:
            self.S = np.array(self.fn.step(self.S, Y[0], U[0], self.P)).ravel()
            return
        if self._block is None:
            self._block = live_block_function(self.fn.step, 1024, self.jit, "msd_iv")
        B = self._block.size_in(1)[1]
        for a in range(0, K, B):
            k = min(B, K - a)
            Yb, Ub = np.zeros((B, Y.shape[1])), np.zeros((B, U.shape[1]))
            Yb[:k], Ub[:k] = Y[a : a + k], U[a : a + k]
            live = np.zeros(B)
            live[:k] = 1.0
            self.S = np.array(self._block(self.S, Yb.T, Ub.T, self.P, live)).ravel()

    def close(self) -> np.ndarray | None:
        """End the window: the IV step's estimate when one is taken (else
        None), and the auxiliary model's state carried to the next window."""
        if self.mode is None:
            return None
        theta, z_next, rc, rch = (np.array(v).ravel() for v in self.fn.solve(self.S))
        ok_z = bool(rch[0] > IV_MIN_RCOND and np.isfinite(z_next).all())
        self.zc = z_next if ok_z else None
        mode, self.mode = self.mode, None
        if mode != "step" or not (rc[0] > IV_MIN_RCOND and np.isfinite(theta).all()):
            return None
        if self.lower is not None and outside_bounds(theta[None, :], self.lower, self.strict)[0]:
            return None
        self.steps_taken += 1
        return theta


def _prefilter_model(model: Model, theta) -> np.ndarray | None:
    """The prefilter model from an estimate: every parameter made non-negative
    (a stable model: M, C, K positive semi-definite); None when it is not
    finite or a mass matrix is singular."""
    th = np.abs(np.asarray(theta, dtype=float))
    if not np.isfinite(th).all():
        return None
    M = model.matrices(th)[0]
    if np.linalg.cond(M) > 1e12:
        return None
    return th
