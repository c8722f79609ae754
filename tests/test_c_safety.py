"""A float C module that never lies, and the same verdicts in Python streaming.

The generated C (double and float, 6-DOF) is driven by ``harness/stream.c``
with scripts of samples, dropped samples (NaN) and ``skip(n)`` calls, and
compared with :meth:`AlgebraicEstimator.update` / :meth:`~AlgebraicEstimator.skip`
on the same script: the gap policy, the ``implausible`` status, the flush of
subnormal inputs, the readiness floor of the working precision, the window
limits of float modules and the 64-bit counters.  Noise-free records are
the benchmark's (``benchmark_record``); everything runs in well under 90 s.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from _tools import require_tools

from msd_casadi import AlgebraicEstimator, benchmark_record, chain
from msd_casadi.codegen import compile_host, harness_dir
from msd_casadi.identification import FLOAT_MAX_WINDOW_STEPS, parameter_bounds
from msd_casadi.status import Status

pytestmark = pytest.mark.slow

DT = 1e-4
NAN_OP, SKIP_OP = 1.0, -1.0


@pytest.fixture(scope="module")
def stream(tmp_path_factory, generated):
    """stream(precision) -> the stream program built against a 6-DOF module."""
    require_tools("gcc", packages="gcc")
    work = tmp_path_factory.mktemp("safety")
    exes = {}

    def get(precision):
        if precision not in exes:
            mod = generated(work / f"mod_{precision}", dof=6, precision=precision)
            flags = ["-Wdouble-promotion"] if precision == "float" else []
            exes[precision] = compile_host(
                mod, [harness_dir() / "stream.c"], work / f"stream_{precision}", flags=flags
            )
        return exes[precision], work

    return get


def _script(rec, ops=None):
    """Rows [op, y, u] of a record; ``ops``: {sample: op} (NAN_OP or (SKIP_OP, n) before it)."""
    rows = []
    for k in range(rec.t.size):
        op = (ops or {}).get(k, 0.0)
        if isinstance(op, tuple):  # a skip(n) command before the sample
            rows.append([SKIP_OP, op[1], *np.zeros(11)])
            op = 0.0
        rows.append([op, *rec.y[k], *rec.u[k]])
    return np.array(rows)


def run_c(exe, work, script, window, hold=1, jumps=()):
    path = Path(work) / "script.bin"
    np.ascontiguousarray(script, dtype="<f8").tofile(path)
    args = [str(exe), str(path), repr(DT), repr(window), str(hold)]
    for at, add in jumps:
        args += [str(at), str(add)]
    p = subprocess.run(args, capture_output=True, text=True)
    if p.returncode == 2 and "init refused" in p.stderr:
        return None
    assert p.returncode == 0, p.stderr
    out = []
    for line in p.stdout.splitlines():
        if line.startswith("rejected "):
            run_c.rejected = int(line.split()[1])
            continue
        status, steps, samples, dropped, *theta = line.split()
        th = np.array([float.fromhex(v) for v in theta]) if theta else None
        out.append((int(status), int(steps), int(samples), int(dropped), th))
    return out


def run_python(script, window, hold=1):
    est = AlgebraicEstimator(dt=DT, window=window, hold=hold)
    out = []
    for row in script:
        if row[0] == SKIP_OP:
            out.append(est.skip(int(row[1])))
            continue
        y, u = row[1:7].copy(), row[7:13]
        if row[0] != 0.0:
            y[0] = np.nan
        out.append(est.update(y, u))
    return out


def _agree(c, py):
    """Statuses sample by sample, estimates bit for bit (double)."""
    for k, (cc, pp) in enumerate(zip(c, py)):
        assert cc[0] == pp.status.code, f"command {k}: C {cc[0]}, Python {pp.status}"
        if pp.status in (Status.OK, Status.IMPLAUSIBLE, Status.MISMATCH):
            np.testing.assert_array_equal(cc[4], pp.theta, err_msg=f"command {k}")


def test_dropped_samples_advance_time_and_restart_the_window_in_c_and_python(stream):
    exe, work = stream("double")
    rec = benchmark_record(duration=0.35, oversample=1)
    ops = {1500: NAN_OP, **dict.fromkeys(range(2500, 2511), NAN_OP), 3200: (SKIP_OP, 7)}
    script = _script(rec, ops)
    c = run_c(exe, work, script, window=0.1)
    py = run_python(script, window=0.1)
    assert len(c) == len(py) == rec.t.size + 1
    _agree(c, py)
    # time advances over the gaps: NaN samples keep their place, skip(7) adds 7
    assert py[-1].t == pytest.approx((rec.t.size - 1 + 7) * DT)
    assert c[-1][3] == 1 + 11 + 7  # dropped count
    # a dropped sample reports the held estimate; the next good one starts a window
    before, gap, after = py[1499], py[1500], py[1501]
    assert gap.status is Status.OK and np.array_equal(gap.theta, before.theta)
    assert after.window == before.window + 1 and c[1501][1] == 0
    # the window after the skip restarts at the next good sample (C: steps 0)
    k_skip = 3200  # script index of the skip command (the NaN samples are rows too)
    assert script[k_skip][0] == SKIP_OP and c[k_skip + 1][1] == 0
    # statuses agree with a batch fit on the samples before the first gap
    est = AlgebraicEstimator(window=0.1).fit(rec.t[:1500], rec.y[:1500], rec.u[:1500])
    assert [p.status.code for p in py[:1500]] == est.history_["status"].tolist()


def test_null_pointer_stays_bad_input_and_skip_refuses_negative(stream):
    est = AlgebraicEstimator(dt=DT, window=0.1)
    with pytest.raises(Exception, match="model"):
        est.skip(1)
    est.update(np.zeros(6), np.zeros(6))
    for bad in (-1, 1.5, "2"):
        with pytest.raises(Exception, match="integer"):
            est.skip(bad)
    assert est.skip(0).t == 0.0 and est.skip(2).t == pytest.approx(2 * DT)


def test_implausible_estimates_agree_sample_by_sample(stream, tmp_path):
    # noise (10 um) and 0.1 s windows: many estimates with a negative damper
    exe, work = stream("double")
    rec = benchmark_record(duration=0.6, noise_y=1e-5, oversample=1)
    script = _script(rec)
    for hold in (0, 1):
        c = run_c(exe, work, script, window=0.1, hold=hold)
        py = run_python(script, window=0.1, hold=hold)
        _agree(c, py)
        codes = np.array([p.status.code for p in py])
        assert (codes == Status.IMPLAUSIBLE.code).sum() > 100, np.bincount(codes + 1)
        assert (codes == Status.OK.code).sum() > 100
        # implausible exactly when the reported estimate leaves the physical range
        lower, strict = parameter_bounds(chain(6))
        for p in py:
            if p.status in (Status.OK, Status.IMPLAUSIBLE):
                bad = np.any(np.where(strict, p.theta <= lower, p.theta < lower))
                assert bad == (p.status is Status.IMPLAUSIBLE)
        # the batch fit gives the same statuses
        est = AlgebraicEstimator(window=0.1, hold=bool(hold)).fit(rec.t, rec.y, rec.u)
        assert est.history_["status"].tolist() == codes.tolist()


def test_a_wrong_sample_rejects_its_window_in_c_and_python(stream):
    """The issue's case: one finite wrong sample (1e-2 m in 1e-5 m noise) made
    the next window's reported estimate 780 % wrong with OK.  Now its window
    is rejected (fit error 29x the previous windows'; matched windows stay
    below 3.2), the previous window's estimate stays reported with status
    mismatch for one window, then a clean window is accepted: the same, bit
    for bit, in the double C and in Python, streaming and batch."""
    exe, work = stream("double")
    rec = benchmark_record(duration=2.0, noise_y=1e-5, seed=3)
    y = rec.y.copy()
    k_bad = int(round(1.3 / DT))  # in the third 0.5 s window
    y[k_bad, 2] += 1e-2
    rec_bad = type(rec)(**{**rec.__dict__, "y": y})
    script = _script(rec_bad)
    c = run_c(exe, work, script, window=0.5)
    assert run_c.rejected == 1
    py = run_python(script, window=0.5)
    _agree(c, py)
    codes = np.array([p.status.code for p in py])
    mismatch = np.flatnonzero(codes == Status.MISMATCH.code)
    assert mismatch.size == 5000 and mismatch[0] == 15000 and mismatch[-1] == 19999
    held = py[15000].theta
    np.testing.assert_array_equal(held, py[14999].theta)  # the second window's estimate
    assert np.max(np.abs(held / rec.theta - 1)) < 0.05
    est = AlgebraicEstimator(window=0.5).fit(rec_bad.t, rec_bad.y, rec_bad.u)
    assert est.history_["status"].tolist() == codes.tolist()
    assert [w.rejected for w in est.windows_] == [False, False, True, False]
    # on the clean record nothing is rejected
    assert Status.MISMATCH.code not in [p.status.code for p in run_python(_script(rec), 0.5)]


@pytest.mark.parametrize("precision", ["double", "float"])
def test_subnormal_inputs_give_the_same_estimate_as_zeros(stream, precision):
    exe, work = stream(precision)
    rec = benchmark_record(duration=0.3, oversample=1)
    tiny = 1e-310 if precision == "double" else 1e-40  # subnormal in each precision
    sub, zero = _script(rec), _script(rec)
    sub[:, 2] = tiny * np.sign(np.sin(np.arange(sub.shape[0])))  # y2: subnormal or 0
    sub[:, 12] = -tiny  # u6
    zero[:, 2] = 0.0
    zero[:, 12] = 0.0
    c_sub, c_zero = run_c(exe, work, sub, 0.1), run_c(exe, work, zero, 0.1)
    assert [r[0] for r in c_sub] == [r[0] for r in c_zero]
    assert all(a[4] is None or np.array_equal(a[4], b[4]) for a, b in zip(c_sub, c_zero))
    if precision == "double":
        _agree(c_sub, run_python(sub, 0.1))


def test_float_refuses_one_growing_window_and_over_long_windows(stream):
    exe, work = stream("float")
    script = _script(benchmark_record(duration=0.01, oversample=1))
    assert run_c(exe, work, script, window=0.0) is None
    assert run_c(exe, work, script, window=(FLOAT_MAX_WINDOW_STEPS + 1) * DT) is None
    assert run_c(exe, work, script, window=FLOAT_MAX_WINDOW_STEPS * DT) is not None
    exe_d, _ = stream("double")
    assert run_c(exe_d, work, script, window=0.0) is not None


@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("hold", [0, 1])
def test_ok_never_comes_more_than_1pc_off_at_any_window_start(stream, precision, hold):
    # 8 s of the noise-free benchmark, 16 windows of 0.5 s.  Measured worst
    # error under OK (max over the 19 parameters), default min_rcond 1e-5:
    # double 1.2e-3 (hold 0) / 1.0e-3 (hold 1); float 1.1e-3 / 9e-4 (the floor
    # rcond > 4e5 eps = 0.048; hold 0: the replacement floor 1.5e6 eps = 0.18,
    # 2.7e-3 before it).  Before the floor float gave 1.4e3 (hold 0),
    # and double with min_rcond 1e-6 1.6e-2: the bound is the target, 1 %.
    exe, work = stream(precision)
    rec = benchmark_record(duration=8.0, seed=0, oversample=1)
    c = run_c(exe, work, _script(rec), window=0.5, hold=hold)
    errs = [np.max(np.abs(r[4] / rec.theta - 1)) for r in c if r[0] == Status.OK.code]
    print(f"{precision} hold {hold}: worst error under OK {max(errs):.3g} over {len(errs)}")
    assert len(errs) > 0.9 * rec.t.size
    assert max(errs) <= 0.01
    assert all(r[0] != Status.IMPLAUSIBLE.code for r in c)  # noise-free: always physical


@pytest.mark.parametrize("seed, start", [(21, 85_000), (22, 120_000)])
def test_a_first_window_is_not_reported_before_the_replacement_floor(stream, seed, start):
    # The two worst float windows of the 20-minute diagnostics (make bench
    # section i, benchmarks/float_window_diag.py: chunk = seed, window start =
    # sample): their own estimates were 1.7 % and 3.2 % off at rcond 0.048-0.08,
    # 1,600-2,000 samples in.  Started there from init (a first window: nothing
    # held) a window's estimate is reported only from rcond > 0.18, or once the
    # window closes ready; measured worst under OK 0.053 % and 0.071 % (here: the
    # held estimate after the close), 1.7 % and 3.2 % when reported from the
    # readiness floor 0.048.  1.5 windows: the held estimate is compared too.
    exe, work = stream("float")
    rec = benchmark_record(duration=(start + 7_600) * DT, seed=seed, oversample=1)
    k = slice(start, start + 7_500)
    script = np.column_stack([np.zeros(7_500), rec.y[k], rec.u[k]])
    c = run_c(exe, work, script, window=0.5)
    errs = [np.max(np.abs(r[4] / rec.theta - 1)) for r in c if r[0] == Status.OK.code]
    print(f"seed {seed}: worst error under OK {max(errs):.3g} over {len(errs)} samples")
    assert len(errs) >= 2_500  # at least the held estimate after the close
    assert max(errs) <= 0.01


def test_64_bit_counters_pass_2_31_and_2_32_without_freezing(stream):
    # the test-only jump: the window's step count and the sample count grow by
    # 2^31 and later 2^32 (one growing window, double: tau = s h becomes 2e5
    # and 6e5 s; the exponential modulation has long decayed, so the estimate
    # goes on from the same normal equations)
    exe, work = stream("double")
    rec = benchmark_record(duration=0.6, oversample=1)
    script = _script(rec)
    c = run_c(exe, work, script, window=0.0, jumps=[(3000, 2**31), (4500, 2**32)])
    assert c[2999][1] == 2999 and c[3000][1] == 3000 + 2**31
    assert c[-1][1] == c[-1][2] - 1 == rec.t.size - 1 + 2**31 + 2**32
    after = c[3000:]
    assert all(r[0] == Status.OK.code for r in after)  # no status change, no overflow
    thetas = np.array([r[4] for r in after])
    assert np.all(np.any(np.diff(thetas, axis=0) != 0, axis=1)[::100])  # not frozen
    assert np.max(np.abs(thetas / rec.theta - 1)) < 1e-3
    # float: windows only; the counts pass 2^32 (the jumped step count ends the
    # window at the next sample) and windows go on
    exe_f, _ = stream("float")
    cf = run_c(exe_f, work, script, window=0.5, jumps=[(5500, 2**32)])
    assert cf[-1][2] == rec.t.size + 2**32
    assert cf[-1][0] == Status.OK.code and cf[-1][1] == rec.t.size - 1 - 5500
