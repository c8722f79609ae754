import numpy as np
import pytest
from conftest import max_rel

from msd_casadi import (
    BENCHMARK_THETA,
    GROUND,
    AlgebraicEstimator,
    Element,
    InputError,
    Status,
    Topology,
    benchmark_record,
    random_chain_theta,
    simulate,
)


def test_noise_free_benchmark_accurate_and_ready_early(bench_1s):
    est = AlgebraicEstimator().fit(bench_1s.t, bench_1s.y, bench_1s.u)
    assert est.status_ == "ok"
    # issue target 1e-5; measured 6.5e-8 (the simulator's oversampled hold); 7.7x
    assert max_rel(est.theta_, BENCHMARK_THETA) < 5e-7
    # the first estimate is reported from rcond > RCOND_REPLACE_FLOOR (5e-5):
    # measured 31.8 ms (27.1 ms from min_rcond alone)
    assert est.t_ready_ < 0.05


def test_no_numbers_before_ready(bench_1s):
    est = AlgebraicEstimator().fit(bench_1s.t, bench_1s.y, bench_1s.u)
    H = est.history_
    not_ready = H["status"] == Status.NOT_READY.code
    assert not_ready[0] and not_ready.sum() > 10
    assert np.all(np.isnan(H["theta"][not_ready]))
    assert np.all(np.isfinite(H["theta"][~not_ready]))
    # once reported, the estimate stays reported (the window passed the
    # replacement floor, its later ready estimates follow), and the first
    # one is within the 1 % promise: measured 1.7e-4 (31.8 ms); 5.9x below 1e-3
    k = int(np.argmax(~not_ready))
    assert np.all(~not_ready[k:])
    assert max_rel(H["theta"][k], BENCHMARK_THETA) < 1e-3


def test_noise_sigma_1e5_rms_error_at_half_second_window():
    # 20 realisations, 0.5 s window; issue targets 0.2 % (m, k) and 3 % (c).
    # Measured: about 0.036 % / 0.6 % / 0.038 %.
    errs = []
    for r in range(20):
        rec = benchmark_record(duration=0.5, noise_y=1e-5, noise_seed=1000 + r)
        est = AlgebraicEstimator(window=0.5).fit(rec.t, rec.y, rec.u)
        assert est.status_ == "ok"
        errs.append(est.theta_ / BENCHMARK_THETA - 1)
    rms = np.sqrt(np.mean(np.square(errs), axis=0))
    assert rms[:6].max() <= 2e-3
    assert rms[6:12].max() <= 3e-2
    assert rms[12:].max() <= 2e-3


@pytest.mark.parametrize("seed", range(4))
def test_random_chain_recovered_noise_free(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 13))
    theta = random_chain_theta(n, seed=seed)
    rec = benchmark_record(duration=1.0, n=n, theta=theta, seed=seed)
    est = AlgebraicEstimator().fit(rec.t, rec.y, rec.u)
    assert est.status_ == "ok", n
    # measured 6.6e-8 - 7.9e-8 for the four seeds (n = 10, 5, 6, 8); 6.3x
    assert max_rel(est.theta_, theta) < 5e-7, n


@pytest.mark.parametrize("nu", [1, 2])
def test_extra_integrations_noise_free(bench_1s, nu):
    est = AlgebraicEstimator(extra_integrations=nu).fit(bench_1s.t, bench_1s.y, bench_1s.u)
    # measured 6.5e-8 (nu = 1), 5.4e-8 (nu = 2); 7.7x
    assert max_rel(est.theta_, BENCHMARK_THETA) < 5e-7
    assert est.t_ready_ < 0.1


