"""What a fitted record says beyond its numbers: error bars, modes and validation.

Three questions a vibration engineer asks of an identified model, answered from
the record alone (no true parameters):

* **How accurate are the numbers?**  :func:`error_bars`: the first-order
  covariance of the reported window's estimate, ``sum_c sigma_c^2 J_c J_c^T``
  over the position and force channels, with the Jacobians ``J_c = d theta / d
  record_c`` of :func:`window_estimate_function` evaluated *at the record
  itself* (the estimator's own Functions, one adjoint sweep for all
  parameters) and the noise std ``sigma_c`` that each column shows
  (:func:`~msd_casadi.identification.data_noise`).
* **What are the modes?**  :func:`modes`: the damped eigenvalues of the state
  matrix ``A(theta)`` of the identified ``M, C, K``, as natural frequencies
  (Hz) and damping ratios, with standard deviations propagated to first order
  from the parameter covariance: ``d lambda / d theta_j = w^H (dA / d theta_j) v
  / (w^H v)`` (left and right eigenvectors ``w``, ``v``), ``dA / d theta_j``
  from CasADi's symbolic Jacobian.
* **Does the model explain the data?**  :func:`validate`: the identified model
  simulated (exact first-order-hold discretisation) from the least-squares
  initial state against the measured positions; fit % per output in the NRMSE
  form of MATLAB's ``compare``, ``100 (1 - |y - y_sim| / |y - mean(y)|)``;
  the autocorrelation of the simulation error with its 99 % band; the
  measured FRF (H1, Welch averaging) against the model's.  ``adequate`` is
  False when some output's simulation error is more than
  :data:`FIT_RATIO_LIMIT` times the noise the record shows and above
  :data:`FIT_FLOOR` of the output's spread.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import InputError
from ..identification import data_noise, efficient_covariance
from ..model import Model
from ..plant import foh_discretize, propagate_foh, sensor_signals, simulate_nonlinear
from ._refine import initial_state

__all__ = [
    "ErrorBars",
    "error_bars",
    "Mode",
    "modes",
    "Validation",
    "validate",
    "fit_percent",
    "h1_frf",
    "model_frf",
    "STD_BUDGET",
    "FIT_RATIO_LIMIT",
    "FIT_FLOOR",
]

#: Parameters x samples whose Jacobians :func:`error_bars` computes: the
#: longest span is ``STD_BUDGET // p`` samples (42,105 for the 19 parameters
#: of the 6-DOF chain, 266,666 for a 1-DOF oscillator).  A longer reported
#: window gets the error bars of its last that many samples as a window of
#: their own (a representative window: see :class:`ErrorBars`).  The adjoint
#: sweep of :func:`window_jacobians` costs about 0.25 ms per sample for the
#: 6-DOF chain on the development machine (2 cores, shared), so the cap is
#: about 10 s.
STD_BUDGET = 800_000

#: Simulation error over the record's noise (RMS, per output) above which the
#: model does not explain the data.  A matched model leaves the noise and the
#: simulated effect of its own parameter error: 1.00-1.15 (largest output) on
#: 20 records of the four matched cases of ``benchmarks/verdict_study.py``
#: (0.2-2 s windows, 1e-5 to 1e-4 m; seeds 0-4).  The cubic spring of that
#: study (5 % of the force) gives 3.3-6.6 and Rayleigh damping fitted as
#: dampers to ground 15-28 (seeds 0-4; benchmarks/README.md, section j);
#: EMPS, a real axis with Coulomb friction, 3.3e5 (its noise is the encoder's
#: quantisation).
FIT_RATIO_LIMIT = 2.0

#: Relative simulation error, ``|y - y_sim| / |y - mean(y)|``, below which no
#: misfit is claimed whatever the noise: a fit of 99.9 %.  Noise-free records
#: have no noise to compare with; the estimator's own quadrature error stays
#: below 1e-5 there.
FIT_FLOOR = 1e-3

#: Samples used to fit the initial state of the validation simulation.
X0_SAMPLES = 20_000

#: Smallest ratio of the singular values of the force cross-spectrum for the
#: H1 estimate at a frequency (a power ratio: 1e3 in amplitude).
SUU_RCOND = 1e-6

#: z with P(|N(0, 1)| > z) = 1 %: the 99 % band of a white sequence's
#: autocorrelation is z / sqrt(N).
Z_99 = 2.5758293035489004

#: Samples per period below which the continuous model's FRF is not compared
#: with the sampled record's (the verdict's ``beyond_bandwidth`` limit).
MIN_SAMPLES_PER_PERIOD = 10.0

#: Lags of the residual autocorrelation.
ACF_LAGS = 50


# -- error bars ---------------------------------------------------------------------
@dataclass
class ErrorBars:
    """Predicted standard deviations of a fitted estimator's reported estimate.

    Parameters
    ----------
    std : numpy.ndarray (p,)
        Standard deviation per parameter, SI units.
    cov : numpy.ndarray (p, p)
        Covariance.
    t_start, t_end : float
        Span of the samples the Jacobians were taken over, s (from the
        record's first sample).
    samples : int
        Samples in that span.
    basis : str
        ``"window"``: the reported window itself (the std of the reported
        numbers); ``"representative"``: the reported window was longer than
        :data:`STD_BUDGET` allows, and the std are those of an estimate
        over its last samples as one window (the reported estimate averages over
        more data; these are then an upper estimate).
    noise_y, noise_u : numpy.ndarray
        Noise std per position (m) and force (N) column used.
    seconds : float
        Wall time of the Jacobians.
    source : {"equation-error", "efficient"}
        What the std are of: the Jacobians of the algebraic window estimate,
        or the covariance of ``method="efficient"``'s instrumental-variable
        step (position noise only).
    """

    std: np.ndarray
    cov: np.ndarray
    t_start: float
    t_end: float
    samples: int
    basis: str
    noise_y: np.ndarray
    noise_u: np.ndarray
    seconds: float = 0.0
    source: str = "equation-error"

    def as_dict(self) -> dict:
        """The error bars as JSON-ready fields.

        Returns
        -------
        dict
            ``std``, ``cov`` (lists), ``t_start``, ``t_end``, ``samples``,
            ``basis``, ``seconds`` and ``source``.
        """
        return {
            "std": self.std.tolist(),
            "cov": self.cov.tolist(),
            "t_start": self.t_start,
            "t_end": self.t_end,
            "samples": self.samples,
            "basis": self.basis,
            "seconds": self.seconds,
            "source": self.source,
        }


_ADJ_CACHE: dict = {}

#: Samples per call of the chunked adjoint sweep.
CHUNK = 512
#: The shorter calls: a remainder of fewer than CHUNK steps is swept in
#: powers of two (at most 9 calls) instead of one call per step.
SIZES = tuple(CHUNK >> k for k in range(CHUNK.bit_length()))


def _sizes(K: int) -> list:
    """``K`` steps as calls of :data:`SIZES`: CHUNK while it fits, then the
    binary digits of the rest, largest first."""
    out = [CHUNK] * (K // CHUNK)
    return out + [c for c in SIZES[1:] if (K % CHUNK) & c]


class _Sized(dict):
    """size -> Function, each built on first use."""

    def __init__(self, build):
        super().__init__()
        self.build = build

    def __missing__(self, c):
        self[c] = fn = self.build(c)
        return fn


def _adjoint_chunk(one, c, nS, n, m, p):
    """``one`` over ``c`` steps, ``lam`` accumulated, only the last one returned."""
    L = ca.MX.sym("lam", nS, p)
    Sc, X, U = ca.MX.sym("S", nS, c), ca.MX.sym("X", n, c), ca.MX.sym("U", m, c)
    sc, hc, Tc = ca.MX.sym("s", 1, c), ca.MX.sym("h", 1, c), ca.MX.sym("T", 1, c)
    lams, gx, gu = one.mapaccum(c)(L, Sc, X, U, sc, hc, Tc)
    return ca.Function(
        f"msd_adjoint_chunk_{c}",
        [L, Sc, X, U, sc, hc, Tc],
        [lams[:, -p:], gx, gu],
        ["lam_end", "S", "X", "U", "s", "h", "T"],
        ["lam_start", "gx", "gu"],
    )


def _adjoint_functions(reg):
    """The adjoints of ``init``, ``start``, ``solve`` and ``step`` for all
    ``p`` parameters at once, built once per regressors: ``step`` as
    ``msd_step_adjoint(lam_next, S, x, u, s, h, T) -> (lam, gx, gu)`` and,
    for every call size c of :data:`SIZES`, as ``msd_adjoint_chunk_<c>``,
    the same over c steps with ``lam`` accumulated and only the last one
    returned (the intermediate ones never leave CasADi); ``forward[c]`` is
    ``step`` over c steps (each size built when first needed)."""
    fns = _ADJ_CACHE.get(id(reg))
    if fns is not None and fns[0] is reg:
        return fns[1]
    p, nS = reg.model.n_params, reg.step.size1_in(0)
    n, m = reg.model.n, reg.n_u
    lam = ca.SX.sym("lam", nS, p)
    S, x, u = ca.SX.sym("S", nS), ca.SX.sym("x", n), ca.SX.sym("u", m)
    si, h, T = ca.SX.sym("s"), ca.SX.sym("h"), ca.SX.sym("T")
    S_next = reg.step(S, x, u, si, h, T)
    out = reg.step.reverse(p)(S, x, u, si, h, T, S_next, lam)
    one = ca.Function(
        "msd_step_adjoint",
        [lam, S, x, u, si, h, T],
        [out[0], out[1], out[2]],
        ["lam_next", "S", "x", "u", "s", "h", "T"],
        ["lam", "gx", "gu"],
    )
    fns = {
        "forward": _Sized(reg.step.mapaccum),
        "one": one,
        "chunk": _Sized(lambda c: _adjoint_chunk(one, c, nS, n, m, p)),
        "init": reg.init.reverse(p),
        "start": reg.start.reverse(p),
        "solve": reg.solve.reverse(p),
    }
    _ADJ_CACHE[id(reg)] = (reg, fns)
    return fns


def window_jacobians(reg, y, u, dt, T):
    """The window estimate and its Jacobians by a hand-written adjoint sweep.

    The same derivatives as :func:`~msd_casadi.analysis.window_sensitivity`
    (the chain rule through ``init``, ``start``, ``step`` and ``solve``, the
    estimator's own Functions), organised for speed: one forward pass
    storing the chain states, then the adjoints of all ``p`` parameters
    carried backwards together through the SX adjoint of ``step``, in chunks
    of :data:`CHUNK` samples (about 0.2 ms per sample for the 6-DOF chain, 19
    parameters, against 1.5 ms for one MX reverse sweep per parameter).

    Parameters
    ----------
    reg : Regressors
        The estimator's regressors.
    y, u : numpy.ndarray (N, n), (N, m)
        The window's samples.
    dt, T : float
        Sample time and time normalisation, s.

    Returns
    -------
    theta : numpy.ndarray (p,)
    Jy : numpy.ndarray (p, N, n)
    Ju : numpy.ndarray (p, N, m)
    """
    forces = u
    u = reg.chain_inputs(y, u)  # the forces, then a nonlinear model's signals
    N, n = y.shape
    m = u.shape[1]
    p, ns = reg.model.n_params, reg.n_start
    h = dt / T
    S = [reg.init(y[0], u[0])]
    for k in range(ns):
        S.append(reg.start(S[-1], y[k + 1], u[k + 1], k, h, T))
    K = N - 1 - ns
    if K < 1:
        raise InputError(f"a window needs at least {ns + 2} samples, got {N}")
    s_idx = np.arange(ns, ns + K, dtype=float)[None, :]
    adj = _adjoint_functions(reg)
    # forward, keeping every state: CHUNK steps per call (one Function for
    # any length), then the rest in powers of two
    parts, state, j = [], S[-1], 0
    Xs, Us = y[ns + 1 :].T, u[ns + 1 :].T
    for c in _sizes(K):
        sl = slice(j, j + c)
        block = adj["forward"][c](state, Xs[:, sl], Us[:, sl], s_idx[:, sl], h, T)
        parts.append(block)
        state = block[:, -1]
        j += c
    S_all = ca.horzcat(*parts)  # S_all[:, j] = state after step j
    theta, rcond, res = reg.solve(S_all[:, -1])
    zeros = np.zeros((1, p))
    # one output: the call returns the matrix itself
    lam = adj["solve"](S_all[:, -1], theta, rcond, res, np.eye(p), zeros, zeros)
    S_prev = ca.horzcat(S[-1], S_all[:, : K - 1])  # column j: the state before step j
    Jy = np.zeros((p, N, n))
    Ju = np.zeros((p, N, m))
    end = K
    for c in _sizes(K):  # from the last step back: CHUNK, then powers of two
        a = end - c
        back = list(range(end - 1, a - 1, -1))  # steps end-1 .. a
        lam, gx, gu = adj["chunk"][c](
            lam,
            S_prev[:, back],
            y[ns + 1 :][back].T,
            u[ns + 1 :][back].T,
            s_idx[:, back],
            h * np.ones((1, c)),
            T * np.ones((1, c)),
        )
        gx = np.array(gx).reshape(n, c, p)  # block i: step end-1-i
        gu = np.array(gu).reshape(m, c, p)
        Jy[:, ns + 1 + a : ns + 1 + end, :] = gx[:, ::-1, :].transpose(2, 1, 0)
        Ju[:, ns + 1 + a : ns + 1 + end, :] = gu[:, ::-1, :].transpose(2, 1, 0)
        end = a
    for k in range(ns - 1, -1, -1):  # the start steps, then init
        S_next = reg.start(S[k], y[k + 1], u[k + 1], k, h, T)
        out = adj["start"](S[k], y[k + 1], u[k + 1], k, h, T, S_next, lam)
        Jy[:, k + 1, :] = np.array(out[1]).T
        Ju[:, k + 1, :] = np.array(out[2]).T
        lam = out[0]
    out = adj["init"](y[0], u[0], S[0], lam)
    Jy[:, 0, :] = np.array(out[0]).T
    Ju[:, 0, :] = np.array(out[1]).T
    mu = forces.shape[1]
    if m > mu:
        _fold_signals(reg.model, y, Jy, Ju[:, :, mu:])
    return np.array(theta).ravel(), Jy, Ju[:, :, :mu]


def _fold_signals(model, y, Jy, Jw):
    """Add to ``Jy`` the paths through the nonlinear signals ``w_k = w(y_k,
    y_(k-1))`` (``Jw``: the Jacobian in ``w``, p x N x r), in place: the
    chain rule of :meth:`Regressors.chain_inputs` (the window's first
    sample is its own previous one)."""
    N = y.shape[0]
    x, xp = ca.SX.sym("x", model.n), ca.SX.sym("xp", model.n)
    w = model.signals(x, xp)
    dw = ca.Function("msd_signals_jac", [x, xp], [ca.jacobian(w, x), ca.jacobian(w, xp)])
    prev = np.vstack([y[:1], y[:-1]])
    Dx, Dp = dw.map(N)(y.T, prev.T)
    r, n = Jw.shape[2], model.n
    Dx = np.array(Dx).reshape(r, N, n)  # [i, k, j]: dw_k[i] / dy_k[j]
    Dp = np.array(Dp).reshape(r, N, n)
    Jy += np.einsum("pkr,rkn->pkn", Jw, Dx)
    Jy[:, :-1] += np.einsum("pkr,rkn->pkn", Jw[:, 1:], Dp[:, 1:])
    Jy[:, 0] += np.einsum("pr,rn->pn", Jw[:, 0], Dp[:, 0])


def reported_window(est):
    """The window of a fitted estimator whose estimate is reported.

    Parameters
    ----------
    est : AlgebraicEstimator
        A fitted estimator.

    Returns
    -------
    WindowResult or None
        The last ready window whose estimate is ``est.theta_`` (None when
        there is no estimate).
    """
    for w in reversed(est.windows_):
        if w.ready and np.array_equal(w.theta, est.theta_):
            return w
    return None


def window_span(est, w) -> tuple[int, int]:
    """Sample indices of a window of a fitted estimator.

    Parameters
    ----------
    est : AlgebraicEstimator
        The fitted estimator (its ``dt``).
    w : WindowResult
        One of its ``windows_``.

    Returns
    -------
    tuple of int
        ``(a, b)``: the window's samples are ``a .. b - 1`` of the record.
    """
    a = int(round(w.t_start / est.dt))
    return a, a + int(w.steps) + 1


def error_bars(est, t, y, u, max_samples: int | None = None, start: int = 0) -> ErrorBars:
    """First-order standard deviations of a fitted estimator's reported estimate.

    Parameters
    ----------
    est : AlgebraicEstimator
        Fitted on ``t, y, u`` with an estimate (status not ``not_ready``).
    t, y, u : array_like
        The record it was fitted on.
    max_samples : int, optional
        Longest span the Jacobians are taken over (default
        :data:`STD_BUDGET` over the number of parameters).
    start : int, default 0
        Index in the fitted record of the first sample of ``t, y, u``
        (an excerpt of a streamed record): a reported window that begins
        before it gets the error bars of its last ``max_samples`` samples
        in the excerpt, as a representative window.

    Returns
    -------
    ErrorBars
        Standard deviations and covariance, with the span used.

    Raises
    ------
    InputError
        The estimator has no reported estimate.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import error_bars
    >>> rec = msd.benchmark_record(duration=0.2, n=1, noise_y=1e-5, seed=3,
    ...                            theta=msd.random_chain_theta(1, 3))
    >>> est = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u)
    >>> bars = error_bars(est, rec.t, rec.y, rec.u)
    >>> bars.basis, bars.samples, bool(abs(est.theta_ - rec.theta).max() < 4 * bars.std.max())
    ('window', 2001, True)
    """
    w = reported_window(est)
    if w is None:
        raise InputError("the estimator has no reported estimate: no error bars")
    y = np.asarray(y, dtype=float).reshape(len(t), -1)
    u = np.asarray(u, dtype=float).reshape(len(t), -1)
    if max_samples is None:
        max_samples = max(64, STD_BUDGET // est.model.n_params)
    t = np.asarray(t, dtype=float).reshape(-1)
    a, b = window_span(est, w)
    a, b = a - start, min(b - start, y.shape[0])
    basis, T = "window", est.T
    if b - a > max_samples or a < 0:
        a, basis = max(0, b - int(max_samples)), "representative"
        if b - a < 64:
            raise InputError(
                "the reported window ends before the samples kept of the record: no error bars"
            )
        T = (b - a - 1) * est.dt
    sig_y, sig_u = data_noise(y), data_noise(u)
    t0 = time.perf_counter()
    if w.source == "efficient":  # the IV step's own covariance (position noise)
        return _efficient_bars(est, w, y, u, (a, b), start, sig_y, sig_u, basis)
    _, Jy, Ju = window_jacobians(est.regressors, y[a:b], u[a:b], est.dt, T)
    p = Jy.shape[0]
    cov = np.zeros((p, p))
    for J, sig in ((Jy, sig_y), (Ju, sig_u)):
        for c in range(J.shape[2]):  # noise independent between channels
            if sig[c] > 0:
                Jc = np.ascontiguousarray(J[:, :, c])
                cov += sig[c] ** 2 * (Jc @ Jc.T)
    return ErrorBars(
        std=np.sqrt(np.diag(cov)),
        cov=cov,
        t_start=float((start + a) * est.dt),
        t_end=float((start + b - 1) * est.dt),
        samples=b - a,
        basis=basis,
        noise_y=sig_y,
        noise_u=sig_u,
        seconds=time.perf_counter() - t0,
    )


def _efficient_bars(est, w, y, u, span, start, sig_y, sig_u, basis) -> ErrorBars:
    """Error bars of a window estimated by ``method="efficient"``: the
    instrumental-variable step's covariance (:func:`efficient_covariance`) over
    the window, at its estimate."""
    a, b = span
    if basis != "window":
        a = max(0, b - w.steps - 1)  # the whole window when it is in the samples given
    t0 = time.perf_counter()
    cov = efficient_covariance(est.model, est.dt, est.decimation_, w.theta, y[a:b], u[a:b], sig_y)
    return ErrorBars(
        std=np.sqrt(np.clip(np.diag(cov), 0, None)),
        cov=cov,
        t_start=float((start + a) * est.dt),
        t_end=float((start + b - 1) * est.dt),
        samples=b - a,
        basis="window",
        noise_y=sig_y,
        noise_u=sig_u,
        seconds=time.perf_counter() - t0,
        source="efficient",
    )


# -- modes --------------------------------------------------------------------------
@dataclass
class Mode:
    """One vibration mode of an identified model.

    Parameters
    ----------
    frequency : float
        Undamped natural frequency ``|lambda| / (2 pi)``, Hz.
    damping_ratio : float
        ``-Re(lambda) / |lambda|``.
    damped_frequency : float
        ``Im(lambda) / (2 pi)``, Hz.
    std_frequency, std_damping_ratio : float or None
        First-order standard deviations (None without a covariance).
    """

    frequency: float
    damping_ratio: float
    damped_frequency: float
    std_frequency: float | None = None
    std_damping_ratio: float | None = None

    def as_dict(self) -> dict:
        """The mode as JSON-ready fields.

        Returns
        -------
        dict
            ``frequency_hz``, ``damping_ratio``, ``damped_frequency_hz``,
            ``std_frequency_hz``, ``std_damping_ratio`` (None without a
            covariance).
        """
        return dict(
            frequency_hz=self.frequency,
            damping_ratio=self.damping_ratio,
            damped_frequency_hz=self.damped_frequency,
            std_frequency_hz=self.std_frequency,
            std_damping_ratio=self.std_damping_ratio,
        )


_A_CACHE: dict = {}


def _state_matrix_function(model: Model) -> ca.Function:
    """``msd_state_jacobian(theta) -> A, dA`` (dA: 2n x 2n p, block j = dA/dtheta_j)."""
    fn = _A_CACHE.get(model.key)
    if fn is None:
        from ._crlb import _state_space_expressions

        A, _ = _state_space_expressions(model)
        th, p = model.theta, model.n_params
        JA = ca.jacobian(ca.vec(A), th)
        dA = ca.horzcat(*[ca.reshape(JA[:, j], A.shape[0], A.shape[1]) for j in range(p)])
        fn = ca.Function("msd_state_jacobian", [th], [A, dA], ["theta"], ["A", "dA"])
        _A_CACHE[model.key] = fn
    return fn


def modes(model: Model, theta, cov=None) -> list[Mode]:
    """Natural frequencies and damping ratios of ``M x'' + C x' + K x = B u``.

    The eigenvalues of the state matrix come in conjugate pairs for
    underdamped modes; one mode per pair with ``Im(lambda) > 0``, sorted by
    frequency.  Overdamped (real) eigenvalues are not modes and are left out.

    Parameters
    ----------
    model : Model
        The model.
    theta : array_like (p,)
        Parameters, SI units.
    cov : array_like (p, p), optional
        Covariance of ``theta``: the modes then carry first-order standard
        deviations.

    Returns
    -------
    list of Mode
        By increasing frequency.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import modes
    >>> m = modes(msd.chain(1), [2.0, 0.4, 50.0])  # m, c, k: w_n = 5 rad/s
    >>> print(f"{m[0].frequency:.6f} Hz, zeta {m[0].damping_ratio:.6f}")
    0.795775 Hz, zeta 0.020000
    """
    theta = model.check_theta(theta)
    A, dA = (np.array(v) for v in _state_matrix_function(model)(theta))
    lam, V = np.linalg.eig(A)
    W = np.linalg.inv(V).conj().T  # left eigenvectors: W^H V = I
    nx, p = A.shape[0], theta.size
    blocks = [dA[:, j * nx : (j + 1) * nx] for j in range(p)]
    cov = None if cov is None else np.asarray(cov, dtype=float)
    out = []
    scale = np.max(np.abs(lam)) if lam.size else 1.0
    for i in np.argsort(np.abs(lam)):
        z = lam[i]
        if not z.imag > 1e-12 * max(scale, 1e-300):
            continue
        r = abs(z)
        mode = Mode(r / (2 * math.pi), -z.real / r, z.imag / (2 * math.pi))
        if cov is not None:
            w, v = W[:, i], V[:, i]
            dlam = np.array([w.conj() @ Bj @ v for Bj in blocks])  # (w^H v = 1)
            # |z| and -Re z / |z| as functions of (Re z, Im z)
            dr = (z.real * dlam.real + z.imag * dlam.imag) / r
            dzeta = -dlam.real / r + z.real * dr / r**2
            df = dr / (2 * math.pi)
            mode.std_frequency = float(math.sqrt(max(df @ cov @ df, 0.0)))
            mode.std_damping_ratio = float(math.sqrt(max(dzeta @ cov @ dzeta, 0.0)))
        out.append(mode)
    return out


# -- validation ---------------------------------------------------------------------
def fit_percent(y, y_sim) -> np.ndarray:
    """Fit per output, %: ``100 (1 - |y - y_sim| / |y - mean(y)|)`` (MATLAB's ``compare``).

    Parameters
    ----------
    y, y_sim : array_like (N, n)
        Measured and simulated outputs.

    Returns
    -------
    numpy.ndarray (n,)
        100 for a perfect fit, 0 for the mean, negative for worse (-inf for a
        constant output simulated with an error).

    Examples
    --------
    >>> import numpy as np
    >>> from msd_casadi.analysis import fit_percent
    >>> y = np.sin(np.linspace(0, 10, 1000))[:, None]
    >>> fit_percent(y, y + 0.1 * (y - y.mean())).round(6).tolist()
    [90.0]
    """
    y = np.asarray(y, dtype=float)
    y_sim = np.asarray(y_sim, dtype=float)
    err = np.linalg.norm(y - y_sim, axis=0)
    spread = np.linalg.norm(y - y.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * (1.0 - np.where(spread > 0, err / np.where(spread > 0, spread, 1), np.inf))


def _welch(x, z, nperseg):
    """Cross-spectra ``S[f, i, j] = mean_seg X_i(f) conj(Z_j(f))`` (Hann, 50 % overlap)."""
    N = x.shape[0]
    step = nperseg // 2
    win = np.hanning(nperseg)
    starts = range(0, N - nperseg + 1, step)
    S = 0.0
    count = 0
    for s in starts:
        X = np.fft.rfft(win[:, None] * (x[s : s + nperseg] - x[s : s + nperseg].mean(0)), axis=0)
        Z = np.fft.rfft(win[:, None] * (z[s : s + nperseg] - z[s : s + nperseg].mean(0)), axis=0)
        S = S + np.einsum("fi,fj->fij", X, Z.conj())
        count += 1
    return S / max(count, 1)


def h1_frf(t, y, u, segments: int = 8):
    """Measured frequency response ``H1 = S_yu S_uu^-1`` with Welch averaging.

    Parameters
    ----------
    t : array_like (N,)
        Uniform sample times, s.
    y : array_like (N, n)
        Positions, m.
    u : array_like (N, m)
        Forces, N.
    segments : int
        Number of non-overlapping lengths the record is cut into; the Welch
        segments are that long with 50 % overlap (``2 segments - 1``
        averages).

    Returns
    -------
    f : numpy.ndarray (F,)
        Frequencies, Hz (0 excluded).
    H : numpy.ndarray (F, n, m)
        H1 estimate, m/N (NaN where ``S_uu`` is singular, its singular values
        spanning more than ``1 / SUU_RCOND``: fewer independent force spectra
        than forces at that frequency, as under multisines on the same lines).
    coherence : numpy.ndarray (F, n)
        Multiple coherence of each output with all forces (0..1).
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float).reshape(t.size, -1)
    u = np.asarray(u, dtype=float).reshape(t.size, -1)
    dt = float(t[1] - t[0])
    nperseg = max(16, t.size // max(int(segments), 1))
    Suu = _welch(u, u, nperseg)
    Syu = _welch(y, u, nperseg)
    Syy = np.einsum("fii->fi", _welch(y, y, nperseg)).real
    f = np.fft.rfftfreq(nperseg, dt)
    F, n, m = Syu.shape[0], y.shape[1], u.shape[1]
    H = np.full((F, n, m), np.nan + 0j)
    coh = np.zeros((F, n))
    for k in range(1, F):
        s = np.linalg.svd(Suu[k], compute_uv=False)
        if s[-1] <= SUU_RCOND * max(s[0], 1e-300):  # the forces are not independent here
            continue
        H[k] = np.linalg.solve(Suu[k].T, Syu[k].T).T
        with np.errstate(divide="ignore", invalid="ignore"):
            coh[k] = np.clip(np.einsum("ij,ij->i", H[k], Syu[k].conj()).real / Syy[k], 0, 1)
    return f[1:], H[1:], np.nan_to_num(coh[1:])


def model_frf(model: Model, theta, f) -> np.ndarray:
    """Frequency response of the model, ``(K - w^2 M + j w C)^-1 B``.

    Parameters
    ----------
    model : Model
        The model.
    theta : array_like (p,)
        Parameters, SI units.
    f : array_like (F,)
        Frequencies, Hz.

    Returns
    -------
    numpy.ndarray (F, n, m)
        Complex receptance, m/N; for a model with other sensors, per measured
        carriage what its sensor sees: mobility (m/s/N) or accelerance
        (m/s^2/N).
    """
    M, C, K = (np.asarray(a, dtype=float) for a in model.matrices(theta))
    B = np.asarray(model.B, dtype=float)
    w = 2 * np.pi * np.asarray(f, dtype=float)
    H = np.array([np.linalg.solve(K - wk**2 * M + 1j * wk * C, B) for wk in w])
    if model.sensed:  # mobility (i w H) and accelerance (-w^2 H) for those sensors
        from ..model import SENSOR_ORDER

        rows = model.measured
        order = np.array([SENSOR_ORDER[model.sensors[i]] for i in rows])
        H = H[:, rows, :] * ((1j * w)[:, None] ** order[None, :])[:, :, None]
    return H


@dataclass
class Validation:
    """The identified model against the record (:func:`validate`).

    Parameters
    ----------
    y_sim : numpy.ndarray (N, n)
        Simulated positions, m.
    x0 : numpy.ndarray (2n,)
        Least-squares initial state used (m, m/s).
    fit : numpy.ndarray (n,)
        Fit per output, % (:func:`fit_percent`).
    fit_noise : numpy.ndarray (n,)
        The fit the record's noise alone would leave, %: ``100 (1 - sigma
        sqrt(N) / |y - mean(y)|)``.
    error_ratio : numpy.ndarray (n,)
        RMS simulation error over the noise std per output (about 1 on a
        matched model).
    acf : numpy.ndarray (L + 1, n)
        Normalised autocorrelation of the simulation error, lags 0..L.
    acf_band : float
        99 % band of a white sequence's autocorrelation, ``2.576 / sqrt(N)``.
    acf_outside : numpy.ndarray (n,)
        Lags 1..L outside the band, per output (about 0.5 of 50 for white).
    f, H, coherence : numpy.ndarray
        Measured FRF (:func:`h1_frf`).
    H_model : numpy.ndarray
        The model's FRF at ``f``.
    frf_error : numpy.ndarray (n,)
        Median over the frequencies of coherence >= 0.9 and at least 10
        samples per period of
        ``|H_row - H_model_row| / |H_model_row|`` per output (NaN if none).
    adequate : bool
        The model explains the positions to the noise (see the module notes).
    reasons : list of str
        Why not (empty when adequate).
    """

    y_sim: np.ndarray
    x0: np.ndarray
    fit: np.ndarray
    fit_noise: np.ndarray
    error_ratio: np.ndarray
    acf: np.ndarray
    acf_band: float
    acf_outside: np.ndarray
    f: np.ndarray
    H: np.ndarray
    coherence: np.ndarray
    H_model: np.ndarray
    frf_error: np.ndarray
    adequate: bool
    reasons: list = field(default_factory=list)

    def as_dict(self) -> dict:
        """The validation as JSON-ready fields (no time series).

        Returns
        -------
        dict
            ``fit_percent``, ``fit_percent_noise``, ``error_over_noise`` and
            ``frf_error`` (per output, None where not finite), ``x0``,
            ``whiteness`` (``lags``, ``band_99``, ``outside`` per output),
            ``adequate`` and ``reasons``.
        """

        def num(a):
            return [None if not np.isfinite(v) else float(v) for v in np.ravel(a)]

        return {
            "fit_percent": num(self.fit),
            "fit_percent_noise": num(self.fit_noise),
            "error_over_noise": num(self.error_ratio),
            "x0": num(self.x0),
            "whiteness": {
                "lags": int(self.acf.shape[0] - 1),
                "band_99": self.acf_band,
                "outside": [int(v) for v in self.acf_outside],
            },
            "frf_error": num(self.frf_error),
            "adequate": bool(self.adequate),
            "reasons": list(self.reasons),
        }


def _start_of_motion(t, y) -> np.ndarray:
    """Positions and velocities at ``t[0]`` from a quadratic least-squares
    fit to the first samples (the nonlinear models' start of simulation)."""
    s = t - t[0]
    V = np.vander(s, 3, increasing=True)
    coef, *_ = np.linalg.lstsq(V, y, rcond=None)
    return np.concatenate([coef[0], coef[1]])


def validate(model: Model, theta, t, y, u, noise_y=None) -> Validation:
    """Simulate the identified model against the measured positions.

    A linear model is simulated exactly (first-order hold) from the initial
    state that fits the first samples best; a model with nonlinear elements
    by Runge-Kutta (:func:`~msd_casadi.plant.simulate_nonlinear`) from a
    quadratic fit of the first samples.  The modes and the model's FRF are
    those of its linear part (``M``, ``C``, ``K``).

    Parameters
    ----------
    model : Model
        The model.
    theta : array_like (p,)
        Identified parameters, SI units.
    t, y, u : array_like
        The record (uniform ``t``, positions in m, forces in N).
    noise_y : array_like (n,), optional
        Noise std per position column, m (default: what the record shows,
        :func:`~msd_casadi.identification.data_noise`).

    Returns
    -------
    Validation
        Fit %, whiteness, FRFs and the adequacy verdict.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import validate
    >>> rec = msd.benchmark_record(duration=0.5, n=2, seed=1, theta=msd.random_chain_theta(2, 1))
    >>> v = validate(msd.chain(2), rec.theta, rec.t, rec.y, rec.u)
    >>> v.adequate, bool(v.fit.min() > 99.99)
    (True, True)
    """
    theta = model.check_theta(theta)
    t = np.asarray(t, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(t.size, -1)
    u = np.asarray(u, dtype=float).reshape(t.size, -1)
    N = t.size
    if N < 16:
        raise InputError(f"validation needs at least 16 samples, got {N}")
    sig = data_noise(y) if noise_y is None else np.asarray(noise_y, dtype=float).reshape(-1)
    L = min(N, X0_SAMPLES)
    if model.is_linear:
        x0 = initial_state(model, t[:L], y[:L], u[:L], theta)
        A, B, _, _ = model.state_space(theta)
        Ad, G1, G2 = foh_discretize(A, B, float(t[1] - t[0]))
        X = propagate_foh(Ad, G1, G2, x0, u)
        y_sim = X[:, : model.n]
        if model.sensed:  # what the sensors see of the simulated motion
            meas = sensor_signals(model, theta, X[:, : model.n], X[:, model.n :], u)
            y_sim = meas[:, model.measured]
    else:  # no exact sampled solution: Runge-Kutta on the model's expressions
        x0 = _start_of_motion(t[:L], y[:L])
        y_sim = simulate_nonlinear(model, theta, t, u, x0)[:, : model.n]
    fit = fit_percent(y, y_sim)
    e = y - y_sim
    spread = np.linalg.norm(y - y.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        fit_noise = 100.0 * (1.0 - sig * math.sqrt(N) / spread)
        rms = np.sqrt(np.mean(e**2, axis=0))
        ratio = np.where(sig > 0, rms / np.where(sig > 0, sig, 1), np.inf)
        rel = np.linalg.norm(e, axis=0) / spread
    lags = min(ACF_LAGS, N // 4)
    ec = e - e.mean(axis=0)
    den = np.sum(ec**2, axis=0)
    acf = np.array([np.sum(ec[k:] * ec[: N - k], axis=0) for k in range(lags + 1)])
    acf = acf / np.where(den > 0, den, 1.0)
    band = Z_99 / math.sqrt(N)
    outside = np.sum(np.abs(acf[1:]) > band, axis=0)
    # Welch segments of at most a third of the slowest mode's frequency
    # resolution, 8 at most (15 averages), 1 when the record is that short
    ms = modes(model, theta)
    per_resolution = N * float(t[1] - t[0]) * ms[0].frequency / 3 if ms else 8.0
    segments = int(min(max(math.floor(per_resolution), 1), 8))
    f, H, coh = h1_frf(t, y, u, segments=segments)
    Hm = model_frf(model, theta, f)
    frf_err = np.full(y.shape[1], np.nan)
    # the continuous model against sampled data: only well below Nyquist, at
    # MIN_SAMPLES_PER_PERIOD samples per period or more (as the verdict's bandwidth)
    resolved = f <= 1.0 / (MIN_SAMPLES_PER_PERIOD * float(t[1] - t[0]))
    for i in range(y.shape[1]):
        good = resolved & (coh[:, i] >= 0.9) & np.isfinite(H[:, i, :]).all(axis=1)
        if good.any():
            d = np.linalg.norm(H[good, i, :] - Hm[good, i, :], axis=1)
            frf_err[i] = float(np.median(d / np.linalg.norm(Hm[good, i, :], axis=1)))
    reasons = []
    for i in range(y.shape[1]):
        if rel[i] > FIT_FLOOR and ratio[i] > FIT_RATIO_LIMIT:
            reasons.append(
                f"the simulated {model.channel_names[i]} fits {fit[i]:.4g} % where the noise allows "
                f"{fit_noise[i]:.4g} %: its error is {ratio[i]:.3g} times the noise std "
                f"{sig[i]:.3g} m (limit {FIT_RATIO_LIMIT:g}): the model does not explain "
                "the motion"
            )
    return Validation(
        y_sim=y_sim,
        x0=x0,
        fit=fit,
        fit_noise=fit_noise,
        error_ratio=ratio,
        acf=acf,
        acf_band=float(band),
        acf_outside=outside,
        f=f,
        H=H,
        coherence=coh,
        H_model=Hm,
        frf_error=frf_err,
        adequate=not reasons,
        reasons=reasons,
    )
