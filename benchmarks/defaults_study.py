"""Noise robustness of the real-time algebraic estimator (issue 5, item 5).

Standalone:  python benchmarks/defaults_study.py [--seeds R] [--quick]

On the 6-DOF benchmark (records [0, T], estimate at T, position noise sigma,
noise seeds 1..R, RMS over seeds of each parameter's relative error, max over
masses / dampers / springs) it compares the estimator's existing knobs and
weightings of the normal equations that the package does not have yet:

    A = h sum_k w_k P_k^T P_k,  b = h sum_k w_k P_k^T Q_k,  (A - B_sigma) theta = b

* nu = 0, 1, 2 extra integrations, quadrature am4 / trapezoid, T = 0.1 .. 2 s;
* w_k = tau_k^-q (tau = (t - t0) / T, normalised time; q = 0 is the package);
  the predicted variance of a row's equation error grows like tau^4 (nu = 0:
  the raw sample in the mass channel, tau^2 x), tau^5 (nu = 1), tau^7
  (nu = 2), so q = 4 / 5 / 7 is the inverse-variance weighting, the same for
  every row up to the factor m_i^2;
* B_sigma: optional errors-in-variables correction for nu = 0 when sigma is
  known: the raw sample tau^2 x in the mass channel puts sigma^2 tau^4 / T^4
  on each mass diagonal of E[A]; subtracting h sum_k w_k sigma^2 tau_k^4 / T^4
  removes that bias (cheap: six diagonal entries at solve time).

It does not edit the package: the chain states come from the package's own
Functions (``Regressors.init/start/step``, ``Regressors.regressor``), the
weighted normal equations are formed in numpy, and readiness is the package's
own ``kernels["solve"]`` rcond on the weighted normal matrix (ready: rcond >
1e-6), evaluated every 0.5 ms on the noise-free record.  With w = 1 the
estimate reproduces ``AlgebraicEstimator(settings="plain").fit`` (checked at start).
The row "PACKAGE DEFAULT" is ``AlgebraicEstimator()`` itself (since session 3:
filtered chains and the exponential modulating function, benchmarks/modulation_study.py);
"PACKAGE tau^2" is the default this study recommended (filtered chains, tau^2,
weighted rows).

The RLS + state-variable-filter peer of section g (benchmarks/peers.py) is
computed on the same records for comparison.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

DT = 1e-4
GROUPS = {"m": slice(0, 6), "c": slice(6, 12), "k": slice(12, 19)}


def group_rms(errs):
    e = np.asarray(errs, dtype=float)
    rms = np.sqrt(np.mean(e**2, axis=0))
    return {g: float(np.max(rms[s])) for g, s in GROUPS.items()}


_REG = {}


def regressors(nu, quad):
    import msd_casadi as msd
    from msd_casadi.identification import Regressors

    key = (nu, quad)
    if key not in _REG:
        reg = Regressors(msd.chain(6), "plain", extra_integrations=nu, quadrature=quad)
        _REG[key] = dict(reg=reg, steps={}, maps={})
    return _REG[key]


def regressor_rows(nu, quad, y, u, T):
    """P_k (K, n, p), Q_k (K, n), normalised tau_k (K,) at the samples where
    the package accumulates (k >= max(n_start, 1)), for a window starting at
    sample 0 with time scale T."""
    R = regressors(nu, quad)
    reg = R["reg"]
    N = y.shape[0]
    h = DT / T
    S = reg.init(y[0], u[0])
    for s in range(reg.n_start):
        S = reg.start(S, y[s + 1], u[s + 1], s, h, T)
    k0 = max(reg.n_start, 1)
    zs = [np.array(S[reg.layout["z"]]).ravel()] if reg.n_start else []
    K = N - 1 - reg.n_start
    if K not in R["steps"]:
        R["steps"][K] = reg.step.mapaccum(K)
    s_row = np.arange(reg.n_start, reg.n_start + K)[None, :]
    S_all = R["steps"][K](
        S,
        y[reg.n_start + 1 :].T,
        u[reg.n_start + 1 :].T,
        s_row,
        np.full((1, K), h),
        np.full((1, K), T),
    )
    Z = np.array(S_all[reg.layout["z"], :])
    Z = np.hstack([np.array(zs).T, Z]) if zs else Z  # chains at samples k0 .. N-1
    Kp = Z.shape[1]
    if Kp not in R["maps"]:
        R["maps"][Kp] = reg.regressor.map(Kp)
    tau = np.arange(k0, N) * h
    P, Q = R["maps"][Kp](tau[None, :], Z, y[k0:].T, u[k0:].T, T)
    n, p = 6, 19
    P = np.array(P).reshape(n, Kp, p).transpose(1, 0, 2)  # map concatenates P_k horizontally
    Q = np.array(Q).T  # (Kp, n)
    return P, Q, tau


def normal_cumulative(P, Q, w, h):
    """Cumulative weighted A (K, p, p), b (K, p)."""
    Ak = np.einsum("kip,kiq->kpq", P, P) * (h * w)[:, None, None]
    bk = np.einsum("kip,ki->kp", P, Q) * (h * w)[:, None]
    return np.cumsum(Ak, axis=0), np.cumsum(bk, axis=0)


def solve(A, b, corr=None):
    if corr is not None:
        A = A.copy()
        A[np.arange(6), np.arange(6)] -= corr
    d = np.sqrt(np.diag(A))
    return np.linalg.solve(A / np.outer(d, d), b / d) / d


def estimate(P, Q, tau, w, h, corr_unit=None, sigma=0.0, T=1.0):
    """theta at the last sample with weights w; corr: errors-in-variables
    correction sigma^2 h sum w tau^4 / T^4 on the mass diagonal (nu = 0)."""
    Wh = h * w
    A = np.einsum("kip,kiq->pq", P * Wh[:, None, None], P)
    b = np.einsum("kip,ki->p", P * Wh[:, None, None], Q)
    corr = None
    if corr_unit is not None:
        corr = sigma**2 * np.sum(Wh * tau**4) / T**4
    return solve(A, b, corr)


def segment_rows(nu, quad, y, u, Tc):
    """Rows of every chain segment when the chains restart every Tc seconds
    (segments share their boundary sample, as the package's windows do) and
    the normal equations are kept across restarts.  Returns a list of
    (P, Q, tau) per segment, each in its own normalised time (scale Tc)."""
    N = y.shape[0]
    if Tc is None:
        return [regressor_rows(nu, quad, y, u, (N - 1) * DT)]
    W = int(round(Tc / DT))
    out = []
    for a in range(0, N - 1, W):
        b = min(a + W, N - 1)
        if b - a < 8:  # a sliver at the end: skipped
            continue
        out.append(regressor_rows(nu, quad, y[a : b + 1], u[a : b + 1], Tc))
    return out


def estimate_segments(segs, q, h, eiv=False, sigma=0.0, Tn=1.0):
    A = 0.0
    b = 0.0
    corr = 0.0
    for P, Q, tau in segs:
        Wh = h * tau**-q
        A = A + np.einsum("kip,kiq->pq", P * Wh[:, None, None], P)
        b = b + np.einsum("kip,ki->p", P * Wh[:, None, None], Q)
        corr += sigma**2 * np.sum(Wh * tau**4) / Tn**4
    return solve(A, b, corr if eiv else None)


# ---- prototype: stable filters 1/(s + l)^(nu + 2) instead of pure integrators -------------
def filt1(g, lam, h=DT):
    """1/(s + lam) along axis 0, exact for g linear between samples, zero state at t0."""
    from scipy.signal import lfilter

    if lam == 0:
        a, b0, b1 = 1.0, h / 2, h / 2
    else:
        a = np.exp(-lam * h)
        b1 = (lam * h - 1 + a) / (lam**2 * h)
        b0 = (1 - a) / lam - b1
    y = lfilter([b1, b0], [1.0, -a], g, axis=0)
    y -= np.outer(a ** np.arange(g.shape[0]), b1 * g[0])  # lfilter's y_0 = b1 g_0 -> 0
    return y


def stable_filter_rows(y, u, lam, nu=1, k0=3, h=DT):
    """Rows of the algebraic identity with the division by s^(nu+2) replaced
    by G(s) = 1/(s + lam)^L, L = nu + 2 (lam = 0: the package's chains with
    trapezoidal integrators).  With X' = dX/ds <-> -tau x, X'' <-> tau^2 x and
    F^k = 1/(s + lam)^k:
        mass     G (2 X + 4 s X' + s^2 X'') = 2 F^L[x] - 4 sF^L[tau x] + s^2F^L[tau^2 x]
        damping  G (2 X' + s X'')          = -2 F^L[tau x] + sF^L[tau^2 x]
        spring   G X''                     = F^L[tau^2 x]
        force    G U''                     = F^L[tau^2 u]
    with sF^L = F^(L-1) - lam F^L and s^2F^L = F^(L-2) - 2 lam F^(L-1) + lam^2 F^L.
    The initial position and velocity are eliminated exactly as before (the
    second s-derivative kills s x0 + v0); the filters forget at rate lam
    instead of accumulating noise.  tau in seconds; rows from sample k0."""
    N, n = y.shape
    L = nu + 2
    tau = np.arange(N) * h

    def cascade(g):
        out = [g]
        for _ in range(L):
            out.append(filt1(out[-1], lam, h))
        return out

    X0, X1, X2 = cascade(y), cascade(tau[:, None] * y), cascade(tau[:, None] ** 2 * y)
    q = cascade(tau[:, None] ** 2 * u)[L]

    def s1(F):
        return F[L - 1] - lam * F[L]

    def s2(F):
        return F[L - 2] - 2 * lam * F[L - 1] + lam**2 * F[L]

    a = 2 * X0[L] - 4 * s1(X1) + s2(X2)
    b = -2 * X1[L] + s1(X2)
    d = X2[L]
    p = 3 * n + 1
    P = np.zeros((N, n, p))
    for i in range(n):
        P[:, i, i] = a[:, i]
        P[:, i, n + i] = b[:, i]
        P[:, i, 2 * n + i] = d[:, i] - (d[:, i - 1] if i > 0 else 0.0)
        P[:, i, 2 * n + i + 1] = d[:, i] - (d[:, i + 1] if i + 1 < n else 0.0)
    T = (N - 1) * h
    return P[k0:], q[k0:], tau[k0:] / T  # tau normalised by the record length (weights)


def ready_from_rows(P, Q, tau, q, min_rcond=1e-6, every=5):
    """First time the package's rcond (kernels['solve']) on the cumulative
    weighted normal matrix exceeds min_rcond; None if never."""
    reg = regressors(0, "am4")["reg"]
    Ac, bc = normal_cumulative(P, Q, tau**-q, 1.0)
    rows, cols = reg.A_sparsity.get_triplet()
    k0 = int(round(tau[0] / (tau[1] - tau[0])))
    for i in range(0, Ac.shape[0], every):
        _, rc, _ = reg.kernels["solve"](Ac[i][rows, cols], bc[i], 1.0)
        if float(rc) > min_rcond:
            return (i + k0) * DT
    return None


def ready_time(nu, quad, q, y, u, T, min_rcond=1e-6, t_max=0.15, every=5):
    """First time (s) the package's rcond on the weighted normal matrix
    exceeds min_rcond, checked every `every` samples up to t_max."""
    R = regressors(nu, quad)
    reg = R["reg"]
    Nm = int(round(min(t_max, T) / DT)) + 1
    P, Q, tau = regressor_rows(nu, quad, y[:Nm], u[:Nm], T)
    h = DT / T
    Ac, bc = normal_cumulative(P, Q, tau**-q, h)
    rows, cols = reg.A_sparsity.get_triplet()
    idx = np.arange(0, Ac.shape[0], every)
    solve_fn = reg.kernels["solve"]
    k0 = max(reg.n_start, 1)
    for i in idx:
        Anz = Ac[i][rows, cols]
        _, rc, _ = solve_fn(Anz, bc[i], 1.0)
        if float(rc) > min_rcond:
            return (i + k0) * DT
    return None


def prototype_checks(n_seeds=10):
    """(1) Noise-free bias of the prototype's two-point filter discretisation
    against rows built on the benchmark's 10x finer grid (same trajectory),
    with the noise rows added at h = 1e-4 (the rows are linear in y); (2) the
    weight clamped, w = 1 / max(tau, tau_min)^4."""
    from peers import rls_svf_fit

    import msd_casadi as msd

    truth = msd.BENCHMARK_THETA
    base = msd.benchmark_record(duration=2.0)
    fine = msd.benchmark_record(duration=2.0, dt=1e-5)
    for T, lam in ((0.2, 2 * np.pi * 5), (0.5, 2 * np.pi * 10), (2.0, 2 * np.pi * 10)):
        NT, NF = int(round(T / 1e-4)) + 1, int(round(T / 1e-5)) + 1
        x, u = base.x[:NT], base.u[:NT]
        Pc, Qc, tau = stable_filter_rows(x, u, lam)
        Pf, Qf, _ = stable_filter_rows(fine.x[:NF], fine.u[:NF], lam, k0=30, h=1e-5)
        Pf, Qf = Pf[::10], Qf[::10]
        E = [
            1e-5 * np.random.default_rng(s).standard_normal(x.shape) for s in range(1, n_seeds + 1)
        ]
        Pe = [stable_filter_rows(e, 0 * u, lam)[0] for e in E]
        rls = group_rms([rls_svf_fit(base.t[:NT], x + e, u) / truth - 1 for e in E])
        for name, (P0, Q0) in (("h = 1e-4 rows", (Pc, Qc)), ("rows from the 1e-5 grid", (Pf, Qf))):
            for tmin in (0.0, 0.1):
                w = np.maximum(tau, max(tmin, 1e-300)) ** -4.0
                nf = np.max(np.abs(estimate(P0, Q0, tau, w, 1.0) / truth - 1))
                r = group_rms([estimate(P0 + P, Q0, tau, w, 1.0) / truth - 1 for P in Pe])
                ratio = max(r[g] / rls[g] for g in r)
                print(
                    f"T = {T:g} s, l = 2 pi {lam / 2 / np.pi:.0f}, {name}, tau_min = {tmin:g}: "
                    f"noise-free {nf:.1e}; sigma = 1e-5: {r['m']:.1e} / {r['c']:.1e} / "
                    f"{r['k']:.1e} ({ratio:.2f}x RLS)",
                    flush=True,
                )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--checks",
        action="store_true",
        help="only the prototype's two side checks: "
        "discretisation bias on a 10x finer grid, and clamping the weight",
    )
    args = ap.parse_args(argv)
    if args.checks:
        return prototype_checks()
    from peers import rls_svf_fit

    import msd_casadi as msd

    truth = msd.BENCHMARK_THETA
    seeds = range(1, (2 if args.quick else args.seeds) + 1)
    windows = (0.2, 0.5, 2.0) if args.quick else (0.1, 0.2, 0.3, 0.5, 1.0, 2.0)
    sigmas = (1e-5, 1e-4)
    base = msd.benchmark_record(duration=max(windows))
    t0 = time.perf_counter()

    # --- check: w = 1 reproduces the package's fit
    NT = int(round(0.5 / DT)) + 1
    yc = base.x[:NT] + 1e-5 * np.random.default_rng(1).standard_normal((NT, 6))
    P, Q, tau = regressor_rows(0, "am4", yc, base.u[:NT], 0.5)
    th_me = estimate(P, Q, tau, np.ones_like(tau), DT / 0.5)
    est = msd.AlgebraicEstimator(settings="plain").fit(
        base.t[:NT], yc, base.u[:NT], record_every=NT
    )
    est_T = msd.AlgebraicEstimator(time_scale=0.5, settings="plain").fit(
        base.t[:NT], yc, base.u[:NT], record_every=NT
    )
    print(
        f"check: w = 1 vs AlgebraicEstimator(time_scale=T, settings='plain').fit: max rel. diff "
        f"{np.max(np.abs(th_me / est_T.theta_ - 1)):.1e}; vs default time scale (1 s): "
        f"{np.max(np.abs(th_me / est.theta_ - 1)):.1e}"
    )

    # configurations: (label, nu, quad, q, bias-corrected, chain restart period Tc or None;
    # for quad "pkg" the AlgebraicEstimator keyword arguments)
    configs = [
        ("nu=0 am4 w=1 (plain estimator, preset plain)", 0, "am4", 0, False, None),
        ("nu=0 trapezoid w=1", 0, "trapezoid", 0, False, None),
        ("nu=0 am4 w=tau^-2", 0, "am4", 2, False, None),
        ("nu=0 am4 w=tau^-4", 0, "am4", 4, False, None),
        ("nu=0 am4 w=1, EIV-corrected (sigma known)", 0, "am4", 0, True, None),
        ("nu=1 am4 w=1", 1, "am4", 0, False, None),
        ("nu=1 am4 w=tau^-3", 1, "am4", 3, False, None),
        ("nu=1 am4 w=tau^-5", 1, "am4", 5, False, None),
        ("nu=2 am4 w=1", 2, "am4", 0, False, None),
        ("nu=2 am4 w=tau^-7", 2, "am4", 7, False, None),
        ("nu=0 restart chains every 0.05 s, keep A, b", 0, "am4", 0, False, 0.05),
        ("nu=0 restart chains every 0.1 s, keep A, b", 0, "am4", 0, False, 0.1),
        ("nu=0 restart chains every 0.2 s, keep A, b", 0, "am4", 0, False, 0.2),
        ("nu=1 restart chains every 0.05 s, keep A, b", 1, "am4", 0, False, 0.05),
        ("nu=1 restart chains every 0.1 s, keep A, b", 1, "am4", 0, False, 0.1),
        ("nu=1 restart chains every 0.2 s, keep A, b", 1, "am4", 0, False, 0.2),
        ("nu=1 restart every 0.1 s, keep A, b, w=tau^-3", 1, "am4", 3, False, 0.1),
        ("nu=2 restart chains every 0.1 s, keep A, b", 2, "am4", 0, False, 0.1),
        # prototype (numpy, not in the package): stable filters 1/(s + l)^3
        ("PROTO nu=1 filters 1/(s+l)^3, l=2pi5, w=tau^-4", 1, "sf", 4, False, 2 * np.pi * 5),
        ("PROTO nu=1 filters 1/(s+l)^3, l=2pi10, w=tau^-4", 1, "sf", 4, False, 2 * np.pi * 10),
        ("PROTO nu=1 filters 1/(s+l)^3, l=2pi10, w=1", 1, "sf", 0, False, 2 * np.pi * 10),
        # the package (AlgebraicEstimator(**Tc)): the default after this study,
        # and the default since session 3 (exponential modulating function)
        (
            "PACKAGE tau^2: nu=1, filters 1/(s+2pi10), w=1/max(tau,0.1)^4",
            1,
            "pkg",
            4,
            False,
            {"modulation": "tau2", "weight_power": 4.0},
        ),
        (
            "PACKAGE DEFAULT: nu=1, filters 1/(s+2pi10), phi=1-(1+l tau)e^(-l tau)",
            1,
            "pkg",
            0,
            False,
            {},
        ),
    ]
    if args.quick:
        configs = [
            c
            for c in configs
            if c[0].startswith(("nu=0 am4 w=1 (", "nu=1 am4 w=1"))
            or c[5] == 0.1
            or c[2] in ("sf", "pkg")
        ]

    res = {}
    for T in windows:
        NT = int(round(T / DT)) + 1
        t_, u_, x_ = base.t[:NT], base.u[:NT], base.x[:NT]
        for sig in sigmas:
            noisy = [x_ + sig * np.random.default_rng(s).standard_normal(x_.shape) for s in seeds]
            res[("RLS+SVF peer", T, sig)] = group_rms(
                [rls_svf_fit(t_, y, u_) / truth - 1 for y in noisy]
            )
            rows = {}
            for label, nu, quad, q, eiv, Tc in configs:
                if quad == "pkg":
                    errs = [
                        msd.AlgebraicEstimator(time_scale=T, **Tc)
                        .fit(t_, y, u_, record_every=NT)
                        .theta_
                        / truth
                        - 1
                        for y in noisy
                    ]
                    res[(label, T, sig)] = group_rms(errs)
                    continue
                if quad == "sf":  # prototype; Tc holds the filter rate l
                    key = ("sf", nu, Tc)
                    if key not in rows:
                        Pc, Qc, tau = stable_filter_rows(x_, u_, Tc, nu)  # linear in y:
                        rows[key] = [
                            (Pc + stable_filter_rows(y - x_, 0 * u_, Tc, nu)[0], Qc, tau)
                            for y in noisy
                        ]
                    errs = [
                        estimate(P, Q, tau, tau**-q, 1.0) / truth - 1 for (P, Q, tau) in rows[key]
                    ]
                    res[(label, T, sig)] = group_rms(errs)
                    continue
                if Tc is not None and Tc >= T:
                    Tc = None  # one segment: the plain configuration
                key = (nu, quad, Tc)
                if key not in rows:
                    rows[key] = [segment_rows(nu, quad, y, u_, Tc) for y in noisy]
                hh = DT / (Tc if Tc is not None else T)
                errs = [
                    estimate_segments(segs, q, hh, eiv, sig, Tc if Tc is not None else T) / truth
                    - 1
                    for segs in rows[key]
                ]
                res[(label, T, sig)] = group_rms(errs)
            del rows
        print(
            f"[study] T = {T:g} s done ({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    # readiness, noise-free (window 0.5 s time scale; rcond is scale-invariant to ~1e-3)
    ready = {}
    NT = int(round(0.5 / DT)) + 1
    nf = {}
    for label, nu, quad, q, _eiv, Tc in configs:
        if quad == "pkg":
            est = msd.AlgebraicEstimator(time_scale=0.5, **Tc).fit(
                base.t[:NT], base.x[:NT], base.u[:NT], record_every=NT
            )
            ready[label] = est.t_ready_
            nf[label] = np.max(np.abs(est.theta_ / truth - 1))
            continue
        if quad == "sf":
            P, Q, tau = stable_filter_rows(base.x[:NT], base.u[:NT], Tc, nu)
            Nr = int(0.15 / DT)
            ready[label] = ready_from_rows(P[:Nr], Q[:Nr], tau[:Nr], q)
            nf[label] = np.max(np.abs(estimate(P, Q, tau, tau**-q, 1.0) / truth - 1))
            continue
        ready[label] = ready_time(nu, quad, q, base.x[:NT], base.u[:NT], Tc or 0.5)
        segs = segment_rows(nu, quad, base.x[:NT], base.u[:NT], Tc)
        nf[label] = np.max(np.abs(estimate_segments(segs, q, DT / (Tc or 0.5)) / truth - 1))

    labels = ["RLS+SVF peer"] + [c[0] for c in configs]
    import json

    (HERE.parent / "bench_out").mkdir(exist_ok=True)
    (HERE.parent / "bench_out" / "defaults_study.json").write_text(
        json.dumps(
            dict(
                seeds=list(seeds),
                windows=windows,
                sigmas=sigmas,
                ready=ready,
                noise_free=nf,
                rms=[dict(config=k[0], T=k[1], sigma=k[2], **v) for k, v in res.items()],
            ),
            indent=1,
        )
    )
    for sig in sigmas:
        print(
            f"\nsigma = {sig:g} m: RMS rel. error over {len(seeds)} seeds, "
            "max over masses / dampers / springs; ready = noise-free rcond > 1e-6\n"
        )
        head = "| config | ready (ms) | " + " | ".join(f"T = {T:g} s" for T in windows) + " |"
        print(head)
        print("|" + "---|" * (len(windows) + 2))
        for lab in labels:
            rd = (
                "-"
                if lab not in ready
                else ("> 150" if ready[lab] is None else f"{1e3 * ready[lab]:.1f}")
            )
            cells = []
            for T in windows:
                r = res[(lab, T, sig)]
                ratio = max(r[g] / res[("RLS+SVF peer", T, sig)][g] for g in r)
                cells.append(
                    f"{r['m']:.1e} / {r['c']:.1e} / {r['k']:.1e}"
                    + ("" if lab == "RLS+SVF peer" else f" ({ratio:.2g}x)")
                )
            print(f"| {lab} | {rd} | " + " | ".join(cells) + " |")
    print("\n(Nx) = worst ratio over m / c / k to the RLS+SVF peer on the same records.")
    print(
        "\nnoise-free max rel. error at T = 0.5 s: "
        + "; ".join(f"{lab}: {v:.1e}" for lab, v in nf.items())
    )
    print(f"\nstudy wall time {time.perf_counter() - t0:.0f} s")
    return res, ready


if __name__ == "__main__":
    main()
