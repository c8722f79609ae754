"""Accuracy assertions for users' tests: one line in a pytest."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..identification import settings_from
from ..model import Model
from ._experiment import Experiment
from ._montecarlo import monte_carlo
from ._sensitivity import predict

__all__ = ["assert_accuracy"]


def assert_accuracy(
    model_or_dof=6,
    *,
    window: float = 0.5,
    dt: float = 1e-4,
    noise_y: float = 0.0,
    noise_u: float = 0.0,
    rel_std: dict | None = None,
    rel_bias: dict | None = None,
    settings=None,
    quantization: float = 0.0,
    theta=None,
    record=None,
    seed: int = 0,
    runs: int = 0,
    mc_seed: int = 0,
    n_workers: int | None = None,
    **overrides,
):
    """Assert that a configuration meets an accuracy spec; one line in a pytest.

    Parameters
    ----------
    model_or_dof : int or Model
        Carriages of the benchmark chain (int), or the model to estimate with
        (then give ``record`` and ``theta``).
    window : float, default 0.5
        Estimation window, s.
    dt : float, default 1e-4
        Sample time, s.
    noise_y, noise_u : float, default 0
        Standard deviations of the white noise on the positions (m) and the
        forces (N).
    settings : EstimatorSettings or str, optional
        The estimator's settings or a preset name (default: the default
        preset).
    quantization : float, default 0
        ADC step of the positions, m.
    seed : int, default 0
        Seed of the benchmark's excitation and initial state.
    rel_std : dict
        Required relative standard deviation per parameter: keys are
        parameter names (``"k4"``) or first letters (``"m"``, ``"c"``,
        ``"k"``: every parameter of that kind); a name beats a letter.
    rel_bias : dict, optional
        Required relative bias of the noise-free estimate, same keys.
    record : tuple (t, y, u), optional
        Noise-free record of your own experiment (default: the benchmark).
    theta : array_like, optional
        True parameters of ``record`` (needed for ``rel_bias``).
    runs : int, default 0
        If > 0, also run that many Monte Carlo realisations and require the
        *measured* relative RMS error (bias included) to meet ``rel_std``.
    mc_seed : int, default 0
        Seed of the Monte Carlo (:func:`monte_carlo`).
    n_workers : int, optional
        Processes of the Monte Carlo (default: every core).
    **overrides
        Single fields of the estimator settings (``extra_integrations=2``...).

    Returns
    -------
    Prediction
        (and, with ``runs``, its ``monte_carlo`` attribute holds the
        :class:`~msd_casadi.analysis.MonteCarloResult`).

    Raises
    ------
    AssertionError
        With a table of every parameter: required, predicted (and measured)
        figures, and which fail.

    Examples
    --------
    On the 6-DOF benchmark, ``assert_accuracy(6, window=0.5, noise_y=1e-5,
    rel_std={"m": 2e-3, "c": 3e-2, "k": 2e-3})`` passes.  A 2-carriage chain
    over 0.2 s (a faster example) meets 1 % on the masses, not 0.1 %:

    >>> import msd_casadi as msd
    >>> pred = msd.assert_accuracy(2, window=0.2, noise_y=1e-5, rel_std={"m": 1e-2})
    >>> msd.assert_accuracy(2, window=0.2, noise_y=1e-5, rel_std={"m": 1e-3})
    Traceback (most recent call last):
    ...
    AssertionError: accuracy spec not met for m1 (window 0.2 s, dt 0.0001 s, ...
    """
    if not rel_std and not rel_bias:
        raise InputError(
            "give rel_std and/or rel_bias: e.g. rel_std={'m': 2e-3, 'c': 3e-2, 'k': 2e-3}"
        )
    kw = dict(window=window, dt=dt, noise_y=noise_y, noise_u=noise_u, quantization=quantization)
    kw.update(seed=seed, theta=theta, record=record, settings=settings_from(settings, **overrides))
    if isinstance(model_or_dof, Model):
        if record is None:
            raise InputError("with a Model, give record=(t, y, u) of its noise-free experiment")
        kw["model"] = model_or_dof
    else:
        kw["dof"] = model_or_dof
    exp = Experiment(**kw)
    exp.check()
    pred = predict(exp)
    names = pred.names
    req_std = _spec(rel_std, names, "rel_std")
    req_bias = _spec(rel_bias, names, "rel_bias")
    if req_bias is not None and pred.truth is None:
        raise InputError("rel_bias needs the true parameters: pass theta=")
    mc = None
    if runs:
        mc = monte_carlo(exp, runs=runs, seed=mc_seed, n_workers=n_workers, progress=False)
        pred.monte_carlo = mc
    lines, fails = _table(pred, mc, req_std, req_bias)
    if fails:
        raise AssertionError(
            f"accuracy spec not met for {', '.join(fails)} (window {exp.window:g} s, dt {exp.dt:g} s, "
            f"noise_y {exp.noise_y:g} m, noise_u {exp.noise_u:g} N, {exp.settings.describe()}; "
            "relative figures)\n" + "\n".join(lines)
        )
    return pred


def _table(pred, mc, req_std, req_bias):
    """The lines of the accuracy table (required, predicted, measured per
    parameter) and the names of the parameters that fail."""
    fails = []
    head = f"{'parameter':<10}{'req. std':>10}{'pred. std':>11}"
    if mc is not None:
        head += f"{'MC rms':>10}"
    if req_bias is not None:
        head += f"{'req. bias':>11}{'bias':>10}"
    lines = [head + "  result", "-" * (len(head) + 8)]
    for j, nm in enumerate(pred.names):
        ok = True
        line = f"{nm:<10}"
        line += f"{_fmt(None if req_std is None else req_std[j]):>10}{pred.rel_std[j]:>11.2e}"
        if req_std is not None and np.isfinite(req_std[j]):
            ok &= bool(pred.rel_std[j] <= req_std[j])
        if mc is not None:
            line += f"{mc.rel_rms[j]:>10.2e}"
            if req_std is not None and np.isfinite(req_std[j]):
                ok &= bool(mc.rel_rms[j] <= req_std[j])
        if req_bias is not None:
            line += f"{_fmt(req_bias[j]):>11}{abs(pred.rel_bias[j]):>10.2e}"
            if np.isfinite(req_bias[j]):
                ok &= bool(abs(pred.rel_bias[j]) <= req_bias[j])
        lines.append(line + ("  ok" if ok else "  FAIL"))
        if not ok:
            fails.append(nm)
    return lines, fails


def _spec(spec, names, label):
    if spec is None:
        return None
    if not isinstance(spec, dict):
        raise InputError(f"{label} must be a dict like {{'m': 2e-3, 'k4': 1e-3}}, got {spec!r}")
    known = set(names) | {nm[0] for nm in names}
    for key, v in spec.items():
        if key not in known:
            raise InputError(
                f"{label} key {key!r} is neither a parameter name nor a kind "
                f"({', '.join(sorted({nm[0] for nm in names}))})"
            )
        if not (np.isscalar(v) and np.isfinite(v) and v > 0):
            raise InputError(f"{label}[{key!r}] must be a positive number, got {v!r}")
    return np.array([spec.get(nm, spec.get(nm[0], np.inf)) for nm in names], dtype=float)


def _fmt(v):
    return "-" if v is None or not np.isfinite(v) else f"{v:.2e}"
