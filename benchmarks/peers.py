"""Section g of `make bench`: this project's estimator against peer methods.

Same records for every method: the 6-DOF benchmark (``benchmark_record``),
windows T = 0.2 / 0.5 / 2 s (a record of length T; every method estimates from
[0, T] and reports at T), position noise sigma = 0 / 1e-5 / 1e-4 m, noise seeds
1..R (R = 10, or 2 with --quick; sigma = 0 is one deterministic record).  The
noisy records are the prefix of one noise-free 2 s simulation plus
``sigma * default_rng(seed).standard_normal`` (section d checks that this is
bit-identical to ``benchmark_record(duration=T, noise_y=sigma, noise_seed=seed)``).

Figure: relative error of each parameter, RMS over the realisations, then the
max over masses / dampers / springs; and wall time per fit (mean, this process,
2 shared cores: noisy).

Methods
-------
alg    ``AlgebraicEstimator()`` (defaults: nu = 1, filtered chains, exp modulation; no
       window), estimate at T.
refine ``msd_casadi.analysis.refine`` started from ``alg`` (only if the module
       exists).
rls    Recursive least squares on the state-variable-filtered chain equation.
       F(s) = l^3 / (s + l)^3, l = 2 pi 10 rad/s, on every position and force
       (exact first-order-hold discretisation of the filter, zero filter state
       at t = 0); the filter states give y_f, y_f', y_f'' and u_f.  Row i:
           m_i y_f,i'' + c_i y_f,i' + k_i (y_f,i - y_f,i-1) + k_{i+1} (y_f,i - y_f,i+1)
             - sum_{j=0..2} g_ij (l t)^j e^{-l t} = u_f,i
       The g_ij absorb the filter's response to the plant's unknown initial
       state (F(s) (M (s x0 + v0) + C x0) is a combination of t^j e^{-lt}).
       One joint RLS over the 19 parameters + 18 g_ij with all six rows as a
       vector measurement and no forgetting; it is computed in information form
       (R += phi^T phi, r += phi^T u_f, solve at T), which is RLS with an
       uninformative start (P0^-1 = 0), vectorised over the samples.
sindy  PySINDy, linear library (degree 1, no bias) in the state [x, v] and the
       forces, plain least squares (STLSQ threshold 0, alpha 0), with its own
       differentiation: ``SmoothedFiniteDifference`` (Savitzky-Golay, cubic)
       gives v = x' from x and then SINDy differentiates [x, v].  Mapping of
       the v'-rows' coefficients Xi (v_i' = sum_j Xi_ij^x x_j + Xi_ij^v v_j +
       Xi_ij^u u_j) back to the chain: m_i = 1 / Xi_ii^u; c_i = -m_i Xi_ii^v;
       the stiffness matrix estimate K_hat[i, :] = -m_i Xi_i^x, then the 7
       springs by least squares on K_hat's tridiagonal entries
       (K_ii = k_i + k_{i+1}, K_i,i+1 = K_i+1,i = -k_{i+1}).  Two variants:
       the default smoothing window (11 samples) and the window picked from a
       grid (5 .. 801 samples) by the true error, per (T, sigma): "tuned with
       the truth", an optimistic bound on what tuning can give.
oe     ``scipy.optimize.least_squares`` (method "lm", finite-difference
       Jacobian "2-point") on the output error y_sim(theta, x0) - y over the 19
       parameters and the 12 initial states, started at truth * (1 + 0.3 s_j),
       s_j = +-1 drawn once from default_rng(2026) (the same offsets for every
       record).  The simulation is the exact first-order hold of the recorded
       force (``msd_casadi.plant.foh_discretize``), propagated in the modal
       basis of Ad with ``scipy.signal.lfilter`` (vectorised; equal to the
       state-by-state recursion to ~1e-12).  Parameters are scaled to O(1).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # cases.py beside this file

DT = 1e-4
N_DOF = 6
GROUPS = {"m": slice(0, 6), "c": slice(6, 12), "k": slice(12, 19)}
LAMBDA_SVF = 2 * np.pi * 10.0
SINDY_GRID = (5, 11, 21, 41, 81, 161, 321, 801)
OE_OFFSET = 0.30
OE_OFFSET_SEED = 2026


# ---------------------------------------------------------------- helpers
def group_rms(errs):
    """RMS over realisations of each parameter's relative error, max per group."""
    e = np.asarray(errs, dtype=float)
    rms = np.sqrt(np.mean(e**2, axis=0))
    return {g: float(np.max(rms[s])) for g, s in GROUPS.items()}


