"""Section h of ``make bench``: how far to trust the estimate (issue 5).

On the 6-DOF benchmark, one 0.5 s window at h = 1e-4 s, with the default
estimator:

* predicted std (``msd_casadi.predict``, CasADi Jacobians of the window
  estimate) against the Monte Carlo std of 200 runs, at sigma = 1e-5 and
  1e-4 m (target: every parameter within +-20 %), and the Monte Carlo bias at
  1e-4 m (second order in sigma, not predicted);
* the Cramer-Rao bound of the output-error experiment (``msd_casadi.analysis.crlb``)
  and the efficiency of the real-time estimate (CRLB std / Monte Carlo std);
* wall time of 1e4 Monte Carlo runs on all local cores (target: < 5 min).

Called by run.py; every figure lands in the same table.
"""

from __future__ import annotations

import time

import numpy as np

GROUPS = {"m": slice(0, 6), "c": slice(6, 12), "k": slice(12, 19)}


def _groups(values, fmt="{:.2f}"):
    return " / ".join(fmt.format(float(np.max(values[s]))) for s in GROUPS.values())


def sensitivity_figures(tab, results, quick, log=print):
    import msd_casadi as msd
    from msd_casadi.analysis import Experiment, crlb, monte_carlo, predict

    res = results.setdefault("sensitivity", {})
    runs = 20 if quick else 200
    base = Experiment(window=0.5, dt=1e-4, noise_y=1e-5)
    sens = predict(base).sensitivity  # the Jacobians, shared by both noise levels
    t, x, u = base.clean_record()
    truth = base.true_theta()
    for sig in (1e-5, 1e-4):
        exp = Experiment(window=0.5, dt=1e-4, noise_y=sig)
        pred = predict(exp, sens)
        t0 = time.perf_counter()
        mc = monte_carlo(exp, runs=runs, seed=11, progress=False)
        wall = time.perf_counter() - t0
        ratio = mc.std / pred.std
        lo, hi = float(ratio.min()), float(ratio.max())
        bias = (mc.mean - truth) / mc.std  # in units of the std
        res[f"sigma_{sig:g}"] = dict(
            ratio=ratio.tolist(),
            bias_in_std=bias.tolist(),
            pred_rel_std=pred.rel_std.tolist(),
            mc_rel_std=mc.rel_std.tolist(),
            seconds=wall,
        )
        tab.add(
            "h",
            f"MC std / predicted std, every parameter, T = 0.5 s, sigma = {sig:g} m ({runs} runs)",
            f"{lo:.2f} .. {hi:.2f}",
            "0.8 .. 1.2",
            None if quick else (0.8 <= lo and hi <= 1.2),
        )
        tab.add(
            "h",
            f"predicted relative std, max over m / c / k, sigma = {sig:g} m",
            _groups(pred.rel_std, "{:.1e}"),
        )
        tab.add(
            "h",
            f"Monte Carlo mean - truth in Monte Carlo std, max |.| over m / c / k, "
            f"sigma = {sig:g} m",
            _groups(np.abs(bias)),
        )
        if sig == 1e-5:
            cr = crlb(msd.chain(6), truth, t, u, base_x0(base), noise_y=sig)
            eff = cr["std"] / mc.std
            res["crlb_rel_std"] = cr["rel_std"].tolist()
            tab.add(
                "h",
                "CRLB relative std (output error, x0 nuisance), max over m / c / k, "
                "T = 0.5 s, sigma = 1e-5 m",
                _groups(cr["rel_std"], "{:.1e}"),
            )
            tab.add(
                "h",
                "efficiency of the real-time estimate, CRLB std / MC std, min over m / c / k",
                " / ".join(f"{float(np.min(eff[s])):.2f}" for s in GROUPS.values()),
            )
        log(f"sensitivity sigma = {sig:g} done ({wall:.0f} s for {runs} runs)")

    n_big = 1000 if quick else 10000
    t0 = time.perf_counter()
    big = monte_carlo(base, runs=n_big, seed=5, progress=False)
    wall = time.perf_counter() - t0
    res["big_runs"] = dict(runs=n_big, seconds=wall, workers=big.n_workers, failed=big.failed)
    tab.add(
        "h",
        f"{n_big} Monte Carlo runs, 6-DOF, T = 0.5 s, h = 1e-4 s, {big.n_workers} local workers",
        f"{wall:.0f} s ({big.failed} failed)",
        "< 300 s" if not quick else "",
        (wall < 300 and big.failed == 0) if not quick else None,
    )


def base_x0(exp):
    """Initial state of the benchmark record of an Experiment (its seed)."""
    import msd_casadi as msd

    rec = msd.benchmark_record(duration=exp.window_steps() * exp.dt, dt=exp.dt, seed=exp.seed)
    return rec.x0