def test_trapezoid_bias_is_second_order_am4_smaller(bench_1s):
    short = benchmark_record(duration=0.1)
    errs = {}
    for quad in ("trapezoid", "am4"):
        errs[quad] = max_rel(
            AlgebraicEstimator(quadrature=quad).fit(short.t, short.y, short.u).theta_,
            BENCHMARK_THETA,
        )
    coarse = benchmark_record(duration=0.1, dt=2e-4)
    e2 = max_rel(
        AlgebraicEstimator(quadrature="trapezoid").fit(coarse.t, coarse.y, coarse.u).theta_,
        BENCHMARK_THETA,
    )
    # O(h^2): halving h divides the bias by 4; measured 4.0017 (|ratio - 4| 1.7e-3: 8.8x)
    assert abs(e2 / errs["trapezoid"] - 4.0) < 0.015
    # measured am4 3.5e-6, trapezoid 1.8e-3: am4 / trapezoid = 1 / 511; 5.1x
    assert errs["am4"] < errs["trapezoid"] / 100


def test_general_topology_identified():
    topo = Topology(
        3,
        elements=[
            Element("spring", GROUND, 0),
            Element("spring", 0, 1),
            Element("spring", 1, 2, value=800.0),
            Element("spring", 2, GROUND),
            Element("damper", 0, GROUND),
            Element("damper", 0, 1),
            Element("damper", 2, GROUND, value=1.5),
        ],
        masses=[None, 1.2, None],
        inputs=[0, 2],
    )
    model = topo.build()
    assert model.names == ["m1", "m3", "c1", "c2", "k1", "k2", "k4"]
    theta = np.array([1.1, 0.9, 2.0, 0.7, 1000.0, 1300.0, 600.0])
    t = np.arange(10001) * 1e-4
    from msd_casadi import multisine

    rec = simulate(
        model,
        theta,
        t,
        lambda tt: multisine(tt, 2, seed=4),
        oversample=8,
        x0=np.array([1e-3, 0, -1e-3, 0, 0.01, 0]),
    )
    est = AlgebraicEstimator(model=model).fit(rec.t, rec.y, rec.u)
    assert est.status_ == "ok"
    assert max_rel(est.theta_, theta) < 1e-6  # measured 1.1e-7; 8.8x


def _stream(est, rec, n=None):
    out = []
    for k in range(rec.t.size if n is None else n):
        out.append(est.update(rec.y[k], rec.u[k]))
    return out


@pytest.mark.parametrize("window", [None, 0.05])
def test_streaming_equals_batch(window):
    rec = benchmark_record(duration=0.16, noise_y=1e-5)
    batch = AlgebraicEstimator(window=window).fit(rec.t, rec.y, rec.u)
    res = _stream(AlgebraicEstimator(dt=rec.dt, window=window), rec)
    th = np.array([r.theta for r in res])
    np.testing.assert_array_equal(np.isnan(th), np.isnan(batch.history_["theta"]))
    np.testing.assert_allclose(th, batch.history_["theta"], rtol=1e-13, equal_nan=True)
    np.testing.assert_array_equal([r.status.code for r in res], batch.history_["status"])
    np.testing.assert_allclose(
        [r.rcond for r in res], batch.history_["rcond"], rtol=1e-12, atol=1e-300
    )


def test_windows_hold_last_estimate_while_new_fills(bench_1s):
    W = 0.2
    est = AlgebraicEstimator(window=W).fit(bench_1s.t, bench_1s.y, bench_1s.u)
    assert len(est.windows_) == 5 and all(w.ready for w in est.windows_)
    H = est.history_
    t, th = H["t_theta"], H["theta"]
    # between two window ends the reported estimate is constant: the last
    # completed window's, while the current one fills
    for a in range(1, 4):
        sel = (t >= a * W - 1e-9) & (t < (a + 1) * W - 1e-9)
        np.testing.assert_array_equal(
            th[sel], np.broadcast_to(est.windows_[a - 1].theta, th[sel].shape)
        )
    # every window alone reaches the noise-free accuracy (measured 1.2e-7 - 6.0e-7; 8.3x)
    for w in est.windows_:
        assert max_rel(w.theta, BENCHMARK_THETA) < 5e-6
    # without hold, the new window's own estimate is reported once it is ready
    live = AlgebraicEstimator(window=W, hold=False).fit(bench_1s.t, bench_1s.y, bench_1s.u)
    k = int(round(0.3 / bench_1s.dt))
    assert not np.array_equal(live.history_["theta"][k], th[k])
    assert max_rel(live.history_["theta"][k], BENCHMARK_THETA) < 1e-5  # measured 1.1e-6; 8.7x


