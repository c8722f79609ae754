"""Fuzz of the record reader and of ``msd-casadi identify`` (issue 16, item 4).

Seeded random inputs derived from a good record: random bytes, truncations,
other headers (BOM, wrong names, missing columns), single values replaced by
1e300, subnormals, NaN, Inf, empty or malformed fields, the time axis scaled
(ms, epoch-like, 1e300), a column scaled to 0, subnormal or huge.  Whatever
the input, the reader raises :class:`InputError` or returns a record, and the
command line exits 0, 2, 3 or 4 with at most one line on stderr: never a
traceback, never an output file after a refusal, never a temporary file.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import random

import numpy as np
import pytest

from msd_casadi import InputError
from msd_casadi.cli import main
from msd_casadi.io import load_record, read_record

#: Inputs per family; six families (CLI: 6 x 100 = 600 runs, reader: 6 x 300 = 1800).
CLI_ROUNDS = 100
READER_ROUNDS = 300
#: Inputs per family with options; three families (CLI: 3 x 40 = 120, reader: 3 x 150 = 450).
OPTION_CLI_ROUNDS = 40
OPTION_READER_ROUNDS = 150


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    path = folder / "good.csv"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["simulate", "--dof", "2", "--duration", "0.05", "--out", str(path)]) == 0
    return path.read_text().splitlines()


def _inputs(lines, rng):
    """One input of each family (bytes)."""
    text = "\n".join(lines)
    yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))
    yield text[: rng.randrange(len(text))].encode()
    header = rng.choice(
        ["t,y1,y2,u1,u2", "\ufefft,y1,y2,u1,u2", "t,y1,u1", "time,x1,F1", "t,y1,y2,u1", "", "t"]
    )
    yield "\n".join([header, *lines[1:]]).encode()
    rows = [r.split(",") for r in lines[1:]]
    k, j = rng.randrange(len(rows)), rng.randrange(len(rows[0]))
    rows[k][j] = rng.choice(
        ["1e300", "-1e300", "5e-324", "nan", "inf", "", "1e-310", "0x10", "1,2"]
    )
    yield "\n".join([lines[0], *(",".join(r) for r in rows)]).encode()
    scale = rng.choice([1e-3, 1e3, 1.7e9, 1e-9, 1e300])
    rows = [r.split(",") for r in lines[1:]]
    yield "\n".join(
        [lines[0], *(",".join([repr(float(r[0]) * scale), *r[1:]]) for r in rows)]
    ).encode()
    factor, col = rng.choice([0.0, 1e-300, 1e300, 1e10]), rng.randrange(1, 5)
    rows = [
        ",".join(v if i != col else repr(float(v) * factor) for i, v in enumerate(r.split(",")))
        for r in lines[1:]
    ]
    yield "\n".join([lines[0], *rows]).encode()


def _with_options(lines, rng):
    """One input of each option family: (bytes, options of identify, keywords of the reader)."""
    header = lines[0].split(",")
    rows = [r.split(",") for r in lines[1:]]
    # 1. columns renamed, shuffled, a text column added; a random (sometimes wrong) mapping
    new = {
        h: rng.choice(["", "pos ", "F_", "ch"]) + h.upper() + str(rng.randrange(9)) for h in header
    }
    order = list(range(len(header)))
    rng.shuffle(order)
    text = [",".join([new[header[i]] for i in order] + ["state"])]
    text += [",".join([r[i] for i in order] + [rng.choice(["OK", "ok", "1"])]) for r in rows]
    pairs = [f"{h}={new[h]}" for h in header]
    change = rng.randrange(7)
    if change == 1:
        pairs.pop(rng.randrange(len(pairs)))  # t, a position or a force left unmapped
    elif change == 2:
        pairs.append(rng.choice(["a1=state", "v2=state", "x1=state", "y9=state", "u1=nope"]))
    elif change == 3:
        k = rng.randrange(1, len(pairs))
        pairs[k] += rng.choice(["*1e-3", "*2", "*-1", "*inf", "*abc", "*"])
    elif change == 4:
        pairs[rng.randrange(len(pairs))] += "=" + rng.choice(["", "x", "state"])
    rng.shuffle(pairs)
    columns = ",".join(pairs)
    yield "\n".join(text).encode(), ["--columns", columns], {"columns": columns}
    # 2. another delimiter, announced or not (sometimes wrongly)
    sep = rng.choice([";", "\t", " ", "  ", "|"])
    body = "\n".join(sep.join(r) for r in [header, *rows])
    if rng.random() < 0.3:
        body = "# exported " + sep.join(header) + "\r\n" + body.replace("\n", "\r\n")
    given = rng.choice([None, sep, ",", "tab", "space", "semicolon", "x", "12"])
    opts = [] if given is None else ["--delimiter", given]
    yield body.encode(), opts, {"delimiter": given}
    # 3. stamps with jitter, an epoch origin, gaps; sometimes --fs
    t = [float(r[0]) for r in rows]
    dt = t[1] - t[0]
    amp = rng.choice([0.0, 1e-3, 5e-3, 9e-3, 2e-2, 3e-2])
    origin = rng.choice([0.0, 1.7e9, 3600.0])
    keep = [k for k in range(len(rows)) if rng.random() > rng.choice([0.0, 0.0, 0.01, 0.2])]
    stamps = [origin + t[k] + amp * dt * rng.uniform(-1, 1) for k in keep]
    text = [lines[0]] + [",".join([repr(s), *rows[k][1:]]) for s, k in zip(stamps, keep)]
    fs = rng.choice([None, None, None, 1 / dt, 0.5 / dt])
    opts = [] if fs is None else ["--fs", repr(fs)]
    yield "\n".join(text).encode(), opts, {"fs": fs}


def test_reader_refuses_or_reads_every_input_with_options(good, tmp_path):
    rng = random.Random(20261217)
    path = tmp_path / "in.csv"
    tried = read = 0
    for _ in range(OPTION_READER_ROUNDS):
        for data, _, kwargs in _with_options(good, rng):
            path.write_bytes(data)
            tried += 1
            try:
                rec = load_record(path, **kwargs)
            except InputError as exc:
                assert "\n" not in str(exc) and "np.float64" not in str(exc), str(exc)
                continue
            read += 1
            assert rec.y.shape[0] == rec.u.shape[0] == rec.t.size and rec.time_jitter <= 0.01
            assert rec.segments[0][0] == 0 and rec.segments[-1][1] == rec.t.size
            assert np.all(np.diff(rec.t) > 0)
    assert tried == 3 * OPTION_READER_ROUNDS and 0 < read < tried


def test_identify_with_options_never_crashes_nor_writes_on_refusal(good, tmp_path):
    rng = random.Random(1217)
    data, out = tmp_path / "in.csv", tmp_path / "out.json"
    codes = {}
    for _ in range(OPTION_CLI_ROUNDS):
        for raw, opts, _ in _with_options(good, rng):
            data.write_bytes(raw)
            if out.exists():
                out.unlink()
            rc, msg = _identify([str(data), "--out", str(out), *opts])
            codes[rc] = codes.get(rc, 0) + 1
            _check_outcome(rc, msg, out, tmp_path)
            if rc in (0, 4):
                doc = json.loads(out.read_text())
                assert doc["time_jitter"] <= 0.01 and doc["segments"]
    assert sum(codes.values()) == 3 * OPTION_CLI_ROUNDS
    assert codes.get(0, 0) > 0 and codes.get(2, 0) > 0


def _identify(argv):
    """``msd-casadi identify ARGV``: the exit code and the lines on stderr."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["identify", *argv])
    return rc, err.getvalue().strip().splitlines()


