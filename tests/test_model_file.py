"""Model files and the elements that are nonlinear in the motion (issue 15, item 3).

Truth here is independent of the package: scipy's ODE solver for the Duffing
and friction records, scipy's least squares for an output-error fit of the
cubic spring, the published reference values of the measured EMPS records.
"""

from __future__ import annotations

import json
import pathlib
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import odeint, solve_ivp
from scipy.optimize import least_squares

import msd_casadi as msd
from msd_casadi import InputError
from msd_casadi.analysis import OutputErrorModel, error_bars, window_jacobians, window_sensitivity
from msd_casadi.cli import main
from msd_casadi.codegen import generate
from msd_casadi.model import GROUND, Element, Topology, load_model
from msd_casadi.plant import simulate_nonlinear

DATA = pathlib.Path(__file__).parent / "data"
EMPS_FORCE_PER_VOLT = 35.15065188248547  # tests/data/README.md
#: Published reference values of EMPS (tests/data/README.md): m, Fv, Fc, offset.
EMPS_PUBLISHED = {"m1": 95.1, "c1": 203.5, "fc1": 20.4, "fo1": -3.2}

EMPS_MODEL = {
    "carriages": 1,
    "elements": [
        {"name": "m1", "kind": "mass", "at": 1},
        {"name": "c1", "kind": "damper", "between": [1, 0]},
        {"name": "fc1", "kind": "coulomb", "between": [1, 0]},
        {"name": "fo1", "kind": "offset", "at": 1},
    ],
    "forces": [1],
}


def _emps(name):
    d = np.genfromtxt(DATA / name, delimiter=",", names=True)
    t = np.arange(d["t"].size) * 1e-3  # the logger's stamps, on their grid
    return t, d["qm"][:, None], EMPS_FORCE_PER_VOLT * d["vir"][:, None]


def _duffing_force(seed):
    """The Duffing records' force, N: four sines of random phases."""
    freqs = np.array([1.3, 3.1, 5.9, 9.7])
    ph = np.random.default_rng(seed).uniform(0, 2 * np.pi, 4)
    return lambda s: 30.0 * np.sum(np.sin(2 * np.pi * freqs * s + ph))


def _duffing_record(theta, dt=1e-3, duration=2.0, seed=0):
    """m x'' + c x' + k x + q x^3 = u by scipy's DOP853 (tight tolerances)."""
    m, c, k, q = theta
    force = _duffing_force(seed)

    def rhs(s, z):
        return [z[1], (force(s) - c * z[1] - k * z[0] - q * z[0] ** 3) / m]

    t = np.arange(0.0, duration + dt / 2, dt)
    sol = solve_ivp(rhs, (0, t[-1]), [0.02, 0.0], t_eval=t, method="DOP853", rtol=1e-12,
                    atol=1e-14)  # fmt: skip
    return t, sol.y[0][:, None], np.array([force(s) for s in t])[:, None]


DUFFING = Topology(
    1,
    elements=[
        Element("damper", 0, GROUND),
        Element("spring", 0, GROUND),
        Element("cubic_spring", 0, GROUND),
    ],
).build()
DUFFING_THETA = np.array([2.0, 1.5, 800.0, 2.0e5])  # the cubic force is ~25 % at the peaks


# -- the file ------------------------------------------------------------------------
def test_a_model_file_builds_the_model_it_describes(tmp_path):
    doc = {
        "carriages": 2,
        "elements": [
            {"name": "m1", "kind": "mass", "at": 1, "value": 1.5},
            {"name": "m2", "kind": "mass", "at": 2},
            {"name": "c1", "kind": "damper", "between": [1, 0]},
            {"name": "k1", "kind": "spring", "between": [1, 0]},
            {"name": "k2", "kind": "spring", "between": [1, 2]},
            {"name": "q1", "kind": "cubic_spring", "between": [1, 2]},
            {"name": "fc1", "kind": "coulomb", "between": [2, 0]},
            {"name": "fo1", "kind": "offset", "at": 2},
        ],
        "forces": [2],
        "known": {"k1": 300.0},
    }
    path = tmp_path / "m.json"
    path.write_text(json.dumps(doc))
    model = load_model(path)
    assert model.names == ["m2", "c1", "k2", "q1", "fc1", "fo1"]
    assert model.B.ravel().tolist() == [0.0, 1.0]
    theta = [2.0, 0.5, 100.0, 7.0, 3.0, -1.0]
    M, C, K = model.matrices(theta)
    assert M.tolist() == [[1.5, 0.0], [0.0, 2.0]]
    assert K.tolist() == [[400.0, -100.0], [-100.0, 100.0]]  # the known k1 is in it
    N = np.array(__import__("casadi").Function("N", [model.theta], [model.N])(theta))
    # q1 pulls carriage 1 by -q (x1 - x2)^3 and pushes 2; fc1 and fo1 act on carriage 2
    assert N.tolist() == [[7.0, 0.0, 0.0], [-7.0, 3.0, -1.0]]
    w = np.array(model.signals([0.3, 0.1], [0.3, 0.2])).ravel()
    assert w == pytest.approx([0.2**3, -1.0, 1.0], rel=1e-15)  # carriage 2 moved back
    assert model.identifiability_message() is None


