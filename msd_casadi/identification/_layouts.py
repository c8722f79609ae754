"""Chain layouts: which filtered signals the estimator keeps, and how the
mass, damping and stiffness channels are formed from them.

With ``G = 1/(s + l)^L`` (``L = nu + 2``; pure integrators for l = 0) and a
modulating function phi (:mod:`._modulation`) the channels of one carriage
are (``F^j`` the j-fold filter, applied to zero initial state)::

    a = s^2 G[phi x] - 2 s G[phi' x] + G[phi'' x],   b = s G[phi x] - G[phi' x],
    d = G[phi x],   q = G[phi u]

with ``s F^L = F^(L-1) - l F^L`` and ``s^2 F^L = F^(L-2) - 2 l F^(L-1) + l^2 F^L``.
A layout lists the chains ``(kind, signal, factor, active levels)``:

:data:`INTEGRAL`
    Pure integrators: one chain per ``tau^k x_i`` (k = 0, 1, 2) and per
    ``tau^2 u_i`` (combining chains would cancel digits there).
:data:`FILTERED`
    tau^2 with filters: one chain ``F^1 .. F^(L+2)`` of each position, from
    which ``F^j[tau x] = tau F^j[x] - j F^(j+1)[x]`` (the s-derivative of
    ``1/(s + l)^j``, exact for zero-state filters) gives every tau-weighted
    filter; each channel is ``sum_j alpha_j(tau) F^j[x_i]`` with coefficients
    shared by all carriages.  The force chains filter ``tau^2 u_i``.
:data:`MODULATED`
    The exponential modulation: per position a chain of ``x`` (L levels) and
    one of ``E x`` (L + 1 levels, for ``F^j[tau E x] = tau F^j[E x] - j
    F^(j+1)[E x]``), per force one chain of ``phi u``.

One class per layout; a modulating function names the layout it uses.
"""

from __future__ import annotations

import math

import casadi as ca

__all__ = [
    "ChainLayout",
    "INTEGRAL",
    "FILTERED",
    "MODULATED",
    "Sensed",
    "modulated_forms",
    "tau2_forms",
]


class ChainLayout:
    """Which chains the estimator keeps and how the channels use them."""

    name = ""

    def chains(self, n: int, m: int, L: int, force_factor) -> list:
        """The chains of a model, positions first, then forces.

        Parameters
        ----------
        n : int
            Positions (carriages).
        m : int
            Forces (inputs).
        L : int
            Order of G: ``nu + 2`` integrations (or filters) per channel.
        force_factor : int or str
            Key of the force chains' input factor in
            :meth:`Modulation.factors` (:attr:`Modulation.force_factor`).

        Returns
        -------
        list of tuple
            ``(kind, signal index, input factor, active levels)`` per chain:
            kind ``"x"`` (position) or ``"u"`` (force), the 0-based index of
            the signal, the key of its factor, and how many of its levels
            are updated (the others stay zero).
        """
        raise NotImplementedError

    def levels(self, L: int) -> int:
        """Levels stored per chain (the longest chain's).

        Parameters
        ----------
        L : int
            Order of G: ``nu + 2``.

        Returns
        -------
        int
            Levels of every chain in the state (shorter chains are padded).
        """
        raise NotImplementedError

    def channels(self, reg, tau, z, x, u, lam):
        """Mass, damping and stiffness channels ``(a, b, d)`` (n x 1 each).

        Parameters
        ----------
        reg : Regressors
            The regressors being built (chain index, order, model).
        tau : casadi.SX
            Normalised time since the window's start.
        z : casadi.SX
            Chain state.
        x : casadi.SX (n,)
            Positions at tau.
        u : casadi.SX (m,)
            Forces at tau.
        lam : casadi.SX or None
            Filter rate in normalised time, ``l T``; None without filters.

        Returns
        -------
        tuple of casadi.SX
            ``a``, ``b``, ``d``: the channels multiplying M, C and K, in
            normalised-time units.
        """
        raise NotImplementedError


