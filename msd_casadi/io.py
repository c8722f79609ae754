"""Reading and writing records.

A record is sample times ``t`` (s), positions ``y<i>`` (m) and forces
``u<j>`` (N).  :func:`load_record` reads one from a CSV (or any delimited
text), an NPZ, a MATLAB ``.mat`` (v5/v7, with scipy) or a table object
(a pandas DataFrame, or anything with ``.columns`` and ``[name]``), maps
the file's column names to these with ``columns`` and checks the time axis:

- **Columns.** Without a mapping the header must be ``t,y1..yN,u1..uM`` in
  that order.  ``columns="t=TIME,y1=pos_a,u1=F"`` (or a dict) takes the
  named columns and ignores the others; ``u1=vir*35.15`` also scales a
  column (e.g. volts to newtons, mm to m).  ``a<i>`` (acceleration) and
  ``v<i>`` (velocity) are reserved and not supported yet.
- **Text.** ``#`` comment lines and trailing comments, blank lines, a UTF-8
  byte-order mark, CRLF or CR line ends; the delimiter is ``,``, ``;``, tab
  or whitespace, taken from the header unless given.  The CSV is read in
  blocks of :data:`CSV_BLOCK` lines into one preallocated float64 array of
  the columns used (memory about that array plus one block).
- **Time.** Stamps as loggers write them: each within :data:`TIME_JITTER_TOL`
  (1 %) of the step from a uniform grid, which a least-squares fit finds
  (one step for the whole record, one offset per segment); the first stamp
  ``t0`` is subtracted before anything else, so epoch times work.  A step
  of two samples or more is a gap: the record is split into segments,
  never interpolated.  ``fs`` takes the samples as uniform at that rate
  instead (and replaces a missing time column).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import tempfile
import warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, as_floats

__all__ = [
    "MeasuredRecord",
    "load_record",
    "parse_columns",
    "read_record",
    "write_csv",
    "write_json",
    "check_record",
    "check_outputs",
    "UNIFORM_TIME_RTOL",
    "TIME_JITTER_TOL",
    "CSV_BLOCK",
    "open_stream",
    "RecordStream",
    "STREAM_MIN_BYTES",
]

#: Relative tolerance on the sample spacing of a record given to the estimator.
UNIFORM_TIME_RTOL = 1e-6

#: Largest deviation of a time stamp from the fitted uniform grid, relative to the step.
TIME_JITTER_TOL = 0.01

#: Lines of a CSV parsed at a time.
CSV_BLOCK = 65536

_TARGET = re.compile(r"([tyuav])(\d*)")
_DELIMITERS = {"comma": ",", "semicolon": ";", "tab": "\t", "\\t": "\t", "space": None}
_OPTION_HINT = "map other names with --columns (Python: columns=), e.g. t=TIME,y1=POS,u1=FORCE"


@dataclass(frozen=True)
class MeasuredRecord:
    """A record as read and checked by :func:`load_record`.

    Parameters
    ----------
    t : numpy.ndarray (N,)
        Sample times from the first sample, s: the stamps less ``t0`` when
        they are uniform to :data:`UNIFORM_TIME_RTOL` without gaps, otherwise
        the fitted grid (each segment uniform at ``dt``).
    y : numpy.ndarray (N, n)
        Measured signals: per carriage its position (m), velocity (m/s) or
        acceleration (m/s^2), as :attr:`sensors` says.
    u : numpy.ndarray (N, m)
        Forces, N.
    dt : float
        Sample time, s (the fitted grid's step, or ``1 / fs``).
    t0 : float
        The first time stamp as read, s (0 when ``fs`` replaced the times).
    time_jitter : float
        Largest ``|stamp - grid| / dt`` (0 when ``fs`` replaced the times).
    segments : tuple of (int, int)
        ``(start, stop)`` sample ranges without gaps, in order.
    source : str or None
        The file read (None for a table object).
    sha256 : str or None
        SHA-256 of the file's bytes (None for a table object).
    columns : dict
        Each record name (``t``, ``y1`` ...) and the source column it came
        from (with its scale, as given).
    delimiter : str or None
        The CSV delimiter used (None: whitespace, or not a CSV).
    on_grid : bool
        True when ``t`` is the fitted grid, False when it is the stamps
        (less ``t0``) or ``k / fs``.
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    dt: float
    t0: float = 0.0
    time_jitter: float = 0.0
    segments: tuple = ()
    source: str | None = None
    sha256: str | None = None
    columns: dict = field(default_factory=dict)
    delimiter: str | None = None
    on_grid: bool = False

    @property
    def samples(self) -> int:
        """Number of samples N."""
        return int(self.t.size)

    @property
    def sensors(self) -> tuple:
        """Per carriage what its column measures, from the names read.

        ``"y"`` (``y<i>``, position, m), ``"v"`` (velocity, m/s), ``"a"``
        (acceleration, m/s^2) or ``"-"`` (no column); :attr:`y` holds the
        measured carriages' columns in order.  An array ``y`` of an NPZ or
        MAT file holds positions.
        """
        kinds = _sensor_kinds(list(self.columns), "the record")
        return kinds if kinds else ("y",) * self.y.shape[1]

    def segment(self, i: int):
        """Segment ``i`` as ``(t, y, u)``, its time from its own first sample.

        Parameters
        ----------
        i : int
            Index into :attr:`segments`.

        Returns
        -------
        tuple of numpy.ndarray
            ``t`` (uniform: ``k dt`` on the fitted grid, or the stamps less
            the segment's first), ``y`` and ``u`` (views of the record).
        """
        a, b = self.segments[i]
        t = np.arange(b - a) * self.dt if self.on_grid else self.t[a:b] - self.t[a]
        return t, self.y[a:b], self.u[a:b]

    def segments_info(self) -> list[dict]:
        """The segments for a JSON record.

        Returns
        -------
        list of dict
            One dictionary per segment: ``t_start``, ``t_end`` (s from the
            first sample) and ``samples``.
        """
        return [
            {"t_start": float(self.t[a]), "t_end": float(self.t[b - 1]), "samples": int(b - a)}
            for a, b in self.segments
        ]


def parse_columns(columns) -> dict | None:
    """The column mapping ``{name: (column, scale)}`` of ``columns``.

    Parameters
    ----------
    columns : str, dict or None
        ``"t=TIME,y1=pos_a,u1=F*35.15"`` or ``{"t": "TIME", ...}``; a
        trailing ``*FACTOR`` multiplies that column by FACTOR (a column
        whose full name contains ``*`` is found first).  None: no mapping.

    Returns
    -------
    dict or None
        Record name -> (source column, scale text or None), in the order
        given.

    Raises
    ------
    InputError
        A name that is not ``t``, ``y<i>``, ``v<i>``, ``a<i>`` or ``u<j>``,
        an entry without ``=``, a name given twice, two sensors on one
        carriage, or forces not numbered 1..m without holes (a carriage
        without a sensor is allowed: the estimator says what it then cannot
        identify).

    Examples
    --------
    >>> from msd_casadi.io import parse_columns
    >>> parse_columns("t=Time (s), y1=x_a, u1=F")
    {'t': ('Time (s)', None), 'y1': ('x_a', None), 'u1': ('F', None)}
    """
    if columns is None:
        return None
    if isinstance(columns, str):
        pairs = []
        for item in columns.split(","):
            if not item.strip():
                continue
            if "=" not in item:
                raise InputError(
                    f"--columns entry {item.strip()!r} has no '=': write NAME=COLUMN, "
                    "e.g. t=TIME,y1=pos_a,u1=F"
                )
            key, value = item.split("=", 1)
            pairs.append((key.strip(), value.strip()))
    elif isinstance(columns, dict):
        pairs = [(str(k).strip(), str(v).strip()) for k, v in columns.items()]
    else:
        raise InputError(f"columns must be a string or a dict, got {type(columns).__name__}")
    if not pairs:
        raise InputError("--columns is empty: write NAME=COLUMN, e.g. t=TIME,y1=pos_a,u1=F")
    out = {}
    for key, value in pairs:
        mt = _TARGET.fullmatch(key)
        if not mt or (mt.group(1) == "t") != (mt.group(2) == "") or mt.group(2)[:1] == "0":
            raise InputError(
                f"--columns: unknown name {key!r}; the names are t, y<i> (position, m), "
                "v<i> (velocity, m/s) or a<i> (acceleration, m/s^2) per carriage i, and "
                "u1..uM (force, N)"
            )
        if key in out:
            raise InputError(f"--columns names {key} twice")
        if not value:
            raise InputError(f"--columns: {key} maps to an empty column name")
        out[key] = (value, None)
    idx = sorted(int(k[1:]) for k in out if k[0] == "u")
    if idx and idx != list(range(1, len(idx) + 1)):
        missing = sorted(set(range(1, max(idx) + 1)) - set(idx))
        raise InputError(
            f"--columns maps {', '.join(f'u{i}' for i in idx)} but not "
            f"{', '.join(f'u{i}' for i in missing)}: number them from 1 without holes"
        )
    _sensor_kinds(list(out), "--columns")  # one sensor per carriage
    return out


def _sensor_kinds(names, where) -> tuple:
    """Per carriage the kind of its column among ``names`` (``y<i>`` position,
    ``v<i>`` velocity, ``a<i>`` acceleration; ``-``: none), carriages 1..the
    largest index; InputError for two sensors on one carriage."""
    seen: dict = {}
    for nm in names:
        mt = re.fullmatch(r"([yva])([1-9]\d*)", nm)
        if not mt:
            continue
        i = int(mt.group(2))
        if i in seen:
            raise InputError(
                f"{where}: carriage {i} has two sensors ({seen[i]}{i} and {nm}); "
                "give one column per carriage"
            )
        seen[i] = mt.group(1)
    return tuple(seen.get(i, "-") for i in range(1, max(seen, default=0) + 1))


def _resolve(names, mapping, fs, where, ordered=True):
    """Which source column gives each record name.

    Returns ``(t, ys, us)``: each an entry ``(index into names, scale)``
    (``t`` None when ``fs`` replaces it or there is none)."""
    if mapping is None:
        return _strict(names, fs, where, ordered)
    found = {}
    for key, (col, _) in mapping.items():
        scale = None
        hits = [i for i, nm in enumerate(names) if nm == col]
        if not hits and "*" in col:
            base, factor = col.rsplit("*", 1)
            try:
                scale = float(factor)
            except ValueError:
                scale = None
            if scale is not None and not math.isfinite(scale):
                raise InputError(f"--columns {key}={col}: the scale must be a finite number")
            if scale is not None:
                hits = [i for i, nm in enumerate(names) if nm == base.strip()]
                col = base.strip()
        if not hits:
            raise InputError(
                f"{where}: no column {col!r} (for {key}); the columns are {_list_names(names)}"
            )
        if len(hits) > 1:
            raise InputError(f"{where}: {len(hits)} columns are named {col!r} (for {key})")
        found[key] = (hits[0], scale)
    kinds = _sensor_kinds(list(found), where)
    ys = [found[f"{k}{i + 1}"] for i, k in enumerate(kinds) if k != "-"]
    us = [found[f"u{j}"] for j in range(1, 1 + sum(k[0] == "u" for k in found))]
    if not ys:
        raise InputError(
            f"{where}: --columns maps no sensor y1, v1 or a1 (position m, velocity m/s, "
            "acceleration m/s^2)"
        )
    if not us:
        raise InputError(f"{where}: --columns maps no force u1 (a column of forces, N)")
    t = found.get("t")
    if t is None and fs is None:
        raise InputError(f"{where}: --columns maps no time t: map t=COLUMN or give --fs HZ")
    return (None if fs is not None else t), ys, us


def _strict(names, fs, where, ordered):
    """The header ``t,y1..yN,u1..uM`` exactly (``t`` optional with ``fs``); each
    ``y<i>`` may be ``v<i>`` (velocity) or ``a<i>`` (acceleration) instead."""
    if not names or all(not nm for nm in names):
        raise InputError(f"{where}: empty header")
    has_t = names[0] == "t" if ordered else "t" in names
    if not has_t and fs is None:
        raise InputError(
            f"{where}: the first column must be 't', got {names[0]!r} (or give --fs HZ); "
            + _OPTION_HINT
        )
    rest = [nm for nm in names if nm != "t"] if not ordered else names[1 if has_t else 0 :]
    ys, us = [], []
    for name in rest:
        mt = re.fullmatch(r"([yvau])([1-9]\d*)", name)
        if not mt:
            raise InputError(
                f"{where}: unexpected column {name!r}; expected t,y1..yN,u1..uM (v<i> or a<i> "
                "for a velocity or an acceleration); " + _OPTION_HINT
            )
        (us if mt.group(1) == "u" else ys).append(int(mt.group(2)))
    if not ys:
        raise InputError(f"{where}: no position columns y1..yN; " + _OPTION_HINT)
    if not us:
        raise InputError(f"{where}: no force columns u1..uM; " + _OPTION_HINT)
    kinds = _sensor_kinds(rest, where)
    want_y = [f"{k}{i + 1}" for i, k in enumerate(kinds) if k != "-"]
    want_u = [f"u{i}" for i in range(1, len(us) + 1)]
    if ordered and rest != want_y + want_u:
        raise InputError(
            f"{where}: columns must be t,y1..y{len(ys)},u1..u{len(us)} in order, "
            f"got {','.join(names)}; " + _OPTION_HINT
        )
    if not ordered and sorted(rest) != sorted(want_y + want_u):
        raise InputError(
            f"{where}: the arrays must be t, y1..y{len(ys)}, u1..u{len(us)}, got "
            f"{_list_names(names)}; " + _OPTION_HINT
        )
    index = {nm: i for i, nm in enumerate(names)}
    t = (index["t"], None) if has_t and fs is None else None
    return t, [(index[nm], None) for nm in want_y], [(index[nm], None) for nm in want_u]


def _list_names(names, most=12) -> str:
    shown = ", ".join(repr(nm) for nm in names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")


def load_record(source, columns=None, delimiter=None, fs=None) -> MeasuredRecord:
    """Read and check a record: a file (CSV, NPZ, MAT) or a table object.

    Parameters
    ----------
    source : str, os.PathLike or table
        A file: ``.npz`` (arrays ``t``, ``y`` (N, n), ``u`` (N, m), or one
        array per column), ``.mat`` (MATLAB v5/v7 variables, needs scipy:
        ``pip install msd_casadi[mat]``), anything else delimited text.  Or
        an object with ``.columns`` and ``obj[name]`` giving a column (a
        pandas DataFrame).
    columns : str or dict, optional
        Mapping of record names to the source's columns (see
        :func:`parse_columns`); unmapped columns are ignored.  Without it
        the columns must be ``t,y1..yN,u1..uM`` (in that order in text).
        For NPZ and MAT, ``NAME:J`` is column J (from 1) of a 2-D array.
    delimiter : str, optional
        Of text: ``","``, ``";"``, ``"\\t"`` (or ``"tab"``), ``"space"``
        (runs of whitespace) or another single character; default: the
        first of ``, ; tab`` the header contains, else whitespace.
    fs : float, optional
        Sample rate, Hz: the samples are taken as uniform at ``1 / fs``
        and any time column is ignored (it may be missing).

    Returns
    -------
    MeasuredRecord
        The checked record with its time axis, segments, source and hash.

    Raises
    ------
    InputError
        One line naming the problem: an unreadable file, a header that does
        not fit (with the hint to map columns), ragged rows, a non-numeric
        value (with its line), NaN/Inf, time not strictly increasing, stamps
        beyond :data:`TIME_JITTER_TOL` of a uniform grid (the largest
        deviation and where), fewer than 8 samples.

    Examples
    --------
    >>> import os, tempfile
    >>> from msd_casadi.io import load_record
    >>> text = "# logger v2\\nTIME;pos;F;status\\n" + "".join(
    ...     f"{1.7e9 + k * 1e-3};{k * 1e-6};1.0;OK\\n" for k in range(10))
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = os.path.join(tmp, "log.csv")
    ...     with open(path, "w") as fh:
    ...         _ = fh.write(text)
    ...     rec = load_record(path, columns="t=TIME,y1=pos,u1=F")
    >>> rec.samples, round(rec.dt, 9), rec.t0, rec.delimiter, len(rec.segments)
    (10, 0.001, 1700000000.0, ';', 1)
    """
    if fs is not None:
        if not (isinstance(fs, (int, float)) and math.isfinite(fs) and fs > 0):
            raise InputError(f"fs must be a positive number of Hz, got {fs!r}")
    mapping = parse_columns(columns)
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if os.path.isdir(path):
            raise InputError(f"cannot read {path}: it is a directory, not a record file")
        if not os.path.isfile(path):
            raise InputError(f"cannot read {path}: no such file")
        ext = os.path.splitext(path)[1].lower()
        if ext in (".npz", ".mat"):
            digest = _sha256(path)
            arrays = _read_npz(path) if ext == ".npz" else _read_mat(path)
            t, y, u, used = _from_arrays(arrays, mapping, fs, path)
            delim = None
        else:
            t, y, u, used, delim, digest = _read_text(path, mapping, delimiter, fs)
    elif hasattr(source, "columns") and hasattr(source, "__getitem__"):
        path = digest = delim = None
        t, y, u, used = _from_table(source, mapping, fs)
    else:
        raise InputError(
            "a record is a file path or a table with .columns (a pandas DataFrame), "
            f"got {type(source).__name__}"
        )
    return _checked(t, y, u, fs, path, digest, used, delim)


def read_record(path, columns=None, delimiter=None, fs=None):
    """Read a record without gaps, checked: ``(t, y, u)``.

    Parameters
    ----------
    path : str or os.PathLike
        A CSV with header ``t,y1..yN,u1..uM`` (SI units), an NPZ with arrays
        ``t`` (N,), ``y`` (N, n) and ``u`` (N, m), or a MAT file; other
        layouts with ``columns`` (see :func:`load_record`, which also reads
        table objects and records with gaps).
    columns, delimiter, fs
        As :func:`load_record`.

    Returns
    -------
    tuple of numpy.ndarray
        ``(t, y, u)``: times from the first sample (uniform: the stamps, or
        the fitted grid of jittered ones), positions (N, n), forces (N, m).

    Raises
    ------
    InputError
        As :func:`load_record`, and for a record with a gap.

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
    rec = load_record(path, columns=columns, delimiter=delimiter, fs=fs)
    if len(rec.segments) > 1:
        a = rec.segments[0][1]
        raise InputError(
            f"{os.fspath(path)} has {len(rec.segments) - 1} gap(s), the first after "
            f"t = {float(rec.t[a - 1]):.6g} s; msd-casadi identify (or load_record) "
            "identifies its segments one by one"
        )
    return rec.t, rec.y, rec.u


# -- sources ---------------------------------------------------------------------
def _sha256(path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from None
    return h.hexdigest()


def _read_npz(path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:  # zipfile/pickle/format errors of all kinds
        raise InputError(f"cannot read {path} as NPZ: {_one_line(exc)}") from None


def _read_mat(path) -> dict:
    try:
        import scipy.io
    except ImportError:
        raise InputError(
            f"cannot read {path}: .mat files need scipy (pip install 'msd_casadi[mat]'), "
            "or export the record as CSV"
        ) from None
    try:
        data = scipy.io.loadmat(path)
    except NotImplementedError:  # v7.3 files are HDF5
        raise InputError(
            f"cannot read {path}: MATLAB v7.3 (HDF5) files are not supported; save it with "
            "save(..., '-v7') or export CSV"
        ) from None
    except Exception as exc:
        raise InputError(f"cannot read {path} as a MATLAB file: {_one_line(exc)}") from None
    return {k: v for k, v in data.items() if not k.startswith("__")}


def _vector(arr):
    """A 1 x N or N x 1 matrix as a vector (as MATLAB stores vectors)."""
    arr = np.asarray(arr)
    return arr.reshape(-1) if arr.ndim == 2 and 1 in arr.shape else arr


def _one_line(exc) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _from_arrays(arrays: dict, mapping, fs, where):
    """``t, y, u`` from named arrays (NPZ, MAT): ``t, y, u`` themselves, or
    one array per column (mapped, or named t, y1.., u1..)."""
    if mapping is None and {"y", "u"} <= set(arrays) and ("t" in arrays or fs is not None):
        t = None if fs is not None else _vector(arrays["t"])
        y, u = np.asarray(arrays["y"]), np.asarray(arrays["u"])
        N = t.size if t is not None else max(y.shape, default=0)
        # MATLAB keeps vectors as 1 x N or N x 1 matrices
        y, u = (a.T if a.ndim == 2 and a.shape[0] == 1 and a.shape[1] == N else a for a in (y, u))
        used = {"t": "t", "y": "y", "u": "u"} if fs is None else {"y": "y", "u": "u"}
        return t, y, u, used
    names, columns = [], []
    for key, arr in arrays.items():
        arr = np.asarray(arr)
        if arr.dtype.kind not in "biuf":
            continue
        if arr.ndim == 2 and 1 in arr.shape:
            arr = arr.reshape(-1)
        if arr.ndim == 1:
            names.append(key)
            columns.append(arr)
        elif arr.ndim == 2 and mapping is not None:  # NAME:J, J from 1
            for j in range(arr.shape[1]):
                names.append(f"{key}:{j + 1}")
                columns.append(arr[:, j])
    if mapping is None and not any(re.fullmatch(r"[yu][1-9]\d*", nm) for nm in names):
        raise InputError(
            f"{where}: expected arrays t, y, u (or t, y1..yN, u1..uM), found "
            f"{_list_names(list(arrays)) or 'none'}; " + _OPTION_HINT
        )
    return _assemble(names, lambda i: columns[i], mapping, fs, where, ordered=False)


def _from_table(obj, mapping, fs):
    names = [str(c) for c in list(obj.columns)]
    keys = list(obj.columns)

    def get(i):
        try:
            col = obj[keys[i]]
            return np.asarray(getattr(col, "to_numpy", lambda: col)(), dtype=float)
        except (TypeError, ValueError) as exc:
            raise InputError(f"column {names[i]!r} is not numeric ({_one_line(exc)})") from None

    return _assemble(names, get, mapping, fs, "the table", ordered=False)


def _assemble(names, get, mapping, fs, where, ordered):
    t_src, ys, us = _resolve(names, mapping, fs, where, ordered)

    def column(entry):
        i, scale = entry
        col = np.asarray(get(i))
        if col.dtype.kind not in "biuf":
            raise InputError(f"{where}: column {names[i]!r} is not numeric")
        col = col.astype(float).reshape(-1)
        return col * scale if scale is not None else col

    cols = [column(e) for e in ys + us]
    sizes = {c.size for c in cols} | ({column(t_src).size} if t_src is not None else set())
    if len(sizes) > 1:
        raise InputError(f"{where}: the columns have different lengths ({sorted(sizes)})")
    y = np.column_stack(cols[: len(ys)])
    u = np.column_stack(cols[len(ys) :])
    t = column(t_src) if t_src is not None else None
    return t, y, u, _used(names, t_src, ys, us, mapping)


def _used(names, t_src, ys, us, mapping) -> dict:
    """Record name -> source column (as mapped, with its scale)."""
    if mapping is not None:
        return {k: v for k, (v, _) in mapping.items() if k != "t" or t_src is not None}
    out = {} if t_src is None else {"t": names[t_src[0]]}
    out.update({names[e[0]]: names[e[0]] for e in ys})  # the header's names: y1, a2...
    out.update({f"u{j + 1}": names[e[0]] for j, e in enumerate(us)})
    return out


# -- delimited text ----------------------------------------------------------------
def _delimiter(option, header):
    if option is not None:
        text = _DELIMITERS.get(option.lower(), option) if option.strip() else None
        if text is not None and (len(text) != 1 or text in "#\"'\n\r" or text in "0123456789.+-eE"):
            raise InputError(
                f"--delimiter {option!r}: use one character such as ',' ';' or 'tab', or 'space'"
            )
        return text
    for d in (",", ";", "\t"):
        if d in header:
            return d
    return None if len(header.split()) > 1 else ","


def _split(line, delim):
    """Fields of one line (quotes allowed), spaces stripped."""
    if delim is None:
        return line.split()
    return [f.strip() for f in next(csv.reader([line], delimiter=delim), [])]


def _scan(path):
    """SHA-256 of the file and an upper bound on its number of lines (one pass)."""
    h, lf, cr = hashlib.sha256(), 0, 0
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
                lf += block.count(b"\n")
                cr += block.count(b"\r")
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from None
    return h.hexdigest(), max(lf, cr) + 1


def _read_text(path, mapping, delimiter, fs):
    digest, bound = _scan(path)
    try:
        with open(path, encoding="utf-8-sig", newline=None) as fh:  # BOM, CRLF, CR
            lineno, header = 0, None
            for line in fh:
                lineno += 1
                text = line.strip()
                if text and not text.startswith("#"):
                    header = line
                    break
            if header is None:
                raise InputError(f"{path} is empty")
            delim = _delimiter(delimiter, header)
            names = [nm.strip().strip('"') for nm in _split(header.split("#")[0], delim)]
            if len(names) < 2:  # a record has a position and a force at least
                shown = "whitespace" if delim is None else repr(delim)
                raise InputError(
                    f"{path}: the header {header.strip()[:60]!r} is one column when split at "
                    f"{shown}; give the delimiter with --delimiter (, ; tab space)"
                )
            t_src, ys, us = _resolve(names, mapping, fs, path, ordered=True)
            entries = ([t_src] if t_src is not None else []) + ys + us
            cols = [i for i, _ in entries]  # the buffer's columns: t, y1..yN, u1..uM
            data = np.empty((max(bound - lineno, 1), len(cols)))
            n = 0
            while True:
                lines = list(itertools.islice(fh, CSV_BLOCK))
                if not lines:
                    break
                rows = _parse_block(lines, delim, len(names), cols, names, path, lineno + 1)
                if n + rows.shape[0] > data.shape[0]:  # mixed line ends: grow
                    data = np.concatenate([data[:n], np.empty_like(data)])
                data[n : n + rows.shape[0]] = rows
                n += rows.shape[0]
                lineno += len(lines)
    except UnicodeDecodeError as exc:
        raise InputError(
            f"cannot read {path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x})"
        ) from None
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from None
    data = data[:n]
    for k, (_, scale) in enumerate(entries):
        if scale is not None:
            data[:, k] *= scale
    off = 0 if t_src is None else 1
    t = data[:, 0] if t_src is not None else None
    y, u = data[:, off : off + len(ys)], data[:, off + len(ys) :]  # views: no copy
    return t, y, u, _used(names, t_src, ys, us, mapping), delim, digest


def _parse_block(lines, delim, width, cols, names, path, first):
    """Rows of one block of lines (numbered from ``first``) as floats of the
    columns ``cols``; blank and comment lines are skipped."""
    if delim is not None and not any('"' in ln for ln in lines):
        counts = np.fromiter(map(str.count, lines, itertools.repeat(delim)), int, len(lines))
        odd = np.flatnonzero(counts != width - 1)
    else:
        odd = range(len(lines))
    for k in odd:
        text = lines[k].split("#")[0]
        if not text.strip():
            continue
        got = len(_split(text, delim))
        if got != width:
            raise InputError(f"{path} line {first + k}: {got} columns, the header has {width}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a block of comments only: "no data"
            rows = np.loadtxt(
                lines,
                delimiter=delim,
                usecols=cols,
                ndmin=2,
                comments="#",
                quotechar='"',
                dtype=float,
            )
        return rows.reshape(-1, len(cols))
    except Exception:  # find the line and the value, one by one
        return _parse_slowly(lines, delim, cols, names, path, first)


def _parse_slowly(lines, delim, cols, names, path, first):
    rows = []
    for k, line in enumerate(lines):
        text = line.split("#")[0]
        if not text.strip():
            continue
        fields = _split(text, delim)
        row = []
        for c in cols:
            try:
                row.append(float(fields[c]))
            except (ValueError, IndexError):
                value = fields[c] if c < len(fields) else ""
                raise InputError(
                    f"{path} line {first + k}: non-numeric value {value[:20]!r} in column "
                    f"{names[c][:40]!r}"
                ) from None
        rows.append(row)
    return np.array(rows, dtype=float).reshape(-1, len(cols))


# -- the time axis -------------------------------------------------------------------
def _checked(t, y, u, fs, path, digest, used, delim) -> MeasuredRecord:
    """Shapes, finiteness and the time axis of a record just read."""
    where = f"{path}: " if path else ""
    try:
        y = np.asarray(y, dtype=float)
        u = np.asarray(u, dtype=float)
        t = None if t is None else np.asarray(t, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}t, y and u must be numeric arrays ({_one_line(exc)})") from None
    y = y[:, None] if y.ndim == 1 else y
    u = u[:, None] if u.ndim == 1 else u
    if y.ndim != 2 or u.ndim != 2:
        raise InputError(f"{where}y and u must be (N, n) arrays, got shapes {y.shape}, {u.shape}")
    N = y.shape[0]
    if fs is not None:
        t = None
    elif t.ndim != 1:
        raise InputError(f"{where}t must be one-dimensional, got shape {t.shape}")
    if u.shape[0] != N or (t is not None and t.size != N):
        raise InputError(
            f"{where}t has {N if t is None else t.size} samples but y has {N} and u has "
            f"{u.shape[0]}"
        )
    if N < 8:
        raise InputError(f"{where}too few samples: {N} (at least 8 are needed)")
    for name, arr in (("t", t), ("y", y), ("u", u)):
        if arr is None:
            continue
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise InputError(f"{where}{name} contains NaN or Inf (first at sample {row})")
    common = dict(source=path, sha256=digest, columns=used, delimiter=delim)
    if t is None:
        dt = 1.0 / fs
        return MeasuredRecord(np.arange(N) * dt, y, u, dt, segments=((0, N),), **common)
    t0 = float(t[0])
    axis = _time_axis(t - t0, where)
    return MeasuredRecord(
        axis["t"],
        y,
        u,
        axis["dt"],
        t0=t0,
        time_jitter=axis["jitter"],
        segments=axis["segments"],
        on_grid=axis["grid"],
        **common,
    )


def _time_axis(tr, where=""):
    """The uniform grid of time stamps ``tr`` (s from the first one).

    A least-squares fit of one step ``dt`` and one offset per segment, each
    stamp counted in whole steps from its neighbour (a step of 2 dt or more
    starts a new segment).

    Parameters
    ----------
    tr : numpy.ndarray (N,)
        Stamps less the first one, s; finite.
    where : str, optional
        Prefix of the messages.

    Returns
    -------
    dict
        ``t`` (the stamps when uniform to :data:`UNIFORM_TIME_RTOL` with no
        gap, else the grid), ``dt``, ``jitter`` (max ``|stamp - grid| / dt``),
        ``segments`` (``(start, stop)`` ranges) and ``grid`` (whether ``t``
        is the grid).

    Raises
    ------
    InputError
        Time not strictly increasing, a step that is neither within the
        tolerance of ``dt`` nor a gap, or a stamp beyond
        :data:`TIME_JITTER_TOL` of the grid.
    """
    N = tr.size
    if not np.isfinite(tr[-1]):
        raise InputError(f"{where}the time span t[-1] - t[0] overflows a double")
    d = np.diff(tr)
    if np.any(d <= 0):
        row = int(np.argmax(d <= 0)) + 1
        raise InputError(
            f"{where}time is not strictly increasing (at sample {row}: "
            f"t = {float(tr[row]):.9g} s from the first)"
        )
    mean = float(tr[-1] / (N - 1))
    if np.max(np.abs(d - mean)) <= UNIFORM_TIME_RTOL * mean:  # uniform as given
        return {
            "t": tr,
            "dt": mean,
            "jitter": _jitter(tr, mean),
            "segments": ((0, N),),
            "grid": False,
        }
    dt = float(np.median(d))
    for _ in range(3):  # whole steps, the fit, again with the fitted step
        steps = np.maximum(np.rint(d / dt), 1).astype(np.int64)
        cuts = np.flatnonzero(steps > 1) + 1
        starts = np.concatenate([[0], cuts])
        stops = np.concatenate([cuts, [N]])
        seg = np.repeat(np.arange(starts.size), stops - starts)
        k = np.concatenate([[0], np.cumsum(steps)])
        k_local = k - k[starts][seg]
        dt_new, offsets = _fit_grid(tr, k_local, seg, starts.size)
        if dt_new == dt:
            break
        dt = dt_new
    grid = offsets[seg] + k_local * dt
    dev = tr - grid
    worst = int(np.argmax(np.abs(dev)))
    jitter = float(abs(dev[worst]) / dt)
    if not jitter <= TIME_JITTER_TOL:  # NaN too
        raise InputError(
            f"{where}time is not uniformly sampled: sample {worst} (t = "
            f"{float(tr[worst]):.9g} s from the first) is {100 * jitter:.2f} % of the step "
            f"({dt:.6g} s) off the fitted grid (tolerance {100 * TIME_JITTER_TOL:g} %); give "
            "--fs HZ to take the samples as uniform, or resample the record"
        )
    for c in cuts:
        if d[c - 1] < (2 - 2 * TIME_JITTER_TOL) * dt:
            raise InputError(
                f"{where}time step at sample {c} is {float(d[c - 1] / dt):.3g} steps of "
                f"{dt:.6g} s: neither jitter (within {TIME_JITTER_TOL:g}) nor a gap (2 steps "
                "or more); give --fs HZ to take the samples as uniform"
            )
    segments = tuple((int(a), int(b)) for a, b in zip(starts, stops))
    # the grid from the first stamp: segment 0 starts at 0
    grid = grid - offsets[0]
    return {"t": grid, "dt": dt, "jitter": jitter, "segments": segments, "grid": True}


def _fit_grid(tr, k, seg, n_seg):
    """Least squares ``tr = offset[seg] + k dt``: the common step and the offsets."""
    count = np.bincount(seg, minlength=n_seg).astype(float)
    k_mean = np.bincount(seg, weights=k, minlength=n_seg) / count
    t_mean = np.bincount(seg, weights=tr, minlength=n_seg) / count
    kc = k - k_mean[seg]
    dt = float(np.dot(kc, tr - t_mean[seg]) / np.dot(kc, kc))
    return dt, t_mean - k_mean * dt


def _jitter(tr, dt) -> float:
    """max |stamp - fitted grid| / dt of stamps without gaps."""
    k = np.arange(tr.size, dtype=float)
    kc = k - k.mean()
    slope = float(np.dot(kc, tr - tr.mean()) / np.dot(kc, kc))
    dev = tr - (tr.mean() - k.mean() * slope + k * slope)
    return float(np.max(np.abs(dev)) / dt)


def write_csv(path, t, y, u, sensors=None):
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
    sensors : sequence of str, optional
        Per column of ``y`` its kind (``"y"``, ``"v"``, ``"a"``; upper case
        taken as lower): the header names ``v<i>`` and ``a<i>`` the
        velocity and acceleration columns.  Default: positions.
    """
    t = as_floats(t, "t").reshape(-1)
    y, u = (a[:, None] if a.ndim == 1 else a for a in (as_floats(y, "y"), as_floats(u, "u")))
    if y.ndim != 2 or u.ndim != 2 or not t.size == y.shape[0] == u.shape[0]:
        raise InputError(
            f"t, y and u must be (N,), (N, n) and (N, m), got shapes {t.shape}, {y.shape}, {u.shape}"
        )
    kinds = ["y"] * y.shape[1] if sensors is None else [str(k).lower() for k in sensors]
    if len(kinds) != y.shape[1] or any(k not in "yva" for k in kinds):
        raise InputError(f"sensors must give y, v or a for each of the {y.shape[1]} columns")
    header = (
        ["t"]
        + [f"{k}{i + 1}" for i, k in enumerate(kinds)]
        + [f"u{i + 1}" for i in range(u.shape[1])]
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


# -- streaming ---------------------------------------------------------------------
#: Text records larger than this (bytes) are streamed by ``msd-casadi identify``
#: (``--stream auto``): read and identified chunk by chunk in bounded memory.
STREAM_MIN_BYTES = 64 << 20


class _Hashing(io.RawIOBase):
    """A binary file that updates a SHA-256 with every byte read through it."""

    def __init__(self, fh):
        self.fh, self.h, self.nbytes = fh, hashlib.sha256(), 0

    def readable(self):
        return True

    def readinto(self, b):
        n = self.fh.readinto(b)
        if n:
            self.h.update(memoryview(b)[:n])
            self.nbytes += n
        return n

    def close(self):
        self.fh.close()
        super().close()


class RecordStream:
    """A delimited-text record read in chunks (:func:`open_stream`).

    Iterating gives ``(segment, y, u)`` chunks in time order: ``segment``
    the index of the gap-free segment the chunk belongs to (a gap ends a
    chunk), ``y`` (K, n) positions in m, ``u`` (K, m) forces in N.  Only one
    chunk of text and its numbers are in memory at a time.

    The time axis is checked as :func:`load_record` checks it, chunk by
    chunk, with the same tolerance and messages (the sample numbers count
    from the first sample of the file): time strictly increasing, every
    stamp within :data:`TIME_JITTER_TOL` of the step from a uniform grid, a
    step of 2 dt or more a gap.  The step ``dt`` the samples are taken at is
    fitted on the *lead* (the first :data:`CSV_BLOCK` samples, exactly as
    :func:`load_record` fits a record of that length); the grid every later
    stamp is compared with is the least-squares fit (one step, one offset
    per segment) of all the stamps read so far, kept as running sums.

    Parameters
    ----------
    path : str
        The text file (use :func:`open_stream`, which checks it first).
    mapping : dict or None
        The column mapping (:func:`parse_columns`).
    delimiter : str or None
        As :func:`load_record`.
    fs : float or None
        As :func:`load_record`.
    chunk : int
        Lines per chunk.

    Attributes
    ----------
    dt : float
        Sample time, s: the lead's fitted step (or ``1 / fs``).
    dt_fitted : float
        The step fitted on every stamp read so far (after the iteration: on
        the whole record).  It differs from ``dt`` by the lead's fitting
        error only (a relative 1e-9 for 1 % jitter).
    t0 : float
        The first time stamp as read, s (0 with ``fs``).
    time_jitter : float
        Largest ``|stamp - grid| / dt`` found so far.
    samples : int
        Samples read so far (after the iteration: all).
    samples_estimate : int
        The file's size over the lead's bytes per line: the record's length
        before it is read.
    segments : list of (int, int)
        ``(start, stop)`` sample ranges without gaps read so far.
    segment_times : list of (float, float)
        First and last stamp of each segment, s from ``t0``.
    source, columns, delimiter
        As :class:`MeasuredRecord`.
    sha256 : str or None
        SHA-256 of the file's bytes, once the iteration has read them all.
    """

    def __init__(self, path, mapping, delimiter, fs, chunk):
        self.source, self.fs, self.chunk = path, fs, int(chunk)
        self.dt = self.dt_fitted = None
        self.t0, self.time_jitter, self.samples = 0.0, 0.0, 0
        self.segments, self.segment_times = [], []
        self.sha256 = None
        self._started = False
        try:
            raw = open(path, "rb")
        except OSError as exc:
            raise InputError(f"cannot read {path}: {exc.strerror}") from None
        self._hash = _Hashing(raw)
        self._fh = io.TextIOWrapper(io.BufferedReader(self._hash), "utf-8-sig", newline=None)
        try:
            self._header(mapping, delimiter, fs)
            self._lead = self._block()
            if self._lead is None or self._lead.shape[0] < 8:
                n = 0 if self._lead is None else self._lead.shape[0]
                raise InputError(f"{path}: too few samples: {n} (at least 8 are needed)")
            size = os.path.getsize(path)
            self.samples_estimate = max(
                self._lead.shape[0], int(size / max(self._hash.nbytes / max(self._lineno, 1), 1))
            )
            self._lead_axis()
        except UnicodeDecodeError as exc:
            self.close()
            raise InputError(
                f"cannot read {path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x})"
            ) from None
        except BaseException:
            self.close()
            raise

    # -- reading -----------------------------------------------------------------
    def _header(self, mapping, delimiter, fs):
        path, header, self._lineno = self.source, None, 0
        for line in self._fh:
            self._lineno += 1
            text = line.strip()
            if text and not text.startswith("#"):
                header = line
                break
        if header is None:
            raise InputError(f"{path} is empty")
        delim = _delimiter(delimiter, header)
        names = [nm.strip().strip('"') for nm in _split(header.split("#")[0], delim)]
        if len(names) < 2:
            shown = "whitespace" if delim is None else repr(delim)
            raise InputError(
                f"{path}: the header {header.strip()[:60]!r} is one column when split at "
                f"{shown}; give the delimiter with --delimiter (, ; tab space)"
            )
        t_src, ys, us = _resolve(names, mapping, fs, path, ordered=True)
        self._entries = ([t_src] if t_src is not None else []) + ys + us
        self._cols = [i for i, _ in self._entries]
        self._names, self._delim = names, delim
        self._has_t, self._ny = t_src is not None, len(ys)
        self.columns = _used(names, t_src, ys, us, mapping)
        self.delimiter = delim

    def _block(self):
        """The next block of rows (scaled), or None at the end of the file."""
        lines = list(itertools.islice(self._fh, self.chunk))
        if not lines:
            return None
        rows = _parse_block(
            lines, self._delim, len(self._names), self._cols, self._names, self.source,
            self._lineno + 1,
        )  # fmt: skip
        self._lineno += len(lines)
        for k, (_, scale) in enumerate(self._entries):
            if scale is not None:
                rows[:, k] *= scale
        return rows

    def close(self):
        """Close the file (also done at the end of the iteration)."""
        with contextlib.suppress(Exception):
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the time axis ---------------------------------------------------------------
    def _where(self):
        return f"{self.source}: "

    def _lead_axis(self):
        """The step from the lead (as :func:`load_record` on it) and the running sums."""
        rows = self._lead
        if not np.isfinite(rows).all():
            bad = np.argwhere(~np.isfinite(rows))[0]
            name = (
                "t"
                if self._has_t and bad[1] == 0
                else "y"
                if bad[1] < self._off() + self._ny
                else "u"
            )
            raise InputError(
                f"{self._where()}{name} contains NaN or Inf (first at sample {bad[0]})"
            )
        if not self._has_t:
            self.dt = self.dt_fitted = 1.0 / self.fs
            return
        self.t0 = float(rows[0, 0])
        tr = rows[:, 0] - self.t0
        axis = _time_axis(tr, self._where())
        self.dt = self.dt_fitted = float(axis["dt"])
        self.time_jitter = float(axis["jitter"])
        self._sums = []  # per segment: [n, sum k, sum r, sum k^2, sum k r], r = tr - tr_s - k dt
        self._seg_first = None  # (tr of the segment's first stamp, its k base)

    def _off(self):
        return 1 if self._has_t else 0

    def _check_times(self, tr, k0):
        """Split the stamps ``tr`` (from t0) of samples ``k0 ..`` into gap-free
        parts and check them; returns the parts as (start, stop) indices into ``tr``
        with a flag: a new segment starts there."""
        where, dt, tol = self._where(), self.dt, TIME_JITTER_TOL
        prev = self._prev_tr
        d = np.diff(tr, prepend=prev) if prev is not None else np.diff(tr, prepend=np.nan)
        with np.errstate(invalid="ignore"):
            bad = d <= 0
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(
                f"{where}time is not strictly increasing (at sample {k0 + i}: "
                f"t = {float(tr[i]):.9g} s from the first)"
            )
        with np.errstate(invalid="ignore"):
            steps = np.maximum(np.rint(d / dt), 1)
        if prev is None:
            steps[0] = 1  # the first sample: no step before it
        cuts = np.flatnonzero(steps > 1)
        for c in cuts:
            if d[c] < (2 - 2 * tol) * dt:
                raise InputError(
                    f"{where}time step at sample {k0 + c} is {float(d[c] / dt):.3g} steps of "
                    f"{dt:.6g} s: neither jitter (within {tol:g}) nor a gap (2 steps "
                    "or more); give --fs HZ to take the samples as uniform"
                )
        bounds = [0, *cuts.tolist(), tr.size]
        parts = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            fresh = a > 0 or prev is None
            if fresh:
                self._sums.append(np.zeros(5))
                self._seg_first = float(tr[a])
                kk = np.concatenate([[0.0], np.cumsum(steps[a + 1 : b])])
            else:
                kk = self._seg_k + np.cumsum(steps[a:b])
            r = tr[a:b] - self._seg_first - kk * dt
            self._sums[-1] += [b - a, kk.sum(), r.sum(), (kk * kk).sum(), (kk * r).sum()]
            self._seg_k = float(kk[-1])
            parts.append((a, b, fresh, kk, r))
        # the grid from every stamp so far, and this block's deviations from it
        num = sum(s[4] - s[1] * s[2] / s[0] for s in self._sums)
        den = sum(s[3] - s[1] ** 2 / s[0] for s in self._sums)
        delta = num / den if den > 0 else 0.0
        self.dt_fitted = dt + delta
        worst, where_k = 0.0, None
        n_seg = len(self._sums)
        for j, (a, _, _, kk, r) in enumerate(parts):
            s = self._sums[n_seg - len(parts) + j]
            off = (s[2] - delta * s[1]) / s[0]
            dev = np.abs(r - off - delta * kk)
            i = int(np.argmax(dev))
            if dev[i] > worst:
                worst, where_k = float(dev[i]), a + i
        jitter = worst / dt
        if not jitter <= tol:
            raise InputError(
                f"{where}time is not uniformly sampled: sample {k0 + where_k} (t = "
                f"{float(tr[where_k]):.9g} s from the first) is {100 * jitter:.2f} % of the "
                f"step ({dt:.6g} s) off the fitted grid (tolerance {100 * tol:g} %); give "
                "--fs HZ to take the samples as uniform, or resample the record"
            )
        self.time_jitter = max(self.time_jitter, jitter)
        self._prev_tr = float(tr[-1])
        return [(a, b, fresh) for a, b, fresh, _, _ in parts]

    # -- iteration -------------------------------------------------------------------
    def __iter__(self):
        if self._started:
            raise InputError(f"{self.source}: a record stream is read once")
        self._started = True
        self._prev_tr = None
        try:
            rows = self._lead
            self._lead = None
            while rows is not None:
                yield from self._chunks(rows)
                rows = self._block()
            self._fh.read()  # the rest of the bytes, for the hash
            self.sha256 = self._hash.h.hexdigest()
        except UnicodeDecodeError as exc:
            raise InputError(
                f"cannot read {self.source}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x})"
            ) from None
        except OSError as exc:
            raise InputError(f"cannot read {self.source}: {exc.strerror}") from None
        finally:
            self.close()

    def _chunks(self, rows):
        k0, off, ny = self.samples, self._off(), self._ny
        bad = ~np.isfinite(rows)
        if bad.any():
            row, col = (int(v) for v in np.argwhere(bad)[0])
            name = "t" if self._has_t and col == 0 else "y" if col < off + ny else "u"
            raise InputError(
                f"{self._where()}{name} contains NaN or Inf (first at sample {k0 + row})"
            )
        if not self._has_t:
            parts = [(0, rows.shape[0], k0 == 0)]
        else:
            tr = rows[:, 0] - self.t0
            if not np.isfinite(tr[-1]):
                raise InputError(f"{self._where()}the time span t[-1] - t[0] overflows a double")
            parts = self._check_times(tr, k0)
        for a, b, fresh in parts:
            if fresh:
                self.segments.append([k0 + a, k0 + a])
                t_a = 0.0 if not self._has_t else float(rows[a, 0] - self.t0)
                self.segment_times.append([t_a, t_a])
            self.segments[-1][1] = k0 + b
            self.segment_times[-1][1] = (
                float(rows[b - 1, 0] - self.t0) if self._has_t else (k0 + b - 1) * self.dt
            )
            self.samples = k0 + b
            yield len(self.segments) - 1, rows[a:b, off : off + ny], rows[a:b, off + ny :]


def open_stream(path, columns=None, delimiter=None, fs=None, chunk=CSV_BLOCK) -> RecordStream:
    """Open a delimited-text record to be read in chunks, in bounded memory.

    The header, the column mapping and the first chunk (the *lead*) are
    read and checked at once, so ``dt`` is known before the iteration;
    iterating reads the rest, chunk by chunk.  Reading, the checks and the
    messages are those of :func:`load_record` (see :class:`RecordStream`
    for how the time axis is followed).

    Parameters
    ----------
    path : str or os.PathLike
        A CSV or other delimited text file (not NPZ or MAT).
    columns, delimiter, fs
        As :func:`load_record`.
    chunk : int, optional
        Lines per chunk (default :data:`CSV_BLOCK`).

    Returns
    -------
    RecordStream
        Iterate it once for the ``(segment, y, u)`` chunks.

    Raises
    ------
    InputError
        As :func:`load_record`, during the iteration for what comes after
        the lead (the line or sample named).

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from msd_casadi.io import open_stream, write_csv
    >>> t = np.arange(1000) * 1e-3
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = os.path.join(tmp, "data.csv")
    ...     write_csv(path, t, np.sin(t)[:, None], np.cos(t)[:, None])
    ...     stream = open_stream(path, chunk=300)
    ...     sizes = [y.shape[0] for _, y, u in stream]
    >>> sizes, stream.samples, stream.segments, round(stream.dt, 9)
    ([300, 300, 300, 100], 1000, [[0, 1000]], 0.001)
    """
    if fs is not None and not (isinstance(fs, (int, float)) and math.isfinite(fs) and fs > 0):
        raise InputError(f"fs must be a positive number of Hz, got {fs!r}")
    if not (isinstance(chunk, int) and chunk >= 8):
        raise InputError(f"chunk must be an integer >= 8, got {chunk!r}")
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InputError(f"cannot read {path}: it is a directory, not a record file")
    if not os.path.isfile(path):
        raise InputError(f"cannot read {path}: no such file")
    if os.path.splitext(path)[1].lower() in (".npz", ".mat"):
        raise InputError(f"{path}: only delimited text is streamed; NPZ and MAT are read whole")
    return RecordStream(path, parse_columns(columns), delimiter, fs, chunk)
