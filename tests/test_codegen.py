"""The generated C module, built and run the way a firmware engineer would.

Everything is generated and built under pytest's temporary folders with
the CMake project in ``codegen/`` (host: gcc and clang, sanitizers, fuzz
harness; firmware: arm-none-eabi-gcc for Cortex-M4F, run under QEMU).
Modules, vectors and builds are made once per session and shared.

Missing tools skip the tests that need them with a message naming the
packages to install -- unless the environment variable ``CI`` is set: CI
installs them (``.ci/run``), so there a missing tool fails the test.
"""

from __future__ import annotations

import os
import re
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from _tools import require, require_tools

from msd_casadi import BENCHMARK_THETA, GROUND, Element, Topology, chain, multisine, simulate
from msd_casadi.codegen import (
    FLOAT_WARNINGS,
    M4F_FLAGS,
    STRICT_FLAGS,
    generate,
    harness_dir,
    write_vectors,
)

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
CODEGEN = harness_dir()  # the CMake project of the C tests (package data)
TOOLCHAIN = CODEGEN / "cmake" / "arm-none-eabi-cortex-m4f.cmake"
FIRMWARE_PACKAGES = "gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm"
WINDOW_END_STEPS = 5000  # 0.5 s windows at 10 kHz in the long-record test


# ------------------------------------------------------------------ tools


def run(args, cwd=None, timeout=600, check=True, env=None) -> subprocess.CompletedProcess:
    p = subprocess.run(
        [str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )
    if check and p.returncode != 0:
        raise AssertionError(
            f"{' '.join(map(str, args))} exited {p.returncode}\n"
            f"{p.stdout[-6000:]}\n{p.stderr[-6000:]}"
        )
    return p


_probed: dict = {}


def require_clang_runtimes():
    """clang's sanitizer and libFuzzer runtimes (a separate package on Debian)."""
    require_tools("clang", packages="clang")
    if "clang" not in _probed:
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp, "probe.c")
            src.write_text(
                "int LLVMFuzzerTestOneInput(const unsigned char *d, unsigned long n);\n"
                "int LLVMFuzzerTestOneInput(const unsigned char *d, unsigned long n)\n"
                "{ (void)d; (void)n; return 0; }\n"
            )
            p = run(
                ["clang", "-fsanitize=fuzzer,address,undefined", src, "-o", Path(tmp, "probe")],
                check=False,
            )
        _probed["clang"] = p.returncode == 0
    require(
        _probed["clang"],
        "clang cannot link -fsanitize=fuzzer,address,undefined",
        "clang libclang-rt-dev (the clang runtime package, e.g. libclang-rt-14-dev)",
    )


def require_firmware_tools():
    require_tools("cmake", packages="cmake")
    require_tools(
        "arm-none-eabi-gcc",
        "arm-none-eabi-size",
        "arm-none-eabi-nm",
        "qemu-system-arm",
        packages=FIRMWARE_PACKAGES,
    )
    if "newlib" not in _probed:
        p = run(["arm-none-eabi-gcc", "-print-file-name=rdimon.specs"], check=False)
        _probed["newlib"] = os.path.isabs(p.stdout.strip())
    require(
        _probed["newlib"],
        "newlib (nano.specs, rdimon.specs) not found for arm-none-eabi-gcc",
        FIRMWARE_PACKAGES,
    )


# ------------------------------------------------------------ CMake builds


@dataclass
class Build:
    """A configured, built and ctest-ed folder.  ``tests``: ctest name ->
    (passed, output lines of that test)."""

    dir: Path
    tests: dict
    ctest_output: str

    def output(self, name: str) -> str:
        assert name in self.tests, f"no ctest {name!r}; tests: {sorted(self.tests)}"
        return "\n".join(self.tests[name][1])

    def check(self, name: str) -> str:
        out = self.output(name)
        assert self.tests[name][0], f"ctest {name} failed in {self.dir}:\n{out[-4000:]}"
        return out


def _ctest(build_dir: Path) -> Build:
    p = run(["ctest", "-V", "-j2"], cwd=build_dir, check=False)
    lines: dict = {}
    names: dict = {}
    for line in p.stdout.splitlines():
        m = re.match(r"^\s*\d+/\d+ Test\s+#(\d+): (\S+) \.+\s*(\**\s*\w+)", line)
        if m:
            names[m.group(1)] = (m.group(2), m.group(3).strip() == "Passed")
            continue
        m = re.match(r"^(\d+): (.*)$", line)
        if m:
            lines.setdefault(m.group(1), []).append(m.group(2))
    tests = {name: (ok, lines.get(num, [])) for num, (name, ok) in names.items()}
    return Build(build_dir, tests, p.stdout)


def cmake_build(
    build_dir: Path, module: Path, *, cc: str | None = None, firmware=False, vectors=(), **options
) -> Build:
    args = ["cmake", "-S", CODEGEN, "-B", build_dir, f"-DMSD_MODULE_DIR={module}"]
    if firmware:
        args.append(f"-DCMAKE_TOOLCHAIN_FILE={TOOLCHAIN}")
    elif cc:
        args.append(f"-DCMAKE_C_COMPILER={cc}")
    if vectors:
        args.append("-DMSD_VECTORS=" + ";".join(str(v) for v in vectors))
    args += [f"-D{k}={v}" for k, v in options.items()]
    run(args)
    run(["cmake", "--build", build_dir, "-j2"])
    return _ctest(build_dir)


# ----------------------------------------------------- session fixtures


@pytest.fixture(scope="session")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("codegen")


