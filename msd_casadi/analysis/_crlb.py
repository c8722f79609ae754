"""Cramer-Rao lower bound of the output-error problem, from CasADi sensitivities.

The experiment: sampled positions

    y_k = x_k(theta, z0) + v_k,      v_k ~ N(0, sigma_y^2 I) white,

where the state ``z = [x, x']`` obeys ``M x'' + C x' + K x = B u`` with the
force linear between samples (first-order hold) and ``z0`` (positions and
velocities at the first sample) is unknown: a *nuisance* parameter.  The
Fisher information of ``w = [theta, z0]`` is

    F = sum_k S_k^T S_k / sigma_y^2,     S_k = d y_k / d w   (n x (p + 2n)),

and the CRLB of theta is the theta-block of ``F^-1`` (not the inverse of the
theta-block of F: the initial state costs information).

How the sensitivities are obtained (exact, no finite differences):

* ``A(theta)`` and ``B(theta)`` of the state-space form, and their
  derivatives ``A_j = dA/dtheta_j``, ``B_j = dB/dtheta_j``, are CasADi
  expressions built from ``model.M, model.C, model.K, model.B`` and
  differentiated by CasADi (:class:`OutputErrorModel`, Function
  ``msd_state_matrices``).
* The sensitivity ``s_j = dz/dtheta_j`` obeys ``s_j' = A s_j + A_j z + B_j u``:
  the pair ``(z, s_j)`` is a linear system with the block-triangular matrix
  ``[[A, 0], [A_j, A]]`` driven by the same first-order-hold force, so the
  exact FOH discretisation of that augmented system (one matrix exponential
  of size ``4n + 2m`` per parameter) gives the exact discrete sensitivity
  recursion ``s_{j,k+1} = Ad s_{j,k} + Phi_j z_k + Gam1_j u_k +
  Gam2_j (u_{k+1} - u_k)``.  The sensitivity to ``z0`` is ``Ad^k``.

Force noise (``noise_u > 0``) is an errors-in-variables problem.  What is
covered: the recorded force is used as if it were the applied one, and its
noise is carried to the positions through the model's input-to-output
impulse response over the window, ``sigma_r^2 = sigma_y^2 + sigma_u^2
sum_l |h_{r,l}|^2`` per position channel, and the residuals are weighted by
``1 / sigma_r^2``.  What is not: the time correlation that filtered force
noise has (it is treated as white), and the information the force record
carries about its own true value.  With ``noise_u > 0`` the result is
therefore an approximation of the bound, not a strict bound; with
``noise_u = 0`` it is exact.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError, as_floats, is_number
from ..model import Model
from ..plant import foh_discretize

__all__ = ["OutputErrorModel", "crlb"]


def _state_space_expressions(model: Model):
    """CasADi expressions ``A(theta)`` (2n x 2n) and ``B(theta)`` (2n x m)."""
    n, m = model.n, model.n_inputs
    M = model.M
    off = M - ca.diag(ca.diag(M))
    if all(off[i, j].is_zero() for i in range(n) for j in range(n)):
        minv = ca.diag(1.0 / ca.diag(M))
        MK, MC = ca.mtimes(minv, model.K), ca.mtimes(minv, model.C)
        MB = ca.mtimes(minv, ca.DM(model.B))
    else:  # a full inertia matrix: symbolic solve
        MK, MC = ca.solve(M, model.K), ca.solve(M, model.C)
        MB = ca.solve(M, ca.SX(ca.DM(model.B)))
    A = ca.vertcat(ca.horzcat(ca.SX.zeros(n, n), ca.SX.eye(n)), ca.horzcat(-MK, -MC))
    B = ca.vertcat(ca.SX.zeros(n, m), MB)
    return A, B


def _nonlinear_parameters(model: Model) -> list[int]:
    """Indices of the parameters that enter the model's nonlinear forces ``N``."""
    if not model.n_signals:
        return []
    jac = ca.evalf(ca.jacobian(ca.vec(model.N), model.theta))
    return sorted({int(c) for c in jac.sparsity().get_col()})


