"""Exact sampled simulation of the linear model.

The force record is taken as piecewise linear between samples (first-order
hold), and the state is propagated with the exact matrix-exponential
discretisation of that input, so the sampled positions are exact up to
round-off: any error the estimator shows on them is its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, as_floats, is_number
from ..model import Model
from ._changes import theta_schedule
from ._nonlinear import simulate_nonlinear

__all__ = ["expm", "foh_discretize", "simulate", "sensor_signals", "Record"]


def expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a [13/13] Pade approximant.

    The algorithm of Higham (2005), accurate to round-off for the small
    dense matrices of this package.

    Parameters
    ----------
    A : array_like (k, k)
        Square matrix.

    Returns
    -------
    numpy.ndarray (k, k)
        ``e^A``.

    Examples
    --------
    >>> import numpy as np
    >>> from msd_casadi.plant import expm
    >>> expm(np.array([[0.0, 1.0], [0.0, 0.0]])).round(12).tolist()
    [[1.0, 1.0], [0.0, 1.0]]
    """
    A = as_floats(A, "A")
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise InputError(f"expm needs a square matrix, got shape {A.shape}")
    b = (
        64764752532480000.0,
        32382376266240000.0,
        7771770303897600.0,
        1187353796428800.0,
        129060195264000.0,
        10559470521600.0,
        670442572800.0,
        33522128640.0,
        1323241920.0,
        40840800.0,
        960960.0,
        16380.0,
        182.0,
        1.0,
    )
    norm = np.linalg.norm(A, 1)
    theta13 = 5.371920351148152
    s = max(0, int(np.ceil(np.log2(norm / theta13)))) if norm > 0 else 0
    A = A / 2.0**s
    Id = np.eye(A.shape[0])
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (
        A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * Id
    )
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * Id
    E = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        E = E @ E
    return E


def foh_discretize(A, B, dt):
    """Exact discretisation of ``x' = A x + B u`` with a first-order hold on the input.

    Parameters
    ----------
    A : numpy.ndarray (nx, nx)
        State matrix.
    B : numpy.ndarray (nx, nu)
        Input matrix.
    dt : float
        Sample time, s.

    Returns
    -------
    tuple of numpy.ndarray
        ``(Ad, G1, G2)`` such that, for ``u`` linear between ``u_k`` and
        ``u_{k+1}``, ``x_{k+1} = Ad x_k + G1 u_k + G2 (u_{k+1} - u_k)``.

    Examples
    --------
    An integrator over 0.1 s: the hold's slope contributes half a step.

    >>> import numpy as np
    >>> from msd_casadi.plant import foh_discretize
    >>> Ad, G1, G2 = foh_discretize(np.zeros((1, 1)), np.ones((1, 1)), 0.1)
    >>> [round(float(g[0, 0]), 12) for g in (Ad, G1, G2)]
    [1.0, 0.1, 0.05]
    """
    A, B = as_floats(A, "A"), as_floats(B, "B")
    if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise InputError(
            f"foh_discretize needs A (nx, nx) and B (nx, nu), got shapes {A.shape} and {B.shape}"
        )
    if not (is_number(dt) and dt > 0):
        raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
    nx, nu = B.shape
    Z = np.zeros((nx + 2 * nu, nx + 2 * nu))
    Z[:nx, :nx] = A * dt
    Z[:nx, nx : nx + nu] = B * dt
    Z[nx : nx + nu, nx + nu :] = np.eye(nu)
    E = expm(Z)
    return E[:nx, :nx], E[:nx, nx : nx + nu], E[:nx, nx + nu :]


