"""Symbolic models of lumped mass-spring-damper systems.

A :class:`Model` holds CasADi expressions for the inertia, damping and
stiffness matrices of a linear mechanical system

    M(theta) x'' + C(theta) x' + K(theta) x = B u,

which are symmetric and affine in the unknown parameters ``theta`` (known
elements contribute constant terms).  Everything else in the package (the
integral-chain regressors, the estimator, the simulator and, later, the
generated C) is derived from these expressions.

Two ways to build one:

* :func:`chain` -- the n-carriage chain of the seed paper (eq. (1)): masses
  ``m1..mn``, dampers ``c1..cn`` to ground and springs ``k1..k(n+1)``, with
  ``k1`` and ``k(n+1)`` to ground and one force on every carriage.
* :class:`Topology` -- any graph of springs and dampers between two carriages
  or between a carriage and ground, each element known or unknown, with the
  forces entering through a chosen set of carriages (or a matrix ``B``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import casadi as ca
import numpy as np

from .errors import InputError

__all__ = ["GROUND", "Element", "Topology", "Model", "chain"]

#: Index used for the ground (the fixed frame) in :class:`Element`.
GROUND = -1


@dataclass(frozen=True)
class Element:
    """A spring or a damper between two carriages, or a carriage and ground.

    Parameters
    ----------
    kind : {"spring", "damper"}
        Spring (force proportional to the relative position, N/m) or viscous
        damper (force proportional to the relative velocity, N s/m).
    a, b : int
        Carriage indices (0-based) of the two ends; :data:`GROUND` (-1) for
        the fixed frame.  ``a != b`` and at most one end is ground.
    value : float or None
        Known value in SI units, or ``None`` if the element is to be
        identified.
    name : str, optional
        Parameter name used when the element is unknown.
    """

    kind: str
    a: int
    b: int
    value: float | None = None
    name: str | None = None

    def __post_init__(self):
        if self.kind not in ("spring", "damper"):
            raise ValueError(f"element kind must be 'spring' or 'damper', got {self.kind!r}")
        if self.a == self.b:
            raise ValueError(f"{self.kind} {self.name or ''} connects carriage {self.a} to itself")
        if self.value is not None and not np.isfinite(self.value):
            raise ValueError(f"{self.kind} {self.name or ''} has a non-finite value {self.value!r}")


@dataclass
class Topology:
    """Description of a lumped mechanical network on ``n`` carriages.

    Parameters
    ----------
    n : int
        Number of carriages (degrees of freedom).
    masses : sequence of (float or None), optional
        One entry per carriage: a known mass in kg or ``None`` if unknown.
        Default: all unknown.
    elements : list of Element
        Springs and dampers.
    inputs : sequence of int, optional
        Carriages on which a force acts (one input each, in this order).
        Default: one force on every carriage.  Ignored if ``B`` is given.
    B : array_like, optional
        Input matrix (n x n_inputs), overrides ``inputs``.
    mass_names : sequence of str, optional
        Parameter names of the masses (default ``m1..mn``).
    """

    n: int
    masses: Sequence[float | None] | None = None
    elements: list[Element] = field(default_factory=list)
    inputs: Sequence[int] | None = None
    B: np.ndarray | None = None
    mass_names: Sequence[str] | None = None

    def build(self) -> "Model":
        """Return the symbolic :class:`Model` of this topology."""
        n = int(self.n)
        if n < 1:
            raise ValueError(f"a topology needs at least one carriage, got n={self.n}")
        masses = list(self.masses) if self.masses is not None else [None] * n
        if len(masses) != n:
            raise ValueError(f"masses has {len(masses)} entries for {n} carriages")
        mnames = list(self.mass_names) if self.mass_names is not None else [f"m{i + 1}" for i in range(n)]
        if len(mnames) != n:
            raise ValueError(f"mass_names has {len(mnames)} entries for {n} carriages")
        for e in self.elements:
            for end in (e.a, e.b):
                if end != GROUND and not 0 <= end < n:
                    raise ValueError(f"{e.kind} {e.name or ''} refers to carriage {end}, "
                                     f"valid are 0..{n - 1} or GROUND")

        # Unknown parameters, ordered masses, dampers, springs (the chain's
        # documented order m1..mn, c1..cn, k1..k(n+1) is a special case).
        names: list[str] = []
        symbols: dict[int, ca.SX] = {}

        def new_symbol(name):
            if name in names:
                raise ValueError(f"parameter name {name!r} is used twice")
            names.append(name)
            return name

        unknown_masses = [i for i in range(n) if masses[i] is None]
        for i in unknown_masses:
            new_symbol(mnames[i])
        ordered = ([e for e in self.elements if e.kind == "damper"]
                   + [e for e in self.elements if e.kind == "spring"])
        counters = {"damper": 0, "spring": 0}
        element_names = {}
        for e in ordered:
            counters[e.kind] += 1
            if e.value is None:
                default = ("c" if e.kind == "damper" else "k") + str(counters[e.kind])
                element_names[id(e)] = new_symbol(e.name or default)
        theta = ca.SX.sym("theta", len(names))
        sym_of = {nm: theta[j] for j, nm in enumerate(names)}

        M = ca.SX.zeros(n, n)
        for i in range(n):
            M[i, i] = sym_of[mnames[i]] if masses[i] is None else float(masses[i])
        Cm = ca.SX.zeros(n, n)
        Km = ca.SX.zeros(n, n)
        for e in ordered:
            val = sym_of[element_names[id(e)]] if e.value is None else float(e.value)
            target = Cm if e.kind == "damper" else Km
            ends = [end for end in (e.a, e.b) if end != GROUND]
            for i in ends:
                target[i, i] += val
            if len(ends) == 2:
                i, j = ends
                target[i, j] -= val
                target[j, i] -= val

        if self.B is not None:
            B = np.atleast_2d(np.asarray(self.B, dtype=float))
            if B.shape[0] != n:
                raise ValueError(f"B has {B.shape[0]} rows for {n} carriages")
        else:
            inputs = list(self.inputs) if self.inputs is not None else list(range(n))
            B = np.zeros((n, len(inputs)))
            for col, i in enumerate(inputs):
                if not 0 <= i < n:
                    raise ValueError(f"input on carriage {i}, valid are 0..{n - 1}")
                B[i, col] = 1.0
        return Model(theta, M, Cm, Km, B, names)


def chain(n: int) -> "Model":
    """The n-carriage chain of the seed paper, eq. (1).

    ``m_i x_i'' + c_i x_i' + k_i (x_i - x_{i-1}) + k_{i+1} (x_i - x_{i+1}) = u_i``
    with ``x_0 = x_{n+1} = 0``: every damper goes to ground, ``k1`` and
    ``k(n+1)`` go to ground.  Parameters ``[m1..mn, c1..cn, k1..k(n+1)]``,
    ``p = 3n + 1``; one force on every carriage (``B = I``).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"the chain needs an integer number of carriages >= 1, got {n!r}")
    n = int(n)
    elements = [Element("damper", i, GROUND, name=f"c{i + 1}") for i in range(n)]
    for i in range(n + 1):
        a = i - 1 if i >= 1 else GROUND
        b = i if i < n else GROUND
        elements.append(Element("spring", a, b, name=f"k{i + 1}"))
    model = Topology(n, elements=elements).build()
    model.kind = "chain"
    return model


