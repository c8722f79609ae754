"""Velocity and acceleration sensors, and mixes with positions (issue 12).

Truth is the exact modal solution of the linear system (eigen-decomposition
of the state matrix for the free part, the complex frequency response for
the sines of the force), independent of the package's simulator.
"""

from __future__ import annotations

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi import InputError


def exact_response(model, theta, t, freqs, amps, phases, z0):
    """Positions, velocities and accelerations of ``M x'' + C x' + K x = B u``
    for ``u_j = sum_k amps[j, k] sin(2 pi freqs[j, k] t + phases[j, k])`` from
    the state ``z0 = [x(0), x'(0)]``: the steady state of each sine from the
    complex frequency response plus the free response ``V e^(Lambda t) V^-1``
    that matches the initial state."""
    A, B, _, _ = model.state_space(theta)
    n = model.n
    lam, V = np.linalg.eig(A)
    Vinv = np.linalg.inv(V)
    zp = np.zeros((t.size, 2 * n), dtype=complex)  # steady state, e^(i w t) form
    dzp = np.zeros_like(zp)
    for j in range(freqs.shape[0]):
        for k in range(freqs.shape[1]):
            w = 2 * np.pi * freqs[j, k]
            # sin(w t + p) = Im(e^(i (w t + p))): response Im(Z e^(i w t))
            Z = (
                np.linalg.solve(1j * w * np.eye(2 * n) - A, B[:, j])
                * amps[j, k]
                * np.exp(1j * phases[j, k])
            )
            e = np.exp(1j * w * t)[:, None]
            zp += Z[None, :] * e
            dzp += 1j * w * Z[None, :] * e
    zp, dzp = zp.imag, dzp.imag
    c = Vinv @ (z0 - zp[0])
    zh = (V[None, :, :] * (np.exp(np.outer(t, lam))[:, None, :] * c[None, None, :])).sum(axis=2)
    dzh = (V[None, :, :] * (lam * np.exp(np.outer(t, lam)) * c)[:, None, :]).sum(axis=2)
    z, dz = (zp + zh).real, (dzp + dzh).real
    return z[:, :n], z[:, n:], dz[:, n:]


def forces(t, freqs, amps, phases):
    return np.stack(
        [np.sum(amps[j] * np.sin(2 * np.pi * np.outer(t, freqs[j]) + phases[j]), axis=1)
         for j in range(freqs.shape[0])],
        axis=1,
    )  # fmt: skip


def excitation(n, seed, f_max=20.0):
    rng = np.random.default_rng(seed)
    freqs = np.exp(rng.uniform(np.log(0.5), np.log(f_max), (n, 5)))
    return freqs, np.ones((n, 5)), rng.uniform(0, 2 * np.pi, (n, 5))


@pytest.fixture(scope="module")
def benchmark6():
    """The 6-DOF benchmark, 1 s at 10 kHz, from a random initial state."""
    model, theta = msd.chain(6), msd.BENCHMARK_THETA
    t = np.arange(10001) * 1e-4
    ex = excitation(6, seed=11)
    z0 = np.random.default_rng(5).standard_normal(12) * np.r_[1e-3 * np.ones(6), 1e-2 * np.ones(6)]
    x, v, a = exact_response(model, theta, t, *ex, z0)
    return model, theta, t, {"y": x, "v": v, "a": a}, forces(t, *ex)


def test_the_exact_response_satisfies_the_equations_of_motion(benchmark6):
    model, theta, t, sig, u = benchmark6
    M, C, K = model.matrices(theta)
    res = sig["a"] @ M.T + sig["v"] @ C.T + sig["y"] @ K.T - u @ model.B.T
    assert np.abs(res).max() < 1e-9 * np.abs(u).max()
    # and its derivatives are each other's: central differences, O(h^2)
    h = t[1] - t[0]
    dv = (sig["y"][2:] - sig["y"][:-2]) / (2 * h)
    assert np.abs(dv - sig["v"][1:-1]).max() < 1e-5 * np.abs(sig["v"]).max()


@pytest.mark.parametrize("kinds", ["aaaaaa", "vvvvvv", "yyyaaa", "yyyvvv", "avyavy"])
def test_noise_free_benchmark_from_any_sensors_is_exact(benchmark6, kinds):
    """Issue 12's target: within 1e-5 relative from accelerations only, from
    velocities only and from y1-y3 + a4-a6 (and other mixes)."""
    model, theta, t, sig, u = benchmark6
    meas = np.column_stack([sig[k][:, i] for i, k in enumerate(kinds)])
    est = msd.AlgebraicEstimator(model=model.with_sensors(kinds)).fit(t, meas, u)
    assert est.status_ == "ok"
    # measured: 9e-11 (positions) to 1.1e-9 (the mixes, of higher order)
    assert np.abs(est.theta_ / theta - 1).max() < 1e-5


