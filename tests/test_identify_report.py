"""Error bars, modes and validation of ``identify`` (issue 15, items 4 and 5).

Modes against independent eigenvalues (the analytic oscillator, the roots of
det(M s^2 + C s + K) for a 2-DOF chain), the adjoint Jacobians against the MX
reverse sweeps, the coverage of the error bars on seeded records, fit % on
noise-free data, and ``adequate``: matched records pass, Rayleigh damping, a
cubic spring and EMPS (Coulomb friction) do not.
"""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi.analysis import (
    FIT_RATIO_LIMIT,
    error_bars,
    fit_percent,
    model_frf,
    modes,
    validate,
    window_jacobians,
    window_sensitivity,
)
from msd_casadi.cli import main
from msd_casadi.plant import random_chain_theta
from msd_casadi.report import REPORT_FIGURES

ROOT = pathlib.Path(__file__).parents[1]
EMPS = ROOT / "tests" / "data" / "emps_estimation.csv"
EMPS_FORCE_PER_VOLT = 35.15065188248547  # tests/data/README.md


def _load(name):
    path = ROOT / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# -- modes ---------------------------------------------------------------------------
def test_modes_of_an_oscillator_are_the_analytic_ones():
    m, c, k = 2.5, 0.7, 400.0
    (md,) = modes(msd.chain(1), [m, c, k])
    wn = math.sqrt(k / m)
    zeta = c / (2 * math.sqrt(k * m))
    # closed forms against an eigen-solver: round-off only
    assert md.frequency == pytest.approx(wn / (2 * math.pi), rel=1e-12)
    assert md.damping_ratio == pytest.approx(zeta, rel=1e-10)
    assert md.damped_frequency == pytest.approx(wn * math.sqrt(1 - zeta**2) / (2 * math.pi), 1e-12)


def test_modes_of_a_two_dof_chain_are_the_roots_of_the_characteristic_polynomial():
    theta = random_chain_theta(2, seed=4)  # m1 m2 c1 c2 k1 k2 k3
    m1, m2, c1, c2, k1, k2, k3 = theta
    # det([[m1 s^2 + c1 s + k1 + k2, -k2], [-k2, m2 s^2 + c2 s + k2 + k3]]), by hand
    a = np.array([m1, c1, k1 + k2])
    b = np.array([m2, c2, k2 + k3])
    poly = np.polysub(np.polymul(a, b), [k2**2])
    roots = np.roots(poly)
    roots = roots[roots.imag > 0]
    roots = roots[np.argsort(np.abs(roots))]
    got = modes(msd.chain(2), theta)
    assert len(got) == 2
    for md, r in zip(got, roots):
        assert md.frequency == pytest.approx(abs(r) / (2 * math.pi), rel=1e-9)
        assert md.damping_ratio == pytest.approx(-r.real / abs(r), rel=1e-8)


def test_mode_std_is_the_first_order_propagation():
    """The eigenvalue derivative formula against central differences of
    numpy's eigenvalues (step 1e-6 relative: truncation ~1e-12, round-off
    ~1e-10 of the derivative), through an arbitrary covariance."""
    model, theta = msd.chain(2), random_chain_theta(2, seed=7)
    rng = np.random.default_rng(0)
    G = rng.standard_normal((7, 7)) * 1e-3 * theta
    cov = G @ G.T

    def fz(th):
        A = model.state_space(th)[0]
        lam = np.linalg.eigvals(A)
        lam = lam[lam.imag > 0]
        lam = lam[np.argsort(np.abs(lam))]
        return np.concatenate([np.abs(lam) / (2 * math.pi), -lam.real / np.abs(lam)])

    D = np.empty((4, 7))
    for j in range(7):
        d = np.zeros(7)
        d[j] = 1e-6 * theta[j]
        D[:, j] = (fz(theta + d) - fz(theta - d)) / (2 * d[j])
    want = np.sqrt(np.diag(D @ cov @ D.T))
    got = modes(model, theta, cov)
    std = [md.std_frequency for md in got] + [md.std_damping_ratio for md in got]
    np.testing.assert_allclose(std, want, rtol=1e-5)


