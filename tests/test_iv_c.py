"""The efficient method's IV stage in C (msd_casadi.codegen._iv): the calls
Python's stage receives during a fit, replayed through the generated C.

In double the C must return Python's estimates bit for bit (the same kernels,
the same programs); in float it must stay close to them."""

import subprocess
from pathlib import Path

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi.codegen import generate
from msd_casadi.codegen._build import STRICT_FLAGS, harness_dir, host_compiler
from msd_casadi.codegen._iv import write_iv_stage
from msd_casadi.identification import _efficient

pytestmark = pytest.mark.skipif(host_compiler() is None, reason="no C compiler")


def _record_calls(model, rec, window, D):
    """Fit with method efficient, recording the IV stage's calls and returns."""
    lines, returns = [], []
    orig = (_efficient.EfficientStage.begin, _efficient.EfficientStage.feed,
            _efficient.EfficientStage.close)  # fmt: skip
    fmt = lambda v: " ".join(repr(float(x)) for x in np.ravel(v))  # noqa: E731

    def begin(self, y, u, held, continuous):
        if not lines:
            lines.append(f"I {self.dt!r} {int(round(window / self.dt))}")
        h = np.zeros(model.n_params) if held is None else held
        lines.append(
            f"B {int(bool(continuous))} {int(held is not None)} {fmt(h)} {fmt(y)} {fmt(u)}"
        )
        return orig[0](self, y, u, held, continuous)

    def feed(self, Y, U):
        lines.extend(f"F {fmt(y)} {fmt(u)}" for y, u in zip(Y, U, strict=True))
        return orig[1](self, Y, U)

    def close(self):
        out = orig[2](self)
        lines.append("C")
        returns.append((out, self.alpha))
        return out

    _efficient.EfficientStage.begin, _efficient.EfficientStage.feed = begin, feed
    _efficient.EfficientStage.close = close
    try:
        est = msd.AlgebraicEstimator(window=window, method="efficient", decimation=D, model=model)
        est.fit(rec.t, rec.y, rec.u)
    finally:
        (_efficient.EfficientStage.begin, _efficient.EfficientStage.feed,
         _efficient.EfficientStage.close) = orig  # fmt: skip
    return "\n".join(lines) + "\n", returns, est


