"""Sampled closed loop: exact plant, GPI controller and on-line identification.

The plant ``M x'' + C x' + K x = B u`` is propagated exactly between
samples with the force held constant over each sample interval (zero-order
hold; ``x_{k+1} = A_d x_k + B_d u_k`` with the matrix-exponential
discretisation, so the only approximations in a run are the controller's and
the estimator's own).  At every sample ``t_k = k h``:

1. the positions are measured with additive white noise
   (``y_k = x_k + sigma_y n_k``);
2. the GPI controller (:class:`~msd_casadi.control.GPIController`) computes
   the force ``u_k`` from ``y_k`` and the reference, with the parameters it
   currently uses (plus a known additive excitation, if any);
3. in the adaptive-like mode the :class:`~msd_casadi.AlgebraicEstimator`
   is updated in streaming mode with ``y_k`` and the force at ``t_k``;
4. the plant receives ``u_k + sigma_u w_k`` until ``t_{k+1}``: the force
   noise is an actuator disturbance the controller and the estimator do not
   see.

The noise is drawn from ``seed`` the same way in every run, so runs with
different controller parameters see the same noise.

Evaluation.  Between parameter decisions the loop is evaluated in blocks of
``check_every`` seconds by one CasADi Function (the GPI step and the plant
step mapped over the block); the estimator is then fed the block's samples
one by one through :meth:`AlgebraicEstimator.update`.  The controller's
parameters change only at block ends, from the estimates of the samples up
to there, so this is the same causal loop as a sample-by-sample one, only
faster.

Force given to the estimator.  The estimator integrates its samples as if
they were a smooth signal; the held force is not, and taking ``u_k`` as the
force at ``t_k`` shifts it by half a sample (an O(h) bias on the estimates,
mostly on the dampers).  The estimator is given ``(u_{k-1} + u_k) / 2``, the
centred value of the held force at ``t_k``, which leaves an O(h^2) error.

Switching criterion (adaptive-like mode).  The estimator runs from ``t = 0``
(until ``identify_until``, the end of the identification phase, if given);
the controller uses the nominal parameters until the estimate is **ready and
settled** and ``t >= t_min``:

* every ``check_every`` seconds the estimate of the estimator's current
  window (``StepResult.theta_window``) is examined;
* it is *settled* when it has been ready at every check of the last ``span``
  seconds (within one estimation window) and the relative spread of every
  parameter over those checks, ``(max - min) / |mean|``, is below ``tol``
  (and its masses are positive);
* the controller switches at the first check with ``t >= t_min`` after a
  settled estimate was found, to the *latest* settled estimate (the
  estimate keeps improving while the excitation lasts).

Readiness alone is not enough: on noisy data the normal matrix is well
conditioned within milliseconds, long before the estimate means anything.
``t_min`` lets the switch wait for a quiet moment: with bumpless transfer
and good parameters the tracking error continues from its value at the
switch along the designed error dynamics, so switching while the nominal
controller still has a large error carries that error over.

No force jump.  Switching parameters at once would step the force (by tens
of newtons in the demo: with wrong stiffnesses the nominal velocity
reconstruction drifts, and the integral of the error has absorbed that).
The switch is a bumpless transfer (:func:`~msd_casadi.control.gpi_transfer_function`):
at every sample where the parameters change, the controller's innermost
integral of the error is shifted so that the new parameters give exactly
the force the previous ones would have given.  The parameters are moreover
blended over ``blend`` seconds along the rest-to-rest polynomial,
``theta = theta_nom + psi((t - t_s) / blend) (theta_id - theta_nom)``, which
spreads the change of the force *rate* over the blend.  The bound on the
force step caused by the switch is therefore zero up to round-off; the run
measures it (``switch_step``: at every blend sample, the force actually
applied minus the force the previous parameters would have given from the
same state and measurement) and reports what an immediate switch without
transfer would have caused (``du_naive``) and the largest sample-to-sample
change of the force around the switch (``force_step_max``, noise included).
Because the controller integrates ``u`` and ``y`` rather than
parameter-dependent quantities, the velocity reconstruction is at once the
one of the new parameters.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import InputError, as_floats, is_number
from ..identification import AlgebraicEstimator
from ..model import Model
from ..plant import Reference, foh_discretize, psi
from ._common import _check_theta
from ._gains import Gains
from ._gpi import GPIController, gpi_function, gpi_transfer_function

__all__ = [
    "SwitchSettings",
    "ClosedLoopResult",
    "simulate_closed_loop",
    "zoh_discretize",
    "tracking_rms",
    "max_force_step",
]


def zoh_discretize(A, B, dt):
    """Exact zero-order-hold discretisation ``x_{k+1} = Ad x_k + Bd u_k``.

    Parameters
    ----------
    A : array_like (nx, nx)
        State matrix.
    B : array_like (nx, nu)
        Input matrix.
    dt : float
        Sample time, s.

    Returns
    -------
    tuple of numpy.ndarray
        ``(Ad, Bd)`` with ``Bd = int_0^dt e^{A s} ds B``: the first-order-hold
        matrices of :func:`msd_casadi.plant.foh_discretize` without the slope
        term.

    Examples
    --------
    >>> import numpy as np
    >>> from msd_casadi.control import zoh_discretize
    >>> Ad, Bd = zoh_discretize(np.zeros((1, 1)), np.ones((1, 1)), 0.1)
    >>> round(float(Ad[0, 0]), 12), round(float(Bd[0, 0]), 12)
    (1.0, 0.1)
    """
    Ad, G1, _ = foh_discretize(np.asarray(A, dtype=float), np.asarray(B, dtype=float), dt)
    return Ad, G1


@dataclass
class SwitchSettings:
    """When and how the adaptive-like loop moves to the identified parameters.

    Parameters
    ----------
    check_every : float
        Interval between examinations of the estimate, s.
    span : float
        Time over which the estimate must have stayed within ``tol``, s.
    tol : float
        Largest relative spread ``(max - min) / |mean|`` of any parameter
        over ``span``.
    t_min : float
        Earliest switch time, s.
    blend : float
        Duration of the parameter blend, s (0: at once, still bumpless).
    bumpless : bool
        Shift the controller's integral of the error at every parameter
        change so that the force does not step (see the module notes).

    Raises
    ------
    InputError
        A non-positive ``check_every``, ``span`` or ``tol``, a negative
        ``t_min`` or ``blend``, or ``span < check_every``.
    """

    check_every: float = 0.01
    span: float = 0.1
    tol: float = 0.01
    t_min: float = 0.0
    blend: float = 0.05
    bumpless: bool = True

    def __post_init__(self):
        for name in ("check_every", "span", "tol"):
            v = getattr(self, name)
            if not (is_number(v) and v > 0):
                raise InputError(f"SwitchSettings.{name} must be positive, got {v!r}")
        for name in ("t_min", "blend"):
            v = getattr(self, name)
            if not (is_number(v) and v >= 0):
                raise InputError(f"SwitchSettings.{name} must be >= 0, got {v!r}")
        if self.span < self.check_every:
            raise InputError("SwitchSettings.span must cover at least one check interval")


@dataclass
class ClosedLoopResult:
    """One closed-loop run, as :func:`simulate_closed_loop` returns it.

    Parameters
    ----------
    t : numpy.ndarray (N,)
        Sample times, s.
    x : numpy.ndarray (N, 2n)
        True plant state ``[positions (m), velocities (m/s)]`` at the samples.
    y : numpy.ndarray (N, n)
        Measured (noisy) positions, m.
    u : numpy.ndarray (N, m)
        Commanded forces (held over each sample interval), N.
    u_applied : numpy.ndarray (N, m)
        Forces the plant received (commanded plus actuator noise), N.
    ref : numpy.ndarray (3, N, n)
        Reference and its first two derivatives.
    e : numpy.ndarray (N, n)
        Tracking error of the true positions ``x - y*``, m.
    t_theta : numpy.ndarray (K,)
        Times of the parameter records, s.
    theta_control : numpy.ndarray (K, p)
        Parameters the controller used.
    theta_estimate : numpy.ndarray (K, p) or None
        The estimator's current-window estimate (NaN when not ready);
        None without identification.
    t_ready : float or None
        Time of the first ready estimate, s.
    t_settled : float or None
        First time an estimate was found settled, s.
    t_switch : float or None
        First sample with identified (blended) parameters, s.
    t_identified : float or None
        Time of the estimate switched to (the latest settled one), s.
    theta_identified : numpy.ndarray (p,) or None
        Parameters switched to.
    du_naive : float or None
        Largest force step (any channel, N) an immediate switch to the
        identified parameters without transfer would have caused at the
        first switched sample.
    switch_step : float or None
        Largest force step the parameter change itself caused at any blend
        sample, N: the force with the new parameters (after the transfer)
        minus the force the previous parameters would have given from the
        same state and measurement.  Zero up to round-off when bumpless.
    force_step_max : float or None
        Largest sample-to-sample force change ``|u_k - u_(k-1)|`` from
        ``t_settled`` to the end of the blend plus 50 ms, N (what the
        actuators see, noise included).
    settings : dict
        The run's settings (JSON-ready).
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    u_applied: np.ndarray
    ref: np.ndarray
    e: np.ndarray
    t_theta: np.ndarray
    theta_control: np.ndarray
    theta_estimate: np.ndarray | None = None
    t_ready: float | None = None
    t_settled: float | None = None
    t_switch: float | None = None
    t_identified: float | None = None
    theta_identified: np.ndarray | None = None
    du_naive: float | None = None
    switch_step: float | None = None
    force_step_max: float | None = None
    settings: dict = field(default_factory=dict)

    def rms(self, t_from: float = 0.0, t_to: float | None = None) -> float:
        """Tracking-error RMS over all channels and a time span.

        Parameters
        ----------
        t_from : float, default 0
            Start of the span, s.
        t_to : float, optional
            End of the span, s (default the end of the run).

        Returns
        -------
        float
            RMS of :attr:`e` over ``t_from <= t <= t_to``, m.
        """
        return tracking_rms(self.t, self.e, t_from, t_to)

    def max_force_step(self, t_from: float, t_to: float) -> float:
        """Largest sample-to-sample force change over a time span.

        Parameters
        ----------
        t_from, t_to : float
            The span, s.

        Returns
        -------
        float
            Largest ``|u_k - u_(k-1)|`` (any channel) for
            ``t_from <= t_k <= t_to``, N.
        """
        return max_force_step(self.t, self.u, t_from, t_to)


