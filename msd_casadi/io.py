"""Reading and writing records: CSV ``t,y1..yN,u1..uN`` (SI units) or NPZ."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import tempfile

import numpy as np

from .errors import InputError, as_floats

__all__ = [
    "read_record",
    "write_csv",
    "write_json",
    "check_record",
    "check_outputs",
    "UNIFORM_TIME_RTOL",
]

#: Relative tolerance on the sample spacing of a record.
UNIFORM_TIME_RTOL = 1e-6


def read_record(path):
    """Read a record from a CSV or NPZ file, checked.

    Parameters
    ----------
    path : str or os.PathLike
        A CSV with header ``t,y1..yN,u1..uM`` (SI units), or an NPZ (by its
        ``.npz`` suffix) with arrays ``t`` (N,), ``y`` (N, n) and ``u``
        (N, m).

    Returns
    -------
    tuple of numpy.ndarray
        ``(t, y, u)`` as :func:`check_record` returns them.

    Raises
    ------
    InputError
        With a one-line message for an unreadable file, a bad header, ragged
        rows, non-numeric values, NaN/Inf, a bad time axis or too few
        samples.

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from msd_casadi.io import read_record, write_csv
    >>> t = np.arange(10) * 1e-3
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = os.path.join(tmp, "data.csv")
    ...     write_csv(path, t, np.sin(t)[:, None], np.cos(t)[:, None])
    ...     t2, y, u = read_record(path)
    >>> bool(np.array_equal(t2, t)), y.shape, u.shape
    (True, (10, 1), (10, 1))
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InputError(f"cannot read {path}: it is a directory, not a record file")
    if not os.path.isfile(path):
        raise InputError(f"cannot read {path}: no such file")
    if path.lower().endswith(".npz"):
        t, y, u = _read_npz(path)
    else:
        t, y, u = _read_csv(path)
    t, y, u, _ = check_record(t, y, u)
    return t, y, u


def _read_npz(path):
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("t", "y", "u") if k not in data.files]
            if missing:
                raise InputError(
                    f"{path}: missing array(s) {', '.join(missing)} "
                    f"(found {', '.join(data.files) or 'none'}); expected t, y, u"
                )
            return data["t"], data["y"], data["u"]
    except InputError:
        raise
    except Exception as exc:  # zipfile/pickle/format errors of all kinds
        raise InputError(f"cannot read {path} as NPZ: {exc}") from None


def _read_csv(path):
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # a BOM is not a column
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{path} is empty")
    header = [c.strip() for c in rows[0]]
    n, m = _parse_header(header, path)
    width = len(header)
    data = np.empty((len(rows) - 1, width))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != width:
            raise InputError(f"{path} line {i}: {len(row)} columns, the header has {width}")
        try:
            data[i - 2] = [float(c) for c in row]
        except ValueError:
            raise InputError(f"{path} line {i}: non-numeric value") from None
    return data[:, 0], data[:, 1 : 1 + n], data[:, 1 + n : 1 + n + m]


def _parse_header(header, path):
    if not header or header[0] != "t":
        raise InputError(
            f"{path}: the first column must be 't', got {header[0]!r}"
            if header
            else f"{path}: empty header"
        )
    ys, us = [], []
    for name in header[1:]:
        mt = re.fullmatch(r"([yu])(\d+)", name)
        if not mt:
            raise InputError(f"{path}: unexpected column {name!r}; expected t,y1..yN,u1..uM")
        (ys if mt.group(1) == "y" else us).append(int(mt.group(2)))
    if not ys:
        raise InputError(f"{path}: no position columns y1..yN")
    if not us:
        raise InputError(f"{path}: no force columns u1..uM")
    if header[1:] != [f"y{i}" for i in range(1, len(ys) + 1)] + [
        f"u{i}" for i in range(1, len(us) + 1)
    ]:
        raise InputError(
            f"{path}: columns must be t,y1..y{len(ys)},u1..u{len(us)} in order, "
            f"got {','.join(header)}"
        )
    return len(ys), len(us)


def write_csv(path, t, y, u):
    """Write a record as CSV ``t,y1..yN,u1..uM`` with full double precision.

    The file is written under a temporary name and renamed, so a failure
    leaves no partial file.

    Parameters
    ----------
    path : str or os.PathLike
        Output file.
    t : array_like (N,)
        Sample times, s.
    y : array_like (N, n)
        Positions, m.
    u : array_like (N, m)
        Forces, N.
    """
    t = as_floats(t, "t").reshape(-1)
    y, u = (a[:, None] if a.ndim == 1 else a for a in (as_floats(y, "y"), as_floats(u, "u")))
    if y.ndim != 2 or u.ndim != 2 or not t.size == y.shape[0] == u.shape[0]:
        raise InputError(
            f"t, y and u must be (N,), (N, n) and (N, m), got shapes {t.shape}, {y.shape}, {u.shape}"
        )
    header = (
        ["t"] + [f"y{i + 1}" for i in range(y.shape[1])] + [f"u{i + 1}" for i in range(u.shape[1])]
    )
    data = np.column_stack([t, y, u])
    with _atomic(path) as fh:
        np.savetxt(fh, data, delimiter=",", header=",".join(header), comments="", fmt="%.17g")


def write_json(path, obj):
    """Write JSON atomically (no partial file on failure).

    Parameters
    ----------
    path : str or os.PathLike
        Output file.
    obj : object
        JSON-serialisable object; NaN and Inf are refused (``ValueError``),
        as JSON has no spelling for them.
    """
    with _atomic(path) as fh:
        json.dump(obj, fh, indent=2, allow_nan=False)
        fh.write("\n")