def chain_matrices(theta, n=N_DOF):
    """M, C, K of the chain (numpy, by hand; same convention as msd.chain): ``cases.py``."""
    from cases import chain_matrices as mats

    return mats(theta, n)


def records(windows, sigmas, seeds):
    """{(T, sigma): [(t, y, u), ...]} and the noise-free base record."""
    import msd_casadi as msd

    base = msd.benchmark_record(duration=max(windows))
    out = {}
    for T in windows:
        NT = int(round(T / DT)) + 1
        t, u, x = base.t[:NT], base.u[:NT], base.x[:NT]
        for sig in sigmas:
            if sig == 0:
                out[(T, sig)] = [(t, x.copy(), u)]
            else:
                out[(T, sig)] = [
                    (t, x + sig * np.random.default_rng(s).standard_normal(x.shape), u)
                    for s in seeds
                ]
    return out, base


# ---------------------------------------------------------------- (0) this project
def alg_fit(t, y, u, **kw):
    import msd_casadi as msd

    est = msd.AlgebraicEstimator(**kw).fit(t, y, u, record_every=max(1, t.size))
    return est.theta_ if est.status_ == "ok" else None


# ---------------------------------------------------------------- (b) RLS + SVF
def svf(w, lam=LAMBDA_SVF, dt=DT):
    """Filter the columns of w (N, c) through 1/(s + lam)^3 in controllable
    form, exact FOH, zero initial state; returns lam^3 * [xi1, xi2, xi3], i.e.
    F w, s F w, s^2 F w (each (N, c))."""
    from msd_casadi.plant import foh_discretize

    A = np.array([[0, 1, 0], [0, 0, 1], [-(lam**3), -3 * lam**2, -3 * lam]], dtype=float)
    B = np.array([[0.0], [0.0], [1.0]])
    Ad, G1, G2 = foh_discretize(A, B, dt)
    B0, B1 = (G1 - G2)[:, 0], G2[:, 0]
    N, c = w.shape
    drive = B0[:, None, None] * w[None, :-1, :] + B1[:, None, None] * w[None, 1:, :]  # (3, N-1, c)
    X = np.zeros((N, 3, c))
    xi = np.zeros((3, c))
    for k in range(N - 1):
        xi = Ad @ xi + drive[:, k, :]
        X[k + 1] = xi
    X *= lam**3
    return X[:, 0, :], X[:, 1, :], X[:, 2, :]


def chain_least_squares(acc, vel, pos, force, extra=None):
    """Least squares of the chain's rows
    ``m_i acc_i + c_i vel_i + k_i (pos_i - pos_i-1) + k_i+1 (pos_i - pos_i+1)
    [+ extra g_i] = force_i`` over the samples (all (N, n); ``extra`` (N, e):
    e regressors of their own per row, e.g. initial-condition terms), solved
    with Jacobi scaling; returns the 3 n + 1 chain parameters."""
    N, n = acc.shape
    p = 3 * n + 1
    e = 0 if extra is None else extra.shape[1]
    P = p + e * n
    R = np.zeros((P, P))
    r = np.zeros(P)
    for i in range(n):
        phi = np.zeros((N, P))
        phi[:, i] = acc[:, i]
        phi[:, n + i] = vel[:, i]
        phi[:, 2 * n + i] = pos[:, i] - (pos[:, i - 1] if i > 0 else 0.0)
        phi[:, 2 * n + i + 1] = pos[:, i] - (pos[:, i + 1] if i + 1 < n else 0.0)
        if e:
            phi[:, p + e * i : p + e * (i + 1)] = extra
        R += phi.T @ phi
        r += phi.T @ force[:, i]
    d = np.sqrt(np.diag(R))
    th = np.linalg.solve(R / np.outer(d, d), r / d) / d
    return th[:p]


def rls_svf_fit(t, y, u, lam=LAMBDA_SVF):
    """RLS + SVF on one record (its sample time from t; any n-DOF chain)."""
    n = y.shape[1]
    Y = svf(np.hstack([y, u]), lam, float(t[1] - t[0]))
    yf, dyf, ddyf = (Z[:, :n] for Z in Y)
    uf = Y[0][:, n:]
    tt = t - t[0]
    ic = np.stack([(lam * tt) ** j * np.exp(-lam * tt) for j in range(3)], axis=1)  # (N, 3)
    return chain_least_squares(ddyf, dyf, yf, uf, extra=-ic)