@pytest.fixture(scope="session")
def modules(work, generated):
    """The 6-DOF modules, prefix msd: {'double': GeneratedModule, 'float': ...}
    (copies of the session's one generation of each, conftest.GeneratedModules;
    the regeneration test below generates them afresh)."""
    return {p: generated(work / f"mod_{p}", dof=6, precision=p) for p in ("double", "float")}


@pytest.fixture(scope="session")
def vectors(work, bench_1s):
    """Replay vectors of the 1 s benchmark record: one 1 s window (float modules
    refuse window 0; the same time scale T = 1 s, so the same numbers as one
    growing window but for the window's end at the last sample), and 0.2 s windows."""
    r = bench_1s
    out = {"plain": work / "plain.txt", "window": work / "window.txt"}
    write_vectors(out["plain"], r.t, r.y, r.u, window=1.0)
    write_vectors(out["window"], r.t, r.y, r.u, window=0.2)
    return out


@pytest.fixture(scope="session")
def builds(work, modules, vectors):
    """Build on demand, once per session: builds(key, precision, **cmake_build kw)."""
    cache: dict = {}

    def get(key: str, precision: str, **kw) -> Build:
        if key not in cache:
            require_tools("cmake", packages="cmake")
            kw.setdefault("vectors", (vectors["plain"], vectors["window"]))
            cache[key] = cmake_build(
                work / f"build_{key}", Path(modules[precision].directory), **kw
            )
        return cache[key]

    return get


def host_build(builds, cc: str, precision: str, sanitize=False) -> Build:
    require_tools(cc, packages=cc)
    if cc == "clang" and sanitize:
        require_clang_runtimes()
    opts = {}
    if sanitize:
        opts["MSD_SANITIZE"] = "ON"
        if cc == "clang":
            opts["MSD_LIBFUZZER"] = "ON"
    return builds(f"{cc}_{precision}{'_san' if sanitize else ''}", precision, cc=cc, **opts)


def replay_summary(out: str) -> dict:
    m = re.search(r"samples (\d+) compared (\d+) status_mismatches (\d+) max_rel_err (\S+)", out)
    assert m, f"no replay summary in:\n{out}"
    return dict(
        samples=int(m.group(1)),
        compared=int(m.group(2)),
        mismatches=int(m.group(3)),
        max_rel_err=float(m.group(4)),
        line=m.group(0),
    )


def well_conditioned(out: str) -> dict:
    """The replay's second line: estimates of solves with rcond >= 1e-2."""
    m = re.search(r"well_conditioned (\d+) max_rel_err (\S+) \(rcond >= 0\.01\)", out)
    assert m, f"no well_conditioned line in:\n{out}"
    return dict(count=int(m.group(1)), max_rel_err=float(m.group(2)), line=m.group(0))


def report_figures(out: str) -> dict:
    m = re.search(r"firmware_report (.*)", out)
    assert m, f"no firmware_report line in:\n{out}"
    return dict(kv.split("=", 1) for kv in m.group(1).split())


# ------------------------------------------------------- (a) host builds


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_host_double_replays_python_bit_for_bit(builds, cc):
    b = host_build(builds, cc, "double")
    for name in ("replay_plain", "replay_window"):
        s = replay_summary(b.check(name))
        assert s["samples"] == 10001 and s["compared"] > 9000
        assert s["mismatches"] == 0
        assert s["max_rel_err"] <= 1e-12  # measured: 0 (bit-identical) with gcc and clang
    assert "all checks passed" in b.check("fuzz")
    b.check("symbols")


# --------------------------------------------------------- (b) sanitizers


@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("precision", ["double", "float"])
def test_sanitized_build_replays_and_survives_fuzzing(builds, cc, precision):
    b = host_build(builds, cc, precision, sanitize=True)
    flags = (b.dir / "module" / "CMakeFiles" / "msd_module.dir" / "flags.make").read_text()
    assert "-fsanitize=address,undefined" in flags and "-fno-sanitize-recover=all" in flags
    for name in ("replay_plain", "replay_window"):
        s = replay_summary(b.check(name))
        if precision == "double":
            assert s["mismatches"] == 0 and s["max_rel_err"] <= 1e-12
    out = b.check("fuzz")
    m = re.search(r"updates (\d+) ok (\d+) ok_extreme (\d+) not_ready (\d+) bad_input (\d+)", out)
    implausible = re.search(r"implausible (\d+) mismatch (\d+) dropped (\d+)", out)
    assert m and implausible, out
    assert int(implausible.group(1)) > 0 and int(implausible.group(3)) > 0, out
    if precision == "double":  # the fuzz's jumps reject windows (measured: 2,153 updates)
        assert int(implausible.group(2)) > 0, out
    if precision == "double":
        assert all(int(g) > 0 for g in m.groups()), out
    else:  # float is ready only above its rcond floor (0.048): rare on the fuzz's signals
        assert int(m.group(4)) > 0 and int(m.group(5)) > 0, out
    if cc == "clang":
        assert re.search(r"Done \d+ runs", b.check("libfuzzer"))


# ------------------------------------------- (c) the generated files


def _all_text(directory) -> dict:
    return {p.name: p.read_bytes() for p in sorted(Path(directory).iterdir())}


