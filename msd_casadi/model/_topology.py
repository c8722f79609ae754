"""Topologies: any graph of springs and dampers on n carriages, and the
chain of the seed paper."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import InputError, as_floats, is_number
from ._elements import GROUND, NONLINEAR_KINDS, Element
from ._kinds import KIND_OF_ELEMENT
from ._model import Model

__all__ = ["Topology", "chain"]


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

    Examples
    --------
    Two carriages with a known first mass, an unknown spring between them, a
    known spring from the second to ground, a damper on the first and one
    force, on the first carriage:

    >>> from msd_casadi.model import GROUND, Element, Topology
    >>> model = Topology(
    ...     2,
    ...     masses=[1.0, None],
    ...     elements=[
    ...         Element("spring", 0, 1),
    ...         Element("spring", 1, GROUND, value=50.0),
    ...         Element("damper", 0, GROUND),
    ...     ],
    ...     inputs=[0],
    ... ).build()
    >>> model.names, model.B.ravel().tolist()
    (['m2', 'c1', 'k1'], [1.0, 0.0])
    """

    n: int
    masses: Sequence[float | None] | None = None
    elements: list[Element] = field(default_factory=list)
    inputs: Sequence[int] | None = None
    B: np.ndarray | None = None
    mass_names: Sequence[str] | None = None

    def build(self) -> Model:
        """Build the symbolic model of this topology.

        The unknown parameters are ordered masses, dampers, springs, cubic
        springs, Coulomb frictions, offsets (each in the order of
        :attr:`elements`).

        Returns
        -------
        Model
            ``M``, ``C``, ``K`` in the unknown parameters, ``B`` from
            :attr:`inputs` or :attr:`B`.

        Raises
        ------
        InputError
            An element referring to a carriage that does not exist, a
            parameter name used twice, or sizes that do not match ``n``.
        """
        if not (is_number(self.n) and int(self.n) == self.n and self.n >= 1):
            raise InputError(f"a topology needs an integer n >= 1 of carriages, got n={self.n!r}")
        n = int(self.n)
        masses = list(self.masses) if self.masses is not None else [None] * n
        if len(masses) != n:
            raise InputError(f"masses has {len(masses)} entries for {n} carriages")
        mnames = (
            list(self.mass_names)
            if self.mass_names is not None
            else [f"m{i + 1}" for i in range(n)]
        )
        if len(mnames) != n:
            raise InputError(f"mass_names has {len(mnames)} entries for {n} carriages")
        for i, v in enumerate(masses):
            if v is not None and not is_number(v):
                raise InputError(f"masses[{i}] must be a number (kg) or None, got {v!r}")
        for e in self.elements:
            for end in (e.a, e.b):
                if end != GROUND and not 0 <= end < n:
                    raise InputError(
                        f"{e.kind} {e.name or ''} refers to carriage {end}, "
                        f"valid are 0..{n - 1} or GROUND"
                    )

        # Unknown parameters, ordered masses, dampers, springs (the chain's
        # documented order m1..mn, c1..cn, k1..k(n+1) is a special case).
        names: list[str] = []

        def new_symbol(name):
            if name in names:
                raise InputError(f"parameter name {name!r} is used twice")
            names.append(name)
            return name

        unknown_masses = [i for i in range(n) if masses[i] is None]
        for i in unknown_masses:
            new_symbol(mnames[i])
        order = ("damper", "spring", *NONLINEAR_KINDS)
        ordered = [e for kind in order for e in self.elements if e.kind == kind]
        counters = dict.fromkeys(order, 0)
        element_names = {}
        for e in ordered:
            counters[e.kind] += 1
            if e.value is None:
                default = KIND_OF_ELEMENT[e.kind] + str(counters[e.kind])
                element_names[id(e)] = new_symbol(e.name or default)
        theta = ca.SX.sym("theta", len(names))
        sym_of = {nm: theta[j] for j, nm in enumerate(names)}

        M = ca.SX.zeros(n, n)
        for i in range(n):
            M[i, i] = sym_of[mnames[i]] if masses[i] is None else float(masses[i])
        Cm = ca.SX.zeros(n, n)
        Km = ca.SX.zeros(n, n)
        nonlinear = [e for e in ordered if e.kind in NONLINEAR_KINDS]
        Nm = ca.SX.zeros(n, len(nonlinear))
        signals = []
        for e in ordered:
            val = sym_of[element_names[id(e)]] if e.value is None else float(e.value)
            if e.kind in NONLINEAR_KINDS:
                # the force of end a is -val w, of end b +val w (w: the signal
                # of r = x_a - x_b); an offset acts on its one carriage
                col = len(signals)
                a, b = (e.a, e.b) if e.kind != "offset" or e.a != GROUND else (e.b, e.a)
                signals.append((e.kind, a, b))
                Nm[a, col] += val
                if b != GROUND:
                    Nm[b, col] -= val
                continue
            target = Cm if e.kind == "damper" else Km
            ends = [end for end in (e.a, e.b) if end != GROUND]
            for i in ends:
                target[i, i] += val
            if len(ends) == 2:
                i, j = ends
                target[i, j] -= val
                target[j, i] -= val

        if self.B is not None:
            B = np.atleast_2d(as_floats(self.B, "B"))
            if B.shape[0] != n:
                raise InputError(f"B has {B.shape[0]} rows for {n} carriages")
        else:
            inputs = list(self.inputs) if self.inputs is not None else list(range(n))
            B = np.zeros((n, len(inputs)))
            for col, i in enumerate(inputs):
                if not (is_number(i) and int(i) == i and 0 <= i < n):
                    raise InputError(f"input on carriage {i}, valid are 0..{n - 1}")
                B[int(i), col] = 1.0
        return Model(theta, M, Cm, Km, B, names, Nm, signals)


