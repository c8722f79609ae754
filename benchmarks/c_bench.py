"""Figures of the generated C: host cost per sample against the model size,
and the Cortex-M4F build (instructions per update under QEMU, flash, RAM).

Called by run.py; every figure lands in the same table as the Python ones.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

import msd_casadi as msd
from msd_casadi.codegen import (
    M4F_FLAGS,
    compile_firmware,
    compile_host,
    compiler_flags,
    generate,
    harness_dir,
    run_qemu,
    toolchain_missing,
    write_vectors,
)

TRACE = harness_dir() / "trace.c"
FLAGS = compiler_flags()  # the flags of the generated C, one place


def _trace_ns(mod, rec, tmp, tag, reps=5):
    """Best-of-reps ns per sample of msd_estimator_update (update + solve)."""
    exe = compile_host(mod, [TRACE], Path(tmp) / f"trace_{tag}")
    raw = Path(tmp) / f"rec_{tag}.bin"
    np.hstack([rec.y, rec.u]).astype("<f8").tofile(raw)
    best = np.inf
    for _ in range(reps):
        out = subprocess.run(
            [str(exe), str(raw), str(10**9), repr(rec.dt), "0.5"],
            capture_output=True,
            text=True,
            check=True,
        )
        best = min(best, float(re.search(r"per_sample_ns ([\d.]+)", out.stderr).group(1)))
    return best


def c_figures(tab, results, quick):
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        tab.add("e", "generated C", "skipped: no C compiler")
        return
    res = results.setdefault("c", {})
    sizes = (6, 12) if quick else (6, 12, 24, 48, 96)
    with tempfile.TemporaryDirectory() as tmp:
        cost = {}
        for n in sizes:
            theta = None if n == 6 else msd.random_chain_theta(n, seed=n)
            rec = msd.benchmark_record(
                duration=0.5 if quick else 2.0, n=n, theta=theta, oversample=1
            )
            mod = generate(dof=n, out_dir=str(Path(tmp) / f"mod{n}"))
            cost[n] = _trace_ns(mod, rec, tmp, f"n{n}")
        res["host_ns_per_sample"] = cost
        tab.add(
            "e",
            "C update + solve per sample, host, double, n = " + "/".join(map(str, sizes)),
            " / ".join(f"{cost[n]:.0f}" for n in sizes) + " ns",
            "<= 1 us at n = 6",
            cost[6] <= 1000,
        )
        if 96 in cost:
            r = cost[96] / cost[6]
            tab.add(
                "e",
                "C cost(96) / cost(6) (n ratio 16; operation count ratio 16)",
                f"{r:.1f}",
                "<= 20",
                r <= 20,
            )
        # the same record through the Python batch path, per sample
        rec6 = msd.benchmark_record(duration=2.0, oversample=1)
        est = msd.AlgebraicEstimator(window=0.5, backend="jit")
        est.fit(rec6.t, rec6.y, rec6.u)  # compile once
        import time

        t0 = time.perf_counter()
        est.fit(rec6.t, rec6.y, rec6.u, record_every=100)
        py_ns = 1e9 * (time.perf_counter() - t0) / rec6.t.size
        tab.add(
            "e",
            "ratio Python batch (compiled) / generated C, 6-DOF, per sample",
            f"{py_ns / cost[6]:.1f} ({py_ns:.0f} ns vs {cost[6]:.0f} ns)",
        )
        res["python_batch_ns"] = py_ns

        missing = toolchain_missing()
        if missing:
            tab.add("f", "Cortex-M4F", "skipped: install " + " ".join(missing))
            return
        short = msd.benchmark_record(duration=0.05)
        fw = {}
        # the default estimator in both precisions, and the plain one (nu = 0,
        # pure integrators, unweighted) in float for comparison
        plain = {"settings": "plain"}
        for prec, cfg in (("float", {}), ("double", {}), ("float_plain", plain)):
            vec = Path(tmp) / f"vec_{prec}.txt"
            # one window longer than the record (T = 1 s as window 0; float modules
            # refuse window 0)
            write_vectors(vec, short.t, short.y, short.u, window=1.0, **cfg)
            mod = generate(
                dof=6, out_dir=str(Path(tmp) / f"fw_{prec}"), precision=prec.split("_")[0], **cfg
            )
            elf = compile_firmware(
                mod,
                vec,
                Path(tmp) / f"fw_{prec}.elf",
                tolerance=1e-12 if prec == "double" else 1e30,
            )
            rc, out, figs = run_qemu(elf)
            objs = []
            for src in [x for x in mod.sources if "_controller" not in Path(x).name]:
                obj = Path(tmp) / f"{prec}_{Path(src).stem}.o"
                subprocess.run(
                    [
                        "arm-none-eabi-gcc",
                        *M4F_FLAGS,
                        *FLAGS["MSD_STD_FLAGS"],
                        "-O2",
                        *FLAGS["MSD_FIRMWARE_FLAGS"],
                        "-fstack-usage",
                        "-I",
                        mod.directory,
                        "-c",
                        src,
                        "-o",
                        str(obj),
                    ],
                    check=True,
                )
                objs.append(obj)
            size = subprocess.run(
                ["arm-none-eabi-size", *map(str, objs)], capture_output=True, text=True, check=True
            ).stdout.splitlines()[1:]
            flash = sum(int(row.split()[0]) + int(row.split()[1]) for row in size)
            stack = {}
            for obj in objs:
                for line in obj.with_suffix(".su").read_text().splitlines():
                    name, nbytes = line.split("\t")[0].split(":")[-1], int(line.split("\t")[1])
                    stack[name] = nbytes
            kernels = max(v for k, v in stack.items() if k.startswith("msd_kernel_"))
            worst_stack = stack.get("msd_estimator_update", 0) + kernels
            probe = Path(tmp) / f"probe_{prec}.c"
            probe.write_text('#include "msd_estimator.h"\nmsd_estimator_t msd_probe;\n')
            subprocess.run(
                [
                    "arm-none-eabi-gcc",
                    *M4F_FLAGS,
                    *FLAGS["MSD_STD_FLAGS"],
                    "-fno-common",
                    "-I",
                    mod.directory,
                    "-c",
                    str(probe),
                    "-o",
                    str(probe.with_suffix(".o")),
                ],
                check=True,
            )
            nm = subprocess.run(
                ["arm-none-eabi-nm", "-S", str(probe.with_suffix(".o"))],
                capture_output=True,
                text=True,
                check=True,
            ).stdout
            state = int(nm.split()[1], 16)
            fw[prec] = dict(rc=rc, instructions=figs, flash=flash, stack=worst_stack, state=state)
        res["firmware"] = fw
        f, d, fp = fw["float"], fw["double"], fw["float_plain"]
        tab.add(
            "f",
            "instructions per update + solve, Cortex-M4F (QEMU -icount), default "
            "estimator (nu = 1, filters, exp modulation; FMA), float / double",
            f"{f['instructions'].get('mean')} / {d['instructions'].get('mean')} "
            f"(max {f['instructions'].get('max')} / {d['instructions'].get('max')})",
            "<= 3000 (float)",
            (f["instructions"].get("mean") or 1e9) <= 3000,
        )
        tab.add(
            "f",
            "instructions per update + solve, Cortex-M4F, plain estimator (nu = 0, "
            "pure integrators, unweighted), float; flash",
            f"{fp['instructions'].get('mean')} (max {fp['instructions'].get('max')}); "
            f"{fp['flash'] / 1024:.1f} KiB",
            "<= 3000",
            (fp["instructions"].get("mean") or 1e9) <= 3000,
        )
        tab.add(
            "f",
            "flash of the estimator (text + data), float / double",
            f"{f['flash'] / 1024:.1f} / {d['flash'] / 1024:.1f} KiB",
            "<= 16 KiB (float)",
            f["flash"] <= 16 * 1024,
        )
        tab.add(
            "f",
            "worst stack of one update (update frame + largest kernel), float / double",
            f"{f['stack']} / {d['stack']} B",
        )
        ram = f["state"] + f["stack"]
        tab.add(
            "f",
            "RAM: sizeof(msd_estimator_t) + worst stack, float / double",
            f"{f['state']} + {f['stack']} = {ram} B / {d['state'] + d['stack']} B",
            "<= 4 KiB (float)",
            ram <= 4096,
        )
        tab.add(
            "f",
            "double on Cortex-M4F replays Python to 1e-12 relative (soft double: ulps, not bits)",
            "yes" if d["rc"] == 0 else "NO",
            "exit 0",
            d["rc"] == 0,
        )


# -- issue 16: the float module that never lies ---------------------------------------
def _stream_exe(tmp, precision):
    mod = generate(dof=6, out_dir=str(Path(tmp) / f"safety_{precision}"), precision=precision)
    return compile_host(
        mod, [harness_dir() / "stream.c"], Path(tmp) / f"stream_{precision}", opt="-O2"
    )


def float_accuracy_20min(tmp, minutes=20.0, chunk_s=30.0, hold=1):
    """Worst relative error (max over the 19 parameters) of the float module's
    estimate while it reports OK, 0.5 s windows at 10 kHz, over ``minutes`` of
    the noise-free benchmark.  The record is simulated in chunks of
    ``chunk_s`` (seeds 0, 1, ...: new excitation and initial state each), each
    a whole number of windows; between chunks ``skip(1)`` (gap policy) starts
    a new window, so no window straddles two chunks.  Returns (worst error,
    samples under OK, samples)."""
    exe = _stream_exe(tmp, "float")
    n_chunks = int(round(minutes * 60 / chunk_s))
    rows = []
    truth = None
    for seed in range(n_chunks):
        rec = msd.benchmark_record(duration=chunk_s, seed=seed, oversample=1)
        truth = rec.theta
        block = np.column_stack([np.zeros(rec.t.size), rec.y, rec.u])
        rows.append(block)
        rows.append(np.r_[-1.0, 1.0, np.zeros(11)][None, :])  # skip(1)
    script = Path(tmp) / "float20.bin"
    np.ascontiguousarray(np.vstack(rows), dtype="<f8").tofile(script)
    out = subprocess.run(
        [str(exe), str(script), "1e-4", "0.5", str(hold)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    worst, n_ok, n = 0.0, 0, 0
    for line in out.splitlines():
        if line.startswith("rejected "):  # stream.c's last line: windows rejected
            continue
        status, _, _, _, *theta = line.split()
        n += 1
        if int(status) == 0:
            th = np.array([float.fromhex(v) for v in theta])
            worst = max(worst, float(np.max(np.abs(th / truth - 1))))
            n_ok += 1
    return worst, n_ok, n


def subnormal_cost_ratio(tmp, precision, reps=5):
    """ns per update with every input subnormal / with the benchmark's inputs
    (update + solve every sample, 0.5 s windows), best of ``reps``."""
    from msd_casadi.codegen import harness_dir as hd

    mod = generate(dof=6, out_dir=str(Path(tmp) / f"sub_{precision}"), precision=precision)
    exe = compile_host(mod, [hd() / "trace.c"], Path(tmp) / f"trace_sub_{precision}")
    rec = msd.benchmark_record(duration=1.0, oversample=1)
    tiny = 1e-310 if precision == "double" else 1e-40
    normal = np.hstack([rec.y, rec.u])
    sub = tiny * np.sign(normal)
    cost = {}
    for tag, data in (("normal", normal), ("subnormal", sub)):
        raw = Path(tmp) / f"sub_{precision}_{tag}.bin"
        data.astype("<f8").tofile(raw)
        best = np.inf
        for _ in range(reps):
            p = subprocess.run(
                [str(exe), str(raw), str(10**9), "1e-4", "0.5"],
                capture_output=True,
                text=True,
                check=True,
            )
            best = min(best, float(re.search(r"per_sample_ns ([\d.]+)", p.stderr).group(1)))
        cost[tag] = best
    return cost["subnormal"] / cost["normal"], cost


def safety_figures(tab, results, quick):
    """Section i: float accuracy under OK over 20 minutes (0.5 s windows), and
    the cost of subnormal inputs."""
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        tab.add("i", "float module safety", "skipped: no C compiler")
        return
    res = results.setdefault("safety", {})
    with tempfile.TemporaryDirectory() as tmp:
        minutes = 1.0 if quick else 20.0
        for hold in (1, 0):
            worst, n_ok, n = float_accuracy_20min(tmp, minutes=minutes, hold=hold)
            res[f"float_worst_err_hold{hold}"] = worst
            tab.add(
                "i",
                f"float C, {minutes:g} min at 10 kHz, 0.5 s windows, hold = {hold}: worst "
                f"error under OK (max over parameters); samples under OK",
                f"{worst:.2e}; {n_ok / n:.1%}",
                "<= 1 %",
                worst <= 0.01,
            )
        for precision in ("float", "double"):
            ratio, cost = subnormal_cost_ratio(tmp, precision)
            res[f"subnormal_ratio_{precision}"] = ratio
            tab.add(
                "i",
                f"C update cost, subnormal / normal inputs, {precision}",
                f"{ratio:.2f} ({cost['subnormal']:.0f} / {cost['normal']:.0f} ns)",
                "<= 1.2",
                ratio <= 1.2,
            )


def efficient_c_figures(tab, results, quick):
    """Method "efficient" in C (issue 11 item 4): host double cost per sample
    against the equation-error module on the same record, and the Cortex-M4F
    float build (benchmarks/fw_size.py) against issue 11's budgets."""
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        tab.add("e", "generated C, method efficient", "skipped: no C compiler")
        return
    res = results.setdefault("c_efficient", {})
    eff = msd.EstimatorSettings(method="efficient", decimation=10)
    rec = msd.benchmark_record(duration=1.0 if quick else 5.0, dt=1e-4, noise_y=1e-5)
    with tempfile.TemporaryDirectory() as tmp:
        ns = {}
        for name, st in (("equation-error", None), ("efficient", eff)):
            mod = generate(dof=6, out_dir=str(Path(tmp) / name), settings=st)
            ns[name] = _trace_ns(mod, rec, tmp, name.replace("-", "_"))
    res["host_ns"] = ns
    tab.add(
        "e",
        "C per sample, host double, 6-DOF, efficient / equation-error (0.5 s windows, D = 10)",
        f"{ns['efficient']:.0f} / {ns['equation-error']:.0f} ns "
        f"= {ns['efficient'] / ns['equation-error']:.2f}",
        "efficient <= 1.5 us",
        ns["efficient"] <= 1500,
    )
    if toolchain_missing():
        return
    from fw_size import measure

    figs = {}
    for kind, sensors in (("positions", None), ("accelerations", "aaaaaa")):
        f = measure(sensors, duration=2.5, window=0.5, settings=eff)
        mean, most = (int(v) for v in f["instructions"].split(" / "))
        figs[kind] = dict(flash=int(f["flash"]), state=int(f["state"]), mean=mean, max=most)
        tab.add(
            "f",
            f"Cortex-M4F float, method efficient, {kind}: instructions per sample mean / max",
            f"{mean} / {most}",
            "<= 12,000 / <= 40,000",
            mean <= 12000 and most <= 40000,
        )
        tab.add(
            "f",
            f"Cortex-M4F float, method efficient, {kind}: flash, state",
            f"{int(f['flash'])} B, {int(f['state'])} B",
            "<= 24 KiB, <= 8 KiB",
            int(f["flash"]) <= 24 * 1024 and int(f["state"]) <= 8 * 1024,
        )
    res["m4f"] = figs
