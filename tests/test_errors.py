"""Every error a user can cause is an InputError with a one-line message that
names the problem; NotReadyError is the one named subclass (no estimate)."""

import ast
import pathlib
import pickle

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi import InputError, NotReadyError
from msd_casadi.analysis import OutputErrorModel, sensitivity_table, unmodelled_spring
from msd_casadi.cli import EXIT_NOT_READY, main
from msd_casadi.io import write_csv, write_json
from msd_casadi.plots import plot_estimates, plot_sensitivity
from msd_casadi.status import Reason, Status

PACKAGE = pathlib.Path(msd.__file__).parent

#: Bad calls and the text their one-line message must contain.
BAD_CALLS = {
    "theta not numbers": (lambda: msd.chain(2).check_theta(["a"] * 7), "theta must be numbers"),
    "chain of 'x' carriages": (lambda: msd.chain("x"), "integer number of carriages"),
    "topology n not a number": (lambda: msd.Topology("2").build(), "integer n >= 1"),
    "topology mass not a number": (
        lambda: msd.Topology(2, masses=[1.0, "a"]).build(),
        r"masses\[1\] must be a number",
    ),
    "topology B not numbers": (lambda: msd.Topology(2, B="ab").build(), "B must be numbers"),
    "element value not a number": (
        lambda: msd.Element("spring", 0, 1, value="a"),
        "has the value 'a', not a finite number",
    ),
    "singular mass matrix (frequencies)": (
        lambda: msd.chain(1).natural_frequencies([0.0, 1.0, 1.0]),
        "M.theta. is singular .condition number",
    ),
    "simulate t not numbers": (
        lambda: msd.simulate(msd.chain(1), [1, 1, 1], ["a", "b"], np.zeros((2, 1))),
        "t must be numbers",
    ),
    "simulate u not numbers": (
        lambda: msd.simulate(msd.chain(1), [1, 1, 1], [0.0, 0.1], "ab"),
        "u must be numbers",
    ),
    "simulate x0 not numbers": (
        lambda: msd.simulate(msd.chain(1), [1, 1, 1], [0.0, 0.1], np.zeros(2), x0="ab"),
        "x0 must be numbers",
    ),
    "simulate negative noise": (
        lambda: msd.simulate(msd.chain(1), [1, 1, 1], [0.0, 0.1], np.zeros(2), noise_y=-1e-5),
        "noise_y must be a standard deviation >= 0, got -1e-05",
    ),
    "u(t) of the wrong size": (
        lambda: msd.simulate(
            msd.chain(1), [1, 1, 1], [0.0, 0.1], lambda t: np.zeros(4), oversample=2
        ),
        r"u\(t\) returned 4 values for 3 times: expected \(3, 1\)",
    ),
    "foh shapes": (
        lambda: msd.foh_discretize(np.eye(2), np.ones(2), 0.1),
        r"A \(nx, nx\) and B \(nx, nu\), got shapes \(2, 2\) and \(2,\)",
    ),
    "multisine channels": (lambda: msd.multisine([0.0, 0.1], -1), "n_channels >= 1, got -1"),
    "reference initial not numbers": (
        lambda: msd.Reference(["a"], [[]]),
        "initial reference positions must be numbers",
    ),
    "reference segment not numbers": (
        lambda: msd.Reference([0.0], [[(0.0, "b", 1.0)]]),
        "channel 1: segment",
    ),
    "reference times not numbers": (
        lambda: msd.Reference([0.0], [[]]).evaluate("ab"),
        "t must be numbers",
    ),
    "status code": (lambda: Status.from_code(7), "no status has the C code 7; the codes are 0"),
    "poles not numbers": (lambda: msd.hurwitz_gains("ab", 2, 1), "poles must be numbers"),
    "gains for -1 channels": (
        lambda: msd.flat_gains(zeta=1.0, omega_n=1.0, n=-1),
        "n .channels. must be an integer >= 1, got -1",
    ),
    "zeta not a number": (
        lambda: msd.gpi_gains(zeta="a", omega_n=1.0, real_pole=1.0, n=1),
        "zeta must be positive",
    ),
    "switch tolerance not a number": (
        lambda: msd.SwitchSettings(tol="a"),
        "SwitchSettings.tol must be positive, got 'a'",
    ),
    "crlb noise not a number": (
        lambda: msd.crlb(msd.chain(1), [1, 1, 1], [0.0, 0.1], np.zeros(2), np.zeros(2), "a"),
        "noise_y must be a standard deviation >= 0, got 'a'",
    ),
    "output-error model t not numbers": (
        lambda: OutputErrorModel(msd.chain(1), ["a", "b"], np.zeros(2)),
        "t must be numbers",
    ),
    "output-error model x0 size": (
        lambda: OutputErrorModel(msd.chain(1), [0.0, 0.1], np.zeros(2)).outputs([1, 1, 1], [0.0]),
        "x0 has 1 entries, expected 2",
    ),
    "Monte Carlo errors without truth": (
        lambda: msd.MonteCarloResult(["m1"], None, np.zeros((2, 1)), None, 0.0, 1, 0).errors,
        "no true parameters",
    ),
    "experiment theta not numbers": (
        lambda: msd.Experiment(theta=["a"] * 19).true_theta(),
        "theta must be numbers",
    ),
    "sensitivity table of an unknown setting": (
        lambda: sensitivity_table(msd.Experiment(), "foo", [1]),
        "vary='foo' is not a field of the Experiment or an estimator setting .dof, window",
    ),
    "unmodelled spring not numbers": (
        lambda: unmodelled_spring(msd.Experiment(window=0.01), ["a"]),
        "k_extra must be numbers",
    ),
    "plot of an unknown parameter": (
        lambda: plot_sensitivity(["m1", "k1"], [1.0, 2.0], np.ones(2), param="z"),
        "param 'z' is not a parameter .m1, k1.",
    ),
    "plot of an unfitted estimator": (
        lambda: plot_estimates(msd.AlgebraicEstimator()),
        "needs a fitted estimator",
    ),
    "write into a missing directory": (
        lambda: write_csv("/nonexistent/dir/x.csv", [0.0], [[0.0]], [[0.0]]),
        "cannot write /nonexistent/dir/x.csv: No such file",
    ),
    "write a record of mismatched shapes": (
        lambda: write_csv("/nonexistent/x.csv", [0.0, 1.0], [[0.0]], [[0.0]]),
        r"got shapes \(2,\), \(1, 1\), \(1, 1\)",
    ),
    "write JSON into a missing directory": (
        lambda: write_json("/nonexistent/dir/x.json", {}),
        "cannot write /nonexistent/dir/x.json",
    ),
}


