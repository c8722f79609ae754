"""Output-error refinement: exact on exact data, efficient (at the Cramer-Rao
bound) on noisy data, with a predicted std that matches the bound."""

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi import InputError
from msd_casadi.analysis import OutputErrorModel

SIGMA = 1e-5  # m
RUNS = 30
GROUPS = {"m": slice(0, 6), "c": slice(6, 12), "k": slice(12, 19)}


@pytest.fixture(scope="module")
def window():
    """The 6-DOF benchmark over 0.5 s, force linear between samples
    (``oversample=1``), so the output-error model is exact for it."""
    return msd.benchmark_record(duration=0.5, oversample=1)


@pytest.fixture(scope="module")
def bound(window):
    rec = window
    return msd.crlb(msd.chain(6), rec.theta, rec.t, rec.u, rec.x0, noise_y=SIGMA)


@pytest.mark.parametrize("method", ["gn", "lm"])
def test_noise_free_recovers_theta_and_initial_state(window, method):
    rec = window
    model = msd.chain(6)
    th0 = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u).theta_
    res = msd.refine(model, rec.t, rec.y, rec.u, th0, method=method)
    assert res.converged and res.method == method
    # measured 9.5e-13 (gn), 1.6e-12 (lm) on theta, 6.4e-16 / 9.9e-16 m on x0: 9.3x / 9.1x
    assert np.max(np.abs(res.theta / rec.theta - 1)) < 1.5e-11
    np.testing.assert_allclose(res.x0, rec.x0, rtol=0, atol=9e-15)
    # a start 30 % off converges too (measured 8.4e-13 gn, 9.7e-13 lm)
    off = rec.theta * np.where(np.arange(19) % 2, 1.3, 0.7)
    res = msd.refine(model, rec.t, rec.y, rec.u, off, method=method)
    assert np.max(np.abs(res.theta / rec.theta - 1)) < 1.5e-11


def test_jacobian_is_the_exact_casadi_one_and_few_are_needed(window):
    """The Jacobian refine uses (OutputErrorModel.sensitivities: CasADi-derived
    state matrices through the augmented exponential) matches central
    differences of its own outputs; from the algebraic estimate on noise-free
    data, quadratic convergence needs at most 5 Jacobians."""
    rec = window
    model = msd.chain(6)
    oe = OutputErrorModel(model, rec.t[:1001], rec.u[:1001])
    assert oe.matrices.name() == "msd_state_matrices"
    _, S = oe.sensitivities(rec.theta, rec.x0)
    for j in (0, 7, 15):  # a mass, a damper, a spring
        h = 1e-4 * rec.theta[j]
        tp, tm = rec.theta.copy(), rec.theta.copy()
        tp[j] += h
        tm[j] -= h
        fd = (oe.outputs(tp, rec.x0) - oe.outputs(tm, rec.x0)) / (2 * h)
        # central differences' error: measured 2.5e-9 - 1.1e-8; 8.8x
        assert np.abs(S[:, :, j] - fd).max() < 1e-7 * np.abs(fd).max()
    th0 = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u).theta_
    res = msd.refine(model, rec.t, rec.y, rec.u, th0)
    assert res.jacobian == "casadi-ad+augmented-expm"
    assert res.n_jacobian <= 5
    assert res.history[-1] < 4e-12 * res.history[0]  # measured 4.5e-13; 8.9x


def test_initial_state_is_linear_least_squares(window):
    rec = window
    x0 = msd.initial_state(msd.chain(6), rec.t, rec.y, rec.u, rec.theta)
    np.testing.assert_allclose(x0, rec.x0, rtol=0, atol=2e-14)  # measured 2.5e-15 m; 8x


@pytest.fixture(scope="module")
def monte_carlo(window):
    """RUNS noise realisations: refinement started from the algebraic estimate."""
    rec = window
    model = msd.chain(6)
    rng = np.random.default_rng(2026)
    err, err_alg, pred, n_jac = [], [], [], []
    for _ in range(RUNS):
        y = rec.x + SIGMA * rng.standard_normal(rec.x.shape)
        th0 = msd.AlgebraicEstimator().fit(rec.t, y, rec.u).theta_
        res = msd.refine(model, rec.t, y, rec.u, th0)
        err.append(res.theta - rec.theta)
        err_alg.append(th0 - rec.theta)
        pred.append(res.std)
        n_jac.append(res.n_jacobian)
    return np.array(err), np.array(err_alg), np.array(pred), np.array(n_jac)


def test_refinement_is_efficient(monte_carlo, bound):
    """RMS error within 1.2x the CRLB std per parameter group.

    Statistics: for an efficient estimator z = error / CRLB std is N(0, 1)
    per parameter.  The group statistic pools z^2 over the group's 6-7
    parameters and the RUNS = 30 runs; the parameters of a group are
    correlated, and their effective number of independent squares per run,
    g^2 / tr(R^2) from the CRLB correlation R, is 3.7-4.0 here, so the
    pooled mean of z^2 has ~110 degrees of freedom: P(RMS > 1.2) ~ 1e-3 per
    group.  Per parameter (30 degrees of freedom) only 1.5 is safe:
    P(chi2_30 / 30 > 2.25) ~ 1e-4, ~2e-3 over the 19.  The plain algebraic
    estimate, 2.7-3.6x the bound here, fails both checks (verified below).
    Seeds are fixed, so the outcome is reproducible."""
    err, err_alg, _, _ = monte_carlo
    std = bound["std"]
    corr = bound["cov"] / np.outer(std, std)
    for key, sl in GROUPS.items():
        R = corr[sl, sl]
        assert R.shape[0] ** 2 / np.trace(R @ R) > 3.0, key  # the dof claimed above
        pooled = np.sqrt(np.mean((err[:, sl] / std[sl]) ** 2))
        assert pooled < 1.2, (key, pooled)
        assert np.sqrt(np.mean((err_alg[:, sl] / std[sl]) ** 2)) > 1.5  # the check can fail
    per_param = np.sqrt(np.mean((err / std) ** 2, axis=0))
    assert per_param.max() < 1.5, per_param


def test_predicted_std_matches_the_bound(monte_carlo, bound):
    _, _, pred, n_jac = monte_carlo
    ratio = pred / bound["std"]
    assert np.all(np.abs(ratio - 1) < 0.3), (ratio.min(), ratio.max())
    assert np.all(n_jac <= 3)  # Gauss-Newton from the algebraic estimate


def test_statistical_stop_loses_nothing(window):
    """Stopping once the step is below 0.1 predicted std (no Jacobian after
    it) gives the fully converged estimate to a tiny fraction of its std."""
    rec = window
    model = msd.chain(6)
    y = rec.x + SIGMA * np.random.default_rng(7).standard_normal(rec.x.shape)
    th0 = msd.AlgebraicEstimator().fit(rec.t, y, rec.u).theta_
    fast = msd.refine(model, rec.t, y, rec.u, th0)
    full = msd.refine(model, rec.t, y, rec.u, th0, stat_tol=1e-9, tol=1e-13)
    assert fast.n_jacobian < full.n_jacobian
    # measured 2.1e-9 std (2 Jacobians against 9); not tightened to 10x: on noisy data
    # the last untaken step's size depends on the start (the algebraic estimate)
    # quadratically, so it moves by orders of magnitude with the noise seed or any
    # change of the estimator; 1e-3 std is what "loses nothing" means here
    assert np.max(np.abs(fast.theta - full.theta) / full.std) < 1e-3


def test_known_noise_level_is_used_for_std(window):
    rec = window
    y = rec.x + SIGMA * np.random.default_rng(1).standard_normal(rec.x.shape)
    model = msd.chain(6)
    r1 = msd.refine(model, rec.t, y, rec.u, rec.theta, noise_y=SIGMA)
    r2 = msd.refine(model, rec.t, y, rec.u, rec.theta, noise_y=2 * SIGMA)
    assert r1.sigma == SIGMA
    np.testing.assert_allclose(r2.std, 2 * r1.std, rtol=1e-9)
    assert abs(msd.refine(model, rec.t, y, rec.u, rec.theta).sigma / SIGMA - 1) < 0.05


def test_refine_rejects_bad_input(window):
    rec = window
    model = msd.chain(6)
    with pytest.raises(InputError):
        msd.refine(model, rec.t, rec.y, rec.u, rec.theta, method="newton")
    with pytest.raises(InputError):
        msd.refine(model, rec.t, rec.y[:, :3], rec.u, rec.theta)
    with pytest.raises(InputError):
        msd.refine(model, rec.t, rec.y, rec.u, rec.theta[:4])
    bad = rec.y.copy()
    bad[3, 2] = np.nan
    with pytest.raises(InputError):
        msd.refine(model, rec.t, bad, rec.u, rec.theta)
    with pytest.raises(InputError):
        msd.refine(model, rec.t, rec.y, rec.u, rec.theta, x0=np.zeros(3))
