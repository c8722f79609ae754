"""Predicted error bars against Monte Carlo; the worked example for users' own tests.

A user's accuracy test is one line::

    msd.assert_accuracy(6, window=0.5, dt=1e-4, noise_y=1e-5,
                        rel_std={"m": 5e-4, "c": 1e-2, "k": 5e-4})

Statistics of the main check (predicted std within +-20 % of the Monte Carlo
std, 200 runs per noise level): the sample std of R = 200 Gaussian draws has
a relative standard error of 1 / sqrt(2 (R - 1)) = 5.0 %, so the +-20 % band
is four standard errors wide: a prediction that is exactly right fails one
given parameter with probability ~6e-5 (19 parameters: ~1e-3), and the seed
is fixed, so the test is deterministic anyway.  Measured ratios MC / predicted
lie in 0.89-1.11 at both levels.
"""

import json
from dataclasses import replace

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi.analysis import (
    Experiment,
    ar1_acf,
    monte_carlo,
    predict,
    run_seed,
    unmodelled_spring,
    window_estimate_function,
    window_sensitivity,
)
from msd_casadi.cli import EXIT_BAD_INPUT, main
from msd_casadi.errors import InputError

RUNS = 200
BENCH = Experiment(window=0.5, dt=1e-4)  # the 6-DOF benchmark, one 0.5 s window
SMALL = Experiment(dof=2, window=0.05, dt=1e-4)  # 501 samples, 7 parameters


@pytest.fixture(scope="module")
def bench_sens():
    """Jacobians of the benchmark estimate (about 2.5 s: 19 reverse sweeps over 5001 samples)."""
    return predict(BENCH).sensitivity


@pytest.fixture(scope="module")
def small_sens():
    t, y, u = SMALL.clean_record()
    return window_sensitivity(SMALL.regressors(), t, y, u, T=SMALL.window), (t, y, u)


def test_window_function_reproduces_the_estimator_bit_for_bit():
    t, y, u = SMALL.clean_record()
    rec_noise = np.random.default_rng(3).standard_normal(y.shape) * 1e-5
    yn = y + rec_noise
    fn = window_estimate_function(SMALL.regressors(), t.size)
    theta = np.array(fn(yn.T, u.T, SMALL.dt / SMALL.window, SMALL.window)[0]).ravel()
    est = msd.AlgebraicEstimator(window=SMALL.window).fit(t, yn, u)
    np.testing.assert_array_equal(theta, est.windows_[0].theta)


def test_jacobians_match_central_differences():
    exp = Experiment(dof=2, window=0.2, dt=1e-3)  # well conditioned: clean differences
    t, y, u = exp.clean_record()
    sens = window_sensitivity(exp.regressors(), t, y, u, T=exp.window)
    fn = window_estimate_function(exp.regressors(), t.size)
    h, T = exp.dt / exp.window, exp.window

    def theta(yy, uu):
        return np.array(fn(yy.T, uu.T, h, T)[0]).ravel()

    for (k, i), which in (
        ((0, 0), "y"),
        ((100, 1), "y"),
        ((200, 0), "y"),
        ((3, 1), "u"),
        ((150, 0), "u"),
    ):
        J = sens.Jy if which == "y" else sens.Ju
        step = 1e-7 if which == "y" else 1e-5
        e = np.zeros_like(y)
        e[k, i] = step
        if which == "y":
            fd = (theta(y + e, u) - theta(y - e, u)) / (2 * step)
        else:
            fd = (theta(y, u + e) - theta(y, u - e)) / (2 * step)
        np.testing.assert_allclose(J[:, k, i], fd, rtol=0, atol=1e-5 * np.abs(fd).max())