def max_force_step(t, u, t_from, t_to) -> float:
    """Largest sample-to-sample change of the forces over a time span.

    Parameters
    ----------
    t : array_like (N,)
        Sample times, s.
    u : array_like (N, m)
        Forces, N.
    t_from, t_to : float
        The span, s.

    Returns
    -------
    float
        Largest ``|u_k - u_(k-1)|`` over the channels and the samples
        ``k >= 1`` with ``t_from <= t_k <= t_to``, N.

    Raises
    ------
    InputError
        If no sample falls in the span.

    Examples
    --------
    >>> from msd_casadi.control import max_force_step
    >>> max_force_step([0.0, 1.0, 2.0], [[0.0], [1.0], [-0.5]], 0.0, 2.0)
    1.5
    """
    t = np.asarray(t)
    du = np.abs(np.diff(np.asarray(u), axis=0)).max(axis=1)
    sel = (t[1:] >= t_from) & (t[1:] <= t_to)
    if not sel.any():
        raise InputError(f"no samples in [{t_from}, {t_to}]")
    return float(du[sel].max())


def tracking_rms(t, e, t_from=0.0, t_to=None) -> float:
    """RMS of the tracking error over all channels and a time span.

    Parameters
    ----------
    t : array_like (N,)
        Sample times, s.
    e : array_like (N, n)
        Tracking error, m.
    t_from : float, default 0
        Start of the span, s.
    t_to : float, optional
        End of the span, s (default the last sample).

    Returns
    -------
    float
        RMS over the samples with ``t_from <= t <= t_to``, m.

    Raises
    ------
    InputError
        If no sample falls in the span.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> msd.tracking_rms([0.0, 0.1, 0.2], [[0.0], [3e-3], [4e-3]], t_from=0.1)
    0.0035355339059327377
    """
    t = np.asarray(t)
    sel = (t >= t_from) & (t <= (t[-1] if t_to is None else t_to))
    if not sel.any():
        raise InputError(f"no samples in [{t_from}, {t_to}]")
    return float(np.sqrt(np.mean(np.square(np.asarray(e)[sel]))))