def test_regeneration_is_byte_identical_and_carries_the_digest(work, modules):
    for precision, mod in modules.items():
        again = generate(out_dir=str(work / f"again_{precision}"), dof=6, precision=precision)
        assert again.digest == mod.digest
        first, second = _all_text(mod.directory), _all_text(again.directory)
        assert first == second
        assert sorted(first) == sorted(Path(f).name for f in mod.files)
        for name, data in first.items():
            text = data.decode()
            assert mod.digest in text, f"{name} does not carry the description hash"
            assert not re.search(
                r"\b\d{4}-\d{2}-\d{2}\b|\b\d{1,2}:\d{2}:\d{2}\b|__DATE__|__TIME__", text
            ), f"{name} looks time-stamped"
    assert modules["double"].digest != modules["float"].digest


def test_config_header_status_codes_are_the_status_enum(modules):
    # one vocabulary: the C macros are rendered from msd_casadi.status.Status
    from msd_casadi.status import Status

    text = Path(modules["double"].directory, "msd_config.h").read_text()
    found = re.findall(r"^#define MSD_([A-Z_]+) \(?(-?\d+)\)?\s+/\*\*< (.*) \*/$", text, re.M)
    codes = {name: (int(code), doc) for name, code, doc in found if name in Status.__members__}
    assert codes == {m.name: (m.code, m.doc) for m in Status}


def test_template_renderer_substitutes_keeps_blocks_and_refuses_unknown_names():
    from msd_casadi.codegen._render import render_text

    text = (
        "@# a comment\nint @p@_x;\n@lines@\n@if a\nA\n@if not b\nnot b\n@end\n@else\nnot a\n@end\n"
    )
    assert (
        render_text(text, {"p": "msd", "lines": ""}, {"a": 1, "b": 0}) == "int msd_x;\nA\nnot b\n"
    )
    assert (
        render_text(text, {"p": "q", "lines": "x\ny"}, {"a": 0, "b": 1})
        == "int q_x;\nx\ny\nnot a\n"
    )
    for bad, err in [
        ("@nope@\n", KeyError),
        ("@if nope\n@end\n", KeyError),
        ("@if a\n", ValueError),
        ("@end\n", ValueError),
        ("a @ b\n", ValueError),
    ]:
        with pytest.raises(err):
            render_text(bad, {}, {"a": True}, "t")


def test_in_place_check_accepts_read_before_write_and_refuses_a_later_read(work, generated):
    import casadi as ca

    from msd_casadi.codegen._kernels import in_place, kernel_sources

    z = ca.SX.sym("z", 3)
    fns = {
        # each element read before its own write: one array may hold z and z_next
        "fwd": ca.Function(
            "fwd", [z], [ca.vertcat(z[0], z[0] + z[1], z[1] * z[2])], ["z"], ["z_next"]
        ),
        # z_next[0] = z[1] is written before z[0] is read: in place would read the new z[0]
        "swap": ca.Function("swap", [z], [ca.vertcat(z[1], z[0], z[2])], ["z"], ["z_next"]),
    }
    c = kernel_sources(fns, "msd", "double")
    assert in_place(c, "msd", "fwd", fns["fwd"], [("z", "z_next")])
    assert not in_place(c, "msd", "swap", fns["swap"], [("z", "z_next")])
    # the default 6-DOF module updates its chains and normal equations in place
    # (one bank each), the chain loop's blocks too; the row loop of the normal
    # equations carries partial sums and keeps two banks
    sizes = generated(work / "banks_default", dof=6).sizes
    assert (sizes["Z_BANKS"], sizes["A_BANKS"]) == (1, 1)
    # of the N_HIST = 3 integrand samples the chain update reads, the last one
    # is kept at level 1 only (the levels above follow from the chains,
    # implicit_newest): the ring holds the two before it, and the last one's
    # recomputed levels overwrite the oldest; without it the new integrand
    # overwrites the oldest of three
    assert (sizes["N_HIST"], sizes["N_RING"]) == (3, 2)
    sizes = generate(out_dir=work / "banks_explicit", dof=6, implicit_newest=False).sizes
    assert (sizes["N_HIST"], sizes["N_RING"]) == (3, 3)
    # interleaved outputs: the chain update stores f_next[j] with z_next[j], not
    # every z_next first (which keeps them all live: spills)
    for interleave, together in ((True, True), (False, False)):
        mod = generate(out_dir=work / f"mixed_{interleave}", dof=6, interleave_outputs=interleave)
        text = Path(mod.directory, "msd_kernels.c").read_text()
        body = text[text.index("void msd_kernel_advance(") :]
        body = body[: body.index("\n}\n")]
        # (the carriage loop's stores: res[1][0 + 3 * i]= in the first carriage's terms)
        f0, z1 = (re.search(rf"res\[{o}\]\[{j}[\] ]", body).start() for o, j in ((1, 0), (0, 1)))
        assert (f0 < z1) is together
    sizes = generate(
        out_dir=work / "banks_loops", dof=6, loop_chains=True, loop_accumulate=True
    ).sizes
    assert (sizes["Z_BANKS"], sizes["A_BANKS"]) == (1, 2)


def test_public_functions_have_numpydoc_sections_and_their_examples_run():
    import doctest
    import inspect

    import msd_casadi.codegen as cg
    from msd_casadi.codegen import _generate, _options

    for name in cg.__all__:
        obj = getattr(cg, name)
        if not inspect.isfunction(obj):
            continue
        doc = inspect.getdoc(obj) or ""
        if inspect.signature(obj).parameters:
            assert "Parameters\n----------" in doc, f"{name}: no Parameters section"
        assert "Returns\n-------" in doc, f"{name}: no Returns section"
    for mod in (_generate, _options):
        res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
        assert res.attempted > 0 and res.failed == 0, mod.__name__