def test_coloured_noise_by_fft_equals_the_toeplitz_product(small_sens):
    from scipy.linalg import toeplitz

    sens, _ = small_sens
    r = ar1_acf(1e-5, 0.9)
    N = sens.n_samples
    R = toeplitz(np.concatenate([r, np.zeros(max(0, N - r.size))])[:N])
    ref = sum(sens.Jy[:, :, c] @ R @ sens.Jy[:, :, c].T for c in range(sens.Jy.shape[2]))
    # FFT round-off: measured 1.9e-15 relative per entry, 2.1e-16 of the largest.
    # 1e-13 / 1e-14 (50x), not 10x: the rounding belongs to numpy's FFT (pocketfft,
    # rewritten in numpy 2) and the BLAS of the reference product
    np.testing.assert_allclose(
        sens.covariance(acf_y=r), ref, rtol=1e-13, atol=1e-14 * np.abs(ref).max()
    )
    # white noise is the one-lag autocorrelation (measured 1.7e-15 relative; as above)
    np.testing.assert_allclose(
        sens.covariance(acf_y=[1e-10], acf_u=[4e-4]),
        sens.covariance(noise_y=1e-5, noise_u=2e-2),
        rtol=1e-13,
    )


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [1e-5, 1e-4])
def test_predicted_std_within_20_percent_of_monte_carlo(bench_sens, sigma):
    exp = Experiment(window=0.5, dt=1e-4, noise_y=sigma)
    pred = predict(exp, bench_sens)
    mc = monte_carlo(exp, runs=RUNS, seed=11, n_workers=2, progress=False)
    assert mc.failed == 0
    ratio = mc.std / pred.std
    bad = {nm: round(float(r), 3) for nm, r in zip(pred.names, ratio) if not 0.8 <= r <= 1.2}
    assert not bad, f"MC std / predicted std outside [0.8, 1.2]: {bad}"
    # and the std scales with sigma: the prediction is linear in the noise level
    # (measured 0 and 2.2e-16; 9x)
    np.testing.assert_allclose(
        pred.std,
        sigma / 1e-5 * predict(Experiment(window=0.5, dt=1e-4, noise_y=1e-5), bench_sens).std,
        rtol=2e-15,
    )


def test_coloured_noise_prediction_against_monte_carlo():
    # AR(1) position noise (rho = 0.8: 3x the white-noise std) and white force noise;
    # 400 runs: relative standard error of the sample std 3.5 %
    exp = Experiment(dof=2, window=0.2, dt=1e-3, noise_y=1e-7, noise_y_rho=0.8, noise_u=1e-5)
    pred = predict(exp)
    white = predict(replace(exp, noise_y_rho=0.0))
    mc = monte_carlo(exp, runs=400, seed=3, n_workers=2, progress=False)
    np.testing.assert_allclose(mc.std / pred.std, 1.0, atol=0.15)
    assert np.all(white.std < 0.6 * pred.std)  # the colour matters


def test_assert_accuracy_is_a_one_line_test(bench_sens):
    # the worked example: the benchmark at 10 um meets this spec ...
    msd.assert_accuracy(
        6, window=0.5, dt=1e-4, noise_y=1e-5, rel_std={"m": 5e-4, "c": 1e-2, "k": 5e-4}
    )
    # ... and not a tighter one; the message is a table naming the failures
    with pytest.raises(AssertionError) as info:
        msd.assert_accuracy(
            6,
            window=0.5,
            dt=1e-4,
            noise_y=1e-5,
            rel_std={"m": 5e-4, "c": 3e-3, "k": 5e-4, "k4": 1e-4},
        )
    text = str(info.value)
    # predicted (default estimator): c2 3.2e-3, c4 5.1e-3, k4 2.1e-4; other dampers <= 1.9e-3
    assert "c2" in text.splitlines()[0] and "k4" in text.splitlines()[0]
    assert "m1" not in text.splitlines()[0] and "c1" not in text.splitlines()[0]
    assert "pred. std" in text and "FAIL" in text and text.count("FAIL") == 3  # c2, c4, k4
    # bias spec on the noise-free estimate: the quadrature's, measured 6.6e-9 (m),
    # 6.8e-8 (c), 4.9e-9 (k); 7.6x, 7.4x, 8.2x
    msd.assert_accuracy(
        6, window=0.5, dt=1e-4, noise_y=1e-5, rel_bias={"m": 5e-8, "k": 4e-8, "c": 5e-7}
    )


