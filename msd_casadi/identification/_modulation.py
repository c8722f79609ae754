"""Modulating functions: what every row of the model is multiplied by.

Multiplying ``M x'' + C x' + K x = B u`` by ``phi(tau)`` with
``phi(0) = phi'(0) = 0`` removes the unknown initial position and velocity,
because ``phi x'' = (phi x)'' - 2 (phi' x)' + phi'' x`` and
``phi x' = (phi x)' - phi' x`` have no initial value in their Laplace
transforms.  The paper's choice is ``tau^2`` (:class:`Tau2`);
:class:`Exponential` is ``phi = 1 - (1 + l tau) e^(-l tau)`` at the filter
rate l, which rises to 1 within a few ``1/l`` instead of discounting the
start of the window for ever.

A modulating function gives the factors of the chain inputs (``tau^k``,
``e^(-l tau)``, ``phi``), an optional flush of chains that decay to zero, and
the chain layout that represents its channels (:mod:`._layouts`).  One class
per function, registered in :data:`MODULATIONS`.
"""

from __future__ import annotations

import math

import casadi as ca

from ._layouts import FILTERED, INTEGRAL, MODULATED, ChainLayout

__all__ = ["Modulation", "Tau2", "Exponential", "MODULATIONS", "resolve_modulation", "exp_neg"]

#: e^(-y) is 0 to double precision (relative to 1, the size of phi) above this
EXP_CUT = 40.0
#: lam tau above which the chains of E x are set to 0 (:meth:`Exponential.keep`)
FLUSH = 80.0


class Modulation:
    """A modulating function phi(tau).

    Attributes
    ----------
    name : str
        Its name in :class:`~msd_casadi.identification.EstimatorSettings`.
    needs_filter : bool
        True when its rate is the filter rate (``filter_rate > 0`` needed).
    force_factor : int or str
        Key in :meth:`factors` of the factor on the force chains.
    flushes : bool
        True when some chains are set to zero once they have decayed
        (:meth:`keep`); the generated C then takes a per-chain keep factor.
    """

    name = ""
    needs_filter = False
    force_factor: int | str = 2
    flushes = False

    def factors(self, tau, lam) -> dict:
        """Factors of the chain inputs at tau: ``{k: tau^k}`` for k = 0, 1, 2.

        Parameters
        ----------
        tau : casadi.SX
            Normalised time since the window's start.
        lam : casadi.SX or None
            Filter rate in normalised time, ``l T`` (None without filters).

        Returns
        -------
        dict
            Factor by key (the chains' input factor; subclasses add keys).
        """
        return {k: tau**k for k in range(3)}

    def keep(self, tau, lam, chains) -> list:
        """Per chain a factor the chain is multiplied by after each update.

        Parameters
        ----------
        tau : casadi.SX
            Normalised time of the new sample.
        lam : casadi.SX or None
            Filter rate in normalised time, ``l T`` (None without filters).
        chains : list of tuple
            The chains, as :meth:`ChainLayout.chains` lists them.

        Returns
        -------
        list
            A casadi.SX factor (1 or 0) or None (no operation) per chain; here
            None for every chain.
        """
        return [None] * len(chains)

    def layout(self, filter_rate: float) -> ChainLayout:
        """The chain layout of this modulation at this filter rate.

        Parameters
        ----------
        filter_rate : float
            Filter rate l, rad/s (0: pure integrators).

        Returns
        -------
        ChainLayout
            One of :data:`INTEGRAL`, :data:`FILTERED`, :data:`MODULATED`.
        """
        raise NotImplementedError


class Tau2(Modulation):
    """The paper's ``phi = tau^2`` (two s-derivatives in the Laplace domain)."""

    name = "tau2"
    force_factor = 2

    def layout(self, filter_rate: float) -> ChainLayout:
        return INTEGRAL if filter_rate == 0 else FILTERED


class Exponential(Modulation):
    """``phi = 1 - (1 + l tau) E``, ``E = e^(-l tau)``, l the filter rate:
    ``phi' = l^2 tau E``, ``phi'' = l^2 (1 - l tau) E``.

    E is computed without libm (:func:`exp_neg`); the chains of ``E x`` are
    set to 0 once ``l tau > FLUSH`` (:meth:`keep`)."""

    name = "exp"
    needs_filter = True
    force_factor = "phi"
    flushes = True

    def factors(self, tau, lam) -> dict:
        """``{k: tau^k}`` plus ``"e"``: ``E = exp(-lam tau)`` and ``"phi"``:
        ``phi = 1 - (1 + lam tau) E``."""
        out = super().factors(tau, lam)
        E = exp_neg(lam * tau)
        out["e"] = E
        out["phi"] = 1 - (1 + lam * tau) * E
        return out

    def keep(self, tau, lam, chains) -> list:
        """1 for every chain, but for the chains of ``E x`` a factor that
        becomes 0 once ``lam tau`` passes ``FLUSH`` (their input is 0 from
        ``EXP_CUT`` on and what is left decays like ``e^(-lam tau)``: below
        1e-26 of the signal at the flush, and left alone it would sink into
        subnormal numbers, which x86 computes 10-100x slower)."""
        flag = ca.if_else(lam * tau < FLUSH, 1, 0)
        return [flag if k == "e" else None for (_, _, k, _) in chains]

    def layout(self, filter_rate: float) -> ChainLayout:
        return MODULATED


def exp_neg(y):
    """``exp(-y)`` for ``y >= 0`` in operations the generated C has without
    libm, the same in Python and C (so they agree to the bit): the Taylor
    polynomial of degree 15 of ``exp(-y / 64)`` (remainder below 3e-17 for
    ``y <= 40``), squared six times; 0 above ``y = 40`` (exp(-40) = 4e-18).
    Squaring multiplies the rounding error by 64: a few ulp in double, a few
    1e-6 in float, where it is far below the float estimator's own error."""
    yc = ca.if_else(y < EXP_CUT, y, EXP_CUT) / 64
    p = 1 / math.factorial(15)
    for k in range(14, -1, -1):  # Horner: sum_k (-yc)^k / k!
        p = 1 / math.factorial(k) - yc * p
    for _ in range(6):
        p = p * p
    return ca.if_else(y < EXP_CUT, p, 0)


#: The modulating functions by name (the one place a new one is registered).
MODULATIONS = {m.name: m for m in (Tau2(), Exponential())}


def resolve_modulation(name: str, filter_rate: float) -> str:
    """``"auto"``: ``"exp"`` with filters, ``"tau2"`` without; else ``name``.

    Parameters
    ----------
    name : str
        ``"auto"`` or a key of :data:`MODULATIONS`.
    filter_rate : float
        Filter rate l, rad/s (0: pure integrators).

    Returns
    -------
    str
        The name of the modulating function in use.
    """
    if name == "auto":
        return "exp" if filter_rate > 0 else "tau2"
    return name
