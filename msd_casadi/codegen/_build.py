"""Compile and run generated C: host builds, the Cortex-M4F firmware build
and QEMU runs.  Used by the tests, the notebooks and the benchmarks; firmware
projects use ``codegen/CMakeLists.txt`` or their own build instead.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

from ..toolchain import c_compiler

__all__ = [
    "REPO_CODEGEN",
    "STRICT_FLAGS",
    "M4F_FLAGS",
    "host_compiler",
    "compile_host",
    "compile_firmware",
    "run_qemu",
    "toolchain_missing",
]

#: The repository's codegen/ folder (test programs, firmware start-up).
REPO_CODEGEN = Path(__file__).resolve().parents[2] / "codegen"

#: Flags every generated file must build with, without extra -Wno- flags.
STRICT_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror"]

#: Cortex-M4F with the single-precision FPU, hard-float ABI.
M4F_FLAGS = [
    "-mcpu=cortex-m4",
    "-mthumb",
    "-mfpu=fpv4-sp-d16",
    "-mfloat-abi=hard",
    "-ffp-contract=fast",
]  # fused multiply-add (VFMA.F32): see codegen/README.md

QEMU_CMD = [
    "qemu-system-arm",
    "-M",
    "mps2-an386",
    "-nographic",
    "-monitor",
    "none",
    "-serial",
    "none",
    "-semihosting-config",
    "enable=on,target=native",
    "-icount",
    "shift=0",
]


def host_compiler() -> str | None:
    """Path of the host C compiler ($CC, cc, gcc or clang), or None."""
    return c_compiler()


def toolchain_missing() -> list[str]:
    """Debian packages needed for the firmware tests that are not installed."""
    need = {"arm-none-eabi-gcc": "gcc-arm-none-eabi", "qemu-system-arm": "qemu-system-arm"}
    missing = [pkg for tool, pkg in need.items() if shutil.which(tool) is None]
    if shutil.which("arm-none-eabi-gcc") and not _has_newlib():
        missing.append("libnewlib-arm-none-eabi")
    return missing


def _has_newlib() -> bool:
    out = subprocess.run(
        ["arm-none-eabi-gcc", "-print-file-name=rdimon.specs"], capture_output=True, text=True
    )
    return out.returncode == 0 and os.path.isabs(out.stdout.strip())


def compile_host(module, sources, out, cc=None, flags=(), opt="-O2"):
    """Build an executable from a generated module and extra sources."""
    cc = cc or host_compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (install gcc or clang)")
    cmd = [
        cc,
        *STRICT_FLAGS,
        opt,
        *flags,
        "-I",
        module.directory,
        *module.sources,
        *map(str, sources),
        "-o",
        str(out),
        "-lm",
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def compile_firmware(module, vectors, out, tolerance=1e-12, extra_defines=()):
    """Build the replay test for the emulated Cortex-M4F (mps2-an386)."""
    fw = REPO_CODEGEN / "firmware"
    tests = REPO_CODEGEN / "tests"
    cmd = [
        "arm-none-eabi-gcc",
        *M4F_FLAGS,
        *STRICT_FLAGS,
        "-O2",
        "-ffunction-sections",
        "-fdata-sections",
        "-I",
        module.directory,
        "-DMSD_FIRMWARE",
        "-DMSD_COUNT_INSTRUCTIONS",
        f'-DMSD_VECTORS="{os.path.abspath(vectors)}"',
        f"-DMSD_TOLERANCE={tolerance!r}",
        *extra_defines,
        *module.sources,
        str(tests / "replay.c"),
        str(fw / "main.c"),
        str(fw / "startup.c"),
        "-T",
        str(fw / "mps2_an386.ld"),
        "-nostartfiles",
        "--specs=nano.specs",
        "--specs=rdimon.specs",
        "-u",
        "_printf_float",
        "-Wl,--gc-sections",
        "-lm",
        "-o",
        str(out),
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def run_qemu(elf, timeout=600) -> tuple[int, str, dict]:
    """Run a firmware image under QEMU with instruction counting; returns the
    exit code, the output and the parsed ``instructions_per_update``."""
    proc = subprocess.run(
        [*QEMU_CMD, "-kernel", str(elf)], capture_output=True, text=True, timeout=timeout
    )
    figures = {}
    m = re.search(r"instructions_per_update mean (\d+) max (\d+)", proc.stdout)
    if m:
        figures = {"mean": int(m.group(1)), "max": int(m.group(2))}
    return proc.returncode, proc.stdout + proc.stderr, figures
