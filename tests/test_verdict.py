"""Verdicts on fitted records (issue 16, items 2 and 6; DESIGN.md section 6).

``ok`` must be a promise: matched noisy records are ``ok``, and an outlier,
Rayleigh damping fitted by a chain of dampers to ground, and a cubic spring
with a 5 % share of its force (both simulated by scipy, not by the package)
are ``mismatch``.  Records that cannot give an estimate say why with the
right reason code.  The full calibration (200 matched records, 40 mismatch
records) is ``benchmarks/verdict_study.py``; its figures are in
benchmarks/README.md.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import math
import pathlib

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi.cli import main
from msd_casadi.identification import RESIDUAL_RATIO_LIMIT, data_noise
from msd_casadi.status import EXIT_CODES, Reason, Status


def _study():
    path = pathlib.Path(__file__).parents[1] / "benchmarks" / "verdict_study.py"
    spec = importlib.util.spec_from_file_location("verdict_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def study():
    return _study()


def _fit(t, y, u, window=0.5, **kw):
    return msd.AlgebraicEstimator(window=window, **kw).fit(t, y, u)


# -- the noise level the record shows ------------------------------------------------
def test_data_noise_recovers_white_noise_on_a_smooth_signal():
    rng = np.random.default_rng(3)
    t = np.arange(50_000) * 1e-4
    clean = np.column_stack([np.sin(2 * np.pi * 5 * t), 1e-2 * np.cos(2 * np.pi * 15 * t)])
    sigma = np.array([1e-3, 1e-6])
    x = clean + sigma * rng.standard_normal(clean.shape)
    # the MAD of 5e4 samples: relative std about 1.1 / sqrt(5e4) = 0.5 %, so 3 %
    # is 6 std; the signal's third difference is (2 pi 15 1e-4)^3 1e-2 = 8e-9,
    # below 1 % of the second column's noise
    np.testing.assert_allclose(data_noise(x), sigma, rtol=0.03)


def test_data_noise_is_not_moved_by_outliers_and_sees_quantisation():
    rng = np.random.default_rng(4)
    x = 1e-4 * rng.standard_normal((20_000, 1))
    x[::1000] += 1.0  # 20 outliers of 1e4 std
    assert data_noise(x)[0] == pytest.approx(1e-4, rel=0.03)
    # a slow ramp quantised to 1e-6: most third differences are exactly 0
    q = np.round(np.linspace(0, 1e-4, 5000) / 1e-6)[:, None] * 1e-6
    assert data_noise(q)[0] == pytest.approx(1e-6 / math.sqrt(12), rel=1e-9)


def test_noise_records_fed_in_pieces_are_the_one_draw():
    """The verdict's noise-only run of a window feeds its noise in pieces (memory: issue
    11, item 5) that must be exactly the one draw of positions and then forces it replaced,
    and leave the generator where that draw left it (the next run's noise)."""
    from msd_casadi.identification._estimator import _one_draw

    N, n, m = 10_007, 3, 2
    ref = np.random.default_rng(7)
    Y, U, after = ref.standard_normal((N, n)), ref.standard_normal((N, m)), ref.random(4)
    rng = np.random.default_rng(7)
    pieces = list(_one_draw(rng, N, n, m, piece=1000))
    assert [a for a, _, _ in pieces] == list(range(0, N, 1000))
    np.testing.assert_array_equal(np.vstack([p[1] for p in pieces]), Y)
    np.testing.assert_array_equal(np.vstack([p[2] for p in pieces]), U)
    np.testing.assert_array_equal(rng.random(4), after)


# -- ok is a promise -----------------------------------------------------------------
def test_matched_noisy_records_are_ok_and_their_residual_is_the_noise(study):
    """Twelve matched records of three cases: all ok, and the residual ratio
    near 1 (the 200-record study measured 0.64-1.14; the bound 0.5-1.5 leaves
    room for these seeds, and the limit of the verdict is 2)."""
    ratios = []
    for label, (kw, window) in list(study.MATCHED.items())[:3]:
        for seed in range(100, 104):
            rec = study.matched_record(kw, seed)
            est = _fit(rec.t, rec.y, rec.u, window)
            assert est.status_ is Status.OK, (label, seed, est.verdict_.reasons)
            ratios.append(est.verdict_.residual_ratio)
    assert 0.5 < min(ratios) and max(ratios) < 1.5, ratios
    assert max(ratios) < RESIDUAL_RATIO_LIMIT


def test_noise_free_benchmark_is_ok():
    rec = msd.benchmark_record(duration=1.0)
    est = _fit(rec.t, rec.y, rec.u)
    assert est.status_ is Status.OK and est.verdict_.reasons == ()


# -- mismatch ------------------------------------------------------------------------
def test_an_outlier_sample_is_named(study):
    rec = msd.benchmark_record(duration=1.0, noise_y=study.SIGMA, seed=5)
    y = rec.y.copy()
    y[4321, 2] += 20 * study.SIGMA
    est = _fit(rec.t, y, rec.u)
    v = est.verdict_
    assert v.status is Status.MISMATCH and Reason.OUTLIER in v.reason_codes
    text = v.reasons[v.reason_codes.index(Reason.OUTLIER)]
    assert text.startswith(f"y3 at t = {rec.t[4321]:.6g} s"), text


@pytest.mark.parametrize("dt", [1e-4, 1e-3])
def test_an_impact_and_a_force_step_are_not_outliers(dt):
    """An impact hammer (a two-sample pulse of 200 N) kinks the position and a
    force step bends it; neither is a wrong sample.  At 1 kHz the kink is 37x
    the noise in one sample, beyond the third-difference bound; the pattern
    test (a kink explains at most 2/3 of the second differences) keeps it."""
    model, theta = msd.chain(6), msd.plant.benchmark_theta(6)
    t = np.arange(int(round(2 / dt)) + 1) * dt
    u = 0.5 * np.sin(2 * np.pi * np.outer(t, [1, 2, 3, 5, 7, 11]))
    u[(t > 0.3) & (t < 0.3 + 2 * dt), 2] += 200.0
    u[t > 0.8, 4] += 1.0
    rec = msd.simulate(model, theta, t, u, noise_y=1e-6, seed=1)
    v = _fit(rec.t, rec.y, rec.u).verdict_
    assert v.status is Status.OK, v.reasons
    y = rec.y.copy()
    y[1234, 1] += 20e-6  # the same record with one wrong sample of 20 noise std
    v = _fit(rec.t, y, rec.u).verdict_
    assert v.reason_codes == (Reason.OUTLIER,) and v.reasons[0].startswith(
        f"y2 at t = {t[1234]:.6g} s"
    )


def test_rayleigh_damping_is_not_a_chain_of_dampers(study):
    t, y, u = study.rayleigh_record(seed=1)
    v = _fit(t, y, u).verdict_
    # measured ratio 283-520 over 10 seeds
    assert v.status is Status.MISMATCH and v.reason_codes == (Reason.RESIDUAL,)
    assert v.residual_ratio > 50


def test_a_cubic_spring_with_a_5_percent_share_is_flagged(study):
    t, y, u = study.cubic_record(seed=1)
    v = _fit(t, y, u).verdict_
    assert v.status is Status.MISMATCH and Reason.RESIDUAL in v.reason_codes
    assert v.residual_ratio > RESIDUAL_RATIO_LIMIT


# -- implausible ---------------------------------------------------------------------
@pytest.mark.parametrize("dt", [0.04, 0.05])
def test_coarse_sampling_is_implausible(dt):
    rec = msd.benchmark_record(duration=2.0, dt=dt, seed=1)
    v = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u).verdict_
    assert v.status is Status.IMPLAUSIBLE
    assert Reason.NON_PHYSICAL in v.reason_codes and Reason.BEYOND_BANDWIDTH in v.reason_codes


