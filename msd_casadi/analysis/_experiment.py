"""The identification experiment: what is measured, how, and how noisy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, as_floats
from ..identification import DEFAULTS, Regressors, _regressors, check_settings
from ..io import check_record
from ..model import Model, chain
from ..plant import BENCHMARK_THETA, benchmark_record, random_chain_theta

__all__ = ["Experiment"]


@dataclass
class Experiment:
    """One identification experiment: what is measured, how, and how noisy.

    The default is the 6-DOF benchmark (:func:`msd_casadi.benchmark_record`)
    over one window of 0.5 s at h = 1e-4 s.  Every field is plain data, so
    an Experiment travels to worker processes and Dask workers as is.

    Parameters
    ----------
    dof : int, default 6
        Carriages of the benchmark chain (6: the benchmark parameters; other
        values: :func:`msd_casadi.random_chain_theta` of ``seed``).
    window : float, default 0.5
        Estimation window T (s): the estimate is the one at the end of the
        first window, from samples ``0 .. round(T / dt)``.
    dt : float, default 1e-4
        Sample time (s).
    noise_y, noise_u : float
        Standard deviations of white Gaussian noise on the measured positions
        (m) and forces (N).
    noise_y_rho : float, default 0
        Coloured position noise: first-order autoregressive with this
        correlation between consecutive samples (0: white), stationary with
        standard deviation ``noise_y`` (see :func:`ar1_acf`).
    nu, filter_rate, weight_power, modulation :
        Extra integrations, filter rate (rad/s), row-weight power and
        modulating function of the estimator (defaults: the estimator's, ``msd_casadi.identification.DEFAULTS``).
    quadrature : {"am4", "trapezoid"}
    quantization : float, default 0
        ADC step q on the positions (m); 0: none.  Predictions treat it as
        white noise of variance q^2 / 12; the Monte Carlo quantises for real
        (with a random grid offset per run and channel).
    seed : int, default 0
        Seed of the benchmark's excitation phases and initial state (not of
        the noise: the Monte Carlo has its own seed).
    theta : array_like, optional
        True parameters (default: the benchmark's, see ``dof``).
    theta_spread : float, default 0
        Monte Carlo only: relative standard deviation of a Gaussian draw of
        the true parameters per run (the plant is simulated again per run).
    record : tuple (t, y, u), optional
        A user's noise-free record instead of the benchmark (``dof``,
        ``seed`` and ``theta_spread`` are then unused; ``theta`` should be
        given for biases).  Only its first window is used.
    model : Model, optional
        Model to estimate with (default: the chain of ``dof`` carriages).
    backend : {"auto", "vm", "jit"}, default "auto"
        Batch backend of the estimator in the Monte Carlo: CasADi's virtual
        machine, or the same Functions compiled just in time (about 3.5x
        faster per run); "auto" compiles when a C compiler is found and
        every worker has at least 100 runs.
    """

    dof: int = 6
    window: float = 0.5
    dt: float = 1e-4
    noise_y: float = 0.0
    noise_u: float = 0.0
    noise_y_rho: float = 0.0
    nu: int = DEFAULTS["extra_integrations"]
    quadrature: str = "am4"
    filter_rate: float = DEFAULTS["filter_rate"]
    weight_power: float = DEFAULTS["weight_power"]
    modulation: str = DEFAULTS["modulation"]
    quantization: float = 0.0
    seed: int = 0
    theta: object = None
    theta_spread: float = 0.0
    record: object = None
    model: object = None
    backend: str = "auto"

    def check(self) -> Experiment:
        """Validate the fields; raises :class:`InputError` naming the problem."""
        if int(self.dof) != self.dof or self.dof < 1:
            raise InputError(f"dof must be an integer >= 1, got {self.dof!r}")
        for name in ("window", "dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive number of seconds, got {v!r}")
        for name in ("noise_y", "noise_u", "quantization", "theta_spread"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be a number >= 0, got {v!r}")
        if not (
            isinstance(self.noise_y_rho, (int, float, np.floating)) and 0 <= self.noise_y_rho < 1
        ):
            raise InputError(f"noise_y_rho must be in [0, 1), got {self.noise_y_rho!r}")
        check_settings(
            self.nu,
            self.quadrature,
            self.filter_rate,
            self.weight_power,
            self.modulation,
            nu_name="nu (extra integrations)",
        )
        if self.backend not in ("vm", "jit", "auto"):
            raise InputError(f"backend must be 'vm', 'jit' or 'auto', got {self.backend!r}")
        if self.record is None:
            if self.window < 8 * self.dt:
                raise InputError(f"window {self.window} s is shorter than 8 samples of {self.dt} s")
        elif self.theta_spread > 0:
            raise InputError("theta_spread needs the built-in benchmark (no record given)")
        if self.model is not None and not isinstance(self.model, Model):
            raise InputError(f"model must be a msd_casadi Model, got {type(self.model).__name__}")
        return self

    # -- derived ------------------------------------------------------------
    def get_model(self) -> Model:
        if self.model is not None:
            return self.model
        if self.record is not None:
            y = np.asarray(self.record[1])
            return chain(y.shape[1] if y.ndim == 2 else 1)
        return chain(int(self.dof))

    def true_theta(self) -> np.ndarray | None:
        if self.theta is not None:
            return as_floats(self.theta, "theta").reshape(-1)
        if self.record is not None:
            return None
        return (
            BENCHMARK_THETA.copy()
            if self.dof == 6
            else random_chain_theta(int(self.dof), self.seed)
        )

    def window_steps(self) -> int:
        return int(round(self.window / self.dt))

    def clean_record(self, theta=None):
        """Noise-free ``(t, y, u)`` of the first window (``N = W + 1`` samples).

        ``theta`` overrides the true parameters (benchmark only)."""
        if self.record is not None:
            t, y, u, dt = check_record(*self.record)
            W = int(round(self.window / dt))
            if W + 1 > t.size:
                raise InputError(
                    f"window {self.window} s is longer than the record ({t[-1] - t[0]:.6g} s)"
                )
            if W < 8:
                raise InputError(f"window {self.window} s is only {W} samples of {dt} s")
            return t[: W + 1] - t[0], y[: W + 1], u[: W + 1]
        th = self.true_theta() if theta is None else as_floats(theta, "theta")
        rec = benchmark_record(
            duration=self.window_steps() * self.dt,
            dt=self.dt,
            seed=self.seed,
            n=int(self.dof),
            theta=th,
        )
        return rec.t, rec.x, rec.u

    def regressors(self) -> Regressors:
        return _regressors(
            self.get_model(),
            int(self.nu),
            self.quadrature,
            float(self.filter_rate),
            float(self.weight_power),
            self.modulation,
        )
