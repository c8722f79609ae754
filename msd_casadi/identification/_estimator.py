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
number.  A window's estimate is ready when ``rcond > min_rcond`` (and above
the floor of the working precision,
:data:`~msd_casadi.identification.RCOND_FLOOR`); it is reported
before its window closes only once one of its estimates had rcond beyond
:data:`~msd_casadi.identification.RCOND_REPLACE_FLOOR` (5e-5 in double: the quadrature's error, over
a small rcond, can otherwise exceed 1 %), and becomes the held estimate when
the window closes ready.

Windows: with ``window = T_w`` the chains restart every ``T_w`` seconds
(windows share their boundary sample), which bounds the growth of the
``tau^k``-weighted integrals and follows parameters that change.  With
``hold=True`` (default) the reported estimate is the last completed window's
while a new window fills; before any window has completed it is the
current window's, from the replacement floor on.  With ``hold=False`` a new
window's estimate replaces the held one from the replacement floor on.
"""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, is_number
from ..io import check_record
from ..model import Model, chain
from ..status import Status
from ..toolchain import c_compiler
from ._batch import BLOCK, BlockRunner, block_function
from ._efficient import EfficientStage, decimation
from ._regressors import Regressors, regressors_for
from ._runner import (
    REJECT_FACTOR,
    ReportPolicy,
    WindowResult,
    WindowRunner,
    fit_error,
    parameter_bounds,
)
from ._settings import EstimatorSettings, settings_from
from ._verdict import Verdict, data_noise, judge, noise_runs, not_ready_reasons, outliers

__all__ = ["AlgebraicEstimator", "StepResult", "WindowResult"]

#: Records longer than this use the just-in-time compiled batch path ("auto").
JIT_MIN_SAMPLES = 200_000

#: The same for the block Function of ``method="efficient"`` (measured on this
#: machine at 6 DOF: 83 s to compile, then 16 against 65 us per sample).
IV_JIT_MIN_SAMPLES = 2_000_000

#: Samples of noise drawn at a time for the verdict's noise-only runs: a
#: window up to this long gets its noise in one draw, a longer one (a long
#: record streamed as one window) in chunks, so memory stays bounded.
NOISE_CHUNK = 1 << 20
#: Rows per piece of the noise records that one draw feeds (memory, not numbers).
FEED_PIECE = 1 << 16


@dataclass(frozen=True)
class StepResult:
    """What :meth:`AlgebraicEstimator.update` returns at every sample.

    Parameters
    ----------
    t : float
        Time of the sample, s (from the first sample).
    theta : numpy.ndarray (p,)
        Reported estimate (SI units); all NaN when not ready.
    status : Status
        :attr:`Status.OK <msd_casadi.status.Status.OK>`, ``NOT_READY``, or
        ``IMPLAUSIBLE`` (the reported estimate is non-physical: a mass <= 0,
        a damper or spring < 0).
    rcond : float
        Conditioning figure of the current window's normal matrix.
    theta_window : numpy.ndarray (p,)
        The current window's own latest ready estimate (NaN if none yet).
    window : int
        Index of the current window (0 for the first).
    """

    t: float
    theta: np.ndarray
    status: Status
    rcond: float
    theta_window: np.ndarray
    window: int

    @property
    def ready(self) -> bool:
        """True when an estimate is reported and it is physical (``ok``)."""
        return self.status is Status.OK


@dataclass
class _Stream:
    """State of the streaming path: the window runner, the index of the last
    sample (good or dropped), whether a window has started, and a restart
    pending (asked for, or after dropped samples)."""

    runner: WindowRunner
    k: int = -1
    started: bool = False
    restart: bool = False
    y_prev: np.ndarray | None = None  # the last sample's positions (None after a gap)


class AlgebraicEstimator:
    """On-line algebraic estimator of mass, damping and stiffness.

    Stream samples with :meth:`update`, or run a whole record with
    :meth:`fit`, which sets the attributes ending in ``_``.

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
    settings : EstimatorSettings or str, optional
        The estimator's settings (:class:`EstimatorSettings`: extra
        integrations, filter rate, modulating function, row weights,
        quadrature, readiness threshold) or a preset name ("default",
        "plain", "tau2-weighted"); default: the default preset.
    time_scale : float, optional
        Time normalisation T (s); default the window length, or 1 s.
    hold : bool, default True
        Keep reporting the last completed window's estimate while a new one
        fills (see module notes).
    backend : {"auto", "jit", "vm"}, default "auto"
        Batch evaluation: CasADi's virtual machine, or the same Functions
        compiled just in time with the system C compiler ("auto": compile
        for records longer than 2e5 samples when a compiler is found).
    **overrides
        Single fields of the settings, e.g. ``extra_integrations=2`` or
        ``min_rcond=1e-5`` (see :class:`EstimatorSettings`).

    Attributes
    ----------
    theta_ : numpy.ndarray (p,)
        Reported estimate at the last sample (NaN if never ready).
    status_ : Status
        The verdict on the reported estimate (``verdict_.status``): ``OK``;
        ``NOT_READY`` (no estimate, ``theta_`` is NaN); ``IMPLAUSIBLE`` or
        ``MISMATCH`` (an estimate that must not be used without reading
        ``verdict_.reasons``).  It judges the whole record (the residual
        against the noise the record shows, outliers), so it can differ from
        the last per-sample status in ``history_``.
    verdict_ : Verdict
        Status, reasons and reason codes, the noise level the record shows
        per column and the residual ratio (:class:`Verdict`).
    t_ready_ : float or None
        First time (s, from the first sample) an estimate was reported.
    rcond_ : float
        Conditioning figure at the last sample.
    windows_ : list of WindowResult
        Every window of the record in time order (the last one may be
        incomplete).
    decimation_ : int
        With ``method="efficient"``: the samples per block of its IV step.
    efficient_ : dict or None
        With ``method="efficient"``: ``decimation``, ``steps`` (windows whose
        estimate is an IV step) and ``shortened`` (steps the safeguard
        shortened); None otherwise.
    history_ : dict of arrays
        ``t`` (N,), ``status`` (N,: the C status codes, ``Status.OK.code``
        ...), ``rcond`` (N,), ``residual`` (N,: relative fit residual
        int|P theta - Q|^2 / int|Q|^2, a model-error indicator), and
        ``t_theta``, ``theta`` (reported estimate every ``record_every``
        samples and at the last sample).

    Examples
    --------
    >>> import msd_casadi as msd
    >>> rec = msd.benchmark_record(duration=0.5, dt=1e-4)
    >>> est = msd.AlgebraicEstimator(window=0.5).fit(rec.t, rec.y, rec.u)
    >>> print(est.status_, bool(abs(est.theta_[0] / rec.theta[0] - 1) < 1e-6))
    ok True
    """

    def __init__(
        self,
        model: Model | None = None,
        dt: float | None = None,
        window: float | None = None,
        settings: EstimatorSettings | str | None = None,
        *,
        time_scale: float | None = None,
        hold: bool = True,
        backend: str = "auto",
        **overrides,
    ):
        for name, v in (("window", window), ("dt", dt), ("time_scale", time_scale)):
            if v is not None and not (is_number(v) and v > 0):
                raise InputError(f"{name} must be a positive number of seconds, got {v!r}")
        if backend not in ("auto", "jit", "vm"):
            raise InputError(f"backend must be 'auto', 'jit' or 'vm', got {backend!r}")
        self.settings = settings_from(settings, **overrides)
        self.model = model
        self.dt = dt
        self.window = window
        self.time_scale = time_scale
        self.hold = bool(hold)
        self.backend = backend
        self._reg: Regressors | None = None
        self._stream: _Stream | None = None
        if model is not None:
            self._setup(model)

    @property
    def min_rcond(self) -> float:
        """Readiness threshold on the conditioning figure (from the settings)."""
        return self.settings.min_rcond

    # -- configuration ------------------------------------------------------
    def _setup(self, model: Model):
        self.model = model
        self._reg = regressors_for(model, self.settings)

    @property
    def regressors(self) -> Regressors:
        """The :class:`Regressors` in use (after a model is known)."""
        if self._reg is None:
            raise InputError("the estimator has no model yet: call fit() or update() first")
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

    def _runner(self, dt, block: BlockRunner, samples: int = 0, efficient: bool = True):
        bounds = parameter_bounds(self.model)
        iv = None
        if efficient and self.settings.method == "efficient":
            if self.window is None:
                raise InputError(
                    "method 'efficient' steps from window to window: give a window "
                    "(e.g. window=0.5 s; its estimates start with the third window)"
                )
            # its block Function takes about a minute to compile (36k operations at
            # 6 DOF) and runs 4x faster compiled: "auto" compiles it past 2e6 samples
            jit = self.backend == "jit" or (self.backend == "auto" and samples > IV_JIT_MIN_SAMPLES)
            W = self._window_steps(dt)
            D = self.decimation_ = decimation(W, dt, self.settings.decimation)
            jit = jit and c_compiler() is not None
            iv = EfficientStage(self.model, dt, D, jit=jit, W=W)
        return WindowRunner(
            reg=self.regressors,
            block=block,
            h=dt / self.T,
            T=self.T,
            W=self._window_steps(dt),
            min_rcond=self.min_rcond,
            policy=ReportPolicy(self.model.n_params, self.hold, *bounds),
            iv=iv,
        )

    # -- streaming ------------------------------------------------------------
    def reset(self):
        """Forget everything (estimates included); the next sample starts anew."""
        self._stream = None

    def restart(self):
        """Start a new window at the next sample.

        The current window is closed there and its estimate kept as the last
        good one (what ``hold`` reports while the new window fills).
        """
        if self._stream is not None:
            self._stream.restart = True

    def update(self, y, u) -> StepResult:
        """Feed one sample (positions ``y`` in m, forces ``u`` in N).

        The samples are ``dt`` apart; the first one is at t = 0.

        Gap policy (the same as the generated C): a sample with NaN or Inf
        in ``y`` or ``u`` is a dropped measurement, not an error.  Time
        advances by ``dt``, the current window closes as if restarted (its
        estimate becomes the held one) and a new window starts at the next
        good sample; the result reports the current estimate and status.
        Magnitudes below the smallest normal double are taken as 0.

        Parameters
        ----------
        y : array_like (n,)
            Measured positions, m.
        u : array_like (m,)
            Applied forces, N.

        Returns
        -------
        StepResult
            Time, reported estimate, status and conditioning at this sample.

        Raises
        ------
        InputError
            No ``dt`` given, or a sample of the wrong length (the state is
            left unchanged).
        """
        y, u = self._sample(y, u)
        st = self._ensure_stream()
        st.k += 1
        t = st.k * self.dt
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(u))):
            st.restart = st.restart or st.started
            st.y_prev = None
            return self._first_report(t)
        tiny = np.finfo(float).tiny
        y = np.where(np.abs(y) < tiny, 0.0, y)
        u = np.where(np.abs(u) < tiny, 0.0, u)
        y_prev, st.y_prev = st.y_prev, y
        if not self.model.is_linear:  # the forces, then the nonlinear signals
            u = self.regressors.chain_inputs(y[None, :], u[None, :], y_prev)[0]
        runner = st.runner
        if not st.started or st.restart:
            if st.restart:
                runner.close(t)
            st.started, st.restart = True, False
            runner.begin(y, u, t)
            return self._first_report(t)
        rep = runner.feed(y[None, :], u[None, :], np.array([t]))
        theta, status = rep.theta[0], Status.from_code(rep.status[0])
        if runner.full:  # the boundary sample reports the closed window
            _, last = runner.close(t)
            runner.begin(y, u, t, continuous=True)
            if last is not None:
                theta = last.copy()
                status = runner.policy.status_of(theta)
        return StepResult(t, theta, status, float(rep.rcond[0]), rep.theta_window[0], runner.index)

    def skip(self, n: int = 1) -> StepResult:
        """Drop ``n`` samples: time advances by ``n dt``, a new window follows.

        The new window starts at the next good sample (see :meth:`update`,
        gap policy).

        Parameters
        ----------
        n : int, default 1
            Number of samples dropped (>= 0).

        Returns
        -------
        StepResult
            The report at the last dropped sample (the current estimate and
            status; nothing new is estimated).

        Raises
        ------
        InputError
            No ``dt`` or no model yet (give one, or feed a sample first), or
            ``n`` is not an integer >= 0.

        Examples
        --------
        >>> import msd_casadi as msd
        >>> est = msd.AlgebraicEstimator(model=msd.chain(2), dt=1e-3)
        >>> print(est.skip(3).t, est.update([0, 0], [0, 0]).t)
        0.002 0.003
        """
        if not (is_number(n) and int(n) == n and n >= 0):
            raise InputError(f"skip needs an integer number of samples >= 0, got {n!r}")
        if self.dt is None:
            raise InputError("streaming use needs the sample time: AlgebraicEstimator(dt=...)")
        if self.model is None:
            raise InputError("skip needs a model: give one, or feed a sample first")
        st = self._ensure_stream()
        st.k += int(n)
        st.restart = st.started and (st.restart or n > 0)
        if n > 0:
            st.y_prev = None  # the next good sample is its own previous one
        return self._first_report(max(st.k, 0) * self.dt)

    def _sample(self, y, u):
        """``y``, ``u`` as float vectors of the model's sizes (the model is
        inferred from the first sample if none was given)."""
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
        return y, u

    def _ensure_stream(self) -> _Stream:
        if self._stream is None:
            reg = self.regressors
            block = BlockRunner(reg.step_solve, reg, reg.model.n, reg.n_u, block=1)
            self._stream = _Stream(runner=self._runner(self.dt, block))
        return self._stream

    def _first_report(self, t) -> StepResult:
        """The first sample of a window, or a dropped one: nothing new, the
        held estimate."""
        runner = self._stream.runner
        p = self.model.n_params
        rep, status, win = runner.policy.block(np.full((1, p), np.nan), np.array([False]))
        return StepResult(t, rep[0], Status.from_code(status[0]), 0.0, win[0], runner.index)

    # -- batch ------------------------------------------------------------------
    def fit(self, t, y, u, record_every: int = 1, verdict: bool = True) -> AlgebraicEstimator:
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
        verdict : bool, default True
            Judge the record (``verdict_``: reasons for not_ready, outliers,
            non-physical values, the residual against the record's noise,
            which costs up to 4 noise-only passes of one window, about one
            more fit).  False: ``status_`` is the last sample's per-sample
            status and ``verdict_`` has no reasons (for Monte Carlo loops
            that only read the estimates).

        Returns
        -------
        AlgebraicEstimator
            ``self``, with the fitted attributes set.
        """
        t, y, u, dt = check_record(t, y, u)
        _check_every(record_every)
        self._ensure_model(y.shape[1], u.shape[1])
        self.dt = dt
        reg = self.regressors
        runner = self._runner(
            dt, BlockRunner(self._block_function(t.size), reg, y.shape[1], reg.n_u), t.size
        )
        hist = _History(t - t[0], self.model.n_params, int(record_every))
        run = _Run(runner, hist, reg)
        run.feed(t - t[0], y, u)
        self.windows_ = run.finish()
        self.efficient_ = _efficient_summary(run.runner.iv)
        self._fitted(hist, _RecordStats.of(t - t[0], y, u) if verdict else None)
        return self

    def fit_stream(
        self,
        chunks,
        dt: float,
        record_every: int = 1,
        verdict: bool = True,
        samples: int | None = None,
    ) -> AlgebraicEstimator:
        """Run the estimator over a record given in consecutive chunks.

        The same windows, blocks and Functions as :meth:`fit`, so the
        estimates are those of :meth:`fit` on the concatenated record (bit
        for bit with the same backend), but nothing grows with the length
        of the record except ``windows_``: ``history_`` keeps every
        ``record_every``-th sample only (and the last), and the verdict is
        built from running statistics of the chunks.

        Parameters
        ----------
        chunks : iterable of tuple
            ``(y, u)`` chunks, ``y`` (K, n) positions in m and ``u`` (K, m)
            forces in N, in time order, uniformly ``dt`` apart without gaps
            (a chunk may have any length >= 1; each costs at least one
            block of 1024 steps, so chunks of thousands of samples are the
            efficient ones).
        dt : float
            Sample time, s.
        record_every : int
            Keep every this many samples in ``history_`` (status, rcond,
            residual and the reported estimate).
        verdict : bool, default True
            Judge the record as :meth:`fit` does, with the noise level the
            median over the chunks of each chunk's (:func:`data_noise`), and
            outliers searched chunk by chunk (each chunk with the three
            samples before it) at the threshold of the whole record's
            length (``samples``, or the samples seen).
        samples : int, optional
            The record's length if known beforehand (an estimate will do):
            it chooses the backend as :meth:`fit` does and sets the outlier
            threshold of each chunk.

        Returns
        -------
        AlgebraicEstimator
            ``self``, with the fitted attributes set.

        Raises
        ------
        InputError
            Chunks of the wrong shape or with NaN/Inf, fewer than 8 samples
            in all, or a bad ``dt``.

        Examples
        --------
        >>> import numpy as np
        >>> import msd_casadi as msd
        >>> rec = msd.benchmark_record(duration=0.5, dt=1e-4)
        >>> parts = ((rec.y[a:a + 999], rec.u[a:a + 999]) for a in range(0, rec.t.size, 999))
        >>> est = msd.AlgebraicEstimator(window=0.1).fit_stream(parts, dt=1e-4)
        >>> ref = msd.AlgebraicEstimator(window=0.1).fit(rec.t, rec.y, rec.u)
        >>> print(est.status_, bool(np.array_equal(est.theta_, ref.theta_)))
        ok True
        """
        if not (is_number(dt) and dt > 0):
            raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
        _check_every(record_every)
        self.dt = float(dt)
        run = stats = None
        k = 0
        for y, u in chunks:
            y, u = _chunk(y, u, k)
            if run is None:
                self._ensure_model(y.shape[1], u.shape[1])
                reg = self.regressors
                fn = self._block_function(samples if samples is not None else 0)
                block = BlockRunner(fn, reg, y.shape[1], reg.n_u)
                runner = self._runner(self.dt, block, samples or 0)
                hist = _StreamHistory(self.model.n_params, int(record_every))
                run = _Run(runner, hist, reg)
                stats = _RecordStats(samples) if verdict else None
            elif y.shape[1] != self.model.n or u.shape[1] != self.model.n_inputs:
                raise InputError(
                    f"a chunk at sample {k} has {y.shape[1]} positions and {u.shape[1]} "
                    f"forces, the first had {self.model.n} and {self.model.n_inputs}"
                )
            if y.shape[0] == 0:
                continue
            t = (k + np.arange(y.shape[0])) * self.dt
            run.feed(t, y, u)
            if stats is not None:
                stats.add(t, y, u)
            k += y.shape[0]
        if k < 8:
            raise InputError(f"too few samples: {k} (at least 8 are needed)")
        self.windows_ = run.finish()
        self.efficient_ = _efficient_summary(run.runner.iv)
        self._fitted(run.hist, stats)
        return self

    def _fitted(self, hist, stats):
        """Set the fitted attributes from a finished run (``stats`` None: no verdict)."""
        self.history_ = hist.as_dict()
        self.theta_ = hist.theta_last.copy()
        self.t_ready_ = hist.t_ready
        self.rcond_ = float(hist.rcond_last)
        self._rcond_finite = hist.rcond_finite
        if stats is not None:
            self.verdict_ = self._judge(stats)
        else:
            self.verdict_ = Verdict(Status.from_code(hist.status_last))
        self.status_ = self.verdict_.status
        if self.status_ is Status.NOT_READY:  # no numbers without an estimate
            self.theta_ = np.full(self.model.n_params, np.nan)

    # -- verdict -------------------------------------------------------------------
    def _judge(self, stats) -> Verdict:
        """The verdict on the reported estimate (see :mod:`._verdict`), from
        the record's statistics (:class:`_RecordStats`)."""
        sig_y, sig_u = stats.noise()
        theta = self.theta_
        ready = bool(np.isfinite(theta).all())
        ratio, residual = None, math.nan
        if ready:
            window = self._reported_window()
            if window is not None and np.isfinite(window.residual):
                residual = window.residual
                expected = self._noise_residual(window.steps, sig_y, sig_u, theta)
                J = window.residual * window.energy
                ratio = float(J / expected) if expected > 0 else (math.inf if J > 0 else None)
        rejected = []
        if self.history_["status"][-1] == Status.MISMATCH.code:
            w = [w for w in self.windows_ if w.rejected][-1]
            rejected.append(
                f"the window {w.t_start:.6g}-{w.t_end:.6g} s was rejected: its fit error is "
                f"over {REJECT_FACTOR:g} times the previous windows' (a wrong sample or a "
                "change the model cannot follow); the estimate reported is an earlier window's"
            )
        t, y, u = stats.summary()
        status, reasons, codes = judge(
            model=self.model,
            theta=theta,
            ready=ready,
            reasons_not_ready=not_ready_reasons(self, t, y, u, ready),
            dt=self.dt,
            outlier_reasons=stats.outliers(sig_y),
            rejected_reasons=rejected,
            ratio=ratio,
            residual=residual,
        )
        return Verdict(status, reasons, codes, sig_y, sig_u, ratio)

    def _reported_window(self) -> WindowResult | None:
        """The window whose estimate is reported at the last sample."""
        for w in reversed(self.windows_):
            if w.ready and np.array_equal(w.theta, self.theta_):
                return w
        return None

    def _noise_residual(self, steps, sigma_y, sigma_u, theta) -> float:
        """Expected ``int w |P(e) theta - Q(e)|^2`` over a window of ``steps``
        steps when the record is white noise e of the given std per column:
        the mean over a few seeded noise-only records (:func:`noise_runs`) run
        through the estimator's own Functions."""
        reg, n, m = self.regressors, self.model.n, self.model.n_inputs
        rng = np.random.default_rng(20261216)
        total, runs = 0.0, noise_runs(steps)
        # the nonlinear signals of a model get no noise here (the noise of the
        # positions reaches them through their slope at the record's own
        # motion: 0 for Coulomb friction and offsets; a cubic spring's
        # 3 r^2 e is left out)
        pad = np.zeros((steps + 1, reg.n_u - m))
        for _ in range(runs):
            block = BlockRunner(self._block_function(steps + 1), reg, n, reg.n_u)
            runner = self._runner(self.dt, block, efficient=False)
            runner.W = None
            run = _Run(runner, _StreamHistory(self.model.n_params, steps + 1))
            if steps + 1 <= NOISE_CHUNK:  # one draw, as always (fed in pieces)
                for a, Y, U in _one_draw(rng, steps + 1, n, m):
                    K = Y.shape[0]
                    run.feed(
                        (a + np.arange(K)) * self.dt, Y * sigma_y, np.hstack([U * sigma_u, pad[:K]])
                    )
            else:  # a long window: its noise in chunks (two streams), memory bounded
                ry, ru = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(2))
                for a in range(0, steps + 1, NOISE_CHUNK):
                    K = min(NOISE_CHUNK, steps + 1 - a)
                    Y = ry.standard_normal((K, n)) * sigma_y
                    U = ru.standard_normal((K, m)) * sigma_u
                    run.feed((a + np.arange(K)) * self.dt, Y, np.hstack([U, pad[:K]]))
            run.finish()
            A, b, c = runner.normal()
            total += fit_error(A, b, c, theta)
        return float(total / runs)

    def _block_function(self, N):
        reg = self.regressors
        use_jit = self.backend == "jit" or (self.backend == "auto" and N > JIT_MIN_SAMPLES)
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
        """The fitted result as a JSON-ready dictionary (see the CLI).

        Returns
        -------
        dict
            ``parameters`` (:meth:`~msd_casadi.model.Model.split` of
            ``theta_``, SI units; None entries when not ready), ``names``,
            ``status`` ("ok", "not_ready", "implausible" or "mismatch"),
            ``reasons`` and ``reason_codes`` (lists, empty when ok),
            ``noise`` (the std per column the record shows: ``y`` in m, ``u``
            in N), ``residual_ratio`` (the reported window's residual over
            what that noise explains), ``t_ready`` (s, or None),
            ``condition`` (``1 / rcond``, None unless rcond > 0), ``rcond``
            and ``residual`` at the last sample, and ``windows``: one
            dictionary per :class:`WindowResult` (its fields, NaN as None;
            ``source`` says which method gave the window's estimate),
            ``method`` and ``efficient`` (:attr:`efficient_`).

        Raises
        ------
        InputError
            :meth:`fit` has not run yet.
        """
        if not hasattr(self, "theta_"):
            raise InputError("the estimator has no result yet: call fit() first")
        if self.status_ is not Status.NOT_READY:
            params = self.model.split(np.nan_to_num(self.theta_, nan=0.0))
        else:
            zeros = self.model.split(np.zeros(self.model.n_params))
            params = {k: [None] * len(v) for k, v in zeros.items()}
        verdict = self.verdict_.as_dict()
        return {
            "parameters": params,
            "names": list(self.model.names),
            "method": self.settings.method,
            "efficient": getattr(self, "efficient_", None),
            "status": self.status_.value,
            "reasons": verdict["reasons"],
            "reason_codes": verdict["reason_codes"],
            "noise": verdict["noise"],
            "residual_ratio": verdict["residual_ratio"],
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
                    residual=w.residual if np.isfinite(w.residual) else None,
                    theta=[float(v) if np.isfinite(v) else None for v in w.theta],
                    source=w.source,
                )
                for w in self.windows_
            ],
        }


