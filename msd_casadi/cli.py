"""Command line: ``msd-casadi simulate | identify | codegen | sensitivity | demo``.

Exit codes (DESIGN.md section 6, :data:`~msd_casadi.status.EXIT_CODES`):
0 ok; 2 bad input (one line on stderr naming the problem, no output file
written); 3 not_ready, no estimate (one stderr line with the reason code:
``unidentifiable``, ``no_input``, ``no_motion``, ``numerical`` or
``insufficient_excitation``); 4 an estimate that is ``implausible`` or a
``mismatch`` (one stderr line per reason, with its code; the table is
printed and ``--out`` is still written, with ``reasons`` and
``reason_codes``); 1 an unexpected failure (a bug).

``identify`` streams a text record above 64 MiB (``--stream``): bounded
memory for any length, the error bars and validation on the last
:data:`EXCERPT_SAMPLES` samples.  Several records (files, folders) with
``--out-dir`` are a batch (:mod:`msd_casadi.batch`): one JSON each, a
summary, and the exit code of the gravest record (1 > 2 > 3 > 4 > 0).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import math
import os
import sys
import time

import numpy as np

from .errors import InputError, NotReadyError
from .status import EXIT_CODES

EXIT_OK = EXIT_CODES["ok"]
EXIT_CRASH = EXIT_CODES["bug"]
EXIT_BAD_INPUT = EXIT_CODES["bad_input"]
EXIT_NOT_READY = EXIT_CODES["not_ready"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _number(kind=float, strict=True):
    """argparse type: a finite number > 0 (strict) or >= 0."""

    def conv(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not np.isfinite(v) or v < 0 or (strict and v == 0):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'positive' if strict else '>= 0'}")
        return v

    return conv


def _positive(kind=float):
    return _number(kind, strict=True)


def _nonneg(kind=float):
    return _number(kind, strict=False)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="msd-casadi",
        description="Algebraic identification of mass-spring-damper "
        "systems from positions and forces.",
    )
    p.add_argument("--version", action="version", version=version_line())
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="print nothing on stdout (errors and verdicts still go to stderr)",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in (
        _add_simulate,
        _add_identify,
        _add_monitor,
        _add_codegen,
        _add_sensitivity,
        _add_demo,
    ):
        add(sub, common)
    return p


def versions() -> dict:
    """The versions a result depends on: this package, CasADi, NumPy, Python."""
    import platform

    import casadi

    from ._version import __version__

    return {
        "msd_casadi": __version__,
        "casadi": casadi.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def version_line() -> str:
    """``msd-casadi 0.1.0 (casadi 3.8.2, numpy 2.4.6, Python 3.11.7)``."""
    v = versions()
    return (
        f"msd-casadi {v['msd_casadi']} (casadi {v['casadi']}, numpy {v['numpy']}, "
        f"Python {v['python']})"
    )


def _record_options(parser):
    """How to read a record: the model, column mapping, delimiter, sample rate."""
    parser.add_argument(
        "--model",
        default=None,
        metavar="FILE",
        help="JSON model file: any topology of masses, dampers, springs, cubic springs, "
        "Coulomb friction and offsets, the carriages with a measured force (in the order of "
        "the u columns) and known values (default: the chain, one force per carriage)",
    )
    parser.add_argument(
        "--sensors",
        default=None,
        metavar="KINDS",
        help="the kind of each carriage's column, overriding the names y<i>/v<i>/a<i>: "
        "e.g. AAAAAA for accelerometers with an unknown constant bias (upper case: an "
        "offset removed exactly), - for a carriage without a sensor",
    )
    parser.add_argument(
        "--columns",
        default=None,
        metavar="MAP",
        help="map the record's names to the file's columns, e.g. t=TIME,y1=pos_a,u1=F "
        "(a trailing *FACTOR scales: u1=vir*35.15); unmapped columns are ignored",
    )
    parser.add_argument(
        "--delimiter",
        default=None,
        help="of a text file: ',' ';' 'tab' 'space' or one character (default: from the header)",
    )
    parser.add_argument(
        "--fs",
        type=_positive(),
        default=None,
        metavar="HZ",
        help="sample rate: take the samples as uniform at 1/HZ (replaces the time column)",
    )


def _add_simulate(sub, common):
    s = sub.add_parser(
        "simulate", parents=[common], help="simulate the chain under the built-in multisine"
    )
    s.add_argument(
        "--dof",
        type=_positive(int),
        required=True,
        help="number of carriages (1: the oscillator m1, c1, k1)",
    )
    s.add_argument("--out", required=True, help="output CSV (t,y1..yN,u1..uN)")
    s.add_argument("--duration", type=_positive(), default=1.0, help="s (default 1)")
    s.add_argument("--dt", type=_positive(), default=1e-4, help="sample time, s (default 1e-4)")
    s.add_argument("--noise-y", type=_nonneg(), default=0.0, help="position noise std, m")
    s.add_argument(
        "--sensors",
        default=None,
        metavar="KINDS",
        help="what measures each carriage, e.g. yyyaaa: y position (m), v velocity (m/s), "
        "a acceleration (m/s^2); the columns are named y<i>, v<i>, a<i> (default: positions)",
    )
    s.add_argument("--noise-v", type=_nonneg(), default=0.0, help="velocity noise std, m/s")
    s.add_argument("--noise-a", type=_nonneg(), default=0.0, help="acceleration noise std, m/s^2")
    s.add_argument("--noise-u", type=_nonneg(), default=0.0, help="force noise std, N")
    s.add_argument(
        "--seed",
        type=_nonneg(int),
        default=0,
        help="seed of excitation, initial state, noise (and parameters when dof != 6)",
    )
    s.add_argument(
        "--change",
        action="append",
        default=[],
        metavar="NAME:REL[%]@AT[+RAMP]",
        help="a parameter change during the record, e.g. k3:-5%%@25 (a 5 %% loss of k3 at "
        "t = 25 s) or c2:0.3@10+2 (+30 %% over 2 s from t = 10 s); repeatable",
    )
    s.add_argument(
        "--changes",
        default=None,
        metavar="FILE",
        help='a schedule of changes as JSON: [{"parameter": "k3", "relative": -0.05, '
        '"at": 25, "ramp": 0}, ...] (with --change: both apply)',
    )


def _add_monitor(sub, common):
    w = sub.add_parser(
        "monitor",
        parents=[common],
        help="identify every window of a record and detect parameter changes",
    )
    w.add_argument("data", help="a record, as for identify")
    _record_options(w)
    w.add_argument("--window", type=_positive(), required=True, help="estimation window, s")
    _estimator_options(w)
    w.add_argument(
        "--false-alarms",
        type=_positive(),
        default=0.01,
        metavar="PER_HOUR",
        help="expected false alarms per hour of an unchanged structure (default 0.01); "
        "the detector's threshold follows from it",
    )
    w.add_argument(
        "--baseline",
        type=_positive(int),
        default=40,
        help="windows that define the healthy state, again after each event (default 40)",
    )
    w.add_argument(
        "--longest",
        type=_positive(int),
        default=8,
        help="longest run of windows the test averages (default 8)",
    )
    w.add_argument("--out", default=None, help="write windows and events as JSON ('-': to stdout)")
    w.add_argument(
        "--plot", default=None, help="write a figure of the parameter tracks and the events"
    )


def _add_identify(sub, common):
    i = sub.add_parser(
        "identify", parents=[common], help="estimate m, c, k of a chain from a record"
    )
    i.add_argument(
        "data",
        nargs="+",
        help="CSV (or other delimited text) with header t,y1..yN,u1..uN or mapped by "
        "--columns; NPZ with t, y, u; MATLAB .mat (v5/v7, needs scipy); several files "
        "or a folder: a batch (--out-dir)",
    )
    _record_options(i)
    i.add_argument(
        "--window",
        type=_positive(),
        default=None,
        help="restart the estimator every S seconds (default: one window)",
    )
    _estimator_options(i)
    i.add_argument(
        "--out",
        default=None,
        help="write the result as JSON ('-': to stdout, and nothing else goes there)",
    )
    i.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="also print the time axis, the columns read, the input's hash and every segment",
    )
    i.add_argument("--plot", default=None, help="write a PNG of the estimates against time")
    i.add_argument(
        "--refine",
        action="store_true",
        help="also run the output-error (Gauss-Newton) refinement over the reported window "
        "and report its estimate and covariance",
    )
    i.add_argument(
        "--report",
        default=None,
        metavar="DIR",
        help="write figures into DIR: simulated vs measured positions, residual "
        "autocorrelation, FRF, parameter convergence with +-2 std bands",
    )
    i.add_argument(
        "--truth",
        default=None,
        help="JSON of true parameters (as written by simulate) to print relative errors",
    )
    i.add_argument(
        "--out-dir",
        default=None,
        metavar="DIR",
        help="several records (files and/or folders): write <stem>.json per record and "
        "summary.json / summary.csv into DIR (nothing existing is overwritten)",
    )
    i.add_argument(
        "--jobs",
        type=_positive(int),
        default=None,
        metavar="N",
        help="several records: local processes (default: every core)",
    )
    i.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="several records: run on this Dask scheduler (tcp://host:8786; needs "
        "dask.distributed, and the files readable by the workers)",
    )
    i.add_argument(
        "--stream",
        choices=["auto", "always", "never"],
        default="auto",
        help="read a text record chunk by chunk in bounded memory (auto: above 64 MiB); the "
        "error bars, validation, --refine, --report and --plot then use the last "
        f"{EXCERPT_SAMPLES} samples of the reported segment (the JSON's 'excerpt')",
    )


def _add_codegen(sub, common):
    g = sub.add_parser(
        "codegen", parents=[common], help="write the estimator as static-memory C for firmware"
    )
    g.add_argument("--dof", type=_positive(int), default=None, help="carriages of the chain")
    g.add_argument(
        "--model",
        default=None,
        metavar="FILE",
        help="JSON model file (any topology, nonlinear elements) instead of the chain of --dof",
    )
    g.add_argument(
        "--sensors",
        default=None,
        metavar="KINDS",
        help="what the measured vector holds per carriage, fixed in the module: y position, "
        "v velocity, a acceleration (upper case: with an unknown offset), e.g. yyyaaa "
        "(default: positions)",
    )
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--precision", choices=["double", "float"], default="double")
    g.add_argument("--prefix", default="msd", help="prefix of every C symbol (default msd)")
    g.add_argument(
        "--solve-every",
        type=_positive(int),
        default=1,
        metavar="K",
        help="solve the normal equations every K samples (default 1)",
    )
    _estimator_options(g)


def _add_sensitivity(sub, common):
    e = sub.add_parser(
        "sensitivity",
        parents=[common],
        help="predicted and Monte Carlo standard deviations of the "
        "estimate (and the Cramer-Rao bound) for given noise levels",
    )
    e.add_argument(
        "data",
        nargs="?",
        default=None,
        help="noise-free record (CSV t,y1..yN,u1..uN "
        "or NPZ) to linearise about; default: the built-in benchmark (--dof)",
    )
    _record_options(e)
    e.add_argument(
        "--dof",
        type=_positive(int),
        default=None,
        help="carriages of the built-in benchmark chain (default 6)",
    )
    e.add_argument("--noise-y", type=_nonneg(), required=True, help="position noise std, m")
    e.add_argument("--noise-u", type=_nonneg(), default=0.0, help="force noise std, N")
    e.add_argument(
        "--runs",
        type=_nonneg(int),
        default=200,
        help="Monte Carlo realisations (default 200; 0: prediction only)",
    )
    e.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the Monte Carlo on this Dask scheduler (tcp://host:8786)",
    )
    e.add_argument(
        "--workers", type=_positive(int), default=None, help="local processes (default: every core)"
    )
    e.add_argument(
        "--window",
        type=_positive(),
        default=None,
        help="estimation window, s (default 0.5; with data: the whole record)",
    )
    e.add_argument(
        "--dt",
        type=_positive(),
        default=1e-4,
        help="sample time of the benchmark, s (default 1e-4)",
    )
    _estimator_options(e)
    e.add_argument("--seed", type=_nonneg(int), default=0, help="Monte Carlo seed (default 0)")
    e.add_argument(
        "--param",
        default=None,
        metavar="NAME",
        help="parameter whose Monte Carlo histogram is drawn (default: the least accurate one)",
    )
    e.add_argument(
        "--truth",
        default=None,
        help="JSON of true parameters and x0 (as written by "
        "simulate; default data.params.json beside the data if present)",
    )
    e.add_argument(
        "--tables",
        action="store_true",
        help="also print how the predicted bias and std change with the sample "
        "time, window, extra integrations, ADC step and (benchmark only) an unmodelled "
        "spring between carriages 2 and 4 (one Jacobian per row)",
    )
    e.add_argument(
        "--out",
        default=".",
        help="directory for sensitivity.png and sensitivity.json (default: the current one)",
    )


def _add_demo(sub, common):
    d = sub.add_parser(
        "demo",
        parents=[common],
        help="the paper's 6-DOF case: GPI tracking control with on-line "
        "identification (true, nominal and adaptive-like runs)",
    )
    d.add_argument("--out", default=None, help="directory for the PNG figures and summary.json")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # the report's stream: stdout; stderr under --out - with -v; nowhere with -q
    # or --out - alone (stdout then carries the JSON only)
    args.stdout = sys.stdout
    to_stdout = getattr(args, "out", None) == "-" and args.command in ("identify", "monitor")
    report, devnull = sys.stdout, None
    if args.quiet or (to_stdout and not args.verbose):
        report = devnull = open(os.devnull, "w")
    elif to_stdout:
        report = sys.stderr
    try:
        with contextlib.redirect_stdout(report):
            return {
                "simulate": cmd_simulate,
                "identify": cmd_identify,
                "monitor": cmd_monitor,
                "codegen": cmd_codegen,
                "sensitivity": cmd_sensitivity,
                "demo": cmd_demo,
            }[args.command](args)
    except NotReadyError as exc:  # before InputError, its base class
        print(f"msd-casadi {args.command}: {exc}", file=sys.stderr)
        return EXIT_NOT_READY
    except InputError as exc:
        print(f"msd-casadi {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # the reader stopped (| head): no traceback, no more output
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115  (the interpreter's flush at exit)
        return EXIT_OK
    finally:
        if devnull is not None:
            devnull.close()


# -- simulate -------------------------------------------------------------------
def _params_path(csv_path):
    root, _ = os.path.splitext(csv_path)
    return root + ".params.json"


def cmd_simulate(args) -> int:
    from .io import check_outputs, write_csv, write_json
    from .model import chain
    from .plant import benchmark_record, parse_change, random_chain_theta, theta_schedule

    check_outputs(
        files=[args.out, _params_path(args.out)], inputs=[args.changes] if args.changes else ()
    )
    n = args.dof
    if args.duration < 8 * args.dt:
        raise InputError(f"--duration {args.duration} s is shorter than 8 samples of {args.dt} s")
    model = chain(n)
    changes = [parse_change(text) for text in args.change]
    if args.changes:
        changes += _read_changes(args.changes)
    theta = None if n == 6 else random_chain_theta(n, seed=args.seed)
    theta_schedule(model, theta if theta is not None else np.ones(model.n_params), changes, [0.0])
    kinds = model.with_sensors(args.sensors).sensors if args.sensors else ("y",) * n
    if "-" in kinds:
        raise InputError("--sensors: simulate writes a column for every carriage (no '-')")
    noise = {"y": args.noise_y, "v": args.noise_v, "a": args.noise_a}
    rec = benchmark_record(
        duration=args.duration,
        dt=args.dt,
        noise_y=np.array([noise[k.lower()] for k in kinds]),
        noise_u=args.noise_u,
        seed=args.seed,
        n=n,
        theta=theta,
        changes=changes,
        sensors=args.sensors,
    )
    write_csv(args.out, rec.t, rec.y, rec.u, sensors=kinds)
    extra = {}
    if changes:
        extra = {
            "changes": [dataclasses.asdict(c) for c in changes],
            "parameters_final": model.split(rec.theta_t[-1]),
        }
    write_json(
        _params_path(args.out),
        {
            "parameters": model.split(rec.theta),
            **extra,
            "names": model.names,
            "dt": args.dt,
            "duration": args.duration,
            "noise_y": args.noise_y,
            "noise_v": args.noise_v,
            "noise_a": args.noise_a,
            "sensors": "".join(kinds),
            "noise_u": args.noise_u,
            "seed": args.seed,
            "x0": rec.x0.tolist(),
            "excitation": "five unit sines per force, log-spaced 0.5-20 Hz, seeded phases",
        },
    )
    print(f"wrote {args.out} ({rec.t.size} samples, {n} DOF) and {_params_path(args.out)}")
    return EXIT_OK


def _read_changes(path):
    """The schedule file of ``simulate --changes``."""
    from .plant import Change

    try:
        with open(path) as fh:
            items = json.load(fh)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read the change schedule {path}: {exc}") from None
    if not isinstance(items, list):
        raise InputError(f"{path}: a change schedule is a JSON list of changes")
    out = []
    for k, item in enumerate(items):
        if not isinstance(item, dict) or not {"parameter", "relative", "at"} <= set(item):
            raise InputError(
                f"{path}: change {k + 1} needs parameter, relative and at (and may give ramp)"
            )
        extra = set(item) - {"parameter", "relative", "at", "ramp"}
        if extra:
            raise InputError(f"{path}: change {k + 1} has unknown keys {sorted(extra)}")
        out.append(
            Change(str(item["parameter"]), item["relative"], item["at"], item.get("ramp", 0.0))
        )
    return out


# -- monitor ----------------------------------------------------------------------
def cmd_monitor(args) -> int:
    from .io import check_outputs, load_record, write_json
    from .monitoring import DetectorSettings, monitor

    to_stdout = args.out == "-"
    check_outputs(
        files=[None if to_stdout else args.out, args.plot],
        inputs=[args.data, args.model],
        figures=[args.plot],
    )
    model = _read_model(args)
    detector = DetectorSettings(
        false_alarms_per_hour=args.false_alarms, baseline=args.baseline, longest=args.longest
    )
    rec = load_record(args.data, columns=args.columns, delimiter=args.delimiter, fs=args.fs)
    if len(rec.segments) > 1:
        raise InputError(
            f"{args.data}: {len(rec.segments) - 1} gap(s) in the time stamps; monitor needs "
            "one uninterrupted record (split it, or identify the segments)"
        )
    model = _check_against_model(rec.sensors, rec.u.shape[1], model, args)
    duration = rec.dt * (rec.t.size - 1)
    need = (args.baseline + 2) * args.window
    if duration < need:
        raise InputError(
            f"{args.data}: {duration:.6g} s of record gives {int(duration // args.window)} "
            f"windows of {args.window:g} s; the detector needs {args.baseline} (--baseline) to "
            f"learn the healthy state and 2 to test: at least {need:.6g} s"
        )
    t0 = time.perf_counter()
    res = monitor(
        rec.t, rec.y, rec.u, args.window, model=model, settings=_settings(args), detector=detector
    )
    elapsed = time.perf_counter() - t0
    used = sum(w["used"] for w in res.windows)
    print(
        f"{_describe_model(model, rec.y.shape[1])}, {rec.t.size} samples at dt = {rec.dt:.6g} s, "
        f"{len(res.windows)} windows of {args.window:g} s ({used} used), threshold "
        f"|T| > {res.threshold:.3g} for {args.false_alarms:g} false alarms per hour, "
        f"{elapsed:.2f} s"
    )
    for ev in res.events:
        what = ", ".join(f"{k} {100 * v:+.2f} %" for k, v in ev.parameters.items())
        print(f"event at t = {ev.t_detect:.6g} s (change at ~{ev.t_change:.6g} s): {what}")
    if not res.events:
        print("no change detected")
    if used < args.baseline + 2:
        print(
            f"msd-casadi monitor: not_ready (insufficient_excitation): only {used} of "
            f"{len(res.windows)} windows gave a usable estimate (ready, physical, not "
            f"rejected); the detector needs {args.baseline + 2}",
            file=sys.stderr,
        )
        return EXIT_NOT_READY
    if args.plot:
        from .plots import plot_monitor

        plot_monitor(res, path=args.plot)
    if args.out:
        doc = res.as_dict()
        if to_stdout:
            args.stdout.write(json.dumps(doc, indent=2, allow_nan=False) + "\n")
            args.stdout.flush()
        else:
            write_json(args.out, doc)
    return EXIT_OK


def _read_model(args):
    """The model of ``--model`` (None: the chain of the record's size)."""
    if args.model is None:
        return None
    from .model import load_model

    model = load_model(args.model)
    if getattr(args, "refine", False) and not model.is_linear:
        raise InputError(
            "--refine: the output-error refinement simulates a linear model exactly; "
            f"{args.model} has nonlinear elements"
        )
    return model


def _check_against_model(kinds, nu, model, args):
    """The record's columns (``kinds``: per carriage y, v, a from the column
    names, - for none; ``nu`` forces) against the model (or the chain's one
    force per carriage); returns the model with the record's sensors (None:
    the chain of positions, as the estimator infers it)."""
    from .model import chain

    if getattr(args, "sensors", None):
        from .model import parse_sensors

        kinds = parse_sensors(args.sensors, len(kinds))
    n = len(kinds)
    if model is None:
        if n != nu:
            raise InputError(
                f"{args.data}: {n} position columns but {nu} force columns; the chain "
                "needs one force per carriage (describe another layout with --model)"
            )
        if all(k == "y" for k in kinds):
            return None
        model = chain(n)
    elif n > model.n or nu != model.n_inputs:
        raise InputError(
            f"{args.data}: {n} position and {nu} force columns, but the model {args.model} "
            f"has {model.n} carriages and {model.n_inputs} measured force(s) ('forces')"
        )
    kinds = tuple(kinds) + ("-",) * (model.n - n)  # trailing carriages without a column
    return model if all(k == "y" for k in kinds) else model.with_sensors(kinds)


def _model_json(path):
    """The JSON's ``model``: None for the chain, else the file, its hash and what it holds."""
    if path is None:
        return None
    from .io import _sha256

    with open(path, encoding="utf-8-sig") as fh:
        content = json.load(fh)
    return {"path": os.path.abspath(path), "sha256": _sha256(path), "content": content}


def _describe_model(model, n) -> str:
    """One phrase: the chain, or a model file's size and nonlinear elements."""
    if model is None:
        return f"{n}-DOF chain"
    sensors = f", sensors {''.join(model.sensors)}" if model.sensed else ""
    if model.kind == "chain":
        return f"{model.n}-DOF chain{sensors}"
    extra = ""
    if model.n_signals:
        kinds = sorted({k for k, _, _ in model.signal_kinds})
        extra = " with " + ", ".join(k.replace("_", " ") for k in kinds)
    return f"{model.n}-carriage model{extra} ({model.n_params} parameters){sensors}"


# -- identify ---------------------------------------------------------------------
def _load_truth(path, names):
    from .model import parameter_kind

    try:
        with open(path) as fh:
            obj = json.load(fh)
        flat = []
        for key in dict.fromkeys(parameter_kind(nm) for nm in names):
            flat += obj["parameters"][key]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read true parameters from {path}: {exc}") from None
    if len(flat) != len(names):
        raise InputError(f"{path} has {len(flat)} parameters, the model has {len(names)}")
    return np.asarray(flat, dtype=float)


def format_table(names, theta, truth=None, std=None, refined=None) -> str:
    """A readable table of estimates (and errors against the truth).

    ``std``: predicted standard deviations (a column); ``refined``: the
    output-error refinement's ``(theta, std)`` (two columns)."""
    from .model import unit_of

    head = f"{'parameter':<16}{'estimate':>14}"
    if std is not None:
        head += f"{'std':>11}"
    if refined is not None:
        head += f"{'refined':>14}{'ref. std':>11}"
    if truth is not None:
        head += f"{'true':>14}{'rel. error':>12}"
    lines = [head, "-" * len(head)]
    for j, name in enumerate(names):
        est = "not ready" if not np.isfinite(theta[j]) else f"{theta[j]:.6g}"
        line = f"{name + ' [' + unit_of(name) + ']':<16}{est:>14}"
        if std is not None:
            line += f"{std[j]:>11.3g}"
        if refined is not None:
            line += f"{refined[0][j]:>14.6g}{refined[1][j]:>11.3g}"
        if truth is not None:
            err = theta[j] / truth[j] - 1 if truth[j] != 0 else theta[j] - truth[j]
            line += f"{truth[j]:>14.6g}{err:>12.2e}"
        lines.append(line)
    return "\n".join(lines)


def _identify_many(args, paths) -> int:
    """``identify`` of several records (:mod:`msd_casadi.batch`)."""
    from .batch import run_batch

    for flag, value in (
        ("--out", args.out),
        ("--plot", args.plot),
        ("--report", args.report),
        ("--truth", args.truth),
    ):
        if value is not None:
            raise InputError(
                f"{flag} is for one record; with several, --out-dir DIR gets one JSON each "
                "and the summary"
            )
    if args.out_dir is None:
        folders = [p for p in paths if os.path.isdir(p)]
        if folders:
            raise InputError(
                f"cannot read {folders[0]}: it is a directory, not a record file; to identify "
                "the records in a folder, give --out-dir DIR for their JSON and the summary"
            )
        raise InputError(
            "several records (or a folder) need --out-dir DIR for their JSON and the summary"
        )
    options = {k: v for k, v in vars(args).items() if k not in ("stdout", "data")}
    options.update(out_dir=None, jobs=None, scheduler=None)
    return run_batch(
        paths,
        args.out_dir,
        options,
        cmd_identify,
        versions=versions(),
        jobs=args.jobs,
        scheduler=args.scheduler,
    )


def cmd_identify(args) -> int:
    from .io import check_outputs, write_json
    from .report import REPORT_FIGURES

    paths = args.data if isinstance(args.data, list) else [args.data]
    if len(paths) > 1 or os.path.isdir(paths[0]) or getattr(args, "out_dir", None) is not None:
        return _identify_many(args, paths)
    if getattr(args, "jobs", None) is not None or getattr(args, "scheduler", None) is not None:
        raise InputError("--jobs and --scheduler are for several records (with --out-dir)")
    args.data = paths[0]

    to_stdout = args.out == "-"
    report_files = [os.path.join(args.report, f) for f in REPORT_FIGURES] if args.report else []
    check_outputs(
        files=[None if to_stdout else args.out, args.plot, *report_files],
        folders=[args.report],
        inputs=[args.data, args.truth, args.model],
        figures=[args.plot],
    )
    settings = _settings(args)
    t0 = time.perf_counter()
    rec, fits, model = _read_and_fit(args, settings, _read_model(args))
    elapsed = time.perf_counter() - t0
    main_i = max((i for i, f in enumerate(fits) if f is not None), key=lambda i: _length(rec, i))
    est = fits[main_i]
    truth = _load_truth(args.truth, est.model.names) if args.truth else None
    n = est.model.n
    verdict = est.verdict_
    if est.status_ == "not_ready":
        print(
            f"msd-casadi identify: not_ready ({verdict.reason_codes[0]}): {verdict.reasons[0]}",
            file=sys.stderr,
        )
        return EXIT_NOT_READY
    samples = _length(rec, main_i)
    seg = rec.segment(main_i)
    start = getattr(rec, "excerpt_start", 0)
    t_assess = time.perf_counter()
    extra = _assess(est, *seg, refine_it=args.refine, start=start)
    t_assess = time.perf_counter() - t_assess
    status, reasons, codes = _combined_verdict(est, extra)
    print(
        f"{_describe_model(model, n)}, {samples} samples at dt = {est.dt:.6g} s, "
        f"window {'whole record' if args.window is None else f'{args.window:g} s'}, "
        f"{settings.describe()}"
    )
    if isinstance(rec, _StreamedRecord):
        rec.print_stream(main_i, elapsed)
    if rec.on_grid and not args.verbose:
        print(
            f"time stamps put on their fitted grid: dt = {rec.dt:.9g} s, the largest "
            f"deviation {rec.time_jitter:.2g} of dt (-v: more)"
        )
    if len(rec.segments) > 1:
        a, b = rec.segments[main_i]
        print(
            f"{len(rec.segments) - 1} gap(s) split the record into {len(rec.segments)} "
            f"segments, each identified from its own start; reported: segment {main_i + 1}, "
            f"the longest (t = {rec.t[a]:.6g}-{rec.t[b - 1]:.6g} s)"
        )
    if args.verbose:
        _print_input(rec, args)
    bars, refined = extra["bars"], extra["refined"]
    print(
        format_table(
            est.model.names,
            est.theta_,
            truth,
            std=None if bars is None else bars.std,
            refined=None if refined is None else (refined.theta, refined.std),
        )
    )
    _print_assessment(extra, est)
    condition = 1 / est.rcond_ if est.rcond_ > 0 else math.inf
    ready = "no time of readiness" if est.t_ready_ is None else f"ready at t = {est.t_ready_:.4g} s"
    print(
        f"status {est.status_}, {ready}, condition {condition:.3g}, "
        f"residual {verdict.residual_ratio if verdict.residual_ratio is not None else math.nan:.3g}"
        f" x the noise's, {elapsed:.2f} s"
    )
    if status != est.status_.value:
        print(f"status after validation: {status}")
    if args.verbose and len(rec.segments) > 1:
        _print_segments(rec, fits, main_i)
    if reasons:  # one line: the codes, the first reason, how many more
        joined = ", ".join(dict.fromkeys(codes))
        more = len(reasons) - 1
        tail = f" (and {more} more reason{'s' * (more > 1)}: see --out)" if more else ""
        print(
            f"msd-casadi identify: {status} ({joined}): {reasons[0]}{tail}",
            file=sys.stderr,
        )
    if args.plot:
        from .plots import plot_estimates

        plot_estimates(est, truth=truth, path=args.plot)
    if args.report and extra["validation"] is not None:
        from .report import write_report

        paths = write_report(args.report, est, seg[0], seg[1], extra["validation"], bars)
        print(f"wrote {', '.join(paths)}")
    elif args.report:
        print(f"no figures in {args.report}: the identified model could not be simulated")
    if args.out:
        doc = _identify_record(rec, fits, main_i, args, settings)
        offset = float(rec.t[rec.segments[main_i][0]])
        doc.update(_assessment_json(est, extra, offset))
        if isinstance(rec, _StreamedRecord):
            doc.update(rec.as_json(main_i, offset))
        doc.update(status=status, reasons=list(reasons), reason_codes=list(codes))
        doc["timing"] = {"read_and_identify_s": elapsed, "assess_s": t_assess}
        if to_stdout:
            args.stdout.write(json.dumps(doc, indent=2, allow_nan=False) + "\n")
            args.stdout.flush()
        else:
            write_json(args.out, doc)
    return EXIT_CODES[status]


#: Samples of the reported window the output-error refinement runs over
#: (its last ones): its Jacobian holds N x n x (p + 2n) numbers (35 MB for
#: the 6-DOF chain).
REFINE_MAX_SAMPLES = 20_000


def _assess(est, t, y, u, refine_it=False, start=0) -> dict:
    """Error bars, modes, validation (and the refinement) of a fitted segment
    (or of its excerpt from sample ``start`` on: ``t`` then counts from the
    segment's start too); an entry is None when it cannot be computed, with
    the reason in ``notes``."""

    out = {"bars": None, "modes": None, "validation": None, "refined": None, "notes": []}
    # extreme records (values near the float range) give overflows: they end as a note
    with np.errstate(all="ignore"):
        _assess_parts(est, t, y, u, refine_it, out, start)
    return out


def _finite(*arrays) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in arrays)


