"""The window runner: one window at a time over the estimator's Functions,
shared by the streaming :meth:`AlgebraicEstimator.update` (one sample per
call) and the batch :meth:`AlgebraicEstimator.fit` (blocks of samples).

A window starts at a sample (``Regressors.init``); its first ``n_start``
steps go through ``Regressors.start`` and ``solve``, the others through the
block Function of ``step_solve`` (:mod:`._batch`).  Windows share their
boundary sample: the sample that completes one window starts the next.

What is reported is decided by :class:`ReportPolicy` for both paths: with
``hold`` the last completed window's estimate while a new window fills;
without ``hold``, or before any window has completed, the current window's
own estimate once one of its estimates was conditioned beyond the
replacement floor (else the held one, or NaN and ``not_ready``);
``implausible`` when the reported estimate is non-physical
(:func:`parameter_bounds`).

Readiness knows the working precision: ``rcond > min_rcond`` and
``rcond > RCOND_GROWTH * eps``, the same test as the generated C (where eps
is that of its real type; for double the two agree bit for bit).  A window's
ready estimate becomes the held one when the window closes; before that it
is reported only from rcond > :data:`RCOND_REPLACE_FLOOR`
(``max(RCOND_REPLACE_MIN, RCOND_REPLACE_GROWTH * eps)``), also as in the C.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model import parameter_kind
from ..status import Status
from ._batch import BlockRunner
from ._regressors import Regressors

__all__ = [
    "ReportPolicy",
    "WindowResult",
    "WindowRunner",
    "Report",
    "RCOND_GROWTH",
    "RCOND_FLOOR",
    "RCOND_REPLACE_GROWTH",
    "RCOND_REPLACE_FLOOR",
    "RCOND_REPLACE_MIN",
    "FLOAT_MAX_WINDOW_STEPS",
    "REJECT_FACTOR",
    "REJECT_MEMORY",
    "REJECT_FLOOR",
    "parameter_bounds",
    "outside_bounds",
]

_OK, _NOT_READY, _IMPLAUSIBLE = Status.OK.code, Status.NOT_READY.code, Status.IMPLAUSIBLE.code
_MISMATCH = Status.MISMATCH.code

#: A completed window whose fit error ``int w |P theta - Q|^2`` at its last
#: solve is more than this many times the smallest of the last
#: :data:`REJECT_MEMORY` accepted windows' (and whose relative residual is above
#: :data:`REJECT_FLOOR`) is rejected: its estimate does not become the held one,
#: and the held estimate is reported ``mismatch`` until a window is accepted
#: again.  Under a matched model the fit error is the noise's, the same in every
#: window of a stationary record: on matched noisy records (4 cases, 40 records,
#: windows 0.1-0.5 s) the ratio is at most 3.1; one wrong sample of 1e-3 m in
#: 1e-5 m noise makes it 20-30.
REJECT_FACTOR = 10.0
#: Accepted windows whose residuals are the reference of the rejection test.
REJECT_MEMORY = 4
#: Relative residual below which no window is rejected (as the verdict's
#: floor: a model error of 1e-4 of the force; noise-free records stay below).
REJECT_FLOOR = 1e-8

#: Growth factor G of the rounding in a solve: an estimate is ready only when
#: rcond > G eps (eps of the working precision), as well as rcond > min_rcond.
#: The error of a solve is about G' eps / rcond with G' measured <= 8e4 on
#: noise-free records (float C, codegen/README.md); G = 4e5 keeps an estimate
#: reported as ready within 1 % (float floor 0.048; double 8.9e-11, below any
#: usual min_rcond).
RCOND_GROWTH = 4.0e5

#: The readiness floor in double precision (Python, and the double C).
RCOND_FLOOR = RCOND_GROWTH * float(np.finfo(np.float64).eps)

#: Growth factor of the replacement floor: a window's estimate is reported
#: before the window closes (without ``hold`` in place of the held one, and in
#: a first window with nothing held) only once one of its estimates had
#: rcond > RCOND_REPLACE_GROWTH eps.  The readiness floor decides which
#: estimate a window leaves when it closes (then the window is complete:
#: worst 0.16 % in float over 20 minutes); mid-window errors are larger, so
#: this floor uses the largest G = err rcond / eps measured over 20 minutes of
#: float windows (1.5e4, mid-window: 3.2 % at rcond 0.048) for 1 %: float
#: 0.18 (worst own-window error beyond it 0.28 %), double 3.3e-10.
RCOND_REPLACE_GROWTH = 1.5e6

#: Smallest replacement floor whatever the precision: in double the errors of
#: a window's estimate are the quadrature's, not rounding's; over 20 minutes
#: of the noise-free benchmark (0.5 s windows) the worst own-window error with
#: rcond beyond 1e-5 / 2e-5 / 3e-5 / 5e-5 / 1e-4 was 1.8 % / 0.97 % / 0.72 % /
#: 0.62 % / 0.58 % (188-421 samples into a window), so 5e-5.  The first
#: estimate of the 1 s benchmark comes at 31.8 ms, 1.7e-4 off (27.1 ms from
#: min_rcond alone; 1e-4 would wait until 55.6 ms, the plain estimator's
#: until 80.6 ms).
RCOND_REPLACE_MIN = 5e-5

#: The replacement floor in double precision (Python, and the double C).
RCOND_REPLACE_FLOOR = max(RCOND_REPLACE_MIN, RCOND_REPLACE_GROWTH * float(np.finfo(np.float64).eps))

#: Longest window of a float C module, in samples: float accumulation of the
#: normal equations stays within 1 % up to about 3e5 samples (measured 0.28 %
#: at 2e5, 0.37 % at 3e5, 2.6 % at 6e5 on noise-free records).
FLOAT_MAX_WINDOW_STEPS = 2**18


def outside_bounds(theta, lower, strict) -> np.ndarray:
    """Whether estimates leave the physical range of :func:`parameter_bounds`.

    Parameters
    ----------
    theta : numpy.ndarray (..., p)
        Estimates (one per row).
    lower, strict : numpy.ndarray (p,)
        The bounds and whether each is strict (``theta > lower``) or not.

    Returns
    -------
    numpy.ndarray of bool (...)
        True where any parameter is outside (NaN compares as inside).
    """
    with np.errstate(invalid="ignore"):
        return np.where(strict, theta <= lower, theta < lower).any(axis=-1)


def parameter_bounds(model) -> tuple[np.ndarray, np.ndarray]:
    """Physical lower bounds of a model's parameters, from their kinds.

    A mass must be > 0, a damper, a spring or a Coulomb friction >= 0 (they
    dissipate or store energy); a cubic spring (softening or hardening), an
    offset and other kinds of parameter have no bound.

    Parameters
    ----------
    model : Model
        The model (its parameter names give their kinds).

    Returns
    -------
    lower : numpy.ndarray (p,)
        Lower bound of each parameter (``-inf``: none).
    strict : numpy.ndarray (p,) of bool
        True where the bound is strict (``theta > lower``).

    Examples
    --------
    >>> from msd_casadi import chain
    >>> from msd_casadi.identification import parameter_bounds
    >>> lower, strict = parameter_bounds(chain(1))
    >>> lower.tolist(), strict.tolist()
    ([0.0, 0.0, 0.0], [True, False, False])
    """
    kinds = [parameter_kind(name) for name in model.names]
    lower = np.array([0.0 if k in ("m", "c", "k", "fc") else -np.inf for k in kinds])
    strict = np.array([k == "m" for k in kinds])
    return lower, strict


def fit_error(A, b, c, theta) -> float:
    """``int w |P theta - Q|^2 = c - 2 b . theta + theta^T A theta`` from a
    window's normal equations (numpy)."""
    return c - 2.0 * b @ theta + theta @ A @ theta


