"""The on-line algebraic estimator: streaming and batch, from the same Functions.

The estimator accumulates the integral normal equations of the identity
``P(t) theta = Q(t)`` (see :mod:`msd_casadi.identification`)

    A(t) = int_{t0}^{t} P^T P,   b(t) = int_{t0}^{t} P^T Q,   A theta = b

and reports an estimate as soon as ``A`` is well enough conditioned: the
*algebraic persisting-excitation condition*.  Before that it says "not
ready" and returns no numbers (NaN).

Conditioning figure: ``rcond``, the ratio of the smallest to the largest
pivot of the LDL^T factorisation of the Jacobi-equilibrated normal matrix
``D^-1/2 A D^-1/2`` (``D = diag(A)``); ``1 / rcond`` estimates its condition
number.  The estimate is ready when ``rcond > min_rcond``.

Windows: with ``window = T_w`` the chains restart every ``T_w`` seconds
(windows share their boundary sample), which bounds the growth of the
``tau^k``-weighted integrals and follows parameters that change.  With
``hold=True`` (default) the reported estimate is the last completed window's
while a new window fills; before any window has completed it is the
current window's, as soon as that is ready.  With ``hold=False`` a new
window's estimate replaces the old one as soon as it is ready.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io import check_record
from ..model import Model, chain
from ..toolchain import c_compiler
from ._batch import BLOCK, BlockRunner, block_function
from ._regressors import MODULATIONS, Regressors

__all__ = [
    "AlgebraicEstimator",
    "StepResult",
    "WindowResult",
    "NOT_READY",
    "READY",
    "DEFAULTS",
    "PLAIN",
]

#: Defaults of the real-time estimator (Python, batch and generated C); the
#: study behind them is benchmarks/defaults_study.py (benchmarks/README.md).
DEFAULTS = dict(
    extra_integrations=1, filter_rate=2 * np.pi * 10, weight_power=0.0, modulation="auto"
)
#: The plain estimator of the paper's identity: pure integrators, no extra
#: integration, unweighted rows (``AlgebraicEstimator(**PLAIN)``).
PLAIN = dict(extra_integrations=0, filter_rate=0.0, weight_power=0.0, modulation="tau2")

NOT_READY = 0
READY = 1


def check_settings(
    extra_integrations,
    quadrature,
    filter_rate,
    weight_power,
    modulation="tau2",
    nu_name: str = "extra_integrations",
):
    """Validate the estimator's settings (AlgebraicEstimator, the generated C,
    the sensitivity experiments); raises :class:`InputError` naming the
    problem."""

    def number(v):
        return isinstance(v, (int, float, np.integer, np.floating)) and bool(np.isfinite(v))

    if not (
        number(extra_integrations)
        and int(extra_integrations) == extra_integrations
        and extra_integrations >= 0
    ):
        raise InputError(f"{nu_name} must be an integer >= 0, got {extra_integrations!r}")
    if quadrature not in ("am4", "trapezoid"):
        raise InputError(f"quadrature must be 'am4' or 'trapezoid', got {quadrature!r}")
    if not (number(filter_rate) and filter_rate >= 0):
        raise InputError(f"filter_rate must be a number >= 0 (rad/s), got {filter_rate!r}")
    if not (number(weight_power) and weight_power >= 0):
        raise InputError(f"weight_power must be a number >= 0, got {weight_power!r}")
    if modulation not in ("auto",) + MODULATIONS:
        raise InputError(
            f"modulation must be 'auto' or one of {', '.join(map(repr, MODULATIONS))}, "
            f"got {modulation!r}"
        )
    if modulation == "exp" and filter_rate == 0:
        raise InputError(
            "modulation 'exp' takes its rate from the filters: it needs filter_rate > 0"
        )


@dataclass(frozen=True)
class StepResult:
    """What :meth:`AlgebraicEstimator.update` returns at every sample.

    Attributes
    ----------
    t : float
        Time of the sample, s (from the first sample).
    theta : numpy.ndarray
        Reported estimate (SI units); all NaN when not ready.
    status : int
        :data:`READY` or :data:`NOT_READY`.
    rcond : float
        Conditioning figure of the current window's normal matrix.
    theta_window : numpy.ndarray
        The current window's own latest ready estimate (NaN if none yet).
    window : int
        Index of the current window.
    """

    t: float
    theta: np.ndarray
    status: int
    rcond: float
    theta_window: np.ndarray
    window: int

    @property
    def ready(self) -> bool:
        return self.status == READY


@dataclass
class WindowResult:
    """Final estimate of one estimation window."""

    t_start: float
    t_end: float
    theta: np.ndarray
    rcond: float
    ready: bool
    t_ready: float | None


@dataclass
class _Policy:
    """Reporting state shared by the streaming and the batch paths."""

    p: int
    hold: bool
    theta_window: np.ndarray | None = None
    last_good: np.ndarray | None = None

    def block(self, theta, ready):
        """Reported estimates and statuses for K consecutive samples of one
        window; ``theta`` (K, p), ``ready`` (K,) bool."""
        K = ready.size
        idx = np.maximum.accumulate(np.where(ready, np.arange(K), -1))
        if self.theta_window is None:
            prev = np.full(self.p, np.nan)
        else:
            prev = self.theta_window
        win = np.where((idx >= 0)[:, None], theta[np.maximum(idx, 0)], prev[None, :])
        fallback = self.last_good if self.last_good is not None else np.full(self.p, np.nan)
        if self.hold and self.last_good is not None:
            rep = np.broadcast_to(fallback, (K, self.p)).copy()
        else:
            rep = np.where(np.isfinite(win).all(axis=1)[:, None], win, fallback[None, :])
        if idx[-1] >= 0:
            self.theta_window = theta[idx[-1]].copy()
        status = np.where(np.isfinite(rep).all(axis=1), READY, NOT_READY).astype(np.int8)
        return rep, status, win

    def end_window(self):
        """Close the current window; returns the estimate now reported."""
        if self.theta_window is not None:
            self.last_good = self.theta_window
        self.theta_window = None
        return self.last_good


class AlgebraicEstimator:
    """On-line algebraic estimator of mass, damping and stiffness.

    Parameters
    ----------
    model : Model, optional
        Mechanical model; default: the chain of as many carriages as the data
        has positions (inferred at the first :meth:`fit` or :meth:`update`).
    dt : float, optional
        Sample time for streaming use (s).  :meth:`fit` takes it from ``t``.
    window : float, optional
        Window length T_w (s): restart the chains every T_w.  None: one
        window for the whole record.
    extra_integrations : int, default 1
        ``nu``: extra integrations (or filters) of both sides; the chains
        have ``nu + 2`` levels.  With ``nu = 0`` the mass channel contains
        the raw sample ``tau^2 x``, whose noise biases short windows.
    filter_rate : float, default 2 pi 10 rad/s
        Rate l of the chains' low-pass filters ``1/(s + l)`` in place of the
        integrators ``1/s`` (0: pure integrators, the paper's identity).
        The identity stays exact (initial conditions still cancel); the
        chains forget noise at rate l instead of accumulating it, so long
        windows no longer lose accuracy.  Put l near the lowest frequency of
        interest of the excitation and response (the benchmark: modes and
        forcing 3-50 Hz).
    modulation : {"auto", "exp", "tau2"}, default "auto"
        The function phi(tau) every row of the model is multiplied by before
        filtering; phi(0) = phi'(0) = 0 is what removes the unknown initial
        position and velocity.  ``"tau2"``: the paper's tau^2 (two
        s-derivatives).  ``"exp"``: ``1 - (1 + l tau) e^(-l tau)`` with l the
        filter rate, which rises to 1 within a few 1/l and then weights every
        later sample equally; tau^2 keeps discounting the start of the
        window.  ``"auto"``: exp with filters, tau2 without.
    weight_power : float, default 0
        Rows enter the normal equations with weight
        ``1 / max(tau / T, 0.1)^q`` (0: unweighted).  With tau^2 modulation
        the equation error's variance grows like ``tau^4``, so q = 4 is the
        inverse-variance weighting; the exp modulation needs none.
    quadrature : {"am4", "trapezoid"}, default "am4"
        Discrete update of the integral chains.
    min_rcond : float, default 1e-6
        Readiness threshold on the conditioning figure.
    time_scale : float, optional
        Time normalisation T (s); default the window length, or 1 s.
    hold : bool, default True
        Keep reporting the last completed window's estimate while a new one
        fills (see module notes).
    backend : {"auto", "jit", "vm"}, default "auto"
        Batch evaluation: CasADi's virtual machine, or the same Functions
        compiled just in time with the system C compiler ("auto": compile
        for records longer than 2e5 samples when a compiler is found).

    Attributes set by :meth:`fit`
    -----------------------------
    theta_ : numpy.ndarray (p,)
        Reported estimate at the last sample (NaN if never ready).
    status_ : str
        "ok" or "not_ready".
    t_ready_ : float or None
        First time (s, from the first sample) an estimate was reported.
    rcond_ : float
        Conditioning figure at the last sample.
    windows_ : list of WindowResult
    history_ : dict of arrays
        ``t`` (N,), ``status`` (N,), ``rcond`` (N,), ``residual`` (N,: relative
        fit residual int|P theta - Q|^2 / int|Q|^2, a model-error indicator), and ``t_theta``,
        ``theta`` (reported estimate every ``record_every`` samples and at
        the last sample).
    """

    def __init__(
        self,
        model: Model | None = None,
        dt: float | None = None,
        window: float | None = None,
        extra_integrations: int = DEFAULTS["extra_integrations"],
        quadrature: str = "am4",
        min_rcond: float = 1e-6,
        time_scale: float | None = None,
        hold: bool = True,
        backend: str = "auto",
        filter_rate: float = DEFAULTS["filter_rate"],
        weight_power: float = DEFAULTS["weight_power"],
        modulation: str = DEFAULTS["modulation"],
    ):
        if window is not None and not (np.isfinite(window) and window > 0):
            raise InputError(f"window must be a positive number of seconds, got {window!r}")
        if dt is not None and not (np.isfinite(dt) and dt > 0):
            raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
        if not (np.isfinite(min_rcond) and 0 < min_rcond < 1):
            raise InputError(f"min_rcond must be in (0, 1), got {min_rcond!r}")
        if time_scale is not None and not (np.isfinite(time_scale) and time_scale > 0):
            raise InputError(f"time_scale must be positive, got {time_scale!r}")
        if backend not in ("auto", "jit", "vm"):
            raise InputError(f"backend must be 'auto', 'jit' or 'vm', got {backend!r}")
        check_settings(extra_integrations, quadrature, filter_rate, weight_power, modulation)
        self.model = model
        self.dt = dt
        self.window = window
        self.extra_integrations = int(extra_integrations)
        self.quadrature = quadrature
        self.filter_rate = float(filter_rate)
        self.weight_power = float(weight_power)
        self.modulation = modulation
        self.min_rcond = float(min_rcond)

        self.time_scale = time_scale
        self.hold = bool(hold)
        self.backend = backend
        self._reg: Regressors | None = None
        self._stream = None
        if model is not None:
            self._setup(model)

    # -- configuration ------------------------------------------------------
    def _setup(self, model: Model):
        self.model = model
        self._reg = _regressors(
            model,
            self.extra_integrations,
            self.quadrature,
            self.filter_rate,
            self.weight_power,
            self.modulation,
        )

    @property
    def regressors(self) -> Regressors:
        if self._reg is None:
            raise RuntimeError("the estimator has no model yet: call fit() or update() first")
        return self._reg

    @property
    def T(self) -> float:
        """Time normalisation in seconds."""
        if self.time_scale is not None:
            return float(self.time_scale)
        return float(self.window) if self.window is not None else 1.0

    def _window_steps(self, dt) -> int | None:
        if self.window is None:
            return None
        W = int(round(self.window / dt))
        need = self.regressors.n_start + 2
        if W < need:
            raise InputError(
                f"window {self.window} s is only {W} samples of {dt} s; it needs at least {need}"
            )
        return W

    def _ensure_model(self, n_y, n_u):
        if self.model is None:
            if n_y != n_u:
                raise InputError(
                    f"{n_y} positions but {n_u} forces: the default chain model "
                    "needs one force per carriage (pass a model otherwise)"
                )
            self._setup(chain(n_y))
        m = self.model
        if n_y != m.n:
            raise InputError(f"the data has {n_y} positions, the model has {m.n}")
        if n_u != m.n_inputs:
            raise InputError(f"the data has {n_u} forces, the model has {m.n_inputs} inputs")

    # -- streaming ------------------------------------------------------------
    def reset(self):
        """Forget everything (estimates included); the next sample starts anew."""
        self._stream = None

    def restart(self):
        """Start a new window at the next sample (the current window is
        closed and its estimate kept as the last good one)."""
        if self._stream is not None:
            self._stream["restart"] = True

    def update(self, y, u) -> StepResult:
        """Feed one sample (positions ``y`` in m, forces ``u`` in N).

        Returns a :class:`StepResult`.  A sample with the wrong length or a
        NaN/Inf raises :class:`InputError` and leaves the state unchanged.
        """
        if self.dt is None:
            raise InputError("streaming use needs the sample time: AlgebraicEstimator(dt=...)")
        y = np.asarray(y, dtype=float).reshape(-1)
        u = np.asarray(u, dtype=float).reshape(-1)
        if self.model is None:
            self._ensure_model(y.size, u.size)
        if y.size != self.model.n:
            raise InputError(f"y has {y.size} entries, expected {self.model.n}")
        if u.size != self.model.n_inputs:
            raise InputError(f"u has {u.size} entries, expected {self.model.n_inputs}")
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(u))):
            raise InputError("y or u contains NaN or Inf; sample rejected")
        reg = self.regressors
        p = self.model.n_params
        st = self._stream
        if st is None:
            runner = BlockRunner(reg.step_solve, reg, reg.model.n, reg.model.n_inputs, block=1)
            st = self._stream = dict(
                k=0,
                s=0,
                window=0,
                S=None,
                restart=False,
                runner=runner,
                policy=_Policy(p, self.hold),
                W=self._window_steps(self.dt),
                t_start=0.0,
            )
            st["S"] = np.array(reg.init(y, u)).ravel()
            return self._stream_report(np.full(p, np.nan), 0.0, False)
        st["k"] += 1
        t = st["k"] * self.dt
        if st["restart"]:
            st["restart"] = False
            self._close_stream_window()
            st["S"] = np.array(reg.init(y, u)).ravel()
            st["t_start"] = t
            return self._stream_report(np.full(p, np.nan), 0.0, False)
        if st["s"] < reg.n_start:
            S = reg.start(st["S"], y, u, st["s"], self.dt / self.T, self.T)
            theta, rcond, resid = reg.solve(S)
            st["S"] = np.array(S).ravel()
            theta = np.array(theta).ravel()
            rcond, resid = float(rcond), float(resid)
        else:  # the same step_solve, through the buffer interface (no conversions)
            S, theta, rc, rs = st["runner"](
                st["S"], y[None, :], u[None, :], st["s"], self.dt / self.T, self.T
            )
            st["S"], theta, rcond, resid = S, theta[0], float(rc[0]), float(rs[0])
        st["s"] += 1
        ready = bool(self._ready(np.array([rcond]), np.array([resid]), theta[None, :])[0])
        res = self._stream_report(theta, rcond, ready)
        if st["W"] is not None and st["s"] >= st["W"]:
            last = self._close_stream_window()
            st["S"] = np.array(reg.init(y, u)).ravel()
            st["t_start"] = t
            res = StepResult(
                t=res.t,
                theta=last.copy() if last is not None else res.theta,
                status=READY if last is not None else NOT_READY,
                rcond=rcond,
                theta_window=res.theta_window,
                window=res.window,
            )
        return res

    def _close_stream_window(self):
        st = self._stream
        st["s"] = 0
        st["window"] += 1
        return st["policy"].end_window()

    def _stream_report(self, theta, rcond, ready) -> StepResult:
        st = self._stream
        rep, status, win = st["policy"].block(theta[None, :], np.array([ready]))
        return StepResult(
            t=st["k"] * self.dt,
            theta=rep[0],
            status=int(status[0]),
            rcond=rcond,
            theta_window=win[0],
            window=st["window"],
        )

    # -- batch ------------------------------------------------------------------
    def fit(self, t, y, u, record_every: int = 1) -> AlgebraicEstimator:
        """Run the estimator over a whole record.

        Parameters
        ----------
        t : array_like (N,)
            Uniformly spaced sample times, s.
        y : array_like (N, n)
            Measured positions, m.
        u : array_like (N, m)
            Applied forces, N.
        record_every : int
            Keep the reported estimate every this many samples in
            ``history_`` (memory N / record_every x p); status and rcond are
            kept at every sample.

        Returns
        -------
        self
        """
        t, y, u, dt = check_record(t, y, u)
        if int(record_every) != record_every or record_every < 1:
            raise InputError(f"record_every must be an integer >= 1, got {record_every!r}")
        self._ensure_model(y.shape[1], u.shape[1])
        self.dt = dt
        reg = self.regressors
        N, p = t.size, self.model.n_params
        W = self._window_steps(dt)
        h, T = dt / self.T, self.T
        policy = _Policy(p, self.hold)
        status = np.zeros(N, dtype=np.int8)
        rcond = np.zeros(N)
        resid = np.ones(N)
        keep = np.zeros(N, dtype=bool)
        keep[::record_every] = True
        keep[-1] = True
        kept_theta = np.full((int(keep.sum()), p), np.nan)
        kept_pos = np.cumsum(keep) - 1
        runner = BlockRunner(self._block_function(N), reg, y.shape[1], u.shape[1])
        windows = []
        starts = list(range(0, N - 1, W)) if W is not None else [0]
        # sample 0 of the record: nothing yet
        rep0, st0, _ = policy.block(np.full((1, p), np.nan), np.array([False]))
        status[0] = st0[0]
        if keep[0]:
            kept_theta[0] = rep0[0]
        for w_idx, a in enumerate(starts):
            b = min(a + W, N - 1) if W is not None else N - 1
            win = dict(t_ready=None, theta=np.full(p, np.nan), rcond=0.0)

            def consume(k0, th, rc, rs):
                """Report samples k0 .. k0 + len(rc) - 1 of this window."""
                ready = self._ready(rc, rs, th)
                rep, st, wth = policy.block(th, ready)
                if win["t_ready"] is None and ready.any():
                    win["t_ready"] = float(t[k0 + int(np.argmax(ready))] - t[0])
                sl = slice(k0, k0 + rc.size)
                status[sl], rcond[sl], resid[sl] = st, rc, rs
                sel = keep[sl]
                kept_theta[kept_pos[sl][sel]] = rep[sel]
                win["theta"], win["rcond"] = wth[-1], float(rc[-1])

            S = np.array(reg.init(y[a], u[a])).ravel()
            n_st = min(reg.n_start, b - a)
            for s in range(n_st):
                S = np.array(reg.start(S, y[a + s + 1], u[a + s + 1], s, h, T)).ravel()
                th, rc, rs = reg.solve(S)
                consume(
                    a + s + 1,
                    np.array(th).reshape(1, p),
                    np.array([float(rc)]),
                    np.array([float(rs)]),
                )
            k = a + n_st + 1
            while k <= b:
                K = min(BLOCK, b - k + 1)
                S, th, rc, rs = runner(S, y[k : k + K], u[k : k + K], k - a - 1, h, T)
                consume(k, th, rc, rs)
                k += K
            complete = W is not None and b == a + W
            if complete or w_idx == len(starts) - 1:
                windows.append(
                    WindowResult(
                        t_start=t[a] - t[0],
                        t_end=t[b] - t[0],
                        theta=win["theta"].copy(),
                        rcond=win["rcond"],
                        ready=bool(np.isfinite(win["theta"]).all()),
                        t_ready=win["t_ready"],
                    )
                )
            if complete:
                last = policy.end_window()
                if last is not None:  # the boundary sample reports the closed window
                    status[b] = READY
                    if keep[b]:
                        kept_theta[kept_pos[b]] = last
        self.history_ = dict(
            t=t - t[0],
            status=status,
            rcond=rcond,
            residual=resid,
            t_theta=(t - t[0])[keep],
            theta=kept_theta,
        )
        self.theta_ = kept_theta[-1].copy()
        self.status_ = "ok" if status[-1] == READY else "not_ready"
        self.t_ready_ = (
            float(t[np.argmax(status == READY)] - t[0]) if (status == READY).any() else None
        )
        self.rcond_ = float(rcond[-1])
        self.windows_ = windows
        return self

    def _ready(self, rcond, resid, theta):
        """Readiness of each sample: well-conditioned normal matrix and finite
        numbers.  (The fit residual is reported, not used: with noise the
        early least-squares fit absorbs the noise and its residual is small
        even when the estimate is poor.)"""
        return (rcond > self.min_rcond) & np.isfinite(theta).all(axis=1)

    def _block_function(self, N):
        reg = self.regressors
        use_jit = self.backend == "jit" or (self.backend == "auto" and N > 200_000)
        if use_jit and c_compiler() is None:
            if self.backend == "jit":
                warnings.warn(
                    "no C compiler found: batch evaluation falls back to CasADi's VM",
                    RuntimeWarning,
                    stacklevel=3,
                )
            use_jit = False
        return block_function(reg, BLOCK, use_jit)

    # -- results -------------------------------------------------------------------
    def result(self) -> dict:
        """The fitted result as a JSON-ready dictionary (see the CLI)."""
        if not hasattr(self, "theta_"):
            raise RuntimeError("call fit() first")
        params = (
            self.model.split(np.nan_to_num(self.theta_, nan=0.0))
            if self.status_ == "ok"
            else {
                k: [None] * len(v)
                for k, v in self.model.split(np.zeros(self.model.n_params)).items()
            }
        )
        return {
            "parameters": params,
            "names": list(self.model.names),
            "status": self.status_,
            "t_ready": self.t_ready_,
            "condition": (1.0 / self.rcond_) if self.rcond_ > 0 else None,
            "rcond": self.rcond_,
            "residual": float(self.history_["residual"][-1]),
            "windows": [
                dict(
                    t_start=w.t_start,
                    t_end=w.t_end,
                    ready=w.ready,
                    t_ready=w.t_ready,
                    rcond=w.rcond,
                    theta=[float(v) if np.isfinite(v) else None for v in w.theta],
                )
                for w in self.windows_
            ],
        }


_REG_CACHE: dict = {}


def _regressors(
    model: Model,
    nu: int,
    quadrature: str,
    filter_rate: float = 0.0,
    weight_power: float = 0.0,
    modulation: str = "tau2",
) -> Regressors:
    """Regressors of a model, built once per model structure and settings
    (modulation "auto": "exp" with filters, "tau2" without)."""
    if modulation == "auto":
        modulation = "exp" if filter_rate > 0 else "tau2"
    key = (model.key(), nu, quadrature, float(filter_rate), float(weight_power), modulation)
    reg = _REG_CACHE.get(key)
    if reg is None:
        reg = _REG_CACHE[key] = Regressors(
            model, nu, quadrature, filter_rate, weight_power, modulation=modulation
        )
    return reg