def test_a_ten_row_noisy_record_is_implausible():
    rec = msd.benchmark_record(duration=0.001, noise_y=1e-4, seed=1)
    v = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u).verdict_
    assert v.status is Status.IMPLAUSIBLE and Reason.NON_PHYSICAL in v.reason_codes


# -- not_ready and its reason codes ----------------------------------------------------
@pytest.fixture(scope="module")
def rec():
    return msd.benchmark_record(duration=0.5, noise_y=1e-5, seed=2)


def test_zero_forces_are_no_input_even_though_the_matrix_is_well_conditioned(rec):
    est = _fit(rec.t, rec.y, 0 * rec.u)
    assert est.status_ is Status.NOT_READY and est.verdict_.reason_codes == (Reason.NO_INPUT,)
    assert np.isnan(est.theta_).all()  # no numbers without an estimate


def test_constant_positions_are_no_motion(rec):
    est = _fit(rec.t, 0 * rec.y + 0.1, rec.u)
    assert est.verdict_.reason_codes == (Reason.NO_MOTION,)


@pytest.mark.parametrize(
    "kw, words",
    [(dict(window=1e100), "time scale"), (dict(filter_rate=1e9), "Nyquist")],
)
def test_settings_beyond_the_record_are_numerical(rec, kw, words):
    kw.setdefault("window", None)
    est = _fit(rec.t, rec.y, rec.u, **kw)
    assert est.verdict_.reason_codes == (Reason.NUMERICAL,)
    assert words in est.verdict_.reasons[0]


def test_one_sine_in_steady_state_is_insufficient_excitation():
    """The exact periodic response to one sine on every carriage: each
    carriage's equation gives two real equations (in phase, in quadrature),
    12 for the 19 parameters of the 6-DOF chain."""
    model, theta = msd.chain(6), msd.plant.benchmark_theta(6)
    M, C, K = (np.asarray(a, dtype=float) for a in model.matrices(theta))
    w, t = 2 * np.pi * 3.0, np.arange(5001) * 1e-4
    X = np.linalg.solve(K - w**2 * M + 1j * w * C, np.ones(6))
    y = np.real(X[None, :] * np.exp(1j * w * t)[:, None])
    u = np.repeat(np.cos(w * t)[:, None], 6, axis=1)
    est = _fit(t, y, u, window=None)
    assert est.verdict_.reason_codes == (Reason.INSUFFICIENT_EXCITATION,)
    assert "rcond" in est.verdict_.reasons[0]


