"""The generated module consumed the way a firmware project consumes it.

``codegen/example`` is a small consumer project (the integration layer of
codegen/README.md's firmware guide and a check on the package's own test
vectors), in C and in C++.  It is built against the folder ``generate()``
writes with ``add_subdirectory`` and, after ``cmake --install`` of that
folder into a temporary prefix, with ``find_package``; on the host and for
the Cortex-M4F (run under QEMU).  The module's Makefile fragment and a
non-editable install of the package are checked here too.

Missing tools skip these tests with the packages to install, unless ``CI`` is
set (``.ci/run`` installs them; there a missing tool fails the test).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from _tools import require, require_tools

from msd_casadi.codegen import (
    M4F_FLAGS,
    STRICT_FLAGS,
    generate,
    harness_dir,
    run_qemu,
    write_vectors,
)

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "codegen" / "example"
README = ROOT / "codegen" / "README.md"
TOOLCHAIN = harness_dir() / "cmake" / "arm-none-eabi-cortex-m4f.cmake"
FIRMWARE_PACKAGES = "gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm"
_SUMMARY = re.compile(
    r"example samples (\d+) status_mismatches (\d+) compared (\d+) max_rel_err (\S+) "
    r"last_status (-?\d+) sizeof_estimator (\d+)"
)

# Tolerances of the check, as the other C tests use them (tests/test_codegen.py):
# the double module is Python's to the bit on the host (measured 0), so 1e-12;
# the float firmware's well-conditioned estimates (rcond >= 1e-2) are within
# 5e-3 of Python's double ones (measured 1.09e-3 on these vectors; accumulation
# rounding ~1e3 eps_f amplified by 1/rcond <= 100 gives ~6.6e-3).
DOUBLE_TOL = 1e-12
FLOAT_TOL = 5e-3


def run(args, cwd=None, env=None, timeout=600) -> subprocess.CompletedProcess:
    p = subprocess.run(
        [str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    if p.returncode != 0:
        raise AssertionError(
            f"{' '.join(map(str, args))} exited {p.returncode}\n{p.stdout[-4000:]}\n"
            f"{p.stderr[-4000:]}"
        )
    return p


def summary(out: str) -> dict:
    m = _SUMMARY.search(out)
    assert m, f"no summary line in:\n{out}"
    keys = ("samples", "mismatches", "compared", "max_rel_err", "last_status", "sizeof")
    return {k: (float(v) if k == "max_rel_err" else int(v)) for k, v in zip(keys, m.groups())}


def require_host():
    require_tools("cmake", "gcc", "g++", packages="cmake gcc g++")


def require_firmware():
    require_tools("cmake", packages="cmake")
    require_tools(
        "arm-none-eabi-gcc",
        "arm-none-eabi-g++",
        "arm-none-eabi-nm",
        "qemu-system-arm",
        packages=FIRMWARE_PACKAGES,
    )
    p = subprocess.run(
        ["arm-none-eabi-gcc", "-print-file-name=rdimon.specs"], capture_output=True, text=True
    )
    require(os.path.isabs(p.stdout.strip()), "newlib not found", FIRMWARE_PACKAGES)
    p = subprocess.run(
        [
            "arm-none-eabi-g++",
            *M4F_FLAGS,
            "--specs=nano.specs",
            "-print-file-name=libstdc++_nano.a",
        ],
        capture_output=True,
        text=True,
    )
    require(
        os.path.isabs(p.stdout.strip()),
        "newlib's libstdc++ for arm-none-eabi-g++ not found",
        "libstdc++-arm-none-eabi-newlib",
    )


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("consumer")


@pytest.fixture(scope="module")
def modules(work, generated):
    """The 6-DOF modules as ``generate()`` writes them, prefix msd (each a copy
    of the session's one generation, conftest.GeneratedModules)."""
    return {p: generated(work / f"mod_{p}", dof=6, precision=p) for p in ("double", "float")}


@pytest.fixture(scope="module")
def vectors(work, bench_1s):
    """The package's test vectors of the 1 s benchmark record, one 1 s window
    (the replay tests' "plain" vectors: float modules refuse window 0)."""
    path = work / "vec.txt"
    write_vectors(path, bench_1s.t, bench_1s.y, bench_1s.u, window=1.0)
    return path


def configure_and_build(source, build, *args, targets=()):
    run(["cmake", "-S", source, "-B", build, "-DCMAKE_BUILD_TYPE=RelWithDebInfo", *args])
    run(["cmake", "--build", build, "-j2", *(["--target", *targets] if targets else [])])
    return build


def install_module(work, module, name, *args) -> Path:
    """``cmake --install`` of the module's own CMake project into a prefix."""
    build = configure_and_build(module.directory, work / f"build_{name}", *args)
    prefix = work / f"prefix_{name}"
    run(["cmake", "--install", build, "--prefix", prefix])
    return prefix


def firmware_args(vectors, tol):
    return [
        f"-DCMAKE_TOOLCHAIN_FILE={TOOLCHAIN}",
        f"-DMSD_HARNESS_DIR={harness_dir()}",
        f"-DEXAMPLE_VECTORS={vectors}",
        f"-DEXAMPLE_TOLERANCE={tol!r}",
    ]


def qemu(elf) -> str:
    rc, out, _ = run_qemu(elf, timeout=300)
    assert rc == 0 and "example exit 0" in out, out
    return out


def qemu_board(elf) -> str:
    rc, out, _ = run_qemu(elf, timeout=300)
    assert rc == 0, out
    return out


def check_double(out: str) -> dict:
    s = summary(out)
    assert s["samples"] == 10001 and s["mismatches"] == 0 and s["compared"] > 9000, s
    assert s["max_rel_err"] <= DOUBLE_TOL and s["last_status"] == 0, s
    return s


def check_float(out: str) -> dict:
    s = summary(out)
    # reported from sample ~5200 (a first window from rcond > RCOND_REPLACE_FLOOR,
    # 0.18 in float): measured 4,800 compared
    assert s["samples"] == 10001 and s["compared"] >= 4500, s
    assert s["max_rel_err"] <= FLOAT_TOL and s["last_status"] == 0, s
    return s


# ------------------------------------------------------------------ host


def test_host_consumer_by_add_subdirectory_in_c_and_cxx(work, modules, vectors):
    require_host()
    build = configure_and_build(
        EXAMPLE,
        work / "ex_host_sub",
        f"-DEXAMPLE_MODULE_DIR={modules['double'].directory}",
        "-DMSD_STRICT_WARNINGS=ON",
    )
    flags = (build / "msd" / "CMakeFiles" / "msd_module.dir" / "flags.make").read_text()
    assert "-std=c99" in flags.split() and "-Werror" in flags.split()
    cxx = (build / "CMakeFiles" / "example_cxx.dir" / "flags.make").read_text()
    assert "CXX_FLAGS" in cxx  # example.cpp is compiled as C++, linked to the C module
    for prog in ("example_c", "example_cxx"):
        s = check_double(run([build / prog, vectors, DOUBLE_TOL]).stdout)
        print(prog, s)
    # every header of the module in one C++ translation unit, calling into both APIs
    cpp = work / "all_headers.cpp"
    cpp.write_text(
        '#include "msd_config.h"\n#include "msd_kernels.h"\n#include "msd_estimator.h"\n'
        '#include "msd_controller.h"\n'
        "int main()\n{\n    static msd_estimator_t e;\n    static msd_controller_t c;\n"
        "    msd_real gains[MSD_CTRL_N_GAINS] = {0}, theta[MSD_N_PARAMS] = {0};\n"
        "    return msd_estimator_init(&e, 1e-4, 0.1) != MSD_OK\n"
        "        || msd_controller_init(&c, 1e-4, gains, theta) != MSD_OK\n"
        "        || MSD_DESCRIPTION_HASH_U64 == 0u;\n}\n"
    )
    exe = work / "all_headers"
    lib = build / "msd" / "libmsd_module.a"
    run(
        [
            "g++",
            "-std=c++11",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "-I",
            modules["double"].directory,
            cpp,
            lib,
            "-o",
            exe,
        ]
    )
    run([exe])
    hash_hex = re.search(
        r"MSD_DESCRIPTION_HASH_U64 UINT64_C\(0x([0-9a-f]{16})\)",
        Path(modules["double"].directory, "msd_config.h").read_text(),
    )
    assert hash_hex and hash_hex.group(1) == modules["double"].digest


def test_host_consumer_by_find_package_in_c_and_cxx(work, modules, vectors):
    require_host()
    mod = modules["double"]
    prefix = install_module(work, mod, "host", "-DMSD_STRICT_WARNINGS=ON")
    cmake_dir = prefix / "lib" / "cmake" / "msd"
    for name in ("msdConfig.cmake", "msdConfigVersion.cmake", "msdTargets.cmake"):
        assert (cmake_dir / name).is_file(), sorted(p.name for p in cmake_dir.iterdir())
    assert (prefix / "lib" / "libmsd_module.a").is_file()
    for name in ("msd_config.h", "msd_estimator.h"):
        assert (prefix / "include" / name).read_text() == Path(mod.directory, name).read_text()
    # the find_package variables are the module's own
    config = (cmake_dir / "msdConfig.cmake").read_text()
    assert f'set(MSD_DESCRIPTION_HASH "{mod.digest}")' in config
    build = configure_and_build(EXAMPLE, work / "ex_host_pkg", f"-DCMAKE_PREFIX_PATH={prefix}")
    cache = (build / "CMakeCache.txt").read_text()
    assert f"msd_DIR:PATH={cmake_dir}" in cache
    for prog in ("example_c", "example_cxx"):
        check_double(run([build / prog, vectors, DOUBLE_TOL]).stdout)
    # a version the module does not have is refused by the version file
    probe = work / "version_probe"
    probe.mkdir()
    (probe / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.16)\nproject(p LANGUAGES C)\n"
        "find_package(msd 99.0 CONFIG REQUIRED)\n"
    )
    p = subprocess.run(
        ["cmake", "-S", probe, "-B", probe / "b", f"-DCMAKE_PREFIX_PATH={prefix}"],
        capture_output=True,
        text=True,
    )
    assert p.returncode != 0 and "99.0" in p.stderr, p.stderr


