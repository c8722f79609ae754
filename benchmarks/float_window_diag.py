"""Where in a window the float C module's errors under OK come from.

Builds the 20-minute noise-free record of :func:`c_bench.float_accuracy_20min`
(30 s chunks, ``skip(1)`` between them), runs it through a float (and
optionally a double) module with ``float_window_diag.c`` and writes one
record per sample (steps into the window, rcond, error of the window's own
estimate, of the held one, of the reported one, status).  ``summary`` prints
where the errors above 1 % under OK happen.

    python benchmarks/float_window_diag.py [MINUTES] [HOLD] [PRECISION]
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

import msd_casadi as msd
from msd_casadi.codegen import compile_host, generate

HERE = Path(__file__).resolve().parent
WORK = Path("/tmp/fdiag")
RECORD = np.dtype(
    [
        ("steps", "<i4"),
        ("rcond", "<f4"),
        ("err_win", "<f4"),
        ("err_last", "<f4"),
        ("err_rep", "<f4"),
        ("status", "u1"),
        ("arg", "u1"),
        ("window_ready", "u1"),
        ("have_last", "u1"),
    ]
)


def script(minutes, chunk_s=30.0):
    """The stream script of ``minutes`` (cached in WORK) and the truth."""
    WORK.mkdir(exist_ok=True)
    path = WORK / f"script_{minutes:g}.bin"
    truth = msd.benchmark_record(duration=0.01, oversample=1).theta
    if not path.exists():
        rows = []
        for seed in range(int(round(minutes * 60 / chunk_s))):
            rec = msd.benchmark_record(duration=chunk_s, seed=seed, oversample=1)
            rows.append(np.column_stack([np.zeros(rec.t.size), rec.y, rec.u]))
            rows.append(np.r_[-1.0, 1.0, np.zeros(11)][None, :])
        np.ascontiguousarray(np.vstack(rows), dtype="<f8").tofile(path)
    (WORK / "truth.bin").write_bytes(np.asarray(truth, "<f8").tobytes())
    return path, truth


def run(minutes=20.0, hold=0, precision="float", out_dir=None):
    """Per-sample diagnostics (a structured array of RECORD)."""
    path, _ = script(minutes)
    out_dir = Path(out_dir or WORK)
    mod = generate(dof=6, out_dir=str(out_dir / f"mod_{precision}"), precision=precision)
    exe = compile_host(mod, [HERE / "float_window_diag.c"], out_dir / f"diag_{precision}")
    out = out_dir / f"diag_{precision}_{minutes:g}_{hold}.bin"
    subprocess.run(
        [str(exe), str(path), str(WORK / "truth.bin"), str(out), "1e-4", "0.5", str(hold)],
        check=True,
    )
    return np.fromfile(out, dtype=RECORD)


def summary(d, limit=0.01):
    """Print where the reported errors above ``limit`` under OK happen."""
    ok = d["status"] == 0
    er = np.where(ok, d["err_rep"], 0.0)
    print(f"samples {d.size}, under OK {ok.mean():.1%}, worst reported {np.nanmax(er):.3e}")
    bad = np.flatnonzero(er > limit)
    print(f"samples under OK with error > {limit:g}: {bad.size}")
    if bad.size:
        own = d["window_ready"][bad].astype(bool)
        print(f"  of which from the window's own estimate: {own.sum()}")
        st = d["steps"][bad]
        print(f"  steps into the window: min {st.min()} median {np.median(st):.0f} max {st.max()}")
        print(f"  rcond: min {d['rcond'][bad].min():.3g} max {d['rcond'][bad].max():.3g}")
        print(f"  parameter (argmax): {np.bincount(d['arg'][bad], minlength=19).tolist()}")
    # own-window error against step and rcond, over all ready samples
    ready = d["window_ready"].astype(bool)
    for lo, hi in ((0, 10), (10, 100), (100, 500), (500, 1000), (1000, 2000), (2000, 5001)):
        m = ready & (d["steps"] >= lo) & (d["steps"] < hi)
        if m.any():
            print(
                f"  own window, steps [{lo}, {hi}): n {m.sum()}, worst {d['err_win'][m].max():.3e}"
            )


if __name__ == "__main__":
    minutes = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    hold = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    precision = sys.argv[3] if len(sys.argv) > 3 else "float"
    summary(run(minutes, hold, precision))