@dataclass
class Record:
    """A sampled experiment: times, positions and forces.

    Returned by :func:`simulate` and :func:`benchmark_record`.

    Parameters
    ----------
    t : numpy.ndarray (N,)
        Sample times, s.
    y : numpy.ndarray (N, n)
        Measured (possibly noisy) positions, m.
    u : numpy.ndarray (N, m)
        Recorded forces (possibly noisy), N: what the estimator is given.
    x : numpy.ndarray (N, n)
        Exact positions, m.
    u_applied : numpy.ndarray (N, m)
        Forces the plant received, N.
    theta : numpy.ndarray (p,)
        True parameters (SI units).
    x0 : numpy.ndarray (2n,)
        Initial positions and velocities ``[x, x']`` (m, m/s).
    theta_t : numpy.ndarray (N, p) or None
        With parameter changes (:class:`~msd_casadi.plant.Change`): the true
        parameters in effect at every sample (``theta`` is then the initial
        set); None when they never change.
    state_end : numpy.ndarray (2n,) or None
        Positions and velocities at the last sample (the ``x0`` that
        continues the simulation from there, e.g. chunk by chunk).
    v : numpy.ndarray (N, n) or None
        Exact velocities, m/s.
    y_clean : numpy.ndarray (N, n) or None
        What the sensors measure without noise (:func:`sensor_signals`):
        ``x`` for position sensors.  With velocity or acceleration sensors
        (:attr:`Model.sensors`) ``y`` is this plus noise, in their units.
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    x: np.ndarray
    u_applied: np.ndarray
    theta: np.ndarray
    x0: np.ndarray
    theta_t: np.ndarray | None = None
    state_end: np.ndarray | None = None
    v: np.ndarray | None = None
    y_clean: np.ndarray | None = None

    @property
    def dt(self) -> float:
        """Sample time, s (``t[1] - t[0]``)."""
        return float(self.t[1] - self.t[0])


def simulate(
    model: Model,
    theta,
    t,
    u,
    x0=None,
    noise_y: float = 0.0,
    noise_u: float = 0.0,
    seed: int | None = 0,
    oversample: int = 1,
    changes=(),
) -> Record:
    """Simulate the model exactly at the sample instants.

    A model with nonlinear elements (cubic springs, Coulomb friction,
    offsets) has no exact sampled solution: it is integrated by
    :func:`~msd_casadi.plant.simulate_nonlinear` (fourth-order Runge-Kutta,
    4 steps per internal step).

    Parameters
    ----------
    model : Model
        The model to simulate (any topology).
    theta : array_like (p,)
        True parameters (SI units).
    t : array_like (N,)
        Uniform sample times, s.
    u : array_like (N, m) or callable
        Force record in N, taken as linear between samples; or a function
        ``u(t) -> (len(t), m)`` evaluated on a grid ``oversample`` times
        finer (linear between those points), which approximates a smooth
        force to O((dt / oversample)^2).
    x0 : array_like (2n,), optional
        Initial positions and velocities ``[x, x']`` (m, m/s); default zero.
    noise_y, noise_u : float
        Standard deviations of additive white Gaussian noise on the measured
        signals (positions in m; for a model whose
        :attr:`~msd_casadi.model.Model.sensors` are velocities or
        accelerations, in m/s or m/s^2; ``noise_y`` may be one per carriage)
        and on the recorded forces (N).  The plant receives
        the noise-free forces; the noise models the sensors.
    seed : int or None
        Seed of the noise generator.
    oversample : int
        Internal steps per sample when ``u`` is a function.
    changes : sequence of Change, optional
        Parameter changes (:class:`~msd_casadi.plant.Change`: steps and
        ramps of any element).  Each internal step uses the parameters in
        effect at its start; the state is continuous across a change, and
        every stretch of constant parameters is discretised exactly (a ramp
        is a staircase of internal steps).

    Returns
    -------
    Record
        The record at the times ``t``; ``x0`` as given; ``theta_t`` the
        parameters at every sample when ``changes`` are given.

    Raises
    ------
    InputError
        Non-uniform times, wrong shapes, ``oversample`` with a sampled
        force, a singular ``M(theta)``, or ``changes`` for a nonlinear model.

    Examples
    --------
    One carriage from rest under a unit force:

    >>> import numpy as np
    >>> import msd_casadi as msd
    >>> t = np.arange(5) * 0.01
    >>> rec = msd.simulate(msd.chain(1), [1.0, 0.1, 100.0], t, np.ones((5, 1)))
    >>> rec.y.ravel().round(8).tolist()
    [0.0, 4.994e-05, 0.0001992, 0.00044619, 0.00078834]
    """
    th = model.check_theta(theta)
    t = as_floats(t, "t").reshape(-1)
    n, m = model.n, model.n_inputs
    noise_y = _check_noise(noise_y, noise_u, n)
    if t.size < 2:
        raise InputError("simulate needs at least two sample times")
    dt = t[1] - t[0]
    if not np.allclose(np.diff(t), dt, rtol=1e-9, atol=0):
        raise InputError("simulate needs uniformly spaced sample times")
    if not (is_number(oversample) and int(oversample) == oversample and oversample >= 1):
        raise InputError(f"oversample must be an integer >= 1, got {oversample!r}")
    r = int(oversample)
    u, u_fine = _forces(u, t, dt, r, m)
    xs = np.zeros(2 * n) if x0 is None else as_floats(x0, "x0").reshape(-1)
    if xs.size != 2 * n:
        raise InputError(f"x0 has {xs.size} entries, expected {2 * n} (positions and velocities)")
    X, theta_t = _states(model, th, t, dt, r, u_fine, xs, tuple(changes or ()))
    x, vel = X[:, :n], X[:, n:]
    clean, y, um = _measure(model, th if theta_t is None else theta_t, X, u, noise_y, noise_u, seed)
    return Record(
        t=t,
        y=y,
        u=um,
        x=x,
        u_applied=u,
        theta=th,
        x0=X[0].copy(),
        theta_t=theta_t,
        state_end=X[-1].copy(),
        v=vel.copy(),
        y_clean=clean,
    )


def _states(model, th, t, dt, r, u_fine, xs, changes):
    """States at the samples (and the parameters at each sample with changes)."""
    if not model.is_linear:  # no exact sampled solution: Runge-Kutta, 4 steps per grid step
        if changes:
            raise InputError("parameter changes are simulated for linear models only")
        t_fine = t[0] + np.arange(u_fine.shape[0]) * (dt / r)
        X = simulate_nonlinear(model, th, t_fine, u_fine, xs)[::r]
        theta_t = None
    elif changes:
        t_fine = t[0] + np.arange(u_fine.shape[0]) * (dt / r)
        schedule = theta_schedule(model, th, changes, t_fine)
        X = _propagate_schedule(model, schedule, dt / r, xs, u_fine)[::r]
        theta_t = schedule[::r].copy()
    else:
        A, B, _, _ = model.state_space(th)
        Ad, G1, G2 = foh_discretize(A, B, dt / r)
        X = propagate_foh(Ad, G1, G2, xs, u_fine)[::r]
        theta_t = None
    return X, theta_t


def _measure(model, theta, X, u, noise_y, noise_u, seed):
    """What the sensors see without and with noise, and the recorded forces."""
    n = model.n
    x = X[:, :n]
    clean = sensor_signals(model, theta, x, X[:, n:], u) if model.sensed else x
    rng = np.random.default_rng(seed)
    noisy = np.any(np.asarray(noise_y) > 0)
    y = clean + noise_y * rng.standard_normal(x.shape) if noisy else clean.copy()
    um = u + noise_u * rng.standard_normal(u.shape) if noise_u > 0 else u.copy()
    return clean, y, um


def _check_noise(noise_y, noise_u, n):
    """``noise_y`` as a float or one per carriage, both checked."""
    if np.ndim(noise_y):  # one standard deviation per measured signal
        noise_y = as_floats(noise_y, "noise_y").reshape(-1)
        if noise_y.size != n or not np.all(noise_y >= 0):
            raise InputError(f"noise_y per channel must be {n} standard deviations >= 0")
    elif not (is_number(noise_y) and noise_y >= 0):
        raise InputError(f"noise_y must be a standard deviation >= 0, got {noise_y!r}")
    if not (is_number(noise_u) and noise_u >= 0):
        raise InputError(f"noise_u must be a standard deviation >= 0, got {noise_u!r}")
    return noise_y


def sensor_signals(model: Model, theta, x, v, u) -> np.ndarray:
    """What a model's sensors measure along a motion.

    Parameters
    ----------
    model : Model
        A linear model; its :attr:`~msd_casadi.model.Model.sensors` say what
        each carriage's sensor measures.
    theta : array_like (p,) or (N, p)
        Parameters (SI units), or the parameters at every sample.
    x, v : array_like (N, n)
        Positions (m) and velocities (m/s).
    u : array_like (N, m)
        Forces applied, N.

    Returns
    -------
    numpy.ndarray (N, n)
        Per carriage its position, velocity or acceleration
        ``M^-1 (B u - C v - K x)`` (m, m/s, m/s^2); an offset (upper-case
        kind) is not added.

    Examples
    --------
    >>> import numpy as np
    >>> import msd_casadi as msd
    >>> from msd_casadi.plant import sensor_signals
    >>> model = msd.chain(1).with_sensors("a")
    >>> sensor_signals(model, [2.0, 0.5, 100.0], [[0.01]], [[0.2]], [[3.0]]).tolist()
    [[0.95]]
    """
    x, v, u = (np.atleast_2d(as_floats(a, name)) for a, name in ((x, "x"), (v, "v"), (u, "u")))
    th = as_floats(theta, "theta")
    if th.ndim == 1:
        M, C, K = model.matrices(th)
        acc = np.linalg.solve(M, (u @ model.B.T - v @ C.T - x @ K.T).T).T
    else:  # per sample (parameter changes)
        acc = np.empty_like(x)
        for k in range(x.shape[0]):
            M, C, K = model.matrices(th[k])
            acc[k] = np.linalg.solve(M, model.B @ u[k] - C @ v[k] - K @ x[k])
    out = np.empty_like(x)
    for i, kind in enumerate(model.sensors):
        out[:, i] = {"y": x, "v": v, "a": acc}[kind.lower()][:, i]
    return out


def _forces(u, t, dt, r, m):
    """The force at the samples and on the internal grid (``r`` steps per
    sample): a record (N, m), or a function of time evaluated on the grid."""
    if callable(u):
        t_fine = t[0] + np.arange((t.size - 1) * r + 1) * (dt / r)
        u_fine = as_floats(u(t_fine), "u(t)")
        if u_fine.size % t_fine.size:
            raise InputError(
                f"u(t) returned {u_fine.size} values for {t_fine.size} times: "
                f"expected ({t_fine.size}, {m})"
            )
        u_fine = u_fine.reshape(t_fine.size, -1)
        u = u_fine[::r]
    else:
        if r != 1:
            raise InputError("oversample > 1 needs the force as a function of time")
        u = as_floats(u, "u")
        if u.ndim == 1:
            u = u[:, None]
        u_fine = u
    if u.shape != (t.size, m):
        raise InputError(f"u has shape {u.shape}, expected {(t.size, m)}")
    return u, u_fine


def _propagate_schedule(model, schedule, h, x0, u):
    """:func:`propagate_foh` with the parameters ``schedule[k]`` on step k -> k+1:
    one exact discretisation per stretch of constant parameters."""
    X = np.empty((u.shape[0], x0.size))
    X[0] = x0
    steps = u.shape[0] - 1
    moves = np.flatnonzero(np.any(schedule[1:steps] != schedule[: steps - 1], axis=1)) + 1
    edges = [0, *moves.tolist(), steps]
    for a, b in zip(edges[:-1], edges[1:]):
        A, B, _, _ = model.state_space(schedule[a])
        Ad, G1, G2 = foh_discretize(A, B, h)
        X[a : b + 1] = propagate_foh(Ad, G1, G2, X[a], u[a : b + 1])
    return X


def propagate_foh(Ad, G1, G2, x0, u):
    """States of the first-order-hold recursion at every input sample.

    ``x_{k+1} = Ad x_k + G1 u_k + G2 (u_{k+1} - u_k)``, the matrices of
    :func:`foh_discretize`.

    Parameters
    ----------
    Ad, G1, G2 : numpy.ndarray
        Discretised state, input and input-slope matrices.
    x0 : numpy.ndarray (nx,)
        State at the first sample.
    u : numpy.ndarray (N, nu)
        Inputs at every sample.

    Returns
    -------
    numpy.ndarray (N, nx)
        The state at every sample.
    """
    X = np.empty((u.shape[0], x0.size))
    X[0] = x0
    drive = u[:-1] @ (G1 - G2).T + u[1:] @ G2.T
    AdT = Ad.T
    for k in range(u.shape[0] - 1):
        X[k + 1] = X[k] @ AdT + drive[k]
    return X