def _assess_parts(est, t, y, u, refine_it, out, start=0):
    from .analysis import error_bars, modes, refine, reported_window, validate, window_span

    failures = (InputError, np.linalg.LinAlgError, ValueError, OverflowError)
    try:
        bars = error_bars(est, t, y, u, start=start)
        if _finite(bars.cov):
            out["bars"] = bars
        else:
            out["notes"].append("no error bars: the covariance is not finite")
    except failures as exc:
        out["notes"].append(f"no error bars: {exc}")
    bars = out["bars"]
    try:
        ms = modes(est.model, est.theta_, None if bars is None else bars.cov)
        values = [[m.frequency, m.damping_ratio, m.damped_frequency] for m in ms]
        stds = [[m.std_frequency or 0.0, m.std_damping_ratio or 0.0] for m in ms]
        if _finite(values, stds) if ms else True:
            out["modes"] = ms
        else:
            out["notes"].append("no modes: the eigenvalues are not finite")
    except failures as exc:
        out["notes"].append(f"no modes: {exc}")
    try:
        val = validate(
            est.model, est.theta_, t, y, u, noise_y=None if bars is None else bars.noise_y
        )
        if _finite(val.y_sim):
            out["validation"] = val
        else:
            out["notes"].append("no validation: the simulation is not finite")
    except failures as exc:
        out["notes"].append(f"no validation: {exc}")
    if refine_it:
        w = reported_window(est)
        a, b = window_span(est, w) if w is not None else (start, start + t.size)
        b = min(b - start, t.size)
        a = max(a - start, b - REFINE_MAX_SAMPLES, 0)
        try:
            res = refine(est.model, t[a:b] - t[a], y[a:b], u[a:b], est.theta_)
            if _finite(res.theta, res.cov):
                res.t_start, res.t_end = float(t[a]), float(t[b - 1])
                out["refined"] = res
            else:
                out["notes"].append("no refinement: its estimate is not finite")
        except failures as exc:
            out["notes"].append(f"no refinement: {exc}")


