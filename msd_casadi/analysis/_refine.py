"""Output-error refinement of an estimate over a window.

Minimises, over the parameters *and* the initial state ``w = [theta, z0]``,

    V(w) = 1/2 sum_k |y_k - x_k(theta, z0)|^2

where ``x_k`` are the exact sampled positions of the model driven by the
recorded force taken linear between samples (first-order hold).  The
Jacobian is exact: the CasADi-differentiated state matrices carried through
the augmented matrix exponential of :class:`~msd_casadi.analysis.OutputErrorModel`
(no finite differences).  Gauss-Newton (with step halving) or
Levenberg-Marquardt, on Jacobi-scaled normal equations.

The start: ``theta0`` (typically the algebraic estimate,
``AlgebraicEstimator().fit(t, y, u).theta_``) and, unless given, the initial
state that fits best for that ``theta0`` -- a linear least-squares problem,
since the positions are linear in ``z0``.

Predicted standard deviation: ``sigma^2 (J^T J)^-1`` at the solution, the
theta-block (the initial state is a nuisance parameter); ``sigma`` is
``noise_y`` when given, otherwise estimated from the residual,
``sigma^2 = |r|^2 / (N n - p - 2n)``.  For an efficient estimator this is
the Cramer-Rao bound of :func:`~msd_casadi.analysis.crlb`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, as_floats, is_number
from ..model import Model
from ._crlb import OutputErrorModel, _inverse_scaled, _powers

__all__ = ["RefineResult", "refine", "initial_state"]


@dataclass
class RefineResult:
    """Result of :func:`refine`.

    Parameters
    ----------
    theta : numpy.ndarray (p,)
        Refined parameters (SI units).
    x0 : numpy.ndarray (2n,)
        Refined initial positions and velocities (m, m/s).
    std : numpy.ndarray (p,)
        Predicted standard deviation of ``theta``.
    cov : numpy.ndarray (p, p)
        Predicted covariance of ``theta``.
    sigma : float
        Position noise used for ``std`` (given, or estimated), m.
    cost : float
        ``1/2 sum |y - x|^2`` at the last Jacobian evaluation, m^2 (a final
        step taken without one lowers it by about ``stat_tol^2 sigma^2``).
    iterations : int
        Gauss-Newton / LM iterations (steps computed).
    n_jacobian : int
        Jacobian evaluations (each also gives the cost at its point).
    converged : bool
        The relative step fell below ``tol``.
    method : str
        ``"gn"`` or ``"lm"``.
    names : list of str
        Parameter names.
    history : list of float
        Cost after every iteration (the first entry is the start).
    jacobian : str
        How the Jacobian was obtained (``"casadi-ad+augmented-expm"``).
    """

    theta: np.ndarray
    x0: np.ndarray
    std: np.ndarray
    cov: np.ndarray
    sigma: float
    cost: float
    iterations: int
    converged: bool
    method: str
    n_jacobian: int = 0
    names: list = field(default_factory=list)
    history: list = field(default_factory=list)
    jacobian: str = "casadi-ad+augmented-expm"

    @property
    def rel_std(self) -> np.ndarray:
        """Predicted relative standard deviation, ``std / |theta|``."""
        return self.std / np.abs(self.theta)


def _check(model, t, y, u):
    t = np.asarray(t, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    if u.ndim == 1:
        u = u[:, None]
    n_out = len(model.measured)  # carriages with a sensor (Model.sensors)
    if y.shape != (t.size, n_out):
        raise InputError(f"y has shape {y.shape}, expected {(t.size, n_out)}")
    if not np.all(np.isfinite(y)):
        raise InputError("y contains NaN or Inf")
    return t, y, u


def initial_state(model: Model, t, y, u, theta, oe: OutputErrorModel | None = None) -> np.ndarray:
    """Least-squares initial state for given parameters.

    The positions are ``x_k = x_k(theta, 0) + O_k z0``, linear in the
    initial state ``z0``: one linear least-squares problem.

    Parameters
    ----------
    model : Model
        The model (any topology).
    t : array_like (N,)
        Uniform sample times, s.
    y : array_like (N, n)
        Measured positions, m.
    u : array_like (N, m)
        Recorded forces, N.
    theta : array_like (p,)
        Parameters, SI units.
    oe : OutputErrorModel, optional
        The output-error model of ``t, u``, to reuse it.

    Returns
    -------
    numpy.ndarray (2n,)
        Initial positions and velocities (m, m/s).
    """
    t, y, u = _check(model, t, y, u)
    oe = oe or OutputErrorModel(model, t, u)
    if model.sensed:  # the outputs are affine in z0: y = y(theta, 0) + (dy/dz0) z0
        forced, S = oe.sensitivities(theta, np.zeros(oe.n_x))
        Obs = S[:, :, model.n_params :]
        H = sum(Obs[:, i, :].T @ Obs[:, i, :] for i in range(Obs.shape[1]))
        g = np.einsum("kri,kr->i", Obs, y - forced)
        names = oe.names[model.n_params :]
        return _inverse_scaled(H, names, "the information on the initial state") @ g
    Ad, G1, G2 = oe.discretize(theta, sensitivities=False)
    forced = oe.states(theta, np.zeros(oe.n_x), (Ad, G1, G2))[:, : model.n]
    Obs = _powers(Ad, t.size)[:, : model.n, :]
    H = sum(Obs[:, i, :].T @ Obs[:, i, :] for i in range(model.n))
    g = np.einsum("kri,kr->i", Obs, y - forced)
    names = oe.names[model.n_params :]
    return _inverse_scaled(H, names, "the information on the initial state") @ g


def refine(
    model: Model,
    t,
    y,
    u,
    theta0,
    x0=None,
    noise_y: float | None = None,
    method: str = "gn",
    max_iter: int = 30,
    tol: float = 1e-10,
    stat_tol: float = 0.1,
    lm_lambda: float = 1e-3,
) -> RefineResult:
    """Output-error Gauss-Newton / Levenberg-Marquardt fit over a window.

    Parameters
    ----------
    model : Model
        The model (any topology).
    t : array_like (N,)
        Uniform sample times of the window, s.
    y : array_like (N, n_measured)
        Measured positions, m: or what the model's sensors measure
        (:attr:`~msd_casadi.model.Model.sensors`), one column per carriage
        with a sensor (``"-"``: none).
    u : array_like (N, m)
        Recorded forces, N (taken linear between samples).
    theta0 : array_like (p,)
        Starting parameters, e.g. the algebraic estimate.
    x0 : array_like (2n,), optional
        Starting initial state; default the least-squares one for ``theta0``.
    noise_y : float, optional
        Known position noise (m) for the predicted std; default estimated
        from the residual.
    method : {"gn", "lm"}
    max_iter : int
        Maximum number of iterations (Jacobian evaluations).
    tol : float
        Stop when the Jacobi-scaled step is below ``tol`` relative to the
        scaled unknowns ...
    stat_tol : float
        ... or when the step is below ``stat_tol`` in units of the predicted
        standard deviation (its Mahalanobis length ``sqrt(dw^T J^T J dw) /
        sigma``): on noisy data further iterations only move the estimate by
        a fraction of its uncertainty.  The last step is then taken without
        a new Jacobian evaluation (Gauss-Newton converges quadratically, so
        the final estimate is within ~1e-6 std of the fully converged one on
        the benchmark).  On noise-free data sigma (estimated) falls with the
        residual and the iteration runs to ``tol``.
    lm_lambda : float
        Initial Levenberg-Marquardt damping (relative to diag(J^T J)).

    Returns
    -------
    RefineResult
        Refined parameters and initial state, predicted std and the
        iteration record.

    Raises
    ------
    InputError
        Unknown method, bad ``max_iter`` or ``noise_y``, or records of the
        wrong shape.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> rec = msd.benchmark_record(duration=0.2, oversample=1)
    >>> th0 = rec.theta * 1.01
    >>> res = msd.refine(msd.chain(6), rec.t, rec.y, rec.u, th0)
    >>> bool(abs(res.theta / rec.theta - 1).max() < 1e-8)
    True
    """
    _check_settings(method, max_iter, noise_y)
    t, y, u = _check(model, t, y, u)
    oe = OutputErrorModel(model, t, u)
    th = model.check_theta(theta0).copy()
    z0 = initial_state(model, t, y, u, th, oe) if x0 is None else as_floats(x0, "x0").reshape(-1)
    if z0.size != oe.n_x:
        raise InputError(f"x0 has {z0.size} entries, expected {oe.n_x}")
    dof = _degrees_of_freedom(oe, y)
    f, w = _Objective(oe, y), np.concatenate([th, z0])
    start = f(w)
    if start[1] is None:
        raise InputError("the model cannot be simulated at theta0")
    search = dict(method=method, tol=tol, stat_tol=stat_tol)
    w, cost, H, history, it, converged = _iterate(
        f, w, start, dof, noise_y, max_iter, lm_lambda, search
    )
    sigma = float(noise_y) if noise_y is not None else float(np.sqrt(2.0 * cost / max(dof, 1)))
    cov = (_inverse_scaled(H, oe.names, "J^T J at the solution") * sigma**2)[: f.p, : f.p]
    return RefineResult(
        theta=w[: f.p].copy(),
        x0=w[f.p :].copy(),
        std=np.sqrt(np.diag(cov)),
        cov=cov,
        sigma=sigma,
        cost=cost,
        iterations=it,
        converged=converged,
        method=method,
        n_jacobian=f.n_jacobian,
        names=list(model.names),
        history=history,
    )


def _degrees_of_freedom(oe, y) -> int:
    """Samples minus unknowns, the divisor of the noise estimate (> 0)."""
    dof = y.size - oe.n_w
    if dof <= 0:
        raise InputError(
            f"{y.shape[0]} samples of {y.shape[1]} positions cannot determine "
            f"{oe.n_w} unknowns (parameters and initial state)"
        )
    return dof


def _check_settings(method, max_iter, noise_y):
    if method not in ("gn", "lm"):
        raise InputError(f"method must be 'gn' or 'lm', got {method!r}")
    if not (is_number(max_iter) and int(max_iter) == max_iter and max_iter >= 1):
        raise InputError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    if noise_y is not None and not (is_number(noise_y) and noise_y > 0):
        raise InputError(f"noise_y must be a positive standard deviation, got {noise_y!r}")


class _Objective:
    """``V(w) = 1/2 |y - x(w)|^2`` of :func:`refine` and its normal equations
    ``J^T J``, ``J^T r``; counts the Jacobian evaluations."""

    def __init__(self, oe: OutputErrorModel, y):
        self.oe, self.y = oe, y
        self.p = oe.model.n_params
        self.n_jacobian = 0

    def __call__(self, w, jacobian=True):
        """Cost, and the normal equations if asked; inf if the model fails."""
        p, y = self.p, self.y
        self.n_jacobian += bool(jacobian)
        try:
            if jacobian:
                yhat, S = self.oe.sensitivities(w[:p], w[p:])
            else:
                yhat, S = self.oe.outputs(w[:p], w[p:]), None
        except (InputError, np.linalg.LinAlgError):
            return np.inf, None, None
        r = (y - yhat).reshape(-1)
        c = 0.5 * float(r @ r)
        if not np.isfinite(c) or S is None:
            return (c if np.isfinite(c) else np.inf), None, None
        r = r.reshape(y.shape)
        H = sum(S[:, i, :].T @ S[:, i, :] for i in range(S.shape[1]))
        return c, H, np.einsum("kri,kr->i", S, r)


def _iterate(f, w, point, dof, noise_y, max_iter, lm_lambda, search):
    """Gauss-Newton / Levenberg-Marquardt iterations from ``w`` (cost, H, g =
    ``point``); returns ``w, cost, H, history, iterations, converged``."""
    cost, H, g = point
    history = [cost]
    lam = float(lm_lambda)
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (it: the iterations made, after the loop)
        var = noise_y**2 if noise_y is not None else 2.0 * cost / max(dof, 1)
        kind, step, new, lam = _search(f, w, H, g, cost, var, lam, **search)
        if kind == "final":  # the step no longer changes the estimate: take it, no new Jacobian
            w = w + step
        if kind != "accepted":  # final, or no descent in any direction tried: at the minimum
            converged = True
            break
        w = w + step
        cost, H, g = new
        history.append(cost)
        if search["method"] == "lm":
            lam = max(lam / 3.0, 1e-12)
    return w, cost, H, history, it, converged


def _search(f, w, H, g, cost, var, lam, method, tol, stat_tol):
    """One step from ``w`` on the Jacobi-scaled normal equations: Gauss-Newton
    with step halving, or Levenberg-Marquardt with growing damping.

    Returns ``(kind, step, new, lam)``: kind ``"final"`` when the step is
    below ``tol`` (relative) or below ``stat_tol`` predicted std (``var``:
    the noise variance), ``"accepted"`` when it lowers the cost (``new`` =
    cost, H, g at ``w + step``), ``"stuck"`` when no step tried does."""
    d = np.sqrt(np.diag(H))
    d[d == 0] = 1.0
    Hs = H / np.outer(d, d)
    gs = g / d
    ws = w * d  # the unknowns in the scaled coordinates
    damping = 0.0 if method == "gn" else lam
    alpha = 1.0
    while True:
        step = alpha * np.linalg.solve(Hs + damping * np.eye(Hs.shape[0]), gs) / d
        small = np.linalg.norm(step * d) <= tol * max(np.linalg.norm(ws), 1e-300)
        # the step's length in units of the predicted std of the unknowns
        flat = float(step @ H @ step) <= stat_tol**2 * var
        if small or flat:
            return "final", step, None, lam
        new = f(w + step)
        if new[0] <= cost:
            return "accepted", step, new, lam
        if method == "gn":  # step halving
            alpha *= 0.5
            if alpha < 1e-4:
                return "stuck", step, None, lam
        else:
            lam *= 4.0
            damping = lam
            if lam > 1e12:
                return "stuck", step, None, lam
