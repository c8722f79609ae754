"""method="efficient": refined instrumental variables, window to window.

Truth independent of the code under test: scipy's matrix exponential for the
discretisation, records whose force is exactly linear between samples (so the
method's identity is exact and a noise-free estimate must be exact), the
research prototype of ``benchmarks/efficient_study.py`` (numpy/scipy modal
filters, written separately) and the Cramer-Rao bound.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sl

import msd_casadi as msd
from msd_casadi.codegen import generate
from msd_casadi.errors import InputError
from msd_casadi.identification._efficient import (
    EfficientStage,
    IVFunctions,
    decimation,
    efficient_covariance,
    iv_functions,
    squarings,
)
from msd_casadi.model import model_from_dict

THETA2 = np.array([1.0, 2.0, 0.8, 0.5, 400.0, 300.0, 200.0])


def foh_record(theta, duration, dt, sigma=0.0, seed=0, n=2):
    """A record of the chain driven by a sampled random force, linear between
    samples (what the method assumes, and what ``simulate`` integrates)."""
    rng = np.random.default_rng(7)
    t = np.arange(int(round(duration / dt)) + 1) * dt
    # a smooth random force: a sum of sines with random phases, 0.5-15 Hz
    f = np.linspace(0.5, 15.0, 12)
    ph = rng.uniform(0, 2 * np.pi, (12, n))
    u = np.stack([np.sin(2 * np.pi * f[:, None] * tk + ph).sum(axis=0) for tk in t])
    rec = msd.simulate(msd.chain(n), theta, t, u, x0=np.r_[1e-3 * np.ones(n), np.zeros(n)])
    y = rec.x + sigma * np.random.default_rng(seed).standard_normal(rec.x.shape)
    return t, y, u, rec.x


def unpack(fn: IVFunctions, P):
    out, k = {}, 0
    for name, (r, c) in fn._par_shapes.items():
        out[name] = P[k : k + r * c].reshape(c, r).T
        k += r * c
    return out


@pytest.mark.parametrize("h, D", [(1e-4, 10), (1e-3, 1), (5e-3, 4)])
def test_discretisation_matches_scipy_expm(h, D):
    """e^(A h) and the first-order-hold input matrices against scipy's expm of
    the augmented matrix [[A h, B h, 0], [0, 0, I], [0, 0, 0]], at the sample
    and the block rate; the stiffer cases need squarings."""
    model = msd.chain(2)
    fn = iv_functions(model, D)
    par = unpack(fn, fn.prefilter(THETA2, h, np.zeros(4)))
    A = model.state_space(THETA2)[0]
    n = 2
    Bf = np.vstack([np.zeros((n, n)), np.diag(1 / THETA2[:2])])
    for step, suffix in ((h, "_h"), (D * h, "")):
        X = np.zeros((4 * n, 4 * n))
        X[: 2 * n, : 2 * n] = A * step
        X[: 2 * n, 2 * n : 3 * n] = Bf * step
        X[2 * n : 3 * n, 3 * n :] = np.eye(n)
        E = sl.expm(X)
        Phi, Gam, Lam = E[: 2 * n, : 2 * n], E[: 2 * n, 2 * n : 3 * n], E[: 2 * n, 3 * n :]
        # a few ulps of the largest entry: the series is summed to 2e-20 and
        # each of the (up to 8) doublings adds rounding of order eps
        # the prefilter holds e^(A h) - I (the delta form)
        dPhi = par["dPhi" + suffix]
        assert np.abs(dPhi + np.eye(2 * n) - Phi).max() <= 1e-13 * np.abs(Phi).max()
        assert np.abs(par["L1" + suffix] - Lam).max() <= 1e-13 * np.abs(Lam).max()
        assert np.abs(par["L0" + suffix] - (Gam - Lam)).max() <= 1e-13 * np.abs(Gam).max()


def test_squarings_and_decimation_rules():
    assert squarings(0.5) == 0 and squarings(0.51) == 1 and squarings(8.0) == 4
    assert decimation(5000, 1e-4) == 10  # 1 kHz blocks at 10 kHz
    assert decimation(2000, 1e-4) == 10
    assert decimation(500, 1e-3) == 1  # 1 kHz: full rate
    assert decimation(999, 1e-4) == 9  # the largest divisor within 1 ms
    assert decimation(5000, 1e-4, setting=1) == 1
    with pytest.raises(InputError, match="does not divide"):
        decimation(5000, 1e-4, setting=3)


@pytest.mark.parametrize("D", [1, 4])
def test_noise_free_windows_converge_to_the_truth(D):
    """Noise-free, the force exactly linear between samples: the identity's
    only error is the interpolation of y between samples (or blocks),
    filtered by ``P_hat^-1 P - I``, so it vanishes at the truth and is
    proportional to the prefilter's error.  Each IV step contracts the error
    a thousandfold or more; from the fourth window on the estimate is the
    truth to rounding (1e-11 .. 1e-10 measured from the truth itself)."""
    dt, T = 1e-3, 0.8
    t, y, u, _ = foh_record(THETA2, 6 * T, dt)
    est = msd.AlgebraicEstimator(window=T, method="efficient", decimation=D).fit(t, y, u)
    src = [w.source for w in est.windows_]
    assert src == ["equation-error"] * 2 + ["efficient"] * 4
    err = [np.max(np.abs(w.theta / THETA2 - 1)) for w in est.windows_]
    assert err[2] < 1e-3 * err[1]  # measured 3.4e-4 -> 1.2e-8 (D = 1), 1.9e-7 (D = 4)
    assert max(err[3:]) < 1e-9  # measured 7e-11 .. 4e-10


def test_first_windows_are_the_algebraic_estimates():
    """Cold start: the first window (and the warm-up) report exactly what
    method 'equation-error' reports, so the readiness is unchanged."""
    t, y, u, _ = foh_record(THETA2, 2.5, 1e-3, sigma=1e-5)
    a = msd.AlgebraicEstimator(window=0.5).fit(t, y, u)
    b = msd.AlgebraicEstimator(window=0.5, method="efficient").fit(t, y, u)
    assert a.t_ready_ == b.t_ready_
    for wa, wb in zip(a.windows_[:2], b.windows_[:2], strict=True):
        np.testing.assert_array_equal(wa.theta, wb.theta)
    n_ready = np.argmax(a.history_["status"] == msd.Status.OK.code)
    np.testing.assert_array_equal(a.history_["status"][:n_ready], b.history_["status"][:n_ready])


def test_streaming_equals_batch_bit_for_bit():
    """update() sample by sample and fit() give the same windows and the same
    reported estimate at every sample (the same Functions, blocks or not)."""
    rec = msd.benchmark_record(duration=0.65, dt=1e-4, noise_y=1e-5, noise_seed=3)
    kw = dict(window=0.2, method="efficient")
    fit = msd.AlgebraicEstimator(**kw).fit(rec.t, rec.y, rec.u)
    est = msd.AlgebraicEstimator(dt=rec.dt, **kw)
    theta = np.array([est.update(y, u).theta for y, u in zip(rec.y, rec.u, strict=True)])
    np.testing.assert_array_equal(theta[-1], fit.theta_)
    np.testing.assert_array_equal(theta[::1000], fit.history_["theta"][::1000])
    assert [w.source for w in fit.windows_][2] == "efficient"


def test_matches_the_independent_prototype():
    """At full rate (D = 1) one window's IV step equals the research
    prototype's (``benchmarks/efficient_study.py``: modal filters in
    numpy/scipy, a separate implementation of the same method), window after
    window with the same prefilters and the carried auxiliary state, on a
    noisy benchmark record."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    import efficient_study as es

    T, dt = 0.2, 1e-4
    rec = msd.benchmark_record(duration=4 * T, dt=dt, noise_y=1e-4, noise_seed=5)
    alg = msd.AlgebraicEstimator(window=T).fit(rec.t, rec.y, rec.u)
    W = int(round(T / dt))
    wins = [(rec.y[w * W : (w + 1) * W + 1], rec.u[w * W : (w + 1) * W + 1]) for w in range(4)]
    proto = es.stream([w.theta for w in alg.windows_], wins, dt)
    stage = EfficientStage(msd.chain(6), dt, D=1, W=W)
    for w in range(1, 4):
        y, u = wins[w]
        stage.begin(y[0], u[0], proto[w - 1], continuous=True)
        stage.feed(y[1:], u[1:])
        stage.close()
        if w >= 2:
            # the two differ by rounding only: the modal filters and the series
            # with squarings, each about 1e-13 relative per step, over 2000 steps
            # and a solve of condition 1e5
            np.testing.assert_allclose(stage.theta_iv, proto[w], rtol=1e-7)
    assert stage.steps_taken == 2


