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

import pytest

from msd_casadi import InputError
from msd_casadi.cli import main
from msd_casadi.io import read_record

#: Inputs per family; six families (CLI: 6 x 100 = 600 runs, reader: 6 x 300 = 1800).
CLI_ROUNDS = 100
READER_ROUNDS = 300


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