def chain(n: int) -> Model:
    """The n-carriage chain of the seed paper, eq. (1); for n = 1 the textbook oscillator.

    ``m_i x_i'' + c_i x_i' + k_i (x_i - x_{i-1}) + k_{i+1} (x_i - x_{i+1}) = u_i``
    with ``x_0 = x_{n+1} = 0``: every damper goes to ground, ``k1`` and
    ``k(n+1)`` go to ground.  For ``n = 1`` those two springs would both
    join the one carriage to ground, in parallel (only ``k1 + k2`` could be
    identified), so the chain of one carriage is the oscillator
    ``m1 x'' + c1 x' + k1 x = u1`` with a single spring.

    Parameters
    ----------
    n : int
        Number of carriages (>= 1).

    Returns
    -------
    Model
        Parameters ``[m1..mn, c1..cn, k1..k(n+1)]``, ``p = 3n + 1``, for
        ``n >= 2``; ``[m1, c1, k1]`` for ``n = 1``.  One force on every
        carriage (``B = I``); ``kind`` is ``"chain"``.

    Examples
    --------
    >>> import msd_casadi as msd
    >>> model = msd.chain(3)
    >>> model.n, model.n_params, model.names[-4:]
    (3, 10, ['k1', 'k2', 'k3', 'k4'])
    >>> msd.chain(1).names
    ['m1', 'c1', 'k1']
    """
    if not (is_number(n) and int(n) == n and n >= 1):
        raise InputError(f"the chain needs an integer number of carriages >= 1, got {n!r}")
    n = int(n)
    elements = [Element("damper", i, GROUND, name=f"c{i + 1}") for i in range(n)]
    if n == 1:
        elements.append(Element("spring", 0, GROUND, name="k1"))
    for i in range(n + 1 if n >= 2 else 0):
        a = i - 1 if i >= 1 else GROUND
        b = i if i < n else GROUND
        elements.append(Element("spring", a, b, name=f"k{i + 1}"))
    model = Topology(n, elements=elements).build()
    model.kind = "chain"
    return model