@pytest.mark.parametrize(
    "change, message",
    [
        ({"carriages": 0}, "'carriages' must be an integer >= 1"),
        ({"unknown": 1}, "unknown key"),
        ({"elements": [{"kind": "mass", "at": 3}]}, "carriage 3 does not exist"),
        ({"elements": [{"kind": "gear", "at": 1}]}, "kind 'gear' is not one of"),
        ({"elements": [{"kind": "damper", "between": [1, 0]}]}, "carriage\\(s\\) 1 have no mass"),
        ({"elements": [{"kind": "mass", "at": 1}, {"kind": "mass", "at": 1}]}, "a mass already"),
        (
            {"elements": [{"kind": "mass", "at": 1}, {"kind": "offset", "between": [1, 0]}]},
            "an offset takes 'at'|a offset takes 'at'",
        ),
        (
            {
                "elements": [
                    {"kind": "mass", "at": 1},
                    {"name": "k1", "kind": "damper", "between": [1, 0]},
                ]
            },  # fmt: skip
            "must start with 'c'",
        ),
        (
            {"elements": [{"name": "m1", "kind": "mass", "at": 1}], "known": {"m2": 1.0}},
            "'known' names m2, which no element has",
        ),
        (
            {"elements": [{"name": "m1", "kind": "mass", "at": 1}], "known": {"m1": "heavy"}},
            "not a finite number",
        ),
        ({"elements": [{"kind": "mass", "at": 1}], "forces": [2]}, "carriage 2 does not exist"),
        ({"elements": [{"kind": "mass", "at": 1, "value": -1.0}]}, "a mass must be > 0"),
    ],
)
def test_a_bad_model_file_names_the_problem(change, message):
    doc = {"carriages": 1, "elements": [{"kind": "mass", "at": 1}], **change}
    with pytest.raises(InputError, match=message):
        load_model(doc)


def test_a_file_that_is_not_json_is_refused_with_its_line(tmp_path):
    path = tmp_path / "m.json"
    path.write_text('{"carriages": 1,\n "elements": [}\n')
    with pytest.raises(InputError, match="not JSON .* line 2"):
        load_model(path)


# -- the cubic spring ---------------------------------------------------------------
def test_a_duffing_oscillator_is_identified_exactly_from_noise_free_positions():
    t, y, u = _duffing_record(DUFFING_THETA)
    est = msd.AlgebraicEstimator(model=DUFFING).fit(t, y, u)
    # the identity is exact: the error is the quadrature's at 1 kHz (the linear
    # chain shows the same order at this sampling)
    assert est.status_ == "ok"
    assert np.abs(est.theta_ / DUFFING_THETA - 1).max() < 1e-5


def test_the_cubic_spring_agrees_with_an_independent_output_error_least_squares_fit():
    """Noisy Duffing positions: the algebraic estimate against scipy's
    least-squares output-error fit (solve_ivp inside), within the predicted spread."""
    sigma = 2e-5  # m, about 0.1 % of the motion
    t, y0, u = _duffing_record(DUFFING_THETA, duration=2.0, seed=3)
    y = y0 + np.random.default_rng(7).standard_normal(y0.shape) * sigma
    est = msd.AlgebraicEstimator(model=DUFFING).fit(t, y, u)
    bars = error_bars(est, t, y, u)

    force = _duffing_force(seed=3)

    def simulate(p):  # the output-error model: scipy's LSODA, the force as applied
        m, c, k, q, x0, v0 = p

        def rhs(z, s):
            return [z[1], (force(s) - c * z[1] - k * z[0] - q * z[0] ** 3) / m]

        return odeint(rhs, [x0, v0], t, rtol=1e-10, atol=1e-13)[:, 0]

    start = np.concatenate([est.theta_, [y[0, 0], 0.0]])
    scale = np.concatenate([DUFFING_THETA, [0.02, 0.1]])
    fit = least_squares(lambda p: simulate(p * scale) - y[:, 0], start / scale, x_scale=1.0,
                        xtol=1e-10, ftol=1e-12)  # fmt: skip
    theta_ls = fit.x[:4] * scale[:4]
    # both near the truth and near each other, in units of the algebraic
    # estimate's predicted std (the output-error fit is the more accurate one)
    assert np.all(np.abs(est.theta_ - DUFFING_THETA) < 4 * bars.std)
    assert np.all(np.abs(est.theta_ - theta_ls) < 4 * bars.std)
    assert np.abs(theta_ls / DUFFING_THETA - 1)[3] < 0.01  # q to 1 %


