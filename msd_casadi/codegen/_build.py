"""Compile and run generated C: host builds, the Cortex-M4F firmware build
and QEMU runs.  Used by the tests, the notebooks and the benchmarks; firmware
projects build a module with its own ``CMakeLists.txt`` (or ``<prefix>.mk``)
instead.

The C tests' CMake project, the test programs, the firmware start-up, the
Cortex-M4F toolchain file and the compiler flags are package data in
:func:`harness_dir` (``harness/flags.cmake`` holds the flags, read here, by
the CMake projects and by :func:`~msd_casadi.codegen.generate`), so an
installed package builds and checks its own C without the repository.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from importlib import resources
from pathlib import Path

from ..errors import InputError
from ..toolchain import c_compiler

__all__ = [
    "harness_dir",
    "compiler_flags",
    "STRICT_FLAGS",
    "FLOAT_WARNINGS",
    "M4F_FLAGS",
    "host_compiler",
    "compile_host",
    "compile_firmware",
    "run_qemu",
    "toolchain_missing",
]

_SET = re.compile(r"set\((MSD_\w+)((?:\s+[^\s()\"#]+)*)\s*\)")


def harness_dir() -> Path:
    """The folder of the C tests: CMake project, programs, firmware start-up (package data).

    Returns
    -------
    Path
        ``replay.c`` (replay of :func:`write_vectors` files), ``trace.c``
        (a binary record through the estimator), ``controller_replay.c``,
        ``fuzz_estimator.c``, ``firmware/`` (``main.c``, ``startup.c``,
        ``mps2_an386.ld`` for QEMU's mps2-an386), ``flags.cmake`` (the
        compiler flags), ``CMakeLists.txt`` (the CMake project of the C
        tests: ``cmake -S harness_dir() -DMSD_MODULE_DIR=...``) and
        ``cmake/`` (``arm-none-eabi-cortex-m4f.cmake``, the toolchain file,
        and the scripts of its ctests).
    """
    return Path(str(resources.files(__package__).joinpath("harness")))


def compiler_flags() -> dict:
    """The flags of ``harness/flags.cmake``, by name.

    Returns
    -------
    dict
        ``MSD_<NAME>`` -> list of str, for every ``set(MSD_<NAME> ...)`` line.
    """
    flags = {}
    for line in (harness_dir() / "flags.cmake").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = _SET.fullmatch(line)
        if not m:
            # a bug of the package: flags.cmake is package data
            raise RuntimeError(f"flags.cmake: not a one-line set(MSD_NAME flags...): {line!r}")
        flags[m.group(1)] = m.group(2).split()
    return flags


_FLAGS = compiler_flags()

#: Flags every generated file must build with, without extra -Wno- flags.
STRICT_FLAGS = _FLAGS["MSD_STD_FLAGS"] + _FLAGS["MSD_WARNINGS"]

#: Added for a float module: no silent double arithmetic.
FLOAT_WARNINGS = _FLAGS["MSD_FLOAT_WARNINGS"]

#: Cortex-M4F with the single-precision FPU, hard-float ABI, FMA contraction
#: (VFMA.F32; see codegen/README.md).
M4F_FLAGS = _FLAGS["MSD_M4F_FLAGS"]

QEMU_CMD = ["qemu-system-arm", *_FLAGS["MSD_QEMU_ARGS"]]


def host_compiler() -> str | None:
    """The host C compiler.

    Returns
    -------
    str or None
        Path of ``$CC``, ``cc``, ``gcc`` or ``clang`` (the first found), or
        None.
    """
    return c_compiler()


def toolchain_missing() -> list[str]:
    """What the firmware build and run need and this machine lacks.

    Returns
    -------
    list of str
        Debian/Ubuntu package names (``gcc-arm-none-eabi``,
        ``libnewlib-arm-none-eabi``, ``qemu-system-arm``); empty when all
        are installed.
    """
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
    """Build a host executable from a generated module and extra sources.

    Parameters
    ----------
    module : GeneratedModule or str or Path
        The module, or the folder it was written to (all its ``*.c``).
    sources : iterable of str or Path
        Further C sources, e.g. ``harness_dir() / "replay.c"``.
    out : str or Path
        The executable to write.
    cc : str, optional
        The C compiler; default :func:`host_compiler`.
    flags : iterable of str
        Extra flags, after :data:`STRICT_FLAGS` and ``opt``.
    opt : str
        Optimisation flag.

    Returns
    -------
    str or Path
        ``out``.

    Raises
    ------
    InputError
        No C compiler.
    subprocess.CalledProcessError
        The compiler failed (its output in ``stderr``).
    """
    cc = cc or host_compiler()
    if cc is None:
        raise InputError("no C compiler found (install gcc or clang, or set CC)")
    directory, module_sources = _module_files(module)
    cmd = [
        cc,
        *STRICT_FLAGS,
        opt,
        *flags,
        "-I",
        directory,
        *module_sources,
        *map(str, sources),
        "-o",
        str(out),
        "-lm",
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def _module_files(module) -> tuple[str, list[str]]:
    """Folder and C sources of a GeneratedModule or of a module's folder."""
    if isinstance(module, (str, os.PathLike)):
        directory = os.path.abspath(module)
        return directory, sorted(str(p) for p in Path(directory).glob("*.c"))
    return module.directory, list(module.sources)


