import json
import subprocess
import sys

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi.cli import EXIT_BAD_INPUT, EXIT_NOT_READY, main
from msd_casadi.errors import InputError
from msd_casadi.io import read_record, write_csv


@pytest.fixture(scope="module")
def sim_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "data.csv"
    assert (
        main(["simulate", "--dof", "3", "--out", str(path), "--duration", "0.5", "--seed", "2"])
        == 0
    )
    return path


def test_simulate_writes_csv_and_params(sim_csv):
    header = sim_csv.read_text().splitlines()[0]
    assert header == "t,y1,y2,y3,u1,u2,u3"
    params = json.loads(sim_csv.with_suffix(".params.json").read_text())
    assert len(params["parameters"]["m"]) == 3 and len(params["parameters"]["k"]) == 4
    t, y, u = read_record(sim_csv)
    assert t.size == 5001 and y.shape == (5001, 3)


def test_identify_recovers_parameters_and_writes_json(sim_csv, tmp_path, capsys):
    out = tmp_path / "result.json"
    rc = main(
        [
            "identify",
            str(sim_csv),
            "--out",
            str(out),
            "--truth",
            str(sim_csv.with_suffix(".params.json")),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "m1 [kg]" in text and "k4 [N/m]" in text and "rel. error" in text
    res = json.loads(out.read_text())
    truth = json.loads(sim_csv.with_suffix(".params.json").read_text())["parameters"]
    assert res["status"] == "ok" and res["t_ready"] < 0.1 and res["condition"] > 1
    for key in "mck":  # noise-free: measured at most 3.4e-8 (c3); 8.9x
        np.testing.assert_allclose(res["parameters"][key], truth[key], rtol=3e-7)


def test_identify_reads_npz_and_windows(tmp_path, sim_csv):
    t, y, u = read_record(sim_csv)
    npz = tmp_path / "data.npz"
    np.savez(npz, t=t, y=y, u=u)
    out = tmp_path / "r.json"
    assert (
        main(
            [
                "identify",
                str(npz),
                "--window",
                "0.25",
                "--extra-integrations",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    res = json.loads(out.read_text())
    assert len(res["windows"]) == 2 and all(w["ready"] for w in res["windows"])


def _bad(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _good_rows(n=20, dt=1e-3, cols=4):
    return "\n".join(",".join([f"{k * dt!r}"] + ["0.5"] * cols) for k in range(n))


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("cols.csv", "t,y1,y2,u1,u2\n" + _good_rows(cols=3), "4 columns, the header has 5"),
        ("names.csv", "t,x1,u1\n" + _good_rows(cols=2), "unexpected column 'x1'"),
        ("order.csv", "t,u1,y1\n" + _good_rows(cols=2), "in order"),
        ("time.csv", "time,y1,u1\n" + _good_rows(cols=2), "first column must be 't'"),
        ("nan.csv", "t,y1,u1\n" + _good_rows(cols=2).replace("0.5", "nan", 1), "contains NaN"),
        ("short.csv", "t,y1,u1\n" + _good_rows(n=5, cols=2), "too few samples"),
        ("text.csv", "t,y1,u1\n" + _good_rows(cols=2).replace("0.5", "abc", 1), "non-numeric"),
        ("mismatch.csv", "t,y1,y2,u1\n" + _good_rows(cols=3), "2 position columns but 1 force"),
        (
            "jitter.csv",
            "t,y1,u1\n"
            + "\n".join(f"{k * 1e-3 + (2e-5 if k == 7 else 0)!r},0,0" for k in range(20)),
            "not uniformly sampled.*tolerance",
        ),
        (
            "back.csv",
            "t,y1,u1\n" + "\n".join(f"{(k if k != 7 else 5) * 1e-3!r},0,0" for k in range(20)),
            "not strictly increasing",
        ),
    ],
)
def test_identify_bad_input_one_line_no_output(tmp_path, capsys, name, text, message):
    import re

    path = _bad(tmp_path, name, text)
    out = tmp_path / "out.json"
    rc = main(["identify", str(path), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_BAD_INPUT
    assert len(err.splitlines()) == 1 and re.search(message, err), err
    assert not out.exists()


def test_identify_missing_and_unreadable_files(tmp_path, capsys):
    assert main(["identify", str(tmp_path / "nope.csv")]) == EXIT_BAD_INPUT
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert main(["identify", str(bad)]) == EXIT_BAD_INPUT
    assert "cannot read" in capsys.readouterr().err


def test_identify_not_exciting_has_own_exit_code(tmp_path, capsys):
    t = np.arange(2000) * 1e-4
    path = tmp_path / "still.csv"
    write_csv(path, t, np.zeros((t.size, 2)), np.zeros((t.size, 2)))
    out = tmp_path / "out.json"
    rc = main(["identify", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    # all zero: no force is the first thing the record lacks (no_input)
    assert rc == EXIT_NOT_READY and "not_ready (no_input)" in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_bad_options_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--dof", "0", "--out", str(tmp_path / "x.csv")])
    assert exc.value.code == EXIT_BAD_INPUT
    with pytest.raises(SystemExit) as exc:
        main(["identify", "x.csv", "--window", "-1"])
    assert exc.value.code == EXIT_BAD_INPUT


def test_console_script_runs_demo(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "msd_casadi.cli", "demo", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "max relative error" in proc.stdout and "adaptive-like" in proc.stdout
    for name in ("estimates.png", "positions.png", "tracking_errors.png", "forces.png"):
        assert (tmp_path / name).stat().st_size > 10_000, name
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "ok"
    trk = summary["tracking"]
    assert trk["within_limit"] and trk["ratio_to_true"]["adaptive"] <= 1.2
    assert trk["ratio_to_true"]["nominal"] > 2.0
    assert summary["identification"]["max_relative_error"]["m"] < 0.01
    assert summary["total_runtime_s"] < 60


def test_codegen_command_writes_module(tmp_path, capsys):
    out = tmp_path / "mod"
    assert (
        main(
            ["codegen", "--dof", "3", "--out", str(out), "--precision", "float", "--prefix", "vib"]
        )
        == 0
    )
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "CMakeLists.txt",
        "vib.mk",
        "vibConfig.cmake.in",
        "vib_config.h",
        "vib_controller.c",
        "vib_controller.h",
        "vib_controller_kernels.c",
        "vib_estimator.c",
        "vib_estimator.h",
        "vib_kernels.c",
        "vib_kernels.h",
    ]
    config = (out / "vib_config.h").read_text()
    assert "typedef float vib_real;" in config and "#define VIB_N_PARAMS 10" in config
    assert "m1, m2, m3, c1, c2, c3, k1, k2, k3, k4" in config


def test_codegen_command_rejects_bad_prefix(tmp_path, capsys):
    assert (
        main(["codegen", "--dof", "3", "--out", str(tmp_path / "m"), "--prefix", "9x"])
        == EXIT_BAD_INPUT
    )
    assert "prefix" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_identify_estimator_options_select_the_plain_estimator(sim_csv, tmp_path, capsys):
    # --extra-integrations 0 --filter-rate 0 --weight-power 0 is the "plain" preset; the default differs
    t, y, u = read_record(sim_csv)
    noisy = tmp_path / "noisy.npz"
    np.savez(noisy, t=t, y=y + 1e-5 * np.random.default_rng(3).standard_normal(y.shape), u=u)
    outs = {}
    for name, opts in (
        ("plain", ["--extra-integrations", "0", "--filter-rate", "0", "--weight-power", "0"]),
        ("default", []),
    ):
        out = tmp_path / f"{name}.json"
        assert main(["identify", str(noisy), "--out", str(out), *opts]) == 0
        outs[name] = json.loads(out.read_text())["parameters"]
        printed = capsys.readouterr().out
        assert ("pure integrators" in printed) == (name == "plain")
    with np.load(noisy) as d:
        ref = msd.AlgebraicEstimator(settings="plain").fit(d["t"], d["y"], d["u"]).theta_
    got = np.concatenate([outs["plain"][k] for k in "mck"])
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    assert not np.allclose(np.concatenate([outs["default"][k] for k in "mck"]), ref, rtol=1e-9)


def test_estimator_options_refuse_negative_values(tmp_path, capsys):
    for opt in ("--filter-rate", "--weight-power"):
        with pytest.raises(SystemExit) as exc:
            main(["identify", "x.csv", opt, "-1"])
        assert exc.value.code == EXIT_BAD_INPUT
    # and the API names the problem
    with pytest.raises(InputError, match="filter_rate"):
        msd.AlgebraicEstimator(filter_rate=-1.0)
    with pytest.raises(InputError, match="weight_power"):
        msd.AlgebraicEstimator(weight_power=float("nan"))


def test_codegen_command_writes_the_estimator_settings(tmp_path, capsys):
    out = tmp_path / "mod"
    assert (
        main(
            [
                "codegen",
                "--dof",
                "2",
                "--out",
                str(out),
                "--extra-integrations",
                "2",
                "--filter-rate",
                "50",
                "--weight-power",
                "3",
            ]
        )
        == 0
    )
    config = (out / "msd_config.h").read_text()
    assert "#define MSD_EXTRA_INTEGRATIONS 2" in config
    assert "#define MSD_FILTER_RATE 50.0" in config and "#define MSD_WEIGHT_POWER 3.0" in config
    # modulated layout (the default with filters): chains of x (nu + 2 levels)
    # and of e^(-l tau) x (nu + 3), stored with nu + 3 levels
    assert "#define MSD_N_LEVELS 5" in config and '#define MSD_MODULATION "exp"' in config
    out2 = tmp_path / "mod_tau2"
    assert main(["codegen", "--dof", "2", "--out", str(out2), "--modulation", "tau2"]) == 0
    config = (out2 / "msd_config.h").read_text()
    # the filtered tau^2 layout: one chain of nu + 4 levels per position
    assert "#define MSD_N_LEVELS 5" in config and '#define MSD_MODULATION "tau2"' in config
    assert (
        main(
            [
                "codegen",
                "--dof",
                "2",
                "--out",
                str(out2),
                "--modulation",
                "exp",
                "--filter-rate",
                "0",
            ]
        )
        == 2
    )
    assert "filter_rate > 0" in capsys.readouterr().err


def test_one_dof_record_is_identified_as_the_textbook_oscillator(tmp_path, capsys):
    """simulate --dof 1 then identify: m1, c1, k1 with one spring, ok."""
    data = tmp_path / "x.csv"
    assert main(["simulate", "--dof", "1", "--out", str(data)]) == 0
    assert data.read_text().splitlines()[0] == "t,y1,u1"
    truth = json.loads((tmp_path / "x.params.json").read_text())
    assert truth["names"] == ["m1", "c1", "k1"]  # the textbook oscillator: one spring
    assert [len(truth["parameters"][key]) for key in "mck"] == [1, 1, 1]
    out, params = tmp_path / "r.json", tmp_path / "x.params.json"
    assert main(["identify", str(data), "--out", str(out), "--truth", str(params)]) == 0
    text = capsys.readouterr().out
    assert "1-DOF chain" in text and "k1 [N/m]" in text and "k2" not in text
    res = json.loads(out.read_text())
    assert res["status"] == "ok" and res["names"] == ["m1", "c1", "k1"]
    err = {key: abs(res["parameters"][key][0] / truth["parameters"][key][0] - 1) for key in "mck"}
    # noise-free: measured 4.3e-9 (m1), 1.0e-8 (c1), 3.7e-9 (k1)
    assert max(err.values()) < 1e-7, err