def test_streaming_equals_batch_bit_for_bit_with_nonlinear_elements():
    model = load_model(EMPS_MODEL)
    t, y, u = _emps("emps_estimation.csv")
    k = 10_000
    est = msd.AlgebraicEstimator(model=model, window=4.0).fit(t[:k], y[:k], u[:k])
    stream = msd.AlgebraicEstimator(model=model, dt=1e-3, window=4.0)
    for i in range(k):
        last = stream.update(y[i], u[i])
    assert np.isfinite(last.theta).all()
    assert np.array_equal(last.theta, est.history_["theta"][-1])


def test_error_bars_follow_the_cubic_signal_to_the_positions():
    t, y, u = _duffing_record(DUFFING_THETA, duration=0.5)
    reg = msd.AlgebraicEstimator(model=DUFFING).regressors
    _, Jy, Ju = window_jacobians(reg, y, u, 1e-3, 0.5)
    sens = window_sensitivity(reg, t, y, u, T=0.5)  # one MX graph, signals inside
    assert np.abs(Jy - sens.Jy).max() <= 1e-9 * np.abs(sens.Jy).max()
    assert Ju.shape == sens.Ju.shape
    # and against a central difference of the estimate at one sample
    from msd_casadi.analysis import window_estimate_function

    fn = window_estimate_function(reg, t.size)
    k, e = 250, 1e-8

    def theta_at(dy):
        y2 = y.copy()
        y2[k, 0] += dy
        return np.array(fn(y2.T, u.T, 1e-3 / 0.5, 0.5)[0]).ravel()

    fd = (theta_at(e) - theta_at(-e)) / (2 * e)
    assert fd == pytest.approx(Jy[:, k, 0], rel=1e-4)


def test_the_runge_kutta_simulator_matches_scipy_on_a_duffing_record():
    t, _, u = _duffing_record(DUFFING_THETA, duration=1.0)
    m, c, k, q = DUFFING_THETA

    def rhs(s, z):  # the same force record, linear between samples
        f = np.interp(s, t, u[:, 0])
        return [z[1], (f - c * z[1] - k * z[0] - q * z[0] ** 3) / m]

    ref = solve_ivp(rhs, (0, t[-1]), [0.02, 0.0], t_eval=t, method="DOP853", rtol=1e-12,
                    atol=1e-14, max_step=1e-3).y[0]  # fmt: skip
    errors = [
        np.abs(
            simulate_nonlinear(DUFFING, DUFFING_THETA, t, u, [0.02, 0.0], substeps=s)[:, 0] - ref
        ).max()
        for s in (4, 8)
    ]
    # fourth order: halving the step divides the error by about 16 (measured
    # 2.2e-9 and 1.3e-10 m of a 0.24 m motion)
    assert errors[1] < 1e-9 * np.ptp(ref) * 10
    assert 10 < errors[0] / errors[1] < 24


# -- Coulomb friction and offset: measured data -----------------------------------
@pytest.mark.parametrize("record", ["emps_estimation.csv", "emps_validation.csv"])
def test_emps_with_coulomb_friction_and_offset_meets_the_published_values(record):
    t, y, u = _emps(record)
    model = load_model(EMPS_MODEL)
    est = msd.AlgebraicEstimator(model=model).fit(t, y, u)
    theta = dict(zip(model.names, est.theta_))
    # the published values come from another estimator and model (inverse-model
    # least squares on filtered, differentiated, decimated data): within 5 %,
    # the offset within 0.5 N (measured here: 0.5-1.6 %, 1.2-2.6 %, 1.2-3.2 %,
    # 0.03 N)
    for name in ("m1", "c1", "fc1"):
        assert theta[name] == pytest.approx(EMPS_PUBLISHED[name], rel=0.05), name
    assert abs(theta["fo1"] - EMPS_PUBLISHED["fo1"]) < 0.5
    linear = msd.AlgebraicEstimator(model=load_model({**EMPS_MODEL,
                                    "elements": EMPS_MODEL["elements"][:2]}))  # fmt: skip
    linear.fit(t, y, u)
    # without the friction the viscous term absorbs it (about twice the
    # published value) and the fit error is far larger
    assert linear.theta_[1] > 1.5 * EMPS_PUBLISHED["c1"]
    assert est.verdict_.residual_ratio < linear.verdict_.residual_ratio / 10