def _check_outcome(rc, msg, out, folder):
    assert rc in (0, 2, 3, 4), (rc, msg)
    assert len(msg) <= 1 and not any("Traceback" in m or "np.float64" in m for m in msg)
    if rc == 0:
        assert json.loads(out.read_text())["status"] == "ok"
    elif rc in (2, 3):
        assert not out.exists(), (rc, msg)
    else:  # an estimate, flagged: the JSON says why
        doc = json.loads(out.read_text())
        assert doc["status"] in ("implausible", "mismatch") and doc["reason_codes"]
    assert not [f for f in os.listdir(folder) if f.endswith(".tmp")]


def test_reader_refuses_or_reads_every_input(good, tmp_path):
    rng = random.Random(20261216)
    path = tmp_path / "in.csv"
    tried = read = 0
    for _ in range(READER_ROUNDS):
        for data in _inputs(good, rng):
            path.write_bytes(data)
            tried += 1
            try:
                t, y, u = read_record(path)
            except InputError as exc:
                assert "\n" not in str(exc) and "np.float64" not in str(exc), str(exc)
                continue
            read += 1
            assert t.ndim == 1 and y.shape[0] == u.shape[0] == t.size
    assert tried == 6 * READER_ROUNDS and 0 < read < tried


def test_identify_never_crashes_nor_writes_on_refusal(good, tmp_path):
    rng = random.Random(1216)
    data, out = tmp_path / "in.csv", tmp_path / "out.json"
    codes = {}
    for _ in range(CLI_ROUNDS):
        for raw in _inputs(good, rng):
            data.write_bytes(raw)
            if out.exists():
                out.unlink()
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = main(["identify", str(data), "--out", str(out)])
            msg = err.getvalue().strip().splitlines()
            codes[rc] = codes.get(rc, 0) + 1
            assert rc in (0, 2, 3, 4), (rc, msg)
            assert len(msg) <= 1 and not any("Traceback" in m or "np.float64" in m for m in msg)
            if rc == 0:
                assert json.loads(out.read_text())["status"] == "ok"
            elif rc in (2, 3):
                assert not out.exists(), (rc, msg)
            else:  # an estimate, flagged: the JSON says why
                doc = json.loads(out.read_text())
                assert doc["status"] in ("implausible", "mismatch") and doc["reason_codes"]
            assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    assert sum(codes.values()) == 6 * CLI_ROUNDS
    assert codes.get(0, 0) > 0 and codes.get(2, 0) > 0  # both outcomes were exercised
