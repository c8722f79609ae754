"""The estimator's settings: one frozen, documented dataclass and its presets.

:class:`EstimatorSettings` is what defines the estimator's mathematics (the
regressors, the quadrature, the normal equations and the readiness test).
The streaming and batch estimator, the generated C, the sensitivity
experiments, the prediction cache and the command line all take one, so
the defaults live here and nowhere else; the command-line options are
generated from its fields (:func:`add_arguments`).

Named presets (:data:`PRESETS`, or a name wherever settings are accepted):

``"default"``
    The package's real-time estimator (the study behind it:
    ``benchmarks/defaults_study.py``, ``benchmarks/README.md``).
``"plain"``
    The paper's identity as derived: pure integrators, no extra
    integration, tau^2 modulation, unweighted rows.
``"tau2-weighted"``
    The previous default: filtered chains, tau^2 modulation and rows
    weighted by ``1 / max(tau / T, 0.1)^4``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..errors import InputError, is_number
from ._modulation import MODULATIONS, resolve_modulation
from ._quadrature import QUADRATURES

#: The estimation methods (:attr:`EstimatorSettings.method`).
METHODS = ("equation-error", "efficient")

__all__ = [
    "EstimatorSettings",
    "PRESETS",
    "METHODS",
    "settings_from",
    "add_arguments",
    "from_arguments",
]


def _doc(text: str, metavar: str | None = None, choices=None) -> dict:
    return {"doc": text, "metavar": metavar, "choices": choices}


@dataclass(frozen=True)
class EstimatorSettings:
    """Settings of the algebraic estimator (validated once, when created).

    Every field is documented here and by its ``metadata["doc"]`` (the
    command-line help).  Build one with keywords, from a preset name
    (:meth:`preset`) or from another by :meth:`replace`.

    Parameters
    ----------
    method : {"equation-error", "efficient"}, default "equation-error"
        "equation-error": the algebraic estimator's own estimate (least
        squares on the identity). "efficient": the same, plus one refined
        instrumental-variable step per window with the estimated model's
        inverse dynamics as prefilter (:mod:`._efficient`): near the
        Cramer-Rao bound in steady state, from the third window on; needs
        windows, a linear model and one sensor kind on every carriage.
    decimation : int, default 0
        D, for ``method="efficient"``: its instrumental-variable step runs on
        block averages of D samples (0: automatic, the largest divisor of
        the window's steps with D dt <= 1 ms).
    extra_integrations : int, default 1
        nu: extra integrations (or filters) of both sides of the identity.
    filter_rate : float, default 2 pi 10 (62.83, i.e. 10 Hz)
        l, rad/s: every integrator 1/s of the chains becomes 1/(s + l).
    modulation : {"auto", "exp", "tau2"}, default "auto"
        The function phi(tau) multiplying the model ("auto": "exp" with
        filters, "tau2" without).
    weight_power : float, default 0
        q: rows weighted by 1 / max(tau / T, weight_floor)^q (0: unweighted).
    weight_floor : float, default 0.1
        sigma_min of the row weight, in (0, 1].
    quadrature : {"am4", "trapezoid"}, default "am4"
        Discrete update of the chains.
    min_rcond : float, default 1e-5
        Readiness threshold on the conditioning figure, in (0, 1).
    forgetting : float, default 0
        Time constant T_f of exponential forgetting of the normal equations,
        s (0: none): every step multiplies them by ``exp(-dt / T_f)``, so the
        estimate follows parameters that change with a memory of about T_f,
        an alternative to windows for unbounded runs.  Needs filters
        (``filter_rate > 0``: pure integrators grow without bound).  In the
        generated C in double (bit for bit), with window 0; float modules
        refuse one unending window.

    Raises
    ------
    InputError
        A value of the wrong type or out of its range, an unknown name, or a
        modulation that needs filters with ``filter_rate = 0``.

    Examples
    --------
    >>> from msd_casadi.identification import EstimatorSettings
    >>> s = EstimatorSettings.preset("plain")
    >>> s.extra_integrations, s.filter_rate, s.resolved_modulation
    (0, 0.0, 'tau2')
    >>> s.replace(extra_integrations=2).extra_integrations
    2
    """

    method: str = field(
        default="equation-error",
        metadata=_doc(
            "estimation method: equation-error (the algebraic estimate) or efficient "
            "(plus one refined instrumental-variable step per window)",
            choices=METHODS,
        ),
    )
    decimation: int = field(
        default=0,
        metadata=_doc(
            "samples per block of the efficient method's IV step (0: automatic, blocks of "
            "at most 1 ms)",
            "D",
        ),
    )
    extra_integrations: int = field(
        default=1,
        metadata=_doc("extra integrations nu of the identity: the chains have nu + 2 levels", "NU"),
    )
    filter_rate: float = field(
        default=2 * math.pi * 10,
        metadata=_doc(
            "rate l of the chains' low-pass filters 1/(s + l), rad/s (0: pure integrators)",
            "RAD_S",
        ),
    )
    modulation: str = field(
        default="auto",
        metadata=_doc(
            "function phi(tau) that removes the initial conditions: exp = "
            "1 - (1 + l tau) e^(-l tau), tau2 = the paper's tau^2 (auto: exp with "
            "filters, tau2 without)",
            choices=("auto", *MODULATIONS),
        ),
    )
    weight_power: float = field(
        default=0.0,
        metadata=_doc("weight the normal equations by 1/max(tau/T, floor)^Q (0: unweighted)", "Q"),
    )
    weight_floor: float = field(
        default=0.1, metadata=_doc("floor of tau/T in the row weight, in (0, 1]", "F")
    )
    quadrature: str = field(
        default="am4",
        metadata=_doc("discrete update of the integral chains", choices=tuple(QUADRATURES)),
    )
    min_rcond: float = field(
        default=1e-5,
        metadata=_doc("readiness threshold on the conditioning figure, in (0, 1)", "R"),
    )
    forgetting: float = field(
        default=0.0,
        metadata=_doc(
            "time constant of exponential forgetting of the normal equations, s (0: none; "
            "needs filters)",
            "T_F",
        ),
    )

    def __post_init__(self):
        set_ = object.__setattr__
        for name in ("extra_integrations", "decimation"):
            v = getattr(self, name)
            if not (is_number(v) and int(v) == v and v >= 0):
                raise InputError(f"{name} must be an integer >= 0, got {v!r}")
            set_(self, name, int(v))
        for name, lo, lo_open, hi, hi_open in (
            ("filter_rate", 0.0, False, math.inf, True),
            ("weight_power", 0.0, False, math.inf, True),
            ("weight_floor", 0.0, True, 1.0, False),
            ("min_rcond", 0.0, True, 1.0, True),
            ("forgetting", 0.0, False, math.inf, True),
        ):
            v = getattr(self, name)
            ok = is_number(v) and (v > lo if lo_open else v >= lo)
            ok = ok and (v < hi if hi_open else v <= hi)
            if not ok:
                raise InputError(f"{name} must be {_range(lo, lo_open, hi, hi_open)}, got {v!r}")
            set_(self, name, float(v))
        if self.method not in METHODS:
            raise InputError(f"method must be {_alternatives(METHODS)}, got {self.method!r}")
        if self.quadrature not in QUADRATURES:
            raise InputError(
                f"quadrature must be {_alternatives(QUADRATURES)}, got {self.quadrature!r}"
            )
        if self.modulation != "auto" and self.modulation not in MODULATIONS:
            raise InputError(
                f"modulation must be 'auto' or {_alternatives(MODULATIONS)}, "
                f"got {self.modulation!r}"
            )
        if self.method == "efficient" and self.forgetting > 0:
            raise InputError(
                "method 'efficient' steps from window to window: it needs windows, not "
                "forgetting (use forgetting=0 and a window)"
            )
        if self.forgetting > 0 and self.filter_rate == 0:
            raise InputError(
                "forgetting needs filters (filter_rate > 0): the chains of pure integrators "
                "grow without bound in one unending window"
            )
        if self.modulation != "auto" and MODULATIONS[self.modulation].needs_filter:
            if self.filter_rate == 0:
                raise InputError(
                    f"modulation {self.modulation!r} takes its rate from the filters: "
                    "it needs filter_rate > 0"
                )

    # -- derived --------------------------------------------------------------
    @property
    def resolved_modulation(self) -> str:
        """The modulating function in use ("auto" resolved by the filters)."""
        return resolve_modulation(self.modulation, self.filter_rate)

    def describe(self) -> str:
        """One line for reports: ``nu = 1, filters 1/(s + 62.83), ...``.

        Returns
        -------
        str
            Extra integrations, filters, weight power, modulation (resolved)
            and quadrature.
        """
        filt = (
            f"filters 1/(s + {self.filter_rate:.4g})"
            if self.filter_rate > 0
            else "pure integrators"
        )
        text = (
            f"nu = {self.extra_integrations}, {filt}, weight power {self.weight_power:g}, "
            f"modulation {self.resolved_modulation}, {self.quadrature}"
        )
        if self.forgetting > 0:
            text += f", forgetting {self.forgetting:g} s"
        if self.method != "equation-error":
            text = f"method {self.method}, " + text
        return text

    def key(self) -> str:
        """Stable text key of every field (for caches and content hashes).

        Returns
        -------
        str
            ``name=value`` of every field, in field order, joined by ``|``.
        """
        return "|".join(f"{f.name}={getattr(self, f.name)!r}" for f in dataclasses.fields(self))

    def regressors_key(self) -> str:
        """Key of what the regressors depend on.

        Returns
        -------
        str
            As :meth:`key`, without the readiness threshold and with the
            modulation resolved: settings with the same key give a model
            the same :class:`Regressors`.
        """
        parts = [
            f"{f.name}={getattr(self, f.name)!r}"
            for f in dataclasses.fields(self)
            if f.name not in ("min_rcond", "modulation", "method", "decimation")
        ]
        return "|".join([*parts, f"modulation={self.resolved_modulation!r}"])

    def replace(self, **changes) -> EstimatorSettings:
        """A copy with some fields changed (validated again).

        Parameters
        ----------
        **changes
            New values of fields, e.g. ``filter_rate=0.0``.

        Returns
        -------
        EstimatorSettings
            The new settings.

        Raises
        ------
        InputError
            An unknown field name or a bad value.
        """
        _check_names(changes)
        return dataclasses.replace(self, **changes)

    @classmethod
    def preset(cls, name: str) -> EstimatorSettings:
        """The named preset (see the module notes).

        Parameters
        ----------
        name : {"default", "plain", "tau2-weighted"}
            A key of :data:`PRESETS`.

        Returns
        -------
        EstimatorSettings
            The preset's settings.

        Raises
        ------
        InputError
            An unknown name.
        """
        try:
            return PRESETS[name]
        except KeyError:
            raise InputError(
                f"unknown estimator preset {name!r}; the presets are {_alternatives(PRESETS)}"
            ) from None


def _range(lo, lo_open, hi, hi_open) -> str:
    if math.isinf(hi):
        return f"a number {'>' if lo_open else '>='} {lo:g}"
    return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def _alternatives(names) -> str:
    names = [repr(n) for n in names]
    return names[0] if len(names) == 1 else "one of " + ", ".join(names)


def _check_names(changes: dict):
    known = {f.name for f in dataclasses.fields(EstimatorSettings)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise InputError(
            f"unknown estimator setting(s) {', '.join(unknown)}; the settings are "
            f"{', '.join(sorted(known))}"
        )


#: Named settings (module notes).
PRESETS = {
    "default": EstimatorSettings(),
    "plain": EstimatorSettings(extra_integrations=0, filter_rate=0.0, modulation="tau2"),
    "tau2-weighted": EstimatorSettings(modulation="tau2", weight_power=4.0),
}


def settings_from(settings=None, **overrides) -> EstimatorSettings:
    """Settings from an :class:`EstimatorSettings` or a preset name, with fields overridden.

    Parameters
    ----------
    settings : EstimatorSettings or str, optional
        The base settings, or a preset name; None: the default preset.
    **overrides
        Single fields changed, e.g. ``extra_integrations=2``; None values are
        ignored (unset command-line options).

    Returns
    -------
    EstimatorSettings
        The base itself when nothing is overridden, else a validated copy.

    Raises
    ------
    InputError
        A ``settings`` of another type, an unknown preset or field name, or
        a bad value.
    """
    if settings is None:
        base = PRESETS["default"]
    elif isinstance(settings, EstimatorSettings):
        base = settings
    elif isinstance(settings, str):
        base = EstimatorSettings.preset(settings)
    else:
        raise InputError(
            "settings must be an EstimatorSettings or a preset name "
            f"({_alternatives(PRESETS)}), got {type(settings).__name__}"
        )
    changes = {k: v for k, v in overrides.items() if v is not None}
    return base.replace(**changes) if changes else base


# -- the command line -----------------------------------------------------------
def add_arguments(parser, exclude=()):
    """Add ``--preset`` and one option per field of :class:`EstimatorSettings` to a parser.

    The option of ``filter_rate`` is ``--filter-rate``, and so on; the help
    and the default shown come from the fields.  The options default to
    None (the preset's value, see :func:`from_arguments`), and a bad value
    is an argparse error.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The parser (or an argument group of it).
    exclude : collection of str, optional
        Fields that get no option.
    """
    default = PRESETS["default"]
    parser.add_argument(
        "--preset",
        choices=tuple(PRESETS),
        default="default",
        help="named estimator settings the options below change (default: default)",
    )
    for f in dataclasses.fields(EstimatorSettings):
        if f.name in exclude:
            continue
        meta = f.metadata
        value = getattr(default, f.name)
        shown = f"{value:.4g}" if isinstance(value, float) else value
        kw = dict(default=None, help=f"{meta['doc']} (default {shown})")
        if meta["choices"]:
            kw["choices"] = meta["choices"]
        else:
            kw["type"] = _option_type(int if f.type in (int, "int") else float, f.name)
            kw["metavar"] = meta["metavar"]
        parser.add_argument("--" + f.name.replace("_", "-"), **kw)


def _option_type(kind, name):
    def conv(text):
        try:
            v = kind(text)
        except ValueError:
            raise _argparse_error(
                f"{text!r} is not {'an integer' if kind is int else 'a number'}"
            ) from None
        try:
            EstimatorSettings(**{name: v})
        except InputError as exc:
            raise _argparse_error(str(exc)) from None
        return v

    conv.__name__ = kind.__name__
    return conv


def _argparse_error(message):
    import argparse

    return argparse.ArgumentTypeError(message)


def from_arguments(args, exclude=()) -> EstimatorSettings:
    """The settings an argparse namespace of :func:`add_arguments` describes.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of a parser prepared by :func:`add_arguments`.
    exclude : collection of str, optional
        The fields excluded there (they keep the preset's value).

    Returns
    -------
    EstimatorSettings
        The preset ``args.preset`` with the options given changed.
    """
    overrides = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(EstimatorSettings)
        if f.name not in exclude
    }
    return settings_from(args.preset, **overrides)