# -- the command line and the JSON ------------------------------------------------------
def _cli(args):
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main(args)
    return rc, err.getvalue().strip().splitlines()


def test_cli_exit_4_writes_the_json_with_reasons(study, tmp_path):
    rec = msd.benchmark_record(duration=1.0, noise_y=study.SIGMA, seed=5)
    y = rec.y.copy()
    y[4321, 2] += 50 * study.SIGMA
    data = tmp_path / "outlier.csv"
    msd.write_csv(data, rec.t, y, rec.u)
    rc, err = _cli(["identify", str(data), "--window", "0.5", "--out", str(tmp_path / "o.json")])
    assert rc == EXIT_CODES["mismatch"] == 4
    assert len(err) == 1 and "mismatch (outlier)" in err[0]
    doc = json.loads((tmp_path / "o.json").read_text())
    assert doc["status"] == "mismatch" and doc["reason_codes"] == ["outlier"]
    assert doc["reasons"][0].startswith("y3 at t = ")
    assert doc["parameters"]["m"][0] == pytest.approx(rec.theta[0], rel=1e-3)


def test_cli_exit_3_names_the_reason_code(rec, tmp_path):
    data = tmp_path / "free.csv"
    msd.write_csv(data, rec.t, rec.y, 0 * rec.u)
    rc, err = _cli(["identify", str(data), "--out", str(tmp_path / "o.json")])
    assert rc == EXIT_CODES["not_ready"] == 3
    assert len(err) == 1 and "not_ready (no_input)" in err[0]
    assert not (tmp_path / "o.json").exists()


def test_ok_json_has_empty_reasons_and_the_noise(rec, tmp_path):
    data = tmp_path / "ok.csv"
    msd.write_csv(data, rec.t, rec.y, rec.u)
    rc, err = _cli(["identify", str(data), "--out", str(tmp_path / "o.json")])
    doc = json.loads((tmp_path / "o.json").read_text())
    assert rc == 0 and err == []
    assert doc["status"] == "ok" and doc["reasons"] == [] and doc["reason_codes"] == []
    # the CSV keeps enough digits that the noise it shows is the simulated 1e-5 m
    np.testing.assert_allclose(doc["noise"]["y"], 1e-5, rtol=0.1)
    assert 0.5 < doc["residual_ratio"] < 1.5


# -- measured data -------------------------------------------------------------------------
EMPS = pathlib.Path(__file__).parent / "data" / "emps_estimation.csv"


def test_measured_emps_without_coulomb_friction_is_a_mismatch():
    """EMPS (tests/data/README.md): a rigid axis with viscous and Coulomb
    friction and a force offset.  Fitted as a mass and a viscous damper only,
    the mass is still close to the benchmark's published 95.1 kg (measured
    94.71 kg), but the model cannot explain the record and the verdict says
    so; positions and forces are resampled to the mean step (the logger's
    stamps jitter by up to 3.2e-5 of it)."""
    d = np.genfromtxt(EMPS, delimiter=",", names=True)
    t = d["t"][0] + np.mean(np.diff(d["t"])) * np.arange(d["t"].size)
    y = np.interp(t, d["t"], d["qm"])[:, None]
    u = 35.15065188248547 * np.interp(t, d["t"], d["vir"])[:, None]  # gtau * vir, N
    model = msd.model.Topology(
        n=1, elements=[msd.model.Element("damper", 0, msd.model.GROUND, name="c1")]
    ).build()
    est = msd.AlgebraicEstimator(model=model).fit(t, y, u)
    v = est.verdict_
    assert est.theta_[0] == pytest.approx(95.1, rel=0.02)
    assert v.status is Status.MISMATCH and v.reason_codes == (Reason.RESIDUAL,)
    assert v.residual_ratio > 1e3  # measured 5.4e5: Coulomb friction is 20 N


def test_parallel_springs_are_unidentifiable_and_named():
    """Two springs from carriage 1 to ground: their columns coincide for every
    record, so no excitation helps (the message comes from the model)."""
    E, G = msd.model.Element, msd.model.GROUND
    model = msd.model.Topology(
        n=1,
        elements=[
            E("damper", 0, G, name="c1"),
            E("spring", 0, G, name="k1"),
            E("spring", 0, G, name="k2"),
        ],
    ).build()
    rec = msd.simulate(
        model,
        [1.0, 2.0, 300.0, 400.0],
        np.arange(5001) * 1e-4,
        np.sin(2 * np.pi * 7 * np.arange(5001) * 1e-4)[:, None],
    )
    est = msd.AlgebraicEstimator(model=model).fit(rec.t, rec.y, rec.u)
    assert est.status_ is Status.NOT_READY
    assert est.verdict_.reason_codes == (Reason.UNIDENTIFIABLE,)
    assert est.verdict_.reasons[0] == (
        "k1 and k2 act in parallel on carriage 1: only k1 + k2 can be identified"
    )