def test_makefile_fragment_builds_the_module_without_cmake(work, modules, vectors):
    require_tools("make", "gcc", packages="make gcc")
    mod = modules["double"]
    mk = work / "make_consumer"
    mk.mkdir()
    # a user's Makefile: the fragment's list and flags, the example's sources
    (mk / "Makefile").write_text(
        f"include {mod.directory}/msd.mk\n"
        f"EX := {EXAMPLE}\n"
        "OBJS := $(MSD_SOURCES:.c=.o) main.o estimator_task.o\n"
        "CPPFLAGS += $(MSD_CPPFLAGS)\n"
        "CFLAGS := -O2\n"
        "example: $(OBJS)\n\t$(CC) $(OBJS) -o $@ -lm\n"
        "$(MSD_SOURCES:.c=.o): CFLAGS += $(MSD_STRICT_CFLAGS)\n"
        "%.o: $(EX)/%.c\n\t$(CC) $(CPPFLAGS) $(CFLAGS) $(MSD_CFLAGS) -c $< -o $@\n"
    )
    run(["make", "-j2", "-C", mk, "CC=gcc"])
    check_double(run([mk / "example", vectors, DOUBLE_TOL]).stdout)


# -------------------------------------------------------------- firmware


@pytest.fixture(scope="module")
def firmware_builds(work, modules, vectors):
    """The example for the Cortex-M4F against the float module, by
    add_subdirectory and by find_package (the module cross-built and installed)."""
    require_firmware()
    mod = modules["float"]
    args = firmware_args(vectors, FLOAT_TOL)
    sub = configure_and_build(
        EXAMPLE,
        work / "ex_fw_sub",
        f"-DEXAMPLE_MODULE_DIR={mod.directory}",
        "-DMSD_STRICT_WARNINGS=ON",
        *args,
    )
    prefix = install_module(
        work, mod, "fw", f"-DCMAKE_TOOLCHAIN_FILE={TOOLCHAIN}", f"-DMSD_HARNESS_DIR={harness_dir()}"
    )
    pkg = configure_and_build(
        EXAMPLE, work / "ex_fw_pkg", f"-DCMAKE_PREFIX_PATH={prefix}", *args, targets=["example_cxx"]
    )
    return {"add_subdirectory": sub, "find_package": pkg}