def _build(tmp_path, model, D, precision):
    mod = generate(model, str(tmp_path / f"mod_{precision}"), precision=precision)
    write_iv_stage(model, mod.directory, D, precision=precision)
    exe = tmp_path / f"iv_replay_{precision}"
    flags = list(STRICT_FLAGS) + (["-Wdouble-promotion"] if precision == "float" else [])
    cmd = [host_compiler(), *flags, "-O2", "-ffp-contract=off", f"-I{mod.directory}",
           str(harness_dir() / "iv_replay.c"), str(Path(mod.directory) / "msd_iv.c"), "-o", str(exe), "-lm"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return exe


def _replay(exe, calls):
    out = subprocess.run([str(exe)], input=calls, capture_output=True, text=True, check=True)
    rows = [ln.split() for ln in out.stdout.splitlines()]
    closes = [
        (int(r[1]), float(r[2]), np.array([float(x) for x in r[3:]])) for r in rows if r[0] == "C"
    ]
    return closes, rows[-1]


@pytest.mark.parametrize("sensors, dt, D", [("y", 1e-4, 10), ("a", 1e-3, 1)])
def test_double_c_is_python_bit_for_bit(tmp_path, sensors, dt, D):
    """Six windows of the 6-DOF benchmark with noise: every window's IV step
    (taken or not, shortened or not) is Python's to the last bit."""
    model = msd.chain(6) if sensors == "y" else msd.chain(6).with_sensors("a" * 6)
    kw = {} if sensors == "y" else {"sensors": "a" * 6}
    rec = msd.benchmark_record(duration=1.2, dt=dt, noise_y=1e-5, noise_seed=4, **kw)
    calls, returns, est = _record_calls(model, rec, 0.2, D)
    closes, end = _replay(_build(tmp_path, model, D, "double"), calls)
    assert len(closes) == len(returns) == len(est.windows_)
    taken = 0
    for (ret, alpha, theta), (py, py_alpha) in zip(closes, returns, strict=True):
        assert ret == (py is not None)
        if py is not None:
            taken += 1
            np.testing.assert_array_equal(theta, py)
            assert alpha == py_alpha
    assert taken >= 3  # windows 3.. are IV steps
    assert int(end[1]) == est.efficient_["steps"]


@pytest.mark.xfail(
    strict=True,
    reason="not met yet: the float stage is 0.06-0.23 of the CRLB std off the double one "
    "(the IV normal equations summed in float; the prefilter's share is < 0.01 in the delta "
    "form), issue 11",
)
def test_float_c_stays_near_python(tmp_path):
    """The float stage on the same calls: the same steps taken, each estimate
    within a tenth of its statistical error of Python's double one (the CRLB
    of the 0.2 s window at this noise: float's rounding must not be what
    limits the estimate)."""
    model = msd.chain(6)
    rec = msd.benchmark_record(duration=1.2, dt=1e-4, noise_y=1e-5, noise_seed=4)
    calls, returns, _ = _record_calls(model, rec, 0.2, 10)
    closes, _ = _replay(_build(tmp_path, model, 10, "float"), calls)
    W, errs = 2000, []
    for w, ((ret, _a, theta), (py, _pa)) in enumerate(zip(closes, returns, strict=True)):
        assert ret == (py is not None)
        if py is not None:
            sl = slice(w * W, (w + 1) * W + 1)
            std = msd.crlb(model, rec.theta, rec.t[sl] - rec.t[w * W], rec.u[sl], np.r_[rec.x[w * W], rec.v[w * W]],
                           noise_y=1e-5)["std"]  # fmt: skip
            errs.append(np.max(np.abs(theta - py) / std))
    assert max(errs) < 0.1  # measured 0.226, 0.056, 0.152, 0.234


@pytest.mark.parametrize("sensors, dt, D", [("y", 1e-4, 10), ("a", 1e-3, 1)])
def test_generated_module_with_the_efficient_method_replays_python(tmp_path, sensors, dt, D):
    """``generate(settings=method efficient)``: the whole estimator module
    (the algebraic windows, the IV step replacing a window's estimate at its
    end, the rejection test on its fit error, the statuses) replays Python's
    per-sample reports bit for bit in double."""
    from msd_casadi.codegen import compile_host, write_vectors

    model = msd.chain(6) if sensors == "y" else msd.chain(6).with_sensors("a" * 6)
    kw = {} if sensors == "y" else {"sensors": "a" * 6}
    rec = msd.benchmark_record(duration=1.2, dt=dt, noise_y=1e-5, noise_seed=4, **kw)
    st = msd.EstimatorSettings(method="efficient", decimation=D)
    mod = generate(model, str(tmp_path / "mod"), settings=st)
    vec = tmp_path / "vec.txt"
    write_vectors(vec, rec.t, rec.y, rec.u, model=model, window=0.2, settings=st)
    est = msd.AlgebraicEstimator(model=model, window=0.2, settings=st).fit(rec.t, rec.y, rec.u)
    assert [w.source for w in est.windows_].count("efficient") >= 3  # the IV steps are tested
    exe = compile_host(mod, [str(harness_dir() / "replay.c")], str(tmp_path / "replay"))
    out = subprocess.run([str(exe), str(vec), "1e-12"], capture_output=True, text=True).stdout
    n = rec.t.size
    assert f"samples {n} compared" in out and "status_mismatches 0 max_rel_err 0.000e+00" in out


def test_efficient_codegen_needs_a_fixed_decimation(tmp_path):
    """The C's blocks are fixed at generation: without a decimation generate
    refuses, naming what to give; init refuses a window that is not whole
    blocks, and no window."""
    from msd_casadi.errors import InputError

    with pytest.raises(InputError, match="decimation fixed at generation"):
        generate(
            msd.chain(2), str(tmp_path / "m"), settings=msd.EstimatorSettings(method="efficient")
        )
    assert not (tmp_path / "m").exists()
    from msd_casadi.codegen import compile_host

    st = msd.EstimatorSettings(method="efficient", decimation=10)
    mod = generate(msd.chain(2), str(tmp_path / "mod"), settings=st)
    probe = tmp_path / "probe.c"
    probe.write_text(
        '#include <stdio.h>\n#include "msd_estimator.h"\nint main(void) {\n'
        "    static msd_estimator_t e;\n"
        '    printf("%d %d %d\\n", msd_estimator_init(&e, 1e-4, 0.2),\n'
        "           msd_estimator_init(&e, 1e-4, 0.2001), msd_estimator_init(&e, 1e-4, 0.0));\n"
        "    return 0;\n}\n"
    )
    exe = compile_host(mod, [str(probe)], str(tmp_path / "probe"))
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
    ok, bad = str(msd.Status.OK.code), str(msd.Status.BAD_INPUT.code)
    assert out == [ok, bad, bad]  # 2000 steps: 200 blocks; 2001: not whole blocks; no window
