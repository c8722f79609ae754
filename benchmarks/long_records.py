"""Section l of ``make bench``: long records and many records (issue 15, item 6).

* CSV throughput and peak memory of ``msd-casadi identify --stream always``
  end to end (read, identify with 1 s windows, verdict, error bars and
  validation on the trailing excerpt, JSON) on 6-DOF records at 10 kHz with
  1e-5 m noise: 1e6 rows, and 36e6 rows (an hour; about 4 GB of CSV,
  several minutes: the full run only).  The records are simulated
  continuously in 30 s chunks (``Record.state_end``) and written chunk by
  chunk (t to 0.1 us, the rest to 8 significant digits).  The peak is the
  identify process's own (``os.wait4``), started from this small process.
* Parallel speed-up of ``identify FOLDER --out-dir`` on 8 records of 10 s:
  ``--jobs 1`` against ``--jobs 2``.

    python benchmarks/long_records.py [--quick] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

DT = 1e-4
CHUNK_S = 30.0


def write_record(path, rows, seed=0, log=print):
    """A continuous 6-DOF record of ``rows`` samples at 10 kHz as CSV, in chunks."""
    import msd_casadi as msd

    model, theta = msd.chain(6), msd.BENCHMARK_THETA
    steps = int(round(CHUNK_S / DT))
    x0 = msd.benchmark_record(duration=2 * DT, oversample=1).x0
    fmt = ",".join(["%.7f"] + ["%.8g"] * 12)
    done, c = 0, 0
    t0 = time.perf_counter()
    with open(path, "w") as fh:
        fh.write("t," + ",".join(f"y{i}" for i in range(1, 7)) + ",")
        fh.write(",".join(f"u{i}" for i in range(1, 7)) + "\n")
        while done < rows:
            start = c * CHUNK_S
            local = np.arange(steps + 1) * DT

            def force(tt, start=start):
                return msd.multisine(tt + start, 6, seed=seed)

            rec = msd.simulate(model, theta, local, force, x0=x0, noise_y=1e-5, seed=1000 + c)
            x0 = rec.state_end
            take = min(steps, rows - done)  # the last sample is the next chunk's first
            data = np.column_stack([(done + np.arange(take)) * DT, rec.y[:take], rec.u[:take]])
            np.savetxt(fh, data, fmt=fmt, delimiter=",")
            done += take
            c += 1
            if c % 20 == 0:
                log(
                    f"long records: wrote {done / 1e6:.1f}e6 rows ({time.perf_counter() - t0:.0f} s)"
                )
    return time.perf_counter() - t0


#: The measured command runs as the only child of this small process: Linux
#: folds the spawning process's peak RSS into a child's ``ru_maxrss`` at exec,
#: so a command started by the benchmark process (which has simulated records
#: of gigabytes) would report that peak (run.py's ``peak_of``, section b).
_SPAWNER = """
import json, os, subprocess, sys, time
t0 = time.perf_counter()
proc = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
err = proc.stderr.read().decode()
_, status, usage = os.wait4(proc.pid, 0)
print(json.dumps(dict(seconds=time.perf_counter() - t0, code=os.waitstatus_to_exitcode(status),
                      peak_mb=usage.ru_maxrss / 1024.0, cpu=usage.ru_utime + usage.ru_stime,
                      err=err)))
