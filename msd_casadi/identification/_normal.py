"""The normal equations ``A theta = b``: row weights, the LDL^T solve, the
conditioning figure and the relative fit residual, all as SX expressions
without libm (the generated C has none)."""

from __future__ import annotations

import casadi as ca

__all__ = ["solve_expression", "row_weight", "project_nonzeros"]


def solve_expression(A_sparsity, Anz, bv, cv):
    """theta, rcond and the relative fit residual from the nonzeros of
    triu(A) (on ``A_sparsity``), b and c = int Q^T Q, symbolically."""
    Au = ca.SX(A_sparsity, Anz)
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


def row_weight(sigma, power: float, floor: float):
    """Weight ``1 / max(sigma, floor)^power`` of the row at normalised time
    sigma (1 when ``power`` is 0); integer powers by multiplications."""
    q = power
    if q == 0:
        return 1
    sig = ca.if_else(sigma > floor, sigma, floor)
    if q == int(q):  # integer power by multiplications: no libm in the C
        pw, base, e = 1, sig, int(q)
        while e:
            if e & 1:
                pw = pw * base
            base, e = base * base, e >> 1
        return 1 / pw
    return sig ** (-q)


def _minimum(values):
    """Minimum of SX scalars: ``fmin`` (one operation; the generated C has
    its own, no libm).  A NaN is skipped, which the sum of solve_expression
    catches."""
    out = values[0]
    for v in values[1:]:
        out = ca.fmin(v, out)
    return out


def project_nonzeros(expr, sparsity):
    """Nonzeros of ``expr`` projected on ``sparsity`` (structural zeros kept)."""
    return ca.vertcat(*ca.project(expr, sparsity).nonzeros())