def _combined_verdict(est, extra):
    """The estimator's verdict with the validation's: ``(status, reasons, codes)``
    as JSON strings; an inadequate model makes an ``ok`` estimate a ``mismatch``
    (reason code ``residual``); ``implausible`` stays (the graver status)."""
    from .status import Reason, Status

    v = est.verdict_
    status = est.status_.value
    reasons = list(v.reasons)
    codes = [str(c) for c in v.reason_codes]
    val = extra["validation"]
    if val is not None and not val.adequate:
        reasons += val.reasons
        codes += [Reason.RESIDUAL.value] * len(val.reasons)
        if est.status_ is Status.OK:
            status = Status.MISMATCH.value
    return status, tuple(reasons), tuple(codes)


def _print_assessment(extra, est):
    """The modes and the validation, after the table."""
    bars, ms, val = extra["bars"], extra["modes"], extra["validation"]
    eff = getattr(est, "efficient_", None)
    if eff is not None:
        print(
            f"method efficient: {eff['steps']} windows from an IV step (blocks of "
            f"{eff['decimation']} samples), {eff['shortened']} shortened by the safeguard; the "
            "first two windows are the algebraic estimate"
        )

    if bars is not None:
        what = (
            "the reported window"
            if bars.basis == "window"
            else f"a representative window (the last {bars.samples} samples of the reported one)"
        )
        how = (
            "the instrumental-variable covariance of the efficient method over"
            if bars.source == "efficient"
            else "the Jacobians of"
        )
        print(
            f"std: first order, from the noise the record shows and {how} "
            f"{what}, t = {bars.t_start:.6g}-{bars.t_end:.6g} s ({bars.seconds:.2f} s)"
        )
    if extra["refined"] is not None:
        r = extra["refined"]
        print(
            f"refined: output-error Gauss-Newton over t = {r.t_start:.6g}-{r.t_end:.6g} s, "
            f"{r.iterations} iterations, {'converged' if r.converged else 'not converged'}, "
            f"residual std {r.sigma:.3g} m"
        )
    if ms:
        head = f"{'mode':<6}{'f [Hz]':>12}{'std':>10}{'zeta [-]':>12}{'std':>10}"
        lines = [head, "-" * len(head)]
        for i, md in enumerate(ms):
            sf = "-" if md.std_frequency is None else f"{md.std_frequency:.3g}"
            sz = "-" if md.std_damping_ratio is None else f"{md.std_damping_ratio:.3g}"
            lines.append(
                f"{i + 1:<6}{md.frequency:>12.6g}{sf:>10}{md.damping_ratio:>12.4g}{sz:>10}"
            )
        print("\n".join(lines))
    if val is not None:
        names = est.model.channel_names
        fits = ", ".join(f"{names[i]} {f:.2f}" for i, f in enumerate(val.fit))
        print(
            f"validation: fit % {fits} (the noise allows {val.fit_noise.min():.2f}-"
            f"{val.fit_noise.max():.2f}); simulation error {val.error_ratio.min():.3g}-"
            f"{val.error_ratio.max():.3g} x the noise; error autocorrelation outside its 99 % "
            f"band at {val.acf_outside.min()}-{val.acf_outside.max()} of "
            f"{val.acf.shape[0] - 1} lags; adequate {'yes' if val.adequate else 'no'}"
        )
    for note in extra["notes"]:
        print(note)