def test_restart_on_request_starts_new_window():
    rec = benchmark_record(duration=0.1)
    est = AlgebraicEstimator(dt=rec.dt)
    res = _stream(est, rec, 600)  # the first estimate is reported from 31.8 ms
    assert res[-1].ready and res[-1].window == 0
    est.restart()
    r = est.update(rec.y[600], rec.u[600])
    assert r.window == 1 and r.ready  # holds window 0's estimate
    np.testing.assert_array_equal(r.theta, res[-1].theta_window)
    assert np.all(np.isnan(r.theta_window))


def test_zero_excitation_is_not_ready():
    t = np.arange(2000) * 1e-4
    est = AlgebraicEstimator().fit(t, np.zeros((t.size, 3)), np.zeros((t.size, 3)))
    assert est.status_ == "not_ready" and est.t_ready_ is None
    assert np.all(np.isnan(est.theta_))


def test_unexciting_static_force_is_not_ready():
    # a constant force on a system at rest from t = 0 gives a step response;
    # with one carriage never moving (no force, no coupling) its mass cannot be found
    from msd_casadi import chain

    model = chain(2)
    theta = np.array([1.0, 1.0, 1.0, 1.0, 100.0, 0.0, 100.0])  # k2 = 0 decouples the carriages
    t = np.arange(3000) * 1e-4
    u = np.column_stack([np.sin(40 * t), np.zeros_like(t)])
    rec = simulate(model, theta, t, u)
    est = AlgebraicEstimator().fit(rec.t, rec.y, rec.u)
    assert est.status_ == "not_ready"


def test_wrong_length_sample_rejected_and_state_unchanged():
    # (a NaN sample is a dropped sample, not an error: tests/test_c_safety.py)
    rec = benchmark_record(duration=0.05)
    a = AlgebraicEstimator(dt=rec.dt)
    b = AlgebraicEstimator(dt=rec.dt)
    ra = _stream(a, rec)
    for k in range(rec.t.size):
        if k == 200:
            with pytest.raises(InputError, match="expected 6"):
                b.update(rec.y[k][:5], rec.u[k])
            with pytest.raises(InputError, match="expected 6"):
                b.update(rec.y[k], np.zeros(7))
        rb = b.update(rec.y[k], rec.u[k])
    np.testing.assert_array_equal(ra[-1].theta, rb.theta)


@pytest.mark.parametrize(
    "t, y, u, message",
    [
        (np.arange(5) * 1e-3, np.zeros((5, 2)), np.zeros((5, 2)), "too few samples"),
        (
            np.r_[0.0, 1e-3, 3e-3, np.arange(3, 20) * 1e-3],
            np.zeros((20, 2)),
            np.zeros((20, 2)),
            "not strictly increasing|uniformly",
        ),
        (
            np.r_[0.0, 2e-3, 1e-3, np.arange(3, 20) * 1e-3],
            np.zeros((20, 2)),
            np.zeros((20, 2)),
            "not strictly increasing",
        ),
        (np.arange(20) * 1e-3, np.zeros((19, 2)), np.zeros((20, 2)), "20 samples but y has 19"),
        (np.arange(20) * 1e-3, np.full((20, 2), np.nan), np.zeros((20, 2)), "y contains NaN"),
        (np.arange(20) * 1e-3, np.zeros((20, 2)), np.zeros((20, 3)), "one force per carriage"),
    ],
)
def test_fit_rejects_bad_records(t, y, u, message):
    with pytest.raises(InputError, match=message):
        AlgebraicEstimator().fit(t, y, u)


def test_settings_validated():
    with pytest.raises(InputError, match="window"):
        AlgebraicEstimator(window=-1.0)
    with pytest.raises(InputError, match="extra_integrations"):
        AlgebraicEstimator(extra_integrations=1.5)
    with pytest.raises(InputError, match="needs the sample time"):
        AlgebraicEstimator().update(np.zeros(2), np.zeros(2))
    t = np.arange(100) * 1e-3
    with pytest.raises(InputError, match="window .* samples"):
        AlgebraicEstimator(window=2e-3).fit(t, np.zeros((100, 2)), np.zeros((100, 2)))
    with pytest.raises(InputError, match="modulation must be 'auto' or one of"):
        AlgebraicEstimator(modulation="tau3")
    with pytest.raises(InputError, match="modulation 'exp' .* filter_rate > 0"):
        AlgebraicEstimator(modulation="exp", filter_rate=0.0)