class _Integral(ChainLayout):
    name = "integral"

    def chains(self, n, m, L, force_factor):
        return [("x", i, k, L) for i in range(n) for k in range(3)] + [
            ("u", i, force_factor, L) for i in range(m)
        ]

    def levels(self, L):
        return L

    def channels(self, reg, tau, z, x, u, lam):
        def J(i, k, j):
            if j == 0:
                return tau**k * x[i]
            return z[reg.index("x", i, k, j)]

        L = reg.order
        forms = [tau2_forms(lambda k, j, i=i: J(i, k, j), L, lam) for i in range(reg.model.n)]
        return tuple(ca.vertcat(*[f[r] for f in forms]) for r in range(3))


class _Filtered(ChainLayout):
    name = "filtered"

    def chains(self, n, m, L, force_factor):
        return [("x", i, 0, L + 2) for i in range(n)] + [
            ("u", i, force_factor, L) for i in range(m)
        ]

    def levels(self, L):
        return L + 2

    def channels(self, reg, tau, z, x, u, lam):
        # every channel is sum_j alpha_j(tau, lam) F^j[x_i]: the coefficients
        # come from placeholder symbols once and are shared by all carriages
        w = _tau_filtered(tau)
        fs = ca.SX.sym("F", reg.levels + 1)  # F^0 (the sample) .. F^(L+2)

        def Jg(k, j):
            return sum(c * fs[j + r] for r, c in enumerate(w[k](j)))

        coef = [ca.jacobian(g, fs) for g in tau2_forms(Jg, reg.order, lam)]

        def vals(i):
            c0 = reg.index("x", i, 0, 1)
            return [x[i]] + [z[c0 + j] for j in range(reg.levels)]

        n = reg.model.n
        return tuple(ca.vertcat(*[_combine(coef[r], vals(i)) for i in range(n)]) for r in range(3))


class _Modulated(ChainLayout):
    name = "modulated"

    def chains(self, n, m, L, force_factor):
        return (
            [("x", i, 0, L) for i in range(n)]
            + [("x", i, "e", L + 1) for i in range(n)]
            + [("u", i, force_factor, L) for i in range(m)]
        )

    def levels(self, L):
        return L + 1

    def channels(self, reg, tau, z, x, u, lam):
        # F^j[phi^(r) x] from the chains of x and of E x: phi = 1 - (1 + lam tau) E,
        # phi' = lam^2 tau E, phi'' = lam^2 (1 - lam tau) E, and
        # F^j[tau E x] = tau F^j[E x] - j F^(j+1)[E x]
        L = reg.order
        fx = ca.SX.sym("Fx", L + 1)  # F^0 (the sample) .. F^L of x
        fe = ca.SX.sym("Fe", L + 2)  # F^0 .. F^(L+1) of E x

        def Jphi(r, j):
            Fe, Fte = fe[j], tau * fe[j] - j * fe[j + 1]
            return (fx[j] - Fe - lam * Fte, lam**2 * Fte, lam**2 * Fe - lam**3 * Fte)[r]

        syms = ca.vertcat(fx, fe)
        coef = [ca.jacobian(g, syms) for g in modulated_forms(Jphi, L, lam)]
        E = reg.modulation_.factors(tau, lam)["e"]

        def vals(i):
            cx, ce = reg.index("x", i, 0, 1), reg.index("x", i, "e", 1)
            return (
                [x[i]]
                + [z[cx + j] for j in range(L)]
                + [E * x[i]]
                + [z[ce + j] for j in range(L + 1)]
            )

        n = reg.model.n
        return tuple(ca.vertcat(*[_combine(coef[r], vals(i)) for i in range(n)]) for r in range(3))