# ---------------------------------------------------------------- (a) PySINDy
def sindy_fit(t, y, u, window_length=11):
    import warnings

    import pysindy as ps

    n = y.shape[1]
    wl = int(window_length) | 1  # odd
    if wl >= t.size:
        return None

    def diff():
        return ps.SmoothedFiniteDifference(smoother_kws={"window_length": wl, "polyorder": 3})

    v = diff()._differentiate(y, t)
    X = np.hstack([y, v])
    model = ps.SINDy(
        optimizer=ps.STLSQ(threshold=0.0, alpha=0.0),
        feature_library=ps.PolynomialLibrary(degree=1, include_bias=False),
        differentiation_method=diff(),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(X, t=t, u=u)
    Xi = model.coefficients()  # (2n, 2n + n): features x1..xn, v1..vn, u1..un (degree 1)
    rows = Xi[n:]  # the v' equations
    Xx, Xv, Xu = rows[:, :n], rows[:, n : 2 * n], rows[:, 2 * n :]
    m = 1.0 / np.diag(Xu)
    c = -m * np.diag(Xv)
    Khat = -m[:, None] * Xx
    # springs from the tridiagonal entries of Khat
    Arows, rhs = [], []
    for i in range(n):
        row = np.zeros(n + 1)
        row[i] = row[i + 1] = 1.0
        Arows.append(row)
        rhs.append(Khat[i, i])
        if i + 1 < n:
            for val in (Khat[i, i + 1], Khat[i + 1, i]):
                row = np.zeros(n + 1)
                row[i + 1] = -1.0
                Arows.append(row)
                rhs.append(val)
    k = np.linalg.lstsq(np.array(Arows), np.array(rhs), rcond=None)[0]
    return np.concatenate([m, c, k])


# ---------------------------------------------------------------- (c) output error
class FOHSim:
    """Exact FOH simulation of the chain for a recorded force, in the modal
    basis of Ad (scipy.signal.lfilter per mode)."""

    def __init__(self, t, u):
        self.t, self.u, self.dt = t, u, float(t[1] - t[0])

    def __call__(self, theta, x0):
        from scipy.signal import lfilter

        from msd_casadi.plant import foh_discretize

        n = N_DOF
        M, C, K = chain_matrices(theta)
        Mi = 1.0 / np.diag(M)
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-Mi[:, None] * K, -Mi[:, None] * C]])
        B = np.vstack([np.zeros((n, n)), np.diag(Mi)])
        Ad, G1, G2 = foh_discretize(A, B, self.dt)
        drive = self.u[:-1] @ (G1 - G2).T + self.u[1:] @ G2.T  # (N-1, 2n)
        lam, V = np.linalg.eig(Ad)
        # one mode of each complex-conjugate pair (the chain is underdamped;
        # a real mode, if any, is counted once)
        keep = np.where(lam.imag > 0)[0]
        real = np.where(lam.imag == 0)[0]
        Vi = np.linalg.inv(V)
        N = self.u.shape[0]
        seq = np.empty((N, 2 * n), dtype=complex)
        seq[0] = Vi @ x0  # eta_0, then the modal drive
        seq[1:] = drive @ Vi.T
        x = np.zeros((N, n))
        for j, f in [(j, 2.0) for j in keep] + [(j, 1.0) for j in real]:
            eta = lfilter([1.0], [1.0, -lam[j]], seq[:, j])  # eta_k = lam eta_(k-1) + d_(k-1)
            x += f * np.outer(eta.real, V[:n, j].real) - f * np.outer(eta.imag, V[:n, j].imag)
        return x


def oe_fit(t, y, u, theta_start, x0_start, theta_scale, x0_scale, exact_jacobian=False):
    """scipy's LM output-error fit; returns (theta, nfev, njev).  ``exact_jacobian``: the
    Jacobian is refine's own (``OutputErrorModel.sensitivities``, CasADi AD through the
    augmented matrix exponential: exact), passed as ``jac=``; otherwise scipy's 2-point
    finite differences (31 extra simulations per Jacobian).  The residual is FOHSim's
    either way (it equals refine's simulation to ~3e-11 relative and is 3.5x faster)."""
    from scipy.optimize import least_squares

    sim = FOHSim(t, u)
    p = theta_start.size
    jac = "2-point"
    if exact_jacobian:
        import msd_casadi as msd
        from msd_casadi.analysis import OutputErrorModel

        oe = OutputErrorModel(msd.chain(y.shape[1]), t, u)
        scale = np.concatenate([theta_scale, x0_scale]) / 1e-5

        def jac(z):
            th, x0 = unpack(z)
            S = oe.sensitivities(th, x0)[1]  # d y_hat / d [theta, x0], (N, n, p + 2n)
            return S.reshape(-1, z.size) * scale[None, :]

    def unpack(z):
        return z[:p] * theta_scale, z[p:] * x0_scale

    def res(z):
        th, x0 = unpack(z)
        if np.any(th[:N_DOF] <= 0):
            return np.full(y.size, 1e3)
        return ((sim(th, x0) - y) / 1e-5).ravel()

    z0 = np.concatenate([theta_start / theta_scale, x0_start / x0_scale])
    sol = least_squares(
        res,
        z0,
        method="lm",
        jac=jac,
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200 * z0.size,
    )
    return unpack(sol.x)[0], sol.nfev, (sol.njev if exact_jacobian else None)


