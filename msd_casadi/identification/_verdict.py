"""The verdict on a fitted record: ``ok``, ``not_ready``, ``implausible`` or
``mismatch``, with reasons (DESIGN.md section 6).

A number is reported only if the data could have produced it; the verdict
says whether it should be used:

``not_ready``
    No estimate: the model cannot be identified from any record
    (``unidentifiable``), no force was measured (``no_input``), nothing moved
    (``no_motion``), the computation left the floating-point range
    (``numerical``), or the forces did not excite every parameter
    (``insufficient_excitation``).
``implausible``
    An estimate exists but is not physical: a mass <= 0, a damper or spring
    < 0 (``non_physical``), or a mode faster than the sampling can resolve
    (``beyond_bandwidth``).
``mismatch``
    An estimate exists but the model does not explain the data: one position
    sample jumps far beyond the noise of its neighbours (``outlier``), or the
    fit residual is larger than the noise the record itself shows can produce
    (``residual``).

The noise level the record shows is measured from its third differences:
on a smooth signal sampled well above its bandwidth the third difference of
position is noise, ``Delta^3 y ~ N(0, 20 sigma^2)`` for white noise of std
sigma (1 + 9 + 9 + 1 = 20), and its median absolute value is insensitive
to a few outliers.  The residual that this noise alone gives is computed
with the estimator's own Functions: the same chains, windows and weights run
on a few noise-only records of the measured levels, and the expected
``int w |P(noise) theta - Q(noise)|^2`` at the window's estimate follows
from their normal equations (it is quadratic in theta).  The ratio of the
measured residual to that expectation is about 1 on a matched model; the
threshold :data:`RESIDUAL_RATIO_LIMIT` was calibrated on matched noisy
records (``tests/test_verdict.py``) for a false-alarm rate below 1 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model import parameter_kind
from ..status import Reason, Status

__all__ = ["Verdict", "data_noise", "noise_runs", "RESIDUAL_RATIO_LIMIT", "OUTLIER_FALSE_ALARM"]

#: A window's fit residual over what the record's own noise explains, above
#: which the verdict is ``mismatch`` (calibrated: see the module notes).
RESIDUAL_RATIO_LIMIT = 2.0

#: Relative residual below which no model error is claimed: 1e-8 is a model
#: error of 1e-4 of the force (RMS), below what matters in vibration work and
#: above what the method itself leaves on noise-free records (round-off, at
#: most eps / rcond = 2e-10 at the readiness limit; the quadrature of a
#: two-sample force pulse at 1 kHz, 1.8e-9).  A cubic spring with 1 % of its
#: spring's force gives 3.6e-6.
RESIDUAL_FLOOR = 1e-8

#: Probability that a record of matched Gaussian noise shows one position
#: sample flagged as an outlier (the per-sample threshold follows from it
#: and the number of samples).
OUTLIER_FALSE_ALARM = 1e-3

#: Samples per period of the fastest identified mode below which the
#: integral chains' quadrature cannot resolve it.
MIN_SAMPLES_PER_PERIOD = 10.0

#: Noise-only records run to predict the residual of noise: as many as make
#: NOISE_SAMPLES samples, at least one and at most NOISE_RUNS (a long window
#: averages over more of its own noise).
NOISE_RUNS = 4
NOISE_SAMPLES = 40_000

#: sqrt(20): std of the third difference of unit white noise.
_D3 = math.sqrt(20.0)
#: MAD -> std for a normal distribution.
_MAD = 1.482602218505602


@dataclass(frozen=True)
class Verdict:
    """The verdict on an estimate, with its reasons.

    Parameters
    ----------
    status : Status
        ``ok``, ``not_ready``, ``implausible`` or ``mismatch``.
    reasons : tuple of str
        One sentence per reason, in plain numbers (empty when ``ok``).
    reason_codes : tuple of Reason
        The code of each reason, in the same order.
    noise_y, noise_u : numpy.ndarray
        Noise std the record shows on each position (m) and force (N)
        column, from its third differences.
    residual_ratio : float or None
        The reported window's fit residual over the residual its noise
        alone predicts (None when not computed).
    """

    status: Status
    reasons: tuple = ()
    reason_codes: tuple = ()
    noise_y: np.ndarray = field(default_factory=lambda: np.zeros(0))
    noise_u: np.ndarray = field(default_factory=lambda: np.zeros(0))
    residual_ratio: float | None = None

    def as_dict(self) -> dict:
        """The verdict as JSON-ready fields.

        Returns
        -------
        dict
            ``status``, ``reasons``, ``reason_codes``, ``noise`` (``y``, ``u``
            lists) and ``residual_ratio``: plain Python values only.
        """
        return {
            "status": self.status.value,
            "reasons": list(self.reasons),
            "reason_codes": [r.value for r in self.reason_codes],
            "noise": {"y": self.noise_y.tolist(), "u": self.noise_u.tolist()},
            "residual_ratio": self.residual_ratio,
        }


def noise_runs(steps: int) -> int:
    """Noise-only records to run for a window of ``steps`` steps."""
    return int(min(NOISE_RUNS, max(1, math.ceil(NOISE_SAMPLES / max(steps, 1)))))


def data_noise(x) -> np.ndarray:
    """Noise std of each column of a uniformly sampled smooth signal.

    ``1.4826 median |Delta^3 x| / sqrt(20)``: exact in expectation for white
    Gaussian noise on a signal whose third difference is negligible, and
    not moved by a few outliers.  A column quantised so finely that most
    third differences are exactly 0 gets the quantisation noise
    ``q / sqrt(12)`` of its smallest step q instead.

    Parameters
    ----------
    x : array_like (N, k)
        Samples (N >= 4), one column per signal.

    Returns
    -------
    numpy.ndarray (k,)
        Noise std per column, in the unit of x (0 for a column whose third
        differences are all 0).

    Examples
    --------
    >>> import numpy as np
    >>> from msd_casadi.identification import data_noise
    >>> t = np.arange(100_000) * 1e-4
    >>> x = np.sin(2 * np.pi * t) + 1e-3 * np.random.default_rng(0).standard_normal(t.size)
    >>> print(f"{data_noise(x[:, None])[0]:.2e}")
    1.01e-03
    """
    x = np.asarray(x, dtype=float)
    out = np.zeros(x.shape[1])
    for j in range(x.shape[1]):  # column by column: the temporaries are N, not N x k
        med = float(np.median(_third_differences(x[:, j])))
        if med > 0:
            out[j] = _MAD * med / _D3
        else:
            steps = np.abs(np.diff(x[:, j]))
            steps = steps[steps > 0]
            out[j] = float(steps.min()) / math.sqrt(12.0) if steps.size else 0.0
    return out


def gaussian_quantile(tail: float) -> float:
    """z with P(|N(0, 1)| > z) = tail (bisection on erfc; no scipy)."""
    lo, hi = 0.0, 40.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if math.erfc(mid / math.sqrt(2.0)) > tail:
            lo = mid
        else:
            hi = mid
    return hi


def outliers(y, t, sigma, count=None, origin=None, columns=False) -> list:
    """One sentence per position column with a sample beyond the noise.

    A sample is an outlier when a third difference through it exceeds the
    Gaussian bound that matched noise crosses with probability
    :data:`OUTLIER_FALSE_ALARM` over the whole record, the noise std being
    the larger of the record's (``sigma``) and the local one (the median
    over :data:`LOCAL_BLOCK` samples around it: measured records are often
    noisier in places, e.g. positions stored with a fixed number of
    significant digits).

    ``count``: the samples of the whole record when ``y`` is one chunk of
    it (the threshold is the whole record's); ``origin``: the time the
    sentences count from (default ``t[0]``); ``columns``: return ``(j,
    sentence)`` pairs, j the position column."""
    N, n = y.shape
    if N < 8:
        return []
    count = N if count is None else max(int(count), N)
    origin = t[0] if origin is None else origin
    z = gaussian_quantile(OUTLIER_FALSE_ALARM / max(1, (count - 3) * n))
    found = []
    for j in range(n):  # column by column: the temporaries are N, not N x n
        d3 = _third_differences(y[:, j])
        scale = _D3 * np.maximum(sigma[j], _local_noise(d3))
        if not sigma[j] > 0:
            continue
        with np.errstate(invalid="ignore"):
            bad = np.flatnonzero(d3 > z * scale)
        bad = _isolated(y[:, j], bad)
        if bad.size:
            k = int(bad[np.argmax(d3[bad] / scale[bad])])
            # d3[k] = -y[k] + 3 y[k+1] - 3 y[k+2] + y[k+3]: a jump d at sample i
            # gives 3 d in d3[i-1] and d3[i-2] and d in d3[i-3] and d3[i], so the
            # sample is where the two neighbouring differences add up the most
            cand = [i for i in range(k, k + 4) if 2 <= i <= N - 2]
            i = max(cand, key=lambda i: d3[i - 1] + d3[i - 2]) if cand else k
            jump = (d3[i - 1] + d3[i - 2]) / 6.0 if cand else d3[k]
            noise = scale[k] / _D3
            with np.errstate(over="ignore"):
                times = jump / noise
            found.append(
                (
                    j,
                    f"y{j + 1} at t = {t[i] - origin:.6g} s is off its neighbours by about "
                    f"{jump:.3g} m, {times:.3g} times the noise std {noise:.3g} m "
                    f"(an outlier: {bad.size} third differences beyond {z:.3g} std)",
                )
            )
    return found if columns else [text for _, text in found]


#: Share of the second differences around a sample that the pattern of a
#: lone wrong sample, (1, -2, 1), must explain for it to be an outlier: a
#: kink (an impulse: the velocity jumps, as under an impact hammer) explains
#: at most 2/3, a jump of the acceleration (a force step) less.
OUTLIER_PATTERN = 0.9


def _isolated(y, bad):
    """The flagged third differences whose largest sample looks like one
    wrong sample, not a kink or a step of the motion: around the sample i
    (the one with the larger central weight), the second differences
    ``y[i-1] - 2 y[i] + y[i+1]`` and its two neighbours follow
    ``(1, -2, 1) * delta`` to :data:`OUTLIER_PATTERN`."""
    keep = []
    N = y.size
    for k in bad:
        i = k + 1 if abs(y[k + 1] - y[k]) >= abs(y[k + 2] - y[k + 3]) else k + 2
        for c in (i, 2 * k + 3 - i):  # the sample with weight 3, then the other one
            if 2 <= c <= N - 3:
                v = np.diff(y[c - 2 : c + 3], n=2)
                with np.errstate(over="ignore", invalid="ignore"):
                    share = (v[0] - 2 * v[1] + v[2]) ** 2 / (6 * (v @ v))
                if share >= OUTLIER_PATTERN:
                    keep.append(k)
                    break
    return np.array(keep, dtype=int)


#: Samples of the blocks whose median third difference is the local noise.
LOCAL_BLOCK = 512


def _third_differences(x) -> np.ndarray:
    """``|Delta^3 x|`` of one column (N,) -> (N - 3,); 1e300 samples give inf, not a warning."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.abs(np.diff(x, n=3))


def _local_noise(d3):
    """Local noise std at every third difference: the largest of the median
    of its block of :data:`LOCAL_BLOCK` and of the two neighbouring blocks."""
    nb = max(1, d3.size // LOCAL_BLOCK)
    edges = np.linspace(0, d3.size, nb + 1).astype(int)
    med = np.array([np.median(d3[a:b]) for a, b in zip(edges[:-1], edges[1:])])
    padded = np.concatenate([med[:1], med, med[-1:]])
    around = np.maximum(np.maximum(padded[:-2], padded[1:-1]), padded[2:])
    return _MAD / _D3 * np.repeat(around, np.diff(edges))


def non_physical(model, theta) -> list[str]:
    """One sentence per parameter outside its physical range: a mass <= 0,
    a damper, spring or Coulomb friction < 0."""
    found = []
    for name, v in zip(model.names, theta):
        kind = parameter_kind(name)
        if kind == "m" and not v > 0:
            found.append(f"{name} = {v:.4g} kg is not physical (a mass must be > 0)")
        elif kind == "c" and v < 0:
            found.append(f"{name} = {v:.4g} N s/m is not physical (a damper must be >= 0)")
        elif kind == "k" and v < 0:
            found.append(f"{name} = {v:.4g} N/m is not physical (a spring must be >= 0)")
        elif kind == "fc" and v < 0:
            found.append(f"{name} = {v:.4g} N is not physical (a Coulomb friction must be >= 0)")
    return found


def beyond_bandwidth(model, theta, dt) -> list[str]:
    """A sentence when the identified model's fastest mode has fewer than
    :data:`MIN_SAMPLES_PER_PERIOD` samples per period."""
    try:
        w = model.natural_frequencies(theta)
    except Exception:  # a singular or indefinite mass matrix: non_physical says why
        return []
    if not (w.size and np.isfinite(w[-1])):
        return []
    per_period = 2 * math.pi / (w[-1] * dt) if w[-1] > 0 else math.inf
    if per_period >= MIN_SAMPLES_PER_PERIOD:
        return []
    return [
        f"the identified model has a mode at {w[-1] / (2 * math.pi):.4g} Hz, "
        f"{per_period:.3g} samples per period at dt = {dt:.4g} s (at least "
        f"{MIN_SAMPLES_PER_PERIOD:g} are needed): the record cannot support it; "
        "sample faster"
    ]


def judge(
    *,
    model,
    theta,
    ready,
    reasons_not_ready,
    dt,
    outlier_reasons,
    ratio,
    residual,
    rejected_reasons=(),
):
    """Combine the tests: ``(status, reasons, reason_codes)``.

    ``reasons_not_ready`` is the ``not_ready`` triple when the record itself
    rules out an estimate (no force, no motion, an unidentifiable model), or
    the one to use when there is no estimate; None otherwise."""
    if reasons_not_ready is not None and (not ready or reasons_not_ready[2][0] in _DATA):
        return reasons_not_ready
    found = [(Reason.NON_PHYSICAL, s) for s in non_physical(model, theta)]
    found += [(Reason.BEYOND_BANDWIDTH, s) for s in beyond_bandwidth(model, theta, dt)]
    found += [(Reason.OUTLIER, s) for s in outlier_reasons]
    found += [(Reason.RESIDUAL, s) for s in rejected_reasons]
    if ratio is not None and ratio > RESIDUAL_RATIO_LIMIT and residual > RESIDUAL_FLOOR:
        found.append(
            (
                Reason.RESIDUAL,
                f"the relative fit residual {residual:.3g} is {ratio:.3g} times what "
                f"the record's noise explains (limit {RESIDUAL_RATIO_LIMIT:g}): the model "
                "misses something in the data",
            )
        )
    if not found:
        return Status.OK, (), ()
    status = min((code.status for code, _ in found), key=_severity)
    return status, tuple(s for _, s in found), tuple(code for code, _ in found)


def _severity(status):
    return {Status.IMPLAUSIBLE: 0, Status.MISMATCH: 1}[status]


#: Reasons found in the record or the model before any estimate: they hold
#: even when the normal matrix is well conditioned (a record with every force
#: 0 gives theta = 0 "exactly").
_DATA = (Reason.UNIDENTIFIABLE, Reason.NO_INPUT, Reason.NO_MOTION)


def not_ready_reasons(est, t, y, u, ready):
    """Why a fitted estimator has (or should have) no estimate:
    ``(Status.NOT_READY, reasons, reason_codes)`` with the first reason that
    applies; None when the estimate is ready and nothing rules it out."""
    found = _before(est.model, y, u)
    if found is None and not ready:
        found = _not_ready(est, t, y, u)
    if found is None:
        return None
    code, text = found
    return Status.NOT_READY, (text,), (code,)


def _before(model, y, u):
    """A reason found in the model or the record alone, or None."""
    message = model.identifiability_message()
    if message:
        return Reason.UNIDENTIFIABLE, message
    if not np.any(u):
        return Reason.NO_INPUT, (
            "no force was measured: every force column is 0, so the scale of the "
            "parameters is undetermined (a free decay gives only ratios such as k/m); "
            "record the applied forces"
        )
    if not np.any(np.ptp(y, axis=0)):
        return Reason.NO_MOTION, (
            "no carriage moved: every position column is constant; check the sensors "
            "and that the forces reached the structure"
        )
    return None


def _not_ready(est, t, y, u):
    st = est.settings
    nyquist = math.pi / est.dt
    if st.filter_rate > nyquist:
        return Reason.NUMERICAL, (
            f"the filter rate {st.filter_rate:.4g} rad/s is above the Nyquist rate "
            f"pi/dt = {nyquist:.4g} rad/s of the record: the filtered chains see nothing "
            "but round-off; use a filter rate well below it"
        )
    duration = float(t[-1] - t[0])
    if est.T > 1e6 * duration:
        return Reason.NUMERICAL, (
            f"the time scale {est.T:.4g} s is {est.T / duration:.3g} times the record "
            f"({duration:.4g} s): the normalised time underflows; use a window no longer "
            "than the record"
        )
    hist = est.history_
    windows = est.windows_
    finite = np.isfinite(hist["rcond"]).all() and getattr(est, "_rcond_finite", True)
    if not all(np.isfinite(w.energy) for w in windows) or not finite:
        scale = max(float(np.max(np.abs(y))), float(np.max(np.abs(u))))
        return Reason.NUMERICAL, (
            f"the normal equations overflowed (largest sample magnitude {scale:.3g}): "
            "check the units and any sample far out of range"
        )
    return Reason.INSUFFICIENT_EXCITATION, (
        f"the normal matrix never became well conditioned (rcond {est.rcond_:.2e} <= "
        f"{st.min_rcond:g} after {duration:.4g} s): the forces do not excite every "
        "parameter; use a richer or longer excitation"
    )
