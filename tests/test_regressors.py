"""The identity P(t) theta = Q(t), checked against the linear system.

Symbolically: along the plant and chain dynamics the residual
r = P theta - Q and its first nu + 1 time derivatives vanish at the window
start for any initial state, and its (nu + 2)-th derivative is tau^2 times
the model equation, i.e. zero.  (DESIGN.md words this as "the derivative
vanishes"; the careful statement is this one: r' = I(tau^2 e) with e the
model residual, so r' is zero only along trajectories.)

With the chains' filters 1/(s + l) the same holds for the filtered
residual: r = G[tau^2 e] with G = 1/(s + l)^(nu+2), so
(d/dt + l)^(nu+2) r = tau^2 e, zero along trajectories, and r and its first
nu + 1 derivatives vanish at the window start.

Numerically: on the exact modal solution of the plant (independent of the
package: scipy eigendecomposition plus adaptive quadrature of Cauchy's
formula for the iterated, or filtered, integrals), P theta = Q to round-off.
"""

import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.linalg import eig

from msd_casadi import GROUND, Element, Regressors, Topology, chain


def _time_derivative(expr, w, wdot, tau):
    return ca.jtimes(expr, w, wdot) + ca.jacobian(expr, tau)


def _symbolic_derivatives(model, nu, filter_rate=0.0, modulation="tau2"):
    """Residual and its time derivatives along the dynamics, as Functions of
    (tau, x, v, z, u-derivatives, theta), with T = 1.  The last output is
    (d/dt + l)^(nu+2) r (the plain (nu+2)-th derivative when l = 0)."""
    reg = Regressors(
        model, "plain", extra_integrations=nu, filter_rate=filter_rate, modulation=modulation
    )
    n, m = model.n, model.n_inputs
    tau = ca.SX.sym("tau")
    x, v = ca.SX.sym("x", n), ca.SX.sym("v", n)
    z = ca.SX.sym("z", reg.n_z)
    order = nu + 2
    us = [ca.SX.sym(f"u{j}", m) for j in range(order + 1)]  # u and its derivatives
    theta = model.theta
    vdot = ca.solve(
        model.M, ca.mtimes(ca.DM(model.B), us[0]) - ca.mtimes(model.C, v) - ca.mtimes(model.K, x)
    )
    zdot = reg.ode(tau, z, x, us[0], 1.0)
    w = ca.vertcat(x, v, z, *us[:-1])
    wdot = ca.vertcat(v, vdot, zdot, *us[1:])
    r = reg.residual(tau, z, x, us[0], 1.0, theta)
    derivs = [r]
    for _ in range(order):
        derivs.append(_time_derivative(derivs[-1], w, wdot, tau))
    lam = filter_rate
    derivs[-1] = sum(math.comb(order, k) * lam ** (order - k) * derivs[k] for k in range(order + 1))
    args = [tau, x, v, z, ca.vertcat(*us), theta]
    return reg, ca.Function("D", args, derivs), tau, x, v, z


@pytest.mark.parametrize(
    "nu, filter_rate, modulation",
    [
        (0, 0.0, "tau2"),
        (1, 0.0, "tau2"),
        (2, 0.0, "tau2"),
        (1, 7.0, "tau2"),
        (2, 3.0, "tau2"),
        (0, 7.0, "exp"),
        (1, 7.0, "exp"),
        (2, 3.0, "exp"),
    ],
)
def test_residual_derivatives_vanish_along_dynamics(nu, filter_rate, modulation):
    """(d/dt + l)^(nu+2) r = phi(tau) e along the dynamics, for tau^2 and the
    exponential modulating function 1 - (1 + l tau) e^(-l tau)."""
    model = chain(3)
    reg, D, *_ = _symbolic_derivatives(model, nu, filter_rate, modulation)
    rng = np.random.default_rng(nu)
    for _ in range(5):
        tau = rng.uniform(0.1, 2.0)
        x, v = rng.standard_normal(3), rng.standard_normal(3)
        z = rng.standard_normal(reg.n_z)
        us = rng.standard_normal(3 * (nu + 3))
        theta = rng.uniform(0.5, 2.0, model.n_params)
        out = [np.array(o).ravel() for o in D(tau, x, v, z, us, theta)]
        # (d/dt + l)^(nu+2) r = tau^2 * (M v' + C v + K x - B u) = 0 identically;
        # round-off: measured at most 1.1e-14 of the scale (nu = 1, l = 7; 2.6e-16 -
        # 1.0e-15 without filters, 3.6e-15 - 6.9e-15 for "exp"); 8.8x the worst
        scale = np.abs(out[-2]).max() + 1.0
        assert np.abs(out[-1]).max() < 1e-13 * scale
        # at the window start (tau = 0, all integrals 0) r and its derivatives
        # below the highest vanish whatever the position and velocity
        start = [np.array(o).ravel() for o in D(0.0, x, v, np.zeros(reg.n_z), us, theta)]
        # (round-off: the k-th derivative sums terms carrying up to l^k, which
        # cancel exactly in exact arithmetic; measured exactly 0 for tau^2 and at
        # most 1.7e-16 (1 + l)^k for "exp"; 6x)
        for k, o in enumerate(start[:-1]):
            assert np.abs(o).max() < 1e-15 * (1 + filter_rate) ** k


