"""Records as files and loggers write them (issue 15, items 1, 2 and 7).

Columns mapped by name, other delimiters, comments, BOM and CRLF, NPZ, MAT
and table objects give the same arrays as the project's own CSV; time
stamps with jitter, an epoch origin or gaps are put on their fitted grid
(or refused in one line); the JSON of ``identify`` records what reproduces
it.  The reference everywhere is the record as written, read back exactly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

import casadi
import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi import InputError
from msd_casadi.cli import EXIT_BAD_INPUT, main
from msd_casadi.io import (
    TIME_JITTER_TOL,
    load_record,
    parse_columns,
    read_record,
    write_csv,
)

DATA = Path(__file__).resolve().parent / "data"
EMPS_FORCE_PER_VOLT = 35.15065188248547  # tests/data/README.md


@pytest.fixture(scope="module")
def rec():
    """A noise-free 2-DOF record: 500 samples at 1 kHz."""
    theta = msd.random_chain_theta(2, seed=1)
    r = msd.benchmark_record(duration=0.5, dt=1e-3, n=2, theta=theta, seed=1)
    return r.t, r.y, r.u


def _text(t, y, u, names=("t", "y1", "y2", "u1", "u2"), sep=",", end="\n", extra=None):
    """The record as text with other column names, separator and line end;
    ``extra`` adds a text column after the time."""
    head = list(names[:1]) + ([extra] if extra else []) + list(names[1:])
    rows = [sep.join(head)]
    for k in range(t.size):
        vals = [repr(float(t[k]))] + (["OK"] if extra else [])
        vals += [repr(float(v)) for v in (*y[k], *u[k])]
        rows.append(sep.join(vals))
    return end.join(rows) + end


def _run(argv):
    """main(argv) with stdout and stderr captured: (code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


# -- columns and formats ---------------------------------------------------------------
def test_mapped_columns_comments_bom_crlf_and_delimiters_read_the_same_numbers(rec, tmp_path):
    t, y, u = rec
    names = ("TIME", "pos a", "pos_b", "F1", "F2")
    mapping = "t=TIME,y1=pos a,y2=pos_b,u1=F1,u2=F2"
    cases = {
        "plain.csv": _text(t, y, u),
        "mapped.csv": "# logger 2.1\n# units: s, m, N\n" + _text(t, y, u, names, extra="state"),
        "bom_crlf.csv": "\ufeff" + _text(t, y, u, names, end="\r\n"),
        "semicolon.txt": _text(t, y, u, names, sep=";"),
        "tabs.tsv": _text(t, y, u, names[:1] + ("pos_a",) + names[2:], sep="\t"),
    }
    for name, text in cases.items():
        (tmp_path / name).write_bytes(text.encode("utf-8"))
    ref = load_record(tmp_path / "plain.csv")
    assert ref.delimiter == "," and ref.columns == {
        "t": "t",
        "y1": "y1",
        "y2": "y2",
        "u1": "u1",
        "u2": "u2",
    }
    for name, cols, sep in (
        ("mapped.csv", mapping, ","),
        ("bom_crlf.csv", mapping, ","),
        ("semicolon.txt", mapping, ";"),
        ("tabs.tsv", mapping.replace("pos a", "pos_a"), "\t"),
    ):
        got = load_record(tmp_path / name, columns=cols)
        assert got.delimiter == sep, name
        for a, b in ((got.t, ref.t), (got.y, ref.y), (got.u, ref.u)):
            np.testing.assert_array_equal(a, b)  # repr() round-trips: exactly the numbers
        assert got.sha256 == hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
    # the delimiter given explicitly, and whitespace-separated columns
    spaced = tmp_path / "spaced.dat"
    spaced.write_text(_text(t, y, u, sep="   "))
    got = load_record(spaced, delimiter="space")
    np.testing.assert_array_equal(got.y, ref.y)
    with pytest.raises(InputError, match="delimiter"):
        load_record(spaced, delimiter="12")


def test_a_scale_in_the_mapping_converts_units(rec, tmp_path):
    t, y, u = rec
    path = tmp_path / "mm.csv"
    path.write_text(_text(t, y * 1e3, u / 2, ("t", "x1_mm", "x2_mm", "V1", "V2")))
    got = load_record(path, columns="t=t,y1=x1_mm*1e-3,y2=x2_mm*0.001,u1=V1*2,u2=V2*2")
    np.testing.assert_allclose(got.y, y, rtol=4e-16, atol=0)  # two roundings of 2^-53
    np.testing.assert_array_equal(got.u, u)  # halving and doubling are exact
    assert got.columns["y1"] == "x1_mm*1e-3"


@pytest.mark.parametrize(
    "columns, message",
    [
        ("t=t,y1=y1,a1=y2,u1=u1", "carriage 1 has two sensors \\(y1 and a1\\)"),
        ("t=t,y1=y1,u1=u1,u3=y2", "but not u2: number them from 1"),
        ("t=t,x1=y1,u1=u1", "unknown name 'x1'"),
        ("t=t,y1=y1,u1", "has no '='"),
        ("t=t,y1=nope,u1=u1", "no column 'nope' \\(for y1\\); the columns are 't', 'y1'"),
        ("t=t,y1=y1", "maps no force u1"),
        ("y1=y1,u1=u1", "maps no time t: map t=COLUMN or give --fs HZ"),
        ("t=t,y1=y1,y1=y2,u1=u1", "names y1 twice"),
    ],
)
def test_bad_mappings_are_refused_in_one_line(tmp_path, columns, message):
    path = tmp_path / "r.csv"
    path.write_text("t,y1,y2,u1\n" + "".join(f"{k * 1e-3!r},0,0,1\n" for k in range(10)))
    with pytest.raises(InputError, match=message) as exc:
        load_record(path, columns=columns)
    assert "\n" not in str(exc.value)


def test_a_strict_header_suggests_mapping_the_columns(tmp_path, capsys):
    path = tmp_path / "logger.csv"
    path.write_text("time,x1,F1\n" + "".join(f"{k * 1e-3!r},0,1\n" for k in range(10)))
    out = tmp_path / "r.json"
    assert main(["identify", str(path), "--out", str(out)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "first column must be 't'" in err[0] and "--columns" in err[0]
    assert not out.exists()


def test_npz_and_mat_columns_and_a_missing_scipy(rec, tmp_path, monkeypatch):
    import scipy.io

    t, y, u = rec
    ref = (t, y, u)
    npz = tmp_path / "cols.npz"
    np.savez(npz, time=t, xa=y[:, 0], xb=y[:, 1], force=u)
    got = load_record(npz, columns="t=time,y1=xa,y2=xb,u1=force:1,u2=force:2")
    for a, b in zip((got.t, got.y, got.u), ref):
        np.testing.assert_array_equal(a, b)
    mat = tmp_path / "log.mat"
    # MATLAB stores vectors as N x 1 matrices; v5 format (scipy's default)
    scipy.io.savemat(mat, {"t": t[:, None], "qm": y, "vir": u})
    got = load_record(mat, columns="t=t,y1=qm:1,y2=qm:2,u1=vir:1,u2=vir:2")
    for a, b in zip((got.t, got.y, got.u), ref):
        np.testing.assert_array_equal(a, b)
    scipy.io.savemat(mat, {"t": t, "y": y, "u": u})  # the project's own layout, unmapped
    got = load_record(mat)
    np.testing.assert_array_equal(got.y, y)
    monkeypatch.setitem(sys.modules, "scipy.io", None)  # as if scipy were not installed
    with pytest.raises(InputError, match=r"\.mat files need scipy \(pip install"):
        load_record(mat)


class _Table:
    """The least a table object needs: ``.columns`` and ``[name]``."""

    def __init__(self, cols: dict):
        self._cols = cols
        self.columns = list(cols)

    def __getitem__(self, name):
        return self._cols[name]


def test_table_objects_and_dataframes(rec):
    t, y, u = rec
    fake = _Table({"T": t, "a": y[:, 0], "b": y[:, 1], "F": u[:, 0], "G": u[:, 1], "note": t})
    got = load_record(fake, columns={"t": "T", "y1": "a", "y2": "b", "u1": "F", "u2": "G"})
    np.testing.assert_array_equal(got.y, y)
    assert got.source is None and got.sha256 is None
    strict = _Table({"t": t, "y1": y[:, 0], "y2": y[:, 1], "u1": u[:, 0], "u2": u[:, 1]})
    np.testing.assert_array_equal(load_record(strict).u, u)
    with pytest.raises(InputError, match="unexpected column 'note'.*--columns"):
        load_record(_Table({**strict._cols, "note": t}))
    pd = pytest.importorskip("pandas")
    df = pd.DataFrame({"time": t, "x1": y[:, 0], "x2": y[:, 1], "f1": u[:, 0], "f2": u[:, 1]})
    df["label"] = "run 3"  # a text column nobody maps
    got = load_record(df, columns="t=time,y1=x1,y2=x2,u1=f1,u2=f2")
    for a, b in zip((got.t, got.y, got.u), (t, y, u)):
        np.testing.assert_array_equal(a, b)


def test_reading_a_csv_holds_about_one_array(tmp_path, monkeypatch):
    """Memory per row, from reads of 20,000 and 60,000 rows of t + 6 columns: under 2.5 x
    the float64 row (measured 1.5x: the buffer and the time axis's temporaries).  What
    does not grow with the length is one block of lines, made small here (4096 lines)
    so that both reads hold whole blocks."""
    import msd_casadi.io as mio

    monkeypatch.setattr(mio, "CSV_BLOCK", 4096)
    rng = np.random.default_rng(4)
    peaks = []
    for N in (20_000, 60_000):
        path = tmp_path / f"big{N}.csv"
        write_csv(
            path, np.arange(N) * 1e-4, rng.standard_normal((N, 3)), rng.standard_normal((N, 3))
        )
        tracemalloc.start()
        try:
            got = load_record(path)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert got.samples == N
        peaks.append(peak)
        del got
    per_row = (peaks[1] - peaks[0]) / 40_000
    assert per_row < 2.5 * 7 * 8, per_row / (7 * 8)


# -- the time axis ---------------------------------------------------------------------
def _csv(path, t, y, u):
    write_csv(path, t, y, u)
    return path


def test_jittered_stamps_give_the_grid_and_the_same_estimate(rec, tmp_path):
    t, y, u = rec
    dev = np.random.default_rng(7).uniform(-0.005, 0.005, t.size) * 1e-3  # 0.5 % of dt
    got = load_record(_csv(tmp_path / "j.csv", t + dev, y, u))
    # the fit of 500 stamps: slope error ~ 0.003 dt * sqrt(12 / N^3) = 1e-6 dt (2e-5: margin)
    assert abs(got.dt / 1e-3 - 1) < 2e-5 and len(got.segments) == 1
    assert abs(got.time_jitter - np.abs(dev).max() / 1e-3) < 2e-4  # the grid's error at 500 dt
    np.testing.assert_allclose(np.diff(got.t), got.dt, rtol=1e-9)  # uniform: the grid
    est = msd.AlgebraicEstimator().fit(*read_record(tmp_path / "j.csv"))
    exact = msd.AlgebraicEstimator().fit(t, y, u)
    # only dt differs (by < 2e-5): the parameters move by less than that times a few
    np.testing.assert_allclose(est.theta_, exact.theta_, rtol=1e-4)


def test_stamps_beyond_the_tolerance_are_refused_naming_where_and_the_option(rec, tmp_path):
    t, y, u = rec
    bad = t.copy()
    bad[123] += 0.03e-3  # 3 % of the step
    with pytest.raises(InputError) as exc:
        load_record(_csv(tmp_path / "b.csv", bad, y, u))
    msg = str(exc.value)
    assert "sample 123" in msg and "--fs HZ" in msg and f"{100 * TIME_JITTER_TOL:g} %" in msg
    glitch = t.copy()
    glitch[200:] += 0.5e-3  # one step of 1.5 dt: neither jitter nor a gap
    with pytest.raises(InputError, match="neither jitter .* nor a gap"):
        load_record(_csv(tmp_path / "g.csv", glitch, y, u))
    # --fs takes the samples as uniform whatever the column says
    got = load_record(tmp_path / "g.csv", fs=1000.0)
    assert got.dt == 1e-3 and got.time_jitter == 0 and got.columns.get("t") is None
    np.testing.assert_array_equal(got.y, y)


def test_epoch_time_stamps(rec, tmp_path):
    """t0 = 1.7e9 s: float64 spaces the stamps 2^-22 s = 2.4e-7 s apart there, so each
    is off the grid by up to 1.2e-7 s (1.2e-4 of a 1 ms step); the grid's fit is far finer."""
    t, y, u = rec
    epoch = 1.7e9 + t  # rounded to the nearest double, as a logger's epoch column is
    got = load_record(_csv(tmp_path / "e.csv", epoch, y, u))
    assert got.t0 == 1.7e9 and got.t[0] == 0.0
    assert abs(got.dt / 1e-3 - 1) < 1e-8  # sigma ~ 6.9e-8 s * sqrt(12 / N^3) / dt = 2e-8
    assert 1e-5 < got.time_jitter < 1.3e-4  # half the spacing of doubles, in steps
    np.testing.assert_array_equal(got.y, y)


def test_a_3_khz_record_rounded_to_microseconds(tmp_path):
    """Stamps k / 3000 written with 6 decimals: each off by up to 0.5 us = 0.15 % of the step."""
    N = 3000
    t = np.round(np.arange(N) / 3000, 6)
    path = tmp_path / "r.csv"
    path.write_text("t,y1,u1\n" + "".join(f"{v:.6f},{float(np.sin(v))!r},1\n" for v in t))
    got = load_record(path)
    # slope error ~ 0.29 us * sqrt(12 / N^3) = 6e-12 s, 2e-8 of the step (1e-7: margin)
    assert abs(got.dt * 3000 - 1) < 1e-7 and len(got.segments) == 1
    assert 0.1e-2 < got.time_jitter <= 0.15e-2 + 1e-6
    # the grid from the first stamp drifts by at most N x (the step's bound): 1e-7 s
    np.testing.assert_allclose(got.t, np.arange(N) / 3000, rtol=0, atol=1e-7)


def test_a_missing_time_column_with_fs(rec, tmp_path):
    t, y, u = rec
    path = tmp_path / "no_t.csv"
    path.write_text(
        "y1,y2,u1,u2\n"
        + "".join(",".join(repr(float(v)) for v in (*y[k], *u[k])) + "\n" for k in range(t.size))
    )
    with pytest.raises(InputError, match="or give --fs HZ"):
        load_record(path)
    got = load_record(path, fs=1000)
    np.testing.assert_allclose(got.t, t, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(got.u, u)


def test_gaps_split_the_record_and_each_segment_is_identified_alone(rec, tmp_path):
    t, y, u = rec
    keep = np.ones(t.size, bool)
    keep[150:153] = False  # 3 samples lost
    keep[420:421] = False  # 1 lost
    path = _csv(tmp_path / "gaps.csv", t[keep], y[keep], u[keep])
    got = load_record(path)
    assert got.segments == ((0, 150), (150, 417), (417, 497))
    info = got.segments_info()
    assert [s["samples"] for s in info] == [150, 267, 80]
    np.testing.assert_allclose([info[1]["t_start"], info[2]["t_end"]], [0.153, 0.5], atol=1e-12)
    with pytest.raises(InputError, match="2 gap\\(s\\), the first after t = 0.149 s"):
        read_record(path)
    out = tmp_path / "r.json"
    rc, printed, _ = _run(["identify", str(path), "--out", str(out), "-v"])
    doc = json.loads(out.read_text())
    assert rc in (0, 4) and doc["segment"] == 1  # the longest
    assert [s["samples"] for s in doc["segments"]] == [150, 267, 80]
    assert "2 gap(s) split the record into 3 segments" in printed and "segment 3:" in printed
    # the reported estimate is the middle segment's own, from its own start
    alone = msd.AlgebraicEstimator().fit(np.arange(267) * got.dt, y[153:420], u[153:420])
    reported = np.concatenate([doc["parameters"][k] for k in "mck"])
    np.testing.assert_allclose(reported, alone.theta_, rtol=1e-9)
    np.testing.assert_allclose(doc["segments"][1]["theta"], alone.theta_, rtol=1e-9)
    # its times are on the record's clock
    assert abs(doc["windows"][0]["t_start"] - 0.153) < 1e-12
    assert abs(doc["t_ready"] - (0.153 + alone.t_ready_)) < 1e-12


def test_emps_logger_stamps_are_accepted(tmp_path):
    """The EMPS record (tests/data/README.md): stamps with 2.5e-5 relative jitter, refused
    before this issue; a rigid axis with friction, so the chain's spring and damper absorb
    what the linear model lacks; the mass is the published 95.1 kg to 2.4 % (measured
    92.78 kg)."""
    data = DATA / "emps_estimation.csv"
    out = tmp_path / "emps.json"
    cols = f"t=t,y1=qm,u1=vir*{EMPS_FORCE_PER_VOLT!r}"
    rc, _, _ = _run(["identify", str(data), "--columns", cols, "--out", str(out)])
    doc = json.loads(out.read_text())
    assert rc in (0, 4) and doc["samples"] == 24841 and len(doc["segments"]) == 1
    assert abs(doc["dt"] / 1e-3 - 1) < 1e-6  # a 1 kHz logger
    assert 1e-5 < doc["time_jitter"] < 5e-5  # measured 2.54e-5
    assert abs(doc["parameters"]["m"][0] / 95.1 - 1) < 0.05
    assert doc["input"]["columns"]["u1"] == f"vir*{EMPS_FORCE_PER_VOLT!r}"


# -- reproducible results ----------------------------------------------------------------
def test_identify_json_records_settings_versions_and_the_inputs_hash(rec, tmp_path):
    t, y, u = rec
    path = _csv(tmp_path / "d.csv", t, y, u)
    out = tmp_path / "r.json"
    rc, _, _ = _run(["identify", str(path), "--out", str(out), "--extra-integrations", "2"])
    doc = json.loads(out.read_text())
    assert rc == 0
    want = dataclasses.asdict(msd.EstimatorSettings(extra_integrations=2))
    assert doc["settings"] == want and doc["preset"] == "default" and doc["window"] is None
    assert doc["versions"]["msd_casadi"] == msd.__version__
    assert doc["versions"]["casadi"] == casadi.__version__
    assert doc["input"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert doc["dt"] == 1e-3 and doc["time_jitter"] < 1e-9 and doc["t0"] == 0.0


def test_out_dash_writes_only_the_json_to_stdout_and_quiet_prints_nothing(rec, tmp_path):
    t, y, u = rec
    path = _csv(tmp_path / "d.csv", t, y, u)
    rc, printed, err = _run(["identify", str(path), "--out", "-"])
    assert rc == 0 and err == "" and json.loads(printed)["status"] == "ok"
    assert not (tmp_path / "-").exists()
    rc, printed, err = _run(["identify", str(path), "--out", "-", "-v"])  # the report: stderr
    assert rc == 0 and json.loads(printed)["status"] == "ok" and "m1 [kg]" in err
    rc, printed, err = _run(["identify", str(path), "-q"])
    assert rc == 0 and printed == "" and err == ""
    rc, printed, _ = _run(["simulate", "--dof", "1", "--out", str(tmp_path / "s.csv"), "-q"])
    assert rc == 0 and printed == "" and (tmp_path / "s.csv").exists()
    bad = tmp_path / "bad.csv"
    bad.write_text("t,y1,u1\n0,0,0\n")
    rc, printed, err = _run(["identify", str(bad), "--out", "-"])
    assert rc == EXIT_BAD_INPUT and printed == "" and len(err.splitlines()) == 1


def test_version_option():
    proc = subprocess.run(
        [sys.executable, "-m", "msd_casadi.cli", "--version"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(Path(msd.__file__).parents[1])},
    )
    assert proc.returncode == 0
    assert proc.stdout.strip().startswith(f"msd-casadi {msd.__version__} (casadi ")


def test_parse_columns_keeps_the_order_given():
    assert list(parse_columns("u1=F,t=T,y1=X")) == ["u1", "t", "y1"]
    assert parse_columns(None) is None