class Sensed(ChainLayout):
    """Velocities and accelerations (and mixes with positions), exponential modulation.

    A carriage measured as the k-th derivative of its position (``y``: 0,
    ``v``: 1, ``a``: 2) gives ``s = x^(k)``.  With ``D`` the largest k, the
    model differentiated D times, ``M x^(2+D) + C x^(1+D) + K x^(D) =
    B u^(D)``, holds the measured signals only: ``x^(p) = s^(p-k)``.  Every
    term is then ``G[phi g^(p)] = sum_r (-1)^r C(p, r) s^(p-r) G[phi^(r) g]``
    (integration by parts), which carries no initial value when ``phi`` and
    its first ``p - 1`` derivatives vanish at the window's start.  A sensor
    with an unknown constant offset (upper case, an accelerometer's bias)
    raises D to at least k + 1: every term of its signal is then a
    derivative, in which the constant vanishes exactly.  So phi has
    ``K = 2 + D - min k`` vanishing derivatives, ``phi = 1 - E P_K(l tau)``
    with ``P_K`` the Taylor polynomial of ``e^(l tau)`` of degree ``K - 1``
    (``K = 2``: the default modulation), and ``G = 1/(s + l)^L``, ``L = nu +
    K``.  Each derivative is ``phi^(r) = E p_r(tau)`` (``r >= 1``) with
    ``p_(r+1) = p_r' - l p_r``, and ``F^j[tau^k E g] = sum_q C(k, q)
    tau^(k-q) (-1)^q j (j+1) .. (j+q-1) F^(j+q)[E g]``: per signal a chain
    of ``g`` (L levels) and one of ``E g`` (L + K - 1 levels).  The forces
    get the same two chains (their channel is ``G[phi u^(D)]``).  All
    positions (D = 0) is :data:`MODULATED`.

    In normalised time the row of carriage j scales by ``T^(k_j)``
    (:meth:`time_powers`): ``M T^(k-2) a + C T^(k-1) b + K T^k d = B q``.

    Parameters
    ----------
    sensors : sequence of str
        ``"y"``, ``"v"`` or ``"a"`` per carriage.
    """

    name = "sensed"

    def __init__(self, sensors):
        from ..model import SENSOR_ORDER

        self.sensors = tuple(sensors)
        self.k = [SENSOR_ORDER[s] for s in self.sensors]
        # a sensor with an offset (upper case) needs every term of its signal
        # differentiated at least once: D >= k + 1 removes the constant
        self.D = max(k + s.isupper() for k, s in zip(self.k, self.sensors))
        self.K = 2 + self.D - min(self.k)

    def chains(self, n, m, L, force_factor):
        long = L + self.K - 1
        return (
            [("x", i, 0, L) for i in range(n)]
            + [("x", i, "e", long) for i in range(n)]
            + [("u", i, 0, L) for i in range(m)]
            + [("u", i, "e", long) for i in range(m)]
        )

    def levels(self, L):
        return L + self.K - 1

    def time_powers(self) -> list:
        """``k_j`` per carriage: its row of the identity is scaled by ``T^(k_j)``."""
        return list(self.k)

    def _operators(self, reg, tau, lam):
        """The operator ``O_p`` (p = 0 .. K) as coefficient rows on a signal's
        ``[F^0 .. F^L of g, F^0 .. F^(L+K-1) of E g]``."""
        L, K = reg.order, self.K
        fg = ca.SX.sym("Fg", L + 1)
        fe = ca.SX.sym("Fe", L + K)
        # p_r: phi^(r) = [r == 0] + E p_r(tau), coefficients of tau^0, tau^1, ...
        polys = [[-(lam**i) / math.factorial(i) for i in range(K)]]
        for _ in range(K):
            prev = polys[-1]
            deriv = [i * prev[i] for i in range(1, len(prev))] + [0]
            polys.append([deriv[i] - lam * prev[i] for i in range(len(prev))])

        def f_tau_e(kk, j):  # F^j[tau^kk E g]
            total = 0
            for q in range(kk + 1):
                rising = math.prod(range(j, j + q))  # j (j+1) .. (j+q-1); 1 for q = 0
                if rising == 0 and q > 0:
                    continue
                total += math.comb(kk, q) * tau ** (kk - q) * (-1) ** q * rising * fe[j + q]
            return total

        def f_phi(r, j):  # F^j[phi^(r) g]
            val = fg[j] if r == 0 else 0
            for kk, c in enumerate(polys[r]):
                if not (isinstance(c, (int, float)) and c == 0):
                    val = val + c * f_tau_e(kk, j)
            return val

        def s_pow(q, r):  # s^q F^L[phi^(r) g] = sum_i C(q, i) (-l)^i F^(L-q+i)
            return sum(math.comb(q, i) * (-lam) ** i * f_phi(r, L - q + i) for i in range(q + 1))

        syms = ca.vertcat(fg, fe)
        ops = []
        for p_ in range(K + 1):
            op = sum((-1) ** r * math.comb(p_, r) * s_pow(p_ - r, r) for r in range(p_ + 1))
            ops.append(ca.jacobian(op, syms))
        return ops

    def _values(self, reg, z, kind, i, sample, E):
        L = reg.order
        cg, ce = reg.index(kind, i, 0, 1), reg.index(kind, i, "e", 1)
        return (
            [sample]
            + [z[cg + j] for j in range(L)]
            + [E * sample]
            + [z[ce + j] for j in range(L + self.K - 1)]
        )

    def channels(self, reg, tau, z, x, u, lam):
        ops = self._operators(reg, tau, lam)
        E = reg.modulation_.factors(tau, lam)["e"]
        D, rows = self.D, ([], [], [])
        for i in range(reg.model.n):
            vals = self._values(reg, z, "x", i, x[i], E)
            for r, p_ in enumerate((2 + D - self.k[i], 1 + D - self.k[i], D - self.k[i])):
                rows[r].append(_combine(ops[p_], vals))
        self._q = ca.vertcat(
            *[_combine(ops[D], self._values(reg, z, "u", i, u[i], E)) for i in range(u.numel())]
        )
        return tuple(ca.vertcat(*r) for r in rows)

    def force_channel(self, reg, tau, z, u, lam):
        """``G[phi u^(D)]`` of every force (after :meth:`channels`)."""
        return self._q