def oe_start(truth, x0):
    s = np.random.default_rng(OE_OFFSET_SEED).choice([-1.0, 1.0], truth.size + x0.size)
    return truth * (1 + OE_OFFSET * s[: truth.size]), x0 * (1 + OE_OFFSET * s[truth.size :])


# ---------------------------------------------------------------- (d) batch SRIVC (issue 11)
class ModalFilter:
    """Exact first-order-hold filter through ``m x'' + c x' + K x = w`` (m, c: vectors, the
    diagonals of M and C), zero state at the first sample, in the modal basis of the
    continuous system.  All modes underdamped: one of each conjugate pair is propagated
    (``scipy.signal.lfilter``), the real part doubled.  Signals are channel-major, (n, N, S):
    n carriages, N samples, S simulations (so that every product is one matrix product)."""

    def __init__(self, m, c, K, dt):
        n = m.size
        self.n, self.dt, self.m, self.c, self.K = n, dt, m, c, K
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, :n] = -K / m[:, None]
        A[n:, n:] = -np.diag(c / m)
        lam, V = np.linalg.eig(A)
        keep = lam.imag >= 0  # one of each conjugate pair (weight 2), real modes (weight 1)
        Vi = np.linalg.inv(V)
        self.nm = int(keep.sum())
        self.lam = lam[keep]
        self.V = V[:, keep] * np.where(lam[keep].imag > 0, 2.0, 1.0)[None, :]
        self.Bm = Vi[keep][:, n:] / m[None, :]  # modal input (modes x n forces)
        self.Vi0 = Vi[keep]  # modal coordinates of an initial state
        self.ed = np.exp(self.lam * dt)
        em1 = np.expm1(self.lam * dt)
        self.g1 = em1 / self.lam
        self.g2 = (em1 - self.lam * dt) / (self.lam**2 * dt)

    def run(self, W, acc=False, eta0=None):
        """W (n, N, S): the forces of S simulations -> positions, velocities (n, N, S)
        [, accelerations]; ``eta0`` (modes, S): modal initial states (default zero)."""
        from scipy.signal import lfilter

        n, N, S = W.shape
        d = (self.Bm @ W.reshape(n, N * S)).reshape(self.nm, N, S)  # modal forces
        # eta_k = ed eta_k-1 + g1 d_k-1 + g2 (d_k - d_k-1) from eta_0 (zero, or eta0): one
        # lfilter per mode, its initial condition cancelling the g2 d_0 it would add at k = 0
        eta = np.empty((self.nm, N, S), dtype=complex)
        for r in range(self.nm):
            zi = -self.g2[r] * d[r, :1] + (0.0 if eta0 is None else eta0[r][None, :])
            b = [self.g2[r], self.g1[r] - self.g2[r]]
            eta[r] = lfilter(b, [1.0, -self.ed[r]], d[r], axis=0, zi=zi)[0]
        eta = eta.reshape(self.nm, N * S)
        z = (self.V.real @ eta.real - self.V.imag @ eta.imag).reshape(2 * n, N, S)
        pos, vel = z[:n], z[n:]
        if not acc:
            return pos, vel
        Kx = (self.K @ pos.reshape(n, N * S)).reshape(n, N, S)
        return pos, vel, (W - self.c[:, None, None] * vel - Kx) / self.m[:, None, None]

    def free(self, N):
        """Positions of the free responses from the 2n unit initial states (n, N, 2n)."""
        pw = self.ed[:, None] ** np.arange(N)[None, :]  # (modes, N)
        F = np.einsum("xr,rk,rl->xkl", self.V[: self.n], pw, self.Vi0, optimize=True)
        return F.real


def spring_drive(sig, j):
    """``dK/dk_j x`` for x = sig (n, N): spring j (0-based; 0 and n are the ground springs)
    joins carriages j-1 and j."""
    n, N = sig.shape
    d = sig[j] if j < n else 0.0
    d = d - (sig[j - 1] if j > 0 else 0.0)  # x_j - x_{j-1}
    out = np.zeros((n, N))
    if j < n:
        out[j] = d
    if j > 0:
        out[j - 1] = -d
    return out


