"""The test cases of issue 11 (an estimator at the Cramer-Rao bound), one place for the
benchmarks (``efficient_bench.py``, section n; ``efficient_study.py``) and the tests
(``tests/test_srivc.py`` loads this file by path, as the tests load other benchmark scripts).

bench    ``benchmark_record`` (6 DOF, 10 kHz, multisines 0.5-20 Hz); modes 2.1-9.9 Hz, modal
         damping 1.5-6.8 %.  Its plant force is the multisine on an 8x finer grid; the CRLB and
         the output-error peers take the sampled force as linear between samples (a difference
         of order h^2, not visible at 1e-5 m and above).
hard     10 DOF, masses log-spaced 0.2-5 kg (25x) and springs 100-1e4 N/m (100x), both
         shuffled (seed 131), dampers to ground from local damping ratios, scaled so that the
         modal damping is 0.56-2.40 % (modes 0.86-29.2 Hz); forces Gaussian white noise
         through a 4th-order Butterworth low-pass at 60 Hz (seed 11), scaled to about 1 mm rms
         positions; 1 kHz sampling; the force is a sampled record (``msd.simulate``, linear
         between samples), so the output-error model and the CRLB are exact for it.

Both are one noise-free record of ``windows`` windows of length T (issue 11's protocol: 5);
noise is added by the user of the case (``sigma * default_rng(seed).standard_normal``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Case names.
CASES = ("bench", "hard")


def chain_matrices(theta, n):
    """M, C, K of the chain (numpy, by hand; the convention of ``msd.chain``)."""
    m, c, k = theta[:n], theta[n : 2 * n], theta[2 * n :]
    K = np.zeros((n, n))
    for i in range(n):
        K[i, i] = k[i] + k[i + 1]
        if i + 1 < n:
            K[i, i + 1] = K[i + 1, i] = -k[i + 1]
    return np.diag(m), np.diag(c), K


def groups(n):
    """Slices of the masses, dampers and springs of the n-DOF chain's theta."""
    return {"m": slice(0, n), "c": slice(n, 2 * n), "k": slice(2 * n, 3 * n + 1)}


def hard_theta(n=10, seed=131, scale=0.669):
    """Masses log-spaced 0.2-5 kg and springs 100-1e4 N/m, both shuffled; dampers to ground
    ``c_i = 2 zeta_i sqrt(K_ii m_i)``, zeta_i uniform 0.6-2.4 %, then all scaled by ``scale``:
    seed 131 (the narrowest modal damping of seeds 0-399) and the scale put the modal
    damping at 0.56-2.4 % (modes 0.86-29 Hz)."""
    rng = np.random.default_rng(seed)
    m = rng.permutation(np.geomspace(0.2, 5.0, n))
    k = rng.permutation(np.geomspace(100.0, 1e4, n + 1))
    _, _, K = chain_matrices(np.concatenate([m, np.zeros(n), k]), n)
    zeta = rng.uniform(0.006, 0.024, n)
    c = scale * 2 * zeta * np.sqrt(np.diag(K) * m)
    return np.concatenate([m, c, k])


def modal_summary(theta, n):
    """Natural frequencies (Hz) and modal damping ratios of the chain, by frequency."""
    M, C, K = chain_matrices(theta, n)
    m, c = np.diag(M), np.diag(C)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -K / m[:, None]
    A[n:, n:] = -np.diag(c / m)
    lam = np.linalg.eigvals(A)
    lam = lam[lam.imag > 0]
    wn = np.abs(lam)
    return np.sort(wn / 2 / np.pi), (-lam.real / wn)[np.argsort(wn)]


@dataclass
class Case:
    """One noise-free record of a case: ``n`` DOF, sample time ``dt``, true ``theta``,
    times ``t``, positions ``x`` (N, n), forces ``u`` (N, n), the states at the samples
    ``Z`` (N, 2n; the window's initial state for the CRLB) and the window's samples ``NT``."""

    name: str
    n: int
    dt: float
    theta: np.ndarray
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    Z: np.ndarray
    NT: int

    def bounds(self, windows=5):
        """``[(a, b)]``: window w is samples a..b-1 (consecutive windows share a sample)."""
        return [(w * self.NT, (w + 1) * self.NT + 1) for w in range(windows)]


def _hard_record(T, windows):
    from scipy.signal import butter, sosfilt

    import msd_casadi as msd

    n, dt = 10, 1e-3
    theta = hard_theta(n)
    N = int(round(windows * T / dt)) + 1
    t = np.arange(N) * dt
    rng = np.random.default_rng(11)
    sos = butter(4, 60.0, fs=1 / dt, output="sos")
    w = sosfilt(sos, rng.standard_normal((N + 2000, n)), axis=0)[2000:]
    u = w / w.std(axis=0)
    x0 = np.concatenate([1e-3 * rng.standard_normal(n), 1e-2 * rng.standard_normal(n)])
    rec = msd.simulate(msd.chain(n), theta, t, u, x0=x0)
    u = u * (1e-3 / rec.x.std())  # about 1 mm rms positions
    rec = msd.simulate(msd.chain(n), theta, t, u, x0=x0)
    return n, dt, theta, t, rec.x, u, x0


def make_case(name, T, windows=5) -> Case:
    """The noise-free record of ``windows`` windows of length ``T`` (s) of case ``name``."""
    import msd_casadi as msd
    from msd_casadi.analysis import OutputErrorModel

    if name == "bench":
        rec = msd.benchmark_record(duration=windows * T)
        n, dt, theta, t, x, u, x0 = 6, rec.dt, rec.theta, rec.t, rec.x, rec.u, rec.x0
    elif name == "hard":
        n, dt, theta, t, x, u, x0 = _hard_record(T, windows)
    else:
        raise ValueError(f"unknown case {name!r} (known: {', '.join(CASES)})")
    Z = OutputErrorModel(msd.chain(n), t, u).states(theta, x0)
    return Case(name, n, dt, theta, t, x, u, Z, int(round(T / dt)))