def test_identify_with_a_model_file_on_emps(tmp_path, capsys):
    model = tmp_path / "emps.json"
    model.write_text(json.dumps(EMPS_MODEL))
    out = tmp_path / "r.json"
    cols = f"t=t,y1=qm,u1=vir*{EMPS_FORCE_PER_VOLT!r}"
    code = main(["identify", str(DATA / "emps_estimation.csv"), "--model", str(model),
                 "--columns", cols, "--out", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert "1-carriage model with coulomb, offset (4 parameters)" in text
    assert "fc1 [N]" in text and "fo1 [N]" in text
    doc = json.loads(out.read_text())
    assert doc["parameters"]["fc"][0] == pytest.approx(20.4, rel=0.05)
    assert doc["model"]["content"] == EMPS_MODEL and len(doc["model"]["sha256"]) == 64
    assert all(s > 0 for s in doc["std"]["fc"])
    # a rigid axis in closed loop: the open-loop simulation drifts, and the
    # encoder's noise is far below what the model misses: not adequate, exit 4
    assert code == 4 and doc["status"] == "mismatch"


def test_identify_refuses_what_a_model_file_does_not_fit(tmp_path, capsys):
    model = tmp_path / "emps.json"
    model.write_text(json.dumps(EMPS_MODEL))
    data = tmp_path / "d.csv"
    assert main(["simulate", "--dof", "2", "--out", str(data), "--duration", "0.1", "-q"]) == 0
    assert main(["identify", str(data), "--model", str(model)]) == 2
    assert "2 position and 2 force columns, but the model" in capsys.readouterr().err
    cols = f"t=t,y1=qm,u1=vir*{EMPS_FORCE_PER_VOLT!r}"
    emps = str(DATA / "emps_estimation.csv")
    assert main(["identify", emps, "--model", str(model), "--columns", cols, "--refine"]) == 2
    assert "--refine" in capsys.readouterr().err


def test_the_output_error_model_covers_linear_models_only_and_says_so():
    model = load_model(EMPS_MODEL)
    t = np.arange(100) * 1e-3
    with pytest.raises(InputError, match="nonlinear elements \\(fc1, fo1\\)"):
        OutputErrorModel(model, t, np.zeros((100, 1)))


# -- the generated C --------------------------------------------------------------
NONLINEAR_2DOF = {
    "carriages": 2,
    "elements": [
        {"name": "m1", "kind": "mass", "at": 1},
        {"name": "m2", "kind": "mass", "at": 2},
        {"name": "c1", "kind": "damper", "between": [1, 0]},
        {"name": "k1", "kind": "spring", "between": [1, 0]},
        {"name": "k2", "kind": "spring", "between": [1, 2]},
        {"name": "q1", "kind": "cubic_spring", "between": [1, 2]},
        {"name": "fc1", "kind": "coulomb", "between": [2, 0]},
        {"name": "fo1", "kind": "offset", "at": 1},
    ],
    "forces": [1, 2],
}


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["double", "float"])
def test_generated_c_with_nonlinear_elements_replays_python(tmp_path, precision):
    """The signals are a kernel of the module (y_prev in its state): double C
    replays Python bit for bit; float within its tolerance."""
    from _tools import require_tools
    from test_codegen import cmake_build, replay_summary

    from msd_casadi.codegen import write_vectors

    model = load_model(NONLINEAR_2DOF)
    theta = np.array([1.0, 1.5, 0.8, 900.0, 400.0, 3e5, 2.0, -1.5])
    t = np.arange(20001) * 1e-4
    u = np.column_stack([msd.multisine(t, 1, seed=s, f_max=20)[:, 0] * 20 for s in (4, 5)])
    X = simulate_nonlinear(model, theta, t, u, [0.0, 0.0, 0.0, 0.0], substeps=2)
    y = X[:, :2]
    vec = tmp_path / "nl.txt"
    # 1 s windows: rcond 0.06 and 0.12 at their ends, beyond the float
    # module's readiness floor 0.048 (0.25 s windows stay below it in float)
    write_vectors(vec, t, y, u, model=model, window=1.0)
    mod = generate(model, str(tmp_path / "mod_nl"), precision=precision)
    assert mod.sizes["N_SIGNALS"] == 3 and mod.sizes["N_CHAIN_INPUTS"] == 5
    require_tools("cmake", "gcc", packages="cmake gcc")
    b = cmake_build(tmp_path / "build", Path(mod.directory), cc="gcc", vectors=(vec,))
    s = replay_summary(b.check("replay"))
    assert s["compared"] > (15_000 if precision == "double" else 1_000)
    if precision == "double":
        assert s["mismatches"] == 0 and s["max_rel_err"] <= 1e-12  # measured: 0
    else:  # float is ready later (its readiness floor): statuses differ until then
        # where both report, float within the 1 % an OK promises (measured:
        # 10,001 compared, 6.4e-4)
        assert s["max_rel_err"] < 1e-2
    b.check("fuzz")