def test_sensors_need_the_exponential_modulation_and_positions_for_nonlinear_elements():
    model = msd.chain(2).with_sensors("ya")
    with pytest.raises(InputError, match="exponential modulation"):
        msd.AlgebraicEstimator(model=model, settings="plain").regressors  # noqa: B018
    duffing = msd.load_model(
        {"carriages": 1, "elements": [{"kind": "mass", "at": 1},
                                      {"kind": "cubic_spring", "between": [1, 0]}]}
    )  # fmt: skip
    with pytest.raises(InputError, match="need positions on every carriage"):
        duffing.with_sensors("a")
    with pytest.raises(InputError, match="'x' is not y"):
        msd.chain(2).with_sensors("yx")
    with pytest.raises(InputError, match="3 sensor kinds for 2 carriages"):
        msd.chain(2).with_sensors("yya")


def test_streaming_equals_batch_with_accelerometers(benchmark6):
    model, theta, t, sig, u = benchmark6
    m = model.with_sensors("aaaaaa")
    k = 2000
    est = msd.AlgebraicEstimator(model=m, window=0.1).fit(t[:k], sig["a"][:k], u[:k])
    stream = msd.AlgebraicEstimator(model=m, dt=1e-4, window=0.1)
    for i in range(k):
        last = stream.update(sig["a"][i], u[i])
    assert np.isfinite(last.theta).all()
    assert np.array_equal(last.theta, est.history_["theta"][-1])


@pytest.mark.parametrize("kinds", ["vv", "aa", "ya"])
def test_the_output_error_model_measures_what_the_sensors_measure(kinds):
    """The CRLB's outputs and sensitivities for velocity and acceleration
    sensors: against the exact response (to the first-order hold's O(h^2)
    on the sines) and against finite differences."""
    from msd_casadi.analysis import OutputErrorModel

    model, theta = msd.chain(2), msd.random_chain_theta(2, 3)
    t = np.arange(2001) * 1e-4
    ex = excitation(2, seed=11)
    z0 = np.array([1e-3, -1e-3, 1e-2, 0.0])
    x, v, a = exact_response(model, theta, t, *ex, z0)
    sig = {"y": x, "v": v, "a": a}
    meas = np.column_stack([sig[k][:, i] for i, k in enumerate(kinds)])
    oe = OutputErrorModel(model.with_sensors(kinds), t, forces(t, *ex))
    y, S = oe.sensitivities(theta, z0)
    # the force linear between samples against the exact sines: measured 2.1e-6
    assert np.abs(y - meas).max() < 1e-5 * np.abs(meas).max()
    for w, step in ((0, 1e-6 * theta[0]), (4, 1e-6 * theta[4]), (model.n_params + 1, 1e-7)):
        th2, z2 = theta.copy(), z0.copy()
        if w < model.n_params:
            th2[w] += step
        else:
            z2[w - model.n_params] += step
        fd = (oe.outputs(th2, z2) - oe.outputs(theta, z0)) / step
        assert np.abs(fd - S[:, :, w]).max() < 1e-4 * np.abs(S[:, :, w]).max()  # measured 2e-6
    b = msd.crlb(model.with_sensors(kinds), theta, t, oe.u, z0, noise_y=1e-3)
    assert np.all(np.isfinite(b["std"])) and np.all(b["std"] > 0)


def test_an_accelerometer_bias_is_removed_exactly(benchmark6):
    """Upper-case kinds: a constant offset per channel, removed by one more
    derivative (issue 12, item 4)."""
    model, theta, t, sig, u = benchmark6
    rms = np.sqrt(np.mean(sig["a"] ** 2))
    bias = np.array([0.05, -0.02, 0.1, 0.0, 0.03, -0.07]) * rms
    biased = sig["a"] + bias
    plain = msd.AlgebraicEstimator(model=model.with_sensors("aaaaaa")).fit(t, biased, u)
    # ignored, a 5 % bias moves the estimate by a factor (measured 4.6) and
    # the verdict says the model does not fit
    assert np.abs(plain.theta_ / theta - 1).max() > 0.5 and plain.status_ == "mismatch"
    est = msd.AlgebraicEstimator(model=model.with_sensors("AAAAAA")).fit(t, biased, u)
    assert est.status_ == "ok" and np.abs(est.theta_ / theta - 1).max() < 1e-5  # measured 9e-10
    mixed = np.column_stack([sig["y"][:, :3] + 1e-4, biased[:, 3:]])  # offsets on positions too
    est = msd.AlgebraicEstimator(model=model.with_sensors("YYYAAA")).fit(t, mixed, u)
    assert est.status_ == "ok" and np.abs(est.theta_ / theta - 1).max() < 1e-5


