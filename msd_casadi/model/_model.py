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
  ``k1`` and ``k(n+1)`` to ground and one force on every carriage; for
  n = 1 the textbook oscillator ``m1, c1, k1`` (one spring).
* :class:`Topology` -- any graph of springs and dampers between two carriages
  or between a carriage and ground, each element known or unknown, with the
  forces entering through a chosen set of carriages (or a matrix ``B``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError, as_floats
from ._identifiability import structural_identifiability
from ._kinds import parameter_kind

__all__ = ["Model"]


class Model:
    """A mechanical model ``M x'' + C x' + K x + N w(x) = B u``, affine in theta.

    Built by :func:`chain` or :meth:`Topology.build` rather than directly.
    ``N w(x)`` holds the forces that are nonlinear in the motion but linear
    in their parameter (cubic springs, Coulomb friction, offsets; see
    :class:`~msd_casadi.model.Element`); a linear model has none.

    Parameters
    ----------
    theta : casadi.SX
        Column of the unknown parameters (``p`` entries).
    M, C, K : casadi.SX or array_like
        Inertia, damping and stiffness matrices (n x n): expressions in
        ``theta``, checked symmetric and affine in it.
    B : array_like
        Input matrix (n x n_u), numeric.
    names : sequence of str
        Parameter names, in the order of ``theta``.
    N : casadi.SX, optional
        n x r matrix, affine in ``theta``: column e distributes the force of
        nonlinear signal e over the carriages (default: no column).
    signals : sequence of tuple, optional
        ``(kind, a, b)`` per column of ``N``: ``"cubic_spring"`` (signal
        ``(x_a - x_b)^3``), ``"coulomb"`` (``sign(r[k] - r[k-1])`` with
        ``r = x_a - x_b``) or ``"offset"`` (1); ``b = -1`` for the ground.

    Attributes
    ----------
    theta : casadi.SX
        Column of unknown parameters (``p`` entries).
    M, C, K : casadi.SX
        n x n symmetric matrices, affine in ``theta``.
    B : numpy.ndarray
        n x n_u input matrix.
    N : casadi.SX
        n x r matrix of the nonlinear forces (r = :attr:`n_signals`).
    signals : casadi.Function
        ``msd_signals(x, x_prev) -> w``: the r nonlinear signals at a sample
        from the positions there and at the previous sample (the Coulomb
        elements' sign of the velocity is taken from their difference).
    motion_signals : casadi.Function
        ``msd_motion_signals(x, v) -> w``: the same signals of the continuous
        motion (the Coulomb sign from the velocity), for simulation.
    signal_kinds : tuple of tuple
        ``(kind, a, b)`` per signal.
    names : list of str
        Parameter names, in the order of ``theta``.
    kind : str
        ``"chain"`` for :func:`chain`, else ``"general"``.
    parallel_groups : tuple of tuple of str
        Parameters whose regressor columns coincide for every record
        (elements acting in parallel); see :meth:`identifiability_message`.

    Raises
    ------
    InputError
        Wrong sizes, a matrix that is not symmetric or not affine in
        ``theta``, or not one name per parameter.

    Notes
    -----
    Building a model also checks its *structural* identifiability (from the
    Jacobians of ``M``, ``C``, ``K`` in theta, so for every record and every
    estimator method): parameters acting in parallel, other linear
    dependences between the regressor columns, and carriages that no force
    or known element reaches.  Such a model is still built (it can be
    simulated); :meth:`identifiability_message` says what cannot be
    identified, and the estimator reports ``not_ready`` with the reason code
    ``unidentifiable``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> model = msd.chain(2)
    >>> model
    Model(kind='chain', n=2, n_inputs=2, params=['m1', 'm2', 'c1', 'c2', 'k1', 'k2', 'k3'])
    >>> model.matrices([1.0, 2.0, 0.5, 0.5, 100.0, 200.0, 100.0])[2].tolist()  # K
    [[300.0, -200.0], [-200.0, 300.0]]
    """

    def __init__(self, theta, M, C, K, B, names, N=None, signals=()):
        self.theta = theta
        self.M = ca.SX(M)
        self.C = ca.SX(C)
        self.K = ca.SX(K)
        self.B = np.atleast_2d(as_floats(B, "B"))
        self.names = list(names)
        self.kind = "general"
        self._key: str | None = None
        n = self.M.shape[0]
        self.signal_kinds = tuple(tuple(s) for s in signals)
        self.N = ca.SX.zeros(n, 0) if N is None else ca.SX(N)
        if self.N.shape != (n, len(self.signal_kinds)):
            raise InputError(
                f"N is {self.N.shape}, expected {(n, len(self.signal_kinds))} "
                "(one column per nonlinear signal)"
            )
        if ca.depends_on(ca.jacobian(ca.vec(self.N), theta), theta):
            raise InputError("N(theta) is not affine in theta")
        self.sensors = ("y",) * n  # what measures each carriage (with_sensors)
        self.signals = _signals_function(n, self.signal_kinds)
        self.motion_signals = _signals_function(n, self.signal_kinds, sampled=False)
        # sizes as ints, once (the properties are read at every streaming sample)
        self._n, self._n_inputs, self._n_params = n, self.B.shape[1], theta.numel()
        if len(self.names) != theta.numel():
            raise InputError(f"{len(self.names)} names for {theta.numel()} parameters")
        for label, mat in (("M", self.M), ("C", self.C), ("K", self.K)):
            if mat.shape != (n, n):
                raise InputError(f"{label} is {mat.shape}, expected {(n, n)}")
            if not ca.is_equal(
                ca.simplify(mat - mat.T), ca.SX.zeros(n, n), 3
            ) and not _numerically_zero(mat - mat.T, theta):
                raise InputError(f"{label}(theta) is not symmetric")
            jac = ca.jacobian(ca.vec(mat), theta)
            if ca.depends_on(jac, theta):
                raise InputError(f"{label}(theta) is not affine in theta")
        if self.B.shape[0] != n:
            raise InputError(f"B has {self.B.shape[0]} rows, expected {n}")
        self._matrices = ca.Function(
            "msd_matrices", [theta], [self.M, self.C, self.K], ["theta"], ["M", "C", "K"]
        )
        self._identifiability = structural_identifiability(
            self.M, self.C, self.K, theta, self.B, self.names, self.N
        )

    # -- sizes -------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of degrees of freedom (positions)."""
        return self._n

    @property
    def n_inputs(self) -> int:
        """Number of force inputs."""
        return self._n_inputs

    @property
    def n_params(self) -> int:
        """Number of unknown parameters ``p``."""
        return self._n_params

    @property
    def n_signals(self) -> int:
        """Number of nonlinear signals ``r`` (columns of :attr:`N`; 0: a linear model)."""
        return len(self.signal_kinds)

    @property
    def is_linear(self) -> bool:
        """True when the model has no nonlinear element (``N`` has no column)."""
        return not self.signal_kinds

    # -- structural identifiability ----------------------------------------
    @property
    def parallel_groups(self) -> tuple:
        """Parameters whose regressor columns coincide for every record.

        Two springs (or two dampers) between the same two carriages, or
        between the same carriage and ground, enter ``M``, ``C`` and ``K``
        only through their sum: their columns of the regressor are identical
        whatever the record, so only the sum can be identified.  Found from
        the Jacobians of the model's own expressions, not from element
        descriptions.

        Returns
        -------
        tuple of tuple of str
            One tuple of parameter names per group (in the order of
            :attr:`names`); empty when no parameters act in parallel.

        Examples
        --------
        >>> from msd_casadi.model import GROUND, Element, Topology
        >>> model = Topology(
        ...     1,
        ...     elements=[
        ...         Element("spring", 0, GROUND),
        ...         Element("spring", GROUND, 0),
        ...         Element("damper", 0, GROUND),
        ...     ],
        ... ).build()
        >>> model.parallel_groups
        (('k1', 'k2'),)
        """
        return self._identifiability.parallel_groups

    def identifiability_message(self) -> str | None:
        """What the model's structure leaves unidentifiable, in one line.

        Checked when the model is built, from the Jacobians of ``M``, ``C``
        and ``K`` in theta (the regressor's column of ``theta_j`` is
        ``dM/dtheta_j a(x) + dC/dtheta_j b(x) + dK/dtheta_j d(x)`` for every
        estimator method), so it holds for every record:

        * parameters acting in parallel (:attr:`parallel_groups`), e.g.
          ``"k1 and k2 act in parallel on carriage 1: only k1 + k2 can be
          identified"`` (``"on carriages 1 and 2"`` between two carriages);
        * a parameter that does not enter ``M``, ``C`` or ``K``, or other
          linear dependences between the columns (only possible for a
          hand-built :class:`Model`);
        * carriages that no force and no known element reaches (their
          parameters are known up to a common factor only).

        Returns
        -------
        str or None
            ``None`` if every parameter is structurally identifiable; else
            the problems, separated by ``"; "``.

        Examples
        --------
        >>> import msd_casadi as msd
        >>> msd.chain(3).identifiability_message() is None
        True
        >>> from msd_casadi.model import Element, Topology
        >>> Topology(
        ...     2, elements=[Element("damper", 0, 1), Element("damper", 1, 0)]
        ... ).build().identifiability_message()
        'c1 and c2 act in parallel on carriages 1 and 2: only c1 + c2 can be identified'
        """
        msgs = self._identifiability.messages
        return "; ".join(msgs) if msgs else None

    # -- sensors ------------------------------------------------------------
    def with_sensors(self, sensors) -> Model:
        """The same model measured by other sensors.

        Parameters
        ----------
        sensors : str or sequence of str
            One kind per carriage: ``"y"`` position (m), ``"v"`` velocity
            (m/s) or ``"a"`` acceleration (m/s^2), in upper case (``"A"``)
            the same sensor with an unknown constant offset (a bias, removed
            exactly at the cost of one more derivative in the identity); a
            string such as ``"yyyaaa"``, ``"y,y,a"`` or a list.  One letter
            for every carriage alike.  ``"-"``: the carriage has no sensor
            (the algebraic estimator refuses such a model, naming what it
            cannot separate; :func:`~msd_casadi.analysis.refine` fits the
            measured channels).

        Returns
        -------
        Model
            A copy whose :attr:`sensors` are these (the estimator's measured
            vector is then, per carriage, that quantity).

        Raises
        ------
        InputError
            An unknown kind, the wrong number of kinds, or velocities or
            accelerations with nonlinear elements (their signals need the
            positions).

        Examples
        --------
        >>> import msd_casadi as msd
        >>> msd.chain(3).with_sensors("yya").sensors
        ('y', 'y', 'a')
        """
        import copy

        kinds = parse_sensors(sensors, self.n)
        if any(k != "y" for k in kinds) and self.n_signals:
            raise InputError(
                "nonlinear elements (cubic springs, Coulomb friction, offsets) need positions "
                "on every carriage: their signals are functions of the positions"
            )
        out = copy.copy(self)
        out.sensors = kinds
        out._key = None
        return out

    @property
    def sensed(self) -> bool:
        """True when some carriage is not measured by a plain position sensor."""
        return any(k != "y" for k in self.sensors)

    @property
    def measured(self) -> list[int]:
        """Carriages (0-based) that carry a sensor, in order."""
        return [i for i, k in enumerate(self.sensors) if k != NO_SENSOR]

    @property
    def channel_names(self) -> list[str]:
        """Names of the measured columns: ``y<i>``, ``v<i>`` or ``a<i>`` of each carriage i with a sensor."""
        return [f"{self.sensors[i].lower()}{i + 1}" for i in self.measured]

    def parameters_on(self, carriage: int) -> list[str]:
        """Names of the parameters that act on a carriage (enter its row of M, C, K or N).

        Parameters
        ----------
        carriage : int
            0-based carriage index.

        Returns
        -------
        list of str
            In the order of :attr:`names`.
        """
        rows = ca.vertcat(self.M[carriage, :].T, self.C[carriage, :].T, self.K[carriage, :].T)
        if self.n_signals:
            rows = ca.vertcat(rows, self.N[carriage, :].T)
        jac = ca.evalf(ca.jacobian(rows, self.theta))
        cols = {int(c) for c, v in zip(jac.sparsity().get_col(), jac.nonzeros()) if v != 0}
        return [nm for j, nm in enumerate(self.names) if j in cols]

    def key(self) -> str:
        """Stable text key of the model's structure.

        The key is made of the expressions of M, C, K, the input matrix and
        the parameter names.  Two models with the same key give the same
        regressors, kernels and generated C; it keys every cache of derived
        Functions and enters the C content hash.

        Returns
        -------
        str
            The key (computed once, then kept).
        """
        if self._key is None:
            self._key = "|".join(
                [
                    str(self.M),
                    str(self.C),
                    str(self.K),
                    self.B.tobytes().hex(),
                    ",".join(self.names),
                    str(self.N),
                    repr(self.signal_kinds),
                ]
                + ([",".join(self.sensors)] if self.sensed else [])
            )
        return self._key

    # -- numeric evaluation -------------------------------------------------
    def check_theta(self, theta) -> np.ndarray:
        """Check a parameter vector against the model.

        Parameters
        ----------
        theta : array_like (p,)
            Parameter values, SI units, in the order of :attr:`names`.

        Returns
        -------
        numpy.ndarray (p,)
            ``theta`` as floats.

        Raises
        ------
        InputError
            Wrong number of entries, or NaN/Inf.
        """
        th = as_floats(theta, "theta").reshape(-1)
        if th.size != self.n_params:
            raise InputError(
                f"theta has {th.size} entries, the model has {self.n_params} "
                f"parameters {self.names}"
            )
        if not np.all(np.isfinite(th)):
            raise InputError("theta contains NaN or Inf")
        return th

    def matrices(self, theta):
        """Numeric inertia, damping and stiffness matrices at a parameter value.

        Parameters
        ----------
        theta : array_like (p,)
            Parameter values, SI units.

        Returns
        -------
        tuple of numpy.ndarray
            ``(M, C, K)``, each n x n.
        """
        th = self.check_theta(theta)
        return tuple(np.array(m) for m in self._matrices(th))

    def state_space(self, theta):
        """Continuous state-space form with state ``[x, x']`` and output ``x``.

        Parameters
        ----------
        theta : array_like (p,)
            Parameter values, SI units.

        Returns
        -------
        tuple of numpy.ndarray
            ``(A, B, C, D)``: ``A`` is 2n x 2n, ``B`` 2n x n_u, ``C`` n x 2n
            and ``D`` n x n_u (zero).

        Raises
        ------
        InputError
            If ``M(theta)`` is singular (a mass that is not positive).
        """
        M, Cd, K = self.matrices(theta)
        n = self.n
        _check_mass_matrix(M)
        Minv_K = np.linalg.solve(M, K)
        Minv_C = np.linalg.solve(M, Cd)
        Minv_B = np.linalg.solve(M, self.B)
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv_K, -Minv_C]])
        Bs = np.vstack([np.zeros((n, self.n_inputs)), Minv_B])
        Cs = np.hstack([np.eye(n), np.zeros((n, n))])
        Ds = np.zeros((n, self.n_inputs))
        return A, Bs, Cs, Ds

    def natural_frequencies(self, theta) -> np.ndarray:
        """Undamped natural frequencies of the model.

        Parameters
        ----------
        theta : array_like (p,)
            Parameter values, SI units.

        Returns
        -------
        numpy.ndarray (n,)
            Square roots of the eigenvalues of ``M^-1 K``, rad/s, ascending.

        Examples
        --------
        >>> import msd_casadi as msd
        >>> w = msd.chain(2).natural_frequencies([1.0, 2.0, 0.5, 0.5, 100.0, 200.0, 100.0])
        >>> w.round(3).tolist()
        [8.057, 19.623]
        """
        M, _, K = self.matrices(theta)
        _check_mass_matrix(M)
        w2 = np.linalg.eigvals(np.linalg.solve(M, K)).real
        return np.sqrt(np.sort(np.clip(w2, 0.0, None)))

    def split(self, theta) -> dict:
        """Split a parameter vector by kind of parameter.

        Parameters
        ----------
        theta : array_like (p,)
            Parameter values, SI units.

        Returns
        -------
        dict
            ``{"m": [...], "c": [...], "k": [...]}`` by the first letter of
            each name (:func:`parameter_kind`; other names go under their own
            key), each list in the order of :attr:`names`.

        Examples
        --------
        >>> import msd_casadi as msd
        >>> msd.chain(2).split([1.0, 2.0, 0.5, 0.5, 100.0, 200.0, 100.0])
        {'m': [1.0, 2.0], 'c': [0.5, 0.5], 'k': [100.0, 200.0, 100.0]}
        """
        th = self.check_theta(theta)
        out: dict[str, list[float]] = {}
        for name, v in zip(self.names, th):
            out.setdefault(parameter_kind(name), []).append(float(v))
        return out

    def __repr__(self):
        sensors = f", sensors={''.join(self.sensors)!r}" if self.sensed else ""
        return (
            f"Model(kind={self.kind!r}, n={self.n}, n_inputs={self.n_inputs}, "
            f"params={self.names}{sensors})"
        )