# -- error bars ----------------------------------------------------------------------
def test_adjoint_jacobians_equal_the_reverse_sweeps():
    rec = msd.benchmark_record(
        duration=0.1, n=2, noise_y=1e-5, seed=2, theta=random_chain_theta(2, 2)
    )
    est = msd.AlgebraicEstimator(window=0.1).fit(rec.t, rec.y, rec.u)
    ref = window_sensitivity(est.regressors, rec.t, rec.y, rec.u, T=0.1)
    theta, Jy, Ju = window_jacobians(est.regressors, rec.y, rec.u, est.dt, 0.1)
    np.testing.assert_array_equal(theta, ref.theta)
    # the same operations in another order: agreement to round-off
    np.testing.assert_allclose(Jy, ref.Jy, rtol=1e-9, atol=1e-12 * np.abs(ref.Jy).max())
    np.testing.assert_allclose(Ju, ref.Ju, rtol=1e-9, atol=1e-12 * np.abs(ref.Ju).max())


def test_error_bars_are_taken_at_the_reported_window():
    rec = msd.benchmark_record(
        duration=0.25, n=2, noise_y=1e-5, seed=3, theta=random_chain_theta(2, 3)
    )
    est = msd.AlgebraicEstimator(window=0.1).fit(rec.t, rec.y, rec.u)
    bars = error_bars(est, rec.t, rec.y, rec.u)
    w = [w for w in est.windows_ if np.array_equal(w.theta, est.theta_)][-1]
    assert (bars.t_start, bars.basis) == (pytest.approx(w.t_start), "window")
    a = int(round(bars.t_start / est.dt))
    theta, _, _ = window_jacobians(
        est.regressors, rec.y[a : a + bars.samples], rec.u[a : a + bars.samples], est.dt, 0.1
    )
    np.testing.assert_allclose(theta, est.theta_, rtol=1e-12)  # the same estimate
    small = error_bars(est, rec.t, rec.y, rec.u, max_samples=500)
    assert small.basis == "representative" and small.samples == 500


def test_error_bars_cover_the_truth():
    """8 seeds of a 2-DOF chain, 56 parameters: 95.4 % within 2 std for exact
    Gaussian error bars; the binomial std of the share is 2.8 %, so >= 85 % is
    3.6 std below.  The rms of z (1 for exact bars) has std 1/sqrt(112) = 0.095
    here: 0.7-1.3 is 3 std.  The full study is benchmarks/coverage_study.py."""
    study = _load("coverage_study")
    kw, window = next(iter(study.CASES.values()))
    share, z, _ = study.coverage(kw, window, range(8))
    assert share >= 0.85, z
    assert 0.7 < math.sqrt(np.mean(z**2)) < 1.3, z


# -- validation ----------------------------------------------------------------------
def test_fit_percent_is_the_nrmse_form():
    y = np.column_stack([np.sin(np.linspace(0, 20, 2000)), np.cos(np.linspace(0, 7, 2000))])
    np.testing.assert_allclose(fit_percent(y, y), [100, 100])
    np.testing.assert_allclose(fit_percent(y, np.broadcast_to(y.mean(0), y.shape)), [0, 0])
    np.testing.assert_allclose(fit_percent(y, y + 0.1 * (y - y.mean(0))), [90, 90])


def test_noise_free_records_fit_to_100_percent():
    rec = msd.benchmark_record(duration=1.0, n=3, seed=5, theta=random_chain_theta(3, 5))
    model = msd.chain(3)
    v = validate(model, rec.theta, rec.t, rec.y, rec.u)
    # the plant is driven by the smooth multisine, the validation takes the force
    # linear between samples: a relative error up to (2 pi 20 Hz 1e-4 s)^2 / 12 = 1.3e-5
    # at the top line (measured 1.0e-6), so the fit is 100 % to 1e-3 %
    assert v.fit.min() > 100 - 1e-3 and v.adequate
    est = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u)
    v = validate(model, est.theta_, rec.t, rec.y, rec.u)
    # the estimate's own error (relative 1e-7 on this record) adds less than that
    assert v.fit.min() > 100 - 1e-3 and v.adequate