def _efficient_summary(stage) -> dict | None:
    """What the efficient method's stage did over a fit (None: not used)."""
    if stage is None:
        return None
    return {"decimation": stage.D, "steps": stage.steps_taken, "shortened": stage.shortened}


def _check_every(record_every):
    if not (is_number(record_every) and int(record_every) == record_every and record_every >= 1):
        raise InputError(f"record_every must be an integer >= 1, got {record_every!r}")


def _one_draw(rng, N, n, m, piece=FEED_PIECE):
    """The rows of ``rng.standard_normal((N, n))`` and then of
    ``rng.standard_normal((N, m))``, drawn at once, as pieces ``(a, Y, U)``
    of at most ``piece`` rows from sample ``a``: the same numbers (the
    generator fills row by row, so consecutive draws continue one sequence),
    without holding the N x (n + m) arrays; ``rng`` ends where the two draws
    leave it.  A first pass over the position draws finds where the forces'
    draw starts."""
    starts = range(0, N, piece)
    ry = copy.deepcopy(rng)
    for a in starts:
        rng.standard_normal((min(piece, N - a), n))
    for a in starts:
        K = min(piece, N - a)
        yield a, ry.standard_normal((K, n)), rng.standard_normal((K, m))


def _chunk(y, u, k):
    """One chunk of :meth:`AlgebraicEstimator.fit_stream` as float (K, n), (K, m)
    arrays, checked (``k``: the index of its first sample in the record)."""
    try:
        y = np.asarray(y, dtype=float)
        u = np.asarray(u, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"a chunk at sample {k} is not numeric ({exc})") from None
    y = y[:, None] if y.ndim == 1 else y
    u = u[:, None] if u.ndim == 1 else u
    if y.ndim != 2 or u.ndim != 2 or y.shape[0] != u.shape[0]:
        raise InputError(
            f"a chunk at sample {k}: y and u must be (K, n) and (K, m) arrays, got shapes "
            f"{y.shape} and {u.shape}"
        )
    for name, arr in (("y", y), ("u", u)):
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise InputError(f"{name} contains NaN or Inf (first at sample {k + row})")
    return y, u