def compile_firmware(module, vectors, out, tolerance=1e-12, extra_defines=()):
    """Build the replay test for the emulated Cortex-M4F, vector file baked in.

    The program is ``harness/replay.c`` for QEMU's mps2-an386.

    Parameters
    ----------
    module : GeneratedModule or str or Path
        The module, or its folder.
    vectors : str or Path
        A :func:`write_vectors` file (opened on the host through semihosting).
    out : str or Path
        The ELF image to write.
    tolerance : float
        Largest relative difference the replay accepts.
    extra_defines : iterable of str
        Further compiler flags (``-DNAME=value``).

    Returns
    -------
    str or Path
        ``out``; run it with :func:`run_qemu`.
    """
    harness = harness_dir()
    fw = harness / "firmware"
    directory, module_sources = _module_files(module)
    cmd = [
        "arm-none-eabi-gcc",
        *M4F_FLAGS,
        *STRICT_FLAGS,
        "-O2",
        *_FLAGS["MSD_FIRMWARE_FLAGS"],
        "-I",
        directory,
        *(f"-D{d}" for d in _FLAGS["MSD_FIRMWARE_DEFINES"]),
        f'-DMSD_VECTORS="{os.path.abspath(vectors)}"',
        f"-DMSD_TOLERANCE={tolerance!r}",
        *extra_defines,
        *module_sources,
        str(harness / "replay.c"),
        str(fw / "main.c"),
        str(fw / "startup.c"),
        "-T",
        str(fw / "mps2_an386.ld"),
        *_FLAGS["MSD_FIRMWARE_LINK_FLAGS"],
        "-lm",
        "-o",
        str(out),
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def run_qemu(elf, timeout=600) -> tuple[int, str, dict]:
    """Run a firmware image under QEMU (mps2-an386) with exact instruction counts.

    Parameters
    ----------
    elf : str or Path
        The image, e.g. from :func:`compile_firmware`.
    timeout : float
        Seconds before the run is abandoned (``subprocess.TimeoutExpired``).

    Returns
    -------
    rc : int
        QEMU's exit status (the program's).
    output : str
        Its standard output and error.
    figures : dict
        ``{"mean": ..., "max": ...}`` of the ``instructions_per_update``
        line, or empty.
    """
    proc = subprocess.run(
        [*QEMU_CMD, "-kernel", str(elf)], capture_output=True, text=True, timeout=timeout
    )
    figures = {}
    m = re.search(r"instructions_per_update mean (\d+) max (\d+)", proc.stdout)
    if m:
        figures = {"mean": int(m.group(1)), "max": int(m.group(2))}
    return proc.returncode, proc.stdout + proc.stderr, figures
