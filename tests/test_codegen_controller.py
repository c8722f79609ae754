"""The GPI controller as generated C against its CasADi Functions.

The vectors come from msd_casadi.control's Functions driven by the
independent Python reference (msd_casadi.plant.Reference); the C side
evaluates its reference with the generated segment kernel.  Double must
agree to round-off (it is bit for bit today).

A missing compiler skips, or fails when ``CI`` is set (``tests/_tools.py``).
"""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _tools import require, require_tools

import msd_casadi as msd
from msd_casadi.codegen import (
    STRICT_FLAGS,
    compile_host,
    generate,
    harness_dir,
    host_compiler,
    reference_segment_function,
    write_controller_vectors,
)
from msd_casadi.control import gpi_gains
from msd_casadi.plant import Reference, psi

REPLAY = harness_dir() / "controller_replay.c"


@pytest.fixture(scope="module")
def vectors(tmp_path_factory):
    require(host_compiler() is not None, "no C compiler found", "gcc")
    tmp = tmp_path_factory.mktemp("ctrl")
    gains = gpi_gains(zeta=0.8, omega_n=60.0, real_pole=60.0, n=6)
    ref = Reference(np.zeros(6), [[(0.01, 0.05, 1e-3), (0.06, 0.09, -5e-4)]] * 6)
    rec = msd.benchmark_record(duration=0.1)
    path = tmp / "ctrl_vectors.txt"
    U = write_controller_vectors(
        path,
        msd.chain(6),
        gains.k,
        1.2 * msd.BENCHMARK_THETA,
        ref,
        rec.t,
        rec.y,
        theta_new=msd.BENCHMARK_THETA,
        k_switch=400,
    )
    assert np.all(np.isfinite(U)) and np.abs(U).max() > 1.0  # a real force record
    return tmp, path


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_controller_c_matches_functions(vectors, cc, generated):
    require_tools(cc, packages=cc)
    tmp, path = vectors
    mod = generated(tmp / f"mod_{cc}", dof=6)
    exe = compile_host(mod, [REPLAY], tmp / f"replay_{cc}", cc=shutil.which(cc))
    out = subprocess.run([str(exe), str(path), "1e-12"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "max_rel_err" in out.stdout


def test_controller_float_module_has_no_double_arithmetic(vectors, generated):
    tmp, path = vectors
    mod = generated(tmp / "mod_f", dof=6, precision="float")
    src = [s for s in mod.sources if "controller" in s]
    assert len(src) == 2
    cc = host_compiler()
    subprocess.run(
        [cc, *STRICT_FLAGS, "-Wdouble-promotion", "-O2", "-I", mod.directory, "-c", *src],
        check=True,
        cwd=tmp,
        capture_output=True,
    )
    exe = compile_host(mod, [REPLAY], tmp / "replay_f")
    # float against the double Functions: measured 5.4e-3 of |u| + 1 N on this
    # 0.1 s record.  The velocity reconstruction subtracts growing integrals of
    # the force and the positions, which single precision resolves only so
    # far (codegen/README.md); 1e-2 bounds it with a factor 2 of margin.
    out = subprocess.run([str(exe), str(path), "1e-2"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_reference_kernel_is_the_python_polynomial():
    # Horner (kernel) and numpy's polyval sum the same coefficients in a
    # different order: they agree to round-off of the terms, whose size is
    # the sum of |coefficients| of each derivative (~7e3, 4e4, 2e5).
    from msd_casadi.plant import PSI

    f = reference_segment_function()
    d, T = 2e-3, 0.5
    coef = [PSI, np.polynomial.polynomial.polyder(PSI), np.polynomial.polynomial.polyder(PSI, 2)]
    for s in np.linspace(-0.2, 1.2, 29):
        got = [float(v) for v in f(0.3 + T * s, 0.3, 0.3 + T, d)]
        for order in range(3):
            want = d * float(psi(s, order)) / T**order
            scale = d * np.abs(coef[order]).sum() / T**order
            assert abs(got[order] - want) <= 1e-14 * scale, (s, order)


def test_controller_not_generated_for_non_flat_models(tmp_path):
    topo = msd.Topology(
        2, elements=[msd.Element("spring", msd.GROUND, 0), msd.Element("spring", 0, 1)], inputs=[0]
    )
    mod = generate(topo.build(), out_dir=str(tmp_path / "m"))
    assert not any("controller" in Path(f).name for f in mod.files)
    with pytest.raises(msd.InputError, match="no controller"):
        generate(topo.build(), out_dir=str(tmp_path / "m2"), controller=True)