class OutputErrorModel:
    """Exact sampled outputs of a :class:`Model` and their exact sensitivities.

    Parameters
    ----------
    model : Model
        The model (any topology).
    t : array_like (N,)
        Uniform sample times, s.
    u : array_like (N, m)
        Force record, N (linear between samples).

    Attributes
    ----------
    matrices : casadi.Function
        ``msd_state_matrices(theta) -> (A, B, dA, dB)``, ``dA`` is
        ``2n x 2n p`` (``[A_1, ..., A_p]``), ``dB`` is ``2n x m p``; all from
        CasADi AD of the model's expressions.

    Raises
    ------
    InputError
        A model with nonlinear elements, fewer than two samples, non-uniform
        times, or a force record of the wrong shape or not finite.

    Examples
    --------
    The exact outputs reproduce the simulated record, and the Jacobian has
    one column per parameter and initial state:

    >>> import numpy as np
    >>> import msd_casadi as msd
    >>> from msd_casadi.analysis import OutputErrorModel
    >>> theta = [1.0, 0.5, 200.0]
    >>> rec = msd.benchmark_record(duration=0.01, oversample=1, n=1, theta=theta)
    >>> oe = OutputErrorModel(msd.chain(1), rec.t, rec.u)
    >>> bool(np.allclose(oe.outputs(theta, rec.x0), rec.x, rtol=0, atol=1e-15))
    True
    >>> y, S = oe.sensitivities(theta, rec.x0)
    >>> S.shape, oe.names
    ((101, 1, 5), ['m1', 'c1', 'k1', 'x1(0)', 'v1(0)'])
    """

    def __init__(self, model: Model, t, u):
        if not model.is_linear:
            nonlinear = [model.names[j] for j in _nonlinear_parameters(model)] or ["known ones"]
            raise InputError(
                "the output-error model (the CRLB, the refinement) is the exact sampled "
                "solution of a linear model; this model has nonlinear elements "
                f"({', '.join(nonlinear)}): use the algebraic estimate and its error bars"
            )
        self.model = model
        t = as_floats(t, "t").reshape(-1)
        u = as_floats(u, "u")
        if u.ndim == 1:
            u = u[:, None]
        if t.size < 2:
            raise InputError("the output-error model needs at least two samples")
        dt = t[1] - t[0]
        if not (dt > 0 and np.allclose(np.diff(t), dt, rtol=1e-6, atol=0)):
            raise InputError("sample times must be uniform and increasing")
        if u.shape != (t.size, model.n_inputs):
            raise InputError(f"u has shape {u.shape}, expected {(t.size, model.n_inputs)}")
        if not np.all(np.isfinite(u)):
            raise InputError("u contains NaN or Inf")
        self.t, self.u, self.dt = t, u, float(dt)
        A, B = _state_space_expressions(model)
        th = model.theta
        p = model.n_params
        JA = ca.jacobian(ca.vec(A), th)  # (2n 2n) x p, column j = vec(dA/dtheta_j)
        JB = ca.jacobian(ca.vec(B), th)
        dA = ca.horzcat(*[ca.reshape(JA[:, j], A.shape[0], A.shape[1]) for j in range(p)])
        dB = ca.horzcat(*[ca.reshape(JB[:, j], B.shape[0], B.shape[1]) for j in range(p)])
        self.matrices = ca.Function(
            "msd_state_matrices", [th], [A, B, dA, dB], ["theta"], ["A", "B", "dA", "dB"]
        )
        self._du = np.diff(u, axis=0)

    # sizes
    @property
    def n_x(self) -> int:
        """Number of states ``2n`` (positions and velocities)."""
        return 2 * self.model.n

    @property
    def n_w(self) -> int:
        """Number of unknowns ``p + 2n`` (parameters and initial state)."""
        return self.model.n_params + self.n_x

    @property
    def names(self) -> list[str]:
        """Names of the unknowns: the parameters, then ``x<i>(0)`` and ``v<i>(0)``."""
        n = self.model.n
        return (
            list(self.model.names)
            + [f"x{i + 1}(0)" for i in range(n)]
            + [f"v{i + 1}(0)" for i in range(n)]
        )

    def discretize(self, theta, sensitivities: bool = True):
        """Exact first-order-hold matrices and their sensitivity blocks.

        Parameters
        ----------
        theta : array_like (p,)
            Parameters, SI units.
        sensitivities : bool, default True
            Also compute the sensitivity blocks (one augmented matrix
            exponential per parameter).

        Returns
        -------
        tuple of numpy.ndarray
            ``(Ad, G1, G2)`` of :func:`~msd_casadi.plant.foh_discretize`, and
            with ``sensitivities`` also ``Phi`` (p, 2n, 2n), ``Gam1`` and
            ``Gam2`` (p, 2n, m): the forcing of the sensitivity recursion.

        Raises
        ------
        InputError
            If the state matrix is singular or not finite at ``theta``.
        """
        th = self.model.check_theta(theta)
        A, B, dA, dB = (np.array(v) for v in self.matrices(th))
        nx, m, p = self.n_x, self.model.n_inputs, self.model.n_params
        if np.linalg.cond(A) > 1e14 or not np.all(np.isfinite(A)):
            raise InputError(
                "the state matrix is singular or not finite at this theta (non-positive mass?)"
            )
        Ad, G1, G2 = foh_discretize(A, B, self.dt)
        if not sensitivities:
            return Ad, G1, G2
        Phi = np.empty((p, nx, nx))
        Gam1 = np.empty((p, nx, m))
        Gam2 = np.empty((p, nx, m))
        Z = np.zeros((2 * nx, 2 * nx))
        Bz = np.zeros((2 * nx, m))
        Z[:nx, :nx] = A
        Z[nx:, nx:] = A
        Bz[:nx] = B
        for j in range(p):
            Z[nx:, :nx] = dA[:, j * nx : (j + 1) * nx]
            Bz[nx:] = dB[:, j * m : (j + 1) * m]
            E, H1, H2 = foh_discretize(Z, Bz, self.dt)
            Phi[j], Gam1[j], Gam2[j] = E[nx:, :nx], H1[nx:], H2[nx:]
        return Ad, G1, G2, Phi, Gam1, Gam2

    def states(self, theta, x0, mats=None) -> np.ndarray:
        """States along the record from an initial state.

        Parameters
        ----------
        theta : array_like (p,)
            Parameters, SI units.
        x0 : array_like (2n,)
            Initial positions and velocities (m, m/s).
        mats : tuple, optional
            The output of :meth:`discretize` at ``theta``, to reuse it.

        Returns
        -------
        numpy.ndarray (N, 2n)
            States ``z_k`` at the samples.
        """
        Ad, G1, G2 = (mats or self.discretize(theta, sensitivities=False))[:3]
        drive = self.u[:-1] @ G1.T + self._du @ G2.T
        x0 = as_floats(x0, "x0").reshape(-1)
        if x0.size != self.n_x:
            raise InputError(f"x0 has {x0.size} entries, expected {self.n_x}")
        return _recursion(Ad, x0, drive)

    def outputs(self, theta, x0) -> np.ndarray:
        """The measured signals along the record from an initial state.

        Parameters
        ----------
        theta : array_like (p,)
            Parameters, SI units.
        x0 : array_like (2n,)
            Initial positions and velocities (m, m/s).

        Returns
        -------
        numpy.ndarray (N, n_measured)
            Per measured carriage what its sensor measures
            (:attr:`Model.sensors`; a carriage marked ``"-"`` has no
            column): position (m), velocity (m/s) or acceleration (m/s^2).
        """
        z = self.states(theta, x0)
        if not self.model.sensed:
            return z[:, : self.model.n]
        A, B = (np.array(v) for v in self.matrices(self.model.check_theta(theta))[:2])
        return self._measured(z, z @ A.T + self.u @ B.T)

    def _measured(self, z, dz):
        """Per carriage the sensor's row: ``z`` (position, velocity) or ``dz``
        (``dz/dt = A z + B u``: the acceleration), along the first axis."""
        n = self.model.n
        rows = []
        for i, kind in enumerate(self.model.sensors):
            if kind == "-":  # no sensor: no output
                continue
            src, r = {"y": (z, i), "v": (z, n + i), "a": (dz, n + i)}[kind.lower()]
            rows.append(src[:, r])
        return np.stack(rows, axis=1)

    def sensitivities(self, theta, x0):
        """Outputs and their exact Jacobian with respect to the parameters and the initial state.

        Parameters
        ----------
        theta : array_like (p,)
            Parameters, SI units.
        x0 : array_like (2n,)
            Initial positions and velocities (m, m/s).

        Returns
        -------
        y : numpy.ndarray (N, n)
            Positions, m.
        S : numpy.ndarray (N, n, p + 2n)
            ``d y_k / d [theta, x0]``.
        """
        x0 = as_floats(x0, "x0").reshape(-1)
        if x0.size != self.n_x:
            raise InputError(f"x0 has {x0.size} entries, expected {self.n_x}")
        mats = self.discretize(theta)
        Ad, G1, G2, Phi, Gam1, Gam2 = mats
        z = self.states(theta, x0, mats)
        n, nx, p = self.model.n, self.n_x, self.model.n_params
        # forcing of the sensitivity recursion, all parameters at once
        m = self.model.n_inputs
        G = np.concatenate([Phi, Gam1, Gam2], axis=2)  # (p, 2n, 2n + 2m)
        G = G.transpose(2, 1, 0).reshape(nx + 2 * m, nx * p)
        E = (np.hstack([z[:-1], self.u[:-1], self._du]) @ G).reshape(-1, nx, p)
        if not self.model.sensed:
            S = np.empty((z.shape[0], n, self.n_w))
            S[:, :, :p] = _recursion(Ad, np.zeros((nx, p)), E)[:, :n, :]
            S[:, :, p:] = _powers(Ad, z.shape[0])[:, :n, :]  # d z_k / d z0 = Ad^k
            return z[:, :n], S
        # velocities and accelerations: the whole state's sensitivities, then
        # a = rows n.. of A z + B u, whose derivative in theta_j is
        # dA_j z + A dz/dtheta_j + dB_j u, and in z0: A Ad^k
        Sz = np.empty((z.shape[0], nx, self.n_w))
        Sz[:, :, :p] = _recursion(Ad, np.zeros((nx, p)), E)
        Sz[:, :, p:] = _powers(Ad, z.shape[0])
        A, B, dA, dB = (np.array(v) for v in self.matrices(self.model.check_theta(theta)))
        dSz = np.einsum("ab,kbw->kaw", A, Sz)
        for j in range(p):
            dSz[:, :, j] += (
                z @ dA[:, j * nx : (j + 1) * nx].T + self.u @ dB[:, j * m : (j + 1) * m].T
            )
        y = self._measured(z, z @ A.T + self.u @ B.T)
        S = np.stack([self._measured(Sz[:, :, w], dSz[:, :, w]) for w in range(self.n_w)], axis=2)
        return y, S

    def impulse_energy(self, theta) -> np.ndarray:
        """Energy of each position's response to unit force samples over the record.

        Parameters
        ----------
        theta : array_like (p,)
            Parameters, SI units.

        Returns
        -------
        numpy.ndarray (n,)
            Per position channel r, ``sum_l sum_i h_{r,i,l}^2`` (m^2 / N^2)
            with ``h_{r,i,l}`` the response of position r, l samples after a
            unit sample of force i (the first-order hold spreads a sample
            over two steps).
        """
        Ad, G1, G2 = self.discretize(theta, sensitivities=False)
        N, n = self.t.size, self.model.n
        first = G2  # effect at the sample itself (through the previous interval)
        rest = G1 - G2 + Ad @ G2  # ... and one step later
        H = _recursion(Ad, rest, np.zeros((N - 2,) + rest.shape))
        return (first[:n] ** 2).sum(axis=1) + (H[:, :n, :] ** 2).sum(axis=(0, 2))


