import numpy as np
import pytest

from msd_casadi import BENCHMARK_THETA, benchmark_record


@pytest.fixture(scope="session")
def bench_1s():
    """Noise-free 6-DOF benchmark record, 1 s at h = 1e-4 s."""
    return benchmark_record(duration=1.0)


def max_rel(a, b):
    return float(np.max(np.abs(np.asarray(a) / np.asarray(b) - 1)))


@pytest.fixture(scope="session")
def theta6():
    return BENCHMARK_THETA.copy()