def test_the_simulator_records_what_the_sensors_measure(benchmark6):
    """benchmark_record(sensors=...) against the exact modal solution of the
    same plant (the package's simulator: exact sampled positions, first-order
    hold of the smooth force on a grid 8 times finer)."""
    rec = msd.benchmark_record(duration=0.2, sensors="yva" * 2)
    model = msd.chain(6)
    M, C, K = model.matrices(rec.theta)
    acc = np.linalg.solve(M, (rec.u_applied @ model.B.T - rec.v @ C.T - rec.x @ K.T).T).T
    # the accelerations satisfy the equations of motion with the recorded states
    assert np.allclose(rec.y[:, 2], acc[:, 2], rtol=0, atol=1e-12 * np.abs(acc).max())
    assert np.array_equal(rec.y[:, 0], rec.x[:, 0]) and np.array_equal(rec.y[:, 1], rec.v[:, 1])
    # velocities are the positions' derivative (central differences, O(h^2))
    h = rec.dt
    dv = (rec.x[2:] - rec.x[:-2]) / (2 * h)
    assert np.abs(dv - rec.v[1:-1]).max() < 1e-4 * np.abs(rec.v).max()
    est = msd.AlgebraicEstimator(model=model.with_sensors("yva" * 2)).fit(rec.t, rec.y, rec.u)
    assert np.abs(est.theta_ / rec.theta - 1).max() < 1e-5


def test_sensitivity_prediction_with_accelerometers_matches_a_monte_carlo():
    """The first-order std of the estimate from accelerations (Experiment with
    a sensed model) against 40 noisy runs."""
    from msd_casadi.analysis import monte_carlo, predict

    model = msd.chain(2).with_sensors("aa")
    exp = msd.Experiment(dof=2, window=0.3, model=model, noise_y=0.05)
    pred = predict(exp)
    mc = monte_carlo(exp, runs=40, seed=3, n_workers=1, progress=False)
    ratio = mc.std / pred.std
    # 40 runs: the std of a std estimate is about 11 %; 0.6-1.5 is 4 of them
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio


def test_an_unmeasured_carriage_is_refused_by_name_and_refine_fits_the_others():
    """Issue 12, item 3: a carriage without a sensor (``-``).  The algebraic
    identity needs every carriage's motion; the message names the carriage,
    the rows its motion enters and its parameters.  The output-error
    refinement on the measured channels identifies the chain (forces on every
    carriage): from 10 % off, noise-free, to the truth."""
    theta = msd.random_chain_theta(3, 2)
    model = msd.chain(3).with_sensors("y-a")
    with pytest.raises(InputError) as info:
        msd.AlgebraicEstimator(model=model)
    text = str(info.value)
    assert "carriage 2 has no sensor" in text and "m2, c2, k2, k3" in text and "refine" in text
    rec = msd.benchmark_record(duration=1.0, n=3, theta=theta, oversample=1, sensors="yva")
    y = rec.y[:, [0, 2]]  # carriage 2's column dropped
    res = msd.refine(model, rec.t, y, rec.u, theta * 1.1)
    assert res.converged and np.abs(res.theta / theta - 1).max() < 1e-8
    with pytest.raises(InputError, match="expected \\(10001, 2\\)"):
        msd.refine(model, rec.t, rec.y, rec.u, theta)