@pytest.mark.parametrize("case", list(BAD_CALLS))
def test_bad_input_is_an_input_error_naming_the_problem(case):
    call, message = BAD_CALLS[case]
    with pytest.raises(InputError, match=message) as info:
        call()
    text = str(info.value)
    assert "\n" not in text and 10 < len(text) < 300, text
    assert type(info.value) is InputError  # not a NotReadyError


def test_closed_loop_arguments_are_input_errors():
    model = msd.chain(1)
    theta = [1.0, 1.0, 200.0]
    ref = msd.Reference([0.0], [[]])
    g = msd.gpi_gains(zeta=1.0, omega_n=10.0, real_pole=10.0, n=1)
    for kw, message in [
        (dict(duration="a"), "duration must be positive, got 'a'"),
        (dict(x0="ab"), "x0 must be numbers"),
        (dict(excitation="ab"), "excitation must be numbers"),
        (dict(noise_u=-1.0), "noise_u must be a standard deviation >= 0, got -1.0"),
        (dict(dt="a"), "dt must be a positive number of seconds, got 'a'"),
        (
            dict(adaptive=True, estimator_options=dict(windw=0.1)),
            "estimator_options: windw not an option of AlgebraicEstimator",
        ),
    ]:
        args = dict(duration=0.01)
        args.update(kw)
        duration = args.pop("duration")
        with pytest.raises(InputError, match=message):
            msd.simulate_closed_loop(model, theta, ref, g, duration, **args)