def _chain_filter(theta, n, dt):
    M, C, K = chain_matrices(theta, n)
    return ModalFilter(np.diag(M), np.diag(C), K, dt)


def aux_output(theta, u, dt, y=None, z0=None):
    """The auxiliary model (the chain at ``theta`` driven by u; signals (n, N)): its filter,
    the zero-state response xu, the free responses F (n, N, 2n), the output
    ``x_hat = xu + F z0`` with the initial state z0 (given, or least squares on y), z0."""
    n, N = u.shape
    f = _chain_filter(theta, n, dt)
    xu = f.run(u[:, :, None])[0][..., 0]
    F = f.free(N)
    if z0 is None:
        z0 = np.linalg.lstsq(F.reshape(-1, 2 * n), (y - xu).ravel(), rcond=None)[0]
    return f, xu, F, xu + F @ z0, z0


def mimo_columns(f, sig):
    """The filtered regressor ``P_hat^-1 [dP/dtheta_j sig]`` of every parameter j (sig
    (n, N)), as (n, N, p): a mass's column is the acceleration of the filter model driven by
    sig_i at carriage i, a damper's its velocity, a spring's the positions driven by
    ``dK/dk_j sig``."""
    n, N = sig.shape
    W = np.zeros((n, N, 2 * n + 1))
    for i in range(n):
        W[i, :, i] = sig[i]
    for j in range(n + 1):
        W[:, :, n + j] = spring_drive(sig, j)
    pos, vel, acc = f.run(W, acc=True)
    return np.concatenate([acc[..., :n], vel[..., :n], pos[..., n:]], axis=2)


def _scaled_solve(G, g):
    d = np.sqrt(np.abs(np.diag(G)))
    d[d == 0] = 1.0
    return np.linalg.solve(G / np.outer(d, d), g / d) / d


def sriv_step(theta, y, u, dt, z0=None):
    """One MIMO SRIVC iteration on a window (y, u: (N, n)) with the prefilter and the
    auxiliary model of ``theta``: ``(theta_new, z0_new, cov)``.  ``cov`` is the IV covariance
    estimate of theta_new, ``sigma^2 [Z^T Z]^-1`` (theta block; the 2n initial-state columns
    are nuisance), sigma^2 from the equation error, which is the position noise at the fixed
    point.  ``z0``: the auxiliary model's initial state (default its least squares on y)."""
    n = y.shape[1]
    p, P = 3 * n + 1, 5 * n + 1
    y, u = y.T, u.T  # channel-major (n, N)
    f, xu, F, xh, z0 = aux_output(theta, u, dt, y, z0)
    Phi = np.concatenate([mimo_columns(f, y), -F], axis=2).reshape(-1, P)
    Z = np.concatenate([mimo_columns(f, xh), F], axis=2).reshape(-1, P)
    w = _scaled_solve(Z.T @ Phi, Z.T @ xu.ravel())
    e = Phi @ w - xu.ravel()
    var = float(e @ e) / max(e.size - P, 1)
    ZZ = Z.T @ Z
    d = np.sqrt(np.diag(ZZ))
    cov = var * (np.linalg.inv(ZZ / np.outer(d, d)) / np.outer(d, d))[:p, :p]
    return w[:p], w[p:], cov


def physical(theta, n):
    """``(theta', fixes)``: the prefilter needs a stable model, so masses and springs are
    made positive (abs) and dampers at least 0.1 % of (local) critical; ``fixes`` counts
    the entries changed."""
    th = np.abs(theta)
    M, _, K = chain_matrices(th, n)
    cmin = 2e-3 * np.sqrt(np.diag(K) * np.diag(M))
    fixes = int(np.sum(theta <= 0) + np.sum(th[n : 2 * n] < cmin))
    th[n : 2 * n] = np.maximum(th[n : 2 * n], cmin)
    return th, fixes


@dataclass
class SrivcResult:
    """What :func:`srivc_fit` returns: the estimate, its IV covariance estimate, the
    iterations used, whether the stopping rule was met, the physical fixes made."""

    theta: np.ndarray
    cov: np.ndarray
    iterations: int
    converged: bool
    fixes: int