@dataclass
class WindowResult:
    """Final estimate of one estimation window.

    Parameters
    ----------
    t_start, t_end : float
        Times of the window's first and last samples, s (from the record's
        first sample).
    theta : numpy.ndarray (p,)
        The window's last ready estimate, SI units (NaN if it never became
        ready).
    rcond : float
        Conditioning figure at the window's last sample.
    ready : bool
        True if ``theta`` is an estimate.
    t_ready : float or None
        First time (s, from the record's first sample) the window's own
        estimate was ready; None if never.
    residual : float
        Relative fit residual ``int w |P theta - Q|^2 / int w |Q|^2`` of
        ``theta`` over the whole window (NaN if not ready).
    energy : float
        ``int w |Q|^2`` over the window, normalised time (the residual's
        denominator).
    steps : int
        Sample steps in the window.
    rejected : bool
        True if the window's fit error was far above the previous windows'
        (:data:`REJECT_FACTOR`): its estimate did not become the held one.
    source : {"equation-error", "efficient"}
        What gave ``theta``: the algebraic estimator, or the refined
        instrumental-variable step of ``method="efficient"``.
    """

    t_start: float
    t_end: float
    theta: np.ndarray
    rcond: float
    ready: bool
    t_ready: float | None
    residual: float = float("nan")
    energy: float = 0.0
    steps: int = 0
    rejected: bool = False
    source: str = "equation-error"