def _defined_symbols(nm: str, lib: Path):
    out = run([nm, "--defined-only", lib]).stdout
    return re.findall(r"^[0-9a-fA-F]+ ([A-Za-z]) (\S+)$", out, re.M)


def test_prefix_names_every_symbol_and_modules_link_together(builds, work, modules):
    require_tools("gcc", "nm", packages="gcc binutils")
    abc = generate(out_dir=str(work / "mod_abc"), dof=6, prefix="abc")
    assert sorted(Path(f).name for f in abc.files) == [
        "CMakeLists.txt",
        "abc.mk",
        "abcConfig.cmake.in",
        "abc_config.h",
        "abc_controller.c",
        "abc_controller.h",
        "abc_controller_kernels.c",
        "abc_estimator.c",
        "abc_estimator.h",
        "abc_kernels.c",
        "abc_kernels.h",
    ]
    require_tools("cmake", packages="cmake")
    b = cmake_build(work / "build_abc", Path(abc.directory), cc="gcc")
    b.check("symbols")
    assert sorted(b.tests) == ["symbols"]  # the C test programs are written for msd_
    lib = b.dir / "module" / "libabc_module.a"
    syms = _defined_symbols("nm", lib)
    glob = [name for kind, name in syms if kind in "TDBRCGSVW"]
    assert glob and all(name.startswith("abc_") for name in glob), glob
    # no mutable globals: nothing in .data or .bss, global or file-local
    assert not [s for s in syms if s[0] in "DdBbCGgSs"], syms
    # two modules with different prefixes link into one program
    msd = host_build(builds, "gcc", "double")
    main = work / "two_modules.c"
    main.write_text(
        '#include "abc_estimator.h"\n#include "msd_estimator.h"\n'
        "int main(void)\n{\n    static abc_estimator_t a;\n    static msd_estimator_t m;\n"
        "    return abc_estimator_init(&a, 1e-4, 0.1) != ABC_OK\n"
        "        || msd_estimator_init(&m, 1e-4, 0.1) != MSD_OK;\n}\n"
    )
    exe = work / "two_modules"
    run(
        [
            "gcc",
            *STRICT_FLAGS,
            f"-I{abc.directory}",
            f"-I{modules['double'].directory}",
            main,
            lib,
            msd.dir / "module" / "libmsd_module.a",
            "-lm",
            "-o",
            exe,
        ]
    )
    run([exe])


def test_no_error_directive_in_any_generated_file(work, modules):
    # CasADi's generator writes '#error' for some plugins instead of failing
    folder = work / "variants"
    variants = [m.directory for m in modules.values()] + [
        generate(out_dir=str(folder / "abc"), dof=2, prefix="abc", precision="float").directory,
        generate(out_dir=str(folder / "trap"), dof=3, quadrature="trapezoid").directory,
        generate(out_dir=str(folder / "nu1"), dof=2, extra_integrations=1).directory,
        generate(out_dir=str(folder / "k4"), dof=4, solve_every=4).directory,
        generate(_topology(), str(folder / "topology"), precision="float").directory,
    ]
    for directory in variants:
        for f in Path(directory).iterdir():
            assert "#error" not in f.read_text(), f"{f} contains #error"
    # and every variant compiles with the strict flags
    require_tools("gcc", packages="gcc")
    for directory in variants:
        config = next(Path(directory).glob("*_config.h")).read_text()
        extra = FLOAT_WARNINGS if "typedef float" in config else []
        for src in sorted(Path(directory).glob("*.c")):
            run(
                [
                    "gcc",
                    *STRICT_FLAGS,
                    *extra,
                    "-O1",
                    "-c",
                    src,
                    "-o",
                    os.devnull,
                ]
            )


def _topology():
    """Three carriages, a triangle of springs, a known mass, a known damper
    and a known spring, forces on two carriages only."""
    return Topology(
        3,
        masses=[None, 2.0, None],
        inputs=[0, 2],
        elements=[
            Element("spring", GROUND, 0),
            Element("damper", GROUND, 0),
            Element("spring", 0, 1),
            Element("damper", 0, 1, value=0.3),
            Element("spring", 1, 2),
            Element("spring", 0, 2, value=400.0),
            Element("damper", 2, GROUND),
            Element("spring", 2, GROUND),
        ],
    ).build()


def test_trapezoid_module_compiles_and_replays(builds, work, bench_1s):
    mod = generate(out_dir=str(work / "mod_trapezoid"), dof=6, quadrature="trapezoid")
    assert "#error" not in Path(mod.directory, "msd_kernels.c").read_text()
    vec = work / "trapezoid.txt"
    r = bench_1s
    write_vectors(vec, r.t, r.y, r.u, window=0.25, quadrature="trapezoid")
    require_tools("cmake", "gcc", packages="cmake gcc")
    b = cmake_build(work / "build_trapezoid", Path(mod.directory), cc="gcc", vectors=(vec,))
    s = replay_summary(b.check("replay"))
    assert s["mismatches"] == 0 and s["compared"] > 9000 and s["max_rel_err"] <= 1e-12
    b.check("fuzz")


def test_non_chain_topology_compiles_and_replays(work):
    model = _topology()
    theta = np.array([1.0, 0.7, 1.5, 0.8, 900.0, 1100.0, 1300.0, 700.0])
    assert model.n_params == theta.size and model.n_inputs == 2
    t = np.arange(10001) * 1e-4
    rec = simulate(model, theta, t, lambda tt: multisine(tt, 2, seed=3), oversample=4)
    vec = work / "topology.txt"
    write_vectors(vec, rec.t, rec.y, rec.u, model=model, window=0.25)
    mod = generate(model, str(work / "mod_topology"))
    assert mod.sizes["N_DOF"] == 3 and mod.sizes["N_INPUTS"] == 2 and mod.sizes["N_PARAMS"] == 8
    require_tools("cmake", "gcc", packages="cmake gcc")
    b = cmake_build(work / "build_topology", Path(mod.directory), cc="gcc", vectors=(vec,))
    s = replay_summary(b.check("replay"))
    assert s["mismatches"] == 0 and s["compared"] > 9000 and s["max_rel_err"] <= 1e-12
    b.check("fuzz")