_LOOP_CACHE: dict = {}


def _loop_function(model: Model, q: int, Ad, Bd, K: int, transfer: bool) -> ca.Function:
    """``K`` closed-loop samples as one Function: the GPI step of
    :func:`~msd_casadi.control.gpi_function` (after the bumpless transfer of
    :func:`~msd_casadi.control.gpi_transfer_function` when ``transfer``) and
    the exact ZOH plant step.

    ``msd_loop_K(xp, xi, ny, nu, r, dr, ddr, u_ext, theta_prev, theta, bump, k, h)
    -> xp_next, xi_next, y, u, status``: every input after ``xi`` and every
    output holds one column per sample (``xp_next``/``xi_next`` the states
    after each sample, ``y`` the measured positions, ``u`` the commanded
    forces); ``bump`` (1 x K) is 1 where the parameters change from
    ``theta_prev``; the gains ``k`` and ``h`` are shared.
    """
    key = (model.key(), q, Ad.tobytes(), Bd.tobytes(), K, transfer)
    fn = _LOOP_CACHE.get(key)
    if fn is not None:
        return fn
    gpi = gpi_function(model, q)
    n, m, p = model.n, model.n_inputs, model.n_params
    xp, xi = ca.MX.sym("xp", Ad.shape[0]), ca.MX.sym("xi", gpi.size1_in(0))
    ny, nu = ca.MX.sym("ny", n), ca.MX.sym("nu", m)
    r, dr, ddr = ca.MX.sym("r", n), ca.MX.sym("dr", n), ca.MX.sym("ddr", n)
    u_ext = ca.MX.sym("u_ext", m)
    th_prev, th = ca.MX.sym("theta_prev", p), ca.MX.sym("theta", p)
    bump = ca.MX.sym("bump")
    k, h = ca.MX.sym("k", q + 2, n), ca.MX.sym("h")
    y = xp[:n] + ny
    ok_t = 1
    if transfer:
        xi_t, _, ok_t = gpi_transfer_function(model, q)(xi, y, r, dr, ddr, u_ext, th_prev, th, k, h)
        xi_use = ca.if_else(bump, xi_t, xi)
    else:
        xi_use = xi
    u, xi_n, _, _, ok = gpi(xi_use, y, r, dr, ddr, u_ext, th, k, h)
    xp_n = ca.mtimes(ca.DM(Ad), xp) + ca.mtimes(ca.DM(Bd), u + nu)
    ins = [xp, xi, ny, nu, r, dr, ddr, u_ext, th_prev, th, bump, k, h]
    names = [
        "xp",
        "xi",
        "ny",
        "nu",
        "r",
        "dr",
        "ddr",
        "u_ext",
        "theta_prev",
        "theta",
        "bump",
        "k",
        "h",
    ]
    step = ca.Function(
        "msd_loop_step",
        ins,
        [xp_n, xi_n, y, u, ok * ok_t],
        names,
        ["xp_next", "xi_next", "y", "u", "status"],
    )
    fn = step.mapaccum(f"msd_loop_{K}", K, 2)
    if len(_LOOP_CACHE) > 64:
        _LOOP_CACHE.clear()
    _LOOP_CACHE[key] = fn
    return fn