@contextlib.contextmanager
def _atomic(path):
    """A text file open for writing under a temporary name beside ``path``,
    renamed to ``path`` when the block succeeds and removed whatever fails
    (so a failure leaves neither a partial file nor a temporary one)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600: the usual mode instead
        with os.fdopen(fd, "w") as fh:
            yield fh
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_outputs(files=(), folders=(), inputs=(), figures=()):
    """Check output paths before anything is computed.

    Parameters
    ----------
    files : iterable of str or None
        Files to be written (None entries are skipped).
    folders : iterable of str or None
        Folders to be written into (created if missing).
    inputs : iterable of str or None
        Files read: no output may be one of them.
    figures : iterable of str or None
        Figure files among ``files``: their extension must be a format
        matplotlib writes.

    Raises
    ------
    InputError
        An output that is an input, a directory where a file is meant, a
        file where a folder is meant, a missing parent directory, two outputs
        on one path, or a figure format matplotlib does not write; the message
        names the path.
    """
    files = [os.fspath(f) for f in files if f is not None]
    folders = [os.fspath(f) for f in folders if f is not None]
    inputs = [os.fspath(f) for f in inputs if f is not None]
    for path in folders:  # first: a file where a folder is meant is the clearer message
        if os.path.exists(path) and not os.path.isdir(path):
            raise InputError(f"cannot write into {path}: it is a file, a directory is needed")
    made = {os.path.realpath(f) for f in folders}  # created if missing
    seen = {}
    for path in files + folders:
        key = os.path.realpath(path)
        if key in seen:
            raise InputError(f"{path} is given for two outputs ({seen[key]} and {path})")
        seen[key] = path
        for src in inputs:
            if key == os.path.realpath(src) or (
                os.path.exists(path) and os.path.exists(src) and os.path.samefile(path, src)
            ):
                raise InputError(f"refusing to write {path}: it is the input file {src}")
        parent = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(parent) and os.path.realpath(parent) not in made:
            raise InputError(f"cannot write {path}: directory {parent} does not exist")
    for path in files:
        if os.path.isdir(path):
            raise InputError(f"cannot write {path}: it is a directory, a file name is needed")
    figures = [os.fspath(f) for f in figures if f is not None]
    if figures:
        from matplotlib.figure import Figure

        formats = Figure().canvas.get_supported_filetypes()
        for path in figures:
            ext = os.path.splitext(path)[1].lower().lstrip(".")
            if ext not in formats:
                raise InputError(
                    f"cannot write the figure {path}: unknown format {ext or '(none)'!r}; "
                    f"use one of {', '.join(sorted(formats))}"
                )


def check_record(t, y, u):
    """Validate a record and return it as float arrays with its sample time.

    Parameters
    ----------
    t : array_like (N,)
        Sample times, s: strictly increasing, uniform to
        :data:`UNIFORM_TIME_RTOL` relative.
    y : array_like (N, n) or (N,)
        Positions, m.
    u : array_like (N, m) or (N,)
        Forces, N.

    Returns
    -------
    t : numpy.ndarray (N,)
        Times.
    y : numpy.ndarray (N, n)
        Positions.
    u : numpy.ndarray (N, m)
        Forces.
    dt : float
        Mean sample time, s.

    Raises
    ------
    InputError
        Naming the problem: shapes, fewer than 8 samples, NaN/Inf (with the
        first bad sample), time not increasing or not uniform.

    Examples
    --------
    >>> import numpy as np
    >>> from msd_casadi.io import check_record
    >>> t, y, u, dt = check_record(np.arange(8) * 0.5, np.zeros(8), np.zeros((8, 2)))
    >>> y.shape, u.shape, dt
    ((8, 1), (8, 2), 0.5)
    >>> check_record(np.arange(8) * 0.5, np.full(8, np.nan), np.zeros(8))
    Traceback (most recent call last):
    ...
    msd_casadi.errors.InputError: y contains NaN or Inf (first at sample 0)
    """
    try:
        t = np.asarray(t, dtype=float)
        y = np.asarray(y, dtype=float)
        u = np.asarray(u, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"t, y and u must be numeric arrays ({exc})") from None
    if t.ndim != 1:
        raise InputError(f"t must be one-dimensional, got shape {t.shape}")
    y = y[:, None] if y.ndim == 1 else y
    u = u[:, None] if u.ndim == 1 else u
    if y.ndim != 2 or u.ndim != 2:
        raise InputError(f"y and u must be (N, n) arrays, got shapes {y.shape} and {u.shape}")
    if y.shape[0] != t.size or u.shape[0] != t.size:
        raise InputError(f"t has {t.size} samples but y has {y.shape[0]} and u has {u.shape[0]}")
    if t.size < 8:
        raise InputError(f"too few samples: {t.size} (at least 8 are needed)")
    for name, arr in (("t", t), ("y", y), ("u", u)):
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise InputError(f"{name} contains NaN or Inf (first at sample {row})")
    d = np.diff(t)
    if np.any(d <= 0):
        row = int(np.argmax(d <= 0)) + 1
        raise InputError(
            f"time is not strictly increasing (at sample {row}: t = {float(t[row])!r})"
        )
    dt = (t[-1] - t[0]) / (t.size - 1)
    dev = np.max(np.abs(d - dt))
    if dev > UNIFORM_TIME_RTOL * dt:
        row = int(np.argmax(np.abs(d - dt))) + 1
        raise InputError(
            f"time is not uniformly sampled: step at sample {row} is {float(d[row - 1])!r} s, "
            f"mean {float(dt)!r} s (tolerance {UNIFORM_TIME_RTOL:g} relative)"
        )
    return t, y, u, float(dt)