def test_identity_for_a_general_topology():
    # springs and a damper between carriages, one known spring, one input
    topo = Topology(
        3,
        elements=[
            Element("spring", GROUND, 0),
            Element("spring", 0, 1),
            Element("spring", 1, 2, value=400.0),
            Element("spring", 0, 2),
            Element("damper", 0, GROUND),
            Element("damper", 1, 2),
        ],
        inputs=[0, 2],
    )
    model = topo.build()
    reg, D, *_ = _symbolic_derivatives(model, 1, 5.0)
    rng = np.random.default_rng(7)
    out = [
        np.array(o).ravel()
        for o in D(
            0.7,
            rng.standard_normal(3),
            rng.standard_normal(3),
            rng.standard_normal(reg.n_z),
            rng.standard_normal(8),
            rng.uniform(0.5, 2, model.n_params),
        )
    ]
    # round-off: measured 3.8e-15 of the scale; 7.9x
    assert np.abs(out[-1]).max() < 3e-14 * (np.abs(out[-2]).max() + 1)


def _modal_solution(model, theta, x0, v0, force_amp, omega):
    """Exact x(t) for u(t) = force_amp * sin(omega t): particular solution from
    the frequency response plus the free response matched to (x0, v0)."""
    M, C, K = model.matrices(theta)
    n = model.n
    Bf = model.B @ force_amp
    H = np.linalg.solve(K - omega**2 * M + 1j * omega * C, Bf)  # x_p = Im(H e^{i w t})
    xp0, vp0 = np.imag(H), np.real(H) * omega
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    lam, V = eig(A)
    coef = np.linalg.solve(V, np.concatenate([x0 - xp0, v0 - vp0]))

    def x(t):
        return np.real(V[:n] @ (coef * np.exp(lam * t))) + np.imag(H * np.exp(1j * omega * t))

    def u(t):
        return force_amp * np.sin(omega * t)

    return x, u


def _factor(k, lam):
    """The chain input's factor: tau^k, e^(-lam tau) ("e") or
    phi = 1 - (1 + lam tau) e^(-lam tau) ("phi"), written out independently."""
    if k == "e":
        return lambda s: math.exp(-lam * s)
    if k == "phi":
        return lambda s: 1.0 - (1.0 + lam * s) * math.exp(-lam * s)
    return lambda s: s**k


def _iterated(f, k, j, t, lam=0.0):
    """I^j(w f)(t) by Cauchy's formula (w = _factor(k)), or with lam > 0 the
    filtered 1/(s + lam)^j (kernel (t - s)^(j-1) e^(-lam (t - s)) / (j-1)!),
    adaptive quadrature."""
    w = _factor(k, lam)
    val, _ = quad(
        lambda s: (t - s) ** (j - 1) * math.exp(-lam * (t - s)) * w(s) * f(s),
        0.0,
        t,
        epsabs=0,
        epsrel=1e-12,
        limit=200,
    )
    return val / math.factorial(j - 1)