def simulate_closed_loop(
    model: Model,
    theta,
    reference: Reference,
    gains: Gains,
    duration: float,
    *,
    dt: float = 1e-4,
    theta_control=None,
    adaptive: bool = False,
    x0=None,
    noise_y: float = 0.0,
    noise_u: float = 0.0,
    seed: int = 0,
    excitation=None,
    estimator_options: dict | None = None,
    switch: SwitchSettings | None = None,
    identify_after_switch: bool = False,
    identify_until: float | None = None,
    record_every: int = 10,
) -> ClosedLoopResult:
    """Run the sampled closed loop (see the module notes).

    Parameters
    ----------
    model : Model
        Plant and controller model (B square and invertible).
    theta : array_like (p,)
        True plant parameters.
    reference : Reference
        Reference positions (n channels).
    gains : Gains
        GPI gains (:func:`~msd_casadi.control.gpi_gains`).
    duration : float
        Length of the run, s.
    dt : float, default 1e-4
        Sample (control) time h, s.
    theta_control : array_like (p,), optional
        Parameters the controller uses (default: the true ones).  In the
        adaptive-like mode, the nominal parameters it starts with.
    adaptive : bool, default False
        Run the estimator on-line and switch to its estimate once ready and
        settled (see the module notes).
    x0 : array_like (2n,), optional
        Initial plant state ``[x, x']`` (m, m/s); default at rest at the
        reference's initial position.
    noise_y, noise_u : float
        Standard deviations of the position measurement noise (m) and of the
        actuator force noise (N).
    seed : int
        Seed of the noise (same noise for every run with the same seed).
    excitation : callable or array_like, optional
        Known additive force: ``excitation(t) -> (N, m)`` for the sample
        times, or an (N, m) array; added to the controller's force and
        included in its velocity reconstruction.  (A high-gain loop rejects
        most of a force excitation; a :class:`~msd_casadi.plant.Multisine`
        added to the reference moves the carriages by design instead.)
    estimator_options : dict, optional
        Keyword arguments of :class:`~msd_casadi.AlgebraicEstimator` (default
        one window for the whole run).
    switch : SwitchSettings, optional
        Switching criterion and blend (defaults of :class:`SwitchSettings`).
    identify_after_switch : bool, default False
        Keep updating the estimator after the switch (for its record only;
        the controller keeps the parameters it switched to).
    identify_until : float, optional
        Stop updating the estimator after this time, s (the end of the
        identification phase; default: never, or the switch).
    record_every : int, default 10
        Record the parameters every this many samples.

    Returns
    -------
    ClosedLoopResult
    """
    th_true = _check_theta(model, theta)
    _check_run(model, reference, duration, record_every, noise_y, noise_u, estimator_options)
    ctrl = GPIController(model, gains, dt, th_true if theta_control is None else theta_control)
    t = np.arange(int(round(duration / dt)) + 1) * dt
    drive = _drive(model, th_true, reference, t, dt, excitation, x0, noise_y, noise_u, seed)
    est = None
    if adaptive:
        opts = dict(estimator_options or {})
        opts.setdefault("window", None)
        est = AlgebraicEstimator(model=model, dt=dt, **opts)
    sw = switch or SwitchSettings()
    run = _Run(model, ctrl, sw, drive, est, identify_until, identify_after_switch)
    run.simulate()
    return run.result(record_every, estimator_options)