@dataclass
class ReportPolicy:
    """Reporting state shared by the streaming and the batch paths; ``lower``
    and ``strict`` (:func:`parameter_bounds`, None: no bounds) make a
    non-physical reported estimate ``implausible``."""

    p: int
    hold: bool
    lower: np.ndarray | None = None
    strict: np.ndarray | None = None
    theta_window: np.ndarray | None = None
    replaces: bool = False
    last_good: np.ndarray | None = None
    references: list = field(default_factory=list)
    rejected: int = 0
    last_rejected: bool = False

    def statuses(self, rep, held=None) -> np.ndarray:
        """Status codes of reported estimates ``rep`` (K, p): ``not_ready``
        where not finite, ``implausible`` where outside the bounds,
        ``mismatch`` where ``held`` (K,) bool says the held estimate is
        reported after a rejected window, else ``ok``."""
        finite = np.isfinite(rep).all(axis=1)
        status = np.where(finite, _OK, _NOT_READY).astype(np.int8)
        if held is not None and self.last_rejected:
            status[finite & held] = _MISMATCH
        if self.lower is not None:
            status[finite & outside_bounds(rep, self.lower, self.strict)] = _IMPLAUSIBLE
        return status

    def status_of(self, theta) -> Status:
        """The status of the held estimate ``theta`` (p,) reported alone."""
        held = np.array([True])
        return Status.from_code(int(self.statuses(np.asarray(theta)[None, :], held)[0]))

    def block(self, theta, ready, replaces=None):
        """Reported estimates, status codes and the window's own estimates
        for K consecutive samples of one window; ``theta`` (K, p), ``ready``
        (K,) bool; ``replaces`` (K,) bool (None: all True): whether each
        sample's estimate, if ready, is conditioned beyond
        :data:`RCOND_REPLACE_FLOOR`; from the first such estimate on, the
        window's estimates are reported (without ``hold``, or with nothing
        held)."""
        K = ready.size
        replaces = np.ones(K, bool) if replaces is None else replaces
        idx = np.maximum.accumulate(np.where(ready, np.arange(K), -1))
        prev = np.full(self.p, np.nan) if self.theta_window is None else self.theta_window
        win = np.where((idx >= 0)[:, None], theta[np.maximum(idx, 0)], prev[None, :])
        own = np.isfinite(win).all(axis=1)
        fallback = self.last_good if self.last_good is not None else np.full(self.p, np.nan)
        # a window's latest ready estimate is reported before the window
        # closes only once one of its ready estimates was conditioned beyond
        # the replacement floor, with or without a held estimate (the first
        # window after a start or a reset too: with nothing to fall back on
        # it is not ready until then, or until it closes ready), and never
        # over a held one with hold
        passed = np.logical_or.accumulate(ready & replaces) | self.replaces
        own &= passed
        if self.last_good is not None:
            own &= not self.hold
        rep = np.where(own[:, None], win, fallback[None, :])
        if idx[-1] >= 0:
            self.theta_window = theta[idx[-1]].copy()
        self.replaces = bool(passed[-1])
        return rep, self.statuses(rep, ~own), win

    def end_window(self, residual=float("nan"), error=float("nan")):
        """Close the current window; returns the estimate now reported.

        ``residual`` and ``error`` are the relative and absolute fit error of
        the window's last solve when that solve was ready (its estimate is
        the window's), else NaN.  The window's estimate becomes the held one
        unless the window is rejected (:data:`REJECT_FACTOR`)."""
        if self.theta_window is not None:
            refs = self.references
            if refs and residual > REJECT_FLOOR and error > REJECT_FACTOR * min(refs):
                self.rejected += 1
                self.last_rejected = True
            else:
                self.last_good = self.theta_window
                self.last_rejected = False
                if error >= 0:
                    self.references = (refs + [error])[-REJECT_MEMORY:]
        self.theta_window = None
        self.replaces = False
        return self.last_good


@dataclass
class Report:
    """What a block of samples gave: per sample the reported estimate
    ``theta`` (K, p), the status code, the window's own estimate, the
    conditioning figure and the relative fit residual."""

    theta: np.ndarray
    status: np.ndarray
    theta_window: np.ndarray
    rcond: np.ndarray
    residual: np.ndarray


@dataclass
class _Window:
    """The running window."""

    S: np.ndarray
    t_start: float
    steps: int = 0
    t_ready: float | None = None
    theta: np.ndarray | None = None
    rcond: float = 0.0
    last_ready: bool = False
    last_residual: float = float("nan")


