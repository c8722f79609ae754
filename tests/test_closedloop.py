"""Sampled closed loop, on-line identification and the adaptive-like switch."""

import json

import numpy as np
import pytest
import scipy.signal

import msd_casadi as msd
from msd_casadi import (
    BENCHMARK_THETA,
    InputError,
    Multisine,
    Reference,
    SwitchSettings,
    chain,
    closed_loop_poles,
    gpi_gains,
    simulate_closed_loop,
)
from msd_casadi.control import zoh_discretize
from msd_casadi.demo import NOMINAL_FACTORS, RATIO_LIMIT, run


def test_zoh_discretisation_matches_scipy():
    model = chain(3)
    A, B, C, D = model.state_space(msd.random_chain_theta(3, seed=5))
    Ad, Bd = zoh_discretize(A, B, 1e-3)
    Ad_s, Bd_s, *_ = scipy.signal.cont2discrete((A, B, C, D), 1e-3, method="zoh")
    np.testing.assert_allclose(Ad, Ad_s, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Bd, Bd_s, rtol=1e-12, atol=1e-16)


def small_case():
    """Two carriages, excitation 0-0.3 s, quiet, switch allowed from 0.4 s."""
    model = chain(2)
    theta = msd.random_chain_theta(2, seed=7)
    exc = Multisine(2e-3, [2.0, 5.0, 11.0], 0.0, 0.3, 0.03, 2, seed=2)
    ref = Reference(np.zeros(2), [[(0.5, 0.7, 5e-3)], [(0.55, 0.75, -4e-3)]], excitation=exc)
    g = gpi_gains(zeta=1.0, omega_n=60, real_pole=60, n=2, integrals=2)
    nominal = theta * np.array([1.2, 0.8, 0.6, 1.4, 0.8, 1.2, 0.9])
    return model, theta, ref, g, nominal


def test_same_noise_in_every_run():
    model, theta, ref, g, nominal = small_case()
    kw = dict(noise_y=1e-5, noise_u=0.05, seed=11)
    a = simulate_closed_loop(model, theta, ref, g, 0.3, **kw)
    b = simulate_closed_loop(model, theta, ref, g, 0.3, theta_control=nominal, **kw)
    # (the noise is recovered from the sums to round-off: measured 8.7e-19 m on
    # positions of ~1e-2 m (ulp 1.7e-18), 7.1e-15 N on forces of ~20 N (ulp 3.6e-15);
    # atol 1e-17 m (11x) and 4e-14 N (5.6x) are a few ulp, IEEE addition everywhere)
    np.testing.assert_allclose(a.y - a.x[:, :2], b.y - b.x[:, :2], rtol=0, atol=1e-17)
    np.testing.assert_allclose(a.u_applied - a.u, b.u_applied - b.u, rtol=0, atol=4e-14)
    assert np.std(a.y - a.x[:, :2]) == pytest.approx(1e-5, rel=0.05)


def test_centred_force_removes_the_hold_bias():
    """The held force is half a sample late against its samples; giving the
    estimator (u_(k-1) + u_k) / 2 removes that O(h) bias (noise-free data)."""
    model, theta, ref, g, nominal = small_case()
    r = simulate_closed_loop(model, theta, ref, g, 0.3, theta_control=nominal)
    ubar = r.u.copy()
    ubar[1:] = 0.5 * (r.u[1:] + r.u[:-1])
    err_c = np.abs(msd.AlgebraicEstimator().fit(r.t, r.y, ubar).theta_ / theta - 1).max()
    err_h = np.abs(msd.AlgebraicEstimator().fit(r.t, r.y, r.u).theta_ / theta - 1).max()
    # measured: 2.3e-5 centred (4.4x), 7.7e-2 held (the dampers absorb the lag): 3400x
    assert err_c < 1e-4
    assert err_h > 1000 * err_c


def test_nominal_decay_follows_the_predicted_slowest_pole():
    model, theta = chain(6), BENCHMARK_THETA
    g = gpi_gains(zeta=1, omega_n=50, real_pole=50, n=6)
    slowest = closed_loop_poles(model, theta, theta * NOMINAL_FACTORS, g)[0]
    assert slowest.imag == 0 and slowest.real < 0
    ref = Reference(
        np.zeros(6), [[(0.0, 0.2, 0.01 * (-1) ** i), (0.2, 0.4, 0.0)] for i in range(6)]
    )
    r = simulate_closed_loop(model, theta, ref, g, 1.2, theta_control=theta * NOMINAL_FACTORS)
    en = np.linalg.norm(r.e, axis=1)
    k1, k2 = int(0.7 / 1e-4), int(1.2 / 1e-4)
    rate = np.log(en[k2] / en[k1]) / 0.5
    # continuous-time prediction against the sampled loop: the hold's lag, ~(h/2) |pole|;
    # measured 1.6e-4 relative; 9.2x
    assert rate == pytest.approx(slowest.real, rel=1.5e-3)


@pytest.fixture(scope="module")
def small_adaptive():
    model, theta, ref, g, nominal = small_case()
    sw = SwitchSettings(span=0.05, tol=0.05, t_min=0.4, blend=0.03)
    res = simulate_closed_loop(
        model,
        theta,
        ref,
        g,
        0.9,
        theta_control=nominal,
        adaptive=True,
        switch=sw,
        identify_until=0.3,
        noise_y=1e-5,
        noise_u=0.01,
        seed=1,
        record_every=1,
    )
    return res, theta, nominal, sw


