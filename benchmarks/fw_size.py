"""Flash, state, stack and instructions of one generated module on the Cortex-M4F.

The figures of codegen/README.md's "Size" and "Other sensors" tables: the
module generated with the given ``CodegenOptions`` fields, the firmware
harness's CMake project (``firmware_report``, ``fw_replay`` under QEMU) on
vectors of ``benchmark_record(duration)`` in one window of ``--window`` s.

Standalone (needs cmake, arm-none-eabi-gcc with newlib, qemu-system-arm)::

    python benchmarks/fw_size.py                              # the default, float
    python benchmarks/fw_size.py --sensors aaaaaa             # accelerations only
    python benchmarks/fw_size.py loop_rows=False --window 0.2 # an option, 0.2 s windows
    python benchmarks/fw_size.py --precision double --settings plain
    python benchmarks/fw_size.py --method efficient --decimation 10 --duration 2.5 --window 0.5
"""

from __future__ import annotations

import argparse
import ast
import re
import subprocess
import tempfile
from pathlib import Path

import msd_casadi as msd
from msd_casadi.codegen import generate, harness_dir, write_vectors
from msd_casadi.identification import settings_from


def measure(sensors=None, duration=1.0, window=1.0, precision="float", settings=None, **options):
    """The firmware harness's figures of one module (a dict of strings)."""
    model = msd.chain(6) if sensors is None else msd.chain(6).with_sensors(sensors)
    rec = msd.benchmark_record(duration=duration, **({"sensors": sensors} if sensors else {}))
    st = {"settings": settings} if settings else {}
    harness = harness_dir()
    with tempfile.TemporaryDirectory() as tmp:
        vec = Path(tmp) / "vectors.txt"
        write_vectors(vec, rec.t, rec.y, rec.u, model=model, window=window, **st)
        mod = generate(model, str(Path(tmp) / "mod"), precision=precision, **options, **st)
        build = Path(tmp) / "build"
        toolchain = harness / "cmake" / "arm-none-eabi-cortex-m4f.cmake"
        for cmd in (
            ["cmake", "-S", harness, "-B", build, f"-DMSD_MODULE_DIR={mod.directory}",
             f"-DCMAKE_TOOLCHAIN_FILE={toolchain}", f"-DMSD_VECTORS={vec}"],
            ["cmake", "--build", build, "-j2"],
        ):  # fmt: skip
            subprocess.run(cmd, check=True, capture_output=True)
        out = subprocess.run(
            ["ctest", "-V", "-R", "firmware_report|fw_replay"],
            cwd=build,
            capture_output=True,
            text=True,
        ).stdout
    figures = dict(
        kv.split("=", 1) for kv in re.search(r"firmware_report (.*)", out).group(1).split()
    )
    m = re.search(r"instructions_per_update mean (\d+) max (\d+)", out)
    figures["instructions"] = f"{m.group(1)} / {m.group(2)}" if m else "?"
    figures["replay_passed"] = str("100% tests passed" in out)
    return figures


def main(argv=None):
    """Print one line of figures for the module the arguments describe."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("options", nargs="*", help="CodegenOptions fields, key=value")
    ap.add_argument("--sensors", help="e.g. aaaaaa (default: positions)")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--window", type=float, default=1.0)
    ap.add_argument("--precision", default="float")
    ap.add_argument("--settings", help="an estimator preset, e.g. plain")
    ap.add_argument("--method", help="the estimator's method, e.g. efficient")
    ap.add_argument("--decimation", type=int, default=0, help="the efficient method's D")
    a = ap.parse_args(argv)
    opts = {k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in a.options)}
    st = a.settings
    if a.method:
        st = settings_from(a.settings, method=a.method, decimation=a.decimation)
    f = measure(a.sensors, a.duration, a.window, a.precision, st, **opts)
    print(
        f"flash {f['flash']} B, state {f['state']} B, stack {f['stack']} B "
        f"({f['stack_path']}), controller {f['controller_flash']} B, "
        f"instructions {f['instructions']}, replay passed: {f['replay_passed']}"
    )


if __name__ == "__main__":
    main()
