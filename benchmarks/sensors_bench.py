"""Section m of ``make bench``: velocity and acceleration sensors (issue 12).

- Noise-free 6-DOF benchmark, 1 s: the largest relative error from every
  sensor mix (target 1e-5).
- Sensor noise of 0.5 % of each channel's RMS, 0.5 s windows, noise seeds:
  RMS error per parameter group against the CRLB of that window with the
  initial state as nuisance (target <= 1.5 for accelerations).
- A first-order anti-alias filter on the accelerations (cut-off fc, sampled
  at 10 kHz): the relative bias it causes, noise-free.
- A constant accelerometer bias of 5 % of the RMS: ignored (kinds ``a``)
  and removed (kinds ``A``).
- An independent structural engine: the chain in OpenSees (openseespy, the
  ``bench`` extra), its nodal positions, velocities and accelerations
  identified (skipped when openseespy is not installed).

Standalone: ``python benchmarks/sensors_bench.py [--quick]``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import msd_casadi as msd

GROUPS = {"m": slice(0, 6), "c": slice(6, 12), "k": slice(12, 19)}
MIXES = ("yyyyyy", "aaaaaa", "vvvvvv", "yyyaaa", "yyyvvv")


def noise_free(kinds, duration=1.0):
    rec = msd.benchmark_record(duration=duration, sensors=kinds)
    model = msd.chain(6).with_sensors(kinds)
    est = msd.AlgebraicEstimator(model=model).fit(rec.t, rec.y, rec.u)
    return float(np.max(np.abs(est.theta_ / rec.theta - 1)))


def noise_ratio(kinds, seeds, window=0.5, share=0.005):
    """RMS error over the seeds / CRLB per group, and the largest |bias| / std."""
    rec = msd.benchmark_record(duration=window, sensors=kinds)
    model = msd.chain(6).with_sensors(kinds)
    sigma = share * np.sqrt(np.mean(rec.y_clean**2, axis=0))
    bound = msd.crlb(model, rec.theta, rec.t, rec.u_applied, rec.x0, noise_y=sigma)
    rng = np.random.default_rng(2026)
    errs, t0 = [], time.perf_counter()
    for _ in seeds:
        y = rec.y_clean + sigma * rng.standard_normal(rec.y.shape)
        est = msd.AlgebraicEstimator(model=model).fit(rec.t, y, rec.u, verdict=False)
        errs.append(est.theta_ - rec.theta)
    errs = np.array(errs)
    rms = np.sqrt(np.mean(errs**2, axis=0))
    ratio = {
        g: float(np.sqrt(np.mean(rms[s] ** 2)) / np.sqrt(np.mean(bound["std"][s] ** 2)))
        for g, s in GROUPS.items()
    }
    bias = float(np.max(np.abs(errs.mean(axis=0)) / errs.std(axis=0, ddof=1)))
    return ratio, bias, (time.perf_counter() - t0) / len(seeds)


def anti_alias(fc_list, duration=1.0):
    """Relative bias per group from a first-order low-pass (exact for the
    sampled signal: y_k = e^(-w dt) y_(k-1) + (1 - e^(-w dt)) a_k) on the
    accelerations."""
    rec = msd.benchmark_record(duration=duration, sensors="aaaaaa")
    model = msd.chain(6).with_sensors("aaaaaa")
    out = {}
    for fc in fc_list:
        g = math.exp(-2 * math.pi * fc * rec.dt)
        y = np.empty_like(rec.y)
        y[0] = rec.y[0]
        for k in range(1, y.shape[0]):
            y[k] = g * y[k - 1] + (1 - g) * rec.y[k]
        est = msd.AlgebraicEstimator(model=model).fit(rec.t, y, rec.u, verdict=False)
        rel = est.theta_ / rec.theta - 1
        out[fc] = {gname: float(np.max(np.abs(rel[s]))) for gname, s in GROUPS.items()}
    return out


def bias_case():
    rec = msd.benchmark_record(duration=1.0, sensors="aaaaaa")
    rms = np.sqrt(np.mean(rec.y**2))
    y = rec.y + np.array([0.05, -0.02, 0.05, 0.0, 0.03, -0.05]) * rms
    res = {}
    for kinds in ("aaaaaa", "AAAAAA"):
        est = msd.AlgebraicEstimator(model=msd.chain(6).with_sensors(kinds)).fit(rec.t, y, rec.u)
        res[kinds] = (float(np.max(np.abs(est.theta_ / rec.theta - 1))), est.status_.value)
    return res


def opensees_chain(theta, t, u, sub=10):
    """Positions, velocities and accelerations of the 6-DOF chain from
    OpenSees (openseespy, the bench extra): zero-length elastic and viscous
    elements, nodal masses, Newmark average acceleration at dt / sub, the
    forces as linear Path series.  OpenSees starts with zero acceleration,
    so the forces must start at 0 (``u(0) = 0``), or Newmark carries the
    inconsistent first acceleration as an undamped oscillation."""
    import openseespy.opensees as ops

    n = 6
    m, c, k = theta[:n], theta[n : 2 * n], theta[2 * n :]
    ops.wipe()
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(0, 0.0)
    ops.fix(0, 1)
    ops.node(n + 1, 0.0)
    ops.fix(n + 1, 1)
    for i in range(1, n + 1):
        ops.node(i, 0.0)
        ops.mass(i, float(m[i - 1]))
    tag = 1
    for i in range(1, n + 2):  # k_i between node i-1 and i (0 and n+1: the ground)
        ops.uniaxialMaterial("Elastic", tag, float(k[i - 1]))
        ops.element("zeroLength", tag, i - 1, i, "-mat", tag, "-dir", 1)
        tag += 1
    for i in range(1, n + 1):  # c_i from the ground to node i, linear (alpha = 1)
        ops.uniaxialMaterial("Viscous", tag, float(c[i - 1]), 1.0)
        ops.element("zeroLength", tag, 0, i, "-mat", tag, "-dir", 1)
        tag += 1
    for i in range(1, n + 1):
        ops.timeSeries("Path", i, "-dt", float(t[1] - t[0]), "-values", *map(float, u[:, i - 1]))
        ops.pattern("Plain", i, i)
        ops.load(i, 1.0)
    ops.constraints("Plain")
    ops.numberer("Plain")
    ops.system("FullGeneral")
    ops.test("NormDispIncr", 1e-14, 20)
    ops.algorithm("Linear")
    ops.integrator("Newmark", 0.5, 0.25)
    ops.analysis("Transient")
    out = np.zeros((3, t.size, n))
    for kk in range(t.size):
        if kk:
            for _ in range(sub):
                ops.analyze(1, float(t[1] - t[0]) / sub)
        for i in range(n):
            out[:, kk, i] = ops.nodeDisp(i + 1, 1), ops.nodeVel(i + 1, 1), ops.nodeAccel(i + 1, 1)
    ops.wipe()
    return out


def opensees_case(duration=1.0):
    """The largest relative error from OpenSees' motion per sensor mix."""
    rec = msd.benchmark_record(duration=duration, oversample=1)
    u = rec.u * np.minimum(1.0, rec.t / 0.05)[:, None]  # from rest: u(0) = 0
    X, V, A = opensees_chain(rec.theta, rec.t, u)
    sig = {"y": X, "v": V, "a": A}
    res = {}
    for kinds in ("yyyyyy", "aaaaaa", "vvvvvv", "yyyaaa"):
        meas = np.column_stack([sig[kd][:, i] for i, kd in enumerate(kinds)])
        est = msd.AlgebraicEstimator(model=msd.chain(6).with_sensors(kinds)).fit(rec.t, meas, u)
        res[kinds] = float(np.max(np.abs(est.theta_ / rec.theta - 1)))
    return res