def test_modulation_auto_follows_the_filters():
    """'auto' (the default) is the exponential modulating function with filters
    and the paper's tau^2 without; both stay exact on noise-free data."""
    rec = benchmark_record(duration=0.5)
    for cfg, layout in (
        ({}, "modulated"),
        ({"filter_rate": 0.0}, "integral"),
        ({"modulation": "tau2"}, "filtered"),
    ):
        est = AlgebraicEstimator(**cfg).fit(rec.t, rec.x, rec.u, record_every=rec.t.size)
        assert est.regressors.layout_kind == layout
        assert est.regressors.modulation == ("exp" if layout == "modulated" else "tau2")
        # noise-free at 0.5 s (time scale 1 s): measured 6.8e-8 (exp), 4.8e-8 (nu = 1
        # integrators), 6.9e-8 (filtered tau^2); the quadrature error, bounded 4.4x above
        assert np.max(np.abs(est.theta_ / BENCHMARK_THETA - 1)) < 3e-7
        # reported from the replacement floor 5e-5: measured 31.8 ms (exp),
        # 89.3 ms (integrators: rcond stays near 5e-5 until then), 51.0 ms (tau^2);
        # from min_rcond alone 26-30 ms
        assert est.t_ready_ < 0.1


def test_jit_backend_matches_vm(bench_1s):
    from msd_casadi.toolchain import c_compiler

    if c_compiler() is None:
        pytest.skip("no C compiler: install gcc or clang to test the compiled batch path")
    a = AlgebraicEstimator(backend="vm").fit(bench_1s.t, bench_1s.y, bench_1s.u)
    b = AlgebraicEstimator(backend="jit").fit(bench_1s.t, bench_1s.y, bench_1s.u)
    np.testing.assert_allclose(b.theta_, a.theta_, rtol=1e-12)
    np.testing.assert_array_equal(a.history_["status"], b.history_["status"])


def test_without_hold_a_new_estimate_replaces_the_held_one_beyond_the_replacement_floor():
    # issue 16: the current window's estimate replaces the held one only while
    # its rcond > RCOND_REPLACE_FLOOR (the float C: 0.18; float hold = 0 over 20
    # minutes 3.2 % -> 0.28 %); the first window (nothing held) is reported
    # from the same floor on, and becomes the held one when it closes ready
    from msd_casadi.identification._runner import ReportPolicy

    pol = ReportPolicy(p=2, hold=False)
    theta = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    ready = np.array([False, True, True])
    rep, status, _ = pol.block(theta, ready, np.array([False, False, False]))
    assert np.isnan(rep).all() and (status == Status.NOT_READY.code).all()  # below the floor
    pol.end_window()  # closes ready: holds [5, 6]
    rep, _, win = pol.block(theta + 10, ready, np.array([False, True, False]))
    assert np.array_equal(rep, [[5, 6], [13, 14], [15, 16]])  # from [13, 14] on: it passed
    assert np.array_equal(win[2], [15, 16])
    rep, _, _ = pol.block(theta + 20, np.zeros(3, bool), np.zeros(3, bool))
    assert np.array_equal(rep, np.broadcast_to([15, 16], (3, 2)))  # still the window's
    pol.end_window()
    rep, _, _ = pol.block(theta + 30, ready, np.array([True, False, False]))
    # a floor passed by a sample that is not ready does not count
    assert np.array_equal(rep, np.broadcast_to([15, 16], (3, 2)))
    first = ReportPolicy(p=2, hold=True)
    rep, _, _ = first.block(theta, ready, np.array([False, False, True]))
    assert np.isnan(rep[:2]).all() and np.array_equal(rep[2], [5, 6])  # hold: the first window