def test_one_dof_oscillator_compiles_and_replays(work):
    """``generate(dof=1)``: the textbook oscillator m1, c1, k1 (one spring)."""
    from msd_casadi import benchmark_record, random_chain_theta

    rec = benchmark_record(duration=0.5, n=1, theta=random_chain_theta(1, seed=1), oversample=1)
    vec = work / "dof1.txt"
    write_vectors(vec, rec.t, rec.y, rec.u, model=chain(1), window=0.25)
    mod = generate(out_dir=str(work / "mod_dof1"), dof=1)
    assert mod.sizes["N_DOF"] == 1 and mod.sizes["N_INPUTS"] == 1 and mod.sizes["N_PARAMS"] == 3
    require_tools("cmake", "gcc", packages="cmake gcc")
    b = cmake_build(work / "build_dof1", Path(mod.directory), cc="gcc", vectors=(vec,))
    s = replay_summary(b.check("replay"))
    assert s["mismatches"] == 0 and s["compared"] > 4000 and s["max_rel_err"] <= 1e-12
    b.check("fuzz")


# ------------------------------------------- (d) float on a long record


@pytest.fixture(scope="session")
def long_record(work):
    """60 s at 10 kHz of the 6-DOF benchmark chain (multisine forces), as the
    binary trace.c reads: per sample 6 positions then 6 forces, doubles."""
    t = np.arange(600001) * 1e-4
    rec = simulate(chain(6), BENCHMARK_THETA, t, lambda tt: multisine(tt, 6, seed=0), oversample=1)
    path = work / "long.bin"
    np.ascontiguousarray(np.hstack([rec.y, rec.u]), dtype=np.float64).tofile(path)
    return path


def _trace(build: Build, record: Path, residuals=None):
    out = run([build.dir / "trace", record, WINDOW_END_STEPS, 1e-4, 0.5]).stdout
    est = {}
    for line in out.splitlines():
        k, status, resid, *theta = line.split()
        if residuals is not None:
            residuals[int(k)] = float.fromhex(resid)
        if int(status) == 0 and theta:
            est[int(k)] = np.array([float.fromhex(v) for v in theta])
    return est


def test_residual_accessor_equals_python_at_window_ends(builds, long_record):
    # msd_estimator_residual: the fit residual of the last solve, here of each
    # 0.5 s window just closed; the double module equals the Python history
    from msd_casadi import AlgebraicEstimator

    b_d = host_build(builds, "gcc", "double")
    res_c = {}
    _trace(b_d, long_record, res_c)
    raw = np.fromfile(long_record, dtype=np.float64).reshape(-1, 12)[:50001]
    t = np.arange(raw.shape[0]) * 1e-4
    est = AlgebraicEstimator(window=0.5).fit(t, raw[:, :6], raw[:, 6:], record_every=1)
    ends = list(range(WINDOW_END_STEPS, 50001, WINDOW_END_STEPS))
    py = est.history_["residual"][ends]
    c = np.array([res_c[k] for k in ends])
    assert np.all(np.isfinite(py)) and np.all(py < 1e-6)  # exact data: round-off level
    np.testing.assert_allclose(c, py, rtol=1e-9, atol=0)


def test_float_module_within_documented_bound_of_double_on_60s(builds, long_record):
    b_f = host_build(builds, "gcc", "float")
    b_d = host_build(builds, "gcc", "double")
    flags = (b_f.dir / "module" / "CMakeFiles" / "msd_module.dir" / "flags.make").read_text()
    # the CMake project's flags are the package's (harness/flags.cmake)
    assert all(f in flags.split() for f in [*STRICT_FLAGS, *FLOAT_WARNINGS]), flags
    est_f, est_d = _trace(b_f, long_record), _trace(b_d, long_record)
    ends = list(range(WINDOW_END_STEPS, 600001, WINDOW_END_STEPS))  # 120 windows of 0.5 s
    assert all(k in est_f and k in est_d for k in ends)
    F = np.array([est_f[k] for k in ends])
    D = np.array([est_d[k] for k in ends])
    groups = {"masses": slice(0, 6), "dampers": slice(6, 12), "springs": slice(12, 19)}
    # Measured (gcc 12, x86-64, -std=c99), max over the 120 window ends, float
    # C vs double C, default estimator (filtered chains, exp modulation):
    # masses 1.04e-4, dampers 9.4e-4, springs 1.27e-4 (vs truth the same to
    # 2 digits: the double estimate is within 2e-5 of the truth).  Dampers
    # are the least excited parameters.  (The tau^2 default before it:
    # 1.28e-4 / 1.74e-3 / 1.11e-4; the plain estimator, pure integrators:
    # 3.6e-4 / 1.06e-2 / 3.9e-4.)
    # The bound is about 3x the measured figure: rounding of the window's
    # accumulation changes with the compiler's operation order (e.g. FMA
    # contraction on other hosts) by amounts of the same size, not by orders
    # of magnitude; a regression in the time normalisation or the windows
    # shows up as 10-1000x.
    bound = {"masses": 4e-4, "dampers": 6e-3, "springs": 4e-4}
    for name, s in groups.items():
        err_fd = float(np.max(np.abs(F[:, s] / D[:, s] - 1)))
        err_truth = float(np.max(np.abs(F[:, s] / BENCHMARK_THETA[s] - 1)))
        print(f"float vs double {name}: {err_fd:.3e} (vs truth {err_truth:.3e})")
        assert err_fd <= bound[name], f"{name}: float vs double {err_fd:.3e} > {bound[name]}"
        assert err_truth <= bound[name] + 1e-4
    # the double build itself: close to the truth on this record
    assert float(np.max(np.abs(D / BENCHMARK_THETA - 1))) < 1e-4


