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
#: True parameters of the 6-DOF benchmark chain, ``[m1..m6, c1..c6, k1..k7]`` (SI units).
BENCHMARK_THETA = np.array(BENCHMARK_MASSES + BENCHMARK_DAMPERS + BENCHMARK_SPRINGS)

#: Standard deviations of the benchmark's random initial state.
INITIAL_POSITION_STD = 1e-3  # m
INITIAL_VELOCITY_STD = 1e-2  # m/s


def benchmark_theta(n: int = 6) -> np.ndarray:
    """True parameters of the 6-DOF benchmark chain.

    Parameters
    ----------
    n : int, default 6
        Number of carriages; only 6 is defined.

    Returns
    -------
    numpy.ndarray (19,)
        A copy of :data:`BENCHMARK_THETA`, ``[m1..m6, c1..c6, k1..k7]``.

    Raises
    ------
    InputError
        For ``n != 6`` (use :func:`random_chain_theta`).
    """
    if n != 6:
        raise InputError("the benchmark case has 6 DOF; use random_chain_theta for other n")
    return BENCHMARK_THETA.copy()


def random_chain_theta(n: int, seed: int = 0) -> np.ndarray:
    """Random but physically plausible parameters of an n-carriage chain.

    Parameters
    ----------
    n : int
        Number of carriages.
    seed : int, default 0
        Seed of the uniform draws.

    Returns
    -------
    numpy.ndarray (p,)
        In the order of :func:`~msd_casadi.model.chain`'s names:
        ``[m1..mn, c1..cn, k1..k(n+1)]`` (``p = 3n + 1``), or ``[m1, c1, k1]``
        for ``n = 1``; masses uniform in 0.5-2 kg, dampers in 0.5-3 N s/m,
        springs in 500-1500 N/m.

    Examples
    --------
    >>> from msd_casadi.plant import random_chain_theta
    >>> random_chain_theta(2, seed=1).round(3).tolist()
    [1.268, 1.926, 0.86, 2.872, 811.831, 923.326, 1327.703]
    >>> random_chain_theta(1, seed=1).round(3).tolist()
    [1.268, 2.876, 644.16]
    """
    rng = np.random.default_rng(seed)
    springs = n + 1 if n >= 2 else 1
    return np.concatenate(
        [rng.uniform(0.5, 2.0, n), rng.uniform(0.5, 3.0, n), rng.uniform(500.0, 1500.0, springs)]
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
    changes=(),
    sensors=None,
) -> Record:
    """Simulate the benchmark experiment.

    Each force is a sum of five unit sines log-spaced in 0.5-20 Hz with
    phases seeded by ``seed`` (:func:`multisine`); the initial state is
    small and random (also from ``seed``; standard deviations
    :data:`INITIAL_POSITION_STD` and :data:`INITIAL_VELOCITY_STD`).  The
    plant is driven by the smooth multisine, approximated by a first-order
    hold on a grid ``oversample`` times finer than ``dt``.

    Parameters
    ----------
    duration : float, default 1
        Length of the record, s (at least ``2 dt``).
    dt : float, default 1e-4
        Sample time, s.
    noise_y : float, default 0
        Standard deviation of white noise on the recorded positions, m.
    noise_u : float, default 0
        Standard deviation of white noise on the recorded forces, N (the
        plant receives the noise-free forces).
    seed : int, default 0
        Seed of the excitation phases and of the initial state.
    n : int, default 6
        Number of carriages of the chain.
    theta : array_like (p,), optional
        True parameters of ``chain(n)`` (``p = 3n + 1``, 3 for ``n = 1``);
        default :data:`BENCHMARK_THETA` (needed for ``n != 6``, e.g.
        :func:`random_chain_theta`).
    noise_seed : int, optional
        Seed of the noise (default ``seed``).
    oversample : int, default 8
        Grid refinement of the force's first-order hold.
    changes : sequence of Change, optional
        Parameter changes during the record (:class:`Change`), e.g.
        ``[Change("k3", -0.05, at=25.0)]``; see :func:`simulate`.
    sensors : str or sequence of str, optional
        What measures each carriage (:meth:`~msd_casadi.model.Model.with_sensors`,
        e.g. ``"aaaaaa"``): ``y`` is then those signals (noise ``noise_y`` in
        their units), ``x`` and ``v`` the positions and velocities.  Default:
        positions.

    Returns
    -------
    Record
        ``round(duration / dt) + 1`` samples from ``t = 0``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> rec = msd.benchmark_record(duration=0.01)
    >>> rec.t.shape, rec.y.shape, rec.u.shape, rec.dt
    ((101,), (101, 6), (101, 6), 0.0001)
    """
    if duration <= 0 or dt <= 0 or duration < 2 * dt:
        raise InputError(f"need duration >= 2 dt > 0, got duration={duration}, dt={dt}")
    model = chain(n) if sensors is None else chain(n).with_sensors(sensors)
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
        changes=changes,
    )