def _assessment_json(est, extra, offset) -> dict:
    """The JSON fields of the error bars, modes, validation and refinement
    (times on the record's clock: ``offset`` is the segment's start)."""
    bars, ms, val, ref = extra["bars"], extra["modes"], extra["validation"], extra["refined"]
    doc = {"std": None, "error_bars": None, "modes": None, "validation": None}
    if bars is not None:
        doc["std"] = est.model.split(bars.std)
        eb = bars.as_dict()
        eb.update(t_start=eb["t_start"] + offset, t_end=eb["t_end"] + offset)
        doc["error_bars"] = eb
    if ms is not None:
        doc["modes"] = [md.as_dict() for md in ms]
    if val is not None:
        doc["validation"] = val.as_dict()
    doc["adequate"] = None if val is None else bool(val.adequate)
    if ref is not None:
        doc["refined"] = {
            "parameters": est.model.split(ref.theta),
            "std": est.model.split(ref.std),
            "cov": ref.cov.tolist(),
            "sigma": ref.sigma,
            "iterations": ref.iterations,
            "converged": bool(ref.converged),
            "t_start": ref.t_start + offset,
            "t_end": ref.t_end + offset,
        }
    doc["notes"] = list(extra["notes"])
    return doc


#: Samples at the end of the reported segment of a streamed record that are
#: kept for its assessment (error bars, modes, validation, FRF, --refine,
#: --report, --plot): 52 s at 10 kHz, 50 MB for the 6-DOF chain.
EXCERPT_SAMPLES = 1 << 19