def test_unidentifiable_experiment_names_the_unknowns():
    """No force and no initial motion: the parameters have zero information
    (the initial state still has: it sets the motion); free decay only: the
    decay fixes c1 / m1 and k1 / m1, not the scale, so the Fisher matrix is
    singular."""
    t = np.arange(200) * 1e-3
    u = np.zeros((t.size, 1))
    with pytest.raises(InputError, match=r"singular: m1, c1, k1 \(3 of 5 unknowns\) have no"):
        msd.crlb(msd.chain(1), [1.0, 1.0, 200.0], t, u, np.zeros(2), noise_y=1e-5)
    with pytest.raises(
        InputError,
        match=r"singular to working precision \(smallest eigenvalue .*is not identifiable from",
    ):
        msd.crlb(msd.chain(1), [1.0, 1.0, 200.0], t, u, [1e-3, 0.0], noise_y=1e-5)


# -- NotReadyError ------------------------------------------------------------------------
def still_record(n=1, samples=400, dt=1e-4):
    t = np.arange(samples) * dt
    return t, np.zeros((t.size, n)), np.zeros((t.size, n))


def test_not_ready_error_is_raised_where_no_estimate_exists():
    t, y, u = still_record()
    reg = msd.Experiment(record=(t, y, u), window=0.03, dt=1e-4).regressors()
    with pytest.raises(NotReadyError, match=r"not finite \(rcond .*\(not_ready: ") as info:
        msd.window_sensitivity(reg, t, y, u)
    err = info.value
    assert isinstance(err, InputError) and isinstance(err, ValueError)
    assert err.reason == Reason.INSUFFICIENT_EXCITATION.value
    assert str(err).endswith("(not_ready: insufficient_excitation)")
    assert "\n" not in str(err)
    # through predict() as well, and whole through a worker process's pickle
    with pytest.raises(NotReadyError):
        msd.predict(msd.Experiment(record=(t, y, u), window=0.03, dt=1e-4, noise_y=1e-5))
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is NotReadyError and str(back) == str(err) and back.reason == err.reason


def test_not_ready_error_default_reason_is_a_reason_code():
    err = NotReadyError("no estimate")
    assert err.reason in {r.value for r in Reason}
    assert str(err) == f"no estimate (not_ready: {err.reason})"


def test_cli_not_ready_exits_3_with_the_reason_code(tmp_path, capsys):
    t, y, u = still_record()
    path = tmp_path / "still.csv"
    write_csv(path, t, y, u)
    rc = main(
        ["sensitivity", str(path), "--noise-y", "1e-5", "--runs", "0", "--out", str(tmp_path)]
    )
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_NOT_READY
    assert len(err.splitlines()) == 1 and err.endswith("(not_ready: insufficient_excitation)")
    assert not (tmp_path / "sensitivity.json").exists()


# -- no bare ValueError / RuntimeError left ---------------------------------------------------
#: Subpackages and modules converted to InputError.  identification/ and codegen/
#: are being rewritten by others and join this list once converted.
CONVERTED = ["model", "plant", "control", "analysis", "io.py", "plots.py", "demo.py", "cli.py"]
CONVERTED += ["status.py", "errors.py", "toolchain.py"]


def bare_raises(path):
    """``raise ValueError(...)`` / ``raise RuntimeError(...)`` in a file, as
    ``file:line`` strings (a RuntimeError kept for an internal bug must say so
    with a comment containing "bug" on its line or the line above)."""
    lines = path.read_text().splitlines()
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Raise) and node.exc is not None:
            exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            name = exc.id if isinstance(exc, ast.Name) else getattr(exc, "attr", "")
            if name == "RuntimeError" and "bug" in " ".join(lines[node.lineno - 2 : node.lineno]):
                continue
            if name in ("ValueError", "RuntimeError"):
                found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}")
    return found


def test_no_bare_value_or_runtime_error_in_converted_modules():
    files = []
    for entry in CONVERTED:
        p = PACKAGE / entry
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    assert files and all(f.exists() for f in files)
    found = [loc for f in files for loc in bare_raises(f)]
    assert not found, "raise InputError (or a named subclass) instead at: " + ", ".join(found)