@pytest.fixture(scope="module")
def firmware_outputs(firmware_builds):
    """What each firmware image prints under QEMU: (how, program) -> output."""
    sub, pkg = firmware_builds["add_subdirectory"], firmware_builds["find_package"]
    return {
        ("add_subdirectory", "example_c"): qemu(sub / "example_c.elf"),
        ("add_subdirectory", "example_cxx"): qemu(sub / "example_cxx.elf"),
        ("add_subdirectory", "example_board"): qemu_board(sub / "example_board.elf"),
        # C through find_package is the host's; here the C++ program
        ("find_package", "example_cxx"): qemu(pkg / "example_cxx.elf"),
    }


@pytest.mark.parametrize("how", ["add_subdirectory", "find_package"])
def test_firmware_consumer_runs_under_qemu_in_c_and_cxx(firmware_builds, firmware_outputs, how):
    flags = (firmware_builds[how] / "CMakeFiles" / "example_cxx.dir" / "flags.make").read_text()
    assert "-mfloat-abi=hard" in flags and "-fno-exceptions" in flags
    for prog in ("example_c", "example_cxx"):
        if (how, prog) in firmware_outputs:
            s = check_float(firmware_outputs[how, prog])
            print(how, prog, s)


def test_firmware_snapshots_taken_during_the_sampling_interrupt_are_never_torn(firmware_outputs):
    """board_main.c: SysTick delivers the 10,001 samples to the estimator while
    the main loop reads snapshots; each read must be bit for bit the snapshot
    the same samples gave without an interrupt.  With the seqlock's retry
    removed from estimator_task_read() this measured 6,552 torn reads of
    208,819, so a read that is not checked against an interrupt shows."""
    out = firmware_outputs["add_subdirectory", "example_board"]
    m = re.search(
        r"board samples (\d+) reads (\d+) seen (\d+) retries (\d+) differ (\d+) last_status (-?\d+)",
        out,
    )
    assert m, out
    samples, reads, seen, retries, differ, last = map(int, m.groups())
    print(m.group(0))
    assert samples == 10001 and differ == 0 and last == 0
    # measured: 200,176 reads, every state seen (10,002 with the one before the first
    # sample), 5,062 reads interrupted and copied again: the retry path ran
    assert seen >= samples // 2 and retries >= 100 and reads > seen