def _recursion(Ad, s0, forcing):
    """``s_{k+1} = Ad s_k + forcing_k``, returns all ``s_k`` (K + 1, ...)."""
    out = np.empty((forcing.shape[0] + 1,) + np.shape(s0))
    out[0] = s0
    if out.ndim == 2:
        AdT = Ad.T
        for k in range(forcing.shape[0]):
            out[k + 1] = out[k] @ AdT + forcing[k]
    else:
        for k in range(forcing.shape[0]):
            np.matmul(Ad, out[k], out=out[k + 1])
            out[k + 1] += forcing[k]
    return out


def _powers(Ad, N):
    """``Ad^k`` for k = 0..N-1 (N, nx, nx), by doubling: log2(N) batched products."""
    P = np.empty((N,) + Ad.shape)
    P[0] = np.eye(Ad.shape[0])
    filled, Q = 1, Ad  # Q = Ad^filled
    while filled < N:
        m = min(filled, N - filled)
        np.matmul(P[:m], Q, out=P[filled : filled + m])
        filled += m
        Q = Q @ Q
    return P


def _inverse_scaled(F, names=None, what="the Fisher information"):
    """Inverse of a symmetric positive-definite matrix after Jacobi scaling;
    :class:`InputError` naming the unknowns the experiment does not
    determine when it is singular (``names``: one per row)."""
    names = list(names) if names is not None else [f"unknown {j + 1}" for j in range(F.shape[0])]
    d = np.sqrt(np.diag(F))
    if np.any(~(d > 0)):
        blind = [names[j] for j in np.flatnonzero(~(d > 0))]
        raise InputError(
            f"{what} is singular: {', '.join(blind[:6])}{' ...' if len(blind) > 6 else ''} "
            f"({len(blind)} of {F.shape[0]} unknowns) have no information in this experiment"
        )
    Fs = F / np.outer(d, d)
    # singular to working precision: a Cholesky pivot^2 at round-off level
    # (n^2 eps; Fs has a unit diagonal, so its eigenvalues are at most n)
    try:
        L = np.linalg.cholesky(Fs)
        ok = np.min(np.diag(L)) ** 2 > F.shape[0] ** 2 * np.finfo(float).eps
    except np.linalg.LinAlgError:
        ok = False
    if not ok:
        w, V = np.linalg.eigh(Fs)
        worst = sorted(np.argsort(-np.abs(V[:, 0]))[:3])  # of the weakest direction
        raise InputError(
            f"{what} is singular to working precision (smallest eigenvalue of the scaled matrix "
            f"{w[0]:.2e}): the combination of {', '.join(names[j] for j in worst)} "
            "is not identifiable from this experiment"
        ) from None
    Li = np.linalg.solve(L, np.eye(F.shape[0]))
    return (Li.T @ Li) / np.outer(d, d)


