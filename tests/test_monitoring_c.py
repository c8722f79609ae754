"""The change detector in the generated C against Python's ChangeDetector.

Both evaluate the same CasADi Functions (Welford's update of the baseline,
the T^2 statistic), so in double the C reproduces Python bit for bit: every
window's statistic, every event's time, elements and sizes.  In float the
parameters themselves are resolved to ~6e-8 relative (0.06 N/m on a spring
of 1000 N/m, a third of its window-to-window spread), so float is held to the
same events, not the same statistics.
"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from _tools import require_tools

import msd_casadi as msd
from msd_casadi.codegen import compile_host, generate, generate_monitor, harness_dir
from msd_casadi.errors import InputError
from msd_casadi.monitoring import ChangeDetector, DetectorSettings, monitor
from msd_casadi.plant import Change

pytestmark = pytest.mark.slow

SETTINGS = DetectorSettings(baseline=20, longest=4)  # shorter sequences, the same logic
WINDOW = 0.5


@pytest.fixture(scope="module")
def replay(tmp_path_factory, generated):
    """replay(precision, windows) -> the C's lines for window records."""
    require_tools("gcc", packages="gcc")
    work = tmp_path_factory.mktemp("monitor_c")
    exes = {}

    def run(precision, windows):
        if precision not in exes:
            mod = generated(work / precision, dof=6, precision=precision)
            _, mon_c = generate_monitor(mod, WINDOW, SETTINGS)
            flags = ["-Wdouble-promotion"] if precision == "float" else []
            sources = [mon_c, harness_dir() / "monitor_replay.c"]
            exes[precision] = compile_host(mod, sources, work / f"mon_{precision}", flags=flags)
        path = work / "windows.bin"
        np.ascontiguousarray(windows, dtype="<f8").tofile(path)
        p = subprocess.run([str(exes[precision]), str(path)], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        return p.stdout.splitlines()

    return run


def _windows():
    """Window records [t_start, t_end, usable, theta]: real 6-DOF windows with a
    5 % loss of k3, then synthetic ones around them with two more changes,
    unusable windows and a NaN."""
    rec = msd.benchmark_record(
        duration=16.0, noise_y=1e-5, oversample=1, changes=[Change("k3", -0.05, at=13.2)]
    )
    res = monitor(rec.t, rec.y, rec.u, window=WINDOW)
    rows = [
        [w["t_start"], w["t_end"], float(w["used"]), *w["parameters"].values()] for w in res.windows
    ]
    theta = np.array(rows[-1][3:])
    rng = np.random.default_rng(4)
    t = rows[-1][1]
    for k in range(80):
        th = theta * (1 + 2e-4 * rng.standard_normal(theta.size))
        if k >= 40:
            th[7] *= 1.1  # c2 +10 % from the 40th synthetic window
        if k >= 64:
            th[:3] *= 0.998  # three masses -0.2 % (averaged runs see it first)
        usable = 0.0 if k in (5, 50) else 1.0
        if k == 30:
            th[2] = np.nan
        rows.append([t, t + WINDOW, usable, *th])
        t += WINDOW
    return np.array(rows)


def _python(windows):
    det = ChangeDetector([f"p{i}" for i in range(19)], window=WINDOW, settings=SETTINGS)
    out = []
    for t0, t1, usable, *theta in windows:
        learning = not det.ready
        ev = det.step(t0, t1, np.array(theta), usable=bool(usable))
        status = 1 if ev else (2 if learning else 0)
        out.append((status, det.statistic2, ev))
    return out


def _parse(line):
    parts = line.split()
    status, stat2 = int(parts[0]), float.fromhex(parts[1])
    ev = None
    if len(parts) > 2:
        ev = dict(
            t_detect=float.fromhex(parts[3]),
            t_change=float.fromhex(parts[4]),
            changed=[int(c) for c in parts[5]],
            size=[float.fromhex(v) for v in parts[6:]],
        )
    return status, stat2, ev


def test_double_c_detector_is_python_bit_for_bit(replay):
    windows = _windows()
    py = _python(windows)
    c = [_parse(line) for line in replay("double", windows)]
    assert len(c) == len(py) == windows.shape[0]
    events = 0
    for (cs, c2, cev), (ps, p2, pev) in zip(c, py):
        assert cs == ps
        assert c2 == (-1.0 if p2 is None else p2)  # bit for bit (hex)
        assert (cev is None) == (pev is None)
        if pev is not None:
            events += 1
            assert cev["t_detect"] == pev.t_detect and cev["t_change"] == pev.t_change
            names = [f"p{i}" for i, flag in enumerate(cev["changed"]) if flag]
            assert names == list(pev.parameters)
            for i, flag in enumerate(cev["changed"]):
                assert cev["size"][i] == (pev.parameters[f"p{i}"] if flag else 0.0)
    # the k3 loss (p14), c2 (p7) and the masses: three events
    found = [sorted(ev.parameters) for _, _, ev in py if ev]
    assert events == 3 and found[0] == ["p14"] and found[1] == ["p7"], found


def test_float_c_detector_finds_the_same_events(replay):
    windows = _windows()
    py = [(i, ev) for i, (_, _, ev) in enumerate(_python(windows)) if ev]
    c = [(i, ev) for i, (_, _, ev) in enumerate(map(_parse, replay("float", windows))) if ev]
    assert [i for i, _ in c] == [i for i, _ in py]
    for (_, cev), (_, pev) in zip(c, py):
        names = [f"p{i}" for i, flag in enumerate(cev["changed"]) if flag]
        assert names == list(pev.parameters)
        assert cev["t_change"] == pytest.approx(pev.t_change, abs=1e-6 + 0.05 * WINDOW)
        for i, flag in enumerate(cev["changed"]):
            if flag:  # the size of a 5-10 % change, to a few float steps of theta
                assert cev["size"][i] == pytest.approx(pev.parameters[f"p{i}"], abs=1e-4)


def test_generate_monitor_refuses_bad_input(tmp_path):
    mod = generate(dof=2, out_dir=str(tmp_path / "m"))
    with pytest.raises(InputError, match="window"):
        generate_monitor(mod, window=0.0)
    with pytest.raises(InputError, match="GeneratedModule"):
        generate_monitor(str(tmp_path / "m"), window=0.5)
    (tmp_path / "m" / "msd_monitor.c").write_text("/* the user's own file */\n")
    with pytest.raises(InputError):
        generate_monitor(mod, window=0.5)
    assert (tmp_path / "m" / "msd_monitor.c").read_text() == "/* the user's own file */\n"