# ---------------------------------------------------- (e) firmware, QEMU


@pytest.fixture(scope="session")
def firmware(builds, vectors):
    """Cortex-M4F builds, both precisions, replaying the plain 1 s vectors
    (update + solve every sample: the steady-state instruction count)."""

    def get(precision):
        require_firmware_tools()
        opts = {}
        if precision == "float":  # issue 4: 6-DOF float in 16 KiB flash, 4 KiB RAM
            opts = {"MSD_FLASH_LIMIT": 16384, "MSD_RAM_LIMIT": 4096}
        return builds(
            f"fw_{precision}", precision, firmware=True, vectors=(vectors["plain"],), **opts
        )

    return get


def _instructions(out: str):
    m = re.search(r"instructions_per_update mean (\d+) max (\d+)", out)
    assert m, out
    return int(m.group(1)), int(m.group(2))


def test_firmware_double_matches_python_to_round_off(firmware):
    b = firmware("double")
    out = b.check("fw_replay")
    s = replay_summary(out)
    assert s["samples"] == 10001 and s["mismatches"] == 0
    # Measured 4.1e-15, not 0: the software double of the emulated M4F (libgcc
    # 12.2.1 under QEMU 7.2) rounds 1.0 - 0x1.f5383141ff42ep-33 one ulp low
    # (0x3fefffffffe0ac7c; x86-64 and exact rounding give ...7d; b - 1.0 is
    # right).  That subtraction first happens at sample 4060, in the Taylor
    # polynomial of e^(-l tau) of a force chain; 280 of 9760 estimates then
    # differ from Python's by a few ulps.  The inputs parse identically.
    assert s["max_rel_err"] <= 1e-12
    mean, most = _instructions(out)
    print(f"double on Cortex-M4F: instructions_per_update mean {mean} max {most}")
    # Measured: mean 167,921-167,922, max 171,480-171,520 (two builds; QEMU's
    # -icount is exact, the start-up's SysTick reads it to within 40
    # instructions).  Nearly all of it is libgcc's software double, so the
    # figure moves with the toolchain by a few percent; a change of the
    # arithmetic per sample (another chain per signal, a second solve, a loop
    # form chosen) moves it by far more than the +-10 % allowed here.
    assert 151_000 <= mean <= 185_000
    assert most <= 1.1 * mean  # no sample much dearer than the rest (one window)
    fig = report_figures(b.check("firmware_report"))
    print(f"double module: flash {fig['flash']} B, state {fig['state']} B, stack {fig['stack']} B")


