"""Section n of ``make bench``: on-line estimation against the Cramer-Rao bound and the
classical peers (issue 11, items 2-3), per case, window and noise level.

Protocol (issue 11, "Targets"): per case (``cases.py``: the 6-DOF benchmark and the hard
10-DOF family) and window T, one noise-free record of 5 windows of length T; per noise
level sigma and seed, ``y = x + sigma * default_rng(seed).standard_normal``; every method
gives one estimate per window and the figures use windows 3-5 (3 estimates per seed).
Per parameter, the RMS relative error over seeds x windows 3-5 is divided by the CRLB
relative std of one window of length T with the initial state as nuisance (``msd.crlb`` at
the true state at the window's start, its variance averaged over windows 3-5; computed once
at sigma = 1, the bound being proportional to sigma).  The figure of a group (masses,
dampers, springs) is its worst parameter.  b/s: the worst ``|mean error| / std``.  Spreads
("+-") are the std over a bootstrap of the estimates (seeds x windows resampled, the same
draws for every method: paired).  Pairwise "a / b": max over m, c, k of ``RMS(a) / RMS(b)``
(each group's RMS its worst parameter's, as in section g), paired bootstrap std.

A seed whose default estimate of window 3, 4 or 5 is not ready is left out for every
method (counted); a method's failure (exception, non-finite estimate) leaves that estimate
out of every method's figures (counted).

Methods (``METHODS``: name -> callable ``(t, y, u, T, *, windows, start, model, sigma) ->
(estimates, info)``, ``estimates`` one theta per window in ``windows`` (0-based), ``info`` a
dict of lists, e.g. ``iterations``; ``start`` the default's estimates of those windows):

default  ``AlgebraicEstimator(window=T)`` (the package's default settings; backend "jit",
         which gives the VM's numbers to round-off), streamed over the whole record; each
         window's own estimate.
rls      The RLS + SVF peer of section g (``peers.rls_svf_fit``), batch on each window.
srivc    Batch MIMO SRIVC (``peers.srivc_fit``) on each window from the default's estimate
         of that window, iterated to its stopping rule (step below 0.01 IV std of every
         parameter, or 1e-10 relative; at most 30 iterations): iterations reported.
refine   ``msd_casadi.refine`` (output-error Gauss-Newton, exact Jacobian) on each window
         from the default's estimate: the output-error (ML) estimate.

efficient ``AlgebraicEstimator(window=T, method="efficient")`` (CasADi's VM), each
         window's own estimate: the third window on is one IV step per window.

``TARGETS`` holds the efficient method's issue-11 target, <= 1.3x the CRLB in every group.

    python benchmarks/efficient_bench.py [--quick] [--seeds N] [--cases bench,hard]
        [--windows 0.2,0.5,2] [--sigmas 1e-5,1e-4] [--methods default,efficient,rls,srivc,refine]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import cases  # noqa: E402
import peers  # noqa: E402

#: Windows (0-based) whose estimates the figures use: windows 3-5 of 5.
USED = (2, 3, 4)
N_BOOT = 1000
#: The grid of ``make bench``; ``skip``: (case, T, sigma) cells left out of it, for time
#: (run them with the command-line options, which clear ``skip``).
#: (``make bench`` runs T = 0.2 and 0.5 s, about 10-15 minutes on this machine; the
#: whole grid, ``--windows 0.2,0.5,2``, took 79 minutes at load 3-8.)
FULL = dict(cases=cases.CASES, windows=(0.2, 0.5), sigmas=(1e-5, 1e-4), seeds=20, skip=())
QUICK = dict(cases=cases.CASES, windows=(0.5,), sigmas=(1e-4,), seeds=3, skip=())


# ------------------------------------------------------------------ the methods
def online(**settings):
    """A method of the package's real-time estimator: ``AlgebraicEstimator(window=T,
    **settings)`` (``backend="jit"`` unless given: the VM's numbers to round-off, faster)
    fitted on the whole record (``verdict=False``), each window's own estimate
    (``windows_[w].theta``)."""
    settings = {"backend": "jit", **settings}

    def estimates(t, y, u, T, *, windows, start=None, model=None, sigma=None):
        import msd_casadi as msd

        est = msd.AlgebraicEstimator(window=T, **settings)
        est.fit(t, y, u, record_every=t.size, verdict=False)
        return [np.asarray(est.windows_[w].theta, dtype=float) for w in windows], {}

    return estimates


def per_window(fit):
    """A batch method run on each window: ``fit(tw, yw, uw, theta0, model, sigma)`` ->
    ``(theta, info)`` (``tw`` from 0; ``theta0`` the default's estimate of the window)."""

    def estimates(t, y, u, T, *, windows, start, model, sigma):
        NT = int(round(T / (t[1] - t[0])))
        out, info = [], {}
        for w, th0 in zip(windows, start):
            a, b = w * NT, (w + 1) * NT + 1
            th, extra = fit(t[a:b] - t[a], y[a:b], u[a:b], th0, model, sigma)
            out.append(np.asarray(th, dtype=float))
            for k, v in extra.items():
                info.setdefault(k, []).append(v)
        return out, info

    return estimates


def _rls(tw, yw, uw, th0, model, sigma):
    return peers.rls_svf_fit(tw, yw, uw), {}


def _srivc(tw, yw, uw, th0, model, sigma):
    r = peers.srivc_fit(tw, yw, uw, th0)
    return r.theta, dict(iterations=r.iterations, converged=r.converged, fixes=r.fixes)


def _refine(tw, yw, uw, th0, model, sigma):
    import msd_casadi as msd

    r = msd.refine(model, tw, yw, uw, th0, None, sigma)
    return r.theta, dict(iterations=r.iterations, jacobians=r.n_jacobian, converged=r.converged)


METHODS = {
    "default": online(),
    # the VM: its block Function would take a minute to compile per process (IV_JIT_MIN_SAMPLES)
    "efficient": online(method="efficient", backend="vm"),
    "rls": per_window(_rls),
    "srivc": per_window(_srivc),
    "refine": per_window(_refine),
}
LABELS = {
    "default": "default (AlgebraicEstimator(window=T))",
    "efficient": "AlgebraicEstimator(window=T, method='efficient')",
    "rls": "RLS + SVF peer (per window)",
    "srivc": "batch MIMO SRIVC peer (per window, from the default's estimate)",
    "refine": "refine (output-error ML, per window, from the default's estimate)",
}
#: Issue 11's targets: method -> the largest RMS / CRLB allowed in every group.
TARGETS = {"efficient": 1.3}
#: Methods not run in a cell whose CRLB relative std (worst group) exceeds the value: the
#: hard family at T = 0.2 s and 1e-4 m has a bound of 5300 % on a damper, where refine's
#: step halving took up to 299 Jacobians (7.7 s) per window, and a ratio to such a bound
#: says nothing about efficiency.
SKIP_ABOVE = {"refine": 10.0}


# ------------------------------------------------------------------ statistics
def _boot_index(n_rows, n_boot=N_BOOT, seed=0):
    return np.random.default_rng(seed).integers(0, n_rows, (n_boot, n_rows))


def _rms(e, idx=None):
    """Per-parameter RMS of the rows of e (rows, p); with idx (B, rows): per draw (B, p)."""
    if idx is None:
        return np.sqrt(np.mean(e**2, axis=0))
    return np.sqrt(np.mean(e[idx] ** 2, axis=1))


def crlb_figures(e, crlb_rel, G, idx):
    """RMS / CRLB: worst parameter per group, its name's index and bootstrap std."""
    r, rb = _rms(e) / crlb_rel, _rms(e, idx) / crlb_rel
    out = {}
    for g, s in G.items():
        out[g] = dict(
            ratio=float(r[s].max()),
            worst=int(s.start + np.argmax(r[s])),
            boot_std=float(np.std(rb[:, s].max(axis=1))),
        )
    return out


def pair_ratio(ea, eb, G, idx):
    """max over groups of RMS(a) / RMS(b) (each group's RMS its worst parameter's), and
    its paired bootstrap std."""

    def ratio(ra, rb):
        return np.max([ra[..., s].max(axis=-1) / rb[..., s].max(axis=-1) for s in G.values()], 0)

    return float(ratio(_rms(ea), _rms(eb))), float(np.std(ratio(_rms(ea, idx), _rms(eb, idx))))


def bias_over_std(e):
    return float(np.max(np.abs(e.mean(axis=0)) / e.std(axis=0, ddof=1)))


# ------------------------------------------------------------------ one cell
def window_crlb(case, model, windows=USED):
    """CRLB relative std of one window (initial state as nuisance) at sigma = 1: the
    variance averaged over ``windows``."""
    import msd_casadi as msd

    var = []
    for a, b in [case.bounds()[w] for w in windows]:
        cb = msd.crlb(model, case.theta, case.t[a:b] - case.t[a], case.u[a:b], case.Z[a], 1.0)
        var.append(cb["std"] ** 2)
    return np.sqrt(np.mean(var, axis=0)) / np.abs(case.theta)


def run_seeds(case, T, sigma, seeds, methods, model):
    """Every method on every seed's record: relative errors (rows: seed x window),
    info, seconds and the seeds left out."""
    errs = {m: [] for m in methods}
    info = {m: {} for m in methods}
    secs = dict.fromkeys(methods, 0.0)
    skipped = 0
    for seed in seeds:
        y = case.x + sigma * np.random.default_rng(seed).standard_normal(case.x.shape)
        t0 = time.perf_counter()
        start, _ = METHODS["default"](case.t, y, case.u, T, windows=USED)
        secs["default"] += time.perf_counter() - t0
        if not all(np.all(np.isfinite(th)) for th in start):
            skipped += 1
            continue
        for m in methods:
            t0 = time.perf_counter()
            if m == "default":
                ests, extra = start, {}
            else:
                try:
                    ests, extra = METHODS[m](
                        case.t, y, case.u, T, windows=USED, start=start, model=model, sigma=sigma
                    )
                except Exception:  # a failure is counted, the benchmark goes on
                    ests, extra = [np.full(case.theta.size, np.nan)] * len(USED), {}
            secs[m] += time.perf_counter() - t0
            errs[m] += [th / case.theta - 1 for th in ests]
            for k, v in extra.items():
                info[m].setdefault(k, []).extend(v)
    return errs, info, secs, skipped


def run_cell(case, T, sigma, seeds, methods, crlb_rel, log=print):
    """The figures of one (case, T, sigma) cell."""
    import msd_casadi as msd

    model = msd.chain(case.n)
    skip = [m for m in methods if sigma * crlb_rel.max() > SKIP_ABOVE.get(m, np.inf)]
    methods = [m for m in methods if m not in skip]
    errs, info, secs, skipped = run_seeds(case, T, sigma, seeds, methods, model)
    E = {m: np.asarray(errs[m]).reshape(-1, case.theta.size) for m in methods}
    ok = np.all([np.all(np.isfinite(E[m]), axis=1) for m in methods], axis=0)
    G = cases.groups(case.n)
    idx = _boot_index(int(ok.sum()))
    cell = dict(
        case=case.name,
        T=T,
        sigma=sigma,
        seeds=len(seeds),
        skipped_seeds=skipped,
        estimates=int(ok.sum()),
        crlb_rel={g: float((sigma * crlb_rel[s]).max()) for g, s in G.items()},
        methods={},
        pairs={},
        not_run=skip,
    )
    for m in methods:
        e = E[m][ok]
        cell["methods"][m] = dict(
            crlb=crlb_figures(e, sigma * crlb_rel, G, idx),
            bias_over_std=bias_over_std(e),
            failed=int(np.sum(~np.all(np.isfinite(E[m]), axis=1))),
            ms_per_window=1e3 * secs[m] / max(len(errs[m]), 1),
            info={k: [float(x) for x in v] for k, v in info[m].items()},
        )
    for i, a in enumerate(methods):
        for b in methods[i + 1 :]:
            cell["pairs"][f"{a}/{b}"] = pair_ratio(E[a][ok], E[b][ok], G, idx)
    log(
        f"n: {case.name} T={T:g} sigma={sigma:g}: "
        + "; ".join(
            f"{m} " + "/".join(f"{v['crlb'][g]['ratio']:.2f}" for g in G)
            for m, v in cell["methods"].items()
        )
    )
    return cell


# ------------------------------------------------------------------ the section
def run_all(cfg, methods, log=print):
    """Every cell of ``cfg`` (cases, windows, sigmas, seeds)."""
    import msd_casadi as msd

    out = []
    for name in cfg["cases"]:
        for T in cfg["windows"]:
            case = cases.make_case(name, T)
            crlb_rel = window_crlb(case, msd.chain(case.n))
            for sigma in cfg["sigmas"]:
                if (name, T, sigma) in cfg.get("skip", ()):
                    log(f"n: {name} T={T:g} sigma={sigma:g} left out (FULL['skip'])")
                    continue
                seeds = range(1, cfg["seeds"] + 1)
                out.append(run_cell(case, T, sigma, seeds, methods, crlb_rel, log))
    return out


def _fmt_crlb(c):
    return " / ".join(f"{c[g]['ratio']:.2f} +- {c[g]['boot_std']:.2f}" for g in c)


def _fmt_info(v):
    it = v["info"].get("iterations")
    if not it:
        return ""
    conv = v["info"].get("converged")
    bad = "" if conv is None or all(conv) else f", {len(conv) - int(sum(conv))} not converged"
    jac = v["info"].get("jacobians")
    jac = f", {np.mean(jac):.1f} Jacobians" if jac else ""
    return f"; iterations {np.mean(it):.1f} ({int(min(it))}-{int(max(it))}{bad}{jac})"


def add_rows(tab, cells, quick):
    """The table rows of section n."""
    for c in cells:
        where = f"{c['case']}, T = {c['T']:g} s, sigma = {c['sigma']:g} m"
        n_est = f"{c['estimates']} estimates: {c['seeds']} seeds x windows 3-5"
        if c["skipped_seeds"]:
            n_est += f", {c['skipped_seeds']} seeds not ready"
        tab.add(
            "n",
            f"{where}: CRLB rel. std of one window, worst m / c / k",
            " / ".join(f"{v:.2g}" for v in c["crlb_rel"].values())
            + (f" (not run here: {', '.join(c['not_run'])}; SKIP_ABOVE)" if c["not_run"] else ""),
        )
        for m, v in c["methods"].items():
            lim = TARGETS.get(m)
            worst = max(x["ratio"] for x in v["crlb"].values())
            tab.add(
                "n",
                f"{where}: {LABELS.get(m, m)} / CRLB, worst m / c / k ({n_est})",
                f"{_fmt_crlb(v['crlb'])}; b/s {v['bias_over_std']:.2f}{_fmt_info(v)}; "
                f"{v['ms_per_window']:.0f} ms/window"
                + (f"; {v['failed']} failed" if v["failed"] else ""),
                f"<= {lim:g}" if lim else "",
                None if (lim is None or quick) else worst <= lim,
            )
        tab.add(
            "n",
            f"{where}: RMS ratios a / b (max over m, c, k), +- paired bootstrap std",
            "; ".join(f"{k} {r:.2f} +- {s:.2f}" for k, (r, s) in c["pairs"].items()),
        )


def efficient_figures(tab, results, quick, log=print, cfg=None, methods=None):
    """Section n: add rows to the bench table and raw figures to results."""
    cfg = cfg or (QUICK if quick else FULL)
    methods = list(methods or METHODS)
    if methods[0] != "default":  # the default's estimates are every batch method's start
        methods = ["default"] + [m for m in methods if m != "default"]
    t0 = time.perf_counter()
    cells = run_all(cfg, methods, log)
    total = time.perf_counter() - t0
    add_rows(tab, cells, quick)
    tab.add(
        "n",
        f"section n wall time ({len(cells)} cells, {cfg['seeds']} seeds, methods "
        + ", ".join(methods)
        + (f"; left out for time: {cfg['skip']}" if cfg.get("skip") else "")
        + ")",
        f"{total:.0f} s",
    )
    results["efficient"] = dict(
        config={k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()},
        seconds=total,
        cells=cells,
    )
    return cells


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: T = 0.5 s, 1e-4 m, 3 seeds")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--cases", default=None)
    ap.add_argument("--windows", default=None)
    ap.add_argument("--sigmas", default=None)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--out", default=None, help="write the raw figures (JSON) here")
    a = ap.parse_args(argv)
    cfg = dict(QUICK if a.quick else FULL)
    if a.seeds:
        cfg["seeds"] = a.seeds
    for key, conv in (("cases", str), ("windows", float), ("sigmas", float)):
        if getattr(a, key):
            cfg[key] = tuple(conv(v) for v in getattr(a, key).split(","))
            cfg["skip"] = ()  # the cells asked for are run
    from run import Table

    tab, results = Table(), {}
    print("# " + " ".join(["python", "benchmarks/efficient_bench.py", *sys.argv[1:]]))
    efficient_figures(
        tab,
        results,
        a.quick,
        log=lambda m: print(m, flush=True),
        cfg=cfg,
        methods=a.methods.split(","),
    )
    print(tab.render())
    if a.out:
        import json

        Path(a.out).write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