def test_assert_accuracy_with_own_model_record_and_monte_carlo():
    t, y, u = SMALL.clean_record()
    pred = msd.assert_accuracy(
        msd.chain(2),
        record=(t, y, u),
        theta=SMALL.true_theta(),
        window=0.05,
        noise_y=1e-7,
        rel_std={"m": 1e-2, "c": 1.0, "k": 3e-2},
        runs=8,
        n_workers=1,
    )
    assert pred.monte_carlo.runs == 8 and np.all(pred.monte_carlo.rel_rms < 1.0)


def test_assert_accuracy_rejects_bad_specs():
    with pytest.raises(InputError, match="rel_std"):
        msd.assert_accuracy(2, window=0.05, noise_y=1e-5)
    with pytest.raises(InputError, match="'x'"):
        msd.assert_accuracy(2, window=0.05, noise_y=1e-5, rel_std={"x": 1e-3})
    with pytest.raises(InputError, match="positive"):
        msd.assert_accuracy(2, window=0.05, noise_y=1e-5, rel_std={"m": -1})
    with pytest.raises(InputError, match="record"):
        msd.assert_accuracy(msd.chain(2), window=0.05, noise_y=1e-5, rel_std={"m": 1e-3})


def test_monte_carlo_is_reproducible_whatever_the_workers():
    exp = Experiment(dof=2, window=0.05, dt=1e-4, noise_y=1e-5, noise_u=1e-3)
    one = monte_carlo(exp, runs=10, seed=5, n_workers=1, progress=False)
    two = monte_carlo(exp, runs=10, seed=5, n_workers=2, progress=False)
    np.testing.assert_array_equal(one.theta, two.theta)
    # run i depends on (seed, i) only: a longer run repeats the first ten
    more = monte_carlo(exp, runs=13, seed=5, n_workers=2, progress=False)
    np.testing.assert_array_equal(more.theta[:10], one.theta)
    other = monte_carlo(exp, runs=10, seed=6, n_workers=1, progress=False)
    assert not np.array_equal(other.theta, one.theta)
    # the JIT-compiled estimator gives the same numbers as CasADi's VM
    from msd_casadi.toolchain import c_compiler

    if c_compiler() is not None:
        jit = monte_carlo(replace(exp, backend="jit"), runs=3, seed=5, n_workers=1, progress=False)
        np.testing.assert_array_equal(jit.theta, one.theta[:3])
    assert (
        run_seed(5, 3).generate_state(2).tolist()
        == np.random.SeedSequence(5).spawn(4)[3].generate_state(2).tolist()
    )


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        yield cluster


@pytest.mark.slow
def test_monte_carlo_on_a_dask_local_cluster_matches_the_local_run(dask_cluster, capsys):
    import distributed

    exp = Experiment(dof=2, window=0.05, dt=1e-4, noise_y=1e-5, theta_spread=0.01)
    local = monte_carlo(exp, runs=8, seed=2, n_workers=1, progress=True)
    assert "8/8 runs" in capsys.readouterr().err
    with distributed.Client(dask_cluster) as client:
        by_client = monte_carlo(exp, runs=8, seed=2, scheduler=client, progress=False)
    by_address = monte_carlo(
        exp, runs=8, seed=2, scheduler=dask_cluster.scheduler_address, progress=False
    )
    np.testing.assert_array_equal(by_client.theta, local.theta)
    np.testing.assert_array_equal(by_address.theta, local.theta)
    np.testing.assert_array_equal(by_client.truths, local.truths)
    assert by_client.n_workers == 2 and np.all(np.abs(local.truths / exp.true_theta() - 1) < 0.1)