def test_firmware_float_fits_and_matches_the_host_build(firmware, builds):
    b = firmware("float")
    flags = (b.dir / "module" / "CMakeFiles" / "msd_module.dir" / "flags.make").read_text().split()
    assert all(f in flags for f in [*M4F_FLAGS, *STRICT_FLAGS, *FLOAT_WARNINGS]), flags
    out = b.check("fw_replay")
    # The float firmware is built with FMA contraction (VFMA.F32) and the host
    # float build is not, so they round differently: they must agree with
    # Python's double estimates equally well, not to the bit.  (Without
    # -ffp-contract=fast the two are bit-identical.)  Measured on the 1 s
    # vectors (one window): status differences from Python 235 (firmware) vs
    # 236 (host) of 10001 samples.
    #
    # The largest relative difference over all samples, 20 (firmware) and 32
    # (host), says nothing about float: it is the estimate right after
    # readiness, whose rounding is amplified by 1/rcond (rcond ~3e-6 at the
    # default threshold 1e-6; the measured error times Python's rcond stays
    # within 5e-6..1.2e-3 while the error itself spans 5e-4..32).  Compared
    # instead: the estimates of well-conditioned solves (rcond >= 1e-2, from
    # sample ~1100 on): measured 1.92e-3 (firmware) and 2.38e-3 (host) over
    # 8213 samples.  What float justifies there: the normal equations sum
    # ~1e3-1e4 products per entry, rounding ~k eps_f (eps_f = 6e-8) relative,
    # amplified by up to 1/rcond = 100: ~1100 * 6e-8 * 100 = 6.6e-3 at the
    # first such sample.  The bound, 5e-3, is about 2x the measured figures;
    # a regression of the time scaling or the accumulation gives 10-1000x.
    host = host_build(builds, "gcc", "float")
    fw_s, host_s = replay_summary(out), replay_summary(host.output("replay_plain"))
    fw_w, host_w = well_conditioned(out), well_conditioned(host.output("replay_plain"))
    print(f"float firmware: {fw_s['line']}, {fw_w['line']}")
    print(f"float host:     {host_s['line']}, {host_w['line']}")
    assert fw_s["samples"] == host_s["samples"] == 10001
    assert abs(fw_s["mismatches"] - host_s["mismatches"]) <= 0.02 * host_s["mismatches"] + 2
    # issue 16: a first window is reported from rcond > RCOND_REPLACE_FLOOR (0.18 in
    # float; ready from the readiness floor 0.048 at sample ~2235, which is what the
    # window would leave when it closes), so the float module reports from sample
    # ~5200: measured 4,800 well-conditioned of 4,801 compared (4,882 status
    # differences from Python, which reports from sample 318), and the largest
    # difference over all of them is 5.5e-4 (firmware) / 5.6e-4 (host) (1.1e-3 /
    # 9.9e-4 from the readiness floor, 20 / 32 before the floors)
    assert min(fw_w["count"], host_w["count"]) >= 4500
    assert max(fw_s["max_rel_err"], host_s["max_rel_err"]) <= 5e-3
    assert abs(fw_w["count"] - host_w["count"]) <= 0.01 * host_w["count"]
    assert host_w["max_rel_err"] <= 5e-3 and fw_w["max_rel_err"] <= 5e-3
    assert fw_w["max_rel_err"] <= 1.5 * host_w["max_rel_err"]  # FMA: no worse than the host
    mean, most = _instructions(out)
    print(f"float on Cortex-M4F: instructions_per_update mean {mean} max {most}")
    # measured: mean 2760, max 2800 before issue 16 (default estimator; 3,303 without
    # FMA); now 2,942, max 3,960 (the 1 s window's end at the last sample): +83 for
    # the plausibility check of every new estimate, +40 for the 64-bit counters, and
    # the subnormal flush, which also replaced the finiteness check of the inputs (one
    # pass on the bit patterns: +59; the first version, compares on the values, +143);
    # issue 14 item 4: 2,765, max 3,840 (the chain update's outputs interleaved, no
    # spills: -187; the wrapper at -Os: +10); 2,819, max 3,840 with the carriage loop
    # (+79) and the compacted chains (-25); 2,866, max 3,880 with the normal equations'
    # channels and rows in loops over the carriages (+34, +78), the physical test as
    # loops (+27), the pivot figure's minimum as fmin (-61) and the wrapper's one bank
    # and byte flags (-31); 2,780, max 3,640 with the integrand at the last sample
    # recomputed from the chains (implicit_newest, +15), the carriage loops' invariants
    # read once before the loop (-48) and the input flush unrolled (-53).  3,000 is
    # item 4's budget.
    assert 2500 <= mean <= 3000
    fig = report_figures(b.check("firmware_report"))
    flash, state, stack = int(fig["flash"]), int(fig["state"]), int(fig["stack"])
    ctrl = int(fig["controller_flash"])
    print(
        f"float module: flash {flash} B, state {state} B + stack {stack} B = {state + stack} B "
        f"({fig['stack_path']}), controller {ctrl} B, calls {fig['calls']}"
    )
    assert fig["stack_method"] == "callgraph"
    # Issue 14 item 4 (measured 2026-12-17, arm-none-eabi-gcc 12.2.1): flash 8,030 B
    # (was 15,868, then 14,024, 9,948; the carriage loops of the chain update, the
    # start-up step and the normal equations, the rebuild's level loop: codegen/README.md
    # "Size"; the target, 8 KiB, is met), state 1,600 B (was 2,720: state updated in
    # place, 1,912; the inactive chain levels dropped, 1,720; one estimate buffer shared
    # with the window's first inputs and byte flags, -120; the integrand at the last
    # sample kept at level 1 only, 1,432 B: the target, 1.5 KiB, is met), stack 512 B
    # (was 600; the target, 0.5 KiB), controller 4,344 B (was 30,576; the target,
    # 8 KiB).  Then (branch h_c14): flash 8,120 B (+84 B for the unrolled
    # input flush).  The flash and state bounds are the targets (1 % and 7 % above the
    # measured figures): a regression, not a toolchain's noise, crosses them.
    assert flash <= 8 * 1024
    assert state <= 1_536
    assert stack <= 512
    assert ctrl <= 8 * 1024
    assert "__aeabi_d" not in fig["calls"]  # no software double in the float module


# ------------------------------------------- (f) large models: loop paths


