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
not finite (or a window cut to less than half its length) is not taken: the
window keeps its algebraic estimate (``WindowResult.source`` says which).  A
step's estimate is reported even when it is not physical (a damper below 0:
status ``implausible``, as for the algebraic estimate); the prefilter of the
next window is then made physical (every parameter's absolute value).  Taking
the algebraic estimate instead would throw away the better one: on the hard
family at T = 0.2 s most windows have a negative damper estimate, because
the bound on the dampers is 530 %.

All of it is built once per model from CasADi expressions:
:meth:`IVFunctions.prefilter` (the discretisation), ``fine`` (per sample),
``block`` (per block) and ``solve`` (once per window).  The last three and the
prefilter are programs of small kernels (:mod:`._ivbuild`, :mod:`._ivprog`),
which the generated C runs from tables (``codegen --method efficient``): the
same operations, so the double C gives these numbers bit for bit.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import InputError
from ..model import Model
from ._batch import live_block_function
from ._ivbuild import TAYLOR_TERMS, build_kernels, build_programs

__all__ = [
    "IVFunctions",
    "EfficientStage",
    "iv_functions",
    "squarings",
    "decimation",
    "efficient_covariance",
]

#: Smallest conditioning figure (smallest over largest |R_ii| of the QR of
#: the equilibrated IV matrix) for which a step is taken.
IV_MIN_RCOND = 1e-10

#: A step may raise the prefiltered output error by this many times p times
#: its variance per block before the safeguard shortens it.
SAFEGUARD_TOL = 3.0

#: Largest ``||A H||_1`` of the prefilter model the discretisation serves
#: (the scaling and squaring covers any; this bounds 2^s, and a model this
#: fast for the block rate is not one the blocks can follow).
MAX_STEP_NORM = 1e4

_CACHE: dict = {}

#: k! for k = 0 .. TAYLOR_TERMS + 2: the series' coefficients (a workspace table).
FACTORIALS = [float(math.factorial(k)) for k in range(TAYLOR_TERMS + 3)]


def squarings(rho: float) -> int:
    """Halvings of the step before the exponential's series is summed.

    Parameters
    ----------
    rho : float
        1-norm of the prefilter model's state matrix times the step.

    Returns
    -------
    int
        The smallest s >= 0 with ``rho / 2^s <= 1/2``: the series'
        :data:`TAYLOR_TERMS` terms then leave a remainder below
        ``0.5^17 / 17! = 2e-20``, and s doublings give the step.
    """
    s = 0
    while rho / 2**s > 0.5:
        s += 1
    return s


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

    Two rates: the auxiliary model's zero-state response to the forces runs at
    every sample (first-order hold, step ``h``), and the positions and that
    response are averaged over blocks of ``D`` samples; the prefilter banks,
    the instruments and the IV normal equations run once per block (step
    ``H = D h``) on the averages.  Averaging commutes with the (linear,
    time-invariant) model, so the identity holds for the averages as it does
    for the samples; ``D = 1`` is the method at full rate.

    Parameters
    ----------
    model : Model
        A linear model (no nonlinear elements), one sensor kind (y, v or a) on
        every carriage.
    D : int, default 1
        Samples per block (the decimation).

    Attributes
    ----------
    groups : list of numpy.ndarray
        The distinct force patterns ``dM_j``, ``dC_j``, ``dK_j`` (n x n): one
        prefilter bank is driven by ``D y`` (and one by ``D x_hat``) per
        pattern.
    n_state, n_fine, n_par : int
        Lengths of the block-rate state, the sample-rate state and the packed
        prefilter (:meth:`prefilter`).
    fine_init, fine : casadi.Function
        ``fine_init(y0, u0, P) -> Sf`` at a window's first sample and
        ``fine(Sf, y, u, P) -> Sf`` at the next ones.
    block_init, block : casadi.Function
        ``block_init(Sf, P) -> (S, Sf)`` at the window's first complete
        block, ``block(S, Sf, P) -> (S, Sf)`` at the next ones.
    macro : casadi.Function
        ``macro(X, Y, U, P) -> X``: ``D`` samples (``Y`` n D, ``U`` m D,
        sample-major) and their block, ``X = [S; Sf]``.
    solve : casadi.Function
        ``solve(S, Sf, P, theta_hat) -> (theta, z_next, rcond, rcond_h, J_hat,
        curv, slope)`` (with ``cov`` also ``z0, G, V``).
    kernels, ws, programs : dict, Workspace, dict
        The kernels, the workspace and the programs the Functions are
        composed from (:func:`._ivbuild.build_programs`).

    Raises
    ------
    InputError
        A nonlinear model, or mixed sensor kinds, offsets or unmeasured carriages.
    """

    def __init__(self, model: Model, D: int = 1, cov: bool = False):
        if not model.is_linear:
            raise InputError(
                "method='efficient' supports linear models; this one has nonlinear elements "
                "(use method='equation-error')"
            )
        kinds = set(model.sensors)
        if len(kinds) > 1 or not kinds <= {"y", "v", "a"}:
            raise InputError(
                "method='efficient' needs one sensor kind on every carriage (positions, "
                f"velocities or accelerations, no offsets), not {''.join(model.sensors)!r} "
                "(use method='equation-error')"
            )
        #: the derivative the sensors measure: 0 positions, 1 velocities, 2 accelerations
        self.order = {"y": 0, "v": 1, "a": 2}[model.sensors[0]]
        self.model, self.D, self.cov = model, int(D), bool(cov)
        n, p, m = model.n, model.n_params, model.n_inputs
        d, known = _constant_jacobians(model)
        self.groups: list[np.ndarray] = []
        self._cols = [[self._group(d[a][j]) for a in range(3)] for j in range(p)]
        self._known = [self._group(k) for k in known]
        self._instr = sorted({g for col in self._cols for g in col if g is not None})
        self.n, self.p, self.m = n, p, m
        self.q = p + 2 * n
        self.layout, self.n_state = _layout(
            xy=len(self.groups) * 2 * n,
            xx=len(self._instr) * 2 * n,
            F=4 * n * n,
            yp=n,
            xp=n,
            G=self.q * self.q,
            g=self.q,
            H=4 * n * n,
            h=2 * n,
            RR=self.q * self.q,
            Rr=self.q,
            rr=1,
            **({"V": self.q * self.q} if cov else {}),
        )
        self.fine_layout, self.n_fine = _layout(xu=2 * n, up=m, sy=n, sxu=n)
        self._par_shapes = dict(
            dPhi_h=(2 * n, 2 * n),
            L0_h=(2 * n, n),
            L1_h=(2 * n, n),
            dPhi=(2 * n, 2 * n),
            L0=(2 * n, n),
            L1=(2 * n, n),
            A21=(n, n),
            A22=(n, n),
            Minv=(n, n),
            zbar=(2 * n, 1),
            E=(2 * n, 2 * n),
            **({"Psinv": (2 * n, 2 * n), "wts": (n, 1)} if cov else {}),
        )
        self.n_par = sum(r * c for r, c in self._par_shapes.values())
        self.par_offset, k = {}, 0
        for name, (r, c) in self._par_shapes.items():
            self.par_offset[name] = k
            k += r * c
        self._prefilters: dict = {}
        self._build_fine()
        self.kernels = build_kernels(self)
        self.ws, self.programs = build_programs(self)
        self._build_steps()

    def _group(self, D) -> int | None:
        if not np.any(D):
            return None
        for i, g in enumerate(self.groups):
            if np.array_equal(g, D):
                return i
        self.groups.append(np.array(D, dtype=float))
        return len(self.groups) - 1

    # -- the packed prefilter --------------------------------------------------
    def _unpack_par(self, P) -> dict:
        out, k = {}, 0
        for name, (r, c) in self._par_shapes.items():
            out[name] = ca.reshape(P[k : k + r * c], r, c)
            k += r * c
        return out

    def prefilter(self, theta, h: float, zc, wts=None) -> np.ndarray:
        """The packed prefilter of the model ``theta`` at sample time ``h``.

        Parameters
        ----------
        theta : array_like (p,)
            The prefilter model (physical: positive masses).
        h : float
            Sample time, s.
        zc : array_like (2n,)
            The auxiliary model's state at the window's first sample.
        wts : array_like (n,), optional
            With ``cov``: the variance of each channel's equation error at a
            block (``sigma_i^2 / D`` for white position noise).

        Returns
        -------
        numpy.ndarray (n_par,)
            At the sample rate ``dPhi_h = e^(A h) - I`` (the delta form: at
            fast sampling ``e^(A h)`` is I plus a small part, which a float
            ``e^(A h)`` would round away) and the first-order-hold
            input matrices ``L0_h``, ``L1_h``; the same at the block rate
            ``H = D h``; the acceleration's ``A21 = -M^-1 K``,
            ``A22 = -M^-1 C`` and ``M^-1``; ``zbar = Psi zc`` with ``Psi``
            the mean of ``Phi_h^i``, i < D (the block average of the free
            response); ``E``, which carries a fitted ``Psi z`` to the state at
            the window's last sample.  Packed in that order.

        Raises
        ------
        InputError
            The model's dynamics are too fast for the block rate
            (``||A H||_1`` over :data:`MAX_STEP_NORM`).
        """
        out = self.kernels["model"](theta, h)
        rho, rho_H = float(out[5]), float(out[6])
        if not rho_H <= MAX_STEP_NORM:
            raise InputError(
                f"the prefilter model's fastest dynamics are too fast for the block rate "
                f"(||A H|| = {rho_H:.3g} > {MAX_STEP_NORM:g})"
            )
        key = (squarings(rho), squarings(rho_H))
        fn = self._prefilters.get(key)
        if fn is None:
            ins = {"theta": ["th0"], "h": ["h"], "zc": ["zc"]}
            if self.cov:
                ins["wts"] = ["wts"]
            fn = self._prefilters[key] = self.programs["prefilter"].function(
                f"msd_iv_prefilter_{key[0]}_{key[1]}",
                ins,
                {"P": ["P"]},
                regs={"s_h": key[0], "s_H": key[1]},
                constants={"fact": FACTORIALS},
            )
        args = (theta, h, zc) + ((np.zeros(self.n) if wts is None else wts,) if self.cov else ())
        return np.array(fn(*args)).ravel()

    def _measured(self, X, pr, u=None):
        """What the sensors see of state(s) ``X`` (2n x k) of the prefilter model
        (with ``u`` the forces at the sample, for the accelerations'
        feedthrough): positions, velocities or accelerations."""
        n = self.n
        if self.order == 0:
            return X[:n, :]
        if self.order == 1:
            return X[n:, :]
        acc = ca.mtimes(pr["A21"], X[:n, :]) + ca.mtimes(pr["A22"], X[n:, :])
        if u is not None:
            acc = acc + ca.mtimes(pr["Minv"], ca.mtimes(ca.DM(self.model.B), u))
        return acc

    def _build_fine(self):
        n, m = self.n, self.m
        B = ca.DM(self.model.B)
        Sf = ca.SX.sym("Sf", self.n_fine)
        P = ca.SX.sym("P", self.n_par)
        y, u = ca.SX.sym("y", n), ca.SX.sym("u", m)
        pr = self._unpack_par(P)
        self.fine_init = ca.Function(
            "msd_iv_fine_init",
            [y, u, P],
            [ca.vertcat(ca.SX.zeros(2 * n), u, y, self._measured(ca.SX.zeros(2 * n), pr, u))],
            ["y", "u", "P"],
            ["Sf"],
        )
        f = {k: Sf[v] for k, v in self.fine_layout.items()}
        xu = (
            ca.mtimes(pr["dPhi_h"], f["xu"])
            + ca.mtimes(pr["L0_h"], ca.mtimes(B, f["up"]))
            + ca.mtimes(pr["L1_h"], ca.mtimes(B, u))
        )
        xu = f["xu"] + xu  # the delta form: the state plus its (small) increment
        Sf_next = ca.vertcat(xu, u, f["sy"] + y, f["sxu"] + self._measured(xu, pr, u))
        self.fine = ca.Function(
            "msd_iv_fine", [Sf, y, u, P], [Sf_next], ["Sf", "y", "u", "P"], ["Sf_next"]
        )

    def _build_steps(self):
        """``block_init``, ``block``, ``macro`` and ``solve`` from the programs."""
        n, m, p, D, N = self.n, self.m, self.p, self.D, 2 * self.n
        progs = self.programs
        self.block_init = progs["block_init"].function(
            "msd_iv_block_init", {"Sf": ["Sf"], "P": ["P"]}, {"S": ["S"], "Sf_next": ["Sf"]}
        )
        self.block = progs["block"].function(
            "msd_iv_block",
            {"S": ["S"], "Sf": ["Sf"], "P": ["P"]},
            {"S_next": ["S"], "Sf_next": ["Sf"]},
        )
        outs = {
            "theta": [("out", 0, p)],
            "z_next": [("out", p, N)],
            "rcond": [("out", p + N, 1)],
            "rcond_h": [("out", p + N + 1, 1)],
            "J_hat": [("out", p + N + 2, 1)],
            "curv": [("out", p + N + 3, 1)],
            "slope": [("out", p + N + 4, 1)],
        }
        if self.cov:  # the initial state, and the matrices of the covariance
            lay = self.layout
            outs.update(
                z0=[("out", p + N + 5, N)],
                G=[("S", lay["G"].start, self.q * self.q)],
                V=[("S", lay["V"].start, self.q * self.q)],
            )
        self.solve = progs["solve"].function(
            "msd_iv_solve",
            {"S": ["S"], "Sf": ["Sf"], "P": ["P"], "theta_hat": ["th0"]},
            outs,
        )
        X = ca.SX.sym("X", self.n_state + self.n_fine)
        Yc, Uc = ca.SX.sym("Y", n * D), ca.SX.sym("U", m * D)
        P = ca.SX.sym("P", self.n_par)
        Sfk = X[self.n_state :]
        for i in range(D):
            Sfk = self.fine(Sfk, Yc[i * n : (i + 1) * n], Uc[i * m : (i + 1) * m], P)
        S_next, Sf_next = self.block(X[: self.n_state], Sfk, P)
        self.macro = ca.Function(
            "msd_iv_macro",
            [X, Yc, Uc, P],
            [ca.vertcat(S_next, Sf_next)],
            ["X", "Y", "U", "P"],
            ["X_next"],
        )


def _layout(**sizes):
    """Slices of consecutive named parts, and the total length."""
    out, k = {}, 0
    for name, size in sizes.items():
        out[name] = slice(k, k + size)
        k += size
    return out, k


def iv_functions(model: Model, D: int = 1, cov: bool = False) -> IVFunctions:
    """The :class:`IVFunctions` of a model, built once per model key and ``D``.

    Parameters
    ----------
    model : Model
        A linear model with one sensor kind on every carriage.
    D : int, default 1
        Samples per block.
    cov : bool, default False
        The variant that also accumulates the covariance's matrices
        (:func:`efficient_covariance`).

    Returns
    -------
    IVFunctions
        Shared by every estimator of the same model and decimation.
    """
    key = (model.key(), int(D), bool(cov))
    fn = _CACHE.get(key)
    if fn is None:
        fn = _CACHE[key] = IVFunctions(model, D, cov)
    return fn


def decimation(window_steps: int, dt: float, setting: int = 0) -> int:
    """The samples per block of the efficient method.

    Parameters
    ----------
    window_steps : int
        Steps per window, W.
    dt : float
        Sample time, s.
    setting : int, default 0
        The settings' ``decimation`` (0: automatic).

    Returns
    -------
    int
        ``setting`` if given, else the largest divisor D of W with
        ``D dt <= 1 ms`` (blocks at 1 kHz or faster; 1 at 1 kHz and below).

    Raises
    ------
    InputError
        A ``setting`` that does not divide W.
    """
    if setting:
        if window_steps % setting:
            raise InputError(
                f"decimation {setting} does not divide the window's {window_steps} steps"
            )
        return int(setting)
    best = 1
    for D in range(1, window_steps + 1):
        if D * dt > 1e-3 * (1 + 1e-9):
            break
        if window_steps % D == 0:
            best = D
    return best


class EfficientStage:
    """The IV step of every window, fed the samples the window runner sees.

    Parameters
    ----------
    model : Model
        The estimator's model.
    dt : float
        Sample time, s.
    D : int, default 1
        Samples per block (:func:`decimation`).
    jit : bool, default False
        Compile the block Function of long records just in time.
    W : int, optional
        Steps per window: a window cut to fewer than ``W / 2`` steps (by a
        gap, a restart or the record's end) takes no step.
    wts : array_like (n,), optional
        The covariance variant (:func:`efficient_covariance`) with these
        block variances.

    Attributes
    ----------
    mode : {None, "warmup", "step"}
        What the current window does: nothing (no estimate held at its
        start), fit the auxiliary model's state, or take an IV step.
    steps_taken : int
        Windows whose estimate is an IV step.
    """

    def __init__(self, model: Model, dt: float, D: int = 1, jit: bool = False, W=None, wts=None):
        self.fn = iv_functions(model, D, cov=wts is not None)
        self.wts = wts
        self.model, self.dt, self.D = model, float(dt), int(D)
        self.jit = jit
        self.mode: str | None = None
        self.zc: np.ndarray | None = None
        self.S = self.Sf = self.P = None
        self.count = 0  # samples in the block being filled
        self.blocks = 0  # complete blocks in the window
        self.min_blocks = 1 if W is None else max(1, (W // 2) // self.D)
        self.steps_taken = 0
        self.shortened = 0  # steps the safeguard shortened
        self.alpha = 1.0
        self.theta_hat = self.theta_iv = None
        self.last: dict = {}  # the last step's safeguard figures
        self._macro = None
        self._calls = None

    def begin(self, y, u, held, continuous: bool, zc=None):
        """Start a window at the sample ``(y, u)``; ``held`` the estimate held
        then (None: nothing), ``continuous`` whether the window starts where
        the last one ended (the carried state is forgotten otherwise); ``zc``
        the auxiliary model's state to start from instead of the carried one."""
        if zc is not None:
            self.zc = np.asarray(zc, dtype=float)
        elif not continuous:
            self.zc = None
        self.mode, self.S = None, None
        theta = None if held is None else _prefilter_model(self.model, held)
        if theta is None:
            self.zc = None
            return
        self.theta_hat = theta
        zc = np.zeros(2 * self.model.n) if self.zc is None else self.zc
        try:
            self.P = self.fn.prefilter(theta, self.dt, zc, self.wts)
        except InputError:
            self.zc = None
            return
        self.mode = "warmup" if self.zc is None else "step"
        self.Sf = np.array(self.fn.fine_init(y, u, self.P)).ravel()
        self.count, self.blocks = 1, 0
        if self.count == self.D:
            self._end_block()

    def _end_block(self):
        if self.blocks == 0:
            S, Sf = self.fn.block_init(self.Sf, self.P)
            self.S, self.Sf = np.array(S).ravel(), np.array(Sf).ravel()
        else:
            if self._calls is None:
                self._calls = _StreamCalls(self.fn)
            self.S, self.Sf = self._calls.block(self.S, self.Sf, self.P)
        self.blocks += 1
        self.count = 0

    def _sample(self, y, u):
        if self._calls is None:
            self._calls = _StreamCalls(self.fn)
        self.Sf = self._calls.fine(self.Sf, y, u, self.P)
        self.count += 1
        if self.count == self.D:
            self._end_block()

    def feed(self, Y, U):
        """The window's next samples ``Y`` (K, n), ``U`` (K, m)."""
        if self.mode is None:
            return
        K, D, i = Y.shape[0], self.D, 0
        while i < K and (self.count != 0 or self.blocks == 0 or K - i < 2 * D):
            self._sample(Y[i], U[i])
            i += 1
        nb = (K - i) // D
        if nb:
            if self._macro is None:
                self._macro = live_block_function(self.fn.macro, 128, self.jit, "msd_iv")
            B = self._macro.size_in(1)[1]
            X = np.concatenate([self.S, self.Sf])
            for a in range(0, nb, B):
                k = min(B, nb - a)
                Yb, Ub = np.zeros((B, D * Y.shape[1])), np.zeros((B, D * U.shape[1]))
                rows = slice(i + a * D, i + (a + k) * D)
                Yb[:k], Ub[:k] = Y[rows].reshape(k, -1), U[rows].reshape(k, -1)
                live = np.zeros(B)
                live[:k] = 1.0
                X = np.array(self._macro(X, Yb.T, Ub.T, self.P, live)).ravel()
            self.S, self.Sf = X[: self.fn.n_state], X[self.fn.n_state :]
            self.blocks += nb
            i += nb * D
        for j in range(i, K):
            self._sample(Y[j], U[j])

    def close(self) -> np.ndarray | None:
        """End the window: the IV step's estimate when one is taken (else
        None), and the auxiliary model's state carried to the next window
        (when the window ends where a block starts, as a full window does)."""
        if self.mode is None or self.S is None:
            self.mode, self.zc = None, None
            return None
        out = [np.array(v).ravel() for v in self.fn.solve(self.S, self.Sf, self.P, self.theta_hat)]
        theta, z_next, rc, rch, J0, curv, slope = out[:7]
        ok_z = rch[0] > IV_MIN_RCOND and np.isfinite(z_next).all()
        ok_z = ok_z and self.count == (1 if self.D > 1 else 0)
        self.zc = z_next if ok_z else None
        mode, self.mode = self.mode, None
        if mode != "step" or self.blocks < self.min_blocks:
            return None
        if not (rc[0] > IV_MIN_RCOND and np.isfinite(theta).all()):
            return None
        self.steps_taken += 1
        self.theta_iv = theta  # the step before the safeguard
        # the safeguard: the step must not raise the prefiltered output error beyond
        # what noise explains (about p times its variance per block); else the
        # step is shortened to the minimum of that error along it
        tol = SAFEGUARD_TOL * self.fn.p * J0[0] / max(self.blocks * self.fn.n, 1)
        self.last = dict(J_hat=J0[0], curv=curv[0], slope=slope[0], tol=tol)
        self.alpha = 1.0
        if curv[0] + 2 * slope[0] > tol and curv[0] > 0:
            self.alpha = float(np.clip(-slope[0] / curv[0], 0.0, 1.0))
            self.shortened += 1
        return self.theta_hat + self.alpha * (theta - self.theta_hat)


def efficient_covariance(model: Model, dt: float, D: int, theta, y, u, sigma_y) -> np.ndarray:
    """First-order covariance of one window's IV step of ``method="efficient"``.

    The step's estimate is ``[theta; c] = G^-1 g``; with white position noise
    the equation error at a block is, at the fixed point, the block average
    of that noise (variance ``sigma_i^2 / D`` on channel i, independent
    between blocks), so ``cov = G^-1 (sum_k Zf_k^T Sigma Zf_k) G^-T``, the
    instrumental-variable estimator's own covariance.  The window is run
    twice through the same Functions as the estimator (a warm-up that fits
    the auxiliary model's initial state, then the step), with ``theta`` as
    the prefilter, i.e. at the fixed point.  Force noise is not included
    (it reaches the equation error through the model's low-pass).

    Parameters
    ----------
    model : Model
        A linear model with one sensor kind on every carriage.
    dt : float
        Sample time, s.
    D : int
        Samples per block.
    theta : array_like (p,)
        The window's estimate.
    y, u : numpy.ndarray
        The window's samples, (N, n) and (N, m).
    sigma_y : array_like (n,)
        Std of the position noise per channel, m.

    Returns
    -------
    numpy.ndarray (p, p)
        The covariance of the parameters.

    Raises
    ------
    InputError
        The window is too short for a block, or the model too fast for it.
    """
    wts = np.asarray(sigma_y, dtype=float) ** 2 / D
    st = EfficientStage(model, dt, D, wts=wts)
    z0 = None
    for _ in range(2):  # the warm-up, then the step from its initial state
        st.begin(y[0], u[0], theta, continuous=False, zc=z0)
        if st.mode is None:
            raise InputError("the prefilter model is not usable: no covariance")
        st.feed(y[1:], u[1:])
        if st.S is None:
            raise InputError(f"the window is shorter than one block of {D} samples")
        out = [np.array(v) for v in st.fn.solve(st.S, st.Sf, st.P, st.theta_hat)]
        z0 = out[7].ravel()
    q = st.fn.q
    G, V = (out[k].reshape(q, q, order="F") for k in (8, 9))
    Gi = np.linalg.solve(G, np.eye(G.shape[0]))
    cov = Gi @ V @ Gi.T
    p = model.n_params
    return 0.5 * (cov[:p, :p] + cov[:p, :p].T)


class _StreamCalls:
    """``fine`` and ``block`` through CasADi's buffer interface: numpy arrays
    in and out without conversion (what one streaming sample costs)."""

    def __init__(self, fn: IVFunctions):
        n, m = fn.n, fn.m
        self.Sf, self.y, self.u = np.zeros(fn.n_fine), np.zeros(n), np.zeros(m)
        self.P, self.S = np.zeros(fn.n_par), np.zeros(fn.n_state)
        self._P_src = None
        self.Sf_out, self.S_out, self.Sf_out2 = (
            np.zeros(fn.n_fine),
            np.zeros(fn.n_state),
            np.zeros(fn.n_fine),
        )
        self._fine = self._bind(fn.fine, [self.Sf, self.y, self.u, self.P], [self.Sf_out])
        self._block = self._bind(fn.block, [self.S, self.Sf, self.P], [self.S_out, self.Sf_out2])

    @staticmethod
    def _bind(f, args, res):
        buf, run = f.buffer()
        for i, a in enumerate(args):
            buf.set_arg(i, memoryview(a))
        for i, r in enumerate(res):
            buf.set_res(i, memoryview(r))
        return buf, run

    def _par(self, P):
        """The window's prefilter into the buffer once (the stage makes a new
        array at each window's start and never changes it in place)."""
        if P is not self._P_src:
            self.P[:], self._P_src = P, P

    def fine(self, Sf, y, u, P):
        self._par(P)
        self.Sf[:], self.y[:], self.u[:] = Sf, y, u
        self._fine[1]()
        return self.Sf_out.copy()

    def block(self, S, Sf, P):
        self._par(P)
        self.S[:], self.Sf[:] = S, Sf
        self._block[1]()
        return self.S_out.copy(), self.Sf_out2.copy()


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