def test_the_model_frf_is_the_measured_h1_of_a_single_input_record():
    """One force on a 1-DOF oscillator, broadband force: H1 matches the model
    where the coherence is high.  15 averages at coherence 0.99 leave a
    random error of sqrt((1 - 0.99) / (2 0.99 15)) = 1.8 % on |H|, and the
    0.4 Hz resolution against the 1 Hz half-power band a bias of a few % at
    the peak: 10 % per point (about 5 std), 3 % for the median."""
    model, theta = msd.chain(1), np.array([1.0, 6.0, 4000.0])  # 10 Hz, zeta 4.7 %
    t = np.arange(200_001) * 1e-4
    u = np.random.default_rng(1).standard_normal((t.size, 1))
    rec = msd.simulate(model, theta, t, u, noise_y=1e-9, seed=1)
    v = validate(model, theta, rec.t, rec.y, rec.u)
    good = (v.coherence[:, 0] > 0.99) & (v.f < 50)
    assert good.sum() > 20
    Hm = model_frf(model, theta, v.f[good])[:, 0, 0]
    np.testing.assert_allclose(np.abs(v.H[good, 0, 0]), np.abs(Hm), rtol=0.1)
    assert v.frf_error[0] < 0.03


@pytest.fixture(scope="module")
def verdict_study():
    return _load("verdict_study")


def test_matched_records_are_adequate(verdict_study):
    """Two matched cases of the verdict study at two noise levels, two seeds
    each: the simulation error is the noise (1.00-1.15 x measured on 20 such
    records), under 1.3 and so well under the limit of 2."""
    for kw, window in list(verdict_study.MATCHED.values())[:2]:
        for seed in (11, 12):
            rec = verdict_study.matched_record(kw, seed)
            est = msd.AlgebraicEstimator(window=window).fit(rec.t, rec.y, rec.u)
            v = validate(est.model, est.theta_, rec.t, rec.y, rec.u)
            assert v.adequate, v.reasons
            assert v.error_ratio.max() < 1.3


@pytest.mark.parametrize("case", ["rayleigh_record", "cubic_record"])
def test_unmodelled_physics_is_not_adequate(verdict_study, case):
    t, y, u = getattr(verdict_study, case)(seed=1)
    est = msd.AlgebraicEstimator(window=0.5).fit(t, y, u)
    v = validate(est.model, est.theta_, t, y, u)
    assert not v.adequate and v.reasons
    assert v.error_ratio.max() > FIT_RATIO_LIMIT


def test_emps_with_coulomb_friction_is_flagged(tmp_path):
    out = tmp_path / "emps.json"
    cols = f"t=t,y1=qm,u1=vir*{EMPS_FORCE_PER_VOLT!r}"
    code = main(["identify", str(EMPS), "--columns", cols, "--out", str(out), "-q"])
    doc = json.loads(out.read_text())
    assert code == 4 and doc["adequate"] is False and "residual" in doc["reason_codes"]
    v = doc["validation"]
    # the linear model misses the friction: far from what the encoder's noise allows
    assert v["fit_percent"][0] < 99 and v["error_over_noise"][0] > 100


# -- the command line ----------------------------------------------------------------
def test_identify_prints_and_writes_std_modes_validation_and_figures(tmp_path, capsys):
    data = tmp_path / "d.csv"
    assert main(["simulate", "--dof", "2", "--out", str(data), "--duration", "0.5",
                 "--noise-y", "1e-5", "--seed", "3", "-q"]) == 0  # fmt: skip
    out, rep = tmp_path / "r.json", tmp_path / "rep"
    code = main(["identify", str(data), "--out", str(out), "--refine", "--report", str(rep)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "std" in text.splitlines()[1] and "refined" in text and "f [Hz]" in text
    doc = json.loads(out.read_text())
    assert doc["status"] == "ok" and doc["adequate"] is True
    assert len(doc["std"]["k"]) == 3 and all(s > 0 for s in doc["std"]["m"])
    assert len(doc["modes"]) == 2 and doc["modes"][0]["std_frequency_hz"] > 0
    assert min(doc["validation"]["fit_percent"]) > 90
    assert doc["refined"]["converged"] and len(doc["refined"]["cov"]) == 7
    truth = json.loads((tmp_path / "d.params.json").read_text())["parameters"]
    theta = np.concatenate([doc["parameters"][k] for k in "mck"])
    std = np.concatenate([doc["std"][k] for k in "mck"])
    # the refinement is at least as accurate as the algebraic estimate here
    ref_std = np.concatenate([doc["refined"]["std"][k] for k in "mck"])
    assert np.all(ref_std <= std * 1.05)
    assert np.all(np.abs(theta - np.concatenate([truth[k] for k in "mck"])) < 5 * std)
    for name in REPORT_FIGURES:
        assert (rep / name).stat().st_size > 10_000
