"""Coverage of the error bars ``identify`` reports (issue 15, item 4).

On simulated records with known parameters, the share of parameters whose
truth lies within 2 predicted std of the estimate (target 90-98 %; 95.4 % for
exact Gaussian error bars).  The std are the ones ``msd-casadi identify``
prints: :func:`msd_casadi.analysis.error_bars`, from the noise the record shows
(:func:`msd_casadi.identification.data_noise`) and the Jacobians at the
record itself, never from the truth.

    python benchmarks/coverage_study.py [--seeds 40] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import msd_casadi as msd
from msd_casadi.analysis import error_bars
from msd_casadi.plant import random_chain_theta

#: Cases: label -> (record keywords, estimator window).
CASES = {
    "2-DOF random chain, 1 s at 1e-4 s, sigma_y 1e-5 m, whole record": (
        dict(n=2, duration=1.0, noise_y=1e-5),
        None,
    ),
    "3-DOF random chain, 1 s, sigma_y 3e-5 m, sigma_u 1e-3 N, 0.5 s windows": (
        dict(n=3, duration=1.0, noise_y=3e-5, noise_u=1e-3),
        0.5,
    ),
    "6-DOF benchmark, 1 s, sigma_y 1e-5 m, 0.5 s windows": (
        dict(n=6, duration=1.0, noise_y=1e-5),
        0.5,
    ),
}


def z_scores(kw, window, seed):
    """``(estimate - truth) / std`` per parameter of one seeded record."""
    kw = dict(kw)
    n = kw.pop("n")
    theta = None if n == 6 else random_chain_theta(n, seed=seed)
    rec = msd.benchmark_record(seed=seed, n=n, theta=theta, **kw)
    est = msd.AlgebraicEstimator(window=window).fit(rec.t, rec.y, rec.u)
    bars = error_bars(est, rec.t, rec.y, rec.u)
    return (est.theta_ - rec.theta) / bars.std, bars.seconds


def coverage(kw, window, seeds):
    """Share of |z| <= 2 over the seeds, with every z and the Jacobians' time."""
    zs, secs = [], []
    for seed in seeds:
        z, s = z_scores(kw, window, seed)
        zs.append(z)
        secs.append(s)
    z = np.concatenate(zs)
    return float(np.mean(np.abs(z) <= 2.0)), z, float(np.mean(secs))


def _verdict_study():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).with_name("verdict_study.py")
    spec = importlib.util.spec_from_file_location("verdict_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def validation_ratios(seeds):
    """Largest simulation error over noise (per record) of ``validate`` on the
    verdict study's matched cases and its two model-error cases."""
    from msd_casadi.analysis import validate

    vs = _verdict_study()

    def ratio(t, y, u, window):
        est = msd.AlgebraicEstimator(window=window).fit(t, y, u)
        v = validate(est.model, est.theta_, t, y, u)
        return float(v.error_ratio.max()), bool(v.adequate)

    out = {"matched": [], "rayleigh": [], "cubic": []}
    for kw, window in vs.MATCHED.values():
        for seed in seeds:
            rec = vs.matched_record(kw, seed)
            out["matched"].append(ratio(rec.t, rec.y, rec.u, window))
    for seed in seeds:
        out["rayleigh"].append(ratio(*vs.rayleigh_record(seed=seed), 0.5))
        out["cubic"].append(ratio(*vs.cubic_record(seed=seed), 0.5))
    return out


def identify_figures(tab, results, quick, log=print):
    """Section k of benchmarks/run.py: coverage of identify's error bars and
    the validation's simulation error on matched and mismatched records."""
    seeds = range(3 if quick else 20)
    res = {}
    for label, (kw, window) in CASES.items():
        share, z, secs = coverage(kw, window, seeds)
        res[label] = dict(within_2_std=share, parameters=int(z.size), jacobian_seconds=secs)
        tab.add(
            "k",
            f"error bars within 2 std of the truth, {label}, {len(seeds)} seeds",
            f"{100 * share:.1f} % of {z.size} (rms z {np.sqrt(np.mean(z**2)):.2f}); "
            f"Jacobians {secs:.2f} s per record",
            "90-98 %",
            None if quick else 0.90 <= share <= 0.98,
        )
        log(f"coverage {label}: {100 * share:.1f} %")
    vseeds = range(2 if quick else 5)
    ratios = validation_ratios(vseeds)
    res["validation"] = ratios
    from msd_casadi.analysis import FIT_RATIO_LIMIT

    for case, target in (("matched", "adequate"), ("rayleigh", "not"), ("cubic", "not")):
        r = np.array([v[0] for v in ratios[case]])
        ok = np.array([v[1] for v in ratios[case]])
        flagged = int(np.sum(~ok))
        tab.add(
            "k",
            f"validation, {case} records ({r.size}): simulation error / noise, largest output",
            f"{r.min():.3g}-{r.max():.3g}; not adequate {flagged} / {r.size} "
            f"(limit {FIT_RATIO_LIMIT:g})",
            "all adequate" if target == "adequate" else "all not adequate",
            flagged == 0 if target == "adequate" else flagged == r.size,
        )
    results["identify"] = res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40, help="seeds per case")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    out = {}
    t0 = time.perf_counter()
    total_in = total = 0
    for label, (kw, window) in CASES.items():
        share, z, secs = coverage(kw, window, range(args.seeds))
        total_in += int(np.sum(np.abs(z) <= 2.0))
        total += z.size
        out[label] = {
            "within_2_std": share,
            "parameters": int(z.size),
            "rms_z": float(np.sqrt(np.mean(z**2))),
            "jacobian_seconds": secs,
        }
        print(
            f"{label}: {100 * share:.1f} % of {z.size} within 2 std, rms z "
            f"{out[label]['rms_z']:.3f}, Jacobians {secs:.2f} s per record",
            flush=True,
        )
    out["all"] = {"within_2_std": total_in / total, "parameters": total}
    print(f"all: {100 * total_in / total:.1f} % of {total} within 2 std")
    print(f"{time.perf_counter() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
