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
(:mod:`msd_casadi.montecarlo`) at sigma = 1e-5 m and 1e-4 m on the 6-DOF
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
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from .errors import InputError
from .estimator import DEFAULTS, _regressors, check_record, check_settings
from .model import GROUND, Element, Model, Topology, chain
from .regressors import Regressors

__all__ = ["Experiment", "WindowSensitivity", "Prediction", "window_estimate_function",
           "window_sensitivity", "predict", "ar1_acf", "assert_accuracy", "unmodelled_spring",
           "sensitivity_table", "quantization_table", "format_sensitivity_table",
           "group_max", "plot_sensitivity"]


# -- the experiment ------------------------------------------------------------
@dataclass
class Experiment:
    """One identification experiment: what is measured, how, and how noisy.

    The default is the 6-DOF benchmark (:func:`msd_casadi.benchmark_record`)
    over one window of 0.5 s at h = 1e-4 s.  Every field is plain data, so
    an Experiment travels to worker processes and Dask workers as is.

    Parameters
    ----------
    dof : int, default 6
        Carriages of the benchmark chain (6: the benchmark parameters; other
        values: :func:`msd_casadi.random_chain_theta` of ``seed``).
    window : float, default 0.5
        Estimation window T (s): the estimate is the one at the end of the
        first window, from samples ``0 .. round(T / dt)``.
    dt : float, default 1e-4
        Sample time (s).
    noise_y, noise_u : float
        Standard deviations of white Gaussian noise on the measured positions
        (m) and forces (N).
    noise_y_rho : float, default 0
        Coloured position noise: first-order autoregressive with this
        correlation between consecutive samples (0: white), stationary with
        standard deviation ``noise_y`` (see :func:`ar1_acf`).
    nu, filter_rate, weight_power, modulation :
        Extra integrations, filter rate (rad/s), row-weight power and
        modulating function of the estimator (defaults: the estimator's, ``msd_casadi.estimator.DEFAULTS``).
    quadrature : {"am4", "trapezoid"}
    quantization : float, default 0
        ADC step q on the positions (m); 0: none.  Predictions treat it as
        white noise of variance q^2 / 12; the Monte Carlo quantises for real
        (with a random grid offset per run and channel).
    seed : int, default 0
        Seed of the benchmark's excitation phases and initial state (not of
        the noise: the Monte Carlo has its own seed).
    theta : array_like, optional
        True parameters (default: the benchmark's, see ``dof``).
    theta_spread : float, default 0
        Monte Carlo only: relative standard deviation of a Gaussian draw of
        the true parameters per run (the plant is simulated again per run).
    record : tuple (t, y, u), optional
        A user's noise-free record instead of the benchmark (``dof``,
        ``seed`` and ``theta_spread`` are then unused; ``theta`` should be
        given for biases).  Only its first window is used.
    model : Model, optional
        Model to estimate with (default: the chain of ``dof`` carriages).
    backend : {"auto", "vm", "jit"}, default "auto"
        Batch backend of the estimator in the Monte Carlo: CasADi's virtual
        machine, or the same Functions compiled just in time (about 3.5x
        faster per run); "auto" compiles when a C compiler is found and
        every worker has at least 100 runs.
    """

    dof: int = 6
    window: float = 0.5
    dt: float = 1e-4
    noise_y: float = 0.0
    noise_u: float = 0.0
    noise_y_rho: float = 0.0
    nu: int = DEFAULTS["extra_integrations"]
    quadrature: str = "am4"
    filter_rate: float = DEFAULTS["filter_rate"]
    weight_power: float = DEFAULTS["weight_power"]
    modulation: str = DEFAULTS["modulation"]
    quantization: float = 0.0
    seed: int = 0
    theta: object = None
    theta_spread: float = 0.0
    record: object = None
    model: object = None
    backend: str = "auto"

    def check(self) -> "Experiment":
        """Validate the fields; raises :class:`InputError` naming the problem."""
        if int(self.dof) != self.dof or self.dof < 1:
            raise InputError(f"dof must be an integer >= 1, got {self.dof!r}")
        for name in ("window", "dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive number of seconds, got {v!r}")
        for name in ("noise_y", "noise_u", "quantization", "theta_spread"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be a number >= 0, got {v!r}")
        if not (isinstance(self.noise_y_rho, (int, float, np.floating)) and 0 <= self.noise_y_rho < 1):
            raise InputError(f"noise_y_rho must be in [0, 1), got {self.noise_y_rho!r}")
        check_settings(self.nu, self.quadrature, self.filter_rate, self.weight_power,
                       self.modulation, nu_name="nu (extra integrations)")
        if self.backend not in ("vm", "jit", "auto"):
            raise InputError(f"backend must be 'vm', 'jit' or 'auto', got {self.backend!r}")
        if self.record is None:
            if self.window < 8 * self.dt:
                raise InputError(f"window {self.window} s is shorter than 8 samples of {self.dt} s")
        elif self.theta_spread > 0:
            raise InputError("theta_spread needs the built-in benchmark (no record given)")
        if self.model is not None and not isinstance(self.model, Model):
            raise InputError(f"model must be a msd_casadi Model, got {type(self.model).__name__}")
        return self

    # -- derived ------------------------------------------------------------
    def get_model(self) -> Model:
        if self.model is not None:
            return self.model
        if self.record is not None:
            y = np.asarray(self.record[1])
            return chain(y.shape[1] if y.ndim == 2 else 1)
        return chain(int(self.dof))

    def true_theta(self) -> np.ndarray | None:
        if self.theta is not None:
            return np.asarray(self.theta, dtype=float).reshape(-1)
        if self.record is not None:
            return None
        from .examples import BENCHMARK_THETA, random_chain_theta
        return BENCHMARK_THETA.copy() if self.dof == 6 else random_chain_theta(int(self.dof), self.seed)

    def window_steps(self) -> int:
        return int(round(self.window / self.dt))

    def clean_record(self, theta=None):
        """Noise-free ``(t, y, u)`` of the first window (``N = W + 1`` samples).

        ``theta`` overrides the true parameters (benchmark only)."""
        if self.record is not None:
            t, y, u, dt = check_record(*self.record)
            W = int(round(self.window / dt))
            if W + 1 > t.size:
                raise InputError(f"window {self.window} s is longer than the record "
                                 f"({t[-1] - t[0]:.6g} s)")
            if W < 8:
                raise InputError(f"window {self.window} s is only {W} samples of {dt} s")
            return t[:W + 1] - t[0], y[:W + 1], u[:W + 1]
        from .examples import benchmark_record
        th = self.true_theta() if theta is None else np.asarray(theta, dtype=float)
        rec = benchmark_record(duration=self.window_steps() * self.dt, dt=self.dt,
                               seed=self.seed, n=int(self.dof), theta=th)
        return rec.t, rec.x, rec.u

    def regressors(self) -> Regressors:
        return _regressors(self.get_model(), int(self.nu), self.quadrature,
                           float(self.filter_rate), float(self.weight_power), self.modulation)


# -- the estimate as a Function of the record ----------------------------------
_FN_CACHE: dict = {}


def window_estimate_function(reg: Regressors, N: int) -> ca.Function:
    """The estimate at the end of a window of ``N`` samples as one Function.

    ``msd_window_estimate(Y[n x N], U[m x N], h, T) -> theta[p], rcond, residual``
    with ``h = dt / T`` and ``T`` the time normalisation (the window length
    in :class:`AlgebraicEstimator`).  An MX graph: ``init`` on the first
    sample, ``start`` for the first ``n_start`` steps, then ``step`` over the
    remaining ``N - 1 - n_start`` samples as one ``mapaccum`` node, then
    ``solve``; reverse-mode derivatives cost one sweep per output.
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
    S = reg.init(Y[:, 0], U[:, 0])
    for s in range(reg.n_start):
        S = reg.start(S, Y[:, s + 1], U[:, s + 1], s, h, T)
    K = N - 1 - reg.n_start
    s_idx = ca.DM(np.arange(reg.n_start, reg.n_start + K, dtype=float)).T
    S_all = reg.step.mapaccum(K)(S, Y[:, reg.n_start + 1:], U[:, reg.n_start + 1:], s_idx,
                                  ca.repmat(h, 1, K), ca.repmat(T, 1, K))
    theta, rcond, resid = reg.solve(S_all[:, -1])
    fn = ca.Function("msd_window_estimate", [Y, U, h, T], [theta, rcond, resid],
                     ["Y", "U", "h", "T"], ["theta", "rcond", "residual"])
    _FN_CACHE[key] = fn
    return fn


@dataclass
class WindowSensitivity:
    """The estimate over one window and its Jacobians with respect to the record.

    Attributes
    ----------
    theta : numpy.ndarray (p,)
        Estimate on the record itself (the linearisation point).
    Jy : numpy.ndarray (p, N, n)
        ``d theta / d y[k, i]`` (SI: parameter unit per m).
    Ju : numpy.ndarray (p, N, m)
        ``d theta / d u[k, i]`` (parameter unit per N).
    names : list of str
    dt, T : float
        Sample time and time normalisation (s).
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
        return self.Jy.shape[1]

    def covariance(self, noise_y=0.0, noise_u=0.0, acf_y=None, acf_u=None) -> np.ndarray:
        """Predicted covariance (p x p) of the estimate for additive noise
        independent between channels.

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
        """Predicted standard deviation of every parameter (SI units)."""
        return np.sqrt(np.diag(self.covariance(noise_y, noise_u, acf_y, acf_u)))

    def first_order(self, dy=None, du=None) -> np.ndarray:
        """First-order change of the estimate for a change ``dy`` (N, n) of
        the positions and ``du`` (N, m) of the forces."""
        out = np.zeros(self.theta.size)
        for J, d in ((self.Jy, dy), (self.Ju, du)):
            if d is not None:
                d = np.asarray(d, dtype=float)
                if d.shape != J.shape[1:]:
                    raise InputError(f"perturbation has shape {d.shape}, expected {J.shape[1:]}")
                out += np.tensordot(J, d, axes=([1, 2], [0, 1]))
        return out


def window_sensitivity(reg: Regressors, t, y, u, T: float | None = None) -> WindowSensitivity:
    """Estimate and Jacobians over the whole record ``t, y, u`` as one window.

    ``T`` is the time normalisation (default: the record's length, as
    :class:`AlgebraicEstimator` with ``window`` = that length).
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
        raise InputError("the estimate on this record is not finite: the window does not excite "
                         "every parameter")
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
    return WindowSensitivity(theta=theta, Jy=Jy, Ju=Ju, names=list(reg.model.names), dt=dt,
                             T=float(T), rcond=float(rcond), seconds=time.perf_counter() - t0)


# -- coloured noise ------------------------------------------------------------------
def ar1_acf(sigma: float, rho: float, n_lags: int | None = None) -> np.ndarray:
    """Autocorrelation of a stationary AR(1) noise ``e_k = rho e_{k-1} + w_k``
    of standard deviation ``sigma``: ``sigma^2 rho^|l|``, truncated where it
    falls below 1e-12 of ``sigma^2`` (or at ``n_lags``)."""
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
    if r.size == 0 or not np.all(np.isfinite(r)) or r[0] < 0 or np.any(np.abs(r) > r[0] * (1 + 1e-12)):
        raise InputError("an autocorrelation needs finite values with r[0] >= |r[l]|")
    return r


def _coloured(J, r):
    """sum over channels c of J_c R J_c^T with R the symmetric Toeplitz
    matrix of ``r``, by FFT convolution of the rows of J_c with r."""
    p, N, nch = J.shape
    L = min(r.size, N)
    kern = np.concatenate([r[L - 1:0:-1], r[:L]])  # lags -(L-1) .. L-1
    nfft = 1 << int(np.ceil(np.log2(N + kern.size - 1)))
    Kf = np.fft.rfft(kern, nfft)
    cov = np.zeros((p, p))
    for c in range(nch):
        Jc = J[:, :, c]
        JR = np.fft.irfft(np.fft.rfft(Jc, nfft, axis=1) * Kf, nfft, axis=1)[:, L - 1:L - 1 + N]
        cov += JR @ Jc.T
    return 0.5 * (cov + cov.T)


# -- prediction for an Experiment -------------------------------------------------------
@dataclass
class Prediction:
    """Predicted accuracy of one :class:`Experiment`.

    ``theta`` is the noise-free estimate, ``bias`` its error against the
    true parameters (the quadrature's, or an unmodelled element's), ``std``
    the predicted standard deviation from the noise (and quantisation);
    ``rel_*`` are relative to the true parameters (to the estimate when the
    truth is unknown).
    """

    names: list
    truth: np.ndarray | None
    theta: np.ndarray
    std: np.ndarray
    cov: np.ndarray
    sensitivity: WindowSensitivity = field(repr=False)

    @property
    def reference(self):
        return self.truth if self.truth is not None else self.theta

    @property
    def bias(self):
        return self.theta - self.truth if self.truth is not None else np.zeros_like(self.theta)

    @property
    def rel_std(self):
        return self.std / np.abs(self.reference)

    @property
    def rel_bias(self):
        return self.bias / np.abs(self.reference)

    @property
    def rel_rms(self):
        """Predicted relative RMS error, sqrt(bias^2 + std^2) / |theta|."""
        return np.hypot(self.bias, self.std) / np.abs(self.reference)

    def table(self) -> str:
        from .plots import unit_of
        head = f"{'parameter':<16}{'estimate':>13}{'bias':>11}{'pred. std':>11}{'rel. std':>10}"
        lines = [head, "-" * len(head)]
        for j, nm in enumerate(self.names):
            lines.append(f"{nm + ' [' + unit_of(nm) + ']':<16}{self.theta[j]:>13.6g}"
                         f"{self.bias[j]:>11.2e}{self.std[j]:>11.2e}{self.rel_std[j]:>10.2e}")
        return "\n".join(lines)


_SENS_CACHE: dict = {}


def predict(experiment: Experiment, sens: WindowSensitivity | None = None) -> Prediction:
    """Predicted bias and standard deviation of every parameter for an
    :class:`Experiment` (white or AR(1) noise on the positions, white noise
    on the forces, quantisation as white noise of variance q^2 / 12).  Pass ``sens`` to reuse Jacobians
    already computed for the same record and estimator settings."""
    exp = experiment.check()
    if sens is None:
        key = None
        if exp.record is None and exp.model is None:  # the benchmark: Jacobians kept
            key = (exp.dof, exp.window, exp.dt, exp.nu, exp.quadrature, exp.filter_rate,
                   exp.weight_power, exp.regressors().modulation, exp.seed,  # "auto" resolved
                   None if exp.theta is None else tuple(exp.true_theta()))
            sens = _SENS_CACHE.get(key)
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
    return Prediction(names=sens.names, truth=truth, theta=sens.theta,
                      std=np.sqrt(np.diag(cov)), cov=cov, sensitivity=sens)


def group_max(names, values) -> dict:
    """Maximum of |values| over the masses, dampers and springs (and any
    other parameters under their own names)."""
    out: dict = {}
    for nm, v in zip(names, np.abs(np.asarray(values, dtype=float))):
        key = nm[0] if nm[0] in "mck" else nm
        out[key] = max(out.get(key, 0.0), float(v))
    return out


# -- accuracy assertions for users' tests ---------------------------------------------------
def assert_accuracy(model_or_dof=6, *, window: float = 0.5, dt: float = 1e-4,
                    noise_y: float = 0.0, noise_u: float = 0.0, rel_std: dict | None = None,
                    rel_bias: dict | None = None, nu: int = DEFAULTS["extra_integrations"],
                    quadrature: str = "am4", filter_rate: float = DEFAULTS["filter_rate"],
                    weight_power: float = DEFAULTS["weight_power"],
                    modulation: str = DEFAULTS["modulation"],
                    quantization: float = 0.0, theta=None, record=None, seed: int = 0,
                    runs: int = 0, mc_seed: int = 0, n_workers: int | None = None):
    """Assert that a configuration meets an accuracy spec; one line in a pytest.

    Parameters
    ----------
    model_or_dof : int or Model
        Carriages of the benchmark chain (int), or the model to estimate with
        (then give ``record`` and ``theta``).
    window, dt, noise_y, noise_u, nu, quadrature, filter_rate, weight_power, modulation,
    quantization, seed
        The experiment (see :class:`Experiment`).
    rel_std : dict
        Required relative standard deviation per parameter: keys are
        parameter names (``"k4"``) or first letters (``"m"``, ``"c"``,
        ``"k"``: every parameter of that kind); a name beats a letter.
    rel_bias : dict, optional
        Required relative bias of the noise-free estimate, same keys.
    record : tuple (t, y, u), optional
        Noise-free record of your own experiment (default: the benchmark).
    theta : array_like, optional
        True parameters of ``record`` (needed for ``rel_bias``).
    runs : int, default 0
        If > 0, also run that many Monte Carlo realisations and require the
        *measured* relative RMS error (bias included) to meet ``rel_std``.

    Returns
    -------
    Prediction
        (and, with ``runs``, its ``monte_carlo`` attribute holds the
        :class:`~msd_casadi.montecarlo.MonteCarloResult`).

    Raises
    ------
    AssertionError
        With a table of every parameter: required, predicted (and measured)
        figures, and which fail.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> _ = msd.assert_accuracy(6, window=0.5, dt=1e-4, noise_y=1e-5,
    ...                         rel_std={"m": 2e-3, "c": 3e-2, "k": 2e-3})
    """
    if not rel_std and not rel_bias:
        raise InputError("give rel_std and/or rel_bias: e.g. rel_std={'m': 2e-3, 'c': 3e-2, 'k': 2e-3}")
    kw = dict(window=window, dt=dt, noise_y=noise_y, noise_u=noise_u, nu=nu, quadrature=quadrature,
              filter_rate=filter_rate, weight_power=weight_power, modulation=modulation,
              quantization=quantization, seed=seed, theta=theta, record=record)
    if isinstance(model_or_dof, Model):
        if record is None:
            raise InputError("with a Model, give record=(t, y, u) of its noise-free experiment")
        exp = Experiment(model=model_or_dof, **kw)
    else:
        exp = Experiment(dof=model_or_dof, **kw)
    exp.check()
    pred = predict(exp)
    names = pred.names
    req_std = _spec(rel_std, names, "rel_std")
    req_bias = _spec(rel_bias, names, "rel_bias")
    if req_bias is not None and pred.truth is None:
        raise InputError("rel_bias needs the true parameters: pass theta=")
    mc = None
    if runs:
        from .montecarlo import monte_carlo
        mc = monte_carlo(exp, runs=runs, seed=mc_seed, n_workers=n_workers, progress=False)
        pred.monte_carlo = mc
    fails = []
    head = f"{'parameter':<10}{'req. std':>10}{'pred. std':>11}"
    if mc is not None:
        head += f"{'MC rms':>10}"
    if req_bias is not None:
        head += f"{'req. bias':>11}{'bias':>10}"
    lines = [head + "  result", "-" * (len(head) + 8)]
    for j, nm in enumerate(names):
        ok = True
        line = f"{nm:<10}"
        line += f"{_fmt(None if req_std is None else req_std[j]):>10}{pred.rel_std[j]:>11.2e}"
        if req_std is not None and np.isfinite(req_std[j]):
            ok &= bool(pred.rel_std[j] <= req_std[j])
        if mc is not None:
            line += f"{mc.rel_rms[j]:>10.2e}"
            if req_std is not None and np.isfinite(req_std[j]):
                ok &= bool(mc.rel_rms[j] <= req_std[j])
        if req_bias is not None:
            line += f"{_fmt(req_bias[j]):>11}{abs(pred.rel_bias[j]):>10.2e}"
            if np.isfinite(req_bias[j]):
                ok &= bool(abs(pred.rel_bias[j]) <= req_bias[j])
        lines.append(line + ("  ok" if ok else "  FAIL"))
        if not ok:
            fails.append(nm)
    if fails:
        raise AssertionError(
            f"accuracy spec not met for {', '.join(fails)} (window {exp.window:g} s, dt {exp.dt:g} s, "
            f"noise_y {exp.noise_y:g} m, noise_u {exp.noise_u:g} N, nu {exp.nu}; relative "
            "figures)\n" + "\n".join(lines))
    return pred


def _spec(spec, names, label):
    if spec is None:
        return None
    if not isinstance(spec, dict):
        raise InputError(f"{label} must be a dict like {{'m': 2e-3, 'k4': 1e-3}}, got {spec!r}")
    known = set(names) | {nm[0] for nm in names}
    for key, v in spec.items():
        if key not in known:
            raise InputError(f"{label} key {key!r} is neither a parameter name nor a kind "
                             f"({', '.join(sorted({nm[0] for nm in names}))})")
        if not (np.isscalar(v) and np.isfinite(v) and v > 0):
            raise InputError(f"{label}[{key!r}] must be a positive number, got {v!r}")
    return np.array([spec.get(nm, spec.get(nm[0], np.inf)) for nm in names], dtype=float)


def _fmt(v):
    return "-" if v is None or not np.isfinite(v) else f"{v:.2e}"


# -- tables: sample time, window, integrations, quantisation, unmodelled element -----------
def sensitivity_table(experiment: Experiment, vary: str, values) -> list[dict]:
    """Predicted bias and std of the estimate as one setting of an
    experiment varies.

    ``vary`` is a field of :class:`Experiment` (``"dt"``, ``"window"``,
    ``"nu"``, ``"quantization"``, ``"noise_y"``...); one Jacobian per value.
    Returns rows ``{"value", "rel_bias": {m, c, k}, "rel_std": {m, c, k},
    "seconds"}`` (max over each kind of parameter).
    """
    rows = []
    cache = {}
    for v in values:
        exp = replace(experiment, **{vary: v}).check()
        key = (exp.dt, exp.window, exp.nu, exp.quadrature, exp.seed, exp.dof)
        t0 = time.perf_counter()
        pred = predict(exp, cache.get(key))
        cache[key] = pred.sensitivity
        rows.append(dict(value=v, rel_bias=group_max(pred.names, pred.rel_bias),
                         rel_std=group_max(pred.names, pred.rel_std),
                         seconds=time.perf_counter() - t0))
    return rows


def format_sensitivity_table(rows, label: str) -> str:
    """Markdown table of :func:`sensitivity_table` (or of the other tables)."""
    keys = [k for k in ("m", "c", "k") if k in rows[0]["rel_bias"]]
    groups = [c for c in ("rel_bias", "rel_std", "mc_std", "mc_rms", "first_order") if c in rows[0]]
    title = {"rel_bias": "bias", "rel_std": "std", "mc_std": "MC std", "mc_rms": "MC rms",
             "first_order": "1st-order bias"}
    cols = [f"{title[c]} {k}" for c in groups for k in keys]
    if "residual" in rows[0]:
        cols.append("fit residual")
    lines = [f"| {label} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for r in rows:
        vals = [r[c][k] for c in groups for k in keys]
        if "residual" in r:
            vals.append(r["residual"])
        lines.append(f"| {r['value']:g} | " + " | ".join(f"{v:.2e}" for v in vals) + " |")
    return "\n".join(lines)


def quantization_table(experiment: Experiment, steps, runs: int = 50, seed: int = 0,
                       n_workers: int | None = None) -> list[dict]:
    """ADC quantisation of the positions: predicted std with the white-noise
    model (variance q^2 / 12) against a Monte Carlo of actual quantisation
    (random grid offset per run and channel, plus the experiment's own
    noise).  Rows as :func:`sensitivity_table` plus ``mc_std`` and ``mc_rms``
    (relative, max per kind) and ``ratio`` (MC std / predicted, per
    parameter)."""
    from .montecarlo import monte_carlo

    rows = []
    sens = None
    for q in steps:
        exp = replace(experiment, quantization=float(q)).check()
        pred = predict(exp, sens)
        sens = pred.sensitivity
        mc = monte_carlo(exp, runs=runs, seed=seed, n_workers=n_workers, progress=False)
        rows.append(dict(value=q, rel_bias=group_max(pred.names, pred.rel_bias),
                         rel_std=group_max(pred.names, pred.rel_std),
                         mc_std=group_max(pred.names, mc.std / np.abs(pred.reference)),
                         mc_rms=group_max(pred.names, mc.rel_rms),
                         ratio=mc.std / pred.std))
    return rows


def unmodelled_spring(experiment: Experiment, k_extra, between=(1, 3)) -> list[dict]:
    """Bias from an unmodelled spring: the true plant is the chain plus a
    spring of stiffness ``k_extra`` (N/m) between carriages ``between``
    (0-based; default carriages 2 and 4), the estimate uses the chain model.

    For every value: ``rel_bias`` (actual, from the simulated record, max per
    kind), ``first_order`` (the Jacobian applied to the change of the
    positions, ``Jy dy``, plus the noise-free bias) and ``residual`` (the
    estimator's relative fit residual, its model-error indicator).
    Benchmark experiments only.
    """
    from .examples import benchmark_record
    from .simulate import multisine, simulate

    exp = experiment.check()
    if exp.record is not None:
        raise InputError("unmodelled_spring simulates the benchmark: no record may be given")
    n = int(exp.dof)
    a, b = between
    if not (0 <= a < n and 0 <= b < n and a != b):
        raise InputError(f"between={between!r}: two different carriages in 0..{n - 1}")
    truth = exp.true_theta()
    t, y0, u = exp.clean_record()
    reg = exp.regressors()
    sens = window_sensitivity(reg, t, y0, u, T=exp.window)
    x0 = benchmark_record(duration=2 * exp.dt, dt=exp.dt, seed=exp.seed, n=n, theta=truth).x0
    fn = window_estimate_function(reg, t.size)
    rows = []
    names = sens.names
    for k in k_extra:
        elements = [Element("damper", i, GROUND, name=f"c{i + 1}") for i in range(n)]
        elements += [Element("spring", i - 1 if i >= 1 else GROUND, i if i < n else GROUND,
                             name=f"k{i + 1}") for i in range(n + 1)]
        elements.append(Element("spring", a, b, value=float(k)))
        plant = Topology(n, elements=elements).build()
        rec = simulate(plant, truth, t, lambda tt: multisine(tt, n, seed=exp.seed), x0=x0,
                       oversample=8)
        th, _, resid = fn(rec.x.T, u.T, exp.dt / exp.window, exp.window)
        th = np.array(th).ravel()
        fo = sens.theta + sens.first_order(dy=rec.x - y0)
        rows.append(dict(value=float(k), rel_bias=group_max(names, th / truth - 1),
                         first_order=group_max(names, fo / truth - 1),
                         residual=float(resid), theta=th, theta_first_order=fo))
    return rows


# -- figure ------------------------------------------------------------------------------
def plot_sensitivity(names, value, pred_std, mc_std=None, crlb_std=None, samples=None,
                     param=None, centre=None, path=None, runs=0):
    """Relative standard deviation per parameter (predicted; Monte Carlo with
    its 95 % interval; Cramer-Rao bound) and a histogram of one parameter's
    Monte Carlo estimates against the predicted normal density.  Returns the
    Figure (saved to ``path`` if given)."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from .plots import unit_of

    value = np.abs(np.asarray(value, dtype=float))
    x = np.arange(len(names))
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [2.2, 1]})
    ax.semilogy(x - 0.12, pred_std / value, "o", color="C0", label="predicted (CasADi AD)")
    if mc_std is not None:
        rel = mc_std / value
        half = 1.96 / np.sqrt(2.0 * max(runs - 1, 1))  # relative standard error of a std
        ax.errorbar(x + 0.12, rel, yerr=[rel * (1 - 1 / (1 + half)), rel * half], fmt="s",
                    color="C1", ms=4, capsize=2, label=f"Monte Carlo ({runs} runs, 95 %)")
    if crlb_std is not None:
        ax.semilogy(x, np.asarray(crlb_std) / value, "_", color="k", ms=14, mew=2,
                    label="Cramer-Rao bound")
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=60, fontsize=8)
    ax.set_xlabel("parameter")
    ax.set_ylabel("relative standard deviation [-]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("Standard deviation of the estimate")
    if param is not None:
        j = list(names).index(param)
        unit = unit_of(param)
        if samples is not None:
            s = np.asarray(samples, dtype=float)
            s = s[np.isfinite(s)]
            axh.hist(s, bins=max(10, int(np.sqrt(s.size))), density=True, color="C1", alpha=0.6,
                     label="Monte Carlo")
        c = centre if centre is not None else value[j]
        sd = pred_std[j]
        g = np.linspace(c - 4 * sd, c + 4 * sd, 200)
        axh.plot(g, np.exp(-0.5 * ((g - c) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)), color="C0",
                 label="predicted normal")
        axh.set_xlabel(f"{param} [{unit}]")
        axh.set_ylabel(f"density [1/({unit})]")
        axh.legend(fontsize=8)
        axh.grid(alpha=0.3)
        axh.set_title(f"Estimates of {param}")
    else:
        axh.set_axis_off()
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig
