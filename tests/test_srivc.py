"""The batch SRIVC peer of ``make bench`` section n (``benchmarks/peers.py``, issue 11 item 3)
against independent truths, and the hard family of ``benchmarks/cases.py``.

The peer (refined instrumental variables with the estimate's own inverse dynamics as the
prefilter, 2n initial-state nuisance columns, instruments from the auxiliary model) is
benchmark code, not package code, but the section's figures rest on it: it must recover
the truth from noise-free data and land on the output-error ML estimate (``msd.refine``)
on noisy data.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest
from scipy.signal import butter, sosfilt

import msd_casadi as msd

BENCH = pathlib.Path(__file__).parents[1] / "benchmarks"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def peers():
    return _load("peers")  # puts benchmarks/ on sys.path (it imports cases.py)


@pytest.fixture(scope="module")
def two_dof():
    """A 2-DOF chain (modes 2.9 and 4.4 Hz, damping 1.0-1.3 %) simulated by ``msd.simulate``
    with a sampled force (linear between samples, the hold the peer's filters assume):
    1 s at 1 kHz, band-limited random forces, a non-zero initial state."""
    n, dt = 2, 1e-3
    theta = np.array([1.0, 2.0, 0.6, 0.9, 400.0, 250.0, 600.0])
    t = np.arange(1001) * dt
    u = 20 * sosfilt(
        butter(2, 40, fs=1 / dt, output="sos"),
        np.random.default_rng(5).standard_normal((t.size, n)),
        axis=0,
    )
    x0 = np.array([1e-3, -2e-3, 0.0, 0.01])
    x = msd.simulate(msd.chain(n), theta, t, u, x0=x0).x
    start = theta * (1 + 0.05 * np.array([1, -1, 1, -1, 1, -1, 1]))
    return n, theta, t, u, x0, x, start


def test_srivc_recovers_the_truth_from_noise_free_data(peers, two_dof):
    """With exact data the equation error vanishes at the truth, which is then the IV fixed
    point: from 5 % off, only round-off remains (measured 2e-12 relative in 4 iterations;
    1e-8 leaves the normal equations' conditioning room)."""
    n, theta, t, u, x0, x, start = two_dof
    r = peers.srivc_fit(t, x, u, start)
    assert r.converged and r.iterations <= 10
    assert np.max(np.abs(r.theta / theta - 1)) < 1e-8


@pytest.mark.parametrize("sigma", [1e-5, 1e-4])
def test_srivc_lands_on_the_output_error_ml_estimate(peers, two_dof, sigma):
    """At the SRIVC fixed point the equation error is the output error ``y - x_hat`` (the
    prefilter ``P_hat^-1`` undoes ``P_hat`` exactly at the samples) and the instruments are
    the output sensitivities, up to their discretisation: the filters take ``x_hat`` linear
    between samples where ``refine``'s exact sensitivities follow the continuous motion, a
    relative difference of order ``(omega h)^2 = (2 pi 4.35 Hz x 1 ms)^2 = 7.5e-4``.  So the
    SRIVC estimate is ``refine``'s stationary point to well under 1e-3 of the CRLB std
    (measured 3e-5 to 5e-5 at both noise levels), both iterated to a negligible step.  And
    the IV covariance estimate is the CRLB: the noise estimated from 2 x 1001 residuals has
    a relative std of 1.6 %, so 5 % is 3 std (measured 0.7 % or less)."""
    n, theta, t, u, x0, x, start = two_dof
    model = msd.chain(n)
    bound = msd.crlb(model, theta, t, u, x0, noise_y=sigma)["std"]
    for seed in (1, 2):
        y = x + sigma * np.random.default_rng(seed).standard_normal(x.shape)
        r = peers.srivc_fit(t, y, u, start, stat_tol=1e-6)
        ml = msd.refine(model, t, y, u, start, None, sigma, stat_tol=1e-6)
        assert r.converged
        assert np.max(np.abs(r.theta - ml.theta) / bound) < 1e-3
        np.testing.assert_allclose(np.sqrt(np.diag(r.cov)), bound, rtol=0.05)


def test_the_hard_family_is_what_the_issue_asks_for():
    """Issue 11's hard family: 10 DOF, 25x masses, 100x springs, light damping, 1 kHz,
    band-limited white-noise forces, about 1 mm rms positions (benchmarks/cases.py)."""
    cases = _load("cases")
    th = cases.hard_theta()
    n = 10
    m, c, k = th[:n], th[n : 2 * n], th[2 * n :]
    assert m.max() / m.min() == pytest.approx(25.0)
    assert k.max() / k.min() == pytest.approx(100.0)
    f, zeta = cases.modal_summary(th, n)
    assert f.min() == pytest.approx(0.858, abs=1e-3) and f.max() == pytest.approx(29.17, abs=1e-2)
    assert 0.005 < zeta.min() and zeta.max() < 0.025  # 0.56-2.40 % modal damping
    case = cases.make_case("hard", 0.2)
    assert case.dt == 1e-3 and case.x.shape == (1001, n) and case.NT == 200
    # the force is scaled to give 1 mm rms; the initial state's free response is not
    # scaled with it, so "about": 0.95 mm measured
    assert case.x.std() == pytest.approx(1e-3, rel=0.1)
    # the states at the samples are the simulator's: the CRLB's window starts are exact
    np.testing.assert_allclose(case.Z[:, :n], case.x, rtol=0, atol=1e-12)
    assert np.all(c > 0)
