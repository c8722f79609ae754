"""Command line: ``msd-casadi simulate | identify | demo``.

Exit codes: 0 success, 2 bad input (one line on stderr naming the problem,
no output file written), 3 the data never excited the system enough for an
estimate (status not_ready), 1 an unexpected failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from .errors import InputError

EXIT_OK = 0
EXIT_CRASH = 1
EXIT_BAD_INPUT = 2
EXIT_NOT_READY = 3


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
    p = _Parser(prog="msd-casadi", description="Algebraic identification of mass-spring-damper "
                "systems from positions and forces.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("simulate", help="simulate the chain under the built-in multisine")
    s.add_argument("--dof", type=_positive(int), required=True, help="number of carriages")
    s.add_argument("--out", required=True, help="output CSV (t,y1..yN,u1..uN)")
    s.add_argument("--duration", type=_positive(), default=1.0, help="s (default 1)")
    s.add_argument("--dt", type=_positive(), default=1e-4, help="sample time, s (default 1e-4)")
    s.add_argument("--noise-y", type=_nonneg(), default=0.0, help="position noise std, m")
    s.add_argument("--noise-u", type=_nonneg(), default=0.0, help="force noise std, N")
    s.add_argument("--seed", type=_nonneg(int), default=0, help="seed of excitation, "
                   "initial state, noise (and parameters when dof != 6)")

    i = sub.add_parser("identify", help="estimate m, c, k of a chain from a record")
    i.add_argument("data", help="CSV with header t,y1..yN,u1..uN, or NPZ with t, y, u")
    i.add_argument("--window", type=_positive(), default=None,
                   help="restart the estimator every S seconds (default: one window)")
    i.add_argument("--extra-integrations", type=_nonneg(int), default=0, metavar="NU",
                   help="extra integrations of the identity (default 0)")
    i.add_argument("--quadrature", choices=["am4", "trapezoid"], default="am4")
    i.add_argument("--min-rcond", type=_positive(), default=1e-6,
                   help="readiness threshold on the conditioning figure (default 1e-6)")
    i.add_argument("--out", default=None, help="write the result as JSON")
    i.add_argument("--plot", default=None, help="write a PNG of the estimates against time")
    i.add_argument("--truth", default=None, help="JSON of true parameters (as written by "
                   "simulate) to print relative errors")

    g = sub.add_parser("codegen", help="write the estimator as static-memory C for firmware")
    g.add_argument("--dof", type=_positive(int), required=True, help="carriages of the chain")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--precision", choices=["double", "float"], default="double")
    g.add_argument("--prefix", default="msd", help="prefix of every C symbol (default msd)")
    g.add_argument("--solve-every", type=_positive(int), default=1, metavar="K",
                   help="solve the normal equations every K samples (default 1)")
    g.add_argument("--extra-integrations", type=_nonneg(int), default=0, metavar="NU")
    g.add_argument("--quadrature", choices=["am4", "trapezoid"], default="am4")

    d = sub.add_parser("demo", help="the paper's 6-DOF case: GPI tracking control with on-line "
                       "identification (true, nominal and adaptive-like runs)")
    d.add_argument("--out", default=None, help="directory for the PNG figures and summary.json")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return {"simulate": cmd_simulate, "identify": cmd_identify, "codegen": cmd_codegen,
                "demo": cmd_demo}[args.command](args)
    except InputError as exc:
        print(f"msd-casadi {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


# -- simulate -------------------------------------------------------------------
def _params_path(csv_path):
    root, _ = os.path.splitext(csv_path)
    return root + ".params.json"


def cmd_simulate(args) -> int:
    from .examples import benchmark_record, random_chain_theta
    from .io import write_csv, write_json
    from .model import chain

    n = args.dof
    if args.duration < 8 * args.dt:
        raise InputError(f"--duration {args.duration} s is shorter than 8 samples of {args.dt} s")
    theta = None if n == 6 else random_chain_theta(n, seed=args.seed)
    rec = benchmark_record(duration=args.duration, dt=args.dt, noise_y=args.noise_y,
                           noise_u=args.noise_u, seed=args.seed, n=n, theta=theta)
    _check_dir(args.out)
    write_csv(args.out, rec.t, rec.y, rec.u)
    model = chain(n)
    write_json(_params_path(args.out), {
        "parameters": model.split(rec.theta), "names": model.names,
        "dt": args.dt, "duration": args.duration, "noise_y": args.noise_y,
        "noise_u": args.noise_u, "seed": args.seed, "x0": rec.x0.tolist(),
        "excitation": "five unit sines per force, log-spaced 0.5-20 Hz, seeded phases",
    })
    print(f"wrote {args.out} ({rec.t.size} samples, {n} DOF) and {_params_path(args.out)}")
    return EXIT_OK


def _check_dir(path):
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise InputError(f"cannot write {path}: directory {d} does not exist")


# -- identify ---------------------------------------------------------------------
def _load_truth(path, names):
    try:
        with open(path) as fh:
            obj = json.load(fh)
        flat = []
        for key in ("m", "c", "k"):
            flat += obj["parameters"][key]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read true parameters from {path}: {exc}") from None
    if len(flat) != len(names):
        raise InputError(f"{path} has {len(flat)} parameters, the model has {len(names)}")
    return np.asarray(flat, dtype=float)


def format_table(names, theta, truth=None) -> str:
    """A readable table of estimates (and errors against the truth)."""
    from .plots import unit_of

    head = f"{'parameter':<16}{'estimate':>14}"
    if truth is not None:
        head += f"{'true':>14}{'rel. error':>12}"
    lines = [head, "-" * len(head)]
    for j, name in enumerate(names):
        est = "not ready" if not np.isfinite(theta[j]) else f"{theta[j]:.6g}"
        line = f"{name + ' [' + unit_of(name) + ']':<16}{est:>14}"
        if truth is not None:
            err = theta[j] / truth[j] - 1 if truth[j] != 0 else theta[j] - truth[j]
            line += f"{truth[j]:>14.6g}{err:>12.2e}"
        lines.append(line)
    return "\n".join(lines)


def cmd_identify(args) -> int:
    from .estimator import AlgebraicEstimator
    from .io import read_record, write_json

    t, y, u = read_record(args.data)
    if y.shape[1] != u.shape[1]:
        raise InputError(f"{args.data}: {y.shape[1]} position columns but {u.shape[1]} force "
                         "columns; the chain needs one force per carriage")
    for path in (args.out, args.plot):
        if path is not None:
            _check_dir(path)
    est = AlgebraicEstimator(window=args.window, extra_integrations=args.extra_integrations,
                             quadrature=args.quadrature, min_rcond=args.min_rcond)
    t0 = time.perf_counter()
    est.fit(t, y, u, record_every=max(1, t.size // 20000))
    elapsed = time.perf_counter() - t0
    truth = _load_truth(args.truth, est.model.names) if args.truth else None
    n = y.shape[1]
    if est.status_ != "ok":
        print(f"status: not_ready: the normal matrix never became well conditioned "
              f"(rcond {est.rcond_:.2e} <= {args.min_rcond:g} after {t[-1] - t[0]:.4g} s): "
              "the forces do not excite every parameter; use a richer or longer excitation",
              file=sys.stderr)
        return EXIT_NOT_READY
    print(f"{n}-DOF chain, {t.size} samples at dt = {est.dt:.6g} s, "
          f"window {'whole record' if args.window is None else f'{args.window:g} s'}, "
          f"nu = {args.extra_integrations}, {args.quadrature}")
    print(format_table(est.model.names, est.theta_, truth))
    print(f"status ok, ready at t = {est.t_ready_:.4g} s, condition {1 / est.rcond_:.3g}, "
          f"{elapsed:.2f} s")
    if args.plot:
        from .plots import plot_estimates
        plot_estimates(est, truth=truth, path=args.plot)
    if args.out:
        write_json(args.out, est.result())
    return EXIT_OK


# -- codegen ----------------------------------------------------------------------
def cmd_codegen(args) -> int:
    from .codegen import generate

    parent = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(parent):
        raise InputError(f"cannot write {args.out}: directory {parent} does not exist")
    mod = generate(dof=args.dof, out_dir=args.out, precision=args.precision, prefix=args.prefix,
                   solve_every=args.solve_every, extra_integrations=args.extra_integrations,
                   quadrature=args.quadrature)
    sz = mod.sizes
    print(f"{args.dof}-DOF chain estimator, {args.precision}, prefix {args.prefix}, "
          f"hash {mod.digest}: {sz['N_PARAMS']} parameters, {sz['N_Z']} chain states, "
          f"{sz['N_A']} normal-matrix nonzeros")
    for path in mod.files:
        print(f"  {path}")
    return EXIT_OK


# -- demo -------------------------------------------------------------------------
def cmd_demo(args) -> int:
    """The paper's 6-DOF case: GPI control with on-line identification (msd_casadi.demo)."""
    from .demo import main as demo_main

    return demo_main(args.out)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