def _target_sizeof(work, module, name) -> int:
    """sizeof(msd_estimator_t) on the Cortex-M4F: nm -S of an array of that size."""
    src = work / f"sizeof_{name}.c"
    src.write_text(
        '#include "msd_estimator.h"\n'
        "extern const char probe[sizeof(msd_estimator_t)];\n"
        "const char probe[sizeof(msd_estimator_t)] = {1};\n"
    )
    obj = src.with_suffix(".o")
    run(
        [
            "arm-none-eabi-gcc",
            *M4F_FLAGS,
            *STRICT_FLAGS,
            "-I",
            module.directory,
            "-c",
            src,
            "-o",
            obj,
        ]
    )
    m = re.search(
        r"^[0-9a-f]+ ([0-9a-f]+) R probe$", run(["arm-none-eabi-nm", "-S", obj]).stdout, re.M
    )
    assert m
    return int(m.group(1), 16)


def test_readme_state_sizes_are_the_measured_ones(work, modules, firmware_outputs):
    """codegen/README.md's sizeof(msd_estimator_t) on the Cortex-M4F, float and
    double, is what the target's compiler gives (and what the example prints)."""
    measured = {p: _target_sizeof(work, m, p) for p, m in modules.items()}
    printed = summary(firmware_outputs["add_subdirectory", "example_c"])["sizeof"]
    assert printed == measured["float"]
    text = README.read_text()
    row = re.search(
        r"\| state: `sizeof\(msd_estimator_t\)` on Cortex-M4F \| ([\d,]+) B \| ([\d,]+) B \|", text
    )
    assert row, "no state row in the figures table of codegen/README.md"
    claimed = {
        "float": int(row.group(1).replace(",", "")),
        "double": int(row.group(2).replace(",", "")),
    }
    assert claimed == measured, f"README says {claimed}, measured {measured}"
    top = re.search(
        r"static msd_estimator_t est; +/\* ([\d,]+) B in float", (ROOT / "README.md").read_text()
    )
    assert top and int(top.group(1).replace(",", "")) == measured["float"]