@dataclass
class WindowRunner:
    """Windows of ``W`` steps (None: one window) at normalised sample time
    ``h`` and time scale ``T``, evaluated with ``block`` (a
    :class:`BlockRunner` of ``step_solve``); readiness ``rcond > min_rcond``
    and ``rcond >`` :data:`RCOND_FLOOR` with a finite estimate; without
    ``hold`` a ready estimate replaces a held one while ``rcond >``
    :data:`RCOND_REPLACE_FLOOR`."""

    reg: Regressors
    block: BlockRunner
    h: float
    T: float
    W: int | None
    min_rcond: float
    policy: ReportPolicy
    index: int = 0
    window: _Window | None = field(default=None, repr=False)
    iv: object = field(default=None, repr=False)  # an EfficientStage (method "efficient")

    @property
    def remaining(self) -> int | None:
        """Steps left in the current window (None: unbounded)."""
        return None if self.W is None else self.W - self.window.steps

    @property
    def startup_left(self) -> int:
        """Start-up steps the current window still has to take."""
        return max(0, self.reg.n_start - self.window.steps)

    @property
    def full(self) -> bool:
        return self.W is not None and self.window.steps >= self.W

    def begin(self, y, u, t: float, continuous: bool = False):
        """Start a window at the sample ``(y, u)`` taken at time t
        (``continuous``: the last window ended at this sample)."""
        S = np.array(self.reg.init(y, u)).ravel()
        self.window = _Window(S=S, t_start=t, theta=np.full(self.reg.model.n_params, np.nan))
        if self.iv is not None:
            self.iv.begin(y, u, self.policy.last_good, continuous)

    def feed(self, Y, U, t) -> Report:
        """The next samples of the current window: ``Y`` (K, n), ``U`` (K, m)
        at times ``t`` (K,); K at most :attr:`remaining`, and at most
        :attr:`startup_left` plus the block size."""
        reg, w, K = self.reg, self.window, Y.shape[0]
        p = reg.model.n_params
        th, rc, rs = np.empty((K, p)), np.empty(K), np.empty(K)
        i = 0
        while i < K and w.steps < reg.n_start:  # start-up steps, one by one
            S = reg.start(w.S, Y[i], U[i], w.steps, self.h, self.T)
            theta, rcond, resid = reg.solve(S)
            w.S = np.array(S).ravel()
            th[i], rc[i], rs[i] = np.array(theta).ravel(), float(rcond), float(resid)
            w.steps += 1
            i += 1
        if i < K:  # the same step_solve, through the buffer interface
            w.S, th[i:], rc[i:], rs[i:] = self.block(w.S, Y[i:], U[i:], w.steps, self.h, self.T)
            w.steps += K - i
        ready = (rc > self.min_rcond) & (rc > RCOND_FLOOR) & np.isfinite(th).all(axis=1)
        if w.t_ready is None and ready.any():
            w.t_ready = float(t[int(np.argmax(ready))])
        rep, status, win = self.policy.block(th, ready, rc > RCOND_REPLACE_FLOOR)
        w.last_ready, w.last_residual = bool(ready[-1]), float(rs[-1])
        w.theta, w.rcond = win[-1], float(rc[-1])
        if self.iv is not None:
            self.iv.feed(Y, U)
        return Report(rep, status, win, rc, rs)

    def normal(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The current window's normal equations: ``A`` (p, p), ``b`` (p,) and
        ``c = int w |Q|^2``."""
        S, lay = self.window.S, self.reg.layout
        with np.errstate(all="ignore"):  # an overflowed state stays inf/NaN
            A = self.reg.normal_matrix(S)
        return A, S[lay["b"]].copy(), float(S[lay["c"]][0])

    def close(self, t_end: float) -> tuple[WindowResult, np.ndarray | None]:
        """End the current window: its result and the estimate now reported
        (the last completed window's, None if there is none)."""
        w = self.window
        A, b, c = self.normal()
        source = "equation-error"
        theta_iv = None if self.iv is None else self.iv.close()
        if theta_iv is not None:  # the window's estimate is the IV step's
            w.theta, w.last_ready, source = theta_iv, True, "efficient"
            self.policy.theta_window = theta_iv.copy()
            S, lay = w.S, self.reg.layout  # the fit error as the generated C computes it
            J = float(self.reg.fit_function(S[lay["A"]], S[lay["b"]], S[lay["c"]], theta_iv))
            with np.errstate(all="ignore"):
                w.last_residual = max(J, 0.0) / c if c > 0 else np.nan
        ready = bool(np.isfinite(w.theta).all())
        with np.errstate(all="ignore"):
            J = fit_error(A, b, c, w.theta) if ready else np.nan
            residual = max(J, 0.0) / c if ready and c > 0 else np.nan
        result = WindowResult(
            t_start=w.t_start,
            t_end=t_end,
            theta=w.theta.copy(),
            rcond=w.rcond,
            ready=ready,
            t_ready=w.t_ready,
            residual=float(residual),
            energy=float(c),
            steps=w.steps,
            source=source,
        )
        self.index += 1
        before = self.policy.rejected
        if w.last_ready:  # the last solve's estimate is the window's: judge it
            held = self.policy.end_window(w.last_residual, w.last_residual * c)
        else:
            held = self.policy.end_window()
        result.rejected = self.policy.rejected > before
        return result, held