@pytest.mark.slow
def test_cli_sensitivity_on_a_dask_cluster(dask_cluster, tmp_path, capsys):
    args = [
        "sensitivity",
        "--dof",
        "2",
        "--window",
        "0.05",
        "--noise-y",
        "1e-6",
        "--runs",
        "6",
        "--seed",
        "4",
        "--out",
        str(tmp_path),
    ]
    assert main(args + ["--scheduler", dask_cluster.scheduler_address]) == 0
    on_dask = json.loads((tmp_path / "sensitivity.json").read_text())["mc_std"]
    assert main(args + ["--workers", "1"]) == 0
    assert json.loads((tmp_path / "sensitivity.json").read_text())["mc_std"] == on_dask
    assert "on 2 workers" in capsys.readouterr().out


def test_monte_carlo_bad_input(monkeypatch):
    exp = Experiment(dof=2, window=0.05, noise_y=1e-5)
    for kw, msg in (
        (dict(runs=0), "runs"),
        (dict(runs=2.5), "runs"),
        (dict(runs=2, seed=-1), "seed"),
        (dict(runs=2, n_workers=0), "n_workers"),
    ):
        with pytest.raises(InputError, match=msg):
            monte_carlo(exp, progress=False, **kw)
    with pytest.raises(InputError, match="Experiment"):
        monte_carlo({"noise_y": 1e-5}, runs=2)
    for bad, msg in (
        (dict(noise_y=-1.0), "noise_y"),
        (dict(window=1e-4), "shorter"),
        (dict(extra_integrations=-1), "extra_integrations"),
        (dict(quadrature="rk4"), "quadrature"),
    ):
        with pytest.raises(InputError, match=msg):
            monte_carlo(Experiment(dof=2, window=0.05).replace(**bad), runs=2)
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)
    with pytest.raises(InputError, match="dask"):
        monte_carlo(exp, runs=2, scheduler="tcp://127.0.0.1:1", progress=False)


def test_unmodelled_spring_bias_and_its_first_order_prediction(bench_sens):
    rows = unmodelled_spring(BENCH, [1.0, 10.0])
    for r in rows:
        th, fo = r["theta"], r["theta_first_order"]
        truth = BENCH.true_theta()
        # the bias grows with k_extra and the Jacobian predicts it to first order
        # (measured 7.3e-4 at 1 N/m, 7.1e-3 at 10 N/m: 7x the worst)
        assert np.max(np.abs(fo - th) / np.abs(th - truth).max()) < 0.05
    # the bias is linear in k_extra (measured ratio 9.93 for 10x the spring), the
    # residual quadratic (measured 100.006)
    bias_ratio = max(rows[1]["rel_bias"].values()) / max(rows[0]["rel_bias"].values())
    assert abs(bias_ratio - 10.0) < 0.5
    assert abs(rows[1]["residual"] / rows[0]["residual"] - 100.0) < 1.0


