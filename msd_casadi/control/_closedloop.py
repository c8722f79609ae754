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

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import InputError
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
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"SwitchSettings.{name} must be positive, got {v!r}")
        for name in ("t_min", "blend"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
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
    """Run the sampled closed loop.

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

    Notes
    -----
    Between parameter decisions the loop is evaluated in blocks of
    ``check_every`` seconds by one CasADi Function (the GPI step and the
    plant step mapped over the block); the estimator is then fed the
    block's samples one by one through :meth:`AlgebraicEstimator.update`.
    The controller's parameters change only at block ends, from the
    estimates of the samples up to there, so this is the same causal loop
    as a sample-by-sample one, only faster.
    """
    th_true = _check_theta(model, theta)
    n, m, p = model.n, model.n_inputs, model.n_params
    if reference.n != n:
        raise InputError(f"the reference has {reference.n} channels, the model {n} positions")
    if not (np.isfinite(duration) and duration > 0):
        raise InputError(f"duration must be positive, got {duration!r}")
    if int(record_every) != record_every or record_every < 1:
        raise InputError(f"record_every must be an integer >= 1, got {record_every!r}")
    ctrl = GPIController(model, gains, dt, th_true if theta_control is None else theta_control)
    th_nom = ctrl.theta
    sw = switch or SwitchSettings()
    N = int(round(duration / dt)) + 1
    t = np.arange(N) * dt

    R = reference.evaluate(t, order=2)
    if excitation is None:
        U_ext = np.zeros((N, m))
    else:
        U_ext = np.asarray(excitation(t) if callable(excitation) else excitation, dtype=float)
        if U_ext.ndim == 1:
            U_ext = U_ext[:, None]
        if U_ext.shape != (N, m) or not np.all(np.isfinite(U_ext)):
            raise InputError(f"excitation must be finite and (N, m) = {(N, m)}, got {U_ext.shape}")
    rng = np.random.default_rng(seed)
    Ny = noise_y * rng.standard_normal((N, n))
    Nu = noise_u * rng.standard_normal((N, m))

    A, Bs, _, _ = model.state_space(th_true)
    Ad, Bd = zoh_discretize(A, Bs, dt)
    xp = np.concatenate([R[0, 0], R[1, 0]]) if x0 is None else np.asarray(x0, dtype=float).ravel()
    if xp.size != 2 * n or not np.all(np.isfinite(xp)):
        raise InputError(f"x0 must be {2 * n} finite numbers, got {xp.size}")

    gpi = ctrl.function
    kg = gains.k
    xi = ctrl.state
    X = np.empty((N, 2 * n))
    Y = np.empty((N, n))
    U = np.empty((N, m))
    TH = np.empty((N, p))  # parameters used at every sample
    XI_in = np.empty((N, xi.size))  # controller state before every sample (before any transfer)
    TH_e = np.full((N, p), np.nan) if adaptive else None

    est = None
    if adaptive:
        opts = dict(estimator_options or {})
        opts.setdefault("window", None)
        est = AlgebraicEstimator(model=model, dt=dt, **opts)
    K_block = max(1, int(round(sw.check_every / dt)))
    n_span = int(round(sw.span / sw.check_every)) + 1
    buf: list = []
    buf_window = -1
    t_ready = t_settled = t_ident = None
    th_id = du_naive = None
    k_switch = None
    n_blend = max(1, int(round(sw.blend / dt)))
    identifying = adaptive
    u_prev = None

    def schedule(ks):
        if k_switch is None:
            return np.broadcast_to(th_nom, (ks.size, p))
        lam = np.clip((ks - k_switch + 1) / n_blend, 0.0, 1.0)
        lam = np.where(ks >= k_switch, psi(lam), 0.0)
        return th_nom[None, :] + lam[:, None] * (th_id - th_nom)[None, :]

    th_last = th_nom
    k_a = 0
    while k_a < N:
        K = min(K_block, N - k_a)
        ks = np.arange(k_a, k_a + K)
        TH[ks] = schedule(ks)
        TH_prev = np.vstack([th_last[None, :], TH[ks][:-1]])
        bump = np.any(TH[ks] != TH_prev, axis=1).astype(float)
        f = _loop_function(model, ctrl.integrals, Ad, Bd, K, bool(sw.bumpless and bump.any()))
        xp_n, xi_n, yb, ub, ok = f(
            xp,
            xi,
            Ny[ks].T,
            Nu[ks].T,
            R[0, ks].T,
            R[1, ks].T,
            R[2, ks].T,
            U_ext[ks].T,
            TH_prev.T,
            TH[ks].T,
            bump[None, :],
            kg,
            dt,
        )
        if not np.all(np.array(ok) == 1):
            bad = int(ks[int(np.argmin(np.array(ok).ravel()))])
            raise InputError(f"non-finite controller input at t = {t[bad]:g} s; no force computed")
        xp_n, xi_n = np.array(xp_n), np.array(xi_n)
        X[k_a] = xp
        X[k_a + 1 : k_a + K] = xp_n[:, : K - 1].T
        XI_in[k_a] = xi
        XI_in[k_a + 1 : k_a + K] = xi_n[:, : K - 1].T
        Y[ks], U[ks] = np.array(yb).T, np.array(ub).T
        xp, xi = xp_n[:, -1], xi_n[:, -1]
        th_last = TH[ks[-1]].copy()
        if identifying:
            feed = ks if identify_until is None else ks[t[ks] <= identify_until]
            for k in feed:
                uk = U[k]
                r = est.update(Y[k], uk if u_prev is None else 0.5 * (u_prev + uk))
                u_prev = uk
                TH_e[k] = r.theta_window
            if feed.size < ks.size:
                identifying = False
            if t_ready is None:
                fin = np.isfinite(TH_e[ks]).all(axis=1)
                if fin.any():
                    t_ready = float(t[ks[int(np.argmax(fin))]])
            if k_switch is None and feed.size:
                theta_w = r.theta_window
                ready = bool(np.all(np.isfinite(theta_w)))
                if r.window != buf_window or not ready:
                    buf, buf_window = [], r.window
                if ready:
                    buf.append(theta_w.copy())
                    del buf[:-n_span]
                if len(buf) == n_span and _settled(buf, sw.tol) and _physical(model, theta_w):
                    if t_settled is None:
                        t_settled = float(t[feed[-1]])
                    th_id = theta_w.copy()  # the latest settled estimate
                    t_ident = float(t[feed[-1]])
        k = int(ks[-1])
        if th_id is not None and k_switch is None and t[k] >= sw.t_min and k + 1 < N:
            k_switch = k + 1
            if not identify_after_switch:
                identifying = False
        k_a += K

    switch_step = step_max = None
    if k_switch is not None:
        # force step caused by the parameter change at each blend sample: the
        # previous sample's parameters from the same (untransferred) state
        kb = np.arange(k_switch, min(N, k_switch + n_blend))
        u_old = np.array(
            gpi.map(kb.size)(
                XI_in[kb].T,
                Y[kb].T,
                R[0, kb].T,
                R[1, kb].T,
                R[2, kb].T,
                U_ext[kb].T,
                TH[kb - 1].T,
                kg,
                dt,
            )[0]
        ).T
        switch_step = float(np.max(np.abs(U[kb] - u_old)))
        ks_ = k_switch
        u_id = np.array(
            gpi(XI_in[ks_], Y[ks_], R[0, ks_], R[1, ks_], R[2, ks_], U_ext[ks_], th_id, kg, dt)[0]
        ).ravel()
        du_naive = float(np.max(np.abs(u_id - u_old[0])))
        step_max = max_force_step(t, U, t[k_switch - 1], t[kb[-1]] + 0.05)

    rec = np.unique(np.r_[np.arange(0, N, record_every), N - 1])
    settings = dict(
        dt=dt,
        duration=float(t[-1]),
        noise_y=noise_y,
        noise_u=noise_u,
        seed=seed,
        adaptive=adaptive,
        gains=gains.k.tolist(),
        excitation=excitation is not None,
        theta_control_initial=th_nom.tolist(),
        switch=dict(vars(sw)) if adaptive else None,
        estimator=dict(estimator_options or {}, window=est.window) if adaptive else None,
    )
    return ClosedLoopResult(
        t=t,
        x=X,
        y=Y,
        u=U,
        u_applied=U + Nu,
        ref=R,
        e=X[:, :n] - R[0],
        t_theta=t[rec],
        theta_control=TH[rec],
        theta_estimate=None if TH_e is None else TH_e[rec],
        t_ready=t_ready,
        t_settled=t_settled,
        t_switch=None if k_switch is None else float(t[k_switch]),
        t_identified=t_ident,
        theta_identified=th_id,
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