@pytest.mark.parametrize("kind", ["y", "a"])
def test_near_the_cramer_rao_bound(kind):
    """20 noise seeds, windows 3-5 of a 2-DOF record, from positions and from
    accelerations: the RMS error of every parameter within the target times
    the CRLB of one window (positions: issue 11's 1.3; accelerations: issue
    12's 1.5), while the equation-error estimate is further from it, and no
    bias beyond what 60 estimates resolve.  From accelerations this chain
    sits at 0.96-1.37 with 80 seeds (k2 the worst; on the 6-DOF benchmark at
    10 kHz 1.12-1.23 with 10): not yet understood, recorded as measured."""
    dt, T = 1e-3, 0.5
    t, _, u, _ = foh_record(THETA2, 5 * T, dt)
    x0 = np.r_[1e-3 * np.ones(2), np.zeros(2)]
    model = msd.chain(2).with_sensors(kind * 2)
    clean = msd.simulate(model, THETA2, t, u, x0=x0).y_clean
    # positions: 2e-5 m; accelerations: 0.5 % of their RMS
    sigma = 2e-5 if kind == "y" else 0.005 * np.sqrt(np.mean(clean**2, axis=0))
    W = int(round(T / dt))
    Z = msd.OutputErrorModel(msd.chain(2), t, u).states(THETA2, x0)
    var = [
        msd.crlb(model, THETA2, t[: W + 1], u[w * W : (w + 1) * W + 1], Z[w * W], noise_y=sigma)[
            "std"
        ]
        ** 2
        for w in (2, 3, 4)
    ]
    bound = np.sqrt(np.mean(var, axis=0))
    err = {"equation-error": [], "efficient": []}
    for seed in range(1, 21):
        y = clean + sigma * np.random.default_rng(seed).standard_normal(clean.shape)
        for meth, e in err.items():
            est = msd.AlgebraicEstimator(model=model, window=T, method=meth)
            est.fit(t, y, u, verdict=False)
            e += [w.theta - THETA2 for w in est.windows_[2:5]]
    ratio = {k: np.sqrt(np.mean(np.square(v), axis=0)) / bound for k, v in err.items()}
    # 60 estimates: the RMS of one parameter has a relative spread of about
    # 9 %, so an efficient estimator's worst of 7 parameters lands near 1.15
    assert ratio["efficient"].max() <= (1.3 if kind == "y" else 1.5), ratio["efficient"]
    assert ratio["efficient"].max() < ratio["equation-error"].max()
    bias = np.abs(np.mean(err["efficient"], axis=0)) / np.std(err["efficient"], axis=0)
    assert bias.max() < 0.6  # 60 estimates resolve about 0.4 std (3 sigma of 1/sqrt(60))