#: Sensor kinds: the derivative of the position each measures.  Upper case:
#: the same sensor with an unknown constant offset (an accelerometer's bias),
#: which the identity removes exactly (one more derivative of that signal).
SENSOR_ORDER = {"y": 0, "v": 1, "a": 2, "Y": 0, "V": 1, "A": 2}

#: The kind of a carriage without a sensor (its motion is not measured).
NO_SENSOR = "-"


def parse_sensors(sensors, n: int) -> tuple:
    """Sensor kinds per carriage from ``"yya"``, ``"y,y,a"`` or a list.

    Parameters
    ----------
    sensors : str or sequence of str
        The kinds (see :meth:`Model.with_sensors`); one letter stands for
        every carriage.
    n : int
        Number of carriages.

    Returns
    -------
    tuple of str
        One kind per carriage.

    Raises
    ------
    InputError
        An unknown kind, or not one (or n) kinds.

    Examples
    --------
    >>> from msd_casadi.model import parse_sensors
    >>> parse_sensors("y,y,A", 3), parse_sensors("a", 2)
    (('y', 'y', 'A'), ('a', 'a'))
    """
    if isinstance(sensors, str):
        items = sensors.replace(",", " ").split() if "," in sensors else list(sensors)
    else:
        items = list(sensors)
    items = [str(k).strip() for k in items if str(k).strip()]
    if len(items) == 1 and n > 1:
        items = items * n
    bad = [k for k in items if k not in SENSOR_ORDER and k != NO_SENSOR]
    if bad:
        raise InputError(
            f"sensor kind {bad[0]!r} is not y (position), v (velocity) or a (acceleration), "
            "Y, V, A (the same with an unknown constant offset, a bias) or - (no sensor)"
        )
    if len(items) != n:
        raise InputError(f"{len(items)} sensor kinds for {n} carriages")
    return tuple(items)