def srivc_fit(t, y, u, theta0, max_iter=30, stat_tol=0.01, rtol=1e-10):
    """Batch MIMO SRIVC (simplified refined instrumental variables, continuous time) of the
    n-DOF chain on one window, iterated from ``theta0`` to convergence.

    Each iteration is :func:`sriv_step`: the prefilter is the estimate's own inverse
    dynamics ``P_hat(s)^-1`` (so that the equation error is the white position noise when
    the estimate is the truth), 2n initial-state nuisance columns (the filter model's free
    responses, which span the initial-condition term exactly), instruments from the
    auxiliary model's output.  The stopping rule: the step of every parameter below
    ``stat_tol`` of its IV standard deviation (noisy data: further iterations move the
    estimate by a negligible fraction of its uncertainty) or below ``rtol`` relative
    (noise-free data); else ``max_iter`` iterations, ``converged`` False."""
    n = y.shape[1]
    dt = float(t[1] - t[0])
    th = np.asarray(theta0, dtype=float)
    fixes, converged, it = 0, False, 0
    for it in range(1, max_iter + 1):  # noqa: B007 (it: iterations used)
        start, fx = physical(th, n)
        fixes += fx
        new, _, cov = sriv_step(start, y, u, dt)
        step = np.abs(new - th)
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        th = new
        if np.all(step <= stat_tol * std) or np.all(step <= rtol * np.abs(th)):
            converged = True
            break
    return SrivcResult(th, cov, it, converged, fixes)


# ---------------------------------------------------------------- the section
def _try_refine():
    try:
        from msd_casadi.analysis import refine  # noqa: F401

        return refine
    except Exception:  # module absent or failing to import
        return None


def run_peers(
    windows=(0.2, 0.5, 2.0),
    sigmas=(0.0, 1e-5, 1e-4),
    n_seeds=10,
    log=print,
    methods=("alg", "refine", "rls", "sindy", "sindy_tuned", "oe", "oe_same", "oe_jac"),
    sindy_grid=SINDY_GRID,
    oe_seeds=3,
):
    """... ``oe_seeds``: scipy's output-error fit, by far the slowest peer
    (15 s per fit at 2 s), runs on the first ``oe_seeds`` realisations only;
    it reaches the same accuracy as ``refine`` to two digits there."""
    import msd_casadi as msd

    truth = msd.BENCHMARK_THETA
    seeds = range(1, n_seeds + 1)
    recs, base = records(windows, sigmas, seeds)
    model = msd.chain(N_DOF)
    refine = _try_refine() if "refine" in methods else None
    th_start, x0_start = oe_start(truth, base.x0)
    th_scale = truth.copy()
    x0_scale = np.maximum(np.abs(base.x0), 1e-4)
    out = {}

    def timed(fn, *a, **kw):
        t0 = time.perf_counter()
        r = fn(*a, **kw)
        return r, time.perf_counter() - t0

    alg_fit(*recs[(windows[0], sigmas[0])][0])  # warm up (model construction), not timed
    import scipy.optimize  # noqa: F401 (imported before any timing: 2 s on the first fit)
    import scipy.signal  # noqa: F401

    for T in windows:
        for sig in sigmas:
            rs = recs[(T, sig)]
            case = {}
            ests = {meth: [] for meth in methods}
            times = {meth: [] for meth in methods}
            fails = dict.fromkeys(methods, 0)
            evals = {meth: [] for meth in methods}  # function / Jacobian evaluations per fit
            alg_th = []
            for i_rec, (t, y, u) in enumerate(rs):
                th, w = timed(alg_fit, t, y, u)
                alg_th.append(th)
                if "alg" in methods:
                    times["alg"].append(w)
                    (ests["alg"].append(th / truth - 1) if th is not None else None)
                    fails["alg"] += th is None
                if refine is not None:
                    try:
                        th0 = th if th is not None else truth * 1.1
                        r, w = timed(refine, model, t, y, u, th0, None, sig if sig > 0 else None)
                        ests["refine"].append(np.asarray(r.theta) / truth - 1)
                        times["refine"].append(w)
                        evals["refine"].append(r.n_jacobian)
                    except Exception as exc:  # report, do not crash the benchmark
                        fails["refine"] += 1
                        log(f"refine failed: {exc!r}")
                if "rls" in methods:
                    th, w = timed(rls_svf_fit, t, y, u)
                    ests["rls"].append(th / truth - 1)
                    times["rls"].append(w)
                if "sindy" in methods:
                    th, w = timed(sindy_fit, t, y, u, 11)
                    ests["sindy"].append(th / truth - 1)
                    times["sindy"].append(w)
                if "oe" in methods and i_rec < oe_seeds:
                    (th, nfev, _), w = timed(
                        oe_fit, t, y, u, th_start, x0_start, th_scale, x0_scale
                    )
                    ests["oe"].append(th / truth - 1)
                    times["oe"].append(w)
                    evals["oe"].append((nfev, None))
                # scipy from refine's own start (the algebraic estimate and the least-squares
                # initial state for it): the like-for-like speed comparison with refine
                # and the same with refine's exact Jacobian (issue 11, item 6)
                same = i_rec < oe_seeds and sig > 0 and alg_th[-1] is not None
                if same and ("oe_same" in methods or "oe_jac" in methods):
                    # refine computes this start itself, inside its timing: so does scipy here
                    x0_alg, w_x0 = timed(msd.initial_state, model, t, y, u, alg_th[-1])
                for meth, exact in (("oe_same", False), ("oe_jac", True)):
                    if meth in methods and same:
                        (th, nfev, njev), w = timed(
                            oe_fit, t, y, u, alg_th[-1], x0_alg, th_scale, x0_scale, exact
                        )
                        ests[meth].append(th / truth - 1)
                        times[meth].append(w + w_x0)
                        evals[meth].append((nfev, njev))
            if "sindy_tuned" in methods:  # window chosen by the true error, per case
                best = None
                for wl in sindy_grid:
                    if wl >= rs[0][0].size // 2:
                        continue
                    t0 = time.perf_counter()
                    e = [sindy_fit(t, y, u, wl) / truth - 1 for (t, y, u) in rs]
                    w = (time.perf_counter() - t0) / len(rs)
                    score = max(group_rms(e).values())
                    if best is None or score < best[0]:
                        best = (score, wl, e, w)
                ests["sindy_tuned"], times["sindy_tuned"] = best[2], [best[3]]
                case["sindy_window"] = best[1]
            for meth in methods:
                if ests[meth]:
                    case[meth] = dict(
                        rms=group_rms(ests[meth]),
                        time=float(np.mean(times[meth])),
                        n=len(ests[meth]),
                        failed=fails[meth],
                        evaluations=evals[meth],
                    )
                    if meth in ("alg", "rls"):  # per-seed errors for the paired ratio
                        case[meth]["errs"] = np.asarray(ests[meth]).tolist()
            out[(T, sig)] = case
            log(
                f"peers T = {T:g} s, sigma = {sig:g}: "
                + "; ".join(
                    f"{k} {max(v['rms'].values()):.1e}"
                    for k, v in case.items()
                    if isinstance(v, dict)
                )
            )
    return out