"""


def run_measured(cmd):
    """Run ``cmd``; its wall time, exit code, own peak RSS (MB, ``os.wait4``,
    from a small spawner process) and, as ``run_measured.cpu``, the CPU
    seconds of it and its waited-for children (a process pool's workers)."""
    out = subprocess.run(
        [sys.executable, "-c", _SPAWNER, *map(str, cmd)], capture_output=True, text=True
    )
    res = json.loads(out.stdout.strip().splitlines()[-1])
    run_measured.cpu = res["cpu"]
    return res["seconds"], res["code"], res["peak_mb"], res["err"]


def throughput(folder, rows, log=print):
    path = os.path.join(folder, f"long_{rows}.csv")
    write_s = write_record(path, rows, log=log)
    size = os.path.getsize(path)
    out = os.path.join(folder, f"long_{rows}.json")
    cmd = [sys.executable, "-m", "msd_casadi.cli", "identify", path, "--window", "1",
           "--stream", "always", "--out", out, "-q"]  # fmt: skip
    seconds, code, peak, err = run_measured(cmd)
    doc = json.load(open(out)) if os.path.exists(out) else {}
    os.remove(path)
    res = {
        "rows": rows,
        "csv_bytes": size,
        "write_seconds": write_s,
        "seconds": seconds,
        "rows_per_s": rows / seconds,
        "peak_rss_mb": peak,
        "exit": code,
        "status": doc.get("status"),
        "stderr": err.strip()[-300:],
        "m1": (doc.get("parameters") or {}).get("m", [None])[0],
        # the pass (read, identify, verdict) and the fixed-size assessment of the excerpt
        "pass_seconds": (doc.get("timing") or {}).get("read_and_identify_s"),
        "assess_seconds": (doc.get("timing") or {}).get("assess_s"),
    }
    if res["pass_seconds"]:
        res["pass_rows_per_s"] = rows / res["pass_seconds"]
    log(f"long records: {rows} rows: {res['rows_per_s']:.3g} rows/s, peak {peak:.0f} MB, "
        f"exit {code}, status {res['status']}")  # fmt: skip
    return res


def speedup(folder, records=8, seconds_each=10.0, log=print):
    import msd_casadi as msd
    from msd_casadi.io import write_csv

    src = os.path.join(folder, "many")
    os.makedirs(src, exist_ok=True)
    for i in range(records):
        rec = msd.benchmark_record(duration=seconds_each, noise_y=1e-5, seed=i)
        write_csv(os.path.join(src, f"r{i}.csv"), rec.t, rec.y, rec.u)
    out = {}
    for jobs in (1, 2):
        dest = os.path.join(folder, f"out_jobs{jobs}")
        cmd = [sys.executable, "-m", "msd_casadi.cli", "identify", src, "--window", "1",
               "--out-dir", dest, "--jobs", str(jobs), "-q"]  # fmt: skip
        load = os.getloadavg()[0]
        sec, code, _, _ = run_measured(cmd)
        # cpu / wall: the cores the batch actually got (the machine may be shared)
        cores = run_measured.cpu / sec
        out[jobs] = {"seconds": sec, "exit": code, "cpu_seconds": run_measured.cpu,
                     "cores_used": cores, "load_before": load}  # fmt: skip
        log(f"many records: {records} x {seconds_each:g} s on {jobs} job(s): {sec:.2f} s, "
            f"{cores:.2f} cores' worth of CPU (load average before {load:.1f})")  # fmt: skip
    out["speedup"] = out[1]["seconds"] / out[2]["seconds"]
    out["records"], out["samples_each"] = records, int(round(seconds_each / DT)) + 1
    return out


def long_record_figures(tab, results, quick, log=print, keep=None):
    """Section l: rows/s and peak RSS (1e6 rows; 36e6 in the full run), speed-up."""
    with tempfile.TemporaryDirectory(dir=keep) as folder:
        sizes = [1_000_000] if quick else [1_000_000, 36_000_000]
        res = {"throughput": [throughput(folder, n, log=log) for n in sizes]}
        res["parallel"] = speedup(folder, records=4 if quick else 8, log=log)
    results["long_records"] = res
    for r in res["throughput"]:
        tab.add(
            "l",
            f"identify --stream, {r['rows']:.3g} rows 6-DOF: rows/s",
            f"{r['rows_per_s']:.3g}",
            "",
        )
        tab.add("l", f"identify --stream, {r['rows']:.3g} rows: peak RSS MB", f"{r['peak_rss_mb']:.0f}",
                "< 1000", r["peak_rss_mb"] < 1000 and r["exit"] == 0)  # fmt: skip
    p = res["parallel"]
    tab.add(
        "l", f"identify {p['records']} records, --jobs 2 vs 1: speed-up", f"{p['speedup']:.2f}", ""
    )
    return res


class _Table:
    def __init__(self):
        self.rows = []

    def add(self, section, figure, value, target="", ok=None):
        self.rows.append((section, figure, value, target, ok))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1e6 rows only, 4 records")
    ap.add_argument("--keep", default=None, help="folder for the temporary files")
    args = ap.parse_args(argv)
    tab, results = _Table(), {}
    long_record_figures(
        tab, results, args.quick, log=lambda s: print(s, file=sys.stderr), keep=args.keep
    )
    for row in tab.rows:
        print(" | ".join(str(v) for v in row))
    print(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
