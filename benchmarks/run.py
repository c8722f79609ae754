"""`make bench`: cost, memory and accuracy of the estimator, measured in one run.

Prints the machine and versions, progress lines on stderr, then one table
(Markdown) of every figure with its target, and writes the raw numbers to
``<out>/bench.json``.  See benchmarks/README.md for what each figure means.

    python benchmarks/run.py            # full run (a few minutes)
    python benchmarks/run.py --quick    # smoke run (shorter records, fewer seeds)
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DT = 1e-4  # sample time of the benchmark record, s
GROUPS = {"m": slice(0, 6), "c": slice(6, 12), "k": slice(12, 19)}


# -- helpers ------------------------------------------------------------------
def _proc_status_mb(field: str) -> float:
    """A memory field of /proc/self/status (kB there), MB; NaN if absent (not Linux)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _rss_mb() -> float:
    """Current resident set size of this process, MB (Linux)."""
    return _proc_status_mb("VmRSS")


def _maxrss_mb(who) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # kB on Linux


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git_state() -> str:
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=HERE,
            text=True,
            capture_output=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "msd_casadi"],
            cwd=HERE,
            text=True,
            capture_output=True,
            check=True,
        ).stdout.strip()
        return rev + (" (msd_casadi/ has uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _rel_err(theta, truth):
    return np.asarray(theta, dtype=float) / truth - 1.0


def _group_max(err):
    """Max |err| over masses, dampers, springs."""
    err = np.abs(np.asarray(err, dtype=float))
    return {g: float(np.max(err[s])) for g, s in GROUPS.items()}


def _pct(d):
    return ", ".join(f"{g} {100 * v:.3g} %" for g, v in d.items())


def _log(msg):
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


class Table:
    def __init__(self):
        self.rows = []

    def add(self, section, figure, value, target="", ok=None):
        verdict = "" if ok is None else ("met" if ok else "MISSED")
        self.rows.append((section, figure, value, target, verdict))

    def render(self) -> str:
        head = ("", "figure", "value", "target", "")
        widths = [max(len(str(r[i])) for r in self.rows + [head]) for i in range(5)]

        def line(r):
            return "| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |"

        out = [line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
        out += [line(r) for r in sorted(self.rows, key=lambda r: r[0])]  # stable: by section
        return "\n".join(out)


# -- the memory-measuring children ----------------------------------------------------
def _vm_hwm_mb() -> float:
    """Peak RSS of this process's address space since exec (VmHWM), MB."""
    return _proc_status_mb("VmHWM")


def fit_child(npz_path: str, backend: str) -> None:
    """Load a record from .npz and run fit; print a JSON line of figures.

    ``backend``: the plain estimator's, with ``record_every=100`` and no verdict; or
    ``"defaults"``: ``AlgebraicEstimator().fit(t, y, u)``, every default.

    Runs in its own process so that its peak RSS is the batch path's alone."""
    import msd_casadi as msd

    with np.load(npz_path) as data:
        t, y, u = data["t"], data["y"], data["u"]
    baseline = _rss_mb()
    t0 = time.perf_counter()
    if backend == "defaults":  # every default: estimator, backend, record_every=1, verdict
        est = msd.AlgebraicEstimator().fit(t, y, u)
    else:
        est = msd.AlgebraicEstimator(backend=backend, settings="plain").fit(
            t, y, u, record_every=100, verdict=False
        )
    wall = time.perf_counter() - t0
    print(
        json.dumps(
            dict(
                baseline_mb=baseline,
                vm_hwm_mb=_vm_hwm_mb(),
                fit_s=wall,
                theta=est.theta_.tolist(),
                status=est.status_,
            )
        )
    )


def peak_of(cmd) -> None:
    """Run ``cmd`` and print its stdout's last line (JSON) with the peak RSS of
    the child (``getrusage(RUSAGE_CHILDREN).ru_maxrss``) added.

    This small process runs the measured command as its only child: Linux
    folds the spawning process's own peak RSS into the child's ``ru_maxrss``
    at exec, so the child must be started from a process smaller than it,
    not from the benchmark process that has just simulated 1e6 samples."""
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        sys.exit(proc.returncode)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["peak_rusage_children_mb"] = _maxrss_mb(resource.RUSAGE_CHILDREN)
    out["spawner_peak_mb"] = _maxrss_mb(resource.RUSAGE_SELF)
    print(json.dumps(out))


def _fresh_fit(npz: str, backend: str) -> dict:
    """:func:`fit_child` in a fresh process started from a small spawner (:func:`peak_of`);
    its JSON figures (without the estimate)."""
    me = [sys.executable, str(Path(__file__).resolve())]
    proc = subprocess.run(
        me + ["--_peak-of"] + me + ["--_fit-child", npz, backend],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"fit child failed:\n{proc.stderr}")
    child = json.loads(proc.stdout.strip().splitlines()[-1])
    child.pop("theta")
    return child


# -- the benchmark ---------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="fast smoke run (figures not comparable with the targets)",
    )
    ap.add_argument("--out", default="bench_out", help="folder for bench.json (default bench_out)")
    ap.add_argument("--_fit-child", nargs=2, metavar=("NPZ", "BACKEND"), help=argparse.SUPPRESS)
    ap.add_argument("--_peak-of", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._fit_child:
        fit_child(*args._fit_child)
        return 0
    if args._peak_of:
        peak_of(args._peak_of)
        return 0

    import casadi as ca

    import msd_casadi as msd

    sys.path.insert(0, str(HERE))
    from numpy_reference import fit_reference

    quick = args.quick
    results = {}
    tab = Table()

    # ---- header
    header = [
        f"msd_casadi benchmark, {datetime.datetime.now().isoformat(timespec='seconds')}"
        + ("  [--quick: smoke run, not comparable with the targets]" if quick else ""),
        f"command : {' '.join([sys.executable] + sys.argv)}  (cwd {os.getcwd()})",
        f"machine : {_cpu_model()}, {os.cpu_count()} cores, {platform.machine()}, "
        f"Linux {platform.release()}, load average at start {os.getloadavg()[0]:.2f}",
        f"versions: Python {platform.python_version()}, casadi {ca.__version__}, "
        f"numpy {np.__version__}, msd_casadi {msd.__version__} at git {_git_state()}",
    ]
    print("\n".join(header), flush=True)
    results["header"] = header
    truth = msd.BENCHMARK_THETA

    # ---- (b) batch throughput and memory on 1e6 samples --------------------------
    # done first, so that the first JIT compilation in this process is the "cold" figure.
    # The peak RSS is measured in a fresh process started from a small one (see peak_of).
    duration = 5.0 if quick else 100.0
    backend_big = "jit" if quick else "auto"  # quick: force the compiled path on 5e4 samples
    t0 = time.perf_counter()
    # throughput does not depend on the data's fine accuracy: the exact
    # first-order hold on the samples themselves (oversample=1) is enough here
    rec = msd.benchmark_record(duration=duration, oversample=1)
    t_sim = time.perf_counter() - t0
    N = rec.t.size
    sim_peak = _maxrss_mb(resource.RUSAGE_SELF)
    _log(f"simulated {duration:g} s ({N} samples) in {t_sim:.1f} s")
    tab.add(
        "b",
        f"simulate benchmark_record(duration={duration:g}, oversample=1) ({N} samples)",
        f"{t_sim:.1f} s, peak RSS {sim_peak:.0f} MB (this process)",
    )
    results["simulate"] = dict(duration=duration, N=N, seconds=t_sim, peak_rss_mb=sim_peak)

    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "record.npz")
        np.savez(npz, t=rec.t, y=rec.y, u=rec.u)
        child = _fresh_fit(npz, backend_big)
        child_def = _fresh_fit(npz, "defaults")
    results["memory_child"] = child
    results["memory_child_defaults"] = child_def
    peak = child["peak_rusage_children_mb"]
    _log(
        f"memory child: peak {peak:.0f} MB (VmHWM {child['vm_hwm_mb']:.0f} MB), "
        f"baseline {child['baseline_mb']:.0f} MB"
    )
    big = not quick
    tab.add(
        "b",
        f"fit() peak RSS, fresh process, {N} samples, plain estimator, backend={backend_big}",
        f"{peak:.0f} MB (baseline after loading the record {child['baseline_mb']:.0f} MB, "
        f"so fit adds {peak - child['baseline_mb']:.0f} MB; VmHWM {child['vm_hwm_mb']:.0f} MB)",
        "< 500 MB" if big else "",
        (peak < 500) if big else None,
    )
    tab.add(
        "b", "fit() wall time in that fresh process (incl. JIT compile)", f"{child['fit_s']:.2f} s"
    )
    peak_def = child_def["peak_rusage_children_mb"]
    _log(f"memory child, every default: peak {peak_def:.0f} MB")
    tab.add(
        "b",
        f"fit() peak RSS, every default (AlgebraicEstimator().fit(t, y, u): default estimator, "
        f"backend auto, record_every=1, verdict), fresh process, {N} samples",
        f"{peak_def:.0f} MB (baseline {child_def['baseline_mb']:.0f} MB, fit adds "
        f"{peak_def - child_def['baseline_mb']:.0f} MB; VmHWM {child_def['vm_hwm_mb']:.0f} MB; "
        f"{child_def['fit_s']:.2f} s, status {child_def['status']})",
        "< 500 MB" if big else "",
        (peak_def < 500) if big else None,
    )

    t0 = time.perf_counter()
    est_cold = msd.AlgebraicEstimator(backend=backend_big, settings="plain").fit(
        rec.t, rec.y, rec.u, record_every=100, verdict=False
    )
    t_cold = time.perf_counter() - t0
    _log(f"fit {backend_big} cold {t_cold:.2f} s")
    warm = []
    for _ in range(1 if quick else 2):
        t0 = time.perf_counter()
        est_big = msd.AlgebraicEstimator(backend=backend_big, settings="plain").fit(
            rec.t, rec.y, rec.u, record_every=100, verdict=False
        )
        warm.append(time.perf_counter() - t0)
    t_warm = min(warm)
    _log(f"fit {backend_big} warm {t_warm:.2f} s")
    t0 = time.perf_counter()
    est_vm = msd.AlgebraicEstimator(backend="vm", settings="plain").fit(
        rec.t, rec.y, rec.u, record_every=100, verdict=False
    )
    t_vm = time.perf_counter() - t0
    _log(f"fit vm {t_vm:.2f} s")
    tab.add(
        "b",
        f"fit(record_every=100), plain estimator, backend={backend_big}, first call (incl. JIT "
        "compile)",
        f"{t_cold:.2f} s",
        "< 3 s" if big else "",
        (t_cold < 3) if big else None,
    )
    tab.add(
        "b",
        f"fit(record_every=100), plain estimator, backend={backend_big}, compiled (best of "
        f"{len(warm)})",
        f"{t_warm:.2f} s = {1e6 * t_warm / N:.2f} us/sample",
        "< 3 s" if big else "",
        (t_warm < 3) if big else None,
    )
    tab.add(
        "b",
        "fit(record_every=100), plain estimator, backend=vm",
        f"{t_vm:.2f} s = {1e6 * t_vm / N:.2f} us/sample",
    )
    # the default estimator (filtered chains) on the same record: compile once, then time
    msd.AlgebraicEstimator(backend=backend_big).fit(
        rec.t[:300000], rec.y[:300000], rec.u[:300000], record_every=100, verdict=False
    )
    t0 = time.perf_counter()
    msd.AlgebraicEstimator(backend=backend_big).fit(
        rec.t, rec.y, rec.u, record_every=100, verdict=False
    )
    t_def = time.perf_counter() - t0
    t0 = time.perf_counter()
    judged = msd.AlgebraicEstimator(backend=backend_big).fit(rec.t, rec.y, rec.u, record_every=100)
    t_judged = time.perf_counter() - t0
    tab.add(
        "b",
        f"fit(record_every=100), default estimator, backend={backend_big}, compiled",
        f"{t_def:.2f} s = {1e6 * t_def / N:.2f} us/sample",
        "< 3 s" if big else "",
        (t_def < 3) if big else None,
    )
    results["batch_default_s"] = t_def
    tab.add(
        "b",
        "the same fit with the verdict (outliers, residual vs the record's noise: "
        "one noise-only pass), status",
        f"{t_judged:.2f} s = {t_judged / t_def:.2f}x; {judged.status_}",
    )
    results["batch_verdict_s"] = t_judged
    same_vm = float(np.max(np.abs(est_vm.theta_ / est_big.theta_ - 1)))
    results["batch"] = dict(
        N=N,
        backend=backend_big,
        cold_s=t_cold,
        warm_s=warm,
        vm_s=t_vm,
        jit_vs_vm_rel=same_vm,
        err=_group_max(_rel_err(est_big.theta_, truth)),
    )

    # ---- (c) numpy reference on the same record ---------------------------------------
    ref_times = []
    for _ in range(1 if quick else 2):
        t0 = time.perf_counter()
        th_ref, cond_ref = fit_reference(rec.t, rec.y, rec.u)
        ref_times.append(time.perf_counter() - t0)
    t_ref = min(ref_times)
    agree_big = float(np.max(np.abs(th_ref / est_big.theta_ - 1)))
    _log(f"numpy reference {t_ref:.2f} s, agreement {agree_big:.1e}")
    tab.add(
        "c",
        f"numpy reference (vectorised, chunked), same {N} samples (best of {len(ref_times)})",
        f"{t_ref:.2f} s = {1e6 * t_ref / N:.2f} us/sample",
    )
    tab.add(
        "c",
        "ratio batch path (plain estimator) / numpy reference (compiled; first call; vm)",
        f"{t_warm / t_ref:.2f}; {t_cold / t_ref:.2f}; {t_vm / t_ref:.2f}",
    )
    tab.add(
        "c",
        f"agreement package (plain estimator) vs reference, {duration:g} s record (am4, max rel.)",
        f"{agree_big:.1e} (jit vs vm: {same_vm:.1e})",
        "~1e-9",
        agree_big < 1e-9,
    )
    results["reference_big"] = dict(seconds=ref_times, agreement=agree_big, cond=cond_ref)
    del rec, est_cold, est_big, est_vm

    # ---- (d) noise-free accuracy at 1 s, both quadratures, and agreement ------------------
    rec1 = msd.benchmark_record(duration=1.0)
    results["noise_free"] = {}
    for quad in ("am4", "trapezoid"):
        est = msd.AlgebraicEstimator(settings="plain", quadrature=quad).fit(
            rec1.t, rec1.y, rec1.u, record_every=100
        )
        th_ref, _ = fit_reference(rec1.t, rec1.y, rec1.u, quadrature=quad)
        agree = float(np.max(np.abs(th_ref / est.theta_ - 1)))
        err = _group_max(_rel_err(est.theta_, truth))
        worst = max(err.values())
        tr = est.t_ready_
        results["noise_free"][quad] = dict(err=err, t_ready=tr, agreement=agree)
        tab.add(
            "d",
            f"noise-free max rel. error at t = 1 s, plain estimator, {quad}",
            ", ".join(f"{g} {v:.1e}" for g, v in err.items()),
            "<= 1e-5",
            worst <= 1e-5,
        )
        tab.add(
            "d",
            f"noise-free ready time, plain estimator, {quad}",
            "never" if tr is None else f"{1e3 * tr:.1f} ms",
            "well before 0.1 s",
            tr is not None and tr < 0.05,
        )
        tab.add(
            "c",
            f"agreement package (plain estimator) vs reference, 1 s record ({quad}, max rel.)",
            f"{agree:.1e}",
            "~1e-9",
            agree < 1e-9,
        )

    est = msd.AlgebraicEstimator().fit(rec1.t, rec1.y, rec1.u, record_every=100)
    err = _group_max(_rel_err(est.theta_, truth))
    results["noise_free"]["default"] = dict(err=err, t_ready=est.t_ready_)
    tab.add(
        "d",
        "noise-free max rel. error at t = 1 s, default estimator (nu = 1, filtered, "
        "exp modulation)",
        ", ".join(f"{g} {v:.1e}" for g, v in err.items()),
        "<= 1e-5",
        max(err.values()) <= 1e-5,
    )
    tab.add(
        "d",
        "noise-free ready time, default estimator",
        "never" if est.t_ready_ is None else f"{1e3 * est.t_ready_:.1f} ms",
        "well before 0.1 s",
        est.t_ready_ is not None and est.t_ready_ < 0.05,
    )

    # ---- (a) streaming cost per sample ----------------------------------------------------
    n_stream, n_rep = (500, 1) if quick else (2000, 3)
    per_sample = []
    for _ in range(n_rep):
        est = msd.AlgebraicEstimator(dt=DT)
        est.update(rec1.y[0], rec1.u[0])  # builds the model (cached after the first); not timed
        t0 = time.perf_counter()
        for k in range(1, n_stream + 1):
            res = est.update(rec1.y[k], rec1.u[k])
        per_sample.append((time.perf_counter() - t0) / n_stream)
    t_stream = min(per_sample)
    results["streaming"] = dict(samples=n_stream, seconds_per_sample=per_sample, ready=res.ready)
    tab.add(
        "a",
        f"streaming update(y, u) in Python, default estimator, {n_stream} samples (best of "
        f"{n_rep})",
        f"{1e6 * t_stream:.0f} us/sample = {t_stream / DT:.2f} x the {1e6 * DT:.0f} us sample time",
    )
    _log(f"streaming {1e6 * t_stream:.0f} us/sample")
    # both methods with 0.05 s windows (500 samples), so that the efficient method's
    # warm-up and IV steps, its blocks and its window ends all fall in the samples timed
    stream = {}
    for meth in ("equation-error", "efficient"):
        per = []
        for _ in range(n_rep):
            est = msd.AlgebraicEstimator(dt=DT, window=0.05, method=meth)
            est.update(rec1.y[0], rec1.u[0])
            t0 = time.perf_counter()
            for k in range(1, n_stream + 1):
                est.update(rec1.y[k], rec1.u[k])
            per.append((time.perf_counter() - t0) / n_stream)
        stream[meth] = min(per)
    results["streaming_methods"] = stream
    ratio = stream["efficient"] / stream["equation-error"]
    tab.add(
        "a",
        f"streaming update(y, u), 0.05 s windows: efficient / equation-error ({n_stream} samples)",
        f"{1e6 * stream['efficient']:.0f} / {1e6 * stream['equation-error']:.0f} us = {ratio:.2f}",
        "<= 2",
        ratio <= 2.0,
    )

    # ---- (d) noise: RMS relative error over realisations ---------------------------------
    windows = (0.2, 0.5, 2.0)
    sigmas = (1e-5, 1e-4)
    seeds = range(1, (3 if quick else 20) + 1)
    base = msd.benchmark_record(duration=max(windows))
    # benchmark_record(duration=T, noise_y=s, noise_seed=k) is the exact prefix of the
    # noise-free longer record plus s * default_rng(k).standard_normal; check it once
    # and build the noisy records that way (one simulation instead of 120).
    Nc = int(round(windows[0] / DT)) + 1
    chk = msd.benchmark_record(duration=windows[0], noise_y=sigmas[0], noise_seed=seeds[0])
    fast_ok = (
        np.array_equal(chk.t, base.t[:Nc])
        and np.array_equal(chk.u, base.u[:Nc])
        and np.array_equal(
            chk.y,
            base.x[:Nc] + sigmas[0] * np.random.default_rng(seeds[0]).standard_normal((Nc, 6)),
        )
    )
    results["noise"] = dict(seeds=list(seeds), prefix_shortcut=bool(fast_ok), cases=[])
    for T in windows:
        NT = int(round(T / DT)) + 1
        for sig in sigmas:
            errs, not_ready = [], 0
            for seed in seeds:
                if fast_ok:
                    y = base.x[:NT] + sig * np.random.default_rng(seed).standard_normal((NT, 6))
                    t_, u_ = base.t[:NT], base.u[:NT]
                else:
                    r = msd.benchmark_record(duration=T, noise_y=sig, noise_seed=seed)
                    t_, y, u_ = r.t, r.y, r.u
                est = msd.AlgebraicEstimator().fit(t_, y, u_, record_every=100)
                if est.status_ != "ok":
                    not_ready += 1
                    continue
                errs.append(_rel_err(est.theta_, truth))
            rms = (
                _group_max(np.sqrt(np.mean(np.square(errs), axis=0)))
                if errs
                else {g: float("nan") for g in GROUPS}
            )
            results["noise"]["cases"].append(dict(T=T, sigma=sig, rms=rms, not_ready=not_ready))
            target, ok = "", None
            if T == 0.5 and sig == 1e-5:
                target = "m, k <= 0.2 %; c <= 3 %"
                ok = not_ready == 0 and rms["m"] <= 2e-3 and rms["k"] <= 2e-3 and rms["c"] <= 3e-2
                ok = ok if not quick else None
            nr = f"; {not_ready} of {len(seeds)} not ready" if not_ready else ""
            tab.add(
                "d",
                f"RMS rel. error, T = {T:g} s, sigma = {sig:g} m ({len(seeds)} seeds)",
                _pct(rms) + nr,
                target,
                ok,
            )
        _log(f"noise study T = {T:g} s done")

    # ---- (e, f) the generated C: host cost against n, Cortex-M4F ----------------------------
    from c_bench import c_figures

    c_figures(tab, results, quick)
    _log("generated C done")
    from c_bench import efficient_c_figures

    efficient_c_figures(tab, results, quick)
    _log("generated C, method efficient, done")

    # ---- (i) the float module that never lies (issue 16): accuracy under OK, subnormals ------
    from c_bench import safety_figures

    safety_figures(tab, results, quick)
    _log("float safety done")

    # ---- (g) peer comparison on the same records (peers.py; bench extras: scipy, pysindy) --------
    from peers import peer_figures

    peer_figures(tab, results, quick, log=_log)
    _log("peer comparison done")

    # ---- (h) how far to trust the estimate: prediction, Monte Carlo, CRLB --------------------
    from sens_bench import sensitivity_figures

    sensitivity_figures(tab, results, quick, log=_log)
    _log("sensitivity done")

    # ---- (j) structural health monitoring: false alarms over an hour, detection ---------------
    from monitor_bench import monitor_figures

    monitor_figures(tab, results, quick, log=_log)
    _log("monitoring done")

    # ---- (k) the error bars and validation identify reports (issue 15) ---------------------------
    from coverage_study import identify_figures

    identify_figures(tab, results, quick, log=_log)
    _log("identify error bars and validation done")

    # ---- (l) long records and many records (issue 15, item 6) ---------------------------------
    from long_records import long_record_figures

    long_record_figures(tab, results, quick, log=_log)
    _log("long records done")

    # ---- (m) velocity and acceleration sensors (issue 12) ----------------------------------------
    from sensors_bench import sensor_figures

    sensor_figures(tab, results, quick, log=_log)
    _log("sensors done")

    # ---- (n) on-line estimation against the CRLB and the classical peers (issue 11) -------------
    from efficient_bench import efficient_figures

    efficient_figures(tab, results, quick, log=_log)
    _log("efficient estimation against the CRLB done")

    # ---- the table ----------------------------------------------------------------------------
    print(f"\nload average at end {os.getloadavg()[0]:.2f}\n")
    print(tab.render())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results["table"] = tab.rows
    (out / "bench.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nraw figures: {out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
