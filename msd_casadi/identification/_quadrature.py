"""Quadratures of the integral chains: the discrete update of every level.

A quadrature is a linear multistep rule: its weights multiply the level's
derivative at the new sample and at past samples.  With a filter
``1/(s + l)`` the new sample's ``-l z`` is taken implicitly (the rule stays
A-stable for any ``l h``).  A rule that needs past samples the window does
not have yet starts with ``n_start`` special steps (:meth:`Quadrature.start`).

One class per rule, registered in :data:`QUADRATURES`.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["Quadrature", "Trapezoid", "AdamsMoulton4", "QUADRATURES"]


class Quadrature:
    """A linear multistep rule for the chains.

    Attributes
    ----------
    name : str
        Its name in :class:`~msd_casadi.identification.EstimatorSettings`.
    weights : tuple of float
        Weights of the derivative at samples n+1, n, n-1, ... (times h).
    n_start : int
        Start-up steps of a window (0: none).
    """

    name = ""
    weights: tuple = ()
    n_start = 0

    @property
    def depth(self) -> int:
        """Past derivative samples the rule reads (kept in the state)."""
        return len(self.weights) - 1

    def step_coefficients(self, h, lam=None):
        """Coefficients of one level's update ``z_new = c_z z + sum_r c_r f_r``.

        ``f_0`` is the level's input at the new sample, ``f_r`` (r >= 1) its
        derivative r samples back.  With a filter the new sample's
        ``-lam z_new`` is taken implicitly, which scales every coefficient by
        ``1 / (1 + w_0 h lam)``.

        Parameters
        ----------
        h : float or casadi.SX
            Normalised sample time ``dt / T``.
        lam : casadi.SX, optional
            Filter rate in normalised time, ``l T``; None without filters.

        Returns
        -------
        c_z : casadi.SX or None
            Factor on the level's previous value (None without filters: 1,
            no operation).
        c : list
            ``c_0, c_1, ...``: ``h`` times the rule's weights (and the gain
            with a filter).
        """
        if lam is None:
            return None, [h * w for w in self.weights]
        gain = 1 / (1 + self.weights[0] * h * lam)
        return gain, [(gain * h) * w for w in self.weights]

    def rebuild_chain_function(self, levels: int, lam_of) -> ca.Function | None:
        """The start-up rebuild of one chain (None when ``n_start`` is 0).

        Parameters
        ----------
        levels : int
            Levels of the chain.
        lam_of : callable
            ``lam_of(T)``: the filter rate in normalised time, ``l T``, for
            the time scale symbol T, or None without filters.

        Returns
        -------
        casadi.Function or None
            The chain and its derivative history at the end of the start-up
            from the level-1 input at the window's first samples (see
            :meth:`AdamsMoulton4.rebuild_chain_function`); None here.
        """
        return None


class Trapezoid(Quadrature):
    """The trapezoidal rule: second order, no start-up."""

    name = "trapezoid"
    weights = (0.5, 0.5)
    n_start = 0


class AdamsMoulton4(Quadrature):
    """Fourth-order Adams-Moulton with a cubic start.

    The rule needs three past samples: the first two steps of a window are
    placeholders and the third rebuilds every chain from the cubic through
    the window's first four samples (:meth:`rebuild_chain_function`).  Its
    interior weights give the trapezoid's noise gain with a discretisation
    bias that is negligible.
    """

    name = "am4"
    weights = (9 / 24, 19 / 24, -5 / 24, 1 / 24)
    n_start = 3

    def rebuild_chain_function(self, levels: int, lam_of) -> ca.Function:
        """One chain (all its levels) at the fourth sample of a window, every
        level from the cubic through its first four samples (replaces the
        low-order start).  Inputs: the level-1 input at t0..t3.
        Outputs: the chain at t3 and its derivatives at t3, t2, t1.

        Without a filter each level is the integral of the cubic through its
        input.  With one, level values z1..z3 at t1..t3 (z0 = 0) solve
        ``z_i = sum over the first i intervals of the cubic's integral of
        (input - lam z)``: a 3 x 3 system, the same for every level, solved
        by Cramer's rule (no square root, no pivoting: its matrix is
        ``I + lam h / 24 C`` with C the rules' cumulative weights)."""
        h, T = ca.SX.sym("h"), ca.SX.sym("T")
        L = levels
        level = self._rebuild_level(h, lam_of(T))
        g = [ca.SX.sym(f"g{r}") for r in range(4)]
        vals, ders = [list(g)], []  # input samples t0..t3 of each level
        for _ in range(L):
            zi, di = level(vals[-1])
            ders.append(di)
            vals.append(zi)  # this level at t0..t3 feeds the next level
        z3 = ca.vertcat(*[vals[j + 1][3] for j in range(L)])
        hist = [ca.vertcat(*[ders[j][r] for j in range(L)]) for r in (3, 2, 1)]
        return ca.Function(
            "msd_kernel_rebuild_chain",
            [*g, h, T],
            [z3, *hist],
            ["g0", "g1", "g2", "g3", "h", "T"],
            ["z_next", "f0_next", "f1_next", "f2_next"],
        )

    @staticmethod
    def _rebuild_level(h, lam):
        """``level(g) -> (z, d)``: one level of the rebuild from its input
        ``g`` at t0..t3, its values ``z`` at t0..t3 (``z[0]`` = 0) and its
        derivatives ``d`` at t0..t3 (:meth:`rebuild_chain_function`)."""
        rules = ((9, 19, -5, 1), (-1, 13, 13, -1), (1, -5, 19, 9))
        cum = np.cumsum(np.array(rules, dtype=float), axis=0)  # rows t1..t3, cols t0..t3
        Minv = None
        if lam is not None:
            Minv = _inv3(ca.SX.eye(3) + (lam * h / 24) * ca.DM(cum[:, 1:]))

        def level(gi):
            rhs = [h / 24 * sum(c * gv for c, gv in zip(row, gi)) for row in cum]
            if lam is None:
                return [ca.SX(0)] + rhs, gi
            zi = [ca.SX(0)] + [sum(Minv[r, c] * rhs[c] for c in range(3)) for r in range(3)]
            return zi, [gv - lam * zv for gv, zv in zip(gi, zi)]

        return level

    def rebuild_level_functions(self, lam_of) -> dict:
        """:meth:`rebuild_chain_function` one level at a time.

        The same expressions (:meth:`_rebuild_level`) as Functions of one
        level's input, with the values every level shares (functions of
        ``h`` and ``T`` only: the filter's 3 x 3 inverse, ``h / 24``) hoisted
        into an input ``co`` (CasADi's ``extract_parametric``): the first
        level reads its input at t0, the later ones start from 0 there (the
        level before's value at the window's start).

        Parameters
        ----------
        lam_of : callable
            As for :meth:`rebuild_chain_function`.

        Returns
        -------
        dict
            ``"shared"``: ``(h, T) -> co``; ``"first"``: ``(g[4], co) -> (z[3],
            d[3])``; ``"next"``: ``(g[3], co) -> (z[3], d[3])``: the level's
            values at t1..t3 (the next level's inputs) and its derivatives at
            t3, t2, t1 (the integrand history, newest first).
        """
        h, T = ca.SX.sym("h"), ca.SX.sym("T")
        level = self._rebuild_level(h, lam_of(T))
        g4, g3 = ca.SX.sym("g", 4), ca.SX.sym("g", 3)
        outs = []
        for gi in ([g4[r] for r in range(4)], [ca.SX(0)] + [g3[r] for r in range(3)]):
            zi, di = level(gi)
            outs += [ca.vertcat(*zi[1:]), ca.vertcat(*[di[r] for r in (3, 2, 1)])]
        ex, co, vals = ca.extract_parametric(ca.vertcat(*outs), ca.vertcat(h, T))
        co, vals = ca.vertcat(*co), ca.vertcat(*vals)
        parts = ca.vertsplit(ex, [0, 3, 6, 9, 12])
        return {
            "shared": ca.Function("msd_kernel_rebuild_shared", [h, T], [vals], ["h", "T"], ["co"]),
            "first": ca.Function(
                "msd_kernel_rebuild_first", [g4, co], parts[:2], ["g", "co"], ["z", "d"]
            ),
            "next": ca.Function(
                "msd_kernel_rebuild_next", [g3, co], parts[2:], ["g", "co"], ["z", "d"]
            ),
        }


def _inv3(M):
    """Inverse of a 3 x 3 SX matrix by its adjugate (branch-free, no libm)."""
    c = [
        [
            M[(r + 1) % 3, (k + 1) % 3] * M[(r + 2) % 3, (k + 2) % 3]
            - M[(r + 1) % 3, (k + 2) % 3] * M[(r + 2) % 3, (k + 1) % 3]
            for k in range(3)
        ]
        for r in range(3)
    ]  # cofactors
    det = M[0, 0] * c[0][0] + M[0, 1] * c[0][1] + M[0, 2] * c[0][2]
    return ca.SX(ca.vertcat(*[ca.horzcat(*[c[k][r] / det for k in range(3)]) for r in range(3)]))


#: The quadratures by name (the one place a new rule is registered).
QUADRATURES = {q.name: q for q in (Trapezoid(), AdamsMoulton4())}