def _check_run(model, reference, duration, record_every, noise_y, noise_u, estimator_options):
    """The arguments of :func:`simulate_closed_loop` the controller does not check."""
    n = model.n
    if reference.n != n:
        raise InputError(f"the reference has {reference.n} channels, the model {n} positions")
    if not (is_number(duration) and duration > 0):
        raise InputError(f"duration must be positive, got {duration!r}")
    if not (is_number(record_every) and int(record_every) == record_every and record_every >= 1):
        raise InputError(f"record_every must be an integer >= 1, got {record_every!r}")
    for name, v in (("noise_y", noise_y), ("noise_u", noise_u)):
        if not (is_number(v) and v >= 0):
            raise InputError(f"{name} must be a standard deviation >= 0, got {v!r}")
    known = set(inspect.signature(AlgebraicEstimator).parameters) - {"model", "dt"}
    unknown = sorted(set(estimator_options or {}) - known)
    if unknown:
        raise InputError(
            f"estimator_options: {', '.join(unknown)} not an option of AlgebraicEstimator "
            f"({', '.join(sorted(known))})"
        )


@dataclass
class _Drive:
    """What the plant and the sensors do in one run, at the sample times ``t``:
    the reference ``R`` (3, N, n), the known force excitation ``U_ext``, the
    position and force noise ``Ny``, ``Nu``, the exact ZOH plant ``Ad``, ``Bd``
    and its initial state ``x0``."""

    t: np.ndarray
    R: np.ndarray
    U_ext: np.ndarray
    Ny: np.ndarray
    Nu: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    x0: np.ndarray
    settings: dict


