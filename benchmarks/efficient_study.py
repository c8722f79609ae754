"""Issue 11, research step: prototypes of an estimator at the Cramer-Rao bound.

Standalone (not part of ``make bench``)::

    python benchmarks/efficient_study.py --quick          # smoke run, < 2 minutes
    python benchmarks/efficient_study.py [--seeds 20] [--cases bench,hard]
        [--windows 0.2,0.5,2] [--sigmas 1e-5,1e-4] [--out FILE.json]

Protocol (issue 11, "Targets"): one noise-free record of 5 windows of length T
per case, noise ``sigma * default_rng(seed).standard_normal`` added per seed;
every method reports one estimate per window; the figures use windows 3-5.
Per parameter, the RMS relative error over seeds x windows 3-5 is divided by
the CRLB of one window of length T with the initial state as nuisance
(``msd_casadi.crlb`` at the true state at the window's start; its variance
averaged over windows 3-5); the figure of a group (masses, dampers, springs)
is the worst parameter of the group.  Bias/std: ``|mean error| / std`` over
the same estimates, worst parameter.

Methods
-------
alg      ``AlgebraicEstimator(window=T)`` (the package's default settings),
         streamed over the whole record; each window's own estimate.
refine   ``msd_casadi.analysis.refine`` (output-error Gauss-Newton, exact Jacobian) from
         that window's ``alg``: the batch reference an on-line method can aim at.
rls      RLS + SVF peer of ``peers.py`` (1/(s + 2 pi 10)^3, initial-condition
         regressors), batch on each window.
sriv     Batch MIMO SRIVC (simplified refined instrumental variables) on each
         window, iterated ``--iters`` times from that window's ``alg``.
         The prefilter is the estimate's own inverse dynamics
         ``P_hat(s)^-1 = (M_hat s^2 + C_hat s + K_hat)^-1`` (a matrix filter):
         the filtered regressor column of parameter j is
         ``P_hat^-1 [dP/dtheta_j y]`` (for a mass: the acceleration of the
         estimated model driven by the force y_i at carriage i; for a damper
         its velocity; for a spring the positions driven by dK/dk_j y), so that
         ``sum_j theta_j phi_j = P_hat^-1 P y = y``; the right-hand side is
         ``P_hat^-1 u`` (the estimated model's zero-state response) and the
         window's initial state enters through the free response of the
         estimated model, 2n nuisance columns, which span the initial-condition
         term ``P_hat^-1 (M (s x0 + v0) + C x0)`` *exactly* for any theta_hat
         (M, C diagonal).  With theta_hat = theta the equation error is the
         white position noise itself: this is the MIMO analogue of SISO SRIVC's
         1/A(s) filter, and the instruments (the same columns built from the
         auxiliary model's output x_hat, with its least-squares initial state)
         are the negative output sensitivities, so the fixed point is the
         output-error (ML) estimate to first order.
sriv_d   The same with a per-carriage (diagonal) prefilter
         ``1 / (m_i s^2 + c_i s + k_i + k_{i+1})`` on row i: the regressor
         keeps the chain's 4 nonzeros per row (cost linear in n), 2 nuisance
         columns per row (the filter's own free response), instruments from
         the full MIMO auxiliary model.  The equation error is then coloured
         (the neighbours' noise through a lightly damped resonator).
stream   Window to window, one IV step per window (fixed cost per sample):
         window 1 is ``alg``; window w >= 2 is one ``sriv`` step on its own
         data with the prefilter and auxiliary model of window w-1's estimate,
         the auxiliary model's state at the window start carried from window
         w-1 (its fitted initial state propagated through window w-1).
         Window 2 is a warm-up: it only fits the auxiliary model's state (with window 1's
         estimate as the model) and reports its own ``alg``; IV steps from window 3.
stream_d The same with the diagonal prefilter.
sriv_dec ``sriv`` on decimated data: y and u both through the same trailing moving average
         of D + 1 samples (causal, as on-line; a centred one padded with zeros spoiled the
         record's last window) (``--decimate``, default 10), then every D-th sample, the window's
         sriv at the sample time D h (the same LTI filter on y and u leaves the model between
         them unchanged), except the force's zero-state response x_u, computed at the fine rate
         (the force's interpolation between coarse samples biased a first try by 80-100x the
         bound; y's interpolation cancels exactly).  Fine-rate work: the moving averages and
         the auxiliary model (8 n^2 per sample); the filter banks and the normal equations at
         1/D.
         The question: does the IV part keep its accuracy at 1/D of the cost?
stream0  ``stream`` without the warm-up: window 2 takes an IV step with the auxiliary model
         started from rest (the first version; it fails, see benchmarks/README.md).

The filters are exact first-order-hold discretisations (the signals are taken
linear between samples, as the simulator and the CRLB take the force), run in
the modal basis of the continuous model (``scipy.signal.lfilter`` per mode).

Cases
-----
bench    ``benchmark_record`` (6 DOF, 10 kHz, multisines 0.5-20 Hz).
hard     10 DOF, masses 0.2-5 kg (25x), springs 100-1e4 N/m (100x), dampers
         to ground giving modal damping about 0.6-2.4 %, band-limited white
         noise forces (Gaussian, 4th-order Butterworth low-pass at 60 Hz, scaled
         to about 1 mm rms positions), 1 kHz sampling, the force as a sampled
         record (so the output-error model and the CRLB are exact).
Both are defined in ``benchmarks/cases.py`` (shared with section n and the tests).  The
batch SRIVC peer of ``make bench`` (``peers.srivc_fit``, iterated to convergence) is the
cleaned-up form of ``sriv`` here; this script keeps the prototypes as they were measured.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import cases  # noqa: E402 (beside this file)
from cases import hard_theta, modal_summary  # noqa: E402, F401 (the study's cases)

GROUPS3 = ("m", "c", "k")


# ------------------------------------------------------------------ the chain
def chain_mats(theta, n):
    """m, c (the diagonals of M and C) and K of the chain: peers.chain_matrices."""
    import peers

    M, C, K = peers.chain_matrices(theta, n)
    return np.diag(M), np.diag(C), K


def spring_drive(sig, j):
    """dK/dk_j x for x = sig (N, n): spring j joins carriages j-1 and j (0-based j; 0 and n
    are the ground springs)."""
    N, n = sig.shape
    d = sig[:, j] if j < n else 0.0
    d = d - (sig[:, j - 1] if j > 0 else 0.0)  # x_j - x_{j-1}
    out = np.zeros((N, n))
    if j < n:
        out[:, j] = d
    if j > 0:
        out[:, j - 1] = -d
    return out


groups = cases.groups


# ------------------------------------------------------------------ filters
class ModalFilter:
    """Exact FOH filter through ``m x'' + c x' + K x = w`` (m, c vectors), zero state at the
    first sample; modal form of the continuous system (all modes underdamped: one of each
    conjugate pair is propagated, the real part doubled)."""

    def __init__(self, m, c, K, dt):
        n = m.size
        self.n, self.dt, self.m, self.c, self.K = n, dt, m, c, K
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, :n] = -K / m[:, None]
        A[n:, n:] = -np.diag(c / m)
        lam, V = np.linalg.eig(A)
        keep = lam.imag >= 0  # one of each conjugate pair (weight 2), real modes (weight 1)
        Vi = np.linalg.inv(V)
        self.nm = int(keep.sum())
        self.lam = lam[keep]
        self.V = V[:, keep] * np.where(lam[keep].imag > 0, 2.0, 1.0)[None, :]
        self.Bm = Vi[keep][:, n:] / m[None, :]  # modal input (modes x n forces)
        self.Vi0 = Vi[keep]  # modal coordinates of an initial state
        ed = np.exp(self.lam * dt)
        self.ed = ed
        em1 = np.expm1(self.lam * dt)
        self.g1 = em1 / self.lam
        self.g2 = (em1 - self.lam * dt) / (self.lam**2 * dt)

    def run(self, W, acc=False, eta0=None):
        """W (N, n, S) forces of S simulations -> pos, vel (N, n, S) [, acc]."""
        N, n, S = W.shape
        d = np.einsum("rn,kns->krs", self.Bm, W)  # (N, n modes, S)
        seq = np.zeros((N, self.nm, S), dtype=complex)
        seq[1:] = self.g1[None, :, None] * d[:-1] + self.g2[None, :, None] * (d[1:] - d[:-1])
        if eta0 is not None:
            seq[0] = eta0
        eta = np.empty_like(seq)
        for r in range(self.nm):
            eta[:, r, :] = lfilter([1.0], [1.0, -self.ed[r]], seq[:, r, :], axis=0)
        z = np.einsum("xr,krs->kxs", self.V, eta).real
        pos, vel = z[:, :n], z[:, n:]
        if not acc:
            return pos, vel
        a = (W - self.c[None, :, None] * vel - np.einsum("ij,kjs->kis", self.K, pos)) / self.m[
            None, :, None
        ]
        return pos, vel, a

    def free(self, N):
        """Positions of the free response from the 2n unit initial states (N, n, 2n)."""
        pw = self.ed[None, :] ** np.arange(N)[:, None]  # (N, n modes)
        return np.einsum("xr,kr,rl->kxl", self.V[: self.n], pw, self.Vi0).real

    def state_end(self, u, z0):
        """State at the last sample from z0 under the force record u (N, n)."""
        eta0 = self.Vi0 @ z0
        pos, vel = self.run(u[:, :, None], eta0=eta0[:, None])
        return np.concatenate([pos[-1, :, 0], vel[-1, :, 0]])


def _solve(G, g):
    d = np.sqrt(np.abs(np.diag(G)))
    d[d == 0] = 1.0
    return np.linalg.solve(G / np.outer(d, d), g / d) / d


# ------------------------------------------------------------------ SRIVC, MIMO prefilter
def aux_output(theta, u, dt, y=None, z0=None, xu=None):
    """Auxiliary model: zero-state response xu (or the one given), free-response matrix F, and
    the output x_hat with the initial state z0 (given, or least squares on y)."""
    n = y.shape[1] if u is None else u.shape[1]
    m, c, K = chain_mats(theta, n)
    f = ModalFilter(m, c, K, dt)
    if xu is None:
        xu = f.run(u[:, :, None])[0][..., 0]
    F = f.free(xu.shape[0])
    if z0 is None:
        z0 = np.linalg.lstsq(F.reshape(-1, 2 * n), (y - xu).ravel(), rcond=None)[0]
    return f, xu, F, xu + F @ z0, z0


def mimo_columns(f, sig):
    """Filtered regressor P_hat^-1 [dP/dtheta_j sig], all j: (N, n, p)."""
    N, n = sig.shape
    W = np.zeros((N, n, 2 * n + 1))
    for i in range(n):
        W[:, i, i] = sig[:, i]
    for j in range(n + 1):
        W[:, :, n + j] = spring_drive(sig, j)
    pos, vel, acc = f.run(W, acc=True)
    return np.concatenate([acc[..., :n], vel[..., :n], pos[..., n:]], axis=2)


def sriv_step(theta, y, u, dt, z0=None, xu=None):
    """One MIMO SRIVC iteration: returns the new theta and the fitted initial state (of the
    filter model theta) of the window.  ``xu``: the zero-state response to the force, if
    computed elsewhere (sriv_dec: at the fine rate)."""
    n = y.shape[1]
    p = 3 * n + 1
    f, xu, F, xh, z0 = aux_output(theta, u, dt, y, z0, xu)
    Phi = np.concatenate([mimo_columns(f, y), -F], axis=2)
    Z = np.concatenate([mimo_columns(f, xh), F], axis=2)
    G = np.einsum("knp,knq->pq", Z, Phi)
    g = np.einsum("knp,kn->p", Z, xu)
    w = _solve(G, g)
    return w[:p], w[p:], f, xu, F


def physical(theta, n):
    """The prefilter needs a stable model: masses and springs made positive (abs), dampers
    at least 0.1 % of critical (locally); the number of entries changed is counted."""
    th = np.abs(theta)
    m, c, K = chain_mats(th, n)
    cmin = 2e-3 * np.sqrt(np.diag(K) * m)
    PHYSICAL_FIXES[0] += int(np.sum(theta <= 0) + np.sum(th[n : 2 * n] < cmin))
    th[n : 2 * n] = np.maximum(th[n : 2 * n], cmin)
    return th


PHYSICAL_FIXES = [0]


def sriv_batch(theta0, y, u, dt, iters):
    th = theta0
    for _ in range(iters):
        th = sriv_step(physical(th, y.shape[1]), y, u, dt)[0]
    return th


def dec_batch(theta0, y_fine, u_fine, dt, D, iters):
    """sriv on every D-th sample of (averaged) y; the force's response x_u from the fine-rate
    auxiliary model (the force's interpolation between coarse samples is what would bias it;
    y's cancels, P_hat^-1 P = I)."""
    n = y_fine.shape[1]
    th = theta0
    for _ in range(iters):
        th = physical(th, n)
        m, c, K = chain_mats(th, n)
        xu = ModalFilter(m, c, K, dt).run(u_fine[:, :, None])[0][::D, :, 0]
        th = sriv_step(th, y_fine[::D], None, dt * D, xu=xu)[0]
    return th


# ------------------------------------------------------------------ SRIVC, diagonal prefilter
def diag_step(theta, y, u, dt, z0=None):
    """One SRIVC iteration with the per-carriage prefilter 1/(m_i s^2 + c_i s + K_ii) on row i
    (the n filters run as one decoupled system)."""
    N, n = y.shape
    p = 3 * n + 1
    m, c, K = chain_mats(theta, n)
    _, _, _, xh, _ = aux_output(theta, u, dt, y, z0)
    fd = ModalFilter(m, c, np.diag(np.diag(K)), dt)
    Fd = fd.free(N)  # (N, n, 2n): row i sees its own two filter states only

    def rows(sig):
        W = np.zeros((N, n, 3))
        W[:, :, 0] = sig
        W[:, 1:, 1] = sig[:, :-1]  # x_{i-1} through filter i
        W[:, :-1, 2] = sig[:, 1:]  # x_{i+1} through filter i
        pos, vel, acc = fd.run(W, acc=True)
        R = np.zeros((N, n, p + 2 * n))
        ii = np.arange(n)
        R[:, ii, ii] = acc[:, :, 0]
        R[:, ii, n + ii] = vel[:, :, 0]
        R[:, ii, 2 * n + ii] = pos[:, :, 0] - pos[:, :, 1]
        R[:, ii, 2 * n + ii + 1] = pos[:, :, 0] - pos[:, :, 2]
        return R

    Ry, Rx = rows(y), rows(xh)
    Ry[:, :, p:] = -Fd
    Rx[:, :, p:] = Fd
    uf = fd.run(u[:, :, None])[0][..., 0]
    G = np.einsum("knp,knq->pq", Rx, Ry)
    g = np.einsum("knp,kn->p", Rx, uf)
    return _solve(G, g)[:p]


def diag_batch(theta0, y, u, dt, iters):
    th = theta0
    for _ in range(iters):
        th = diag_step(physical(th, y.shape[1]), y, u, dt)
    return th


# ------------------------------------------------------------------ streaming
def stream(thetas_alg, wins, dt, diag=False, warmup=True):
    """Window to window: one IV step per window from the previous window's estimate; the
    auxiliary model's state at the window start carried over.  ``wins``: [(y, u)] per
    window, consecutive (the last sample of one is the first of the next).

    ``warmup`` (the default, "stream"): window 2 only fits the auxiliary model's state (least
    squares with window 1's estimate as the model, accumulated on-line and solved at the
    window's end) and reports its own algebraic estimate; the IV steps start in window 3.
    Without it ("stream0"), window 2 already takes an IV step with the auxiliary model
    started from rest, which is what went wrong (see benchmarks/README.md)."""
    out = [thetas_alg[0]]
    th = thetas_alg[0]
    z_start = None  # auxiliary model state at the window start (unknown at first)
    for w in range(1, len(wins)):
        y, u = wins[w]
        n = y.shape[1]
        th = physical(th, n)
        if z_start is None and warmup:
            th_new = thetas_alg[w]
        else:
            z_aux = np.zeros(2 * n) if z_start is None else z_start
            th_new = (
                diag_step(th, y, u, dt, z0=z_aux) if diag else sriv_step(th, y, u, dt, z_aux)[0]
            )
        # the window's initial state for the carried auxiliary model: least squares with the
        # prefilter model (accumulated on-line, solved at the window's end), propagated to
        # the window's end
        f, _, _, _, z_fit = aux_output(th, u, dt, y)
        z_start = f.state_end(u, z_fit)
        th = th_new
        out.append(th)
    return out


# ------------------------------------------------------------------ peers
def rls_svf(t, y, u, dt):
    import peers

    return peers.rls_svf_fit(t, y, u)


# ------------------------------------------------------------------ cases
def make_case(name, T):
    """(model n, dt, theta, t, x (noise-free positions), u, states at the samples) of
    ``cases.make_case`` (the cases live in benchmarks/cases.py, shared with section n and
    the tests)."""
    c = cases.make_case(name, T)
    return c.n, c.dt, c.theta, c.t, c.x, c.u, c.Z


# ------------------------------------------------------------------ the study
def window_method(meth, model, t, y, u, theta0, dt, iters, sigma):
    """One window's estimate by a batch method, started from theta0 (the window's alg)."""
    if meth == "rls":
        return rls_svf(t, y, u, dt)
    if meth == "sriv":
        return sriv_batch(theta0, y, u, dt, iters)
    if meth == "sriv_d":
        return diag_batch(theta0, y, u, dt, iters)
    from msd_casadi.analysis import refine

    return refine(model, t, y, u, theta0, None, sigma).theta


def run_cell(case, T, sigmas, seeds, iters, methods, log, decimate=10):
    import msd_casadi as msd

    n, dt, theta, t, x, u, Z = make_case(case, T)
    model = msd.chain(n)
    NT = int(round(T / dt))
    bounds = [(w * NT, (w + 1) * NT + 1) for w in range(5)]
    res = {}
    for sig in sigmas:
        c0 = time.perf_counter()
        var = []
        for a, b in bounds[2:]:
            cb = msd.crlb(model, theta, t[a:b] - t[a], u[a:b], Z[a], noise_y=sig)
            var.append(cb["std"] ** 2)
        crlb_std = np.sqrt(np.mean(var, axis=0))
        t_crlb = time.perf_counter() - c0
        errs = {k: [] for k in methods}
        times = dict.fromkeys(methods, 0.0)
        counts = dict.fromkeys(methods, 0)
        skipped = 0
        PHYSICAL_FIXES[0] = 0
        for s in seeds:
            y = x + sig * np.random.default_rng(s).standard_normal(x.shape)
            c0 = time.perf_counter()
            est = msd.AlgebraicEstimator(window=T).fit(t, y, u, record_every=t.size, verdict=False)
            times["alg"] += time.perf_counter() - c0
            counts["alg"] += t.size
            alg = [w.theta for w in est.windows_[:5]]
            if not all(np.all(np.isfinite(th)) for th in alg):
                skipped += 1  # a window never ready: the seed is left out for every method
                continue
            wins = [(y[a:b], u[a:b]) for a, b in bounds]
            if "sriv_dec" in methods:  # trailing moving average of D + 1 samples, y and u alike
                ker = np.ones(decimate + 1) / (decimate + 1)
                ya = np.stack([np.convolve(c, ker)[: t.size] for c in y.T], axis=1)
                ua = np.stack([np.convolve(c, ker)[: t.size] for c in u.T], axis=1)
            for w in range(2, 5):
                if "alg" in methods:
                    errs["alg"].append(alg[w] / theta - 1)
                a, b = bounds[w]
                yw, uw = wins[w]
                tw, th0 = t[a:b] - t[a], alg[w]
                for meth in ("rls", "sriv", "sriv_d", "refine", "sriv_dec"):
                    if meth in methods:
                        c0 = time.perf_counter()
                        try:
                            if meth == "sriv_dec":
                                th = dec_batch(th0, ya[a:b], ua[a:b], dt, decimate, iters)
                            else:
                                th = window_method(meth, model, tw, yw, uw, th0, dt, iters, sig)
                        except Exception as exc:  # count it, keep going
                            log(f"  {meth} failed: {exc!r}")
                            th = np.full(theta.size, np.nan)
                        times[meth] += time.perf_counter() - c0
                        counts[meth] += b - a
                        errs[meth].append(th / theta - 1)
            for meth, diag, warm in (
                ("stream", False, True),
                ("stream_d", True, True),
                ("stream0", False, False),
            ):
                if meth in methods:
                    c0 = time.perf_counter()
                    st = stream(alg, wins, dt, diag=diag, warmup=warm)
                    times[meth] += time.perf_counter() - c0
                    counts[meth] += 4 * NT
                    errs[meth] += [th / theta - 1 for th in st[2:5]]
        cell = dict(
            crlb_rel=(crlb_std / np.abs(theta)).tolist(),
            t_crlb=t_crlb,
            skipped_seeds=skipped,
            physical_fixes=PHYSICAL_FIXES[0],
            methods={},
        )
        G = groups(n)
        for meth in methods:
            e = np.asarray(errs[meth])
            failed = int(np.sum(~np.all(np.isfinite(e), axis=1)))
            e = e[np.all(np.isfinite(e), axis=1)]
            rms = np.sqrt(np.mean(e**2, axis=0))
            ratio = rms / (crlb_std / np.abs(theta))
            bias = np.abs(e.mean(axis=0)) / e.std(axis=0, ddof=1)
            cell["methods"][meth] = dict(
                ratio={g: float(ratio[s].max()) for g, s in G.items()},
                worst={g: model.names[s][int(np.argmax(ratio[s]))] for g, s in G.items()},
                rms={g: float(rms[s].max()) for g, s in G.items()},
                bias_over_std=float(bias.max()),
                us_per_sample=1e6 * times[meth] / max(counts[meth], 1),
                n=int(e.shape[0]),
                failed=failed,
            )
        res[sig] = cell
        log(
            f"{case} T={T:g} sigma={sig:g} (CRLB {t_crlb:.1f} s, {skipped} seeds not ready, "
            f"{PHYSICAL_FIXES[0]} fixes): "
            + "; ".join(
                f"{k} "
                + "/".join(f"{v['ratio'][g]:.2f}" for g in GROUPS3)
                + f" b/s {v['bias_over_std']:.2f} {v['us_per_sample']:.1f}us"
                + (f" ({v['failed']} failed)" if v["failed"] else "")
                for k, v in cell["methods"].items()
            )
        )
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 seeds, T = 0.2 s, 1e-4 m")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--cases", default="bench,hard")
    ap.add_argument("--windows", default="0.2,0.5,2")
    ap.add_argument("--sigmas", default="1e-5,1e-4")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--decimate", type=int, default=10, help="D of sriv_dec")
    ap.add_argument("--methods", default="alg,rls,sriv,sriv_d,stream,stream_d")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.quick:
        a.seeds, a.windows, a.sigmas = 2, "0.2", "1e-4"
    windows = [float(v) for v in a.windows.split(",")]
    sigmas = [float(v) for v in a.sigmas.split(",")]
    methods = a.methods.split(",")
    if "alg" not in methods:
        methods.insert(0, "alg")
    print(f"# {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print("# " + " ".join(["python", "benchmarks/efficient_study.py", *sys.argv[1:]]))
    print("# figures: RMS rel. error / CRLB (worst m / c / k), |bias|/std worst, us/sample")
    for case in a.cases.split(","):
        if case == "hard":
            f, z = modal_summary(hard_theta(), 10)
            print(
                f"# hard: modes {f.min():.2f}-{f.max():.1f} Hz, damping "
                f"{100 * z.min():.2f}-{100 * z.max():.2f} %"
            )
    t0 = time.perf_counter()
    out = {}
    for case in a.cases.split(","):
        for T in windows:
            r = run_cell(
                case, T, sigmas, range(1, a.seeds + 1), a.iters, methods, print, a.decimate
            )
            out[f"{case} T={T:g}"] = {f"{s:g}": v for s, v in r.items()}
            if a.out:  # after every cell
                Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"# total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