class Model:
    """A linear mechanical model ``M x'' + C x' + K x = B u``, affine in theta.

    Attributes
    ----------
    theta : casadi.SX
        Column of unknown parameters (``p`` entries).
    M, C, K : casadi.SX
        n x n symmetric matrices, affine in ``theta``.
    B : numpy.ndarray
        n x n_u input matrix.
    names : list of str
        Parameter names, in the order of ``theta``.
    """

    def __init__(self, theta, M, C, K, B, names):
        self.theta = theta
        self.M = ca.SX(M)
        self.C = ca.SX(C)
        self.K = ca.SX(K)
        self.B = np.atleast_2d(np.asarray(B, dtype=float))
        self.names = list(names)
        self.kind = "general"
        n = self.M.shape[0]
        if len(self.names) != theta.numel():
            raise ValueError(f"{len(self.names)} names for {theta.numel()} parameters")
        for label, mat in (("M", self.M), ("C", self.C), ("K", self.K)):
            if mat.shape != (n, n):
                raise ValueError(f"{label} is {mat.shape}, expected {(n, n)}")
            if not ca.is_equal(ca.simplify(mat - mat.T), ca.SX.zeros(n, n), 3) and \
                    not _numerically_zero(mat - mat.T, theta):
                raise ValueError(f"{label}(theta) is not symmetric")
            jac = ca.jacobian(ca.vec(mat), theta)
            if ca.depends_on(jac, theta):
                raise ValueError(f"{label}(theta) is not affine in theta")
        if self.B.shape[0] != n:
            raise ValueError(f"B has {self.B.shape[0]} rows, expected {n}")
        self._matrices = ca.Function("msd_matrices", [theta], [self.M, self.C, self.K],
                                     ["theta"], ["M", "C", "K"])

    # -- sizes -------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of degrees of freedom (positions)."""
        return self.M.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of force inputs."""
        return self.B.shape[1]

    @property
    def n_params(self) -> int:
        """Number of unknown parameters ``p``."""
        return self.theta.numel()

    # -- numeric evaluation -------------------------------------------------
    def check_theta(self, theta) -> np.ndarray:
        """Return ``theta`` as a float vector of length p, or raise InputError."""
        th = np.asarray(theta, dtype=float).reshape(-1)
        if th.size != self.n_params:
            raise InputError(f"theta has {th.size} entries, the model has {self.n_params} "
                             f"parameters {self.names}")
        if not np.all(np.isfinite(th)):
            raise InputError("theta contains NaN or Inf")
        return th

    def matrices(self, theta):
        """Numeric ``(M, C, K)`` at a parameter value."""
        th = self.check_theta(theta)
        return tuple(np.array(m) for m in self._matrices(th))

    def state_space(self, theta):
        """Continuous state-space form with state ``[x, x']`` and output ``x``.

        Returns ``(A, B, C, D)`` as numpy arrays; raises ValueError if M(theta)
        is singular.
        """
        M, Cd, K = self.matrices(theta)
        n = self.n
        if np.linalg.cond(M) > 1e12:
            raise ValueError("M(theta) is singular: check that every mass is positive")
        Minv_K = np.linalg.solve(M, K)
        Minv_C = np.linalg.solve(M, Cd)
        Minv_B = np.linalg.solve(M, self.B)
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv_K, -Minv_C]])
        Bs = np.vstack([np.zeros((n, self.n_inputs)), Minv_B])
        Cs = np.hstack([np.eye(n), np.zeros((n, n))])
        Ds = np.zeros((n, self.n_inputs))
        return A, Bs, Cs, Ds

    def natural_frequencies(self, theta) -> np.ndarray:
        """Undamped natural frequencies in rad/s, ascending."""
        M, _, K = self.matrices(theta)
        w2 = np.linalg.eigvals(np.linalg.solve(M, K)).real
        return np.sqrt(np.sort(np.clip(w2, 0.0, None)))

    def split(self, theta) -> dict:
        """Split a parameter vector into ``{"m": [...], "c": [...], "k": [...]}``
        by the first letter of each name (other names go under their own key)."""
        th = self.check_theta(theta)
        out: dict[str, list[float]] = {}
        for name, v in zip(self.names, th):
            key = name[0] if name[0] in "mck" else name
            out.setdefault(key, []).append(float(v))
        return out

    def __repr__(self):
        return (f"Model(kind={self.kind!r}, n={self.n}, n_inputs={self.n_inputs}, "
                f"params={self.names})")


def _numerically_zero(expr, theta) -> bool:
    f = ca.Function("f", [theta], [expr])
    rng = np.random.default_rng(0)
    return all(np.allclose(np.array(f(rng.standard_normal(theta.numel()))), 0.0)
               for _ in range(3))