def test_readme_lists_the_files_generate_writes(modules):
    text = README.read_text()
    listed = re.search(r"<!-- files -->\n```\n(.*?)```", text, re.S)
    assert listed, "no file list (<!-- files -->) in codegen/README.md"
    names = {ln.split()[0] for ln in listed.group(1).splitlines() if ln[:1].strip()}
    written = {Path(f).name for f in modules["float"].files}
    assert names == written


# ------------------------------------------------- the installed package


def test_installed_package_generates_and_builds_from_another_folder(tmp_path):
    """``pip install .`` (not editable) into a fresh virtual environment: its
    console script writes a module in a folder outside the repository, the
    package's build helper compiles its replay program against it, which
    replays Python bit for bit, and the C tests' CMake project (package data)
    builds the module through its own CMakeLists.txt and passes its ctests.  Only the virtual environment's msd_casadi is on the path."""
    require_tools("cmake", "gcc", packages="cmake gcc")
    require(_can_build_wheels(), "setuptools < 70.1 and no wheel package", "python3-setuptools")
    src = tmp_path / "src"  # a copy: pip's in-tree build must not write into the repository
    shutil.copytree(
        ROOT / "msd_casadi", src / "msd_casadi", ignore=shutil.ignore_patterns("__pycache__")
    )
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv])
    py = venv / "bin" / "python"
    site = Path(
        run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
    )
    # the dependencies (casadi, numpy...) from this interpreter's site-packages, after
    # the venv's own: a .pth line adds the folder, its .pth files (this checkout's
    # editable install) are not run
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    run(
        [sys.executable, "-m", "pip", "--python", py, "install", "--quiet", "--no-deps"]
        + ["--no-build-isolation", "--no-index", "--no-compile", src],
        env=env,
    )
    assert (site / "msd_casadi" / "codegen" / "templates" / "CMakeLists.txt.in").is_file()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = run(
        [venv / "bin" / "msd-casadi", "codegen", "--dof", 2, "--out", "m"], cwd=elsewhere, env=env
    )
    assert (elsewhere / "m" / "CMakeLists.txt").is_file(), out.stdout
    p = run([py, "-c", _REPLAY_FROM_INSTALL, elsewhere, site], cwd=elsewhere, env=env)
    m = re.search(
        r"samples (\d+) compared (\d+) status_mismatches (\d+) max_rel_err (\S+)", p.stdout
    )
    assert m, p.stdout
    assert int(m.group(3)) == 0 and int(m.group(2)) > 1000 and float(m.group(4)) <= DOUBLE_TOL
    # the C tests' CMake project, from the installed package data; it builds the
    # module with the module's own CMakeLists.txt (add_subdirectory)
    harness = site / "msd_casadi" / "codegen" / "harness"
    build = configure_and_build(
        harness,
        elsewhere / "build_tests",
        f"-DMSD_MODULE_DIR={elsewhere / 'm'}",
        f"-DMSD_VECTORS={elsewhere / 'vec.txt'}",
        "-DMSD_FUZZ_ROUNDS=50",
    )
    out = run(["ctest", "--output-on-failure"], cwd=build).stdout
    assert "100% tests passed, 0 tests failed out of 3" in out, out  # symbols, replay, fuzz


