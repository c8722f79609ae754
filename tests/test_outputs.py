"""Nothing overwritten, nothing half-written: every output path of every
subcommand is checked before anything is computed, and a failed write leaves
neither a partial file nor a temporary one (issue 16, item 1)."""

from __future__ import annotations

import json
import math
import os

import pytest

from msd_casadi import InputError
from msd_casadi.cli import EXIT_BAD_INPUT, main
from msd_casadi.io import check_outputs, write_csv, write_json


@pytest.fixture
def record(tmp_path):
    """A 2-DOF record and its parameter file, written by the CLI itself."""
    data = tmp_path / "data.csv"
    assert main(["simulate", "--dof", "2", "--duration", "0.05", "--out", str(data)]) == 0
    return data, tmp_path / "data.params.json"


def _snapshot(folder):
    return {
        p: (folder / p).read_bytes() for p in sorted(os.listdir(folder)) if (folder / p).is_file()
    }


def _refused(capsys, argv, needle):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_BAD_INPUT, err
    assert len(err) == 1 and needle in err[0], err
    assert "Traceback" not in err[0]


@pytest.mark.parametrize(
    "case, needle",
    [
        ("out_is_data", "it is the input file"),
        ("out_is_truth", "it is the input file"),
        ("plot_is_data", "it is the input file"),
        ("out_is_directory", "it is a directory"),
        ("plot_unknown_format", "unknown format 'xyz'"),
        ("out_equals_plot", "given for two outputs"),
        ("out_in_missing_directory", "does not exist"),
    ],
)
def test_identify_refuses_bad_outputs_before_computing(
    record, tmp_path, capsys, monkeypatch, case, needle
):
    data, truth = record
    argv = {
        "out_is_data": ["--out", str(data)],
        "out_is_truth": ["--truth", str(truth), "--out", str(truth)],
        "plot_is_data": ["--plot", str(data)],
        "out_is_directory": ["--out", str(tmp_path)],
        "plot_unknown_format": ["--plot", str(tmp_path / "fig.xyz")],
        "out_equals_plot": ["--out", str(tmp_path / "r.png"), "--plot", str(tmp_path / "r.png")],
        "out_in_missing_directory": ["--out", str(tmp_path / "no" / "r.json")],
    }[case]
    # the estimator must not even run: the paths are checked first
    import msd_casadi.identification as ident

    def boom(*a, **k):
        raise AssertionError("fit ran before the outputs were checked")

    monkeypatch.setattr(ident.AlgebraicEstimator, "fit", boom)
    before = _snapshot(tmp_path)
    _refused(capsys, ["identify", str(data), *argv], needle)
    assert _snapshot(tmp_path) == before  # nothing written, nothing replaced, no temp file


def test_identify_refuses_a_directory_as_data(tmp_path, capsys):
    _refused(capsys, ["identify", str(tmp_path)], "is a directory, not a record file")


@pytest.mark.parametrize("command", ["codegen", "demo", "sensitivity", "simulate"])
def test_folder_outputs_refuse_an_existing_file(tmp_path, capsys, command):
    target = tmp_path / "existing.txt"
    target.write_text("a user's file\n")
    argv = {
        "codegen": ["codegen", "--dof", "2", "--out", str(target)],
        "demo": ["demo", "--out", str(target)],
        "sensitivity": [
            "sensitivity",
            "--dof",
            "2",
            "--noise-y",
            "1e-5",
            "--runs",
            "0",
            "--out",
            str(target),
        ],
        "simulate": ["simulate", "--dof", "2", "--out", str(tmp_path)],
    }[command]
    needle = "it is a directory" if command == "simulate" else "it is a file, a directory is needed"
    _refused(capsys, argv, needle)
    assert target.read_text() == "a user's file\n"
    assert sorted(os.listdir(tmp_path)) == ["existing.txt"]


def test_sensitivity_refuses_to_write_over_its_input(record, capsys):
    data, _ = record
    folder = data.parent
    (folder / "sensitivity.json").write_text("{}")
    # the data file itself named as one of the outputs
    _refused(
        capsys,
        [
            "sensitivity",
            str(folder / "sensitivity.json"),
            "--noise-y",
            "1e-5",
            "--runs",
            "0",
            "--out",
            str(folder),
        ],
        "it is the input file",
    )
    assert (folder / "sensitivity.json").read_text() == "{}"


def test_failed_writes_leave_no_file_and_no_temporary(tmp_path):
    out = tmp_path / "r.json"
    with pytest.raises(ValueError):  # JSON has no NaN
        write_json(out, {"x": math.nan})
    assert os.listdir(tmp_path) == []
    write_json(out, {"x": 1.0})
    with pytest.raises(ValueError):  # the old result survives a failed rewrite
        write_json(out, {"x": math.nan})
    assert json.loads(out.read_text()) == {"x": 1.0} and os.listdir(tmp_path) == ["r.json"]
    with pytest.raises(InputError, match="must be"):
        write_csv(tmp_path / "d.csv", [0.0, 1.0], [[1.0]], [[1.0], [2.0]])
    assert os.listdir(tmp_path) == ["r.json"]
    # written files get the usual permissions, not the 0600 of a temporary file
    mask = os.umask(0)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask


def test_check_outputs_accepts_good_paths(tmp_path):
    data = tmp_path / "d.csv"
    data.write_text("t\n")
    check_outputs(
        files=[tmp_path / "r.json", tmp_path / "f.png", None],
        folders=[tmp_path / "new", tmp_path],
        inputs=[data, None],
        figures=[tmp_path / "f.png"],
    )
    with pytest.raises(InputError, match="input file"):  # the same file by another path
        check_outputs(files=[tmp_path / "." / "d.csv"], inputs=[data])