@pytest.mark.parametrize("kind", ["v", "a"])
def test_noise_free_from_velocities_and_accelerations(kind):
    """The same identity with the banks driven by the measured derivative: the
    right-hand side and the instruments are the auxiliary model's velocities
    or accelerations (with the forces' feedthrough), the nuisance still the
    position free responses; noise-free it converges to the truth as from
    positions."""
    dt, T = 1e-3, 0.8
    t, _, u, _ = foh_record(THETA2, 6 * T, dt)
    model = msd.chain(2).with_sensors(kind * 2)
    y = msd.simulate(model, THETA2, t, u, x0=np.r_[1e-3 * np.ones(2), np.zeros(2)]).y_clean
    est = msd.AlgebraicEstimator(model=model, window=T, method="efficient").fit(t, y, u)
    assert [w.source for w in est.windows_][2:] == ["efficient"] * 4
    err = [np.max(np.abs(w.theta / THETA2 - 1)) for w in est.windows_]
    assert max(err[3:]) < 1e-8, err


def test_a_gap_restarts_the_warm_up():
    """After a dropped sample the carried auxiliary state is forgotten: the
    window cut short by the gap takes no step (too few samples), the next one
    is a warm-up (its algebraic estimate), and the steps resume after it."""
    t, y, u, _ = foh_record(THETA2, 3.0, 1e-3, sigma=1e-5)
    est = msd.AlgebraicEstimator(window=0.4, dt=1e-3, method="efficient")
    modes, gap = {}, 3 * 400 + 50
    for k in range(t.size):
        if k == gap:
            est.skip(1)
            continue
        est.update(y[k], u[k])
        modes[k] = est._stream.runner.iv.mode
    assert modes[2 * 400 + 1] == "step" and modes[gap - 1] == "step"
    assert modes[gap + 1] == "warmup" and modes[gap + 399] == "warmup"
    assert modes[gap + 401] == "step"
    # windows 3, and the three full windows after the warm-up
    assert est._stream.runner.iv.steps_taken == 4


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(), "give a window"),
        (dict(window=0.5, forgetting=1.0), "not forgetting"),
        (dict(window=0.5, decimation=3), "does not divide"),
    ],
)
def test_bad_use_is_refused(kw, match):
    t, y, u, _ = foh_record(THETA2, 1.2, 1e-4)
    with pytest.raises(InputError, match=match):
        msd.AlgebraicEstimator(method="efficient", **kw).fit(t, y, u)


