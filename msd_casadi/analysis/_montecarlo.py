"""Monte Carlo over noise realisations (and optionally parameter draws).

Run ``i`` of ``monte_carlo(experiment, runs, seed)`` draws everything random
from its own generator ``numpy.random.default_rng(SeedSequence(seed).spawn(runs)[i])``
(equivalently ``SeedSequence(seed, spawn_key=(i,))``), in a fixed order:
the relative parameter draw (if ``theta_spread``), the position noise
(N x n; filtered to AR(1) if ``noise_y_rho``), the force noise (N x m),
the quantiser's grid offsets (n).  So the
results depend on ``(seed, i)`` only: the same on one core, on all local
cores or on a Dask cluster, in whatever order the runs complete.

Every run estimates with :class:`~msd_casadi.AlgebraicEstimator`'s batch
``fit`` (one window of the experiment's length; with ``method="efficient"``
three, and the third window's estimate, the method's first IV step), the very
estimator the predictions of :mod:`msd_casadi.analysis` describe.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from dataclasses import dataclass, fields, replace

import numpy as np

from .._dask import dask_client
from ..errors import InputError
from ..identification import AlgebraicEstimator
from ..toolchain import c_compiler
from ._experiment import Experiment

__all__ = ["monte_carlo", "MonteCarloResult", "run_seed"]


@dataclass
class MonteCarloResult:
    """Estimates of every run and their statistics, as :func:`monte_carlo` returns them.

    Parameters
    ----------
    names : list of str
        Parameter names.
    truth : numpy.ndarray (p,) or None
        True parameters (per-run draws are in ``truths`` when
        ``theta_spread`` > 0).
    theta : numpy.ndarray (runs, p)
        Estimate of run i in row i (NaN if that run never became ready).
    truths : numpy.ndarray (runs, p) or None
        True parameters of every run (parameter draws only).
    seconds : float
        Wall time.
    n_workers : int
        Processes used (Dask: the cluster's workers).
    seed : int
        Master seed of the runs.
    """

    names: list
    truth: np.ndarray | None
    theta: np.ndarray
    truths: np.ndarray | None
    seconds: float
    n_workers: int
    seed: int

    @property
    def runs(self) -> int:
        """Number of runs."""
        return self.theta.shape[0]

    @property
    def errors(self) -> np.ndarray:
        """Relative errors (runs, p) against the truth of each run."""
        ref = self.truths if self.truths is not None else self.truth
        if ref is None:
            raise InputError(
                "no true parameters: relative errors are undefined "
                "(give Experiment(theta=...) with a record of your own)"
            )
        return self.theta / ref - 1

    @property
    def mean(self) -> np.ndarray:
        """Mean estimate over the runs that became ready, SI units."""
        return np.nanmean(self.theta, axis=0)

    @property
    def std(self) -> np.ndarray:
        """Sample standard deviation of the estimates (ddof = 1), SI units.

        With parameter draws (``theta_spread``), of the absolute errors.
        """
        if self.truths is not None:
            return np.nanstd(self.theta - self.truths, axis=0, ddof=1)
        return np.nanstd(self.theta, axis=0, ddof=1)

    @property
    def rel_std(self) -> np.ndarray:
        """:attr:`std` relative to the truth (to the mean when it is unknown)."""
        ref = self.truth if self.truth is not None else self.mean
        return self.std / np.abs(ref)

    @property
    def rel_rms(self) -> np.ndarray:
        """Relative RMS error over the runs (bias included)."""
        return np.sqrt(np.nanmean(self.errors**2, axis=0))

    @property
    def failed(self) -> int:
        """Runs that returned no estimate."""
        return int((~np.isfinite(self.theta).all(axis=1)).sum())


def run_seed(seed: int, i: int) -> np.random.SeedSequence:
    """Seed sequence of run ``i`` of a Monte Carlo with master seed ``seed``.

    Parameters
    ----------
    seed : int
        Master seed.
    i : int
        Run index.

    Returns
    -------
    numpy.random.SeedSequence
        ``SeedSequence(seed).spawn(runs)[i]``, whatever ``runs``.

    Examples
    --------
    >>> import numpy as np
    >>> from msd_casadi.analysis import run_seed
    >>> a = np.random.default_rng(run_seed(0, 3)).random()
    >>> b = np.random.default_rng(np.random.SeedSequence(0).spawn(5)[3]).random()
    >>> a == b
    True
    """
    return np.random.SeedSequence(int(seed), spawn_key=(int(i),))


def monte_carlo(
    config: Experiment,
    runs: int,
    seed: int = 0,
    n_workers: int | None = None,
    scheduler=None,
    progress: bool = True,
) -> MonteCarloResult:
    """Monte Carlo of the estimate over noise realisations.

    Parameters
    ----------
    config : Experiment
        The experiment (noise levels, quantisation, parameter spread...).
    runs : int
        Number of realisations.
    seed : int
        Master seed; run i uses ``SeedSequence(seed).spawn(runs)[i]`` only.
    n_workers : int, optional
        Local processes (default: every core, ``os.cpu_count()``; 1: in
        this process).  Ignored with ``scheduler``.
    scheduler : str or distributed.Client, optional
        Run on a Dask cluster: a scheduler address (``"tcp://host:8786"``)
        or an existing ``Client``.  Needs ``dask[distributed]``
        (``pip install 'msd_casadi[dask]'``).
    progress : bool
        A progress bar on stderr.

    Returns
    -------
    MonteCarloResult
        Run i's estimate in row i of ``theta``.

    Raises
    ------
    InputError
        A config that is not a valid :class:`Experiment`, ``runs`` or
        ``seed`` not a non-negative integer, or an unreachable scheduler.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> exp = msd.Experiment(dof=2, window=0.2, noise_y=1e-5)
    >>> mc = msd.monte_carlo(exp, runs=8, seed=0, n_workers=1, progress=False)
    >>> mc.runs, mc.failed, mc.theta.shape
    (8, 0, (8, 7))
    """
    if not isinstance(config, Experiment):
        raise InputError(f"config must be a msd_casadi Experiment, got {type(config).__name__}")
    config.check()
    if isinstance(runs, bool) or int(runs) != runs or runs < 1:
        raise InputError(f"runs must be an integer >= 1, got {runs!r}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    runs, seed = int(runs), int(seed)
    if n_workers is not None and (int(n_workers) != n_workers or n_workers < 1):
        raise InputError(f"n_workers must be an integer >= 1, got {n_workers!r}")
    model = config.get_model()
    p = model.n_params
    # the clean record is built (and checked) here once, before any worker starts
    config.clean_record()
    t0 = time.perf_counter()
    bar = _Progress(runs, sys.stderr) if progress else None
    theta = np.full((runs, p), np.nan)
    truths = np.full((runs, p), np.nan) if config.theta_spread > 0 else None

    def collect(idx, th, tr):
        theta[idx] = th
        if truths is not None:
            truths[idx] = tr
        if bar is not None:
            bar.advance(len(idx))

    if scheduler is not None:
        workers = _run_dask(_resolve_backend(config, runs, 1), seed, runs, scheduler, collect)
    else:
        workers = int(n_workers) if n_workers is not None else (os.cpu_count() or 1)
        workers = min(workers, runs)
        config = _resolve_backend(config, runs, workers)
        chunks = _chunks(runs, workers)
        if workers == 1:
            for idx in chunks:
                collect(*_run_chunk(config, seed, idx))
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            # the platform's default start method: fork on Linux (no re-import
            # of the caller's script), spawn elsewhere (scripts then need the
            # usual ``if __name__ == "__main__":`` guard)
            ctx = mp.get_context()
            with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futs = [pool.submit(_run_chunk, config, seed, idx) for idx in chunks]
                for fut in cf.as_completed(futs):
                    collect(*fut.result())
    if bar is not None:
        bar.close()
    return MonteCarloResult(
        names=list(model.names),
        truth=config.true_theta(),
        theta=theta,
        truths=truths,
        seconds=time.perf_counter() - t0,
        n_workers=workers,
        seed=seed,
    )


#: Runs per worker from which "auto" compiles the estimator (about 1.5 s of
#: compilation per process against 0.018 s saved per 0.5 s run).
JIT_MIN_RUNS_PER_WORKER = 100


def _resolve_backend(config, runs, workers):
    """``backend="auto"``: the JIT-compiled estimator when a C compiler is
    found and each worker has enough runs to repay the compilation, else
    CasADi's VM.  (Both evaluate the same Functions; on this project's CI
    their estimates agree bit for bit, see tests/test_sensitivity.py.)"""
    if config.backend != "auto":
        return config
    jit = c_compiler() is not None and runs / workers >= JIT_MIN_RUNS_PER_WORKER
    return replace(config, backend="jit" if jit else "vm")


def _chunks(runs, workers):
    """Run indices in chunks: about eight per worker (load balance and a
    progress bar that moves), at most 64 runs each."""
    size = max(1, min(64, -(-runs // (8 * workers))))
    return [list(range(a, min(a + size, runs))) for a in range(0, runs, size)]


def _run_dask(config, seed, runs, scheduler, collect):
    missing = "Monte Carlo on a Dask cluster needs dask.distributed: pip install 'msd_casadi[dask]'"
    with dask_client(scheduler, missing) as (client, as_completed):
        workers = max(1, len(client.scheduler_info().get("workers", {})))
        chunks = _chunks(runs, workers)
        futs = client.map(
            _run_chunk, [config] * len(chunks), [seed] * len(chunks), chunks, pure=False
        )
        for fut in as_completed(futs):
            collect(*fut.result())
    return workers


# -- one chunk of runs (in a worker) ------------------------------------------------------
_CLEAN: dict = {}


def _config_key(config: Experiment) -> str:
    """What the clean record depends on (a digest of a given record's bytes,
    since the repr of an array elides its middle)."""
    parts = []
    for f in fields(config):
        v = getattr(config, f.name)
        if f.name == "record" and v is not None:
            h = hashlib.sha1()
            for a in v:
                a = np.ascontiguousarray(a, dtype=float)
                h.update(repr(a.shape).encode())
                h.update(a.tobytes())
            v = h.hexdigest()
        elif f.name == "model" and v is not None:
            v = v.key()
        elif f.name == "theta" and v is not None:
            v = np.asarray(v, dtype=float).tobytes().hex()
        parts.append(f"{f.name}={v!r}")
    return "|".join(parts)


def _clean(config: Experiment):
    key = _config_key(config)
    rec = _CLEAN.get(key)
    if rec is None:
        _CLEAN.clear()
        rec = _CLEAN[key] = config.clean_record()
    return rec


def _run_chunk(config: Experiment, seed: int, indices):
    """Estimates of runs ``indices``: ``(indices, theta (k, p), truths (k, p) or None)``."""
    t, x, u = _clean(config)
    model = config.get_model()
    est = AlgebraicEstimator(
        model, window=config.window, settings=config.settings, backend=config.backend
    )
    p = model.n_params
    truth = config.true_theta()
    out = np.full((len(indices), p), np.nan)
    tr_out = np.full((len(indices), p), np.nan) if config.theta_spread > 0 else None
    for r, i in enumerate(indices):
        rng = np.random.default_rng(run_seed(seed, i))
        xi = x
        if config.theta_spread > 0:
            th_i = truth * (1.0 + config.theta_spread * rng.standard_normal(p))
            if np.any(th_i <= 0):
                th_i = np.abs(th_i)
            xi = config.clean_record(theta=th_i)[1]
            tr_out[r] = th_i
        if config.noise_y > 0:
            e = rng.standard_normal(xi.shape)
            if config.noise_y_rho > 0:
                e = _ar1(e, config.noise_y_rho)
            y = xi + config.noise_y * e
        else:
            y = xi
        uu = u + config.noise_u * rng.standard_normal(u.shape) if config.noise_u > 0 else u
        if config.quantization > 0:
            q = config.quantization
            off = q * rng.random(y.shape[1])
            y = q * np.round((y + off) / q) - off
        est.fit(t, y, uu, verdict=False)
        out[r] = est.windows_[-1].theta  # the record's last window (method "efficient": 3rd)
    return list(indices), out, tr_out


def _ar1(w, rho):
    """Stationary unit-variance AR(1) along axis 0 from white draws ``w``:
    ``e_0 = w_0``, ``e_k = rho e_(k-1) + sqrt(1 - rho^2) w_k``."""
    e = np.empty_like(w)
    e[0] = w[0]
    g = np.sqrt(1.0 - rho * rho)
    for k in range(1, w.shape[0]):
        e[k] = rho * e[k - 1] + g * w[k]
    return e


class _Progress:
    """A one-line progress bar on a stream: ``[#####.....]  120/200 runs  3.1 s``."""

    def __init__(self, total, stream, width=30):
        self.total, self.stream, self.width = total, stream, width
        self.done = 0
        self.t0 = time.perf_counter()
        self._draw()

    def advance(self, k):
        self.done += k
        self._draw()

    def _draw(self):
        frac = self.done / self.total
        fill = int(round(frac * self.width))
        el = time.perf_counter() - self.t0
        eta = f", {el / frac - el:.0f} s left" if 0 < frac < 1 else ""
        self.stream.write(
            f"\rMonte Carlo [{'#' * fill}{'.' * (self.width - fill)}] "
            f"{self.done}/{self.total} runs, {el:.1f} s{eta}   "
        )
        self.stream.flush()

    def close(self):
        self.stream.write("\n")
        self.stream.flush()
