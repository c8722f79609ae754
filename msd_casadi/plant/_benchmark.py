"""The 6-DOF benchmark case kept as the package's default example."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..model import chain
from ._excitation import multisine
from ._simulate import Record, simulate

__all__ = ["BENCHMARK_THETA", "benchmark_theta", "benchmark_record", "random_chain_theta"]

#: Masses (kg), dampers (N s/m) and springs (N/m) of the 6-DOF benchmark chain.
BENCHMARK_MASSES = [1.0, 1.2, 0.9, 1.1, 1.3, 0.8]
BENCHMARK_DAMPERS = [2.0, 1.5, 2.5, 1.0, 3.0, 2.0]
BENCHMARK_SPRINGS = [1000.0, 1200.0, 900.0, 1100.0, 1300.0, 800.0, 1000.0]
BENCHMARK_THETA = np.array(BENCHMARK_MASSES + BENCHMARK_DAMPERS + BENCHMARK_SPRINGS)

#: Standard deviations of the benchmark's random initial state.
INITIAL_POSITION_STD = 1e-3  # m
INITIAL_VELOCITY_STD = 1e-2  # m/s


def benchmark_theta(n: int = 6) -> np.ndarray:
    """True parameters ``[m, c, k]`` of the benchmark chain (n = 6 only)."""
    if n != 6:
        raise InputError("the benchmark case has 6 DOF; use random_chain_theta for other n")
    return BENCHMARK_THETA.copy()


def random_chain_theta(n: int, seed: int = 0) -> np.ndarray:
    """Random but physically plausible chain parameters for n carriages:
    masses 0.5-2 kg, dampers 0.5-3 N s/m, springs 500-1500 N/m."""
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [rng.uniform(0.5, 2.0, n), rng.uniform(0.5, 3.0, n), rng.uniform(500.0, 1500.0, n + 1)]
    )


def benchmark_record(
    duration: float = 1.0,
    dt: float = 1e-4,
    noise_y: float = 0.0,
    noise_u: float = 0.0,
    seed: int = 0,
    n: int = 6,
    theta=None,
    noise_seed: int | None = None,
    oversample: int = 8,
) -> Record:
    """Simulate the benchmark experiment.

    Each force is a sum of five unit sines log-spaced in 0.5-20 Hz with
    phases seeded by ``seed``; the initial state is small and random (also
    from ``seed``); noise is drawn from ``noise_seed`` (default ``seed``).
    For ``n != 6`` pass ``theta`` (e.g. :func:`random_chain_theta`).
    The plant is driven by the smooth multisine, approximated by a
    first-order hold on a grid ``oversample`` times finer than ``dt``.
    """
    if duration <= 0 or dt <= 0 or duration < 2 * dt:
        raise InputError(f"need duration >= 2 dt > 0, got duration={duration}, dt={dt}")
    model = chain(n)
    th = benchmark_theta(n) if theta is None else np.asarray(theta, dtype=float)
    N = int(round(duration / dt)) + 1
    t = np.arange(N) * dt
    rng = np.random.default_rng(seed + 1_000_003)
    x0 = np.concatenate(
        [
            INITIAL_POSITION_STD * rng.standard_normal(n),
            INITIAL_VELOCITY_STD * rng.standard_normal(n),
        ]
    )
    return simulate(
        model,
        th,
        t,
        lambda tt: multisine(tt, n, seed=seed),
        x0=x0,
        noise_y=noise_y,
        noise_u=noise_u,
        seed=seed if noise_seed is None else noise_seed,
        oversample=oversample,
    )
