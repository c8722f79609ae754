"""Predicted error bars of the algebraic estimate, by CasADi's automatic differentiation.

The estimate over one window of ``N`` samples is a smooth function of the
record, ``theta_hat = E(y_0..y_{N-1}, u_0..u_{N-1})``: ``Regressors.init`` on
the first sample, ``Regressors.start`` for the first ``n_start`` steps,
``Regressors.step`` for the others (one ``mapaccum`` node of the SX step in an
MX graph) and ``Regressors.solve``.  These are the very Functions the
streaming estimator, the batch ``fit`` and the generated C evaluate, so
``E`` reproduces ``AlgebraicEstimator(window=T).fit`` bit for bit; there is
no second copy of the estimator's maths.

Linearising ``E`` about a noise-free record gives the Jacobians
``Jy = d theta / d y`` (p x N n) and ``Ju = d theta / d u`` (p x N m), one
reverse (adjoint) sweep per parameter.  For additive noise independent
between channels, with autocorrelation ``R`` per channel,

    Cov(theta_hat) ~= sum_channels J_c R J_c^T
                    = sigma_y^2 Jy Jy^T + sigma_u^2 Ju Ju^T     (white noise),

and for a small systematic perturbation of the record (an unmodelled
element, a sensor offset) the bias is ``Jy dy + Ju du`` to first order.
Coloured noise is handled by convolving the rows of ``J_c`` with the
autocorrelation (FFT), never forming the N x N Toeplitz matrix.

Accuracy of the linearisation: ``theta_hat = A^-1 b`` with ``A`` and ``b``
quadratic in the record, so the first-order covariance holds while the noise
is small against the motion; the tests check it against Monte Carlo
(:mod:`msd_casadi.analysis`) at sigma = 1e-5 m and 1e-4 m on the 6-DOF
benchmark.  Quantisation with step ``q`` is modelled as white noise of
variance ``q^2 / 12`` (see :func:`quantization_table` for when that holds).

Measured on the 6-DOF benchmark, one 0.5 s window at h = 1e-4 s (5001
samples): the 19 reverse sweeps take about 2.4 s; Monte Carlo std / predicted
std over 200 runs is 0.89-1.11 for every parameter at sigma_y = 1e-5 m and
1e-4 m (AR(1) noise with rho = 0.9 and force noise alike).  The std scales
with sigma, but at 1e-4 m the estimate also has a second-order
(errors-in-variables) bias the linearisation cannot show: the masses come out
0.3-0.55 % low, about twice their std (0.6e-4 % at 1e-5 m: quadratic in
sigma).  The white model of quantisation matches a Monte Carlo of real
quantisation (random grid offsets) within a factor 0.65-1.8 per parameter
(group maxima within 30 %) for q <= 1e-5 m; at q = 1e-4 m, the size of the
motion, it underestimates by up to 2.8x.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import InputError, NotReadyError
from ..identification import AlgebraicEstimator, Regressors, efficient_covariance
from ..io import check_record
from ..model import unit_of
from ..status import Reason
from ._experiment import Experiment

__all__ = [
    "WindowSensitivity",
    "Prediction",
    "window_estimate_function",
    "window_sensitivity",
    "predict",
    "ar1_acf",
]


# -- the estimate as a Function of the record ----------------------------------
_FN_CACHE: dict = {}


def window_estimate_function(reg: Regressors, N: int) -> ca.Function:
    """The estimate at the end of a window of ``N`` samples as one Function.

    An MX graph: ``init`` on the first sample, ``start`` for the first
    ``n_start`` steps, then ``step`` over the remaining ``N - 1 - n_start``
    samples as one ``mapaccum`` node, then ``solve``; reverse-mode
    derivatives cost one sweep per output.

    Parameters
    ----------
    reg : Regressors
        The estimator's regressors (e.g. :meth:`Experiment.regressors`).
    N : int
        Samples in the window (at least ``reg.n_start + 3``).

    Returns
    -------
    casadi.Function
        ``msd_window_estimate(Y[n x N], U[m x N], h, T) -> theta[p], rcond,
        residual`` with ``h = dt / T`` and ``T`` the time normalisation (the
        window length in :class:`~msd_casadi.AlgebraicEstimator`); built
        once per regressors and ``N``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import window_estimate_function
    >>> reg = msd.Experiment(dof=2, window=0.2).regressors()
    >>> print(window_estimate_function(reg, 2001))
    msd_window_estimate:(Y[2x2001],U[2x2001],h,T)->(theta[7],rcond,residual) MXFunction
    """
    N = int(N)
    if N < reg.n_start + 3:
        raise InputError(f"a window needs at least {reg.n_start + 3} samples, got {N}")
    key = (id(reg), N)
    fn = _FN_CACHE.get(key)
    if fn is not None:
        return fn
    n, m = reg.model.n, reg.model.n_inputs
    Y, U = ca.MX.sym("Y", n, N), ca.MX.sym("U", m, N)
    h, T = ca.MX.sym("h"), ca.MX.sym("T")
    W = U  # the chains' inputs: the forces, then a nonlinear model's signals
    if not reg.model.is_linear:
        Y_prev = ca.horzcat(Y[:, 0], Y[:, :-1])  # (Regressors.chain_inputs)
        W = ca.vertcat(U, reg.model.signals.map(N)(Y, Y_prev))
    S = reg.init(Y[:, 0], W[:, 0])
    for s in range(reg.n_start):
        S = reg.start(S, Y[:, s + 1], W[:, s + 1], s, h, T)
    K = N - 1 - reg.n_start
    s_idx = ca.DM(np.arange(reg.n_start, reg.n_start + K, dtype=float)).T
    S_all = reg.step.mapaccum(K)(
        S,
        Y[:, reg.n_start + 1 :],
        W[:, reg.n_start + 1 :],
        s_idx,
        ca.repmat(h, 1, K),
        ca.repmat(T, 1, K),
    )
    theta, rcond, resid = reg.solve(S_all[:, -1])
    fn = ca.Function(
        "msd_window_estimate",
        [Y, U, h, T],
        [theta, rcond, resid],
        ["Y", "U", "h", "T"],
        ["theta", "rcond", "residual"],
    )
    _FN_CACHE[key] = fn
    return fn


@dataclass
class WindowSensitivity:
    """The estimate over one window and its Jacobians with respect to the record.

    Returned by :func:`window_sensitivity`.

    Parameters
    ----------
    theta : numpy.ndarray (p,)
        Estimate on the record itself (the linearisation point).
    Jy : numpy.ndarray (p, N, n)
        ``d theta / d y[k, i]`` (SI: parameter unit per m).
    Ju : numpy.ndarray (p, N, m)
        ``d theta / d u[k, i]`` (parameter unit per N).
    names : list of str
        Parameter names.
    dt, T : float
        Sample time and time normalisation (s).
    rcond : float
        Conditioning figure of the window's normal matrix.
    seconds : float
        Wall time of the Jacobians.
    """

    theta: np.ndarray
    Jy: np.ndarray
    Ju: np.ndarray
    names: list
    dt: float
    T: float
    rcond: float
    seconds: float = 0.0

    @property
    def n_samples(self) -> int:
        """Samples in the window."""
        return self.Jy.shape[1]

    def covariance(self, noise_y=0.0, noise_u=0.0, acf_y=None, acf_u=None) -> np.ndarray:
        """Predicted covariance of the estimate for additive noise independent between channels.

        Parameters
        ----------
        noise_y, noise_u : float
            Standard deviations of white noise on every position (m) and
            force (N) sample.
        acf_y, acf_u : array_like, optional
            Autocorrelation ``r[0], r[1], ...`` (m^2 or N^2 at lags 0, 1, ...
            samples; zero beyond) of coloured noise on every position /
            force channel, used instead of ``noise_y`` / ``noise_u``.  See
            :func:`ar1_acf`.

        Returns
        -------
        numpy.ndarray (p, p)
            ``sum_c J_c R_c J_c^T`` over the position and force channels.
        """
        cov = np.zeros((self.theta.size,) * 2)
        for J, sigma, acf in ((self.Jy, noise_y, acf_y), (self.Ju, noise_u, acf_u)):
            if acf is not None:
                cov += _coloured(J, _check_acf(acf))
            else:
                sigma = _check_sigma(sigma)
                if sigma > 0:
                    Jf = J.reshape(J.shape[0], -1)
                    cov += sigma**2 * (Jf @ Jf.T)
        return cov

    def std(self, noise_y=0.0, noise_u=0.0, acf_y=None, acf_u=None) -> np.ndarray:
        """Predicted standard deviation of every parameter.

        Parameters
        ----------
        noise_y, noise_u : float
            Standard deviations of white noise on the positions (m) and the
            forces (N).
        acf_y, acf_u : array_like, optional
            Autocorrelations of coloured noise instead (see
            :meth:`covariance`).

        Returns
        -------
        numpy.ndarray (p,)
            Square roots of the diagonal of :meth:`covariance`, SI units.
        """
        return np.sqrt(np.diag(self.covariance(noise_y, noise_u, acf_y, acf_u)))

    def first_order(self, dy=None, du=None) -> np.ndarray:
        """First-order change of the estimate for a change of the record.

        Parameters
        ----------
        dy : array_like (N, n), optional
            Change of the positions, m.
        du : array_like (N, m), optional
            Change of the forces, N.

        Returns
        -------
        numpy.ndarray (p,)
            ``Jy dy + Ju du``, SI units.
        """
        out = np.zeros(self.theta.size)
        for J, d in ((self.Jy, dy), (self.Ju, du)):
            if d is not None:
                d = np.asarray(d, dtype=float)
                if d.shape != J.shape[1:]:
                    raise InputError(f"perturbation has shape {d.shape}, expected {J.shape[1:]}")
                out += np.tensordot(J, d, axes=([1, 2], [0, 1]))
        return out


def window_sensitivity(reg: Regressors, t, y, u, T: float | None = None) -> WindowSensitivity:
    """Estimate and Jacobians over the whole record as one window.

    Parameters
    ----------
    reg : Regressors
        The estimator's regressors.
    t : array_like (N,)
        Uniform sample times, s.
    y : array_like (N, n)
        Positions, m (the linearisation point: usually noise-free).
    u : array_like (N, m)
        Forces, N.
    T : float, optional
        Time normalisation, s (default: the record's length, as
        :class:`~msd_casadi.AlgebraicEstimator` with ``window`` = that
        length).

    Returns
    -------
    WindowSensitivity
        The estimate and ``d theta / d y``, ``d theta / d u`` at every sample.

    Raises
    ------
    InputError
        A bad record.
    NotReadyError
        The estimate is not finite: the record does not excite every
        parameter (a subclass of :class:`~msd_casadi.InputError`).

    Examples
    --------
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import window_sensitivity
    >>> exp = msd.Experiment(dof=2, window=0.2)
    >>> sens = window_sensitivity(exp.regressors(), *exp.clean_record())
    >>> sens.Jy.shape, sens.Ju.shape
    ((7, 2001, 2), (7, 2001, 2))
    """
    t, y, u, dt = check_record(t, y, u)
    N = t.size
    if T is None:
        T = (N - 1) * dt
    fn = window_estimate_function(reg, N)
    p = reg.model.n_params
    t0 = time.perf_counter()
    args = [y.T, u.T, dt / T, T]
    theta, rcond, _ = fn(*args)
    theta = np.array(theta).ravel()
    if not np.all(np.isfinite(theta)):
        raise NotReadyError(
            f"the estimate over this window of {N} samples is not finite "
            f"(rcond {float(rcond):.2e}): the record does not excite every parameter",
            reason=Reason.INSUFFICIENT_EXCITATION.value,
        )
    rev = fn.reverse(1)
    zeros = [ca.DM.zeros(1, 1), ca.DM.zeros(1, 1)]
    Jy = np.empty((p, N, reg.model.n))
    Ju = np.empty((p, N, reg.model.n_inputs))
    for j in range(p):
        seed = np.zeros(p)
        seed[j] = 1.0
        out = rev(*args, theta, rcond, 0.0, seed, *zeros)
        Jy[j] = np.array(out[0]).T
        Ju[j] = np.array(out[1]).T
    return WindowSensitivity(
        theta=theta,
        Jy=Jy,
        Ju=Ju,
        names=list(reg.model.names),
        dt=dt,
        T=float(T),
        rcond=float(rcond),
        seconds=time.perf_counter() - t0,
    )


# -- coloured noise ------------------------------------------------------------------
def ar1_acf(sigma: float, rho: float, n_lags: int | None = None) -> np.ndarray:
    """Autocorrelation of a stationary AR(1) noise ``e_k = rho e_{k-1} + w_k``.

    Parameters
    ----------
    sigma : float
        Standard deviation of the noise.
    rho : float
        Correlation between consecutive samples, in [0, 1).
    n_lags : int, optional
        Number of lags; default where ``rho^l`` falls below 1e-12.

    Returns
    -------
    numpy.ndarray (n_lags,)
        ``sigma^2 rho^l`` for ``l = 0, 1, ...``.

    Examples
    --------
    >>> from msd_casadi.analysis import ar1_acf
    >>> ar1_acf(1.0, 0.5, n_lags=4).tolist()
    [1.0, 0.5, 0.25, 0.125]
    """
    if not 0 <= rho < 1:
        raise InputError(f"rho must be in [0, 1), got {rho!r}")
    if n_lags is None:
        n_lags = 1 if rho == 0 else int(np.ceil(np.log(1e-12) / np.log(rho))) + 1
    return sigma**2 * rho ** np.arange(n_lags)


def _check_sigma(sigma):
    if not (np.isscalar(sigma) and np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"noise standard deviation must be a number >= 0, got {sigma!r}")
    return float(sigma)


def _check_acf(acf):
    r = np.asarray(acf, dtype=float).reshape(-1)
    if (
        r.size == 0
        or not np.all(np.isfinite(r))
        or r[0] < 0
        or np.any(np.abs(r) > r[0] * (1 + 1e-12))
    ):
        raise InputError("an autocorrelation needs finite values with r[0] >= |r[l]|")
    return r


def _coloured(J, r):
    """sum over channels c of J_c R J_c^T with R the symmetric Toeplitz
    matrix of ``r``, by FFT convolution of the rows of J_c with r."""
    p, N, nch = J.shape
    L = min(r.size, N)
    kern = np.concatenate([r[L - 1 : 0 : -1], r[:L]])  # lags -(L-1) .. L-1
    nfft = 1 << int(np.ceil(np.log2(N + kern.size - 1)))
    Kf = np.fft.rfft(kern, nfft)
    cov = np.zeros((p, p))
    for c in range(nch):
        Jc = J[:, :, c]
        JR = np.fft.irfft(np.fft.rfft(Jc, nfft, axis=1) * Kf, nfft, axis=1)[:, L - 1 : L - 1 + N]
        cov += JR @ Jc.T
    return 0.5 * (cov + cov.T)


# -- prediction for an Experiment -------------------------------------------------------
@dataclass
class Prediction:
    """Predicted accuracy of one :class:`Experiment`, as :func:`predict` returns it.

    :attr:`bias` is the noise-free estimate's error against the true
    parameters (the quadrature's, or an unmodelled element's), ``std`` the
    predicted standard deviation from the noise (and quantisation); the
    ``rel_*`` figures are relative to the true parameters (to the estimate
    when the truth is unknown).

    Parameters
    ----------
    names : list of str
        Parameter names.
    truth : numpy.ndarray (p,) or None
        True parameters, if known.
    theta : numpy.ndarray (p,)
        The noise-free estimate.
    std : numpy.ndarray (p,)
        Predicted standard deviation, SI units.
    cov : numpy.ndarray (p, p)
        Predicted covariance.
    sensitivity : WindowSensitivity or None
        The Jacobians the prediction comes from (None for
        ``method="efficient"``, whose std is its IV step's covariance).
    """

    names: list
    truth: np.ndarray | None
    theta: np.ndarray
    std: np.ndarray
    cov: np.ndarray
    sensitivity: WindowSensitivity | None = field(repr=False)

    @property
    def reference(self):
        """The truth when known, else the estimate: what ``rel_*`` divide by."""
        return self.truth if self.truth is not None else self.theta

    @property
    def bias(self):
        """Noise-free estimate minus truth, SI units (zero when the truth is unknown)."""
        return self.theta - self.truth if self.truth is not None else np.zeros_like(self.theta)

    @property
    def rel_std(self):
        """Predicted relative standard deviation, ``std / |reference|``."""
        return self.std / np.abs(self.reference)

    @property
    def rel_bias(self):
        """Relative bias, ``bias / |reference|``."""
        return self.bias / np.abs(self.reference)

    @property
    def rel_rms(self):
        """Predicted relative RMS error, ``sqrt(bias^2 + std^2) / |reference|``."""
        return np.hypot(self.bias, self.std) / np.abs(self.reference)

    def table(self) -> str:
        """Text table: estimate, bias, predicted and relative std per parameter.

        Returns
        -------
        str
            One line per parameter, with its unit.
        """
        head = f"{'parameter':<16}{'estimate':>13}{'bias':>11}{'pred. std':>11}{'rel. std':>10}"
        lines = [head, "-" * len(head)]
        for j, nm in enumerate(self.names):
            lines.append(
                f"{nm + ' [' + unit_of(nm) + ']':<16}{self.theta[j]:>13.6g}"
                f"{self.bias[j]:>11.2e}{self.std[j]:>11.2e}{self.rel_std[j]:>10.2e}"
            )
        return "\n".join(lines)


_SENS_CACHE: dict = {}


def _predict_efficient(exp: Experiment) -> Prediction:
    """:func:`predict` for ``method="efficient"``: the estimate is the third
    window's (its first IV step, from the warm-up, the steady state's first
    estimate) on the noise-free record of three windows, and the std that
    step's first-order covariance at the true model (its fixed point), over
    one window (:func:`~msd_casadi.identification.efficient_covariance`)."""
    if exp.noise_y_rho > 0 or exp.noise_u > 0:
        raise InputError(
            "the prediction of method 'efficient' covers white position noise (and "
            "quantisation); with noise_y_rho or noise_u use monte_carlo"
        )
    t, y, u = exp.clean_record(windows=3)
    model = exp.get_model()
    est = AlgebraicEstimator(model, window=exp.window, settings=exp.settings)
    est.fit(t, y, u, verdict=False)
    W = exp.window_steps()
    truth = exp.true_theta()
    sigma = np.full(model.n, np.sqrt(exp.noise_y**2 + exp.quantization**2 / 12.0))
    th = truth if truth is not None else est.windows_[2].theta
    cov = efficient_covariance(
        model, est.dt, est.decimation_, th, y[2 * W : 3 * W + 1], u[2 * W : 3 * W + 1], sigma
    )
    return Prediction(
        names=list(model.names),
        truth=truth,
        theta=est.windows_[2].theta,
        std=np.sqrt(np.clip(np.diag(cov), 0, None)),
        cov=cov,
        sensitivity=None,
    )


def predict(experiment: Experiment, sens: WindowSensitivity | None = None) -> Prediction:
    """Predicted bias and standard deviation of every parameter for an experiment.

    White or AR(1) noise on the positions, white noise on the forces,
    quantisation as white noise of variance q^2 / 12.  The Jacobians of the
    benchmark's experiments are kept (the last four), so varying only the
    noise is cheap.

    Parameters
    ----------
    experiment : Experiment
        The experiment (checked).
    sens : WindowSensitivity, optional
        Jacobians already computed for the same record and estimator
        settings, to reuse.

    Returns
    -------
    Prediction
        Noise-free estimate, bias, predicted std and covariance.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> pred = msd.predict(msd.Experiment(dof=2, window=0.2, noise_y=1e-5))
    >>> {k: f"{v:.1e}" for k, v in msd.group_max(pred.names, pred.rel_std).items()}
    {'m': '1.2e-03', 'c': '2.1e-02', 'k': '2.0e-03'}
    """
    exp = experiment.check()
    if exp.settings.method == "efficient":
        return _predict_efficient(exp)
    if sens is None:
        key = None
        if exp.record is None and exp.model is None:  # the benchmark: Jacobians kept
            key = (
                exp.dof,
                exp.window,
                exp.dt,
                exp.settings.regressors_key(),  # "auto" resolved
                exp.seed,
                None if exp.theta is None else tuple(exp.true_theta()),
            )
            sens = _SENS_CACHE.pop(key, None)
            if sens is not None:
                _SENS_CACHE[key] = sens  # the most recently used last: evicted last
        if sens is None:
            t, y, u = exp.clean_record()
            sens = window_sensitivity(exp.regressors(), t, y, u, T=exp.window)
            if key is not None:
                if len(_SENS_CACHE) >= 4:
                    _SENS_CACHE.pop(next(iter(_SENS_CACHE)))
                _SENS_CACHE[key] = sens
    var_q = exp.quantization**2 / 12.0
    if exp.noise_y_rho > 0 and exp.noise_y > 0:
        acf = ar1_acf(exp.noise_y, exp.noise_y_rho)
        acf[0] += var_q
        cov = sens.covariance(noise_u=exp.noise_u, acf_y=acf)
    else:
        cov = sens.covariance(np.sqrt(exp.noise_y**2 + var_q), exp.noise_u)
    truth = exp.true_theta()
    return Prediction(
        names=sens.names,
        truth=truth,
        theta=sens.theta,
        std=np.sqrt(np.diag(cov)),
        cov=cov,
        sensitivity=sens,
    )