LABELS = {
    "alg": "algebraic estimator (defaults: nu = 1, filters 1/(s + 2 pi 10), phi = 1 - (1 + l tau) e^(-l tau)), estimate at T",
    "refine": "msd_casadi.analysis.refine from the algebraic estimate",
    "rls": "RLS + SVF l^3/(s+l)^3 (l = 2 pi 10) + IC regressors",
    "sindy": "PySINDy, SmoothedFiniteDifference default (11 samples)",
    "sindy_tuned": "PySINDy, smoothing window tuned with the truth",
    "oe": "scipy least_squares LM output error, finite-difference Jacobian, start +-30 %",
    "oe_same": "scipy least_squares LM output error, finite-difference Jacobian, from refine's "
    "start (algebraic estimate)",
    "oe_jac": "scipy least_squares LM output error, exact Jacobian (refine's sensitivities as "
    "jac=), from refine's start (algebraic estimate)",
}


def fmt_case(c):
    r = c["rms"]
    return f"{r['m']:.1e} / {r['c']:.1e} / {r['k']:.1e}"


def peer_figures(tab, results, quick, log=print):
    """Section g: add rows to the bench table and raw figures to results."""
    if quick:  # smoke run: one window, two noise levels, 2 seeds, 2 smoothing windows
        n_seeds, windows, sigmas, grid = 2, (0.5,), (0.0, 1e-5), (11, 81)
    else:
        n_seeds, windows, sigmas, grid = 10, (0.2, 0.5, 2.0), (0.0, 1e-5, 1e-4), SINDY_GRID
    t0 = time.perf_counter()
    out = run_peers(windows, sigmas, n_seeds, log=log, sindy_grid=grid)
    total = time.perf_counter() - t0
    results["peers"] = dict(
        n_seeds=n_seeds,
        seconds=total,
        refine_found=_try_refine() is not None,
        cases=[dict(T=T, sigma=s, **dict(c.items())) for (T, s), c in out.items()],
    )
    methods = [m for m in LABELS if any(m in c for c in out.values())]
    for meth in methods:
        for T in windows:
            parts, tms = [], []
            for s in sigmas:
                c = out[(T, s)].get(meth)
                if c is None:
                    parts.append(f"s={s:g}: -")
                    continue
                extra = f" (w={out[(T, s)]['sindy_window']})" if meth == "sindy_tuned" else ""
                parts.append(f"s={s:g}: {fmt_case(c)}{extra}")
                tms.append(c["time"])
            runs = max(out[(T, s)][meth]["n"] for s in sigmas if meth in out[(T, s)])
            tab.add(
                "g",
                f"{LABELS[meth]}, T = {T:g} s: m / c / k RMS rel. err. ({runs} seeds)",
                "; ".join(parts) + f"; {np.mean(tms):.3g} s/fit",
            )
    speed_rows(tab, out, windows, sigmas, quick)
    # the real-time estimator against the RLS peer: the ratio of RMS errors on the same
    # records, and its spread over the seeds (paired bootstrap)
    worst = None
    for T in windows:
        for s in sigmas:
            c = out[(T, s)]
            if s == 0 or "alg" not in c or "rls" not in c:
                continue
            r, sd = ratio_with_spread(c["alg"]["errs"], c["rls"]["errs"])
            c["alg_over_rls"] = dict(ratio=r, bootstrap_std=sd)
            tab.add(
                "g",
                f"RMS error ratio algebraic / RLS peer, T = {T:g} s, sigma = {s:g} m "
                f"(max over m, c, k; {c['alg']['n']} seeds)",
                f"{r:.3f} (bootstrap std {sd:.3f})",
            )
            worst = (
                (r, sd, T, s) if worst is None or r - 2 * sd > worst[0] - 2 * worst[1] else worst
            )
    if worst is not None:
        r, sd, T, s = worst
        tab.add(
            "g",
            "real-time estimator no worse than the RLS peer at every window and noise level "
            "(worst case: ratio - 2 bootstrap std)",
            f"{r - 2 * sd:.3f} (T = {T:g} s, sigma = {s:g} m)",
            "<= 1",
            None if quick else r - 2 * sd <= 1,
        )
    tab.add("g", "peer comparison wall time (whole section)", f"{total:.0f} s")
    return out