def sensor_figures(tab, results, quick, log=print):
    """Section m: the figures above into the bench table."""
    res = {}
    mixes = MIXES[:3] if quick else MIXES
    for kinds in mixes:
        err = noise_free(kinds, duration=0.5 if quick else 1.0)
        res[f"noise_free_{kinds}"] = err
        tab.add("m", f"noise-free 6-DOF, sensors {kinds}, max rel. error", f"{err:.2e}", "1e-5",
                None if quick else err <= 1e-5)  # fmt: skip
    seeds = range(4 if quick else 20)
    for kinds in ("aaaaaa",) if quick else ("aaaaaa", "vvvvvv", "yyyaaa", "yyyyyy"):
        ratio, bias, secs = noise_ratio(kinds, seeds)
        res[f"crlb_{kinds}"] = dict(ratio=ratio, bias_over_std=bias, seconds_per_fit=secs)
        text = ", ".join(f"{g} {v:.2f}" for g, v in ratio.items())
        target = "1.5" if kinds == "aaaaaa" else ""
        ok = None if quick or not target else max(ratio.values()) <= 1.5
        tab.add("m", f"0.5 % noise, 0.5 s, {kinds}, RMS / CRLB ({len(seeds)} seeds)",
                f"{text}; max |bias| / std {bias:.2f}", target, ok)  # fmt: skip
        log(f"sensors {kinds}: {text}")
    fcs = (2000.0,) if quick else (5000.0, 2000.0, 1000.0, 500.0)
    aa = anti_alias(fcs, duration=0.5 if quick else 1.0)
    res["anti_alias"] = aa
    for fc, rel in aa.items():
        text = ", ".join(f"{g} {v:.1e}" for g, v in rel.items())
        tab.add("m", f"first-order anti-alias filter at {fc:g} Hz (fs 10 kHz), rel. bias", text,
                "", None)  # fmt: skip
    b = bias_case()
    res["accelerometer_bias"] = b
    tab.add("m", "5 % accelerometer bias: kinds a / A, max rel. error",
            f"{b['aaaaaa'][0]:.2g} ({b['aaaaaa'][1]}) / {b['AAAAAA'][0]:.2g} ({b['AAAAAA'][1]})",
            "A: 1e-5", None if quick else b["AAAAAA"][0] <= 1e-5)  # fmt: skip
    try:
        import openseespy.opensees  # noqa: F401
    except ImportError:
        log("openseespy not installed (the bench extra): no OpenSees comparison")
    else:
        osr = opensees_case(duration=0.5 if quick else 1.0)
        res["opensees"] = osr
        text = ", ".join(f"{k} {v:.1e}" for k, v in osr.items())
        tab.add("m", "OpenSees (Newmark, dt/10) motion, max rel. error per sensor mix", text,
                "1e-4", None if quick else max(osr.values()) <= 1e-4)  # fmt: skip
    results["sensors"] = res


class _Table:
    def __init__(self):
        self.rows = []

    def add(self, sec, what, value, target, ok):
        self.rows.append((sec, what, value, target, ok))
        mark = "" if ok is None else (" ok" if ok else " NOT MET")
        print(f"{sec} | {what} | {value} | {target}{mark}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    t0 = time.perf_counter()
    sensor_figures(_Table(), {}, args.quick)
    print(f"{time.perf_counter() - t0:.1f} s")
