"""Sensitivity tables: how the predicted bias and std change with the sample
time, window, estimator settings, ADC step or an unmodelled element."""

from __future__ import annotations

import time
from dataclasses import fields, replace

import numpy as np

from ..errors import InputError, as_floats
from ..model import GROUND, Element, Topology
from ..plant import benchmark_record, multisine, simulate
from ._experiment import Experiment
from ._groups import group_max
from ._montecarlo import monte_carlo
from ._sensitivity import predict, window_estimate_function, window_sensitivity

__all__ = [
    "sensitivity_table",
    "format_sensitivity_table",
    "quantization_table",
    "unmodelled_spring",
]


def sensitivity_table(experiment: Experiment, vary: str, values) -> list[dict]:
    """Predicted bias and std of the estimate as one setting of an
    experiment varies.

    ``vary`` is a field of :class:`Experiment` (``"dt"``, ``"window"``,
    ``"nu"``, ``"quantization"``, ``"noise_y"``...); one Jacobian per value.
    Returns rows ``{"value", "rel_bias": {m, c, k}, "rel_std": {m, c, k},
    "seconds"}`` (max over each kind of parameter).
    """
    settings = [f.name for f in fields(Experiment)]
    if vary not in settings:
        raise InputError(
            f"vary={vary!r} is not a setting of the Experiment ({', '.join(settings)})"
        )
    rows = []
    cache = {}
    for v in values:
        exp = replace(experiment, **{vary: v}).check()
        key = (exp.dt, exp.window, exp.nu, exp.quadrature, exp.seed, exp.dof)
        t0 = time.perf_counter()
        pred = predict(exp, cache.get(key))
        cache[key] = pred.sensitivity
        rows.append(
            dict(
                value=v,
                rel_bias=group_max(pred.names, pred.rel_bias),
                rel_std=group_max(pred.names, pred.rel_std),
                seconds=time.perf_counter() - t0,
            )
        )
    return rows


def format_sensitivity_table(rows, label: str) -> str:
    """Markdown table of :func:`sensitivity_table` (or of the other tables)."""
    keys = [k for k in ("m", "c", "k") if k in rows[0]["rel_bias"]]
    groups = [c for c in ("rel_bias", "rel_std", "mc_std", "mc_rms", "first_order") if c in rows[0]]
    title = {
        "rel_bias": "bias",
        "rel_std": "std",
        "mc_std": "MC std",
        "mc_rms": "MC rms",
        "first_order": "1st-order bias",
    }
    cols = [f"{title[c]} {k}" for c in groups for k in keys]
    if "residual" in rows[0]:
        cols.append("fit residual")
    lines = [f"| {label} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for r in rows:
        vals = [r[c][k] for c in groups for k in keys]
        if "residual" in r:
            vals.append(r["residual"])
        lines.append(f"| {r['value']:g} | " + " | ".join(f"{v:.2e}" for v in vals) + " |")
    return "\n".join(lines)


def quantization_table(
    experiment: Experiment, steps, runs: int = 50, seed: int = 0, n_workers: int | None = None
) -> list[dict]:
    """ADC quantisation of the positions: predicted std with the white-noise
    model (variance q^2 / 12) against a Monte Carlo of actual quantisation
    (random grid offset per run and channel, plus the experiment's own
    noise).  Rows as :func:`sensitivity_table` plus ``mc_std`` and ``mc_rms``
    (relative, max per kind) and ``ratio`` (MC std / predicted, per
    parameter)."""

    rows = []
    sens = None
    for q in steps:
        exp = replace(experiment, quantization=float(q)).check()
        pred = predict(exp, sens)
        sens = pred.sensitivity
        mc = monte_carlo(exp, runs=runs, seed=seed, n_workers=n_workers, progress=False)
        rows.append(
            dict(
                value=q,
                rel_bias=group_max(pred.names, pred.rel_bias),
                rel_std=group_max(pred.names, pred.rel_std),
                mc_std=group_max(pred.names, mc.std / np.abs(pred.reference)),
                mc_rms=group_max(pred.names, mc.rel_rms),
                ratio=mc.std / pred.std,
            )
        )
    return rows


def unmodelled_spring(experiment: Experiment, k_extra, between=(1, 3)) -> list[dict]:
    """Bias from an unmodelled spring: the true plant is the chain plus a
    spring of stiffness ``k_extra`` (N/m) between carriages ``between``
    (0-based; default carriages 2 and 4), the estimate uses the chain model.

    For every value: ``rel_bias`` (actual, from the simulated record, max per
    kind), ``first_order`` (the Jacobian applied to the change of the
    positions, ``Jy dy``, plus the noise-free bias) and ``residual`` (the
    estimator's relative fit residual, its model-error indicator).
    Benchmark experiments only.
    """

    k_extra = as_floats(k_extra, "k_extra").reshape(-1)
    exp = experiment.check()
    if exp.record is not None:
        raise InputError("unmodelled_spring simulates the benchmark: no record may be given")
    n = int(exp.dof)
    a, b = between
    if not (0 <= a < n and 0 <= b < n and a != b):
        raise InputError(f"between={between!r}: two different carriages in 0..{n - 1}")
    truth = exp.true_theta()
    t, y0, u = exp.clean_record()
    reg = exp.regressors()
    sens = window_sensitivity(reg, t, y0, u, T=exp.window)
    x0 = benchmark_record(duration=2 * exp.dt, dt=exp.dt, seed=exp.seed, n=n, theta=truth).x0
    fn = window_estimate_function(reg, t.size)
    rows = []
    names = sens.names
    for k in k_extra:
        elements = [Element("damper", i, GROUND, name=f"c{i + 1}") for i in range(n)]
        elements += [
            Element("spring", i - 1 if i >= 1 else GROUND, i if i < n else GROUND, name=f"k{i + 1}")
            for i in range(n + 1)
        ]
        elements.append(Element("spring", a, b, value=float(k)))
        plant = Topology(n, elements=elements).build()
        rec = simulate(
            plant, truth, t, lambda tt: multisine(tt, n, seed=exp.seed), x0=x0, oversample=8
        )
        th, _, resid = fn(rec.x.T, u.T, exp.dt / exp.window, exp.window)
        th = np.array(th).ravel()
        fo = sens.theta + sens.first_order(dy=rec.x - y0)
        rows.append(
            dict(
                value=float(k),
                rel_bias=group_max(names, th / truth - 1),
                first_order=group_max(names, fo / truth - 1),
                residual=float(resid),
                theta=th,
                theta_first_order=fo,
            )
        )
    return rows
