"""Which modulating function removes the initial conditions at least cost in noise.

A numpy prototype (not the package's code path): any phi(tau) with phi(0) = phi'(0) = 0 removes
the initial position and velocity from the filtered identity,

    a = s^2 G[phi x] - 2 s G[phi' x] + G[phi'' x],  b = s G[phi x] - G[phi' x],
    d = G[phi x],  q = G[phi u],  G = 1/(s + l)^3,

and this scans phi = 1 - (1 + a tau) e^(-a tau) over the rate a against the RLS + SVF peer of
section g on the same records (6-DOF benchmark, windows 0.2 / 0.5 / 2 s, sigma = 1e-5 / 1e-4 m,
seeds 1..20, unweighted rows).  The products phi^(r) x vary fast for large a, so the filters
run on a cubic-spline upsampling (8x) of the record with the exact first-order hold of
``peers.svf``; the package itself integrates with AM4 at the record's rate.  The package's
default is a = l (its figures: benchmarks/README.md).

    /tmp/venv0/bin/python benchmarks/modulation_study.py 0.5,1,1.5,2,3     # ~3 min
"""

from __future__ import annotations

import sys

import numpy as np
import peers
from scipy.interpolate import CubicSpline

DT = 1e-4
UP = 8


def modulated_fit(t, y, u, a, lam=peers.LAMBDA_SVF):
    n = y.shape[1]
    tt = t - t[0]
    tf = np.linspace(0, tt[-1], (tt.size - 1) * UP + 1)
    yf, uf = CubicSpline(tt, y)(tf), CubicSpline(tt, u)(tf)
    E = np.exp(-a * tf)
    phi, phi1, phi2 = 1 - (1 + a * tf) * E, a * a * tf * E, a * a * (1 - a * tf) * E
    W = np.hstack([phi[:, None] * yf, phi1[:, None] * yf, phi2[:, None] * yf, phi[:, None] * uf])
    G, sG, s2G = (Z[::UP] for Z in peers.svf(W, lam, DT / UP))
    X0, X1, X2, U0 = (slice(k * n, (k + 1) * n) for k in range(4))
    return peers.chain_least_squares(
        s2G[:, X0] - 2 * sG[:, X1] + G[:, X2],  # mass channel
        sG[:, X0] - G[:, X1],  # damping
        G[:, X0],
        G[:, U0],
    )  # spring, force


def main(argv):
    rates = [float(v) for v in (argv[0] if argv else "0.5,1,1.5,2,3").split(",")]
    lam = peers.LAMBDA_SVF
    recs, base = peers.records((0.2, 0.5, 2.0), (1e-5, 1e-4), range(1, 21))
    truth = np.asarray(base.theta)
    print("ratio of RMS error to the RLS + SVF peer's, m / c / k (max over each kind), 20 seeds")
    for (T, sig), rs in recs.items():
        er = peers.group_rms([peers.rls_svf_fit(t, y, u) / truth - 1 for t, y, u in rs])
        cells = []
        for af in rates:
            e = peers.group_rms([modulated_fit(t, y, u, af * lam) / truth - 1 for t, y, u in rs])
            cells.append(f"a = {af:g} l: " + "/".join(f"{e[k] / er[k]:.3f}" for k in "mck"))
        print(f"T = {T:g} s, sigma = {sig:g} m | " + " | ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