def test_carriage_loop_does_the_unrolled_kernels_operations(work, bench_1s, generated):
    """At small n the chain update and the start-up step are one kernel that
    loops over the carriages (``loop_carriages``, issue 14 item 4), and the C's
    chains hold only their active levels (``compact_chains``).  The same
    operations as the unrolled kernels: the double C of the default and of
    the plain estimator (whose integral layout steps 3 chains from one
    carriage's to the next) replays Python bit for bit, with 0.2 s windows
    (a start-up rebuild at every window)."""
    from msd_casadi import InputError

    require_tools("cmake", "gcc", packages="cmake gcc")
    r = bench_1s
    for name, kw in (("default", {}), ("plain", {"settings": "plain"})):
        mod = generated(work / f"mod_car_{name}", dof=6, **kw)
        text = Path(mod.directory, "msd_kernels.c").read_text()
        assert text.count("one carriage at a time") == 2  # advance and start
        assert "for (i = 0; i < 6; ++i)" in text
        # and the normal equations' channels (carriage_rows), their interior rows
        # (loop_rows: carriages 2-5 of 6) and the rebuild's levels (loop_rebuild)
        assert "the regressor's channels carriage by carriage" in text
        assert "void msd_kernel_accumulate_rows(" not in text  # its body is in the loop's kernel
        assert "for (i = 1; i < 5; ++i)" in text and "one level at a time" in text
        vec = work / f"car_{name}.txt"
        write_vectors(vec, r.t, r.y, r.u, window=0.2, **kw)
        b = cmake_build(work / f"build_car_{name}", Path(mod.directory), cc="gcc", vectors=(vec,))
        s = replay_summary(b.check("replay"))
        assert s["mismatches"] == 0 and s["compared"] > 9000 and s["max_rel_err"] == 0
        b.check("fuzz")
    # the default: 60 of the 72 chain levels active (force and plain position
    # chains use 3 of their 4), carriage by carriage
    assert generated(work / "mod_car_sizes", dof=6).sizes["N_Z"] == 60
    unrolled = generate(out_dir=str(work / "mod_car_off"), dof=6, loop_carriages=False)
    assert unrolled.sizes["N_Z"] == 72
    text = Path(unrolled.directory, "msd_kernels.c").read_text()
    assert "one carriage at a time" not in text and "msd_kernel_advance(" in text
    assert "carriage by carriage" not in text  # carriage_rows needs the carriage loop
    with pytest.raises(InputError, match="carriage_rows"):
        generate(out_dir=str(work / "mod_car_bad"), dof=6, loop_carriages=False, carriage_rows=True)
    with pytest.raises(InputError, match="loop_rows"):
        generate(out_dir=str(work / "mod_car_bad"), dof=6, carriage_rows=False, loop_rows=True)
    # two carriages: no interior row to loop over
    with pytest.raises(InputError, match="loop_rows"):
        generate(out_dir=str(work / "mod_car_bad"), dof=2, loop_rows=True)
    two = generate(out_dir=str(work / "mod_car_two"), dof=2)
    assert "carriage by carriage" in Path(two.directory, "msd_kernels.c").read_text()
    with pytest.raises(InputError, match="compact_chains"):
        generate(
            out_dir=str(work / "mod_car_bad"), dof=6, loop_accumulate=True, compact_chains=True
        )


def test_large_chain_loop_paths_replay_python_bit_for_bit(work, generated):
    """Above 12 carriages the chain update and the solve run as loops over small
    kernels (automatic); ``loop_accumulate=True`` also loops the normal
    equations over row kernels (automatic above 48 carriages).  The loops do
    the unrolled kernels' operations, so the double C replays Python bit for
    bit."""
    from msd_casadi import benchmark_record, random_chain_theta

    n = 24
    small = Path(generated(work / "mod_loop6", dof=6).directory, "msd_kernels.c")
    assert "msd_kernel_advance(" in small.read_text()  # the carriage loop (test above)
    assert "advance_block" not in small.read_text() and "acc_row" not in small.read_text()
    rec = benchmark_record(duration=0.3, n=n, theta=random_chain_theta(n, seed=n), oversample=1)
    vec = work / "chain24.txt"
    write_vectors(vec, rec.t, rec.y, rec.u, model=chain(n), window=0.1)
    auto = generate(out_dir=str(work / "mod_loop24"), dof=n)
    rows = generate(out_dir=str(work / "mod_rows24"), dof=n, loop_accumulate=True, chain_block=5)
    text = Path(auto.directory, "msd_kernels.c").read_text()
    assert "msd_kernel_advance_block(" in text and "msd_kernel_advance(" not in text
    # 72 chains (x, e^(-l tau) x and the force of each carriage): 4 blocks of 16 + 8
    assert "msd_kernel_advance_rem(" in text
    assert "msd_kernel_solve_F1(" in text and "msd_kernel_solve(" not in text
    assert "msd_kernel_accumulate(" in text  # unrolled up to 48 positions
    text = Path(rows.directory, "msd_kernels.c").read_text()
    assert "msd_kernel_advance_rem(" in text  # 72 = 14 * 5 + 2
    assert "msd_kernel_acc_row1(" in text and "msd_kernel_accumulate(" not in text
    small_text = small.read_text()
    assert "msd_kernel_solve(" in small_text and "solve_F" not in small_text
    # the row loop is the default above 48 positions
    big = generate(out_dir=str(work / "mod_loop49"), dof=49, controller=False)
    text = Path(big.directory, "msd_kernels.c").read_text()
    assert "msd_kernel_acc_row1(" in text and "msd_kernel_accumulate(" not in text
    assert "msd_kernel_solve_F1(" in text
    # the loop is checked bit for bit at generation; rows must form few runs
    from msd_casadi.codegen import RowAccumulate
    from msd_casadi.identification import regressors_for

    reg = regressors_for(chain(n), "plain")
    ra = RowAccumulate(reg)
    assert ra.ok and [r[1:] for r in ra.runs] == [[0, 1], [1, n - 2], [n - 1, 1]]
    assert not RowAccumulate(reg, max_runs=2).ok
    blocked = RowAccumulate(reg, rows_per_call=8)  # 22 interior rows: 8 + 8 + 6
    assert blocked.ok and [r[1:] for r in blocked.runs] == [[0, 1], [1, 2], [17, 1], [23, 1]]
    from msd_casadi.codegen import BlockSolve

    bs = BlockSolve(reg)
    assert bs.ok and bs.q == 18 and len(bs.trace["F"]["runs"]) == 3
    require_tools("cmake", "gcc", packages="cmake gcc")
    for mod in (auto, rows):
        b = cmake_build(
            work / f"build_{Path(mod.directory).name}",
            Path(mod.directory),
            cc="gcc",
            vectors=(vec,),
        )
        s = replay_summary(b.check("replay"))
        print(Path(mod.directory).name, s["line"])
        assert s["mismatches"] == 0 and s["compared"] > 2000
        assert s["max_rel_err"] <= 1e-12  # measured: 0 (bit-identical)
        b.check("fuzz")