class _History:
    """Per-sample records of a batch fit: status codes, rcond and residual at
    every sample, the reported estimate every ``record_every`` samples and at
    the last one."""

    def __init__(self, t, p, record_every):
        N = t.size
        self.t = t
        self.status = np.zeros(N, dtype=np.int8)
        self.rcond = np.zeros(N)
        self.residual = np.ones(N)
        self.keep = np.zeros(N, dtype=bool)
        self.keep[::record_every] = True
        self.keep[-1] = True
        self.theta = np.full((int(self.keep.sum()), p), np.nan)
        self.pos = np.cumsum(self.keep) - 1

    def first(self, theta, status):
        """Sample 0 (a window's first sample: nothing estimated yet)."""
        self.status[0] = status
        if self.keep[0]:
            self.theta[0] = theta

    def store(self, k0, t, rep):
        """Samples ``k0 .. k0 + K - 1`` (times ``t``) of a :class:`Report`."""
        sl = slice(k0, k0 + rep.rcond.size)
        self.status[sl], self.rcond[sl], self.residual[sl] = rep.status, rep.rcond, rep.residual
        sel = self.keep[sl]
        self.theta[self.pos[sl][sel]] = rep.theta[sel]

    def set_reported(self, k, theta, status: Status):
        """Sample k reports ``theta`` (a closed window's estimate) with ``status``."""
        self.status[k] = status.code
        if self.keep[k]:
            self.theta[self.pos[k]] = theta

    @property
    def theta_last(self):
        return self.theta[-1]

    @property
    def status_last(self):
        return int(self.status[-1])

    @property
    def rcond_last(self):
        return self.rcond[-1]

    @property
    def rcond_finite(self):
        return bool(np.isfinite(self.rcond).all())

    @property
    def t_ready(self):
        ready = self.status != Status.NOT_READY.code  # an estimate, ok or implausible
        return float(self.t[np.argmax(ready)]) if ready.any() else None

    def as_dict(self) -> dict:
        return dict(
            t=self.t,
            status=self.status,
            rcond=self.rcond,
            residual=self.residual,
            t_theta=self.t[self.keep],
            theta=self.theta,
        )