def _read_and_fit(args, settings, model=None):
    """The record (streamed, or read whole), one fitted estimator per segment,
    and the model with the record's sensors (None: the chain of positions)."""
    from .io import load_record

    if _streamed(args):
        return _stream_segments(args, settings, model)
    rec = load_record(args.data, columns=args.columns, delimiter=args.delimiter, fs=args.fs)
    model = _check_against_model(rec.sensors, rec.u.shape[1], model, args)
    return rec, _fit_segments(rec, args.window, settings, model), model


def _streamed(args) -> bool:
    """Whether ``identify`` streams the record (``--stream``; auto: a text
    file above :data:`~msd_casadi.io.STREAM_MIN_BYTES`)."""
    from .io import STREAM_MIN_BYTES

    mode = getattr(args, "stream", "auto")
    text = os.path.splitext(args.data)[1].lower() not in (".npz", ".mat")
    if mode == "always" and not text:
        raise InputError(f"{args.data}: --stream always reads delimited text only, not NPZ/MAT")
    if mode != "auto":
        return mode == "always"
    return text and os.path.isfile(args.data) and os.path.getsize(args.data) > STREAM_MIN_BYTES


class _Tail:
    """The last ``size`` samples of a segment (a ring buffer)."""

    def __init__(self, size, n, m):
        self.y, self.u = np.empty((size, n)), np.empty((size, m))
        self.size, self.count = size, 0

    def add(self, y, u):
        K = y.shape[0]
        if K >= self.size:
            idx = (self.count + K - self.size + np.arange(self.size)) % self.size
            self.y[idx], self.u[idx] = y[-self.size :], u[-self.size :]
            self.count += K
            return
        i = self.count % self.size
        first = min(K, self.size - i)
        self.y[i : i + first], self.u[i : i + first] = y[:first], u[:first]
        self.y[: K - first], self.u[: K - first] = y[first:], u[first:]
        self.count += K

    def arrays(self):
        """``(start, y, u)``: the samples kept in time order, ``start`` the index
        of the first in the segment."""
        kept = min(self.count, self.size)
        order = (np.arange(kept) + (self.count - kept)) % self.size
        return self.count - kept, self.y[order], self.u[order]