def test_switch_waits_for_ready_settled_and_t_min(small_adaptive):
    res, theta, nominal, sw = small_adaptive
    assert res.t_ready is not None and res.t_settled is not None
    assert res.t_ready < res.t_settled <= res.t_identified <= 0.3 + 1e-12
    assert sw.t_min <= res.t_switch < sw.t_min + sw.check_every + 1e-12
    before = res.t_theta < res.t_switch
    np.testing.assert_array_equal(
        res.theta_control[before], np.broadcast_to(nominal, (before.sum(), 7))
    )
    after = res.t_theta >= res.t_switch + sw.blend
    np.testing.assert_allclose(
        res.theta_control[after], np.broadcast_to(res.theta_identified, (after.sum(), 7))
    )
    assert np.abs(res.theta_identified / theta - 1).max() < 0.05
    # the estimator stopped at the end of the identification phase
    assert np.all(np.isnan(res.theta_estimate[res.t_theta > 0.3 + 1e-9]))


def test_switch_is_bumpless(small_adaptive):
    res, *_ = small_adaptive
    assert res.du_naive > 0.1  # what an immediate switch would have done, N (measured 19 N)
    # the transfer leaves no force step: round-off only, measured 3.1e-15 N (1 ulp of
    # the ~20 N forces); 1e-13 N (28 ulp, 32x) rather than 10x: forces are computed in
    # CasADi's compiled VM, whose rounding (FMA contraction) depends on the platform
    assert res.switch_step < 1e-13


def test_switch_without_transfer_steps_the_force():
    model, theta, ref, g, nominal = small_case()
    sw = SwitchSettings(span=0.05, tol=0.05, t_min=0.4, blend=0.0, bumpless=False)
    res = simulate_closed_loop(
        model,
        theta,
        ref,
        g,
        0.45,
        theta_control=nominal,
        adaptive=True,
        switch=sw,
        identify_until=0.3,
        noise_y=1e-5,
        noise_u=0.01,
        seed=1,
    )
    # the same force difference by construction (measured equal to the bit); round-off
    assert res.switch_step == pytest.approx(res.du_naive, rel=1e-13)
    assert res.switch_step > 0.1


def test_no_switch_when_never_settled():
    model, theta, ref, g, nominal = small_case()
    sw = SwitchSettings(span=0.05, tol=1e-9, t_min=0.1)
    res = simulate_closed_loop(
        model,
        theta,
        ref,
        g,
        0.4,
        theta_control=nominal,
        adaptive=True,
        switch=sw,
        identify_until=0.3,
        noise_y=1e-5,
        seed=1,
    )
    assert res.t_ready is not None and res.t_switch is None and res.theta_identified is None
    np.testing.assert_array_equal(
        res.theta_control, np.broadcast_to(nominal, res.theta_control.shape)
    )


def test_bad_input_is_refused():
    model, theta, ref, g, nominal = small_case()
    with pytest.raises(InputError, match="x0 must be 4 finite"):
        simulate_closed_loop(model, theta, ref, g, 0.1, x0=[0, np.nan, 0, 0])
    with pytest.raises(InputError, match="x0 must be 4 finite"):
        simulate_closed_loop(model, theta, ref, g, 0.1, x0=[0, 0, 0])
    with pytest.raises(InputError, match="excitation must be finite"):
        simulate_closed_loop(model, theta, ref, g, 0.1, excitation=np.zeros((5, 2)))
    with pytest.raises(InputError, match="excitation must be finite"):
        simulate_closed_loop(
            model, theta, ref, g, 0.1, excitation=lambda t: np.full((t.size, 2), np.nan)
        )
    with pytest.raises(InputError, match="3 channels, the model 2"):
        simulate_closed_loop(model, theta, Reference(np.zeros(3), [[], [], []]), g, 0.1)
    bad = nominal.copy()
    bad[0] = -1.0
    with pytest.raises(InputError, match="non-positive mass"):
        simulate_closed_loop(model, theta, ref, g, 0.1, theta_control=bad)
    with pytest.raises(InputError, match="positive"):
        SwitchSettings(tol=0.0)


# -- the demo case -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo():
    return run()


def test_demo_adaptive_tracks_like_true_parameters(demo):
    trk = demo["summary"]["tracking"]
    # issue target: after the switch within 1.2x of the true-parameter run under
    # the same noise; measured 1.04 (nominal only: ~70x)
    assert trk["ratio_to_true"]["adaptive"] <= RATIO_LIMIT
    assert trk["ratio_to_true"]["nominal"] > 10
    assert trk["within_limit"]


def test_demo_switch_sequence_and_force(demo):
    S = demo["summary"]
    idn, sw = S["identification"], S["switch"]
    case = demo["case"]
    assert S["status"] == "ok"
    assert idn["t_ready"] < idn["t_settled"] <= idn["t_identified"] <= case.t_identify + 1e-12
    assert case.t_switch_min <= idn["t_switch"] < case.t_moves
    # round-off: measured 7.7e-15 N (2 ulp of forces up to ~30 N); 1e-13 N, 13x,
    # for the platform's rounding as in test_switch_is_bumpless
    assert sw["force_step_caused_by_switch"] < 1e-13
    assert sw["force_step_immediate_switch_without_transfer"] > 10.0
    steps = sw["max_force_step_around_switch"]
    # noise-driven sample-to-sample chatter only: the adaptive run's is the
    # true run's within the noise gains of the nominal masses (+/- 30 %)
    assert steps["adaptive"] < 1.5 * steps["true"]
    mre = idn["max_relative_error"]
    assert mre["m"] < 5e-3 and mre["k"] < 5e-3 and mre["c"] < 0.2
    json.dumps(S)  # JSON-ready