def test_models_it_cannot_serve_are_refused(tmp_path):
    cubic = model_from_dict(
        {
            "carriages": 1,
            "elements": [
                {"kind": "mass", "name": "m1", "at": 1},
                {"kind": "spring", "name": "k1", "between": [1, 0]},
                {"kind": "cubic_spring", "name": "q1", "between": [1, 0]},
            ],
            "forces": [1],
        }
    )
    with pytest.raises(InputError, match="linear models"):
        IVFunctions(cubic)
    with pytest.raises(InputError, match="one sensor kind on every carriage"):
        IVFunctions(msd.chain(2).with_sensors("y,a"))
    with pytest.raises(InputError, match="no offsets"):
        IVFunctions(msd.chain(2).with_sensors("A,A"))
    efficient = msd.EstimatorSettings(method="efficient")
    with pytest.raises(InputError, match="use monte_carlo"):
        msd.analysis.unmodelled_spring(msd.Experiment(dof=2, window=0.2, settings=efficient), [1.0])
    c_efficient = msd.EstimatorSettings(method="efficient", decimation=1)
    with pytest.raises(InputError, match="linear models"):  # the C's refusal is the same
        generate(cubic, out_dir=str(tmp_path / "m"), settings=c_efficient)
    assert not (tmp_path / "m").exists()


def test_known_parameters_are_served():
    """A model with a known mass (its term on the right-hand side) is served
    and exact on a noise-free record; a stage never begun takes no step."""
    model = model_from_dict(
        {
            "carriages": 2,
            "elements": [
                {"kind": "mass", "name": "m1", "at": 1, "value": 1.0},
                {"kind": "mass", "name": "m2", "at": 2},
                {"kind": "damper", "name": "c1", "between": [1, 0]},
                {"kind": "damper", "name": "c2", "between": [2, 0]},
                {"kind": "spring", "name": "k1", "between": [1, 0]},
                {"kind": "spring", "name": "k2", "between": [1, 2]},
                {"kind": "spring", "name": "k3", "between": [2, 0]},
            ],
            "forces": [1, 2],
        }
    )
    t, y, u, _ = foh_record(THETA2, 4.8, 1e-3)
    est = msd.AlgebraicEstimator(model=model, window=0.8, method="efficient").fit(t, y, u)
    assert [w.source for w in est.windows_[2:]] == ["efficient"] * 4
    err = [np.max(np.abs(w.theta / THETA2[1:] - 1)) for w in est.windows_]
    assert max(err[4:]) < 1e-8
    stage = EfficientStage(msd.chain(2), 1e-3)
    assert stage.close() is None  # nothing begun: no step


