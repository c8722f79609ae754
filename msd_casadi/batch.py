"""Many records at once: ``msd-casadi identify a.csv b.csv folder/ --out-dir DIR``.

Each record is identified as ``msd-casadi identify`` identifies one (the
same options, streamed when large), in parallel on local processes
(``--jobs N``, default every core) or on an existing Dask cluster
(``--scheduler ADDRESS``, needs ``dask[distributed]``).  One JSON per record
goes into the output folder (``<stem>.json``, the JSON ``identify --out``
writes), with ``summary.json`` and ``summary.csv``: one row per record with
its status, exit code, reason codes and first message.  A record that
cannot be read or identified is a row of the summary, not the end of the
batch.  Nothing existing is overwritten: every output path is checked
before anything is computed.

Exit code of the batch: the gravest of its records', in the order 1 (a
bug) > 2 (bad input) > 3 (not_ready) > 4 (implausible or mismatch) > 0
(every record ok); 2 also when the batch itself cannot start (no records,
an output that exists, two records with one name).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import sys
import time
import traceback

from ._dask import dask_client
from .errors import InputError, NotReadyError
from .status import EXIT_CODES

__all__ = ["RECORD_EXTENSIONS", "SEVERITY", "expand_records", "identify_one", "run_batch"]

#: Files of a folder that are taken as records.
RECORD_EXTENSIONS = (".csv", ".txt", ".dat", ".tsv", ".npz", ".mat")

#: Exit codes from the gravest to the mildest: the batch exits with the first
#: any of its records has.
SEVERITY = (
    EXIT_CODES["bug"],
    EXIT_CODES["bad_input"],
    EXIT_CODES["not_ready"],
    EXIT_CODES["mismatch"],
    EXIT_CODES["ok"],
)

_SUMMARY = ("summary.json", "summary.csv")


def expand_records(items) -> list[str]:
    """The record files named by ``items``: files as given, folders as their
    files with a :data:`RECORD_EXTENSIONS` extension (sorted, not recursive,
    hidden files and ``*.params.json`` left out).

    Parameters
    ----------
    items : iterable of str
        Files and folders.

    Returns
    -------
    list of str
        The record paths, in order, without repetitions.

    Raises
    ------
    InputError
        A path that does not exist, a folder without records, or no records.
    """
    out = []
    for item in items:
        if os.path.isdir(item):
            found = sorted(
                os.path.join(item, f)
                for f in os.listdir(item)
                if not f.startswith(".")
                and os.path.splitext(f)[1].lower() in RECORD_EXTENSIONS
                and os.path.isfile(os.path.join(item, f))
            )
            if not found:
                raise InputError(
                    f"{item}: no records in this folder (files ending in "
                    f"{', '.join(RECORD_EXTENSIONS)})"
                )
            out += found
        elif os.path.exists(item):
            out.append(item)
        else:
            raise InputError(f"cannot read {item}: no such file or folder")
    seen, unique = set(), []
    for path in out:
        key = os.path.realpath(path)
        if key not in seen:
            seen.add(key)
            unique.append(path)
    if not unique:
        raise InputError("no records given")
    return unique


def _json_name(path) -> str:
    return os.path.splitext(os.path.basename(path))[0] + ".json"


def identify_one(path: str, options: dict, identify) -> dict:
    """Identify one record as ``msd-casadi identify PATH`` would, quietly.

    Parameters
    ----------
    path : str
        The record.
    options : dict
        The parsed options of ``identify`` (``vars(args)``); ``--out``,
        ``--plot``, ``--report``, ``--truth`` and ``-v`` are not used.
    identify : callable
        ``identify(args) -> exit code``, writing the JSON to ``args.stdout``
        under ``args.out == "-"`` (:func:`msd_casadi.cli.cmd_identify`; a
        module-level function, so that it pickles by name).

    Returns
    -------
    dict
        ``record`` (the path), ``status`` (``ok``, ``not_ready``,
        ``implausible``, ``mismatch``, ``bad_input`` or ``bug``), ``exit``
        (its exit code), ``reason_codes``, ``message`` (the first line on
        stderr, empty when ok), ``samples``, ``seconds`` and ``doc`` (the
        JSON of ``identify --out``, None when there is none).
    """
    args = argparse.Namespace(**options)
    buf, err = io.StringIO(), io.StringIO()
    args.data, args.out, args.stdout = path, "-", buf
    args.plot = args.report = args.truth = None
    args.verbose = args.quiet = False
    t0 = time.perf_counter()
    message = ""
    try:
        with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
            with contextlib.redirect_stderr(err):
                code = identify(args)
    except NotReadyError as exc:  # before InputError, its base class
        code, message = EXIT_CODES["not_ready"], f"not_ready: {exc}"
    except InputError as exc:
        code, message = EXIT_CODES["bad_input"], f"error: {exc}"
    except Exception as exc:  # a bug: the batch goes on, the summary says so
        code = EXIT_CODES["bug"]
        message = f"bug: {type(exc).__name__}: {exc} ({traceback.format_exc(limit=-1).strip()})"
    seconds = time.perf_counter() - t0
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    if not message and lines:
        message = lines[0].removeprefix("msd-casadi identify: ")
    doc = json.loads(buf.getvalue()) if buf.getvalue().strip() else None
    if doc is not None:
        status = doc["status"]
        codes = list(doc.get("reason_codes", []))
    else:
        status = {
            EXIT_CODES["not_ready"]: "not_ready",
            EXIT_CODES["bad_input"]: "bad_input",
        }.get(code, "bug")
        codes = []
        if status == "not_ready" and "(" in message:
            codes = [message.split("(", 1)[1].split(")", 1)[0]]
    return {
        "record": path,
        "status": status,
        "exit": int(code),
        "reason_codes": codes,
        "message": message,
        "samples": None if doc is None else doc.get("samples"),
        "seconds": seconds,
        "doc": doc,
    }


def run_batch(
    items, out_dir: str, options: dict, identify, versions=None, jobs=None, scheduler=None
) -> int:
    """Identify many records; write one JSON each and the summary; print the table.

    Parameters
    ----------
    items : iterable of str
        Record files and folders (:func:`expand_records`).
    out_dir : str
        Output folder (created if missing): ``<stem>.json`` per record with a
        JSON, ``summary.json`` and ``summary.csv``; none may exist already.
    options : dict
        The options of ``identify`` (:func:`identify_one`).
    identify : callable
        What identifies one record (:func:`identify_one`).
    versions : dict, optional
        The versions the results depend on, for ``summary.json``.
    jobs : int, optional
        Local processes (default: every core; 1: in this process).
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``) to run on instead.

    Returns
    -------
    int
        The batch's exit code (see the module notes).

    Raises
    ------
    InputError
        Before anything is computed: no records, an output that exists or
        is an input, two records with the same name, or no dask.distributed
        (or no scheduler at that address) with ``scheduler``.
    """
    from .io import check_outputs, write_json

    paths = expand_records(items)
    if scheduler is not None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise InputError(
                "--scheduler needs dask.distributed: pip install 'msd_casadi[dask]' (or use --jobs)"
            ) from None
    names = {}
    for path in paths:
        name = _json_name(path)
        if name in names:
            raise InputError(
                f"{names[name]} and {path} would both write {name} into {out_dir}: rename one"
            )
        if name in _SUMMARY:
            raise InputError(f"{path} would write {name}, the summary's name: rename it")
        names[name] = path
    outputs = [os.path.join(out_dir, f) for f in (*names, *_SUMMARY)]
    check_outputs(files=outputs, folders=[out_dir], inputs=paths)
    for path in outputs:
        if os.path.lexists(path):
            raise InputError(
                f"refusing to overwrite {path}: give another --out-dir or remove it first"
            )
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    rows, workers = [], 1

    def collect(row):
        doc = row.pop("doc")
        row["json"] = None
        if doc is not None:
            row["json"] = os.path.join(out_dir, _json_name(row["record"]))
            write_json(row["json"], doc)
        rows.append(row)
        print(f"[{len(rows)}/{len(paths)}] {row['record']}: {row['status']}", file=sys.stderr)

    if scheduler is not None:
        workers = _run_dask(paths, options, identify, scheduler, collect)
    else:
        workers = min(int(jobs) if jobs else (os.cpu_count() or 1), len(paths))
        if workers == 1:
            for path in paths:
                collect(identify_one(path, options, identify))
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context()) as pool:
                futs = [pool.submit(identify_one, path, options, identify) for path in paths]
                for fut in cf.as_completed(futs):
                    collect(fut.result())
    order = {p: i for i, p in enumerate(paths)}
    rows.sort(key=lambda r: order[r["record"]])
    seconds = time.perf_counter() - t0
    code = next(c for c in SEVERITY if c in {r["exit"] for r in rows} | {EXIT_CODES["ok"]})
    counts = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    summary = {
        "records": rows,
        "counts": counts,
        "exit": code,
        "workers": workers,
        "scheduler": scheduler,
        "seconds": seconds,
        "versions": versions or {},
    }
    write_json(os.path.join(out_dir, "summary.json"), summary)
    _write_csv(os.path.join(out_dir, "summary.csv"), rows)
    print(format_summary(rows))
    print(
        f"{len(rows)} records in {seconds:.2f} s on {workers} worker"
        f"{'s' if workers != 1 else ''}: "
        + ", ".join(f"{v} {k}" for k, v in counts.items())
        + f"; exit {code}; wrote {out_dir}/summary.json and summary.csv"
    )
    return code


def format_summary(rows) -> str:
    """The summary table (one line per record)."""
    head = f"{'record':<32}{'status':<13}{'exit':>5}{'samples':>11}{'seconds':>9}  message"
    lines = [head, "-" * len(head)]
    for r in rows:
        name = os.path.basename(r["record"])
        name = name if len(name) < 32 else name[:28] + "..."
        samples = "-" if r["samples"] is None else str(r["samples"])
        msg = r["message"] if len(r["message"]) < 100 else r["message"][:97] + "..."
        lines.append(
            f"{name:<32}{r['status']:<13}{r['exit']:>5}{samples:>11}{r['seconds']:>9.2f}  {msg}"
        )
    return "\n".join(lines)


def _write_csv(path, rows):
    from .io import _atomic

    with _atomic(path) as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["record", "status", "exit", "reason_codes", "samples", "seconds", "json",
                    "message"])  # fmt: skip
        for r in rows:
            w.writerow(
                [r["record"], r["status"], r["exit"], " ".join(r["reason_codes"]),
                 "" if r["samples"] is None else r["samples"], f"{r['seconds']:.3f}",
                 r["json"] or "", r["message"]]
            )  # fmt: skip


def _run_dask(paths, options, identify, scheduler, collect) -> int:
    missing = "--scheduler needs dask.distributed: pip install 'msd_casadi[dask]' (or use --jobs)"
    with dask_client(scheduler, missing) as (client, as_completed):
        workers = max(1, len(client.scheduler_info().get("workers", {})))
        n = len(paths)
        futs = client.map(identify_one, paths, [options] * n, [identify] * n, pure=False)
        for fut in as_completed(futs):
            collect(fut.result())
    return workers
