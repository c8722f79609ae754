"""Structural identifiability of a model, read from its own expressions.

Every regressor of the package (the paper's identity and its filtered
variants) is linear in theta with, as the column of parameter ``theta_j``,

    dM/dtheta_j a(x) + dC/dtheta_j b(x) + dK/dtheta_j d(x)

where ``a``, ``b``, ``d`` are the same linear operators (mass, damping and
stiffness channels) applied to the positions.  ``M``, ``C`` and ``K`` are
affine in theta, so ``dM/dtheta_j`` etc. are constant matrices: the
Jacobian ``J`` of ``[vec M; vec C; vec K]`` with respect to theta (one column
per parameter) decides which combinations of parameters every record leaves
undetermined, whatever the record and the estimator method.  Three cases are
found:

* *parallel* elements: two or more identical columns of ``J`` (two springs,
  or two dampers, between the same two carriages or the same carriage and
  ground) -- only their sum enters the model;
* other linear dependences between the columns of ``J`` (a parameter absent
  from M, C and K; columns proportional or summing to another, which
  :class:`~msd_casadi.model.Topology` never builds but a hand-made
  :class:`~msd_casadi.model.Model` can);
* a group of carriages that no force and no known element reaches: the
  rows of the identity for those carriages are homogeneous in the
  parameters acting on them, so those parameters are known up to a common
  factor only.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["Identifiability", "structural_identifiability"]


@dataclass(frozen=True)
class Identifiability:
    """What a model's structure leaves unidentifiable (see the module doc).

    Attributes
    ----------
    parallel_groups : tuple of tuple of str
        Names of parameters whose regressor columns coincide, one tuple per
        group, in the order of theta.
    messages : tuple of str
        One line per structural problem (parallel groups first).
    """

    parallel_groups: tuple
    messages: tuple


def _and(items) -> str:
    items = [str(i) for i in items]
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _carriages(rows) -> str:
    rows = [r + 1 for r in sorted(rows)]
    return ("carriage " if len(rows) == 1 else "carriages ") + _and(rows)


def structural_identifiability(M, C, K, theta, B, names, N=None) -> Identifiability:
    """Structural identifiability of ``M x'' + C x' + K x + N w = B u`` in theta.

    Parameters
    ----------
    M, C, K : casadi.SX
        n x n matrices, affine in ``theta``.
    theta : casadi.SX
        Column of the unknown parameters.
    B : numpy.ndarray
        Input matrix (n x n_u).
    names : list of str
        Parameter names, in the order of ``theta``.
    N : casadi.SX, optional
        n x r matrix of the nonlinear forces, affine in ``theta`` (its
        signals are distinct functions of the motion, so each of its columns
        is a channel of its own, like ``a``, ``b`` and ``d``).

    Returns
    -------
    Identifiability
        The parallel groups and one message per problem found.
    """
    n, p = M.shape[0], theta.numel()
    if p == 0:
        return Identifiability((), ())
    # J = d[vec M; vec C; vec K]/dtheta (3 n^2 x p, exact constants), kept
    # sparse: each column as its sorted (row of J, value) nonzeros
    mats = (M, C, K) if N is None or N.shape[1] == 0 else (M, C, K, N)
    cols: list[list] = [[] for _ in range(p)]
    acts: list[set] = [set() for _ in range(p)]  # carriages each parameter acts on
    offset = 0
    for mat in mats:
        jac = ca.evalf(ca.jacobian(ca.vec(mat), theta))
        rows, cs = jac.sparsity().get_triplet()
        for r, c, v in zip(rows, cs, jac.nonzeros()):
            if v != 0:
                cols[c].append((offset + r, v + 0.0))
                acts[c].add(r % n)  # vec is column-major: row r % n of the matrix
        offset += mat.numel()
    cols = [tuple(sorted(c)) for c in cols]
    messages: list[str] = []

    by_column: dict[tuple, list[int]] = {}
    for j, c in enumerate(cols):
        if c:
            by_column.setdefault(c, []).append(j)
    groups = sorted(by_column.values())
    parallel = [g for g in groups if len(g) > 1]
    for g in parallel:
        gn = [names[j] for j in g]
        messages.append(
            f"{_and(gn)} act in parallel on {_carriages(acts[g[0]])}: "
            f"only {' + '.join(gn)} can be identified"
        )

    absent = [names[j] for j in range(p) if not cols[j]]
    if absent:
        verb = "does" if len(absent) == 1 else "do"
        where = "M, C or K" if len(mats) == 3 else "M, C, K or the nonlinear forces"
        messages.append(f"{_and(absent)} {verb} not enter {where}: cannot be identified")

    messages += _dependences(cols, groups, names)
    messages += _unreached(mats, theta, B, acts, names)
    return Identifiability(tuple(tuple(names[j] for j in g) for g in parallel), tuple(messages))


def _dependences(cols, groups, names) -> list[str]:
    """Linear dependences left among one column per group of identical columns."""
    reps = [g[0] for g in groups]
    if not reps:
        return []
    used = sorted({k for j in reps for k, _ in cols[j]})  # the nonzero rows of J only
    at = {k: i for i, k in enumerate(used)}
    Jr = np.zeros((len(used), len(reps)))
    for i, j in enumerate(reps):
        for k, v in cols[j]:
            Jr[at[k], i] = v
    s = np.linalg.svd(Jr, compute_uv=False)
    tol = max(Jr.shape) * np.finfo(float).eps * (s[0] if s.size else 0.0)
    rank = int(np.sum(s > tol))
    if rank == len(reps):
        return []
    _, _, vt = np.linalg.svd(Jr)
    null = vt[rank:]
    involved = [
        "(" + " + ".join(names[j] for j in groups[i]) + ")"
        if len(groups[i]) > 1
        else names[reps[i]]
        for i in range(len(reps))
        if np.any(np.abs(null[:, i]) > 1e-9)
    ]
    free = len(involved) - (len(reps) - rank)
    return [
        f"the regressor columns of {_and(involved)} are linearly dependent for every record: "
        f"only {free} combination{'s' if free != 1 else ''} of them can be identified"
    ]


def _unreached(mats, theta, B, acts, names) -> list[str]:
    """Groups of carriages that no force and no known element reaches."""
    n, p = mats[0].shape[0], theta.numel()
    # rows with a term that does not depend on theta: known elements and masses
    const = [ca.evalf(ca.substitute(m, theta, ca.DM.zeros(p))).full() for m in mats]
    anchored = {int(r) for r in np.flatnonzero(np.any(B != 0, axis=1))}
    anchored |= {int(r) for m in const for r in np.flatnonzero(np.any(m != 0, axis=1))}
    parent = list(range(n))

    def root(r):
        while parent[r] != r:
            parent[r] = parent[parent[r]]
            r = parent[r]
        return r

    for rows in acts:
        rows = sorted(rows)
        for r in rows[1:]:
            parent[root(r)] = root(rows[0])
    reached = {root(r) for r in anchored}
    out = []
    for top in sorted({root(r) for r in range(n)} - reached):
        rows = [r for r in range(n) if root(r) == top]
        params = [names[j] for j in range(p) if acts[j] and root(min(acts[j])) == top]
        if len(params) < 2:
            if params:
                out.append(
                    f"{params[0]} acts only on {_carriages(rows)}, which no force and no "
                    "known element reaches: it cannot be identified"
                )
            continue
        out.append(
            f"{_and(params)} act only on {_carriages(rows)}, which no force and no known "
            "element reaches: only their ratios can be identified"
        )
    return out