def _drive(model, th_true, reference, t, dt, excitation, x0, noise_y, noise_u, seed) -> _Drive:
    N, n, m = t.size, model.n, model.n_inputs
    R = reference.evaluate(t, order=2)
    if excitation is None:
        U_ext = np.zeros((N, m))
    else:
        U_ext = as_floats(excitation(t) if callable(excitation) else excitation, "excitation")
        if U_ext.ndim == 1:
            U_ext = U_ext[:, None]
        if U_ext.shape != (N, m) or not np.all(np.isfinite(U_ext)):
            raise InputError(f"excitation must be finite and (N, m) = {(N, m)}, got {U_ext.shape}")
    rng = np.random.default_rng(seed)
    Ny = noise_y * rng.standard_normal((N, n))
    Nu = noise_u * rng.standard_normal((N, m))
    A, Bs, _, _ = model.state_space(th_true)
    Ad, Bd = zoh_discretize(A, Bs, dt)
    xp = np.concatenate([R[0, 0], R[1, 0]]) if x0 is None else as_floats(x0, "x0").ravel()
    if xp.size != 2 * n or not np.all(np.isfinite(xp)):
        raise InputError(f"x0 must be {2 * n} finite numbers, got {xp.size}")
    settings = dict(
        dt=dt, noise_y=noise_y, noise_u=noise_u, seed=seed, excitation=excitation is not None
    )
    return _Drive(t, R, U_ext, Ny, Nu, Ad, Bd, xp, settings)


