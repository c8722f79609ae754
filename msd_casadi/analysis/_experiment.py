"""The identification experiment: what is measured, how, and how noisy."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, as_floats
from ..identification import PRESETS, EstimatorSettings, Regressors, regressors_for, settings_from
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
    settings : EstimatorSettings or str, default the "default" preset
        The estimator's settings (:class:`msd_casadi.EstimatorSettings`) or a
        preset name; :meth:`replace` changes single fields of it, e.g.
        ``exp.replace(extra_integrations=2)``.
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
    settings: EstimatorSettings = PRESETS["default"]
    quantization: float = 0.0
    seed: int = 0
    theta: object = None
    theta_spread: float = 0.0
    record: object = None
    model: object = None
    backend: str = "auto"

    def check(self) -> Experiment:
        """Validate the fields.

        Returns
        -------
        Experiment
            ``self``, so that ``exp = Experiment(...).check()`` reads.

        Raises
        ------
        InputError
            Naming the first field that is wrong.
        """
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
            if v > 1e150:  # its variance, v^2, and the covariance would overflow
                raise InputError(f"{name} = {float(v):g} is too large: its square overflows")
        if not (
            isinstance(self.noise_y_rho, (int, float, np.floating)) and 0 <= self.noise_y_rho < 1
        ):
            raise InputError(f"noise_y_rho must be in [0, 1), got {self.noise_y_rho!r}")
        self.settings = settings_from(self.settings)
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
        """The model to estimate with.

        Returns
        -------
        Model
            :attr:`model`, or the chain of the record's (or :attr:`dof`'s)
            carriages.
        """
        if self.model is not None:
            return self.model
        if self.record is not None:
            y = np.asarray(self.record[1])
            return chain(y.shape[1] if y.ndim == 2 else 1)
        return chain(int(self.dof))

    def true_theta(self) -> np.ndarray | None:
        """The true parameters of the experiment.

        Returns
        -------
        numpy.ndarray (p,) or None
            :attr:`theta`, else the benchmark's (or the random chain's of
            :attr:`seed`); None for a user's record without ``theta``.
        """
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
        """Sample steps in the window, ``round(window / dt)``.

        Returns
        -------
        int
            The window has this many steps, one more sample.
        """
        return int(round(self.window / self.dt))

    def clean_record(self, theta=None, windows: int | None = None):
        """Noise-free record of the first window (or windows).

        Parameters
        ----------
        theta : array_like (p,), optional
            True parameters to simulate with instead of :meth:`true_theta`
            (benchmark only).
        windows : int, optional
            Windows of record: default 1, and 3 with ``method="efficient"``
            (whose estimate is then the third window's: its first IV step).

        Returns
        -------
        tuple of numpy.ndarray
            ``(t, y, u)`` over ``N = windows W + 1`` samples (``W`` the
            window's steps), ``t`` from 0.

        Raises
        ------
        InputError
            A given record shorter than the window, or a window of fewer
            than 8 samples.
        """
        if windows is None:
            windows = 3 if self.settings.method == "efficient" else 1
        if self.record is not None:
            t, y, u, dt = check_record(*self.record)
            W = int(round(self.window / dt))
            if windows * W + 1 > t.size:
                raise InputError(
                    f"{windows} window(s) of {self.window} s are longer than the record "
                    f"({t[-1] - t[0]:.6g} s)"
                )
            if W < 8:
                raise InputError(f"window {self.window} s is only {W} samples of {dt} s")
            N = windows * W + 1
            return t[:N] - t[0], y[:N], u[:N]
        th = self.true_theta() if theta is None else as_floats(theta, "theta")
        model = self.get_model()
        rec = benchmark_record(
            duration=windows * self.window_steps() * self.dt,
            dt=self.dt,
            seed=self.seed,
            n=int(self.dof),
            theta=th,
            sensors=model.sensors if model.sensed else None,
        )
        return rec.t, rec.y_clean, rec.u  # what the sensors measure (positions by default)

    def regressors(self) -> Regressors:
        """The estimator's regressors for this experiment's model and settings.

        Returns
        -------
        Regressors
            Built once per model structure and settings (shared with the
            estimator).
        """
        return regressors_for(self.get_model(), settings_from(self.settings))

    def replace(self, **changes) -> Experiment:
        """A copy with some fields changed.

        Parameters
        ----------
        **changes
            Fields of the experiment, or fields of its estimator settings
            (``extra_integrations``, ``filter_rate``...), which change
            :attr:`settings`.

        Returns
        -------
        Experiment
            The changed copy (not validated: call :meth:`check`).
        """
        names = {f.name for f in dataclasses.fields(self)}
        own = {k: v for k, v in changes.items() if k in names}
        est = {k: v for k, v in changes.items() if k not in names}
        if est:
            own["settings"] = settings_from(own.get("settings", self.settings), **est)
        return dataclasses.replace(self, **own)