# quad warns when it reaches round-off before 1e-12; the assertion below is
# the real check of the accuracy
@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize(
    "nu, lam, modulation",
    [(0, 0.0, "tau2"), (1, 0.0, "tau2"), (1, 40.0, "tau2"), (1, 40.0, "exp"), (2, 25.0, "exp")],
)
def test_identity_holds_on_exact_solution(nu, lam, modulation):
    model = chain(2)
    theta = np.array([1.0, 1.4, 0.8, 1.6, 900.0, 1100.0, 700.0])
    reg = Regressors(model, "plain", extra_integrations=nu, filter_rate=lam, modulation=modulation)
    x, u = _modal_solution(
        model,
        theta,
        x0=np.array([2e-3, -1e-3]),
        v0=np.array([0.01, 0.02]),
        force_amp=np.array([1.0, -0.5]),
        omega=2 * np.pi * 7.0,
    )
    for t in (0.05, 0.13, 0.3):
        # every chain level from its definition (the filtered layout has one
        # chain of nu + 4 levels per position and gets tau x, tau^2 x from it)
        z = np.zeros(reg.n_z)
        for c, (kind, i, k, active) in enumerate(reg.chains):
            sig = x if kind == "x" else u
            for j in range(1, active + 1):
                z[c * reg.levels + j - 1] = _iterated(
                    lambda s, sig=sig, i=i: sig(s)[i], k, j, t, lam
                )
        P, Q = (np.array(a) for a in reg.regressor(t, z, x(t), u(t), 1.0))
        resid = P @ theta - Q.ravel()
        # quadrature asked for 1e-12 relative, reaching round-off (the warnings):
        # measured at most 3.8e-14 of the terms |P| |theta| (nu = 2, l = 25, exp;
        # 2.3e-15 - 3.4e-14 for the others); QUADPACK is deterministic; 8x
        assert np.abs(resid).max() < 3e-13 * np.abs(P * theta).max()


def test_regressor_sparsity_of_chain_row():
    # DESIGN.md: row i of P has exactly four nonzeros: m_i, c_i, k_i, k_{i+1}
    model = chain(4)
    reg = Regressors(model, "plain")
    P, _ = reg.regressor.call(
        [
            ca.SX.sym("tau"),
            ca.SX.sym("z", reg.n_z),
            ca.SX.sym("x", 4),
            ca.SX.sym("u", 4),
            ca.SX.sym("T"),
        ]
    )
    sp = P.sparsity()
    n = 4
    for i in range(n):
        cols = sorted(c for c in range(model.n_params) if sp.has_nz(i, c))
        assert cols == [i, n + i, 2 * n + i, 2 * n + i + 1]


def test_normal_matrix_cost_grows_linearly():
    # the chain's normal matrix is sparse (banded after reordering): the
    # number of nonzeros and the solve's operation count are O(n)
    counts = {}
    for n in (6, 12, 24):
        reg = Regressors(chain(n), "plain")
        counts[n] = (reg.A_sparsity.nnz(), reg.solve.n_instructions())
    assert counts[24][0] <= 4.5 * counts[6][0]
    assert counts[24][1] <= 4.5 * counts[6][1]


def test_exponential_chains_are_flushed_not_left_to_go_subnormal():
    """With the exponential modulation the chains of e^(-l tau) x get no input
    after l tau = 40 and decay like e^(-l tau); from l tau = 80 (contributions
    below 1e-26 of the signal) they are set to exactly 0, so a long single
    window never computes with subnormal numbers (10-100x slower on x86)."""
    from msd_casadi import benchmark_record

    model = chain(6)
    lam = 2 * np.pi * 10
    reg = Regressors(model, "plain", extra_integrations=1, filter_rate=lam, modulation="exp")
    rec = benchmark_record(duration=2.0, oversample=1)  # l tau reaches 126
    h, T = rec.dt / 1.0, 1.0
    S = np.array(reg.init(rec.y[0], rec.u[0])).ravel()
    for s in range(reg.n_start):
        S = np.array(reg.start(S, rec.y[s + 1], rec.u[s + 1], s, h, T)).ravel()
    K = rec.t.size - 1 - reg.n_start
    s_idx = np.arange(reg.n_start, reg.n_start + K, dtype=float)[None, :]
    S_all = np.array(
        reg.step.mapaccum(K)(
            S,
            rec.y[reg.n_start + 1 :].T,
            rec.u[reg.n_start + 1 :].T,
            s_idx,
            np.full((1, K), h),
            np.full((1, K), T),
        )
    )
    e_rows = [
        c * reg.levels + j
        for c, (_, _, k, _) in enumerate(reg.chains)
        if k == "e"
        for j in range(reg.levels)
    ]
    z = S_all[reg.layout["z"]]
    flushed = lam * (s_idx.ravel() + 1) * h >= 80
    assert flushed.any() and not flushed[0]
    assert np.all(z[np.ix_(e_rows, np.flatnonzero(flushed))] == 0)
    assert np.any(z[np.ix_(e_rows, np.flatnonzero(~flushed))] != 0)
    nonzero = np.abs(S_all[S_all != 0])
    assert nonzero.min() > np.finfo(float).tiny  # no subnormal number anywhere
