"""Calibration of the ``mismatch`` verdict (issue 16, item 2).

False alarms: matched models on noisy records (four cases, 50 seeds each by
default) must give ``ok``; the share that does not is the false-alarm rate
(target <= 1 %).  Detection: an outlier sample, Rayleigh damping identified as
a chain of dampers to ground, and a cubic spring with a 5 % share of its
force, simulated here with scipy (an independent simulator), must be
flagged.

    python benchmarks/verdict_study.py [--seeds 50] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline
from scipy.signal import lsim

import msd_casadi as msd
from msd_casadi.plant import benchmark_theta, random_chain_theta

#: Matched cases: label -> (record keywords, estimator window).
MATCHED = {
    "6-DOF, 1 s, sigma_y 1e-5 m, 0.5 s windows": (dict(duration=1.0, noise_y=1e-5), 0.5),
    "6-DOF, 1 s, sigma_y 1e-4 m, sigma_u 1e-3 N, 0.2 s windows": (
        dict(duration=1.0, noise_y=1e-4, noise_u=1e-3),
        0.2,
    ),
    "3-DOF random chain, 2 s, sigma_y 1e-5 m, whole record": (
        dict(duration=2.0, noise_y=1e-5, n=3),
        None,
    ),
    "6-DOF, 2 s, sigma_y 3e-5 m, sigma_u 1e-2 N, 1 s windows": (
        dict(duration=2.0, noise_y=3e-5, noise_u=1e-2),
        1.0,
    ),
}

SIGMA = 1e-5  # position noise of the mismatch cases, m


def matched_record(kw, seed):
    kw = dict(kw)
    n = kw.pop("n", 6)
    theta = None if n == 6 else random_chain_theta(n, seed=seed)
    return msd.benchmark_record(seed=seed, n=n, theta=theta, **kw)


def verdict(t, y, u, window):
    est = msd.AlgebraicEstimator(window=window).fit(t, y, u)
    return est.verdict_


def _chain_matrices(n=6):
    model = msd.chain(n)
    M, C, K = (np.asarray(a, dtype=float) for a in model.matrices(benchmark_theta(n)))
    return M, C, K


def rayleigh_record(seed, duration=1.0, zeta=0.02):
    """The benchmark's masses and springs with C = alpha M + beta K (zeta at
    the lowest and highest modes), simulated by scipy.signal.lsim."""
    base = msd.benchmark_record(duration=duration, seed=seed)
    M, _, K = _chain_matrices()
    w = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.solve(M, K)).real))
    w1, w2 = w[0], w[-1]
    beta = 2 * zeta / (w1 + w2)
    alpha = beta * w1 * w2
    C = alpha * M + beta * K
    n = M.shape[0]
    Mi = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Mi @ K, -Mi @ C]])
    B = np.vstack([np.zeros((n, n)), Mi])
    Cs = np.hstack([np.eye(n), np.zeros((n, n))])
    _, yy, _ = lsim((A, B, Cs, np.zeros((n, n))), base.u, base.t, X0=base.x0)
    rng = np.random.default_rng(1000 + seed)
    return base.t, yy + SIGMA * rng.standard_normal(yy.shape), base.u


def cubic_record(seed, duration=1.0, share=0.05, spring=2):
    """Spring k3 (between carriages 2 and 3) with a cubic term whose RMS force
    is ``share`` of its linear force's, simulated by scipy's solve_ivp."""
    base = msd.benchmark_record(duration=duration, seed=seed)
    M, C, K = _chain_matrices()
    theta = benchmark_theta(6)
    k = theta[12 + spring]
    i, j = spring - 1, spring  # k3 connects carriages 2 and 3 (0-based 1, 2)
    delta = base.y[:, i] - base.y[:, j]
    k3 = share * k * np.sqrt(np.mean(delta**2) / np.mean(delta**6))
    n = M.shape[0]
    Mi = np.linalg.inv(M)
    spl = CubicSpline(base.t, base.u)

    def rhs(_t, x):
        q, v = x[:n], x[n:]
        f = spl(_t) - C @ v - K @ q
        d = q[i] - q[j]
        f[i] -= k3 * d**3
        f[j] += k3 * d**3
        return np.concatenate([v, Mi @ f])

    sol = solve_ivp(
        rhs,
        (base.t[0], base.t[-1]),
        base.x0,
        t_eval=base.t,
        rtol=1e-10,
        atol=1e-14,
        method="DOP853",
    )
    yy = sol.y[:n].T
    rng = np.random.default_rng(2000 + seed)
    return base.t, yy + SIGMA * rng.standard_normal(yy.shape), base.u


def outlier_record(seed, size, duration=1.0):
    rec = msd.benchmark_record(duration=duration, noise_y=SIGMA, seed=seed)
    y = rec.y.copy()
    rng = np.random.default_rng(3000 + seed)
    k, j = int(rng.integers(100, rec.t.size - 100)), int(rng.integers(0, 6))
    y[k, j] += size * SIGMA * rng.choice([-1.0, 1.0])
    return rec.t, y, rec.u


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50, help="seeds per matched case")
    ap.add_argument("--mismatch-seeds", type=int, default=10, help="seeds per mismatch case")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    out = {"matched": {}, "mismatch": {}}
    t0 = time.perf_counter()
    alarms = total = 0
    for label, (kw, window) in MATCHED.items():
        ratios, flagged = [], []
        for seed in range(args.seeds):
            rec = matched_record(kw, seed)
            v = verdict(rec.t, rec.y, rec.u, window)
            ratios.append(v.residual_ratio)
            if v.status != "ok":
                flagged.append((seed, str(v.status), [str(c) for c in v.reason_codes]))
        r = np.array(ratios, dtype=float)
        out["matched"][label] = dict(
            records=len(ratios),
            not_ok=len(flagged),
            flagged=flagged,
            ratio_min=float(np.nanmin(r)),
            ratio_mean=float(np.nanmean(r)),
            ratio_p99=float(np.nanpercentile(r, 99)),
            ratio_max=float(np.nanmax(r)),
        )
        alarms += len(flagged)
        total += len(ratios)
        print(
            f"matched  {label:62s} {len(flagged):3d}/{len(ratios)} not ok; residual ratio "
            f"min {np.nanmin(r):.3f}, mean {np.nanmean(r):.3f}, p99 {np.nanpercentile(r, 99):.3f}, max {np.nanmax(r):.3f}"
        )
    out["false_alarm_rate"] = alarms / total
    print(f"false-alarm rate {alarms}/{total} = {alarms / total:.2%} (target <= 1 %)")
    cases = {
        "outlier of 20 noise std": lambda s: outlier_record(s, 20.0),
        "outlier of 100 noise std": lambda s: outlier_record(s, 100.0),
        "Rayleigh damping (zeta 2 %)": rayleigh_record,
        "cubic spring k3, 5 % share": cubic_record,
    }
    for label, make in cases.items():
        hits, ratios, codes = 0, [], set()
        for seed in range(args.mismatch_seeds):
            t, y, u = make(seed)
            v = verdict(t, y, u, 0.5)
            hits += v.status == "mismatch"
            ratios.append(v.residual_ratio)
            codes |= {str(c) for c in v.reason_codes}
        r = np.array(ratios, dtype=float)
        out["mismatch"][label] = dict(
            records=len(ratios), flagged=hits, ratio_min=float(np.nanmin(r)), codes=sorted(codes)
        )
        print(
            f"mismatch {label:62s} {hits:3d}/{len(ratios)} flagged; residual ratio min "
            f"{np.nanmin(r):.3g}; codes {sorted(codes)}"
        )
    out["seconds"] = time.perf_counter() - t0
    print(f"{out['seconds']:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