def _can_build_wheels() -> bool:
    """setuptools >= 70.1 builds wheels by itself; older ones need the wheel package."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major, minor = (int(v) for v in version("setuptools").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return False
    if (major, minor) >= (70, 1):
        return True
    try:
        version("wheel")
    except PackageNotFoundError:
        return False
    return True


_REPLAY_FROM_INSTALL = """
import subprocess, sys
from pathlib import Path
import msd_casadi as msd
from msd_casadi.codegen import compile_host, harness_dir, write_vectors

work, site = Path(sys.argv[1]), Path(sys.argv[2])
for path in (msd.__file__, harness_dir()):
    assert Path(path).resolve().is_relative_to(site.resolve()), f"{path} is not in {site}"
n = 2
rec = msd.benchmark_record(duration=0.2, n=n, theta=msd.random_chain_theta(n, seed=n))
write_vectors(work / "vec.txt", rec.t, rec.y, rec.u, model=msd.chain(n))
exe = compile_host(work / "m", [harness_dir() / "replay.c"], work / "replay")
p = subprocess.run([str(exe), str(work / "vec.txt"), "1e-12"], capture_output=True, text=True)
print(p.stdout + p.stderr)
sys.exit(p.returncode)
"""


def test_generate_never_overwrites_a_file_it_did_not_write(tmp_path, capsys):
    from msd_casadi import InputError
    from msd_casadi.cli import main

    out = tmp_path / "fw"
    out.mkdir()
    (out / "CMakeLists.txt").write_text("project(my_firmware)\n")
    with pytest.raises(InputError, match=r"refusing to overwrite .*CMakeLists\.txt"):
        generate(out_dir=str(out), dof=2)
    assert main(["codegen", "--dof", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not written by msd_casadi" in err, err
    assert sorted(p.name for p in out.iterdir()) == ["CMakeLists.txt"]  # nothing written
    assert (out / "CMakeLists.txt").read_text() == "project(my_firmware)\n"
    # its own files it rewrites (regeneration)
    (out / "CMakeLists.txt").unlink()
    first = generate(out_dir=str(out), dof=2)
    again = generate(out_dir=str(out), dof=2)
    assert again.files == first.files


def test_readme_shows_the_example_files_as_they_are():
    """The guide's listings of the integration layer are the tested files."""
    text = README.read_text()
    shown = re.findall(r"<!-- (example/[\w.]+) -->\n```c\n(.*?)```\n", text, re.S)
    assert sorted(name for name, _ in shown) == [
        "example/board.h",
        "example/board_cortex_m.c",
        "example/estimator_task.c",
        "example/estimator_task.h",
    ]
    for name, body in shown:
        assert body == (README.parent / name).read_text(), f"{name} differs from its listing"


def test_readme_example_output_is_the_firmware_output(firmware_outputs):
    """The output the guide shows is what the example prints on QEMU (the
    largest difference to 1.5x: another cross-compiler release rounds otherwise)."""
    shown = summary(README.read_text())
    got = summary(firmware_outputs["add_subdirectory", "example_c"])
    err_shown, err_got = shown.pop("max_rel_err"), got.pop("max_rel_err")
    assert shown == got
    assert err_shown / 1.5 <= err_got <= 1.5 * err_shown