class _Summary:
    """What the JSON and the -v lines need of a segment that is not reported."""

    def __init__(self, est):
        self.status_, self.verdict_ = est.status_, est.verdict_
        self.t_ready_, self.theta_ = est.t_ready_, est.theta_


class _Times:
    """``rec.t[k]`` of a streamed record: the time of sample k (s from the
    first stamp) on its segment's grid."""

    def __init__(self, rec):
        self.rec = rec

    def __getitem__(self, k):
        for (a, b), (ta, _) in zip(self.rec.segments, self.rec.segment_times):
            if a <= k < b:
                return ta + (k - a) * self.rec.dt
        raise IndexError(k)


class _StreamedRecord:
    """A record identified chunk by chunk: what ``identify`` reads of a
    :class:`~msd_casadi.io.MeasuredRecord`, from the stream, plus the excerpt
    kept of the reported segment."""

    def __init__(self, stream):
        self.source, self.dt, self.t0 = stream.source, stream.dt, stream.t0
        self.dt_fitted, self.time_jitter = stream.dt_fitted, stream.time_jitter
        self.samples, self.sha256 = stream.samples, stream.sha256
        self.columns, self.delimiter = stream.columns, stream.delimiter
        self.segments = [tuple(s) for s in stream.segments]
        self.segment_times = [tuple(s) for s in stream.segment_times]
        self.on_grid = False
        self.t = _Times(self)
        self.excerpt = None  # (segment, start in it, y, u)
        self.excerpt_start = 0
        self.excerpt_abs = 0

    def segments_info(self):
        return [
            {"t_start": ta, "t_end": tb, "samples": int(b - a)}
            for (a, b), (ta, tb) in zip(self.segments, self.segment_times)
        ]

    def segment(self, i):
        """The excerpt kept of segment ``i`` (the reported one) as ``(t, y, u)``,
        ``t`` from the segment's first sample."""
        seg, start, y, u = self.excerpt
        if seg != i:
            raise InputError(f"segment {i + 1} was not kept")
        return (start + np.arange(y.shape[0])) * self.dt, y, u

    def print_stream(self, main_i, elapsed):
        """The line saying the record was streamed and what the excerpt is."""
        kept = self.excerpt[2].shape[0]
        print(
            f"streamed: {self.samples} samples read in chunks, {self.samples / elapsed:.3g} "
            f"samples/s; error bars, validation and figures from the last {kept} "
            f"samples of the reported segment (t = {self.t[self.excerpt_abs]:.6g}-"
            f"{self.t[self.segments[main_i][1] - 1]:.6g} s)"
        )

    def as_json(self, main_i, offset) -> dict:
        seg, start, y, _ = self.excerpt
        a = self.segments[seg][0]
        return {
            "streamed": True,
            "dt_fitted": self.dt_fitted,
            "excerpt": {
                "t_start": offset + start * self.dt,
                "t_end": offset + (start + y.shape[0] - 1) * self.dt,
                "samples": int(y.shape[0]),
                "first_sample": int(a + start),
                "note": "streamed record: the estimate, windows and verdict cover the whole "
                "record; std/error_bars, modes, validation, refined and the figures are from "
                "this excerpt, the end of the reported segment",
            },
        }