def test_covariance_at_the_fixed_point_is_the_crlb():
    """The IV step's own first-order covariance, at the true model, equals the
    Cramer-Rao bound of the window (theory: the optimal instruments and
    prefilter make the IV estimator efficient); the CRLB comes from the
    output-error model's sensitivities, independent of the IV code."""
    dt, sigma = 1e-3, 2e-5
    t, _, u, x = foh_record(THETA2, 0.8, dt)
    x0 = np.r_[1e-3 * np.ones(2), np.zeros(2)]
    bound = msd.crlb(msd.chain(2), THETA2, t, u, x0, noise_y=sigma)["std"]
    for D in (1, 4):
        cov = efficient_covariance(msd.chain(2), dt, D, THETA2, x, u, np.full(2, sigma))
        ratio = np.sqrt(np.diag(cov)) / bound
        # blocks of D samples average the noise: the same information at D = 4
        # to about 1 % (measured 1.000-1.001 on the 6-DOF benchmark at D = 10)
        np.testing.assert_allclose(ratio, 1.0, atol=0.02 if D > 1 else 0.005)


def test_error_bars_of_an_efficient_fit():
    """identify's error bars of a window estimated by the IV step are that
    step's covariance, and say so."""
    from msd_casadi.analysis import error_bars

    t, y, u, _ = foh_record(THETA2, 2.0, 1e-3, sigma=2e-5, seed=4)
    est = msd.AlgebraicEstimator(window=0.5, method="efficient").fit(t, y, u)
    bars = error_bars(est, t, y, u)
    assert bars.source == "efficient" and bars.basis == "window"
    assert bars.as_dict()["source"] == "efficient"
    w = est.windows_[-1]
    a = int(round(w.t_start / est.dt))
    cov = efficient_covariance(
        est.model, est.dt, est.decimation_, w.theta, y[a:], u[a:], bars.noise_y
    )
    np.testing.assert_allclose(bars.std, np.sqrt(np.diag(cov)), rtol=1e-12)
    # and the estimate is within 4 std of the truth
    assert np.all(np.abs(est.theta_ - THETA2) < 4 * bars.std)


def test_the_safeguard_takes_the_minimum_along_the_step(monkeypatch):
    """The prefiltered output error J is quadratic along the step from the
    prefilter model theta_hat to the IV solution; when the full step raises J
    beyond the noise's share the step is cut at J's minimum along it.  With
    the tolerance forced negative every step is cut there: check the point
    and that J there is below both ends."""
    from msd_casadi.identification import _efficient

    monkeypatch.setattr(_efficient, "SAFEGUARD_TOL", -1e12)
    t, y, u, _ = foh_record(THETA2, 1.6, 1e-3, sigma=2e-5, seed=2)
    stage = EfficientStage(msd.chain(2), 1e-3, D=1, W=800)
    start = THETA2.copy()  # from the truth the minimum lies inside the step (alpha 0.87)
    for a, b in ((0, 800), (800, 1600)):
        stage.begin(y[a], u[a], start, continuous=True)
        stage.feed(y[a + 1 : b + 1], u[a + 1 : b + 1])
        theta = stage.close()
    f = stage.last
    alpha = np.clip(-f["slope"] / f["curv"], 0, 1)
    assert stage.shortened == 1 and stage.alpha == alpha and 0 < alpha < 1
    np.testing.assert_allclose(theta, start + alpha * (stage.theta_iv - start), rtol=1e-14)

    def dJ(s):  # J(s) - J(0) along the step
        return s * s * f["curv"] + 2 * s * f["slope"]

    assert dJ(alpha) <= min(dJ(0.0), dJ(1.0))


def test_predict_and_monte_carlo_of_the_efficient_method():
    """predict() for method 'efficient' is the third window's IV covariance at
    the true model (the CRLB of that window, from the output-error model) and
    the Monte Carlo (3 windows, the third's estimate) agrees with it."""
    st = msd.EstimatorSettings(method="efficient")
    exp = msd.Experiment(dof=2, window=0.2, noise_y=1e-5, settings=st).check()
    pred = msd.predict(exp)
    t, _, u = exp.clean_record()
    W = exp.window_steps()
    assert t.size == 3 * W + 1
    truth = exp.true_theta()
    x0 = msd.benchmark_record(duration=2 * exp.dt, dt=exp.dt, seed=exp.seed, n=2, theta=truth).x0
    Z = msd.OutputErrorModel(exp.get_model(), t, u).states(truth, x0)
    bound = msd.crlb(exp.get_model(), truth, t[: W + 1], u[2 * W :], Z[2 * W], noise_y=1e-5)
    np.testing.assert_allclose(pred.std, bound["std"], rtol=0.02)
    assert np.abs(pred.rel_bias).max() < 1e-4  # the noise-free third window
    mc = msd.monte_carlo(exp, runs=40, seed=3, n_workers=1, progress=False)
    # 40 runs: the std of one parameter is known to about 11 %, and the method
    # sits at 1.0-1.3 times the bound; measured 0.88-1.06 (20 runs, the CLI)
    assert np.all((mc.std / pred.std > 0.6) & (mc.std / pred.std < 1.6))
    with pytest.raises(InputError, match="white position noise"):
        msd.predict(exp.replace(noise_u=1e-3))
    with pytest.raises(InputError, match="monte_carlo"):
        msd.analysis.anti_alias_table(exp, [1000.0])


