"""Simulation of a model with nonlinear elements (cubic springs, Coulomb
friction, offsets): classical Runge-Kutta on the model's own expressions.

The linear model has an exact sampled solution (:mod:`._simulate`); a
nonlinear one does not.  ``M x'' + C x' + K x + N w(x, x') = B u`` is
integrated with the fourth-order Runge-Kutta rule, ``substeps`` steps per
sample, the forces linear between samples (first-order hold, as the exact
simulator takes them).  A Coulomb element's ``sign`` makes the right-hand
side discontinuous where its relative velocity changes sign: the rule is
first order across such a crossing, so use substeps for accuracy there
(and note that a sign-function friction model does not stick: it chatters
about zero velocity within one step).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError, as_floats, is_number
from ..model import Model

__all__ = ["simulate_nonlinear"]

_CACHE: dict = {}


def _step_function(model: Model, substeps: int) -> ca.Function:
    """``msd_rk4(s, u0, u1, theta, h) -> s_next``: one sample of ``substeps``
    Runge-Kutta steps, state ``s = [x, v]``."""
    key = (model.key(), substeps)
    fn = _CACHE.get(key)
    if fn is not None:
        return fn
    n, m = model.n, model.n_inputs
    theta = model.theta
    s, u0, u1, h = ca.SX.sym("s", 2 * n), ca.SX.sym("u0", m), ca.SX.sym("u1", m), ca.SX.sym("h")

    def rhs(state, frac):
        x, v = state[:n], state[n:]
        force = ca.mtimes(ca.DM(model.B), u0 + frac * (u1 - u0))
        force -= ca.mtimes(model.C, v) + ca.mtimes(model.K, x)
        if model.n_signals:
            force -= ca.mtimes(model.N, model.motion_signals(x, v))
        return ca.vertcat(v, ca.solve(model.M, force))

    state, dt = s, h / substeps
    for j in range(substeps):
        f0 = j / substeps
        k1 = rhs(state, f0)
        k2 = rhs(state + dt / 2 * k1, f0 + 0.5 / substeps)
        k3 = rhs(state + dt / 2 * k2, f0 + 0.5 / substeps)
        k4 = rhs(state + dt * k3, f0 + 1.0 / substeps)
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    fn = ca.Function(
        "msd_rk4", [s, u0, u1, theta, h], [state], ["s", "u0", "u1", "theta", "h"], ["s_next"]
    )
    _CACHE[key] = fn
    return fn


def simulate_nonlinear(model: Model, theta, t, u, x0, substeps: int = 4) -> np.ndarray:
    """States of a (possibly nonlinear) model driven by a sampled force record.

    Parameters
    ----------
    model : Model
        The model, with or without nonlinear elements.
    theta : array_like (p,)
        Parameter values, SI units.
    t : array_like (N,)
        Uniform sample times, s.
    u : array_like (N, n_inputs)
        Forces at the samples, N (linear in between).
    x0 : array_like (2 n,)
        Positions (m) and velocities (m/s) at ``t[0]``.
    substeps : int, default 4
        Runge-Kutta steps per sample.

    Returns
    -------
    numpy.ndarray (N, 2 n)
        Positions and velocities at every sample.

    Raises
    ------
    InputError
        Wrong sizes, a non-uniform or too short time axis, or ``substeps``
        not an integer >= 1.

    Examples
    --------
    A Duffing oscillator ``x'' + 100 x + 1e4 x^3 = 0`` released from 0.1 m
    keeps its energy ``v^2 / 2 + 50 x^2 + 2500 x^4``:

    >>> import numpy as np
    >>> from msd_casadi.model import load_model
    >>> from msd_casadi.plant import simulate_nonlinear
    >>> model = load_model({"carriages": 1, "elements": [
    ...     {"kind": "mass", "at": 1, "value": 1.0},
    ...     {"kind": "spring", "between": [1, 0], "value": 100.0},
    ...     {"kind": "cubic_spring", "between": [1, 0]}], "forces": [1]})
    >>> t = np.arange(2001) * 1e-3
    >>> X = simulate_nonlinear(model, [1e4], t, np.zeros((t.size, 1)), [0.1, 0.0])
    >>> E = X[:, 1] ** 2 / 2 + 50 * X[:, 0] ** 2 + 2500 * X[:, 0] ** 4
    >>> bool(abs(E[-1] / E[0] - 1) < 1e-6)
    True
    """
    theta = model.check_theta(theta)
    t = as_floats(t, "t").reshape(-1)
    N = t.size
    if N < 2:
        raise InputError(f"a simulation needs at least 2 samples, got {N}")
    u = as_floats(u, "u").reshape(N, -1) if np.size(u) == N * model.n_inputs else None
    if u is None:
        raise InputError(f"u must have {N} rows of {model.n_inputs} forces")
    x0 = as_floats(x0, "x0").reshape(-1)
    if x0.size != 2 * model.n:
        raise InputError(
            f"x0 has {x0.size} entries, expected {2 * model.n} (positions, velocities)"
        )
    if not (is_number(substeps) and int(substeps) == substeps and substeps >= 1):
        raise InputError(f"substeps must be an integer >= 1, got {substeps!r}")
    dt = np.diff(t)
    h = float(dt.mean())
    if not np.allclose(dt, h, rtol=1e-6, atol=0):
        raise InputError("simulate_nonlinear needs uniform sample times")
    step = _step_function(model, int(substeps))
    run = step.mapaccum(N - 1)
    X = run(x0, u[:-1].T, u[1:].T, ca.repmat(ca.DM(theta), 1, N - 1), h)
    return np.vstack([x0, np.array(X).T])