class _StreamHistory:
    """The records of a streamed fit, kept every ``record_every`` samples
    (and at the last sample): memory N / record_every, whatever N; the time
    of readiness, the last sample and whether every rcond was finite are
    followed at every sample."""

    def __init__(self, p, record_every):
        self.p, self.every = p, record_every
        self.rows = []  # (t, status, rcond, residual, theta) of the kept samples
        self.t_ready = None
        self.rcond_finite = True
        self.last = None  # the last sample's row
        self.last_k = -1

    def _row(self, k, t, status, rcond, residual, theta):
        row = (float(t), int(status), float(rcond), float(residual), np.array(theta))
        if k % self.every == 0:
            self.rows.append(row)
        self.last, self.last_k = row, k

    def first(self, theta, status):
        self._row(0, 0.0, status, 0.0, 1.0, theta)
        if status != Status.NOT_READY.code and self.t_ready is None:
            self.t_ready = 0.0

    def store(self, k0, t, rep):
        K = rep.rcond.size
        if self.t_ready is None:
            ready = rep.status != Status.NOT_READY.code
            if ready.any():
                self.t_ready = float(t[int(np.argmax(ready))])
        self.rcond_finite = self.rcond_finite and bool(np.isfinite(rep.rcond).all())
        for i in range((-k0) % self.every, K, self.every):
            self.rows.append(
                (
                    float(t[i]),
                    int(rep.status[i]),
                    float(rep.rcond[i]),
                    float(rep.residual[i]),
                    rep.theta[i].copy(),
                )
            )
        self.last = (
            float(t[-1]),
            int(rep.status[-1]),
            float(rep.rcond[-1]),
            float(rep.residual[-1]),
            rep.theta[-1].copy(),
        )
        self.last_k = k0 + K - 1

    def set_reported(self, k, theta, status: Status):
        tk, _, rc, rs, _ = self.last
        self.last = (tk, status.code, rc, rs, np.array(theta))
        if self.rows and k % self.every == 0:
            self.rows[-1] = self.last
        if self.t_ready is None and status is not Status.NOT_READY:
            self.t_ready = tk

    @property
    def theta_last(self):
        return self.last[4]

    @property
    def status_last(self):
        return self.last[1]

    @property
    def rcond_last(self):
        return self.last[2]

    def as_dict(self) -> dict:
        rows = list(self.rows)
        if self.last_k % self.every != 0:
            rows.append(self.last)
        t = np.array([r[0] for r in rows])
        return dict(
            t=t,
            status=np.array([r[1] for r in rows], dtype=np.int8),
            rcond=np.array([r[2] for r in rows]),
            residual=np.array([r[3] for r in rows]),
            t_theta=t,
            theta=np.array([r[4] for r in rows]).reshape(-1, self.p),
        )