def _signals_function(n: int, kinds, sampled: bool = True) -> ca.Function:
    """``msd_signals(x, x_prev) -> w`` for the nonlinear elements ``kinds``
    (``sampled=False``: ``msd_motion_signals(x, v) -> w``, the Coulomb
    elements' sign taken from the velocity ``v``)."""
    x, xp = ca.SX.sym("x", n), ca.SX.sym("x_prev" if sampled else "v", n)

    def rel(v, a, b):
        return v[a] - (v[b] if b >= 0 else 0)

    w = []
    for kind, a, b in kinds:
        if kind == "cubic_spring":
            r = rel(x, a, b)
            w.append(r * r * r)  # products and comparisons: plain C when generated
        elif kind == "coulomb":
            d = rel(x, a, b) - rel(xp, a, b) if sampled else rel(xp, a, b)
            w.append((d > 0) - (d < 0))  # sign(d), 0 at 0
        elif kind == "offset":
            w.append(ca.SX(1))
        else:
            raise InputError(f"unknown nonlinear signal kind {kind!r}")
    name, second = ("msd_signals", "x_prev") if sampled else ("msd_motion_signals", "v")
    w = ca.vertcat(*w) if w else ca.SX(0, 1)
    return ca.Function(name, [x, xp], [w], ["x", second], ["w"])


def _check_mass_matrix(M):
    cond = np.linalg.cond(M)
    if not cond <= 1e12:  # NaN (a zero matrix) included
        raise InputError(
            f"M(theta) is singular (condition number {cond:.3g} > 1e12): "
            "check that every mass is positive"
        )


def _numerically_zero(expr, theta) -> bool:
    f = ca.Function("f", [theta], [expr])
    rng = np.random.default_rng(0)
    return all(np.allclose(np.array(f(rng.standard_normal(theta.numel()))), 0.0) for _ in range(3))