INTEGRAL = _Integral()
FILTERED = _Filtered()
MODULATED = _Modulated()


def modulated_forms(Jphi, L, lam):
    """(a, b, d) of one carriage from ``Jphi(r, j) = F^j[phi^(r) x]``
    (or ``I^j`` when ``lam`` is None), ``L`` the order of G:
    ``phi x'' = (phi x)'' - 2 (phi' x)' + phi'' x`` and
    ``phi x' = (phi x)' - phi' x``, whose Laplace transforms carry no
    initial condition when ``phi(0) = phi'(0) = 0``."""

    def s1(r):  # s F^L [phi^(r) x]
        return Jphi(r, L - 1) if lam is None else Jphi(r, L - 1) - lam * Jphi(r, L)

    def s2(r):  # s^2 F^L [phi^(r) x]
        if lam is None:
            return Jphi(r, L - 2)
        return Jphi(r, L - 2) - 2 * lam * Jphi(r, L - 1) + lam**2 * Jphi(r, L)

    return (s2(0) - 2 * s1(1) + Jphi(2, L), s1(0) - Jphi(1, L), Jphi(0, L))


def tau2_forms(J, L, lam):
    """(a, b, d) of one carriage for the paper's tau^2 from
    ``J(k, j) = F^j[tau^k x]`` (j = 0: the sample itself): phi = tau^2,
    phi' = 2 tau, phi'' = 2 in :func:`modulated_forms` (the factors 2 are
    exact in floating point)."""
    return modulated_forms(lambda r, j: (J(2, j), 2 * J(1, j), 2 * J(0, j))[r], L, lam)


def _tau_filtered(tau):
    """Coefficients ``w[k][j]`` with ``F^j[tau^k g] = sum_r w[k][j][r] F^(j+r)[g]``
    (k = 0, 1, 2; r = 0 .. k): from ``F^j[tau g] = tau F^j[g] - j F^(j+1)[g]``."""
    return {
        0: lambda j: [1],
        1: lambda j: [tau, -j],
        2: lambda j: [tau**2, -2 * j * tau, j * (j + 1)],
    }


def _combine(coef, vals):
    """``sum_j coef[j] vals[j]`` without the structurally zero coefficients
    (``coef``: a row of shared channel coefficients, ``vals``: one carriage's
    sample and chain levels)."""
    terms = [
        coef[j] * vals[j]
        for j in range(len(vals))
        if not (coef[j].is_constant() and float(coef[j]) == 0)
    ]
    return sum(terms[1:], terms[0])
