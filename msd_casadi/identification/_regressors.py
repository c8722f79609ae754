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
``phi u``.  E is computed without libm (:func:`~msd_casadi.identification._modulation.exp_neg`); the ``E x`` chains
are set to 0 once ``lam tau > 80`` (the modulation's ``keep``).

The chain state holds ``J[k, j] = I^j(tau^k x)`` (or ``F^j``) for
``k = 0, 1, 2`` and ``j = 1 .. nu + 2`` for every position, and
``I^j(tau^2 u)`` for every force.

Time is normalised: chains are integrated in ``sigma = tau / T`` for a time
scale ``T`` (by default the window length), so all integrals stay O(signal)
and single precision works.  In normalised time the identity reads
``M a / T^2 + C b / T + K d = B q`` with every channel in sigma units; theta
stays in SI units.  The filter rate in normalised time is ``l T``.

Everything here is a CasADi ``Function`` built from the model's expressions;
the estimator, the batch path and the generated C all call these.  The parts
that vary are strategy objects, one class per file: the modulating function
(:mod:`._modulation`), the chain layout it uses (:mod:`._layouts`), the
quadrature (:mod:`._quadrature`) and the normal equations (:mod:`._normal`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError
from ..model import Model
from ._layouts import Sensed
from ._modulation import MODULATIONS, exp_neg
from ._normal import project_nonzeros, row_weight, solve_expression
from ._quadrature import QUADRATURES
from ._settings import EstimatorSettings, settings_from

__all__ = ["Regressors", "regressors_for"]


class Regressors:
    """Symbolic integral chains and regressors ``P(t) theta = Q(t)`` of a model.

    Parameters
    ----------
    model : Model
        The mechanical model (any topology).
    settings : EstimatorSettings or str, optional
        The estimator's settings or a preset name (default: the default
        preset).
    **overrides
        Single fields of the settings, e.g.
        ``Regressors(model, "plain", extra_integrations=1)``.

    Attributes
    ----------
    n_u : int
        Size of the input ``u`` of every Function below: the model's forces,
        then its nonlinear signals ``w`` (:meth:`chain_inputs`), which enter
        the chains like forces and the identity through ``N``.
    ode : casadi.Function
        ``msd_chain_ode(tau, z, x, u, T) -> dz``: continuous chain dynamics
        in normalised time (T enters through the filter rate ``l T`` only).
    channels : casadi.Function
        ``msd_channels(tau, z, x, u, T) -> a, b, d, q``: the mass, damping
        and stiffness channels (n x 1 each) and the force channel (m x 1).
    regressor : casadi.Function
        ``msd_regressor(tau, z, x, u, T) -> P, Q``: P (n x p) and Q (n x 1)
        from the chain state at time tau.
    residual : casadi.Function
        ``msd_residual(tau, z, x, u, T, theta) -> r``: ``P theta - Q``.
    init : casadi.Function
        ``msd_est_init(x, u) -> S``: estimator state at the first sample of
        a window.
    step : casadi.Function
        ``msd_est_step(S, x, u, s, h, T) -> S_next``: one sample, chains by
        quadrature, then ``A += h w P^T P``,
        ``b += h w P^T Q`` (w = 1 unless weighted).  ``s`` counts the steps
        already taken in the window (0 for the step from the window's first
        sample to its second), ``h`` is the normalised sample time ``dt / T``.
        Valid for ``s >= n_start``.
    start : casadi.Function or None
        ``msd_est_start(S, x, u, s, h, T) -> S_next``: the steps
        ``s < n_start`` of a window (None for the trapezoid).  The normal
        equations start accumulating at sample ``n_start``; the identity
        holds at every sample, so starting later is consistent.
    solve : casadi.Function
        ``msd_est_solve(S) -> theta, rcond, residual``: the estimate (SI
        units), the conditioning figure and the relative fit residual from
        the normal equations in S.
    step_solve : casadi.Function
        ``msd_est_step_solve(S, x, u, s, h, T) -> S_next, theta, rcond,
        residual``: ``step`` followed by ``solve``.
    kernels : dict of casadi.Function
        The same estimator split into parts with separate arguments, as the
        generated C calls them: ``init(x, u) -> f0``;
        ``advance(z, f0.., x, u, s, h, T) -> z_next, f_next`` (the caller keeps
        the integrand history); ``accumulate(z, A, b, c, x, u, s, h, T) ->
        A_next, b_next, c_next`` (z: chains at the new sample);
        ``start(z, f0, x, u, s, h, T)`` for the first ``n_start - 1`` steps and
        ``rebuild_chain(g0..g3, h, T)`` applied to every chain at the last
        start-up step; ``solve(A, b, c) -> theta, rcond, residual``;
        ``advance_chain`` (one chain) and ``integrand`` (every chain's
        level-1 input) for the loops of the generated C.  The functions
        above are these kernels composed on one state vector S.
    n_start : int
        Start-up steps of a window (the quadrature's; 0 for the trapezoid).
    chains : list of tuple
        ``(kind, signal index, input factor, active levels)`` per chain
        (:meth:`ChainLayout.chains`).
    layout : dict of slice
        Where z, the integrand history F, A (the nonzeros of its upper
        triangle, ``A_sparsity``), b and c (``int w |Q|^2``) sit in the
        state S.
    """

    def __init__(self, model: Model, settings: EstimatorSettings | str | None = None, **overrides):
        self.settings = settings_from(settings, **overrides)
        st = self.settings
        self.model = model
        self.modulation_ = MODULATIONS[st.resolved_modulation]
        self.quadrature_ = QUADRATURES[st.quadrature]
        self.chain_layout = self.modulation_.layout(st.filter_rate)
        extra = 0  # vanishing derivatives of phi beyond the two of positions
        if model.measured != list(range(model.n)):
            raise InputError(_unmeasured_message(model))
        if model.sensed:
            if self.modulation_.name != "exp":
                raise InputError(
                    "velocities and accelerations need the exponential modulation with filters "
                    f"(modulation='exp', filter_rate > 0), not {self.modulation_.name!r}"
                )
            self.chain_layout = Sensed(model.sensors)
            extra = self.chain_layout.K - 2
        self.n_start = self.quadrature_.n_start
        self.depth = self.quadrature_.depth  # integrand samples kept in the state
        # the chains' inputs: the forces, then the model's nonlinear signals
        # w(x, x_prev) (:attr:`Model.signals`), which enter like forces
        self.n_u = model.n_inputs + model.n_signals
        n, m = model.n, self.n_u
        L = self.nu + 2 + extra  # order of G(s): integrations (or filters) per channel
        self.order = L
        self.chains = self.chain_layout.chains(n, m, L, self.modulation_.force_factor)
        self.levels = self.chain_layout.levels(L)
        self.n_chains = len(self.chains)
        self.n_z = self.n_chains * self.levels

        tau = ca.SX.sym("tau")
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        z = ca.SX.sym("z", self.n_z)
        T = ca.SX.sym("T")
        self._sym = dict(tau=tau, x=x, u=u, z=z, T=T)
        P, Q = self._build_identity(tau, z, x, u, T)
        self._build_kernels(P)
        self._build_state_functions()

    # -- settings, as attributes ------------------------------------------------
    @property
    def nu(self) -> int:
        """Extra integrations."""
        return self.settings.extra_integrations

    @property
    def quadrature(self) -> str:
        """Discrete update of the chains ("am4" or "trapezoid")."""
        return self.settings.quadrature

    @property
    def filter_rate(self) -> float:
        """Filter rate l of the chains, rad/s (0: pure integrators)."""
        return self.settings.filter_rate

    @property
    def weight_power(self) -> float:
        """Power q of the row weight ``1 / max(tau / T, weight_floor)^q`` (0: unweighted)."""
        return self.settings.weight_power

    @property
    def weight_floor(self) -> float:
        """Floor sigma_min of ``tau / T`` in the row weight."""
        return self.settings.weight_floor

    @property
    def modulation(self) -> str:
        """The modulating function in use ("auto" resolved)."""
        return self.modulation_.name

    @property
    def layout_kind(self) -> str:
        """ "integral", "filtered" or "modulated"."""
        return self.chain_layout.name

    # -- the identity ---------------------------------------------------------------
    def _build_identity(self, tau, z, x, u, T):
        """ode, channels, regressor and residual Functions; returns P, Q."""
        model = self.model
        # integrand of every integrator: dz/dtau = f(tau, z, x, u)
        lam = self._lam(T)
        f = self._integrand(tau, z, x, u, lam)
        if lam is not None:
            f = f - lam * z
        self.ode = ca.Function(
            "msd_chain_ode", [tau, z, x, u, T], [f], ["tau", "z", "x", "u", "T"], ["dz"]
        )
        a, b, d, q = self._channel_values(tau, z, x, u, lam)
        a, b, d = self._time_scaled(a, b, d, T)
        # q = [forces' channel; nonlinear signals' channel]
        self.channels = ca.Function(
            "msd_channels",
            [tau, z, x, u, T],
            [a, b, d, q],
            ["tau", "z", "x", "u", "T"],
            ["a", "b", "d", "q"],
        )
        P, Q = self._rows(a, b, d, q, T)
        theta = model.theta
        if ca.depends_on(P, theta):
            raise InputError("the identity is not affine in theta: check the model")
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
        return P, Q

    def _channel_values(self, tau, z, x, u, lam):
        """The channels ``a``, ``b``, ``d`` (per position) and ``q`` (per force
        and signal) from the chains, before :meth:`_time_scaled`."""
        a, b, d = self.chain_layout.channels(self, tau, z, x, u, lam)
        if self.model.sensed:
            return a, b, d, self.chain_layout.force_channel(self, tau, z, u, lam)
        L, key = self.order, self.modulation_.force_factor
        return a, b, d, ca.vertcat(*[z[self.index("u", i, key, L)] for i in range(self.n_u)])

    def _time_scaled(self, a, b, d, T):
        """With sensors other than positions each carriage's row in T^(its
        sensor's order); the channels as they are otherwise."""
        if not self.model.sensed:
            return a, b, d
        scale = ca.vertcat(*[T**k for k in self.chain_layout.time_powers()])
        return a * scale, b * scale, d * scale

    def _rows(self, a, b, d, q, T):
        """The regressor rows ``P`` and right-hand side ``Q`` of the identity
        ``M a / T^2 + C b / T + K d - B q (+ N q_signals) = 0`` from its
        channels (expressions or symbols, one per position; ``q`` per force
        and signal)."""
        model, mu = self.model, self.model.n_inputs
        theta = model.theta
        r = (
            ca.mtimes(model.M, a) / T**2
            + ca.mtimes(model.C, b) / T
            + ca.mtimes(model.K, d)
            - ca.mtimes(ca.DM(model.B), q[:mu, 0])
        )
        if model.n_signals:
            r = r + ca.mtimes(model.N, q[mu:, 0])
        P = ca.jacobian(r, theta)
        return P, -ca.substitute(r, theta, ca.DM.zeros(model.n_params))

    # -- symbolic structure -------------------------------------------------
    def _lam(self, T):
        """Filter rate in normalised time (``l T``), or None without filters
        (so the unfiltered expressions carry no extra operation)."""
        return None if self.filter_rate == 0 else self.filter_rate * T

    def index(self, kind, i, k, j) -> int:
        """Position in z of one level of one chain.

        Parameters
        ----------
        kind : {"x", "u"}
            Chain of a position or of a force.
        i : int
            Index of the position or force (0-based).
        k : int or str
            Key of the chain's input factor (:meth:`Modulation.factors`:
            0, 1, 2 for ``tau^k``, ``"e"``, ``"phi"``).
        j : int
            Level, 1-based: ``I^j`` or ``F^j`` of ``factor k * x_i`` (or
            ``* u_i``).

        Returns
        -------
        int
            Index into the chain state z.

        Raises
        ------
        KeyError
            The layout has no such chain.
        """
        for c, (kd, ii, kk, _) in enumerate(self.chains):
            if kd == kind and ii == i and kk == k:
                return c * self.levels + (j - 1)
        raise KeyError(f"no chain for {kind}{i} factor {k} in the {self.layout_kind} layout")

    def _integrand(self, tau, z, x, u, lam=None):
        L = self.levels
        f = [None] * self.n_z
        fac = self.modulation_.factors(tau, lam)
        for c, (kind, i, k, _) in enumerate(self.chains):
            sig = x[i] if kind == "x" else u[i]
            f[c * L] = fac[k] * sig
            for j in range(1, L):
                f[c * L + j] = z[c * L + j - 1]
        return ca.vertcat(*f)

    # -- discrete estimator -------------------------------------------------
    def _advance(self, zc, F, xn, un, tau_new, h, lam=None):
        """Chains at the new sample by the quadrature's multistep rule
        (its first weight on the integrand at the new sample, weight r on the
        one r samples back, held in ``F[r-1]``).  Returns ``(z_new, f_new)``."""
        L = self.levels
        g = self._integrand(tau_new, zc, xn, un, lam)
        keep = self.modulation_.keep(tau_new, lam, self.chains)
        coef = self.quadrature_.step_coefficients(h, lam)  # shared by every chain
        z_new, f_new = [], []
        for c in range(self.n_chains):
            sl = slice(c * L, (c + 1) * L)
            z1, f1 = self._advance_chain(
                zc[sl], [Fr[sl] for Fr in F], g[c * L], coef, lam, self.chains[c][3], keep[c]
            )
            z_new.append(z1)
            f_new.append(f1)
        return ca.vertcat(*z_new), ca.vertcat(*f_new)

    def _advance_chain(self, z, F, g, coef, lam=None, active=None, keep=None):
        """One chain: its levels in order, the input of level j at the new
        sample being level j-1 at the new sample (``g`` for level 1).

        ``F`` holds each level's derivative at past samples (``input - lam z``
        with a filter); ``coef`` from the quadrature's ``step_coefficients``.
        Levels above ``active`` (a force chain in the filtered layout) are not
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

    def _build_kernels(self, P):
        """The estimator split into the parts the generated C calls."""
        nz, depth, L = self.n_z, self.depth, self.levels
        n, m, p = self.model.n, self.n_u, self.model.n_params
        # sparsity of the normal matrix: upper triangle of P^T P
        self.A_sparsity = ca.triu(ca.mtimes(P.T, P)).sparsity()
        nnzA = self.A_sparsity.nnz()
        zc = ca.SX.sym("z", nz)
        F = [ca.SX.sym(f"f{r}", nz) for r in range(depth)]  # integrand at n, n-1, ...
        Anz, bv, cv = ca.SX.sym("A", nnzA), ca.SX.sym("b", p), ca.SX.sym("c")
        xn, un = ca.SX.sym("x", n), ca.SX.sym("u", m)
        sidx, h, T = ca.SX.sym("s"), ca.SX.sym("h"), ca.SX.sym("T")
        lam = self._lam(T)
        tau_new = (sidx + 1) * h
        f_names = [f"f{r}" for r in range(depth)]
        kernels = {}

        z_st, f_st = self._advance(zc, F, xn, un, tau_new, h, lam)
        kernels["advance"] = ca.Function(
            "msd_kernel_advance",
            [zc, *F, xn, un, sidx, h, T],
            [z_st, f_st],
            ["z", *f_names, "x", "u", "s", "h", "T"],
            ["z_next", "f_next"],
        )
        kernels.update(self._chain_kernels(f_names, h, T, lam, xn, un, sidx, zc, tau_new))
        # z here is the chains at the new sample (s + 1) h
        Pn, Qn = self.regressor(tau_new, zc, xn, un, T)
        kernels["accumulate"] = ca.Function(
            "msd_kernel_accumulate",
            [zc, Anz, bv, cv, xn, un, sidx, h, T],
            self._normal_update(Pn, Qn, [Anz, bv, cv], h, T, tau_new),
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
            kernels["rebuild_chain"] = self.quadrature_.rebuild_chain_function(L, self._lam)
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
            list(solve_expression(self.A_sparsity, Anz, bv, cv)),
            ["A", "b", "c"],
            ["theta", "rcond", "residual"],
        )
        self.kernels = kernels

    def _normal_update(self, Pn, Qn, old, h, T, tau_new) -> list:
        """``A``, ``b``, ``c`` (``old``) with the rows ``Pn``, ``Qn`` of the
        new sample added: ``A + (h w) * sum of row terms``, the form the
        generated C's row loop for large models recognises (codegen
        RowAccumulate)."""
        hw = self._row_scale(h, tau_new)
        if self.settings.forgetting > 0:
            # exponential forgetting: the sums so far fade by exp(-dt / T_f) per
            # step (dt = h T in seconds); without it the expression is untouched
            keep = exp_neg(h * T / self.settings.forgetting)  # no libm in the C
            old = [keep * v for v in old]
        return [
            old[0] + hw * project_nonzeros(ca.triu(ca.mtimes(Pn.T, Pn)), self.A_sparsity),
            old[1] + hw * ca.mtimes(Pn.T, Qn),
            old[2] + hw * ca.sumsqr(Qn),
        ]

    def _row_scale(self, h, tau_new):
        """The factor ``h w`` of the new sample's rows in the normal equations."""
        return h * row_weight(tau_new, self.weight_power, self.weight_floor)

    def _chain_kernels(self, f_names, h, T, lam, xn, un, sidx, zc, tau_new) -> dict:
        """``advance_chain`` (one chain at a time, for loops in the generated
        C) and ``integrand`` (every chain's level-1 input, and with a flushing
        modulation every chain's keep factor)."""
        L, depth = self.levels, self.depth
        zl, Fl, g1 = (
            ca.SX.sym("z", L),
            [ca.SX.sym(f"f{r}", L) for r in range(depth)],
            ca.SX.sym("g"),
        )
        coef_l = self.quadrature_.step_coefficients(h, lam)
        out = {}
        if self.modulation_.flushes:  # the per-chain flush factor of keep() as an input
            kp = ca.SX.sym("keep")
            out["advance_chain"] = ca.Function(
                "msd_kernel_advance_chain",
                [zl, *Fl, g1, kp, h, T],
                list(self._advance_chain(zl, Fl, g1, coef_l, lam, keep=kp)),
                ["z", *f_names, "g", "keep", "h", "T"],
                ["z_next", "f_next"],
            )
        else:
            out["advance_chain"] = ca.Function(
                "msd_kernel_advance_chain",
                [zl, *Fl, g1, h, T],
                list(self._advance_chain(zl, Fl, g1, coef_l, lam)),
                ["z", *f_names, "g", "h", "T"],
                ["z_next", "f_next"],
            )
        g_all = self._integrand(tau_new, zc, xn, un, lam)
        if not self.modulation_.flushes:
            out["integrand"] = ca.Function(
                "msd_kernel_integrand", [xn, un, sidx, h], [g_all[::L]], ["x", "u", "s", "h"], ["g"]
            )
        else:  # the modulation's rate is l T; keep: the flush factor of every chain
            keep = self.modulation_.keep(tau_new, lam, self.chains)
            keep = ca.vertcat(*[1 if k is None else k for k in keep])
            out["integrand"] = ca.Function(
                "msd_kernel_integrand",
                [xn, un, sidx, h, T],
                [g_all[::L], keep],
                ["x", "u", "s", "h", "T"],
                ["g", "keep"],
            )
        return out

    def carriage_functions(self):
        """``advance`` split into what every chain shares and one carriage.

        The chain update's per-sample values shared by every chain (the
        quadrature's coefficients, the filter rate ``l T``, the modulation's
        input factors and flush factors: functions of ``s, h, T`` only) as
        one Function, and the update of one carriage's chains (one chain of
        every kind, see below) with those values as an input: the
        expressions of :meth:`_advance`, built by the same
        :meth:`_advance_chain`, so that the shared values computed once and
        the carriages updated one after another perform the unrolled
        kernel's operations (a loop of the generated C over the carriages).

        Returns
        -------
        dict or None
            ``"shared"``: ``shared(s, h, T) -> co``; ``"advance"``:
            ``carriage(z, f0.., x, u, h, T, co) -> z_next, f_next`` with ``z``,
            ``f<r>`` the ``levels`` values of each kind's chain of one carriage
            (kinds in order), ``x``, ``u`` that carriage's position and force;
            ``"start"``: the same for the ``start`` kernel,
            ``(x, u, co) -> z_next, f_next`` (None without start-up steps);
            ``"kinds"``, ``"strides"``: the first chain of every kind and the
            step to the next carriage's (kind ``q`` of carriage ``i`` is chain
            ``kinds[q] + strides[q] * i``).  None unless every kind of chain
            has one chain per position, in position order at a constant step
            (the chain model with every carriage forced).
        """
        n, L, depth = self.model.n, self.levels, self.depth
        kinds, strides, seen = [], [], {}
        for c, (kind, i, k, active) in enumerate(self.chains):
            key = (kind, k, active)
            if i == 0 and key not in seen:
                seen[key] = len(kinds)
                kinds.append(c)
                strides.append(1)
            q = seen.get(key)
            if q is not None and i == 1:
                strides[q] = c - kinds[q]
            if q is None or c != kinds[q] + strides[q] * i:
                return None
        if len(kinds) * n != self.n_chains or self.model.n_inputs != n:
            return None
        sidx, h, T = ca.SX.sym("s"), ca.SX.sym("h"), ca.SX.sym("T")
        lam = self._lam(T)
        tau_new = (sidx + 1) * h
        fac = self.modulation_.factors(tau_new, lam)
        keep = self.modulation_.keep(tau_new, lam, self.chains)
        shared, co = [], []

        def hoist(v):  # a symbol of co for a value of the sample, or v as it is
            if v is None or ca.SX(v).is_constant():
                return v
            shared.append(v)
            co.append(ca.SX.sym(f"co{len(co)}"))
            return co[-1]

        # the quadrature's coefficients are computed in the carriage's kernel
        # (a few operations per carriage): hoisted, CasADi's simplifications
        # of their products (gain * z is z / (1 + w_0 h lam)) would differ
        hc, Tc = ca.SX.sym("h"), ca.SX.sym("T")
        lam_c = self._lam(Tc)
        coef_c = self.quadrature_.step_coefficients(hc, lam_c)
        used = []
        for c in kinds:
            k = self.chains[c][2]
            if k not in used:
                used.append(k)
        fac_c = {k: hoist(fac[k]) for k in used}
        keep_c = [hoist(keep[c]) for c in kinds]
        zl = ca.SX.sym("z", len(kinds) * L)
        Fl = [ca.SX.sym(f"f{r}", len(kinds) * L) for r in range(depth)]
        xi, ui = ca.SX.sym("x"), ca.SX.sym("u")
        z_new, f_new = [], []
        for q, c in enumerate(kinds):
            kind, _, k, active = self.chains[c]
            sl = slice(q * L, (q + 1) * L)
            g = fac_c[k] * (xi if kind == "x" else ui)  # as _integrand's level 1
            z1, f1 = self._advance_chain(
                zl[sl], [Fr[sl] for Fr in Fl], g, coef_c, lam_c, active, keep_c[q]
            )
            z_new.append(z1)
            f_new.append(f1)
        f_names = [f"f{r}" for r in range(depth)]
        shared_fn = ca.Function(
            "msd_kernel_advance_shared",
            [sidx, h, T],
            [ca.vertcat(*shared)],
            ["s", "h", "T"],
            ["co"],
        )
        cov = ca.vertcat(*co)
        carriage_fn = ca.Function(
            "msd_kernel_advance_carriage",
            [zl, *Fl, xi, ui, hc, Tc, cov],
            [ca.vertcat(*z_new), ca.vertcat(*f_new)],
            ["z", *f_names, "x", "u", "h", "T", "co"],
            ["z_next", "f_next"],
        )
        out = {
            "shared": shared_fn,
            "advance": carriage_fn,
            "start": None,
            "kinds": kinds,
            "strides": strides,
        }
        if self.n_start:  # the start-up steps: each chain's level-1 input, zeros elsewhere
            f_tr = []
            for c in kinds:
                kind, _, k, _ = self.chains[c]
                g = fac_c[k] * (xi if kind == "x" else ui)
                f_tr += [g] + [ca.SX(0)] * (L - 1)
            out["start"] = ca.Function(
                "msd_kernel_start_carriage",
                [xi, ui, cov],
                [ca.SX.zeros(len(kinds) * L), ca.vertcat(*f_tr)],
                ["x", "u", "co"],
                ["z_next", "f_next"],
            )
        return out

    def carriage_newest(self, kinds) -> ca.Function:
        """One carriage's integrand at the last sample, from its chains.

        The chains and each chain's level-1 integrand give it: every level ``j > 1`` of a chain integrates the level before, so its
        integrand as :meth:`_advance_chain` stores it is ``z[j-1] - lam z[j]``
        (``z[j-1]`` without a filter) of the chains it stored: the same
        operations on the same values while the chain's flush factor is 1 (x
        * 1 is x), zeros of either sign once a flush has set the chain to
        zero.  Only the level-1 integrand (a function of the sample) needs
        keeping; the generated C recomputes the others (codegen
        ``CarriageAdvance``, ``implicit``).

        Parameters
        ----------
        kinds : list of int
            The carriage's chains (:meth:`carriage_functions`).

        Returns
        -------
        casadi.Function
            ``newest(z, g, T) -> f0``: ``z`` the carriage's chains
            (``levels`` values each, kinds in order), ``g`` each chain's
            level-1 integrand, ``f0`` the integrand of every level (0 at an
            inactive level).
        """
        L, Tc = self.levels, ca.SX.sym("T")
        lam = self._lam(Tc)
        zl, gl = ca.SX.sym("z", len(kinds) * L), ca.SX.sym("g", len(kinds))
        f0 = []
        for q, c in enumerate(kinds):
            active = self.chains[c][3]
            for j in range(L):
                if j == 0:
                    f0.append(gl[q])
                elif j >= active:
                    f0.append(ca.SX(0))
                else:
                    f = zl[q * L + j - 1]
                    f0.append(f if lam is None else f - lam * zl[q * L + j])
        return ca.Function(
            "msd_kernel_advance_newest", [zl, gl, Tc], [ca.vertcat(*f0)], ["z", "g", "T"], ["f0"]
        )

    def carriage_accumulate(self, kinds, strides):
        """``accumulate`` split into the channels of one carriage and the rest.

        The regressor's channels (``a``, ``b``, ``d`` of a position, ``q`` of
        its force) of carriage ``i`` read only that carriage's chains, its
        position and its force: one Function computes them for any carriage
        (its chains in the order of ``kinds``), with the values they share
        at a sample (functions of ``s, h, T`` only, CasADi's
        ``extract_parametric``) as an input computed once; a second Function
        takes every carriage's channels and adds the rows they make to the
        normal equations: :meth:`_rows` and :meth:`_normal_update` on
        symbols instead of the channels' expressions, the same operations
        (the generated C checks it bit for bit).

        Parameters
        ----------
        kinds, strides : list of int
            Chain ``kinds[q] + strides[q] * i`` is carriage ``i``'s chain of
            kind ``q`` (:meth:`carriage_functions`).

        Returns
        -------
        dict or None
            ``"shared"``: ``(s, h, T) -> co``; ``"carriage"``: ``(z, x, u,
            co) -> ch`` (``z`` the carriage's chains, ``levels`` values each;
            ``ch = [a, b, d, q]``); ``"rows"``: ``(ch, A, b, c, s, h, T) ->
            A_next, b_next, c_next`` (``ch`` channel by channel: every
            carriage's ``a``, then ``b``, ``d``, ``q``).  None unless every
            carriage has one force and the model no nonlinear signal.
        """
        n, L = self.model.n, self.levels
        if self.model.n_signals or self.n_u != n:
            return None
        sidx, h, T = ca.SX.sym("s"), ca.SX.sym("h"), ca.SX.sym("T")
        tau_new = (sidx + 1) * h
        zl = ca.SX.sym("z", len(kinds) * L)
        xi, ui = ca.SX.sym("x"), ca.SX.sym("u")
        rest = ca.SX.sym("rest", self.n_z)  # the other carriages' chains
        zfull = [rest[j] for j in range(self.n_z)]
        for j in range(zl.numel()):
            q, lev = divmod(j, L)
            zfull[kinds[q] * L + lev] = zl[j]
        xo, uo = ca.SX.sym("xo", n - 1), ca.SX.sym("uo", n - 1)
        a, b, d, q = self._channel_values(
            tau_new, ca.vertcat(*zfull), ca.vertcat(xi, xo), ca.vertcat(ui, uo), self._lam(T)
        )
        row = ca.vertcat(a[0], b[0], d[0], q[0])
        if ca.depends_on(row, ca.vertcat(rest, xo, uo)):
            return None
        ex, co, vals = ca.extract_parametric(row, ca.vertcat(sidx, h, T))
        co, vals = ca.vertcat(*co), ca.vertcat(*vals)
        ch = ca.SX.sym("ch", 4 * n)
        Anz = ca.SX.sym("A", self.A_sparsity.nnz())
        bv, cv = ca.SX.sym("b", self.model.n_params), ca.SX.sym("c")
        a, b, d = self._time_scaled(ch[:n], ch[n : 2 * n], ch[2 * n : 3 * n], T)
        P, Q = self._rows(a, b, d, ch[3 * n :], T)
        return {
            # the rows' expressions, for a loop over the rows (codegen RowsLoop)
            "terms": dict(
                P=P, Q=Q, hw=self._row_scale(h, tau_new), ch=ch, A=Anz, b=bv, c=cv, s=sidx, h=h, T=T
            ),
            "shared": ca.Function(
                "msd_kernel_accumulate_shared", [sidx, h, T], [vals], ["s", "h", "T"], ["co"]
            ),
            "carriage": ca.Function(
                "msd_kernel_accumulate_carriage",
                [zl, xi, ui, co],
                [ex],
                ["z", "x", "u", "co"],
                ["ch"],
            ),
            "rows": ca.Function(
                "msd_kernel_accumulate_rows",
                [ch, Anz, bv, cv, sidx, h, T],
                self._normal_update(P, Q, [Anz, bv, cv], h, T, tau_new),
                ["ch", "A", "b", "c", "s", "h", "T"],
                ["A_next", "b_next", "c_next"],
            ),
        }

    def _build_state_functions(self):
        """The kernels composed on one state vector S (Python, batch)."""
        kernels, nz, depth, L = self.kernels, self.n_z, self.depth, self.levels
        n, m, p = self.model.n, self.n_u, self.model.n_params
        nnzA = self.A_sparsity.nnz()
        xn, un = ca.SX.sym("x", n), ca.SX.sym("u", m)
        sidx, h, T = ca.SX.sym("s"), ca.SX.sym("h"), ca.SX.sym("T")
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
        self.start = None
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
        S0 = ca.vertcat(
            ca.DM.zeros(nz), kernels["init"](xn, un), ca.DM.zeros((depth - 1) * nz + nnzA + p + 1)
        )
        self.init = ca.Function("msd_est_init", [xn, un], [S0], ["x", "u"], ["S"])
        self.solve = ca.Function(
            "msd_est_solve", [S], kernels["solve"](*normal), ["S"], ["theta", "rcond", "residual"]
        )

    # -- helpers ------------------------------------------------------------
    def chain_inputs(self, y, u, y_before=None) -> np.ndarray:
        """The chains' inputs of a block of samples: the forces, then the nonlinear signals.

        The signals are the model's :attr:`~msd_casadi.model.Model.signals`.

        Parameters
        ----------
        y : array_like (N, n)
            Positions, m.
        u : array_like (N, n_inputs)
            Forces, N.
        y_before : array_like (n,), optional
            The positions at the sample before the block (default: the
            block's first sample, i.e. no motion before it).  Where the
            previous sample is not finite (a gap), the sample itself stands
            for it: the Coulomb signal is 0 at the first sample after a gap.

        Returns
        -------
        numpy.ndarray (N, n_u)
            ``u`` itself for a linear model; else ``[u, w]``.
        """
        u = np.asarray(u, dtype=float)
        if self.model.is_linear:
            return u
        y = np.atleast_2d(np.asarray(y, dtype=float))
        first = y[:1] if y_before is None else np.asarray(y_before, dtype=float).reshape(1, -1)
        prev = np.vstack([first, y[:-1]])
        prev = np.where(np.isfinite(prev), prev, y)
        w = np.array(self.model.signals.map(y.shape[0])(y.T, prev.T)).T
        return np.hstack([u.reshape(y.shape[0], -1), w])

    @property
    def fit_function(self) -> ca.Function:
        """A window's fit error from its normal equations, as a Function.

        ``fit(A, b, c, theta) -> c - 2 b . theta + theta^T A theta`` (``A``
        the upper triangle's nonzeros) is ``int w |P theta - Q|^2``: the
        efficient method judges its IV estimate with it, in Python and in the
        generated C alike."""
        fn = getattr(self, "_fit_function", None)
        if fn is None:
            p = self.model.n_params
            Anz = ca.SX.sym("A", self.A_sparsity.nnz())
            b, c, th = ca.SX.sym("b", p), ca.SX.sym("c"), ca.SX.sym("theta", p)
            Au = ca.SX(self.A_sparsity, Anz)
            A = Au + Au.T - ca.diag(ca.diag(Au))
            J = c - 2.0 * ca.dot(b, th) + ca.dot(th, ca.mtimes(A, th))
            fn = self._fit_function = ca.Function(
                "msd_fit", [Anz, b, c, th], [J], ["A", "b", "c", "theta"], ["J"]
            )
        return fn

    def normal_matrix(self, S) -> np.ndarray:
        """Full symmetric normal matrix A from an estimator state (numpy).

        Parameters
        ----------
        S : array_like (n_state,)
            Estimator state (what :attr:`init`, :attr:`step` and
            :attr:`start` return).

        Returns
        -------
        numpy.ndarray (p, p)
            ``A = int w P^T P`` in normalised time.
        """
        S = np.asarray(S, dtype=float).reshape(-1)
        Au = np.array(ca.DM(self.A_sparsity, S[self.layout["A"]]))
        return Au + Au.T - np.diag(np.diag(Au))


def _unmeasured_message(model: Model) -> str:
    """Why carriages without a sensor stop the algebraic identity, and what does not."""
    gone = [i for i in range(model.n) if i not in model.measured]
    parts = []
    for i in gone:
        rows = [
            j + 1
            for j in range(model.n)
            if any(not mat[j, i].is_zero() for mat in (model.M, model.C, model.K))
        ]
        parts.append(
            f"carriage {i + 1} has no sensor, and its motion enters the rows of carriage(s) "
            f"{', '.join(map(str, rows))}: {', '.join(model.parameters_on(i))} cannot be "
            "separated from it"
        )
    return (
        "; ".join(parts)
        + ". The algebraic estimator needs every carriage measured (position, velocity or "
        "acceleration); with some unmeasured, fit the measured channels by the output-error "
        "refinement from a starting guess: msd.refine(model, t, y, u, theta0) with the "
        "model's sensors marking them '-'"
    )


_REG_CACHE: dict = {}


def regressors_for(
    model: Model, settings: EstimatorSettings | str | None = None, **overrides
) -> Regressors:
    """The :class:`Regressors` of a model and settings, built once and shared.

    One instance per model structure (:meth:`Model.key`) and regressor
    settings (:meth:`EstimatorSettings.regressors_key`), kept for the
    process.

    Parameters
    ----------
    model : Model
        The mechanical model.
    settings : EstimatorSettings or str, optional
        The estimator's settings or a preset name (default: the default
        preset).
    **overrides
        Single fields of the settings (``extra_integrations=2``...).

    Returns
    -------
    Regressors
        The shared instance (not to be modified).
    """
    st = settings_from(settings, **overrides)
    key = (model.key(), st.regressors_key())
    reg = _REG_CACHE.get(key)
    if reg is None:
        reg = _REG_CACHE[key] = Regressors(model, st)
    return reg