def crlb(model: Model, theta, t, u, x0, noise_y: float, noise_u: float = 0.0) -> dict:
    """Cramer-Rao lower bound of theta for the output-error experiment.

    Parameters
    ----------
    model : Model
        The model (any topology).
    theta : array_like (p,)
        Parameters at which the bound is evaluated (SI units).
    t : array_like (N,)
        Uniform sample times, s.
    u : array_like (N, m)
        Force record, N (linear between samples).
    x0 : array_like (2n,)
        Initial positions and velocities (m, m/s), a nuisance parameter.
    noise_y : float or array_like (n,)
        Standard deviation of the white noise on every measured signal: m
        for positions (may be 0 if ``noise_u > 0``), m/s or m/s^2 for a
        model whose :attr:`~msd_casadi.model.Model.sensors` are velocities
        or accelerations; an array (n,): one per channel (e.g. mixed
        sensors, in their units).
    noise_u : float, default 0
        Standard deviation of white force noise, N (approximate treatment:
        see the module notes).

    Returns
    -------
    dict
        ``std`` (p,) CRLB standard deviations, ``cov`` (p, p), ``rel_std``
        (p,) = ``std / |theta|``, ``fisher`` (p + 2n, p + 2n) over
        ``[theta, x0]``, ``cov_full`` its inverse, ``names`` (p,),
        ``names_full`` (p + 2n,), ``sigma`` (n,) the per-channel output
        noise used.

    Raises
    ------
    InputError
        Negative or non-finite noise levels, or both zero.
    ValueError
        If the Fisher information is singular: a parameter (or the initial
        state) is not identifiable from the experiment.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> rec = msd.benchmark_record(duration=0.5, oversample=1)
    >>> b = msd.crlb(msd.chain(6), rec.theta, rec.t, rec.u, rec.x0, noise_y=1e-5)
    >>> bool(b["rel_std"][:6].max() < 1e-3)
    True
    """
    sig_y = np.asarray(noise_y, dtype=float).reshape(-1) if np.ndim(noise_y) else None
    if sig_y is not None:
        if sig_y.size != len(model.measured) or not np.all(np.isfinite(sig_y) & (sig_y > 0)):
            raise InputError(
                f"noise_y per channel must be {len(model.measured)} standard deviations > 0"
            )
    elif not (is_number(noise_y) and noise_y >= 0):
        raise InputError(f"noise_y must be a standard deviation >= 0, got {noise_y!r}")
    if not (is_number(noise_u) and noise_u >= 0):
        raise InputError(f"noise_u must be >= 0, got {noise_u!r}")
    if sig_y is None and noise_y == 0 and noise_u == 0:
        raise InputError("noise-free data: the bound is zero; give noise_y > 0 or noise_u > 0")
    if sig_y is not None and noise_u > 0:
        raise InputError("noise_y per channel: give noise_u = 0")
    oe = OutputErrorModel(model, t, u)
    th = model.check_theta(theta)
    _, S = oe.sensitivities(th, x0)
    n_out = len(model.measured)
    sigma = np.full(n_out, float(noise_y)) if sig_y is None else sig_y
    if noise_u > 0 and model.sensed:
        raise InputError(
            "the CRLB with force noise is computed for position sensors only: give noise_u = 0"
        )
    if noise_u > 0:
        sigma = np.sqrt(noise_y**2 + noise_u**2 * oe.impulse_energy(th))
    F = sum(S[:, i, :].T @ S[:, i, :] / sigma[i] ** 2 for i in range(n_out))
    cov_full = _inverse_scaled(F, oe.names)
    p = model.n_params
    cov = cov_full[:p, :p]
    std = np.sqrt(np.diag(cov))
    return dict(
        std=std,
        cov=cov,
        rel_std=std / np.abs(th),
        fisher=F,
        cov_full=cov_full,
        names=list(model.names),
        names_full=oe.names,
        sigma=sigma,
    )