@pytest.mark.slow
@pytest.mark.parametrize("kinds", ["aaaaaa", "yyyaaa"])
def test_generated_c_from_accelerometers_replays_python_bit_for_bit(tmp_path, kinds):
    """The kinds are fixed at generation (the model's sensors): the module
    takes the measured vector; double C replays Python to the bit."""
    from pathlib import Path

    from _tools import require_tools
    from test_codegen import cmake_build, replay_summary

    from msd_casadi.codegen import generate, write_vectors

    model = msd.chain(6).with_sensors(kinds)
    rec = msd.benchmark_record(duration=1.0, sensors=kinds)
    vec = tmp_path / "vec.txt"
    write_vectors(vec, rec.t, rec.y, rec.u, model=model, window=0.25)
    mod = generate(model, str(tmp_path / "mod"))
    require_tools("cmake", "gcc", packages="cmake gcc")
    b = cmake_build(tmp_path / "build", Path(mod.directory), cc="gcc", vectors=(vec,))
    s = replay_summary(b.check("replay"))
    assert s["mismatches"] == 0 and s["compared"] > 9000 and s["max_rel_err"] <= 1e-12
    b.check("fuzz")


def test_the_command_line_reads_and_writes_sensor_columns(tmp_path, capsys):
    """Issue 12, item 2: simulate --sensors writes y<i>/v<i>/a<i> columns with
    noise per kind; identify infers the kinds from the header, validates
    what the sensors see, and --sensors declares a bias (upper case)."""
    import json

    from msd_casadi.cli import main

    data = tmp_path / "s.csv"
    assert main(["simulate", "--dof", "3", "--sensors", "yva", "--noise-y", "1e-6",
                 "--noise-v", "1e-5", "--noise-a", "1e-3", "--out", str(data),
                 "--duration", "0.5", "-q"]) == 0  # fmt: skip
    header = data.read_text().splitlines()[0]
    assert header == "t,y1,v2,a3,u1,u2,u3"
    params = json.loads((tmp_path / "s.params.json").read_text())
    assert params["sensors"] == "yva" and params["noise_a"] == 1e-3
    out = tmp_path / "r.json"
    code = main(["identify", str(data), "--out", str(out), "--truth",
                 str(tmp_path / "s.params.json")])  # fmt: skip
    text = capsys.readouterr().out
    assert code == 0 and "3-DOF chain, sensors yva" in text and "a3 " in text
    doc = json.loads(out.read_text())
    assert doc["status"] == "ok" and min(doc["validation"]["fit_percent"]) > 99
    # noise of 1e-3 m/s^2 on a3 (and its peers): the std says how far the truth is
    theta = np.concatenate([doc["parameters"][k] for k in "mck"])
    truth = np.concatenate([params["parameters"][k] for k in "mck"])
    std = np.concatenate([doc["std"][k] for k in "mck"])
    assert np.all(np.abs(theta - truth) < 5 * std)
    # the kinds overridden: a bias on the accelerometer is removed exactly
    assert main(["identify", str(data), "--sensors", "yvA", "-q"]) == 0
    # a carriage without a column: one line naming it
    cols = "t=t,y1=y1,a3=a3,u1=u1,u2=u2,u3=u3"
    assert main(["identify", str(data), "--columns", cols]) == 2
    assert "carriage 2 has no sensor" in capsys.readouterr().err


def test_codegen_fixes_the_sensors_in_the_module(tmp_path, capsys):
    from msd_casadi.cli import main

    assert main(["codegen", "--dof", "2", "--sensors", "ya", "--out", str(tmp_path / "m")]) == 0
    config = (tmp_path / "m" / "msd_config.h").read_text()
    assert '#define MSD_SENSORS "ya"' in config
    assert "2-DOF chain, sensors ya estimator" in capsys.readouterr().out
    assert main(["codegen", "--out", str(tmp_path / "n")]) == 2
    assert "--dof N (the chain) or --model FILE" in capsys.readouterr().err


def test_the_anti_alias_table_predicts_the_filters_bias():
    """A first-order low-pass on the accelerations: the bias grows as f_c
    comes down (the filter's delay, read as damping; measured 0.47 %, 2.1 %,
    6.1 % on the dampers at 4, 2, 1 kHz), and the first-order prediction (the
    estimate's Jacobian applied to the filter's change) agrees where the
    change is small (measured within 0.5 %)."""
    from msd_casadi.analysis import anti_alias_table

    exp = msd.Experiment(dof=2, window=0.3, model=msd.chain(2).with_sensors("aa"))
    rows = anti_alias_table(exp, [4000.0, 2000.0, 1000.0])
    c = [r["rel_bias"]["c"] for r in rows]
    assert c[0] < c[1] < c[2]
    assert c[1] / c[0] > 2.0 and c[2] / c[1] > 2.0  # at least like 1/f_c
    for r in rows[:2]:
        assert r["first_order"]["c"] == pytest.approx(r["rel_bias"]["c"], rel=0.1)