class _Run:
    """Every window of a record through the runner, fed in consecutive
    chunks (the whole record as one chunk in :meth:`AlgebraicEstimator.fit`):
    fills the history and collects the windows (complete ones, and at
    :meth:`finish` the last, partial one).  The blocks are those of one
    pass over the concatenated record, cut at the chunks' ends: the same
    Functions step by step, so the same numbers."""

    def __init__(self, runner: WindowRunner, hist, reg=None):
        self.runner, self.hist = runner, hist
        # with ``reg`` of a nonlinear model, the forces fed are followed by
        # the signals (Regressors.chain_inputs), continuous across chunks
        self.reg = None if reg is None or reg.model.is_linear else reg
        self.y_prev = None
        self.windows: list[WindowResult] = []
        self.k = 0  # samples consumed
        self.last = None  # the last sample consumed: (y, u, t)
        self.pending = False  # a window closed at the last sample: begin there

    def feed(self, t, y, u):
        runner, hist = self.runner, self.hist
        N, i = t.size, 0
        if N == 0:
            return
        if self.reg is not None:
            y_before, self.y_prev = self.y_prev, y[-1].copy()
            u = self.reg.chain_inputs(y, u, y_before)
        if self.k == 0:
            p = hist.p if hasattr(hist, "p") else hist.theta.shape[1]
            rep0 = runner.policy.block(np.full((1, p), np.nan), np.array([False]))
            hist.first(rep0[0][0], rep0[1][0])
            runner.begin(y[0], u[0], float(t[0]))
            i, self.k = 1, 1
        while i < N:
            if self.pending:  # the boundary sample starts the next window
                runner.begin(*self.last, continuous=True)
                self.pending = False
            # the start-up steps and then a whole block (the last block of a
            # window, a chunk or the record may be short)
            K = BLOCK + runner.startup_left
            K = min(K, N - i) if runner.remaining is None else min(K, N - i, runner.remaining)
            hist.store(self.k, t[i : i + K], runner.feed(y[i : i + K], u[i : i + K], t[i : i + K]))
            i += K
            self.k += K
            self.last = (y[i - 1], u[i - 1], float(t[i - 1]))
            if runner.full:
                result, held = runner.close(float(t[i - 1]))
                self.windows.append(result)
                if held is not None:  # the boundary sample reports the closed window
                    hist.set_reported(self.k - 1, held, runner.policy.status_of(held))
                self.pending = True
        self.last = (y[-1].copy(), u[-1].copy(), float(t[-1]))

    def finish(self) -> list[WindowResult]:
        if not self.runner.full:
            self.windows.append(self.runner.close(self.last[2])[0])
        return self.windows


