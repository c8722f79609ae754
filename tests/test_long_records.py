"""Long records and many records (issue 15, item 6).

A record streamed chunk by chunk gives the estimates of the record read
whole (bit for bit: the same Functions step by step), in memory that does
not grow with its length; the time axis is checked chunk by chunk with the
in-memory reader's rules and messages; several records are identified as a
batch with one JSON each and a summary, one bad record a row of it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi import InputError
from msd_casadi.cli import main
from msd_casadi.io import load_record, open_stream, write_csv


@pytest.fixture(scope="module")
def long_csv(tmp_path_factory):
    """A 2-DOF record of 1e5 samples at 10 kHz with 1e-5 m noise."""
    theta = msd.random_chain_theta(2, seed=4)
    rec = msd.benchmark_record(duration=10.0, n=2, theta=theta, noise_y=1e-5, seed=4, oversample=1)
    path = tmp_path_factory.mktemp("long") / "long.csv"
    write_csv(path, rec.t, rec.y, rec.u)
    return str(path)


def _identify(argv, capsys):
    code = main(argv)
    return code, capsys.readouterr()


def test_streamed_identify_equals_in_memory(long_csv, tmp_path, capsys):
    docs = {}
    for mode in ("never", "always"):
        out = tmp_path / f"{mode}.json"
        code, _ = _identify(
            ["identify", long_csv, "--window", "1", "--stream", mode, "--out", str(out)], capsys
        )
        assert code == 0
        docs[mode] = json.loads(out.read_text())
    mem, st = docs["never"], docs["always"]
    assert st["streamed"] and "excerpt" in st and "streamed" not in mem
    assert st["parameters"] == mem["parameters"]  # bit for bit
    assert [w["theta"] for w in st["windows"]] == [w["theta"] for w in mem["windows"]]
    assert st["status"] == mem["status"] == "ok" and st["t_ready"] == mem["t_ready"]
    assert st["sha256"] == mem["sha256"] if "sha256" in mem else True
    assert st["input"]["sha256"] == mem["input"]["sha256"]
    # the noise: the median of the chunks' against the whole record's
    np.testing.assert_allclose(st["noise"]["y"], mem["noise"]["y"], rtol=0.02)
    assert abs(st["residual_ratio"] / mem["residual_ratio"] - 1) < 0.05
    # the excerpt holds the reported window: the same error bars
    np.testing.assert_allclose(st["std"]["k"], mem["std"]["k"], rtol=1e-12)
    assert st["samples"] == mem["samples"] and st["dt"] == pytest.approx(mem["dt"], rel=1e-12)


def test_fit_stream_equals_fit_for_any_chunking():
    rec = msd.benchmark_record(duration=0.6, n=2, theta=msd.random_chain_theta(2, 1), seed=1)
    ref = msd.AlgebraicEstimator(window=0.1).fit(rec.t, rec.y, rec.u, verdict=False)
    for size in (333, 5000):
        parts = ((rec.y[a : a + size], rec.u[a : a + size]) for a in range(0, rec.t.size, size))
        est = msd.AlgebraicEstimator(window=0.1).fit_stream(parts, dt=ref.dt, verdict=False)
        assert np.array_equal(est.theta_, ref.theta_)
        assert len(est.windows_) == len(ref.windows_)
        assert est.t_ready_ == pytest.approx(ref.t_ready_, abs=1e-12)  # k dt, not the stamps


def _peak_mb(path):
    """Peak RSS (MB) of a child process that streams ``path`` through
    ``open_stream`` and ``fit_stream`` (with the verdict)."""
    code = (
        "import resource\n"
        "import msd_casadi as msd\n"
        "from msd_casadi.io import open_stream\n"
        f"stream = open_stream({str(path)!r})\n"
        "est = msd.AlgebraicEstimator(window=0.5, backend='jit').fit_stream(\n"
        "    ((y, u) for _, y, u in stream), stream.dt, record_every=100,\n"
        "    samples=stream.samples_estimate)\n"
        "assert est.status_ == 'ok', est.verdict_.reasons\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    return float(out.stdout.split()[-1])


def test_streamed_memory_does_not_grow_with_length(tmp_path):
    # 1e5 and 4e5 samples of a 1-DOF oscillator: read whole, the longer
    # record would hold ~0.3 KB per row more (the arrays, the per-sample
    # history, the verdict's copies): ~90 MB; streamed, only the chunk and
    # the estimator's state are held, and the windows (0.5 s: 80 of them)
    # and one row in 100 of the history grow, by well under 1 MB.  The
    # tolerance, 20 MB, is the Python heap's and the allocator's noise
    # between two processes (measured 2-6 MB)
    theta = msd.random_chain_theta(1, seed=2)
    paths = []
    for n_rows in (100_000, 400_000):
        rec = msd.benchmark_record(
            duration=(n_rows - 1) * 1e-4, n=1, theta=theta, noise_y=1e-6, seed=2, oversample=1
        )
        p = tmp_path / f"r{n_rows}.csv"
        write_csv(p, rec.t, rec.y, rec.u)
        paths.append(p)
    small, large = (_peak_mb(p) for p in paths)
    assert large - small < 20, (small, large)


def _jittered(tmp_path, gap=True, bad_line=None, jitter=0.004):
    rng = np.random.default_rng(3)
    rec = msd.benchmark_record(duration=4.0, n=1, theta=msd.random_chain_theta(1, 3), seed=3)
    t = 1.7e9 + rec.t + rng.uniform(-jitter, jitter, rec.t.size) * 1e-4
    keep = np.ones(t.size, bool)
    if gap:
        keep[25_000:25_004] = False  # a gap of 5 steps
    path = tmp_path / "jit.csv"
    write_csv(path, t[keep], rec.y[keep], rec.u[keep])
    if bad_line is not None:
        lines = path.read_text().splitlines(keepends=True)
        lines[bad_line] = lines[bad_line].replace(",", ",x", 1)
        path.write_text("".join(lines))
    return path


def test_stream_checks_the_time_axis_as_the_in_memory_reader(tmp_path):
    path = _jittered(tmp_path)
    rec = load_record(path)
    stream = open_stream(path, chunk=8192)
    sizes = {}
    for seg, y, _ in stream:
        sizes[seg] = sizes.get(seg, 0) + y.shape[0]
    assert [tuple(s) for s in stream.segments] == list(rec.segments)
    assert list(sizes.values()) == [b - a for a, b in rec.segments]
    assert stream.t0 == rec.t0 and stream.sha256 == rec.sha256
    assert stream.dt_fitted == pytest.approx(rec.dt, rel=1e-12)
    assert stream.dt == pytest.approx(rec.dt, rel=1e-7)  # the lead's fit
    assert stream.time_jitter == pytest.approx(rec.time_jitter, rel=0.05)


def test_stream_refuses_what_the_reader_refuses_with_its_message(tmp_path):
    path = _jittered(tmp_path, gap=False, jitter=0.03)  # 3 % of the step
    with pytest.raises(InputError) as mem:
        load_record(path)
    with pytest.raises(InputError) as st:
        for _ in open_stream(path, chunk=8192):
            pass
    for text in (str(mem.value), str(st.value)):
        assert "time is not uniformly sampled" in text and "give --fs HZ" in text


def test_a_bad_row_deep_in_a_long_file_names_its_line(tmp_path, capsys):
    path = _jittered(tmp_path, bad_line=30_001)
    code, cap = _identify(["identify", str(path), "--stream", "always"], capsys)
    assert code == 2
    assert "line 30002: non-numeric value" in cap.err and cap.err.count("\n") == 1


def test_streamed_gaps_give_the_segments_of_the_in_memory_path(tmp_path, capsys):
    path = _jittered(tmp_path)
    docs = {}
    for mode in ("never", "always"):
        out = tmp_path / f"{mode}.json"
        code, _ = _identify(
            ["identify", str(path), "--window", "0.5", "--stream", mode, "--out", str(out)],
            capsys,
        )
        assert code in (0, 4)
        docs[mode] = json.loads(out.read_text())
    mem, st = docs["never"], docs["always"]
    assert [s["samples"] for s in st["segments"]] == [s["samples"] for s in mem["segments"]]
    assert st["segment"] == mem["segment"]
    np.testing.assert_allclose(
        st["parameters"]["k"], mem["parameters"]["k"], rtol=1e-6
    )  # dt from the lead: 1e-9 relative here


def _records(folder, n=3):
    folder.mkdir()
    for i in range(n):
        rec = msd.benchmark_record(
            duration=0.5, n=2, theta=msd.random_chain_theta(2, i), noise_y=1e-5, seed=i,
            oversample=1,
        )  # fmt: skip
        write_csv(folder / f"r{i}.csv", rec.t, rec.y, rec.u)
    (folder / "bad.csv").write_text("t,y1,y2,u1,u2\n0,1,2,3,4\n")  # too few samples
    (folder / "notes.md").write_text("not a record\n")
    return folder


def test_many_records_one_json_each_and_a_summary(tmp_path, capsys):
    src = _records(tmp_path / "in")
    out = tmp_path / "out"
    code, cap = _identify(
        ["identify", str(src), "--window", "0.5", "--out-dir", str(out), "--jobs", "2"], capsys
    )
    assert code == 2  # the gravest: the bad record's bad input
    summary = json.loads((out / "summary.json").read_text())
    rows = {os.path.basename(r["record"]): r for r in summary["records"]}
    assert set(rows) == {"bad.csv", "r0.csv", "r1.csv", "r2.csv"}
    assert (
        rows["bad.csv"]["status"] == "bad_input" and "too few samples" in rows["bad.csv"]["message"]
    )
    for i in range(3):
        assert rows[f"r{i}.csv"]["status"] == "ok"
        doc = json.loads((out / f"r{i}.json").read_text())
        assert doc["status"] == "ok" and doc["input"]["path"].endswith(f"r{i}.csv")
    assert not (out / "bad.json").exists()
    assert (out / "summary.csv").read_text().count("\n") == 5
    assert "bad_input" in cap.out
    # nothing existing is overwritten: the batch refuses before computing
    before = (out / "r0.json").read_text()
    code, cap = _identify(["identify", str(src), "--out-dir", str(out)], capsys)
    assert code == 2 and "refusing to overwrite" in cap.err
    assert (out / "r0.json").read_text() == before


def test_batch_exit_code_is_the_gravest_record(tmp_path, capsys):
    src = _records(tmp_path / "in", n=2)
    os.remove(src / "bad.csv")
    code, _ = _identify(
        ["identify", str(src / "r0.csv"), str(src / "r1.csv"), "--out-dir", str(tmp_path / "o"),
         "--jobs", "1"],
        capsys,
    )  # fmt: skip
    assert code == 0
    code, cap = _identify(["identify", str(src / "r0.csv"), str(src / "r1.csv")], capsys)
    assert code == 2 and "--out-dir" in cap.err
    code, cap = _identify(
        ["identify", str(src), "--out-dir", str(tmp_path / "o2"), "--out", "x.json"], capsys
    )
    assert code == 2 and "--out is for one record" in cap.err


def test_batch_on_a_dask_cluster(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    src = _records(tmp_path / "in", n=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False) as cluster:
        code, _ = _identify(
            ["identify", str(src), "--out-dir", str(tmp_path / "o"), "--scheduler",
             cluster.scheduler_address],
            capsys,
        )  # fmt: skip
    assert code == 2
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert sorted(r["status"] for r in summary["records"]) == ["bad_input", "ok", "ok"]