def _stream_segments(args, settings, model=None):
    """Identify a text record chunk by chunk: ``(record, fits)`` as
    :func:`_fit_segments` gives them, the reported (longest) segment's
    estimator in full and the others as summaries; memory bounded by a
    chunk, the estimator's state and :data:`EXCERPT_SAMPLES` samples."""
    from .identification import AlgebraicEstimator
    from .io import _sensor_kinds, open_stream

    stream = open_stream(args.data, columns=args.columns, delimiter=args.delimiter, fs=args.fs)
    kinds = _sensor_kinds(list(stream.columns), args.data)
    n = sum(k != "-" for k in kinds)  # measured columns
    m = sum(k[0] == "u" for k in stream.columns)
    model = _check_against_model(kinds, m, model, args)
    every = max(1, stream.samples_estimate // 20000)
    fits, best, best_len = [], None, -1
    for seg, group in itertools.groupby(stream, key=lambda c: c[0]):
        tail = _Tail(EXCERPT_SAMPLES, n, m)

        def chunks(group=group, tail=tail):
            for _, y, u in group:  # noqa: B031 (one pass)
                tail.add(y, u)
                yield y, u

        est = AlgebraicEstimator(model=model, window=args.window, settings=settings)
        try:
            est.fit_stream(chunks(), stream.dt, record_every=every, samples=stream.samples_estimate)
        except InputError:
            if tail.count >= 8:
                raise
            fits.append(None)
            continue
        if tail.count > best_len:
            if best is not None:
                fits[best[0]] = _Summary(fits[best[0]])
            best, best_len = (seg, *tail.arrays()), tail.count
            fits.append(est)
        else:
            fits.append(_Summary(est))
    rec = _StreamedRecord(stream)
    if best is None:
        raise InputError(
            f"{args.data}: every segment between the gaps has fewer than 8 samples "
            f"(the longest {max(b - a for a, b in rec.segments)})"
        )
    rec.excerpt = best
    rec.excerpt_start = best[1]
    rec.excerpt_abs = rec.segments[best[0]][0] + best[1]
    return rec, fits, model


def _length(rec, i) -> int:
    a, b = rec.segments[i]
    return b - a


def _fit_segments(rec, window, settings, model=None):
    """One fitted estimator per segment of the record (None for a segment of
    fewer than 8 samples, which nothing identifies)."""
    from .identification import AlgebraicEstimator

    fits = []
    for i in range(len(rec.segments)):
        if _length(rec, i) < 8:
            fits.append(None)
            continue
        t, y, u = rec.segment(i)
        est = AlgebraicEstimator(model=model, window=window, settings=settings)
        fits.append(est.fit(t, y, u, record_every=max(1, t.size // 20000)))
    if all(f is None for f in fits):
        raise InputError(
            f"{rec.source}: every segment between the gaps has fewer than 8 samples "
            f"(the longest {max(_length(rec, i) for i in range(len(fits)))})"
        )
    return fits


def _shifted(result: dict, offset: float) -> dict:
    """An estimator's result with its times moved from its segment's clock to the record's."""
    if offset == 0:
        return result
    out = dict(result)
    if out.get("t_ready") is not None:
        out["t_ready"] += offset
    out["windows"] = [
        {
            **w,
            "t_start": w["t_start"] + offset,
            "t_end": w["t_end"] + offset,
            "t_ready": None if w["t_ready"] is None else w["t_ready"] + offset,
        }
        for w in result["windows"]
    ]
    return out


def _identify_record(rec, fits, main_i, args, settings) -> dict:
    """The JSON of ``identify``: the reported segment's result, the time axis,
    every segment, and what reproduces the run (settings, versions, the input's hash)."""
    a = rec.segments[main_i][0]
    doc = _shifted(fits[main_i].result(), float(rec.t[a]))
    segments = rec.segments_info()
    for info, est, (s0, _) in zip(segments, fits, rec.segments):
        if est is None:
            info.update(status=None, reason_codes=[], t_ready=None, theta=None)
            info["note"] = "fewer than 8 samples: not identified"
            continue
        info.update(
            status=est.status_.value,
            reason_codes=[str(c) for c in est.verdict_.reason_codes],
            t_ready=None if est.t_ready_ is None else est.t_ready_ + float(rec.t[s0]),
            theta=[float(v) if np.isfinite(v) else None for v in est.theta_],
        )
    ext = os.path.splitext(args.data)[1].lower()
    doc.update(
        dt=rec.dt,
        time_jitter=rec.time_jitter,
        t0=rec.t0,
        samples=rec.samples,
        segments=segments,
        segment=main_i,
        window=args.window,
        model=_model_json(args.model),
        preset=args.preset,
        settings=dataclasses.asdict(settings),
        input={
            "path": os.path.abspath(args.data),
            "sha256": rec.sha256,
            "format": {".npz": "npz", ".mat": "mat"}.get(ext, "text"),
            "columns": rec.columns,
            "delimiter": rec.delimiter,
            "fs": args.fs,
        },
        versions=versions(),
    )
    return doc


def _print_input(rec, args):
    """-v: where the numbers came from and the time axis."""
    cols = ", ".join(f"{k}={v}" for k, v in rec.columns.items())
    origin = f"--fs {args.fs:g} Hz" if args.fs is not None else f"t0 = {rec.t0:.17g} s"
    print(
        f"input {args.data} (sha256 {rec.sha256}); columns {cols}; {origin}, dt = "
        f"{rec.dt:.9g} s, time jitter {rec.time_jitter:.3g} of dt, {rec.samples} samples in "
        f"{len(rec.segments)} segment(s)"
    )


def _print_segments(rec, fits, main_i):
    """-v: one line per segment."""
    for i, ((a, b), est) in enumerate(zip(rec.segments, fits)):
        mark = " (reported)" if i == main_i else ""
        state = "not identified (fewer than 8 samples)" if est is None else f"{est.status_}"
        print(
            f"segment {i + 1}: t = {rec.t[a]:.6g}-{rec.t[b - 1]:.6g} s, {b - a} samples, "
            f"{state}{mark}"
        )


def _estimator_options(parser):
    """The estimator's settings, the same for identify, codegen and sensitivity:
    one option per field of EstimatorSettings, plus --preset."""
    from .identification import add_arguments

    add_arguments(parser)


def _settings(args):
    from .identification import from_arguments

    return from_arguments(args)


# -- codegen ----------------------------------------------------------------------
def cmd_codegen(args) -> int:
    from .codegen import generate
    from .io import check_outputs

    check_outputs(folders=[args.out], inputs=[args.model])
    if (args.dof is None) == (args.model is None):
        raise InputError("codegen needs --dof N (the chain) or --model FILE, one of them")
    model = _read_model(args)
    if model is None:
        from .model import chain

        model = chain(args.dof)
    if args.sensors:
        model = model.with_sensors(args.sensors)
    mod = generate(
        model,
        out_dir=args.out,
        precision=args.precision,
        prefix=args.prefix,
        solve_every=args.solve_every,
        settings=_settings(args),
    )
    sz = mod.sizes
    print(
        f"{_describe_model(model, model.n)} estimator, {args.precision}, prefix {args.prefix}, "
        f"hash {mod.digest}: {sz['N_PARAMS']} parameters, {sz['N_Z']} chain states, "
        f"{sz['N_A']} normal-matrix nonzeros"
    )
    for path in mod.files:
        print(f"  {path}")
    return EXIT_OK


# -- sensitivity ------------------------------------------------------------------
def _crlb_std(model, theta, t, u, x0, noise_y, noise_u):
    """CRLB standard deviations of the experiment (None when it lacks the true
    parameters, the initial state or any noise, or its bound does not exist)."""
    from .analysis import crlb

    if theta is None or x0 is None or (noise_y <= 0 and noise_u <= 0):
        return None
    try:
        res = crlb(model, theta, t, u, x0, noise_y, noise_u=noise_u)
    except (InputError, np.linalg.LinAlgError) as exc:
        print(
            f"msd-casadi sensitivity: no Cramer-Rao bound for this experiment ({exc})",
            file=sys.stderr,
        )
        return None
    return np.asarray(res["std"], dtype=float).reshape(-1)


def _predicted_window(exp, truth, x0):
    """The window the prediction is of, for its CRLB: ``(t, u, x0)`` of the
    first window, or with method "efficient" of the third (its first IV step;
    the true state at its start propagated from ``x0``)."""
    t, _, u = exp.clean_record()
    W = exp.window_steps()
    if t.size <= W + 1:
        return t, u, x0
    a = t.size - 1 - W
    if truth is not None and x0 is not None:
        from .analysis import OutputErrorModel

        x0 = OutputErrorModel(exp.get_model(), t, u).states(truth, x0)[a]
    return t[a:] - t[a], u[a:], x0


def cmd_sensitivity(args) -> int:
    from .analysis import monte_carlo, predict
    from .io import check_outputs, write_json

    if args.data is not None and args.dof is not None:
        raise InputError("give either a data file or --dof, not both")
    check_outputs(
        folders=[args.out],
        files=[os.path.join(args.out, f) for f in ("sensitivity.png", "sensitivity.json")],
        inputs=[args.data, args.truth],
    )
    if args.noise_y == 0 and args.noise_u == 0:
        raise InputError("--noise-y and --noise-u are both 0: there is nothing to propagate")
    exp, truth, x0 = _sensitivity_experiment(args)
    exp.check()
    t0 = time.perf_counter()
    pred = predict(exp)
    t_pred = time.perf_counter() - t0
    names = pred.names
    if args.param is not None and args.param not in names:
        raise InputError(f"--param {args.param!r} is not a parameter ({', '.join(names)})")
    mc = None
    if args.runs > 0:
        mc = monte_carlo(
            exp,
            runs=args.runs,
            seed=args.seed,
            n_workers=args.workers,
            scheduler=args.scheduler,
            progress=True,
        )
    if x0 is None and args.data is None:
        from .plant import benchmark_record

        x0 = benchmark_record(
            duration=2 * exp.dt, dt=exp.dt, seed=exp.seed, n=exp.dof, theta=truth
        ).x0
    t_c, u_c, x0 = _predicted_window(exp, truth, x0)
    crlb = _crlb_std(exp.get_model(), truth, t_c, u_c, x0, exp.noise_y, exp.noise_u)
    ref = np.abs(pred.reference)
    _print_sensitivity(exp, pred, mc, crlb, ref, t_pred)
    fig_path = _plot_sensitivity(args, pred, mc, crlb, ref)
    summary = {
        "names": names,
        "value": ref.tolist(),
        "predicted_std": pred.std.tolist(),
        "mc_std": None if mc is None else mc.std.tolist(),
        "crlb_std": None if crlb is None else crlb.tolist(),
        "window": exp.window,
        "dt": exp.dt,
        "noise_y": exp.noise_y,
        "noise_u": exp.noise_u,
        "settings": dataclasses.asdict(exp.settings),
        "runs": 0 if mc is None else mc.runs,
        "seed": args.seed,
        "versions": versions(),
    }
    if args.tables:
        summary["tables"] = _print_tables(exp)
    write_json(os.path.join(args.out, "sensitivity.json"), summary)
    print(f"wrote {fig_path} and {os.path.join(args.out, 'sensitivity.json')}")
    return EXIT_OK


def _sensitivity_experiment(args):
    """The Experiment of ``msd-casadi sensitivity``, its true parameters and
    initial state (None where unknown)."""
    from .analysis import Experiment
    from .io import read_record
    from .model import chain

    if args.data is None:
        if args.truth is not None:
            raise InputError("--truth goes with a data file")
        exp = Experiment(
            dof=args.dof or 6,
            window=args.window or 0.5,
            dt=args.dt,
            noise_y=args.noise_y,
            noise_u=args.noise_u,
            settings=_settings(args),
        )
        return exp, exp.true_theta(), None
    truth = x0 = None
    t, y, u = read_record(args.data, columns=args.columns, delimiter=args.delimiter, fs=args.fs)
    if y.shape[1] != u.shape[1]:
        raise InputError(
            f"{args.data}: {y.shape[1]} position columns but {u.shape[1]} force "
            "columns; the chain needs one force per carriage"
        )
    names = chain(y.shape[1]).names
    tpath = args.truth or (
        _params_path(args.data) if os.path.isfile(_params_path(args.data)) else None
    )
    if tpath is not None:
        truth = _load_truth(tpath, names)
        try:
            with open(tpath) as fh:
                x0 = json.load(fh).get("x0")
        except (OSError, ValueError):
            x0 = None
    window = args.window if args.window is not None else float(t[-1] - t[0])
    exp = Experiment(
        record=(t, y, u),
        window=window,
        dt=float(t[1] - t[0]),
        noise_y=args.noise_y,
        noise_u=args.noise_u,
        theta=truth,
        settings=_settings(args),
    )
    return exp, truth, x0


def _print_sensitivity(exp, pred, mc, crlb, ref, t_pred):
    """The table of predicted, Monte Carlo and Cramer-Rao standard deviations."""
    from .model import unit_of

    names = pred.names
    print(
        f"{len(names)} parameters, window {exp.window:g} s at dt = {exp.dt:g} s, "
        f"noise_y {exp.noise_y:g} m, noise_u {exp.noise_u:g} N, {exp.settings.describe()}; "
        f"prediction {t_pred:.2f} s"
        + (
            f", {mc.runs} Monte Carlo runs {mc.seconds:.1f} s "
            f"on {mc.n_workers} worker{'s' if mc.n_workers != 1 else ''}"
            if mc
            else ""
        )
    )
    head = (
        f"{'parameter':<16}{'value':>12}{'pred. std':>11}{'MC std':>11}{'CRLB std':>11}"
        f"{'pred. rel':>11}{'MC rel':>10}{'MC/pred':>9}{'MC bias':>10}"
    )
    lines = [head, "-" * len(head)]
    for j, nm in enumerate(names):
        mcs = f"{mc.std[j]:.3e}" if mc else "-"
        cr = f"{crlb[j]:.3e}" if crlb is not None else "-"
        mcr = f"{mc.std[j] / ref[j]:.2e}" if mc else "-"
        ratio = f"{mc.std[j] / pred.std[j]:.3f}" if mc and pred.std[j] > 0 else "-"
        bias = f"{mc.mean[j] / ref[j] - 1:.2e}" if mc else "-"
        lines.append(
            f"{nm + ' [' + unit_of(nm) + ']':<16}{ref[j]:>12.6g}{pred.std[j]:>11.3e}"
            f"{mcs:>11}{cr:>11}{pred.rel_std[j]:>11.2e}{mcr:>10}{ratio:>9}{bias:>10}"
        )
    print("\n".join(lines))
    print(
        "MC bias: relative mean error of the Monte Carlo estimates; the predicted std is a "
        "linearisation, trust it while |MC bias| stays well below the relative std"
    )
    if mc is not None and mc.failed:
        print(f"{mc.failed} of {mc.runs} runs never became ready (left out)")


def _plot_sensitivity(args, pred, mc, crlb, ref) -> str:
    """sensitivity.png in the output folder; returns its path."""
    from .plots import plot_sensitivity

    names = pred.names
    param = args.param or names[int(np.argmax(pred.rel_std))]
    os.makedirs(args.out, exist_ok=True)
    fig_path = os.path.join(args.out, "sensitivity.png")
    plot_sensitivity(
        names,
        ref,
        pred.std,
        None if mc is None else mc.std,
        crlb,
        None if mc is None else mc.theta[:, names.index(param)],
        param,
        pred.theta[names.index(param)],
        path=fig_path,
        runs=0 if mc is None else mc.runs,
    )
    return fig_path


def _print_tables(exp) -> dict:
    """The sensitivity tables of an experiment (markdown), returned for the JSON."""
    from .analysis import format_sensitivity_table, sensitivity_table, unmodelled_spring

    sig = exp.noise_y if exp.noise_y > 0 else 1e-5
    out = {}
    specs = []
    if exp.record is None:
        specs.append(("dt", "dt [s]", [exp.dt / 2, exp.dt, 2 * exp.dt, 5 * exp.dt]))
        specs.append(("window", "window [s]", [exp.window * f for f in (0.4, 1.0, 2.0, 4.0)]))
    specs.append(("extra_integrations", "extra integrations nu", [0, 1, 2]))
    specs.append(
        ("quantization", "ADC step q [m] (as white noise q^2/12)", [sig / 10, sig, 10 * sig])
    )
    print(
        "\nrelative bias of the noise-free estimate and predicted relative std "
        "(max over masses / dampers / springs)"
    )
    for vary, label, values in specs:
        rows = sensitivity_table(exp, vary, values)
        text = format_sensitivity_table(rows, label)
        print("\n" + text)
        out[vary] = text
    if exp.record is None and exp.dof >= 4:
        rows = unmodelled_spring(exp, [1.0, 10.0, 100.0])
        text = format_sensitivity_table(rows, "unmodelled k 2-4 [N/m]")
        print(
            "\nbias from an unmodelled spring between carriages 2 and 4 (actual, and its "
            "first-order prediction through the Jacobian)\n" + text
        )
        out["unmodelled_spring"] = text
    return out


# -- demo -------------------------------------------------------------------------
def cmd_demo(args) -> int:
    """The paper's 6-DOF case: GPI control with on-line identification (msd_casadi.demo)."""
    from .demo import FIGURES
    from .demo import main as demo_main
    from .io import check_outputs

    if args.out is not None:
        check_outputs(
            folders=[args.out],
            files=[os.path.join(args.out, f) for f in (*FIGURES, "summary.json")],
        )
    return demo_main(args.out)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
