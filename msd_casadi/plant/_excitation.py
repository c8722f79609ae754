"""Excitation signals of identification experiments."""

from __future__ import annotations

import numpy as np

from ..errors import InputError, as_floats, is_number

__all__ = ["multisine"]


def multisine(
    t,
    n_channels: int,
    n_sines: int = 5,
    f_min: float = 0.5,
    f_max: float = 20.0,
    amplitude: float = 1.0,
    seed: int | None = 0,
) -> np.ndarray:
    """Multisine excitation: a sum of sines per channel with seeded random phases.

    Parameters
    ----------
    t : array_like (N,)
        Times, s.
    n_channels : int
        Number of channels (forces).
    n_sines : int, default 5
        Sines per channel.
    f_min, f_max : float, default 0.5 and 20
        Lowest and highest frequency, Hz; the frequencies are log-spaced
        between them, the same for every channel.
    amplitude : float, default 1
        Amplitude of every sine (N for a force).
    seed : int or None, default 0
        Seed of the phases (uniform in [0, 2 pi), one per sine and channel).

    Returns
    -------
    numpy.ndarray (N, n_channels)
        The signals at ``t``.

    Examples
    --------
    >>> from msd_casadi.plant import multisine
    >>> multisine([0.0, 0.01], 2).round(4).tolist()
    [[-0.3297, -2.8013], [1.2924, -2.121]]
    """
    if not (is_number(n_channels) and int(n_channels) == n_channels and n_channels >= 1):
        raise InputError(f"multisine needs an integer n_channels >= 1, got {n_channels!r}")
    if not (
        is_number(n_sines)
        and int(n_sines) == n_sines
        and n_sines >= 1
        and is_number(f_min)
        and is_number(f_max)
        and 0 < f_min <= f_max
    ):
        raise InputError(
            f"multisine needs an integer n_sines >= 1 and 0 < f_min <= f_max, "
            f"got n_sines={n_sines!r}, f_min={f_min!r}, f_max={f_max!r}"
        )
    n_channels, n_sines = int(n_channels), int(n_sines)
    t = as_floats(t, "t").reshape(-1)
    freqs = np.geomspace(f_min, f_max, n_sines)
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0.0, 2 * np.pi, size=(n_channels, n_sines))
    out = np.zeros((t.size, n_channels))
    for j, f in enumerate(freqs):  # one sine at a time: memory N x n_channels
        out += np.sin(2 * np.pi * f * t[:, None] + phases[None, :, j])
    return amplitude * out
