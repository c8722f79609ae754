"""Integral-chain regressors of the algebraic identity, derived in CasADi.

For a window starting at ``t0``, with ``tau = t - t0`` and ``I^j`` the j-fold
iterated integral from ``t0``, multiplying every row of

    M x'' + C x' + K x = B u

by ``tau^2`` and integrating twice removes the unknown initial position and
velocity (in the Laplace domain: two derivatives in ``s`` then division by
``s^2``).  With

    a(x) = tau^2 x - 4 I(tau x) + 2 I^2(x)      (mass channel)
    b(x) = I(tau^2 x) - 2 I^2(tau x)            (damping channel)
    d(x) = I^2(tau^2 x)                         (stiffness channel)
    q(u) = I^2(tau^2 u)                         (force channel)

the identity ``M a(x) + C b(x) + K d(x) = B q(u)`` holds for every
``t >= t0`` and is affine in theta, i.e. ``P(t) theta = Q(t)``.  ``nu`` extra
integrations apply ``I^nu`` to both sides.

Stable filters (``filter_rate`` l > 0): every integrator ``1/s`` of the chains
becomes the low-pass ``1/(s + l)``, i.e. the division by ``s^(nu+2)`` after the
two ``s``-derivatives becomes ``G(s) = 1/(s + l)^(nu+2)``.  The derivatives
still remove the initial position and velocity exactly; the chains forget at
rate l instead of accumulating noise as random walks.  With
``F^j = 1/(s + l)^j`` applied to a signal, ``L = nu + 2``,
``sF^L = F^(L-1) - l F^L`` and ``s^2F^L = F^(L-2) - 2 l F^(L-1) + l^2 F^L``:

    a(x) = 2 F^L[x] - 4 sF^L[tau x] + s^2F^L[tau^2 x]
    b(x) = -2 F^L[tau x] + sF^L[tau^2 x]
    d(x) = F^L[tau^2 x],     q(u) = F^L[tau^2 u]

(l = 0 gives the integral form above).  With filters the chains are laid out
differently: one chain ``F^1 .. F^(L+2)`` of each position ``x_i``, from which
``F^j[tau x] = tau F^j[x] - j F^(j+1)[x]`` and
``F^j[tau^2 x] = tau^2 F^j[x] - 2 j tau F^(j+1)[x] + j (j+1) F^(j+2)[x]``
(the s-derivative of ``1/(s + l)^j``; exact for zero-state filters, and the
combination obeys the same ODE as the chain it replaces), so every channel is
``sum_j alpha_j(tau) F^j[x_i]`` with coefficients shared by all carriages:
L + 2 levels per position instead of 3 L.  (Without filters the integral
layout keeps one chain per ``tau^k x_i``: there the combination would cancel
digits.)  A weight ``w(tau)`` of the normal
equations (``weight_power`` q > 0) uses ``w = 1 / max(sigma, sigma_min)^q``
with sigma the normalised time below: the variance of a row's equation error
grows like ``tau^4`` (the ``tau^2`` factors on the noise), so q = 4 is the
inverse-variance weighting.

Modulating function (``modulation="exp"``, filters only).  Multiplying by
tau^2 is one way to remove the initial conditions: any ``phi(tau)`` with
``phi(0) = phi'(0) = 0`` does it, since ``phi x'' = (phi x)'' - 2 (phi' x)' +
phi'' x`` and ``phi x' = (phi x)' - phi' x`` have no initial value in their
Laplace transforms:

    a = s^2 G[phi x] - 2 s G[phi' x] + G[phi'' x],   b = s G[phi x] - G[phi' x],
    d = G[phi x],   q = G[phi u]

(phi = tau^2 gives the channels above).  tau^2 keeps discounting the start of
the window; ``phi = 1 - (1 + lam tau) E``, ``E = e^(-lam tau)``, rises to 1
within a few ``1/lam`` (lam the filter rate), with ``phi' = lam^2 tau E`` and
``phi'' = lam^2 (1 - lam tau) E``.  The modulated layout has per position a
chain of ``x`` (L levels) and one of ``E x`` (L + 1 levels, for
``F^j[tau E x] = tau F^j[E x] - j F^(j+1)[E x]``), per force one chain of
``phi u``.  E is computed without libm (:func:`_exp_neg`); the ``E x`` chains
are set to 0 once ``lam tau > 80`` (:meth:`Regressors._keep`).

The chain state holds ``J[k, j] = I^j(tau^k x)`` (or ``F^j``) for
``k = 0, 1, 2`` and ``j = 1 .. nu + 2`` for every position, and
``I^j(tau^2 u)`` for every force.

Time is normalised: chains are integrated in ``sigma = tau / T`` for a time
scale ``T`` (by default the window length), so all integrals stay O(signal)
and single precision works.  In normalised time the identity reads
``M a / T^2 + C b / T + K d = B q`` with every channel in sigma units; theta
stays in SI units.  The filter rate in normalised time is ``l T``.

Everything here is a CasADi ``Function`` built from the model's expressions;
the estimator, the batch path and the generated C all call these.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..model import Model

__all__ = ["Regressors", "QUADRATURES", "MODULATIONS"]

#: Modulating functions phi(tau) (phi(0) = phi'(0) = 0 removes the initial
#: position and velocity): the paper's tau^2, or 1 - (1 + l tau) e^(-l tau)
#: with l the filter rate (module notes).
MODULATIONS = ("tau2", "exp")

#: Quadrature of the chains: weights applied to the integrand at samples
#: n+1, n, n-1, n-2, and the number of start-up steps of a window.  The
#: fourth-order Adams-Moulton rule needs three past samples: the first two
#: steps of a window are placeholders and the third rebuilds every chain from
#: the cubic through the window's first four samples (see ``start``).
QUADRATURES = {
    # name: (weights, number of start-up steps)
    "trapezoid": ((0.5, 0.5), 0),
    "am4": ((9 / 24, 19 / 24, -5 / 24, 1 / 24), 3),
}


class Regressors:
    """Symbolic integral chains and regressors ``P(t) theta = Q(t)`` of a model.

    Parameters
    ----------
    model : Model
        The mechanical model (any topology).
    nu : int, default 0
        Extra integrations applied to both sides of the identity.
    quadrature : {"am4", "trapezoid"}, default "am4"
        Discrete update of the chains.  ``"trapezoid"`` is second order;
        ``"am4"`` (Adams-Moulton, fourth order, with a cubic start) makes the
        discretisation bias negligible at the same noise gain (interior
        weights are the trapezoid's).
    filter_rate : float, default 0
        l (rad/s): every integrator of the chains becomes ``1/(s + l)``
        (module notes).  0: pure integrators, the identity as derived.
    weight_power : float, default 0
        q: the normal equations accumulate ``h w P^T P`` with
        ``w = 1 / max(sigma, weight_floor)^q`` (sigma = tau / T).
        0: unweighted.
    weight_floor : float, default 0.1
        sigma_min of the weight (keeps ``w <= weight_floor^-q``).
    modulation : {"tau2", "exp"}, default "tau2"
        The function multiplying the model: the paper's tau^2, or
        ``1 - (1 + l tau) e^(-l tau)`` at the filter rate (module notes;
        needs ``filter_rate > 0``).

    Attributes (all CasADi Functions, named, with named inputs and outputs)
    ----------
    ode : ``msd_chain_ode(tau, z, x, u, T) -> dz``
        Continuous chain dynamics in normalised time (T enters through the
        filter rate ``l T`` only).
    channels : ``msd_channels(tau, z, x, u, T) -> a, b, d, q``
    regressor : ``msd_regressor(tau, z, x, u, T) -> P, Q``
        P (n x p) and Q (n x 1) from the chain state at time tau.
    residual : ``msd_residual(tau, z, x, u, T, theta) -> r``
        ``P theta - Q``.
    init : ``msd_est_init(x, u) -> S``
        Estimator state at the first sample of a window.
    step : ``msd_est_step(S, x, u, s, h, T) -> S``
        One sample: chains by quadrature, then ``A += h w P^T P``,
        ``b += h w P^T Q`` (w = 1 unless weighted).  ``s`` counts the steps already taken in the window
        (0 for the step from the window's first sample to its second), ``h``
        is the normalised sample time ``dt / T``.  Valid for
        ``s >= n_start``.
    start : ``msd_est_start(S, x, u, s, h, T) -> S`` or None
        The steps ``s < n_start`` of a window (None for the trapezoid).
        The normal equations start accumulating at sample ``n_start``; the
        identity holds at every sample, so starting later is consistent.
    step_solve : ``msd_est_step_solve(S, x, u, s, h, T) -> S_next, theta, rcond, residual``
        ``step`` followed by ``solve``.
    kernels : dict of Functions
        The same estimator split into parts with separate arguments, as the
        generated C calls them: ``init(x, u) -> f0``;
        ``advance(z, f0.., x, u, s, h, T) -> z_next, f_next`` (the caller keeps
        the integrand history); ``accumulate(z, A, b, c, x, u, s, h, T) ->
        A_next, b_next, c_next`` (z: chains at the new sample);
        ``start(z, f0, x, u, s, h, T)`` for the first ``n_start - 1`` steps and
        ``rebuild_chain(g0..g3, h, T)`` applied to every chain at the last
        start-up step; ``solve(A, b, c) -> theta, rcond, residual``.  The
        functions above are these kernels composed on one state vector S.
    """

    def __init__(
        self,
        model: Model,
        nu: int = 0,
        quadrature: str = "am4",
        filter_rate: float = 0.0,
        weight_power: float = 0.0,
        weight_floor: float = 0.1,
        modulation: str = "tau2",
    ):
        if int(nu) != nu or nu < 0:
            raise ValueError(f"extra integrations nu must be an integer >= 0, got {nu!r}")
        if quadrature not in QUADRATURES:
            raise ValueError(f"quadrature must be one of {sorted(QUADRATURES)}, got {quadrature!r}")
        if not (np.isfinite(filter_rate) and filter_rate >= 0):
            raise ValueError(f"filter_rate must be a number >= 0 (rad/s), got {filter_rate!r}")
        if not (np.isfinite(weight_power) and weight_power >= 0):
            raise ValueError(f"weight_power must be a number >= 0, got {weight_power!r}")
        if not (np.isfinite(weight_floor) and 0 < weight_floor <= 1):
            raise ValueError(f"weight_floor must be in (0, 1], got {weight_floor!r}")
        if modulation not in MODULATIONS:
            raise ValueError(f"modulation must be one of {sorted(MODULATIONS)}, got {modulation!r}")
        if modulation == "exp" and filter_rate == 0:
            raise ValueError("modulation 'exp' needs filter_rate > 0 (its rate is the filter rate)")
        self.model = model
        self.nu = int(nu)
        self.quadrature = quadrature
        self.filter_rate = float(filter_rate)
        self.weight_power = float(weight_power)
        self.weight_floor = float(weight_floor)
        self.modulation = modulation
        self._rule, self.n_start = QUADRATURES[quadrature]
        self.depth = len(self._rule) - 1  # integrand samples kept in the state
        n, m, p = model.n, model.n_inputs, model.n_params
        L = self.nu + 2  # order of G(s): integrations (or filters) per channel
        self.order = L
        # chains: (kind, signal index, power k of tau in the input, active levels)
        if self.filter_rate == 0:
            # integral layout: one chain per tau^k x_i (k = 0, 1, 2) and per tau^2 u_i
            self.layout_kind = "integral"
            self.chains = [("x", i, k, L) for i in range(n) for k in range(3)] + [
                ("u", i, 2, L) for i in range(m)
            ]
            self.levels = L
        elif modulation == "exp":
            # modulated layout: per position a chain of x_i (L levels) and one of
            # E x_i (L + 1 levels; F^j[tau E x] from F^j and F^(j+1)), per force
            # one chain of phi u_i (L levels)
            self.layout_kind = "modulated"
            self.chains = (
                [("x", i, 0, L) for i in range(n)]
                + [("x", i, "e", L + 1) for i in range(n)]
                + [("u", i, "phi", L) for i in range(m)]
            )
            self.levels = L + 1
        else:
            # filtered layout: one chain per x_i with L + 2 levels; the tau-weighted
            # filters follow from F^j[tau g] = tau F^j[g] - j F^(j+1)[g]
            # (d/ds of 1/(s + l)^j), exact for the zero-state filters.  The
            # force chains filter tau^2 u_i and use L of their L + 2 levels.
            self.layout_kind = "filtered"
            self.chains = [("x", i, 0, L + 2) for i in range(n)] + [
                ("u", i, 2, L) for i in range(m)
            ]
            self.levels = L + 2
        self.n_chains = len(self.chains)
        self.n_z = self.n_chains * self.levels

        tau = ca.SX.sym("tau")
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        z = ca.SX.sym("z", self.n_z)
        T = ca.SX.sym("T")
        self._sym = dict(tau=tau, x=x, u=u, z=z, T=T)

        # integrand of every integrator: dz/dtau = f(tau, z, x, u)
        lam = self._lam(T)
        f = self._integrand(tau, z, x, u, lam)
        if lam is not None:
            f = f - lam * z
        self.ode = ca.Function(
            "msd_chain_ode", [tau, z, x, u, T], [f], ["tau", "z", "x", "u", "T"], ["dz"]
        )

        a, b, d, q = self._channels(tau, z, x, u, lam)
        self.channels = ca.Function(
            "msd_channels",
            [tau, z, x, u, T],
            [a, b, d, q],
            ["tau", "z", "x", "u", "T"],
            ["a", "b", "d", "q"],
        )
        theta = model.theta
        r = (
            ca.mtimes(model.M, a) / T**2
            + ca.mtimes(model.C, b) / T
            + ca.mtimes(model.K, d)
            - ca.mtimes(ca.DM(model.B), q)
        )
        P = ca.jacobian(r, theta)
        Q = -ca.substitute(r, theta, ca.DM.zeros(p))
        if ca.depends_on(P, theta):
            raise ValueError("the identity is not affine in theta: check the model")
        self.regressor = ca.Function(
            "msd_regressor", [tau, z, x, u, T], [P, Q], ["tau", "z", "x", "u", "T"], ["P", "Q"]
        )
        self.residual = ca.Function(
            "msd_residual",
            [tau, z, x, u, T, theta],
            [ca.mtimes(P, theta) - Q],
            ["tau", "z", "x", "u", "T", "theta"],
            ["r"],
        )
        self._build_estimator(P, Q)

    # -- symbolic structure -------------------------------------------------
    def _lam(self, T):
        """Filter rate in normalised time (``l T``), or None without filters
        (so the unfiltered expressions carry no extra operation)."""
        return None if self.filter_rate == 0 else self.filter_rate * T

    def _index(self, kind, i, k, j):
        """Position in z of level ``j`` (1-based) of the chain filtering
        ``tau^k x_i`` (kind 'x') or ``tau^2 u_i`` (kind 'u'): ``I^j`` or
        ``F^j`` of that signal."""
        for c, (kd, ii, kk, _) in enumerate(self.chains):
            if kd == kind and ii == i and kk == k:
                return c * self.levels + (j - 1)
        raise KeyError(f"no chain for {kind}{i} tau^{k} in the {self.layout_kind} layout")

    def _modulator(self, tau, lam):
        """Factors of the chain inputs at tau: ``{k: tau^k}``, and with the
        exponential modulation ``"e"``: ``E = exp(-lam tau)`` and ``"phi"``:
        ``phi = 1 - (1 + lam tau) E``."""
        out = {k: tau**k for k in range(3)}
        if self.modulation == "exp":
            E = _exp_neg(lam * tau)
            out["e"] = E
            out["phi"] = 1 - (1 + lam * tau) * E
        return out

    def _integrand(self, tau, z, x, u, lam=None):
        L = self.levels
        f = [None] * self.n_z
        fac = self._modulator(tau, lam)
        for c, (kind, i, k, _) in enumerate(self.chains):
            sig = x[i] if kind == "x" else u[i]
            f[c * L] = fac[k] * sig
            for j in range(1, L):
                f[c * L + j] = z[c * L + j - 1]
        return ca.vertcat(*f)

    def _tau_filtered(self, tau):
        """Coefficients ``w[k][j]`` with ``F^j[tau^k g] = sum_r w[k][j][r] F^(j+r)[g]``
        (k = 0, 1, 2; r = 0 .. k): from ``F^j[tau g] = tau F^j[g] - j F^(j+1)[g]``."""
        return {
            0: lambda j: [1],
            1: lambda j: [tau, -j],
            2: lambda j: [tau**2, -2 * j * tau, j * (j + 1)],
        }

    def _channels(self, tau, z, x, u, lam=None):
        """Mass, damping, stiffness and force channels (I^nu of the integral
        form, or the filtered form with rate ``lam`` in normalised time)."""
        n, m, L = self.model.n, self.model.n_inputs, self.order
        if self.layout_kind == "integral":

            def J(i, k, j):
                if j == 0:
                    return tau**k * x[i]
                return z[self._index("x", i, k, j)]

            forms = [self._channel_forms(lambda k, j, i=i: J(i, k, j), L, lam) for i in range(n)]
            a, b, d = (ca.vertcat(*[f[r] for f in forms]) for r in range(3))
        elif self.layout_kind == "modulated":
            # F^j[phi^(r) x] from the chains of x and of E x: phi = 1 - (1 + lam tau) E,
            # phi' = lam^2 tau E, phi'' = lam^2 (1 - lam tau) E, and
            # F^j[tau E x] = tau F^j[E x] - j F^(j+1)[E x]
            fx = ca.SX.sym("Fx", L + 1)  # F^0 (the sample) .. F^L of x
            fe = ca.SX.sym("Fe", L + 2)  # F^0 .. F^(L+1) of E x

            def Jphi(r, j):
                Fe, Fte = fe[j], tau * fe[j] - j * fe[j + 1]
                return (fx[j] - Fe - lam * Fte, lam**2 * Fte, lam**2 * Fe - lam**3 * Fte)[r]

            syms = ca.vertcat(fx, fe)
            coef = [ca.jacobian(g, syms) for g in self._modulated_forms(Jphi, L, lam)]
            E = self._modulator(tau, lam)["e"]

            def vals(i):
                cx, ce = self._index("x", i, 0, 1), self._index("x", i, "e", 1)
                return (
                    [x[i]]
                    + [z[cx + j] for j in range(L)]
                    + [E * x[i]]
                    + [z[ce + j] for j in range(L + 1)]
                )

            a, b, d = (
                ca.vertcat(*[_combine(coef[r], vals(i)) for i in range(n)]) for r in range(3)
            )
        else:
            # every channel is sum_j alpha_j(tau, lam) F^j[x_i]: the coefficients
            # come from placeholder symbols once and are shared by all carriages
            w = self._tau_filtered(tau)
            fs = ca.SX.sym("F", self.levels + 1)  # F^0 (the sample) .. F^(L+2)

            def Jg(k, j):
                return sum(c * fs[j + r] for r, c in enumerate(w[k](j)))

            coef = [ca.jacobian(g, fs) for g in self._channel_forms(Jg, L, lam)]

            def vals(i):
                c0 = self._index("x", i, 0, 1)
                return [x[i]] + [z[c0 + j] for j in range(self.levels)]

            a, b, d = (
                ca.vertcat(*[_combine(coef[r], vals(i)) for i in range(n)]) for r in range(3)
            )
        q = ca.vertcat(
            *[
                z[self._index("u", i, 2 if self.modulation == "tau2" else "phi", L)]
                for i in range(m)
            ]
        )
        return a, b, d, q

    @staticmethod
    def _channel_forms(J, L, lam):
        """(a, b, d) of one carriage for the paper's tau^2 from
        ``J(k, j) = F^j[tau^k x]`` (j = 0: the sample itself): phi = tau^2,
        phi' = 2 tau, phi'' = 2 in :meth:`_modulated_forms` (the factors 2 are
        exact in floating point)."""
        return Regressors._modulated_forms(
            lambda r, j: (J(2, j), 2 * J(1, j), 2 * J(0, j))[r], L, lam
        )

    @staticmethod
    def _modulated_forms(Jphi, L, lam):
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

    # -- discrete estimator -------------------------------------------------
    def _advance(self, zc, F, xn, un, tau_new, h, weights, lam=None):
        """Chains at the new sample by a linear multistep rule.

        ``weights[0]`` multiplies the integrand at the new sample,
        ``weights[r]`` the one r samples back (held in ``F[r-1]``).
        Returns ``(z_new, f_new)``."""
        L = self.levels
        g = self._integrand(tau_new, zc, xn, un, lam)
        keep = self._keep(tau_new, lam)
        coef = self._step_coefficients(h, weights, lam)  # shared by every chain
        z_new, f_new = [], []
        for c in range(self.n_chains):
            sl = slice(c * L, (c + 1) * L)
            z1, f1 = self._advance_chain(
                zc[sl], [Fr[sl] for Fr in F], g[c * L], coef, lam, self.chains[c][3], keep[c]
            )
            z_new.append(z1)
            f_new.append(f1)
        return ca.vertcat(*z_new), ca.vertcat(*f_new)

    @staticmethod
    def _step_coefficients(h, weights, lam=None):
        """Coefficients of one level's update ``z_new = c_z z + sum_r c_r f_r``
        (f_0 the derivative at the new sample, f_r r samples back).  With a
        filter the new sample's ``-lam z_new`` is taken implicitly, which
        scales every coefficient by ``1 / (1 + w_0 h lam)`` (the rule stays
        A-stable for any ``lam h``)."""
        if lam is None:
            return None, [h * w for w in weights]
        gain = 1 / (1 + weights[0] * h * lam)
        return gain, [(gain * h) * w for w in weights]

    def _keep(self, tau, lam):
        """Per chain: 1, or for the chains of ``E x`` a factor that becomes 0
        once ``lam tau`` passes ``_FLUSH`` (their input is 0 from
        ``_EXP_CUT`` on and what is left decays like ``e^(-lam tau)``: below
        1e-26 of the signal at the flush, and left alone it would sink into
        subnormal numbers, which x86 computes 10-100x slower)."""
        if self.modulation != "exp":
            return [None] * self.n_chains
        flag = ca.if_else(lam * tau < _FLUSH, 1, 0)
        return [flag if k == "e" else None for (_, _, k, _) in self.chains]

    def _advance_chain(self, z, F, g, coef, lam=None, active=None, keep=None):
        """One chain: its levels in order, the input of level j at the new
        sample being level j-1 at the new sample (``g`` for level 1).

        ``F`` holds each level's derivative at past samples (``input - lam z``
        with a filter); ``coef`` from :meth:`_step_coefficients`.  Levels
        above ``active`` (a force chain in the filtered layout) are not
        read by anything: they are set to zero, no operation."""
        cz, cw = coef
        active = self.levels if active is None else active
        z_new, f_new = [], []
        for j in range(self.levels):
            if j >= active:
                z_new.append(ca.SX(0))
                f_new.append(ca.SX(0))
                continue
            f = g if j == 0 else z_new[j - 1]
            zj = z[j] if cz is None else cz * z[j]
            zj = zj + cw[0] * f
            for r in range(1, len(cw)):
                zj = zj + cw[r] * F[r - 1][j]
            if lam is not None:
                f = f - lam * zj
            if keep is not None:  # (x * 1 is x: the loop kernel's keep = 1 changes no bit)
                zj, f = zj * keep, f * keep
            z_new.append(zj)
            f_new.append(f)
        return ca.vertcat(*z_new), ca.vertcat(*f_new)

    def _rebuild_chain_function(self, h, T):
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
        L = self.levels
        lam = self._lam(T)
        g = [ca.SX.sym(f"g{r}") for r in range(4)]
        rules = ((9, 19, -5, 1), (-1, 13, 13, -1), (1, -5, 19, 9))
        cum = np.cumsum(np.array(rules, dtype=float), axis=0)  # rows t1..t3, cols t0..t3
        if lam is not None:
            Mx = ca.SX.eye(3) + (lam * h / 24) * ca.DM(cum[:, 1:])
            Minv = _inv3(Mx)
        vals, ders = [list(g)], []  # input samples t0..t3 of each level
        for _ in range(L):
            gi = vals[-1]
            rhs = [h / 24 * sum(c * gv for c, gv in zip(row, gi)) for row in cum]
            if lam is None:
                zi = [ca.SX(0)] + rhs
                ders.append(gi)
            else:
                zi = [ca.SX(0)] + [sum(Minv[r, c] * rhs[c] for c in range(3)) for r in range(3)]
                ders.append([gv - lam * zv for gv, zv in zip(gi, zi)])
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

    def _build_estimator(self, P, Q):
        nz, depth, L = self.n_z, self.depth, self.levels
        n, m, p = self.model.n, self.model.n_inputs, self.model.n_params

        # sparsity of the normal matrix: upper triangle of P^T P
        self.A_sparsity = ca.triu(ca.mtimes(P.T, P)).sparsity()
        nnzA = self.A_sparsity.nnz()

        # -- kernels: the estimator split into its parts (what the C calls) --
        zc = ca.SX.sym("z", nz)
        F = [ca.SX.sym(f"f{r}", nz) for r in range(depth)]  # integrand at n, n-1, ...
        Anz, bv, cv = ca.SX.sym("A", nnzA), ca.SX.sym("b", p), ca.SX.sym("c")
        xn, un = ca.SX.sym("x", n), ca.SX.sym("u", m)
        sidx, h, T = ca.SX.sym("s"), ca.SX.sym("h"), ca.SX.sym("T")
        lam = self._lam(T)
        tau_new = (sidx + 1) * h
        f_names = [f"f{r}" for r in range(depth)]
        kernels = {}

        z_st, f_st = self._advance(zc, F, xn, un, tau_new, h, self._rule, lam)
        kernels["advance"] = ca.Function(
            "msd_kernel_advance",
            [zc, *F, xn, un, sidx, h, T],
            [z_st, f_st],
            ["z", *f_names, "x", "u", "s", "h", "T"],
            ["z_next", "f_next"],
        )
        # the same, one chain at a time (for loops in the generated C)
        zl, Fl, g1 = (
            ca.SX.sym("z", L),
            [ca.SX.sym(f"f{r}", L) for r in range(depth)],
            ca.SX.sym("g"),
        )
        coef_l = self._step_coefficients(h, self._rule, lam)
        if self.modulation == "exp":  # the per-chain flush factor of _keep as an input
            kp = ca.SX.sym("keep")
            kernels["advance_chain"] = ca.Function(
                "msd_kernel_advance_chain",
                [zl, *Fl, g1, kp, h, T],
                list(self._advance_chain(zl, Fl, g1, coef_l, lam, keep=kp)),
                ["z", *f_names, "g", "keep", "h", "T"],
                ["z_next", "f_next"],
            )
        else:
            kernels["advance_chain"] = ca.Function(
                "msd_kernel_advance_chain",
                [zl, *Fl, g1, h, T],
                list(self._advance_chain(zl, Fl, g1, coef_l, lam)),
                ["z", *f_names, "g", "h", "T"],
                ["z_next", "f_next"],
            )
        g_all = self._integrand(tau_new, zc, xn, un, lam)
        if self.modulation == "tau2":
            kernels["integrand"] = ca.Function(
                "msd_kernel_integrand", [xn, un, sidx, h], [g_all[::L]], ["x", "u", "s", "h"], ["g"]
            )
        else:  # the modulation's rate is l T; keep: the flush factor of every chain
            keep = ca.vertcat(*[1 if k is None else k for k in self._keep(tau_new, lam)])
            kernels["integrand"] = ca.Function(
                "msd_kernel_integrand",
                [xn, un, sidx, h, T],
                [g_all[::L], keep],
                ["x", "u", "s", "h", "T"],
                ["g", "keep"],
            )
        # z here is the chains at the new sample (s + 1) h
        Pn, Qn = self.regressor(tau_new, zc, xn, un, T)
        # A + (h w) * sum of row terms: the form the generated C's row loop
        # for large models recognises (codegen_loops.RowAccumulate)
        hw = h * self._weight(tau_new)
        kernels["accumulate"] = ca.Function(
            "msd_kernel_accumulate",
            [zc, Anz, bv, cv, xn, un, sidx, h, T],
            [
                Anz + hw * _nz(ca.triu(ca.mtimes(Pn.T, Pn)), self.A_sparsity),
                bv + hw * ca.mtimes(Pn.T, Qn),
                cv + hw * ca.sumsqr(Qn),
            ],
            ["z", "A", "b", "c", "x", "u", "s", "h", "T"],
            ["A_next", "b_next", "c_next"],
        )
        if self.n_start:
            # steps 0 and 1 of a window: placeholders, no accumulation; step 2
            # rebuilds every chain (rebuild_chain).
            # The rebuild needs only the level-1 inputs at t0..t3 from the
            # history, and overwrites every chain and derivative: the start-up
            # steps store the new sample's level-1 inputs and zeros elsewhere.
            g_new = self._integrand(tau_new, zc, xn, un, lam)
            f_tr = ca.vertcat(*[g_new[i] if i % L == 0 else ca.SX(0) for i in range(nz)])
            z_tr = ca.SX.zeros(nz)
            kernels["start"] = ca.Function(
                "msd_kernel_start",
                [zc, F[0], xn, un, sidx, h, T],
                [z_tr, f_tr],
                ["z", "f0", "x", "u", "s", "h", "T"],
                ["z_next", "f_next"],
            )
            kernels["rebuild_chain"] = self._rebuild_chain_function(ca.SX.sym("h"), ca.SX.sym("T"))
        # first sample of a window: integrals zero, integrand history f_0
        tau, z = self._sym["tau"], self._sym["z"]
        # (E = 1 and phi = 0 at tau = 0 whatever T: substitute T = 1)
        f0 = ca.substitute(
            self._integrand(tau, z, xn, un, self._lam(T)),
            ca.vertcat(tau, z, T),
            ca.vertcat(ca.DM.zeros(nz + 1), 1),
        )
        kernels["init"] = ca.Function("msd_kernel_init", [xn, un], [f0], ["x", "u"], ["f0"])
        kernels["solve"] = ca.Function(
            "msd_kernel_solve",
            [Anz, bv, cv],
            list(self._solve_expr(Anz, bv, cv)),
            ["A", "b", "c"],
            ["theta", "rcond", "residual"],
        )
        self.kernels = kernels

        # -- the same kernels on one state vector S (Python, batch) ----------
        self.n_state = nz + depth * nz + nnzA + p + 1
        layout, off = {}, 0
        for name, size in (("z", nz), ("F", depth * nz), ("A", nnzA), ("b", p), ("c", 1)):
            layout[name] = slice(off, off + size)
            off += size
        self.layout = layout
        S = ca.SX.sym("S", self.n_state)
        zs = S[layout["z"]]
        Fs = [S[layout["F"]][r * nz : (r + 1) * nz] for r in range(depth)]
        normal = [S[layout["A"]], S[layout["b"]], S[layout["c"]]]
        ins = [S, xn, un, sidx, h, T]
        in_names = ["S", "x", "u", "s", "h", "T"]
        z1, f1 = kernels["advance"](zs, *Fs, xn, un, sidx, h, T)
        nrm = kernels["accumulate"](z1, *normal, xn, un, sidx, h, T)
        S_st = ca.vertcat(z1, f1, *Fs[:-1], *nrm)  # history shifts by one
        self.step = ca.Function("msd_est_step", ins, [S_st], in_names, ["S_next"])
        self.step_solve = ca.Function(
            "msd_est_step_solve",
            ins,
            [S_st, *kernels["solve"](*nrm)],
            in_names,
            ["S_next", "theta", "rcond", "residual"],
        )
        if self.n_start:
            z_tr, f_tr = kernels["start"](zs, Fs[0], xn, un, sidx, h, T)
            S_tr = ca.vertcat(z_tr, f_tr, *Fs[:-1], *normal)
            # rebuild: level-1 integrands at t0..t3 are F2, F1, F0 and f_tr
            z_rb, F_rb = [], [[], [], []]
            for c in range(self.n_chains):
                g = [Fs[2][c * L], Fs[1][c * L], Fs[0][c * L], f_tr[c * L]]
                zc_, *hc = kernels["rebuild_chain"](*g, h, T)
                z_rb.append(zc_)
                for r in range(3):
                    F_rb[r].append(hc[r])
            z_rb = ca.vertcat(*z_rb)
            S_rb = ca.vertcat(
                z_rb,
                *[ca.vertcat(*col) for col in F_rb],
                *kernels["accumulate"](z_rb, *normal, xn, un, sidx, h, T),
            )
            self.start = ca.Function(
                "msd_est_start",
                ins,
                [ca.if_else(sidx >= self.n_start - 1, S_rb, S_tr)],
                in_names,
                ["S_next"],
            )
        else:
            self.start = None
        S0 = ca.vertcat(
            ca.DM.zeros(nz), kernels["init"](xn, un), ca.DM.zeros((depth - 1) * nz + nnzA + p + 1)
        )
        self.init = ca.Function("msd_est_init", [xn, un], [S0], ["x", "u"], ["S"])
        self.solve = ca.Function(
            "msd_est_solve", [S], kernels["solve"](*normal), ["S"], ["theta", "rcond", "residual"]
        )

    def _solve_expr(self, Anz, bv, cv):
        """theta, rcond and the relative fit residual from the nonzeros of
        triu(A), b and c = int Q^T Q, symbolically."""
        Au = ca.SX(self.A_sparsity, Anz)
        A = Au + Au.T - ca.diag(ca.diag(Au))
        D, LT, perm = ca.ldl(A, True)
        theta = ca.ldl_solve(bv, D, LT, perm)
        # Pivots of the Jacobi-equilibrated matrix diag(A)^-1/2 A diag(A)^-1/2
        # are D_i / A_(p_i p_i): the conditioning figure needs no square root.
        # The first is 1 exactly and, A being positive definite, no later one
        # exceeds it (a pivot is a diagonal entry of a Schur complement): the
        # ratio of smallest to largest pivot is the smallest pivot.
        dA = ca.diag(A)
        rel = [D[i] / dA[perm[i]] for i in range(D.numel())]
        smallest = _minimum(rel)
        # a NaN pivot fails `> 0` through the sum (the minimum may skip it)
        total = sum(rel[1:], rel[0])
        rcond = ca.if_else(smallest > 0, ca.if_else(total > 0, smallest, 0), 0)
        # int |P theta - Q|^2 / int |Q|^2 at the least-squares solution
        J = cv - ca.dot(bv, theta)
        residual = ca.if_else(J > 0, J, 0) / cv
        return theta, rcond, residual

    def _weight(self, sigma):
        """Weight of the row at normalised time sigma (1 when unweighted)."""
        q = self.weight_power
        if q == 0:
            return 1
        floor = self.weight_floor
        sig = ca.if_else(sigma > floor, sigma, floor)
        if q == int(q):  # integer power by multiplications: no libm in the C
            pw, base, e = 1, sig, int(q)
            while e:
                if e & 1:
                    pw = pw * base
                base, e = base * base, e >> 1
            return 1 / pw
        return sig ** (-q)

    # -- helpers ------------------------------------------------------------
    def normal_matrix(self, S) -> np.ndarray:
        """Full symmetric normal matrix A from an estimator state (numpy)."""
        S = np.asarray(S, dtype=float).reshape(-1)
        Au = np.array(ca.DM(self.A_sparsity, S[self.layout["A"]]))
        return Au + Au.T - np.diag(np.diag(Au))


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


#: e^(-y) is 0 to double precision (relative to 1, the size of phi) above this
_EXP_CUT = 40.0
#: lam tau above which the chains of E x are set to 0 (``Regressors._keep``)
_FLUSH = 80.0


def _exp_neg(y):
    """``exp(-y)`` for ``y >= 0`` in operations the generated C has without
    libm, the same in Python and C (so they agree to the bit): the Taylor
    polynomial of degree 15 of ``exp(-y / 64)`` (remainder below 3e-17 for
    ``y <= 40``), squared six times; 0 above ``y = 40`` (exp(-40) = 4e-18).
    Squaring multiplies the rounding error by 64: a few ulp in double, a few
    1e-6 in float, where it is far below the float estimator's own error."""
    yc = ca.if_else(y < _EXP_CUT, y, _EXP_CUT) / 64
    p = 1 / math.factorial(15)
    for k in range(14, -1, -1):  # Horner: sum_k (-yc)^k / k!
        p = 1 / math.factorial(k) - yc * p
    for _ in range(6):
        p = p * p
    return ca.if_else(y < _EXP_CUT, p, 0)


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


def _minimum(values):
    """Minimum of SX scalars with comparisons only, so the generated C needs
    no libm."""
    out = values[0]
    for v in values[1:]:
        out = ca.if_else(v < out, v, out)
    return out


def _nz(expr, sparsity):
    """Nonzeros of ``expr`` projected on ``sparsity`` (structural zeros kept)."""
    return ca.vertcat(*ca.project(expr, sparsity).nonzeros())
