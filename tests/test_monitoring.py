"""Structural health monitoring: parameter changes in the simulator, the
change detector's calibration, and the 6-DOF target of issue 13 (a 5 % loss
of k3 at t = 25 s, 10 um noise, 0.5 s windows).

Independent truth: scipy's Student t, scipy's ODE solver across a change,
and synthetic Gaussian window sequences for the false-alarm rate.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import integrate, stats

import msd_casadi as msd
from msd_casadi.cli import main
from msd_casadi.errors import InputError
from msd_casadi.monitoring import (
    ChangeDetector,
    DetectorSettings,
    Monitor,
    monitor,
    t_two_sided,
    t_two_sided_inverse,
)
from msd_casadi.plant import Change, parse_change


def test_student_t_tails_and_inverse_match_scipy():
    worst = 0.0
    for nu in (3, 9, 39, 200):
        for x in (0.05, 1.0, 2.5, 8.0, 40.0):
            ref = 2 * stats.t.sf(x, nu)
            worst = max(worst, abs(t_two_sided(x, nu) / ref - 1))
        for p in (0.3, 1e-4, 1e-9, 1e-14):
            worst = max(worst, abs(t_two_sided_inverse(p, nu) / stats.t.isf(p / 2, nu) - 1))
    # measured 5.5e-14: the continued fraction converges to 1e-15 per step
    assert worst < 1e-10
    with pytest.raises(ValueError):
        t_two_sided_inverse(0.0, 5)


def test_a_step_change_keeps_the_state_continuous_and_the_simulation_exact():
    # one carriage, k: 100 -> 80 N/m at t = 0.5 s, unit force; scipy's ODE solver
    # run in two pieces (the state handed over at the change) is the reference
    model = msd.chain(1)
    theta = np.array([1.0, 0.4, 100.0])
    t = np.arange(10_001) * 1e-4
    rec = msd.simulate(
        model,
        theta,
        t,
        lambda tt: np.sin(2 * np.pi * 3 * tt)[:, None],
        x0=[1e-3, 0.0],
        oversample=8,
        changes=[Change("k1", -0.2, at=0.5)],
    )
    assert np.array_equal(rec.theta_t[:5000, 2], np.full(5000, 100.0))
    assert np.allclose(rec.theta_t[5000:, 2], 80.0)

    def rhs(k):
        return lambda tt, s: [s[1], (np.sin(2 * np.pi * 3 * tt) - 0.4 * s[1] - k * s[0]) / 1.0]

    tol = dict(rtol=1e-12, atol=1e-15, method="DOP853")
    a = integrate.solve_ivp(rhs(100.0), (0, 0.5), [1e-3, 0.0], t_eval=t[:5001], **tol)
    b = integrate.solve_ivp(rhs(80.0), (0.5, 1.0), a.y[:, -1], t_eval=t[5000:], **tol)
    ref = np.concatenate([a.y[0], b.y[0, 1:]])
    # the simulator holds the force linear between its internal points (dt / 8):
    # force error (dt/8)^2 / 8 |u''| = 8.7e-9 N, through the static gain 1/k =
    # 0.0125 m/N about 1e-10 m; measured 4.6e-11 m (amplitude 1e-2 m).  A change
    # applied one sample late gives 1.3e-6 m.
    assert np.abs(rec.x[:, 0] - ref).max() < 2e-10


def test_change_specs_parse_and_refuse_with_a_clear_message():
    assert parse_change("k3:-5%@25") == Change("k3", -0.05, 25.0)
    assert parse_change(" c2 : 0.3 @ 10 + 2 ") == Change("c2", 0.3, 10.0, 2.0)
    for bad, what in (("k3-5%@25", "NAME:REL"), ("k3:-100%@1", "zero or negative")):
        with pytest.raises(InputError, match=what):
            parse_change(bad)
    with pytest.raises(InputError, match="no such parameter"):
        msd.benchmark_record(duration=0.01, changes=[Change("k9", 0.1, 0.0)])
    ramp = Change("m1", 0.5, at=1.0, ramp=2.0)
    assert ramp.factor([0.0, 1.0, 2.0, 3.0, 9.0]).tolist() == [1.0, 1.0, 1.25, 1.5, 1.5]


def _gaussian_windows(det, n, rng, shift_at=None, shift=0.0, param=0):
    events = []
    for k in range(n):
        th = 100.0 + rng.standard_normal(len(det.names))
        if shift_at is not None and k >= shift_at:
            th[param] += shift
        ev = det.step(k, k + 1, th)
        if ev:
            events.append((k, ev))
    return events


def test_false_alarms_stay_below_the_setting_on_unchanged_windows():
    # 19 parameters of unit std, iid windows (the detector's null model). At a
    # setting of 720 false alarms per hour of 1 s windows (0.2 per window) the
    # union bound and the two-crossings rule make the measured rate far lower:
    # measured 0.022 per window over 60 runs of 400 windows (the setting 0.2)
    rng = np.random.default_rng(7)
    setting = DetectorSettings(false_alarms_per_hour=720.0, baseline=20, longest=4)
    alarms, tested = 0, 0
    for _ in range(60):
        det = ChangeDetector([f"p{i}" for i in range(19)], window=1.0, settings=setting)
        events = _gaussian_windows(det, 400, rng)
        alarms += len(events)
        tested += 400 - setting.baseline * (1 + len(events))
    rate = alarms / tested
    print(f"false alarms per window {rate:.4f} (setting {det.alpha_window:.3g})")
    assert rate <= det.alpha_window
    # and the threshold is the t quantile the docstring states
    h = stats.t.isf(det.alpha_window / (19 * 4) / 2, setting.baseline - 1)
    assert det.threshold == pytest.approx(h, rel=1e-9)


def test_a_shift_of_one_parameter_is_found_named_and_sized():
    rng = np.random.default_rng(3)
    names = [f"p{i}" for i in range(19)]
    det = ChangeDetector(names, window=0.5)  # default setting: 0.01 per hour
    events = _gaussian_windows(det, 60, rng, shift_at=45, shift=-30.0, param=7)
    assert len(events) == 1
    k, ev = events[0]
    assert k == 46  # the second window beyond the threshold declares it
    assert list(ev.parameters) == ["p7"]
    # size: one window's estimate, (100 - 30 + noise) / mean - 1 = -0.30 +- 0.01 (1 std)
    assert ev.parameters["p7"] == pytest.approx(-0.30, abs=0.04)
    assert ev.t_change == pytest.approx(45.0, abs=1.0)


@pytest.fixture(scope="module")
def k3_loss():
    rec = msd.benchmark_record(
        duration=30.0, noise_y=1e-5, oversample=1, changes=[Change("k3", -0.05, at=25.0)]
    )
    return rec, monitor(rec.t, rec.y, rec.u, window=0.5)


def test_a_5pc_loss_of_k3_is_detected_within_1_5_s_on_k3_alone(k3_loss):
    # issue 13's target: detected within 1.5 s, the right element, size within
    # +-2 percentage points.  Measured: detected at 26.0 s (1.0 s), k3 -5.03 %,
    # change time 25.0 s; |T| 307 against the threshold 7.27
    rec, res = k3_loss
    assert len(res.events) == 1
    ev = res.events[0]
    assert 25.0 < ev.t_detect <= 26.5
    assert list(ev.parameters) == ["k3"]
    assert abs(100 * ev.parameters["k3"] + 5.0) <= 2.0
    assert abs(ev.t_change - 25.0) <= 0.5
    assert all(w["used"] for w in res.windows)
    t, est, sd = res.track("k3")
    before = (t > 20.0) & (t < 25.0)
    # the baseline's window-to-window std of k3: measured 0.17 N/m (1.9e-4 relative)
    assert np.nanmax(sd[before]) < 1e-3 * 900.0
    assert np.isnan(sd[t < 20.0]).all()  # learning the first 40 windows


def test_an_unchanged_record_gives_no_event(k3_loss):
    rec, res = k3_loss
    n = int(round(25.0 / rec.dt))  # the same record before the change
    quiet = monitor(rec.t[: n + 1], rec.y[: n + 1], rec.u[: n + 1], window=0.5)
    assert quiet.events == []
    assert len(quiet.windows) == 50


def test_chunks_give_the_same_simulation_and_the_same_monitoring(k3_loss):
    # a continuous simulation in two chunks that share their boundary sample
    # (x0 = the first chunk's state_end) is the one-piece simulation, and a
    # Monitor fed the two chunks gives monitor()'s windows and events
    rec, res = k3_loss
    model, u = msd.chain(6), (lambda tt: msd.multisine(tt, 6, seed=0))
    x0 = rec.x0
    a = msd.simulate(model, rec.theta, rec.t[:50_001], u, x0=x0)
    b = msd.simulate(model, rec.theta, rec.t[50_000:100_001], u, x0=a.state_end)
    whole = msd.simulate(model, rec.theta, rec.t[:100_001], u, x0=x0)
    # not bit for bit: each chunk takes dt = t[1] - t[0] from its own times (at t = 5 s
    # that differs by ~1e-12 relative); measured 7e-12 m over 5 s against ~1e-3 m of
    # motion; a chunk started from rest instead of state_end is ~1e-3 m off
    np.testing.assert_allclose(np.vstack([a.x, b.x[1:]]), whole.x, rtol=0, atol=1e-10)
    mon = Monitor(0.5)
    k = 200_000  # 20 s: 40 windows
    assert mon.feed(rec.t[: k + 1], rec.y[: k + 1], rec.u[: k + 1]) == []
    events = mon.feed(rec.t[k:], rec.y[k:], rec.u[k:])
    got = mon.result()
    assert [w["parameters"] for w in got.windows] == [w["parameters"] for w in res.windows]
    assert [e.as_dict() for e in events] == [e.as_dict() for e in res.events]


def test_monitor_cli_writes_windows_and_events(tmp_path, capsys):
    data, out, fig = tmp_path / "d.csv", tmp_path / "ev.json", tmp_path / "ev.png"
    code = main(
        [
            "simulate",
            "--dof",
            "2",
            "--out",
            str(data),
            "--duration",
            "12",
            "--noise-y",
            "1e-6",
            "--change",
            "k2:+10%@10",
        ]
    )
    assert code == 0
    params = json.loads((tmp_path / "d.params.json").read_text())
    assert params["changes"] == [{"parameter": "k2", "relative": 0.1, "at": 10.0, "ramp": 0.0}]
    k2 = params["parameters"]["k"][1]
    assert params["parameters_final"]["k"][1] == pytest.approx(1.1 * k2)
    args = ["monitor", str(data), "--window", "0.25", "--baseline", "30"]
    code = main([*args, "--out", str(out), "--plot", str(fig)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert {"windows", "events", "threshold", "names"} <= set(doc)
    assert len(doc["events"]) == 1 and list(doc["events"][0]["parameters"]) == ["k2"]
    assert doc["events"][0]["parameters"]["k2"] == pytest.approx(0.10, abs=0.02)
    assert fig.stat().st_size > 10_000
    assert "event at t =" in capsys.readouterr().out
    # too short for the baseline: exit 2, one line, nothing written
    short = tmp_path / "short.json"
    assert main([*args[:3], "5", "--baseline", "40", "--out", str(short)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--baseline" in err[0] and not short.exists()
    # the same change from a schedule file gives the same record
    sched = tmp_path / "sched.json"
    sched.write_text(json.dumps([{"parameter": "k2", "relative": 0.1, "at": 10}]))
    data2 = tmp_path / "d2.csv"
    base = ["simulate", "--dof", "2", "--duration", "12", "--noise-y", "1e-6"]
    assert main([*base, "--out", str(data2), "--changes", str(sched)]) == 0
    assert data2.read_bytes() == data.read_bytes()
    sched.write_text(json.dumps([{"parameter": "k2", "at": 10}]))
    assert main([*base, "--out", str(tmp_path / "d3.csv"), "--changes", str(sched)]) == 2
    assert "needs parameter, relative and at" in capsys.readouterr().err
    # a bad change spec and an unknown parameter: exit 2, one line
    for spec, what in (("k2+10%", "NAME:REL"), ("k9:1%@1", "no such parameter")):
        code = main(["simulate", "--dof", "2", "--out", str(tmp_path / "x.csv"), "--change", spec])
        assert code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0]
        assert not (tmp_path / "x.csv").exists()


def test_detector_settings_refuse_nonsense():
    for kw in ({"false_alarms_per_hour": 0}, {"baseline": 2}, {"longest": 1.5}):
        with pytest.raises(InputError):
            DetectorSettings(**kw)
    with pytest.raises(InputError, match="window"):
        ChangeDetector(["a"], window=-1.0)
    assert math.isfinite(ChangeDetector(["a"], window=0.5).threshold)


def test_forgetting_follows_a_change_and_is_exact_noise_free():
    # exponential forgetting of the normal equations (issue 13, item 4), T_f = 1 s:
    # noise-free the estimate stays exact (any weighting of exact equations is);
    # after a 5 % loss of k3 at t = 2 s it moves to the new value with a memory of
    # about T_f: measured 62 % of the way 1 s after, 0.17 % off 5 s after
    rec = msd.benchmark_record(duration=8.0, oversample=1, changes=[Change("k3", -0.05, at=2.0)])
    est = msd.AlgebraicEstimator(forgetting=1.0).fit(rec.t, rec.y, rec.u, verdict=False)
    th, t = est.history_["theta"], est.history_["t_theta"]
    at = lambda s: th[np.searchsorted(t, s)]  # noqa: E731
    before, after = rec.theta_t[0], rec.theta_t[-1]
    # measured 4.4e-6 at 1.9 s; the package's noise-free target is 1e-5
    assert np.max(np.abs(at(1.9) / before - 1)) < 1e-5
    k3 = est.model.names.index("k3")
    moved = (before[k3] - at(3.0)[k3]) / (before[k3] - after[k3])
    assert 0.5 < moved < 0.95  # one time constant: most of the way, not all
    assert np.max(np.abs(at(7.0) / after - 1)) < 5e-3  # measured 1.7e-3 (5 T_f)
    # without forgetting the one growing window mixes the two states: 1.5 % off
    grow = msd.AlgebraicEstimator().fit(rec.t, rec.y, rec.u, verdict=False)
    assert abs(grow.theta_[k3] / after[k3] - 1) > 0.01


def test_forgetting_in_double_c_is_python_bit_for_bit(tmp_path, capsys):
    import subprocess

    from msd_casadi.codegen import compile_host, generate, harness_dir

    with pytest.raises(InputError, match="needs filters"):
        msd.EstimatorSettings(forgetting=1.0, filter_rate=0.0)
    st = msd.EstimatorSettings(forgetting=0.5)
    with pytest.raises(InputError, match="float"):
        generate(dof=6, out_dir=str(tmp_path / "f"), settings=st, precision="float")
    assert not (tmp_path / "f").exists()
    code = main(["codegen", "--dof", "2", "--out", str(tmp_path / "f2"), "--forgetting", "1",
                 "--precision", "float"])  # fmt: skip
    assert code == 2 and "float" in capsys.readouterr().err
    # double: the forgetting factor is exp_neg (no libm) inside the accumulate kernel
    mod = generate(dof=6, out_dir=str(tmp_path / "d"), settings=st)
    exe = compile_host(mod, [harness_dir() / "stream.c"], tmp_path / "stream")
    rec = msd.benchmark_record(duration=0.6, noise_y=1e-6, oversample=1)
    script = tmp_path / "s.bin"
    np.column_stack([np.zeros(rec.t.size), rec.y, rec.u]).astype("<f8").tofile(script)
    p = subprocess.run(
        [str(exe), str(script), "0.0001", "0.0", "1"], capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr
    lines = [line.split() for line in p.stdout.splitlines() if not line.startswith("rejected")]
    est = msd.AlgebraicEstimator(dt=1e-4, settings=st)
    compared = 0
    for k, (status, _steps, _samples, _dropped, *theta) in enumerate(lines):
        r = est.update(rec.y[k], rec.u[k])
        assert int(status) == r.status.code
        if theta:
            assert np.array_equal([float.fromhex(v) for v in theta], r.theta)
            compared += 1
    assert compared > 5000  # reported from ~32 ms of the 0.6 s