def test_cli_sensitivity_prints_table_and_writes_figure(tmp_path, capsys):
    rc = main(
        [
            "sensitivity",
            "--dof",
            "2",
            "--window",
            "0.05",
            "--noise-y",
            "1e-6",
            "--runs",
            "6",
            "--workers",
            "1",
            "--param",
            "k2",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    out = capsys.readouterr()
    assert "pred. std" in out.out and "MC std" in out.out and "CRLB std" in out.out
    assert "k3 [N/m]" in out.out and "6/6 runs" in out.err
    assert (tmp_path / "sensitivity.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "sensitivity.json").read_text())
    assert len(summary["predicted_std"]) == 7 and summary["runs"] == 6


def test_cli_sensitivity_tables(tmp_path, capsys):
    rc = main(
        [
            "sensitivity",
            "--dof",
            "4",
            "--window",
            "0.05",
            "--noise-y",
            "1e-6",
            "--runs",
            "0",
            "--tables",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    for head in (
        "| dt [s] |",
        "| window [s] |",
        "| extra integrations nu |",
        "| ADC step q [m]",
        "| unmodelled k 2-4",
    ):
        assert head in text
    tables = json.loads((tmp_path / "sensitivity.json").read_text())["tables"]
    assert set(tables) == {
        "dt",
        "window",
        "extra_integrations",
        "quantization",
        "unmodelled_spring",
    }


def test_cli_sensitivity_on_a_data_file(tmp_path, capsys):
    csv = tmp_path / "data.csv"
    assert main(["simulate", "--dof", "2", "--out", str(csv), "--duration", "0.05"]) == 0
    rc = main(["sensitivity", str(csv), "--noise-y", "1e-6", "--runs", "0", "--out", str(tmp_path)])
    assert rc == 0
    text = capsys.readouterr().out
    line = [ln for ln in text.splitlines() if ln.startswith("m1 [kg]")][0]
    assert " - " in line  # no Monte Carlo column without runs


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--dof", "2", "data.csv"], "either"),
        (["--dof", "2", "--window", "0.05", "--param", "q9"], "--param"),
        (["--dof", "2", "--out", "/nonexistent/dir"], "does not exist"),
        (["--dof", "2", "--window", "1e-4"], "shorter"),
        (["missing.csv"], "no such file"),
    ],
)
def test_cli_sensitivity_bad_input(argv, msg, capsys, tmp_path):
    argv = [a if a != "data.csv" else str(tmp_path / "data.csv") for a in argv]
    rc = main(
        ["sensitivity", "--noise-y", "1e-5", "--runs", "0", *argv]
        + ([] if "--out" in argv else ["--out", str(tmp_path)])
    )
    assert rc == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0]


def test_predictions_for_other_estimator_settings_are_their_own(bench_sens):
    """The Jacobian cache is keyed by every estimator setting: the plain
    estimator's prediction linearises the plain estimator, and the default's
    prediction asked afterwards is still the default's own."""
    plain_exp = BENCH.replace(noise_y=1e-5, settings="plain")
    plain = predict(plain_exp)
    default = predict(replace(BENCH, noise_y=1e-5))
    # (cached, or recomputed if other tests pushed it out of the 4-entry cache:
    # the same numbers either way)
    np.testing.assert_array_equal(default.sensitivity.Jy, bench_sens.Jy)
    # Its linearisation point is the plain estimator's own noise-free estimate
    # over the window, to the bit (the same Functions: see the first test) ...
    t, y, u = plain_exp.clean_record()
    est = msd.AlgebraicEstimator(window=BENCH.window, settings="plain").fit(t, y, u)
    np.testing.assert_array_equal(plain.theta, est.windows_[0].theta)
    # ... and its Jacobians are the ones computed from scratch, without any
    # cache, to the bit: the same deterministic evaluation of the same graph
    # on the same record (measured: identical)
    fresh = window_sensitivity(plain_exp.regressors(), t, y, u, T=BENCH.window)
    np.testing.assert_array_equal(plain.sensitivity.Jy, fresh.Jy)
    np.testing.assert_array_equal(plain.std, fresh.std(noise_y=1e-5))
    # The plain estimator is the noisier one at 0.5 s.  benchmarks/README.md
    # (defaults study, sigma = 1e-5 m, T = 0.5 s, RMS over 10 noise seeds)
    # measured plain / default = 4.0e-4 / 2.7e-4 (m), 9.3e-3 / 4.3e-3 (c),
    # 4.2e-4 / 2.8e-4 (k): 1.48, 2.16, 1.50; the prediction gives 1.74, 1.43,
    # 1.12 (worst parameter of each kind).  Each README figure is an RMS of 10
    # realisations, relative standard error 1 / sqrt(20) = 22 %, so their ratio
    # is known to ~30 % (less: the seeds are shared); a factor 2 between
    # prediction and measurement (ln 2 = 2.2 standard errors of the log-ratio)
    # is allowed.  (Reusing the default's Jacobians would give 1.0: 0.46 of the
    # measured ratio on the dampers, a failure.)
    measured = {"m": 4.0e-4 / 2.7e-4, "c": 9.3e-3 / 4.3e-3, "k": 4.2e-4 / 2.8e-4}
    for key, sl in (("m", slice(0, 6)), ("c", slice(6, 12)), ("k", slice(12, 19))):
        ratio = np.max(plain.rel_std[sl]) / np.max(default.rel_std[sl])
        assert 0.5 < ratio / measured[key] < 2.0, (key, ratio, measured[key])