class _Run:
    """One run of :func:`simulate_closed_loop`: the loop evaluated block by
    block (``check_every`` seconds, one CasADi Function per block: the GPI
    step and the plant step mapped over the block), the estimator fed the
    block's samples one by one, and the switching decision at block ends.
    The controller's parameters change only at block ends, from the
    estimates of the samples up to there: the same causal loop as a
    sample-by-sample one, only faster."""

    def __init__(self, model, ctrl, sw, drive, est, identify_until, identify_after_switch):
        self.model, self.ctrl, self.sw, self.d, self.est = model, ctrl, sw, drive, est
        self.identify_until, self.identify_after_switch = identify_until, identify_after_switch
        N, n, m, p = drive.t.size, model.n, model.n_inputs, model.n_params
        dt = ctrl.dt
        self.X = np.empty((N, 2 * n))
        self.Y = np.empty((N, n))
        self.U = np.empty((N, m))
        self.TH = np.empty((N, p))  # parameters used at every sample
        # controller state before every sample (before any transfer)
        self.XI_in = np.empty((N, ctrl.state.size))
        self.TH_e = np.full((N, p), np.nan) if est is not None else None
        self.K_block = max(1, int(round(sw.check_every / dt)))
        self.n_span = int(round(sw.span / sw.check_every)) + 1
        self.n_blend = max(1, int(round(sw.blend / dt)))
        self.buf: list = []
        self.buf_window = -1
        self.t_ready = self.t_settled = self.t_ident = None
        self.th_id = self.k_switch = None
        self.identifying = est is not None
        self.u_prev = None

    def schedule(self, ks):
        """Parameters of the controller at the samples ``ks``: nominal, then
        blended to the identified ones from the switch on."""
        th_nom, p = self.ctrl.theta, self.model.n_params
        if self.k_switch is None:
            return np.broadcast_to(th_nom, (ks.size, p))
        lam = np.clip((ks - self.k_switch + 1) / self.n_blend, 0.0, 1.0)
        lam = np.where(ks >= self.k_switch, psi(lam), 0.0)
        return th_nom[None, :] + lam[:, None] * (self.th_id - th_nom)[None, :]

    def simulate(self):
        N = self.d.t.size
        xp, xi, th_last = self.d.x0, self.ctrl.state, self.ctrl.theta
        k_a = 0
        while k_a < N:
            K = min(self.K_block, N - k_a)
            ks = np.arange(k_a, k_a + K)
            xp, xi, th_last = self._block(ks, xp, xi, th_last)
            if self.identifying:
                self._identify(ks)
            k = int(ks[-1])
            if (
                self.th_id is not None
                and self.k_switch is None
                and self.d.t[k] >= self.sw.t_min
                and k + 1 < N
            ):
                self.k_switch = k + 1
                if not self.identify_after_switch:
                    self.identifying = False
            k_a += K

    def _block(self, ks, xp, xi, th_last):
        """Samples ``ks`` of the plant and the controller; returns the state after them."""
        d, K, TH = self.d, ks.size, self.TH
        TH[ks] = self.schedule(ks)
        TH_prev = np.vstack([th_last[None, :], TH[ks][:-1]])
        bump = np.any(TH[ks] != TH_prev, axis=1).astype(float)
        transfer = bool(self.sw.bumpless and bump.any())
        f = _loop_function(self.model, self.ctrl.integrals, d.Ad, d.Bd, K, transfer)
        R = d.R[:, ks]
        xp_n, xi_n, yb, ub, ok = f(
            xp,
            xi,
            d.Ny[ks].T,
            d.Nu[ks].T,
            R[0].T,
            R[1].T,
            R[2].T,
            d.U_ext[ks].T,
            TH_prev.T,
            TH[ks].T,
            bump[None, :],
            self.ctrl.gains.k,
            self.ctrl.dt,
        )
        if not np.all(np.array(ok) == 1):
            bad = int(ks[int(np.argmin(np.array(ok).ravel()))])
            raise InputError(
                f"non-finite controller input at t = {d.t[bad]:g} s; no force computed"
            )
        xp_n, xi_n = np.array(xp_n), np.array(xi_n)
        k_a = ks[0]
        self.X[k_a] = xp
        self.X[k_a + 1 : k_a + K] = xp_n[:, : K - 1].T
        self.XI_in[k_a] = xi
        self.XI_in[k_a + 1 : k_a + K] = xi_n[:, : K - 1].T
        self.Y[ks], self.U[ks] = np.array(yb).T, np.array(ub).T
        return xp_n[:, -1], xi_n[:, -1], TH[ks[-1]].copy()

    def _identify(self, ks):
        """Feed the block's samples to the estimator; look for a settled estimate."""
        t, until = self.d.t, self.identify_until
        feed = ks if until is None else ks[t[ks] <= until]
        for k in feed:
            uk = self.U[k]
            r = self.est.update(self.Y[k], uk if self.u_prev is None else 0.5 * (self.u_prev + uk))
            self.u_prev = uk
            self.TH_e[k] = r.theta_window
        if feed.size < ks.size:
            self.identifying = False
        if self.t_ready is None:
            fin = np.isfinite(self.TH_e[ks]).all(axis=1)
            if fin.any():
                self.t_ready = float(t[ks[int(np.argmax(fin))]])
        if self.k_switch is None and feed.size:
            theta_w = r.theta_window
            ready = bool(np.all(np.isfinite(theta_w)))
            if r.window != self.buf_window or not ready:
                self.buf, self.buf_window = [], r.window
            if ready:
                self.buf.append(theta_w.copy())
                del self.buf[: -self.n_span]
            if (
                len(self.buf) == self.n_span
                and _settled(self.buf, self.sw.tol)
                and _physical(self.model, theta_w)
            ):
                if self.t_settled is None:
                    self.t_settled = float(t[feed[-1]])
                self.th_id = theta_w.copy()  # the latest settled estimate
                self.t_ident = float(t[feed[-1]])

    def _switch_figures(self):
        """``(switch_step, du_naive, force_step_max)`` of the switch (see
        :class:`ClosedLoopResult`)."""
        d, ks_, N = self.d, self.k_switch, self.d.t.size
        gpi, kg, dt = self.ctrl.function, self.ctrl.gains.k, self.ctrl.dt
        # force step caused by the parameter change at each blend sample: the
        # previous sample's parameters from the same (untransferred) state
        kb = np.arange(ks_, min(N, ks_ + self.n_blend))
        R = d.R[:, kb]
        u_old = gpi.map(kb.size)(
            self.XI_in[kb].T,
            self.Y[kb].T,
            R[0].T,
            R[1].T,
            R[2].T,
            d.U_ext[kb].T,
            self.TH[kb - 1].T,
            kg,
            dt,
        )[0]
        u_old = np.array(u_old).T
        switch_step = float(np.max(np.abs(self.U[kb] - u_old)))
        R0 = d.R[:, ks_]
        u_id = gpi(
            self.XI_in[ks_], self.Y[ks_], R0[0], R0[1], R0[2], d.U_ext[ks_], self.th_id, kg, dt
        )[0]
        du_naive = float(np.max(np.abs(np.array(u_id).ravel() - u_old[0])))
        step_max = max_force_step(d.t, self.U, d.t[ks_ - 1], d.t[kb[-1]] + 0.05)
        return switch_step, du_naive, step_max

    def result(self, record_every, estimator_options) -> ClosedLoopResult:
        d, t, n, est = self.d, self.d.t, self.model.n, self.est
        switch_step = du_naive = step_max = None
        if self.k_switch is not None:
            switch_step, du_naive, step_max = self._switch_figures()
        rec = np.unique(np.r_[np.arange(0, t.size, record_every), t.size - 1])
        settings = dict(
            d.settings,
            duration=float(t[-1]),
            adaptive=est is not None,
            gains=self.ctrl.gains.k.tolist(),
            theta_control_initial=self.ctrl.theta.tolist(),
            switch=dict(vars(self.sw)) if est is not None else None,
            estimator=dict(estimator_options or {}, window=est.window) if est is not None else None,
        )
        return ClosedLoopResult(
            t=t,
            x=self.X,
            y=self.Y,
            u=self.U,
            u_applied=self.U + d.Nu,
            ref=d.R,
            e=self.X[:, :n] - d.R[0],
            t_theta=t[rec],
            theta_control=self.TH[rec],
            theta_estimate=None if self.TH_e is None else self.TH_e[rec],
            t_ready=self.t_ready,
            t_settled=self.t_settled,
            t_switch=None if self.k_switch is None else float(t[self.k_switch]),
            t_identified=self.t_ident,
            theta_identified=self.th_id,
            du_naive=du_naive,
            switch_step=switch_step,
            force_step_max=step_max,
            settings=settings,
        )


def _physical(model, theta) -> bool:
    """Positive masses: an estimate the controller can use."""
    M = model.matrices(theta)[0]
    return bool(np.all(np.diag(M) > 0))


def _settled(buf, tol) -> bool:
    """Relative spread of every parameter over the buffered estimates below tol."""
    B = np.asarray(buf)
    mean = np.abs(B.mean(axis=0))
    spread = B.max(axis=0) - B.min(axis=0)
    return bool(np.all(spread <= tol * np.maximum(mean, 1e-300)))