class _RecordStats:
    """What the verdict needs of the record: its noise, outliers, and for
    the ``not_ready`` reasons its duration and range.  :meth:`of` holds a
    whole record; a streamed one is added chunk by chunk (:meth:`add`) and
    keeps per chunk only its noise level, the first outlier sentence per
    position column, and running extremes."""

    def __init__(self, samples=None):
        self.samples = samples
        self.whole = None
        self.seen = 0
        self.noise_chunks = []
        self.found = {}
        self.tail = None  # the last 3 samples (t, y): third differences across chunks
        self.t_last = 0.0
        self.y_range = self.u_range = None

    @classmethod
    def of(cls, t, y, u):
        st = cls()
        st.whole = (t, y, u)
        return st

    def add(self, t, y, u):
        self.seen += t.size
        self.t_last = float(t[-1])
        lo_hi = (
            np.vstack([y.min(axis=0), y.max(axis=0)]),
            np.vstack([u.min(axis=0), u.max(axis=0)]),
        )
        if self.y_range is None:
            self.y_range, self.u_range = lo_hi
        else:
            self.y_range = np.vstack(
                [np.minimum(self.y_range[0], lo_hi[0][0]), np.maximum(self.y_range[1], lo_hi[0][1])]
            )
            self.u_range = np.vstack(
                [np.minimum(self.u_range[0], lo_hi[1][0]), np.maximum(self.u_range[1], lo_hi[1][1])]
            )
        if self.tail is not None:
            tt, ty, tu = self.tail
            t, y, u = np.concatenate([tt, t]), np.concatenate([ty, y]), np.concatenate([tu, u])
        self.tail = (t[-3:].copy(), y[-3:].copy(), u[-3:].copy())
        if t.size < 8:
            return
        sig_y, sig_u = data_noise(y), data_noise(u)
        self.noise_chunks.append((t.size, sig_y, sig_u))
        count = max(self.samples or 0, self.seen)
        for j, text in outliers(y, t, sig_y, count=count, origin=0.0, columns=True):
            self.found.setdefault(j, text)

    def noise(self):
        """Noise std per position and force column (:func:`data_noise`; of a
        streamed record the median over its chunks)."""
        if self.whole is not None:
            return data_noise(self.whole[1]), data_noise(self.whole[2])
        if not self.noise_chunks:
            return np.zeros(self.y_range.shape[1]), np.zeros(self.u_range.shape[1])
        return (
            np.median([c[1] for c in self.noise_chunks], axis=0),
            np.median([c[2] for c in self.noise_chunks], axis=0),
        )

    def outliers(self, sig_y):
        if self.whole is not None:
            t, y, _ = self.whole
            return outliers(y, t, sig_y)
        return [self.found[j] for j in sorted(self.found)]

    def summary(self):
        """``(t, y, u)`` for :func:`not_ready_reasons`: the record, or for a
        streamed one its first and last times and per column its extremes."""
        if self.whole is not None:
            return self.whole
        return np.array([0.0, self.t_last]), self.y_range, self.u_range