def test_identify_on_the_command_line(tmp_path, capsys):
    """identify --method efficient: the JSON names the method, each window's
    source and what the stage did; the error bars say whose they are; without
    a window the command fails with the reason."""
    from msd_casadi.cli import EXIT_BAD_INPUT, main

    rec = tmp_path / "r.csv"
    assert main(["simulate", "-q", "--dof", "2", "--out", str(rec), "--duration", "1.0",
                 "--noise-y", "1e-6", "--seed", "3"]) == 0  # fmt: skip
    out = tmp_path / "o.json"
    rc = main(
        ["identify", str(rec), "--method", "efficient", "--window", "0.25", "--out", str(out)]
    )
    assert rc == 0, capsys.readouterr()
    text = capsys.readouterr().out
    assert "method efficient: 2 windows from an IV step" in text
    assert "instrumental-variable covariance" in text
    d = json.loads(out.read_text())
    assert d["method"] == "efficient" and d["settings"]["method"] == "efficient"
    assert [w["source"] for w in d["windows"]] == ["equation-error"] * 2 + ["efficient"] * 2
    assert d["efficient"]["steps"] == 2 and d["error_bars"]["source"] == "efficient"
    assert main(["identify", str(rec), "--method", "efficient"]) == EXIT_BAD_INPUT
    assert "give a window" in capsys.readouterr().err


def test_the_programs_interpreted_call_by_call_equal_their_functions():
    """The C runs the programs one kernel call after another; Python evaluates
    them composed into Functions.  The interpreter (``Program.run``, what the
    C does) must give the Functions' numbers bit for bit: the prefilter, a
    first block, twenty blocks and the window's solve."""
    from msd_casadi.identification import FACTORIALS

    fn = iv_functions(msd.chain(2), 4)
    ws, progs = fn.ws, fn.programs
    rng = np.random.default_rng(5)
    zc = 1e-3 * rng.standard_normal(4)
    w = np.zeros(ws.length)
    w[ws.slice("fact")], w[ws.slice("th0")], w[ws.slice("zc")] = FACTORIALS, THETA2, zc
    w[ws.slice("h")] = 1e-3
    progs["prefilter"].run(w, squarings=squarings)
    P = fn.prefilter(THETA2, 1e-3, zc)
    np.testing.assert_array_equal(w[ws.slice("P")], P)
    Sf = np.array(fn.fine_init(1e-3 * rng.standard_normal(2), rng.standard_normal(2), P)).ravel()
    w[ws.slice("Sf")] = Sf
    progs["block_init"].run(w)
    S, Sf = (np.array(v).ravel() for v in fn.block_init(Sf, P))
    for _ in range(20):
        np.testing.assert_array_equal(w[ws.slice("S")], S)
        for _ in range(4):
            y, u = 1e-3 * rng.standard_normal(2), rng.standard_normal(2)
            Sf = np.array(fn.fine(Sf, y, u, P)).ravel()
        w[ws.slice("Sf")] = Sf
        progs["block"].run(w)
        S, Sf = (np.array(v).ravel() for v in fn.block(S, Sf, P))
    np.testing.assert_array_equal(w[ws.slice("S")], S)
    progs["solve"].run(w)
    out = np.concatenate([np.array(v).ravel() for v in fn.solve(S, Sf, P, THETA2)])
    np.testing.assert_array_equal(w[ws.slice("out")][: out.size], out)