SPEED_ROWS = (
    ("oe", "finite-difference Jacobian (scipy's 2-point), started +-30 % off", True),
    ("oe_same", "finite-difference Jacobian (scipy's 2-point), from refine's start", True),
    ("oe_jac", "exact Jacobian (refine's sensitivities as jac=), from refine's start", False),
)


def _mean_evals(c):
    """Mean evaluations per fit: refine's Jacobians; scipy's residuals (and Jacobians)."""
    ev = c.get("evaluations") or []
    if not ev:
        return "?"
    if not isinstance(ev[0], (list, tuple)):
        return f"{np.mean(ev):.1f}"
    res = f"{np.mean([e[0] for e in ev]):.1f} residuals"
    if ev[0][1] is None:  # scipy's "lm" does not count the finite differences' residuals
        return res + " + finite differences"
    return res + f" + {np.mean([e[1] for e in ev]):.1f} Jacobians"


def speed_rows(tab, out, windows, sigmas, quick):
    """refine's speed against scipy's output-error fit on the same noisy records: with
    finite differences (the historical ">= 10x" target) and with the same exact Jacobian
    and start (issue 11, item 6: the like-for-like figure, no target)."""
    for other, what, judged in SPEED_ROWS:
        ratios, evals = [], []
        for T in windows:
            cs = [out[(T, s)] for s in sigmas if s > 0]
            cs = [c for c in cs if "refine" in c and other in c]
            if cs:
                t_r = np.mean([c["refine"]["time"] for c in cs])
                ratios.append((T, np.mean([c[other]["time"] for c in cs]) / t_r))
                evals.append(f"{_mean_evals(cs[0][other])} vs {_mean_evals(cs[0]['refine'])}")
        if not ratios:
            continue
        lo = min(r for _, r in ratios)
        tab.add(
            "g",
            f"scipy LM output-error fit, {what}: time over refine's (Gauss-Newton, exact "
            "Jacobian), T = " + " / ".join(f"{T:g}" for T, _ in ratios) + " s (noisy records; "
            "per fit at the lowest noise, scipy's evaluations vs refine's Jacobians: "
            + "; ".join(evals)
            + ")",
            " / ".join(f"{r:.1f}x" for _, r in ratios),
            ">= 10x" if judged else "",
            None if quick or not judged else lo >= 10,
        )


def ratio_with_spread(errs_a, errs_b, n_boot=2000, seed=0):
    """max over m / c / k of RMS(a) / RMS(b) (``group_rms``) on paired
    realisations, and its standard deviation over a paired bootstrap of the
    realisations."""
    a, b = np.asarray(errs_a), np.asarray(errs_b)

    def ratio(ia):
        ra, rb = group_rms(a[ia]), group_rms(b[ia])
        return max(ra[g] / rb[g] for g in GROUPS)

    n = a.shape[0]
    rng = np.random.default_rng(seed)
    boots = [ratio(rng.integers(0, n, n)) for _ in range(n_boot)]
    return ratio(np.arange(n)), float(np.std(boots))
