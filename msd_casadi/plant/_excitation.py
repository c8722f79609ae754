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
    """Sum of ``n_sines`` sines per channel, log-spaced in [f_min, f_max] Hz,
    each of the given amplitude with seeded random phases.  Returns (N, n_channels)."""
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
