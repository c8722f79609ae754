"""The efficient method's kernels and programs (used by :mod:`._efficient`).

Every computation of :class:`._efficient.IVFunctions` -- the prefilter's
discretisation, the block step, the window's solve -- is a
:class:`._ivprog.Program` of the small kernels built here, so that Python
(the programs composed into Functions) and the generated C (the programs
interpreted) do the same operations.  The mathematics is the one written in
:mod:`._efficient`'s docstring; here it is cut into kernels:

* the prefilter model's matrices (``model``), the exponential's series term
  (``ser``) and doublings (``h3``), matrix-vector products (``mv``);
* a bank's advance over a block (``adv``), a bank's acceleration (``acc``,
  ``acc0``), a column of the normal equations (``cac``, of ``q`` or ``2n``
  rows);
* the solve: Jacobi equilibration (``eqd``, ``eqs``, ``eqg``, ``eqx``),
  modified Gram-Schmidt on the system with its right-hand sides appended as
  columns (``nrm``, ``prj``), back-substitution by columns (``dv``, ``bsc``) and the conditioning
  figure (``rc``); the safeguard's quadratic (``qcol``, ``jc``, ``sg``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ._ivprog import Program, Ref, Workspace

__all__ = ["TAYLOR_TERMS", "build_kernels", "build_programs"]

#: Terms of the exponential's series after the scaling (``squarings``).
TAYLOR_TERMS = 16


def _fn(name, ins, outs):
    syms = [ca.SX.sym(a, k) for a, k in ins]
    res = outs(*syms)
    res = list(res) if isinstance(res, tuple | list) else [res]
    return ca.Function(
        f"msd_iv_{name}", syms, res, [a for a, _ in ins], [f"r{i}" for i in range(len(res))]
    )


def _mat(x, r, c):
    return ca.reshape(x, r, c)


def _solve_kernels(K: dict, r: int, tag: str) -> None:
    """Equilibration, Gram-Schmidt, back-substitution and the conditioning
    figure of an r x r system (kernel names suffixed ``tag``)."""

    def rc(R):
        diag = ca.fabs(ca.diag(_mat(R, r, r)))
        return ca.mmin(diag) / ca.fmax(ca.mmax(diag), 1e-300)

    def nrm(a):
        nr = ca.sqrt(ca.dot(a, a))
        return nr, a / nr

    def prj(qv, a):
        d = ca.dot(qv, a)
        return d, a - d * qv

    K["eqs" + tag] = _fn(
        "eqs" + tag, [("a", r), ("d", r), ("dj", 1)], lambda a, d, dj: a / (d * dj)
    )
    K["eqg" + tag] = _fn("eqg" + tag, [("g", r), ("d", r)], lambda g, d: g / d)
    K["eqx" + tag] = _fn("eqx" + tag, [("x", r), ("d", r)], lambda x, d: x / d)
    K["nrm" + tag] = _fn("nrm" + tag, [("a", r)], nrm)
    K["prj" + tag] = _fn("prj" + tag, [("q", r), ("a", r)], prj)
    # back-substitution by columns: c <- c - x_j R[:, j] once x_j = c_j / R_jj
    K["bsc" + tag] = _fn("bsc" + tag, [("c", r), ("R", r), ("x", 1)], lambda c, R, x: c - x * R)
    K["rc" + tag] = _fn("rc" + tag, [("R", r * r)], rc)


def build_kernels(fn) -> dict:
    """The kernels of an :class:`._efficient.IVFunctions` (name -> Function)."""
    n, p, q, D = fn.n, fn.p, fn.q, fn.D
    N = 2 * n
    model = fn.model
    K: dict = {"fine_init": fn.fine_init, "fine": fn.fine}

    def add(name, ins, outs):
        K[name] = _fn(name, ins, outs)

    # -- the prefilter model and its discretisation ---------------------------------
    th, h = model.theta, ca.SX.sym("h")
    M = model.M
    if M.sparsity().is_diag() or ca.is_equal(M, ca.diag(ca.diag(M)), 2):
        Minv = ca.diag(1.0 / ca.diag(M))
        dm = ca.fabs(ca.diag(M))
        mcond = ca.mmax(dm) / ca.mmin(dm)
    else:
        Minv = ca.inv(M)
        mcond = ca.SX(np.nan)  # decided in Python (numpy's cond): no C for these
    A21, A22 = -ca.mtimes(Minv, model.K), -ca.mtimes(Minv, model.C)
    A = ca.vertcat(ca.horzcat(ca.SX.zeros(n, n), ca.SX.eye(n)), ca.horzcat(A21, A22))
    Bf = ca.vertcat(ca.SX.zeros(n, n), Minv)
    rho = ca.mmax(ca.sum1(ca.fabs(A))) * h
    outs = [ca.densify(ca.vec(e)) for e in (A, Bf, A21, A22, Minv)] + [rho, rho * D, mcond]
    K["model"] = ca.Function("msd_iv_model", [th, h], outs, ["theta", "h"],
                             ["A", "Bf", "A21", "A22", "Minv", "rho", "rhoH", "mcond"])  # fmt: skip
    add("tau", [("h", 1), ("pow2", 1)], lambda h_, s: h_ / s)
    add("tauH", [("h", 1), ("pow2", 1)], lambda h_, s: (D * h_) / s)
    add("sc", [("a", N), ("c", 1)], lambda a, c: a * c)
    add(
        "ser",
        [("phi", N), ("s1", N), ("s2", N), ("pk", N), ("f0", 1), ("f1", 1), ("f2", 1)],
        lambda phi, s1, s2, pk, f0, f1, f2: (phi + pk / f0, s1 + pk / f1, s2 + pk / f2),
    )
    add(  # the series' first term, I: e^(A t) - I has none
        "ser0",
        [("s1", N), ("s2", N), ("pk", N), ("f1", 1), ("f2", 1)],
        lambda s1, s2, pk, f1, f2: (s1 + pk / f1, s2 + pk / f2),
    )
    add("g2m", [("g", N), ("m", N)], lambda g, m: (g + g) + m)  # doublings in the delta form
    add(
        "mvr", [("A", N * N), ("x", N), ("a", N)], lambda A_, x, a: a + ca.mtimes(_mat(A_, N, N), x)
    )
    add("inc", [("a", 1)], lambda a: a + 1)
    add("mv", [("A", N * N), ("x", N)], lambda A_, x: ca.mtimes(_mat(A_, N, N), x))
    add("h3", [("g", N), ("l", N), ("m", N)], lambda g, lam, m: (g + (lam + lam) + m) / 2)
    add("subN", [("a", N), ("b", N)], lambda a, b: a - b)
    add("addN", [("a", N), ("b", N)], lambda a, b: a + b)
    add("ps", [("psi", N), ("pk", N)], lambda s, pk: s + pk / D)
    add("one", [], lambda: ca.SX(1.0))

    # -- the block ----------------------------------------------------------------
    add("avg", [("s", n)], lambda s: s / D)
    add(
        "adv",
        [("x", N), ("dPhi", N * N), ("L0", N * n), ("L1", N * n), ("f0", n), ("f1", n)],
        lambda x, P_, L0, L1, f0, f1: (
            x
            + (
                ca.mtimes(_mat(P_, N, N), x)
                + ca.mtimes(_mat(L0, N, n), f0)
                + ca.mtimes(_mat(L1, N, n), f1)
            )
        ),
    )
    add("forces", [("y", n)], lambda y: ca.vertcat(*[ca.mtimes(ca.DM(G), y) for G in fn.groups]))

    def acc(x, f, a21, a22, minv):
        return (
            ca.mtimes(_mat(minv, n, n), f)
            + ca.mtimes(_mat(a21, n, n), x[:n])
            + ca.mtimes(_mat(a22, n, n), x[n:])
        )

    add("acc", [("x", N), ("f", n), ("A21", n * n), ("A22", n * n), ("Minv", n * n)], acc)
    add(
        "acc0",
        [("x", N), ("A21", n * n), ("A22", n * n)],
        lambda x, a21, a22: ca.mtimes(_mat(a21, n, n), x[:n]) + ca.mtimes(_mat(a22, n, n), x[n:]),
    )
    add("add", [("a", n), ("b", n)], lambda a, b: a + b)
    add("sub", [("a", n), ("b", n)], lambda a, b: a - b)
    add("neg", [("a", n)], lambda a: -a)
    add("wmul", [("a", n), ("w", n)], lambda a, w: a * w)
    for tag, r in (("q", q), ("N", N)):
        add(f"cac{tag}", [("g", r), ("Z", n * r), ("e", n)],
            lambda g, Z, e, r=r: g + ca.mtimes(_mat(Z, n, r).T, e))  # fmt: skip
    add("dacc", [("s", 1), ("e", n)], lambda s, e: s + ca.dot(e, e))

    # -- the solve ----------------------------------------------------------------
    _solve_kernels(K, q, "q")
    _solve_kernels(K, N, "N")
    add("qcol", [("a", p), ("B", p * N), ("x", N)], lambda a, B, x: a - ca.mtimes(_mat(B, p, N), x))
    add("jc", [("rr", 1), ("a", N), ("x", N)], lambda rr, a, x: rr - ca.dot(a, x))
    add("subp", [("a", p), ("b", p)], lambda a, b: a - b)
    add("dotp", [("a", p), ("x", p)], lambda a, x: ca.dot(a, x))
    add("dv", [("c", 1), ("d", 1)], lambda c, d: c / d)

    def eqd(g):
        dg = ca.sqrt(ca.fabs(g))
        return ca.if_else(dg > 0, dg, 1.0)

    add("eqd", [("g", 1)], eqd)
    add(
        "sg",
        [("th0", p), ("Qt", p), ("b", p), ("Jc", 1), ("d", p), ("Qd", p)],
        lambda th0, Qt, b, Jc, d, Qd: (
            ca.dot(th0, Qt) - 2 * ca.dot(th0, b) + Jc,
            ca.dot(d, Qd),
            ca.dot(d, Qt - b),
        ),
    )
    return K


class _Refs:
    """References into the workspace by the names of :class:`IVFunctions`'
    layouts: ``S("G", 3)`` is entry 3 of the state's ``G``."""

    def __init__(self, fn):
        self.fn = fn

    def S(self, part, off=0, stride=0):
        return Ref("S", self.fn.layout[part].start + off, stride)

    def Sf(self, part, off=0, stride=0):
        return Ref("Sf", self.fn.fine_layout[part].start + off, stride)

    def P(self, part, off=0, stride=0):
        return Ref("P", self.fn.par_offset[part] + off, stride)


def build_programs(fn) -> tuple[Workspace, dict]:
    """The workspace and the programs (``block_init``, ``block``, ``solve``,
    ``prefilter``) of an :class:`._efficient.IVFunctions`."""
    n, p, q = fn.n, fn.p, fn.q
    N = 2 * n
    ws = Workspace()
    for name, size in (("S", fn.n_state), ("Sf", fn.n_fine), ("P", fn.n_par), ("th0", p),
                       ("zc", N), ("h", 1), ("wts", n), ("fact", TAYLOR_TERMS + 3),
                       ("out", p + 2 * N + 5)):  # fmt: skip
        ws.add(name, size)
    ng = len(fn.groups)
    for name, size in (("y", n), ("xu", n), ("xh", n), ("t", N), ("t2", n), ("e", n),
                       ("fy", ng * n), ("fyp", ng * n), ("fx", ng * n), ("fxp", ng * n),
                       ("bank", max(ng, 1) * N), ("Fn", N * N), ("Rf", n * q), ("Zf", n * q),
                       ("r", n), ("Fo", n * N), ("Wz", n * q), ("tmp", n)):  # fmt: skip
        ws.add("b_" + name, size, scratch="block")
    R = _Refs(fn)
    progs = {}
    for first in (True, False):
        prog = Program(ws, fn.kernels)
        _block_program(fn, prog, R, first)
        progs["block_init" if first else "block"] = prog
    gs = (("Gs", q * (q + 1)), ("GR", q * (q + 1))) if fn.cov else ()
    for name, size in (*gs, ("Gd", q), ("x", q), ("HR", N * (N + 1)), ("Hd", N), ("z", N),
                       ("Xs", N * (N + p + 1)), ("RX", N * (N + p + 1)), ("X", N * (p + 1)),
                       ("B", p * N), ("Q", p * (p + 1)), ("Jc", 1), ("dt", p), ("Qt", p),
                       ("Qd", p), ("t", N), ("t2", N)):  # fmt: skip
        ws.add("s_" + name, size, scratch="solve")
    prog = Program(ws, fn.kernels)
    _solve_program(fn, prog, R)
    progs["solve"] = prog
    for name, size in (("A", N * N), ("Bf", N * n), ("rho", 2), ("mcond", 1), ("pow2", 2),
                       ("tau", 1), ("At", N * N), ("pk", N * N), ("pk2", N * N),
                       ("phi", N * N), ("s1", N * N), ("s2", N * N), ("gam", N * n),
                       ("lam", N * n), ("gam2", N * n), ("lam2", N * n), ("phi2", N * N),
                       ("psi", N * N), ("Ms", N * 2 * N), ("RM", N * 2 * N), ("m1", N * n),
                       ("m2", N * n)):  # fmt: skip
        ws.add("p_" + name, size, scratch="prefilter")
    prog = Program(ws, fn.kernels)
    _prefilter_program(fn, prog, R)
    progs["prefilter"] = prog
    ws.layout()
    return ws, progs


def _measured_of(prog, fn, R, x: Ref, out: Ref, count=1):
    """``out`` = what the sensors see of prefilter-model state(s) ``x`` (no
    feedthrough): positions or velocities copied, accelerations by ``acc0``."""
    n = fn.n
    if fn.order == 2:
        prog.call("acc0", [x, R.P("A21"), R.P("A22")], [out], count)
    else:
        src = Ref(x.array, x.off + (n if fn.order == 1 else 0), x.stride)
        prog.copy(out, src, n, count)


def _block_program(fn, prog: Program, R: _Refs, first: bool) -> None:
    """One block: the averages, the banks, the instruments, the normal
    equations (see :meth:`._efficient.IVFunctions` and its module doc)."""
    n, N = fn.n, 2 * fn.n
    b = lambda name, off=0, stride=0: Ref("b_" + name, off, stride)  # noqa: E731
    prog.call("avg", [R.Sf("sy")], [b("y")])
    prog.call("avg", [R.Sf("sxu")], [b("xu")])
    if first:  # every bank at rest, F = I
        prog.zero(R.S("xy"), fn.n_state)
        prog.call("one", [], [R.S("F", 0, N + 1)], N)
        _measured_of(prog, fn, R, R.P("zbar"), b("t2"))
    else:
        prog.call("mvr", [R.P("dPhi"), R.S("F", 0, N), R.S("F", 0, N)], [b("Fn", 0, N)], N)
        prog.copy(R.S("F"), b("Fn"), N * N)
        prog.call("mv", [R.S("F"), R.P("zbar")], [b("t")])
        _measured_of(prog, fn, R, b("t"), b("t2"))
    prog.call("add", [b("xu"), b("t2")], [b("xh")])
    ng = len(fn.groups)
    if not first:
        for src, name in ((R.S("yp"), "fyp"), (b("y"), "fy"), (R.S("xp"), "fxp"), (b("xh"), "fx")):
            prog.call("forces", [src], [b(name)])
        adv = [R.P("dPhi"), R.P("L0"), R.P("L1")]
        prog.call("adv", [R.S("xy", 0, N), *adv, b("fyp", 0, n), b("fy", 0, n)],
                  [b("bank", 0, N)], ng)  # fmt: skip
        prog.copy(R.S("xy"), b("bank"), ng * N)
        for i0, g0, k in _runs(fn._instr):
            prog.call("adv", [R.S("xx", i0 * N, N), *adv, b("fxp", g0 * n, n), b("fx", g0 * n, n)],
                      [b("bank", i0 * N, N)], k)  # fmt: skip
        prog.copy(R.S("xx"), b("bank"), len(fn._instr) * N)
    prog.copy(R.S("yp"), b("y"), n)
    prog.copy(R.S("xp"), b("xh"), n)
    if not (first and fn.order > 0):
        # (a derivative sensor's first block is left out: the jump of its signal
        # at the window's start puts impulses into the identity there)
        if first:
            prog.call("forces", [b("y")], [b("fy")])
            prog.call("forces", [b("xh")], [b("fx")])
        _accumulate_program(fn, prog, R, b)
    prog.zero(R.Sf("sy"), n)
    prog.zero(R.Sf("sxu"), n)


def _runs(indices):
    """``(slot, value, length)`` of the runs of consecutive values."""
    out = []
    for i, g in enumerate(indices):
        if out and g == out[-1][1] + out[-1][2] and i == out[-1][0] + out[-1][2]:
            out[-1] = (out[-1][0], out[-1][1], out[-1][2] + 1)
        else:
            out.append((i, g, 1))
    return out


def _output_terms(prog, fn, R, b, terms, bank: str, forces: str, dst):
    """``dst`` = the sum of the bank outputs ``terms`` ((group, order) pairs):
    the acceleration (order 2), velocity (1) or position (0) of each bank."""
    n, N = fn.n, 2 * fn.n
    slot = {g: i for i, g in enumerate(fn._instr)} if bank == "xx" else None
    for k, (g, order) in enumerate(terms):
        x = R.S(bank, (g if slot is None else slot[g]) * N)
        out = dst if k == 0 else b("tmp")
        if order == 2:
            prog.call("acc", [x, b(forces, g * n), R.P("A21"), R.P("A22"), R.P("Minv")], [out])
        else:
            prog.copy(out, Ref(x.array, x.off + (n if order == 1 else 0)), n)
        if k > 0:
            prog.call("add", [dst, b("tmp")], [dst])


def _accumulate_program(fn, prog: Program, R: _Refs, b) -> None:
    n, p, q, N = fn.n, fn.p, fn.q, 2 * fn.n
    for name, bank, forces in (("Rf", "xy", "fy"), ("Zf", "xx", "fx")):
        for j, col in enumerate(fn._cols):
            terms = [(g, (2, 1, 0)[a]) for a, g in enumerate(col) if g is not None]
            _output_terms(prog, fn, R, b, terms, bank, forces, b(name, j * n))
    prog.call("neg", [R.S("F", 0, N)], [b("Rf", p * n, n)], N)
    prog.copy(b("Zf", p * n, n), R.S("F", 0, N), n, N)
    known = [(g, (2, 1, 0)[a]) for a, g in enumerate(fn._known) if g is not None]
    if known:
        _output_terms(prog, fn, R, b, known, "xy", "fy", b("t2"))
        prog.call("sub", [b("xu"), b("t2")], [b("r")])
    else:
        prog.copy(b("r"), b("xu"), n)
    prog.call("cacq", [R.S("G", 0, q), b("Zf"), b("Rf", 0, n)], [R.S("G", 0, q)], q)
    prog.call("cacq", [R.S("g"), b("Zf"), b("r")], [R.S("g")])
    # the prefiltered equation error's normal equations, for the step's safeguard
    prog.call("cacq", [R.S("RR", 0, q), b("Rf"), b("Rf", 0, n)], [R.S("RR", 0, q)], q)
    prog.call("cacq", [R.S("Rr"), b("Rf"), b("r")], [R.S("Rr")])
    prog.call("dacc", [R.S("rr"), b("r")], [R.S("rr")])
    if fn.order == 0:  # the free responses as the sensors see them
        Fo = b("Zf", p * n)
    else:
        Fo = b("Fo")
        _measured_of(prog, fn, R, R.S("F", 0, N), b("Fo", 0, n), N)
    prog.call("cacN", [R.S("H", 0, N), Fo, Ref(Fo.array, Fo.off, n)], [R.S("H", 0, N)], N)
    prog.call("sub", [b("y"), b("xu")], [b("e")])
    prog.call("cacN", [R.S("h"), Fo, b("e")], [R.S("h")])
    if fn.cov:  # sum Zf^T diag(wts) Zf: the equation error's covariance, projected
        prog.call("wmul", [b("Zf", 0, n), R.P("wts")], [b("Wz", 0, n)], q)
        prog.call("cacq", [R.S("V", 0, q), b("Wz"), b("Zf", 0, n)], [R.S("V", 0, q)], q)


def _at(r: Ref, off: int, stride: int = 0) -> Ref:
    return Ref(r.array, r.off + off, stride)


def _gram_schmidt(prog, A: Ref, Rm: Ref, r: int, cols: int, tag: str) -> None:
    """Modified Gram-Schmidt on the r x cols matrix at ``A`` (column-major):
    its first r columns become Q (in place), ``Rm`` (r x cols) their R and
    the rest Q^T times the appended columns."""
    for j in range(r):
        prog.call("nrm" + tag, [_at(A, j * r)], [_at(Rm, j * r + j), _at(A, j * r)])
        k = cols - j - 1
        prog.call("prj" + tag, [_at(A, j * r), _at(A, (j + 1) * r, r)],
                  [_at(Rm, (j + 1) * r + j, r), _at(A, (j + 1) * r, r)], k)  # fmt: skip


def _back_substitute(prog, Rm: Ref, r: int, nrhs: int, X: Ref, tag: str) -> None:
    """``X`` (r x nrhs) = R^-1 C for the r x (r + nrhs) result ``Rm`` of
    :func:`_gram_schmidt` (R, then C = Q^T B), column by column of R: x_j =
    c_j / R_jj, then c <- c - x_j R[:, j] (C is overwritten; the rows below j
    it changes are already used)."""
    for j in reversed(range(r)):
        prog.call("dv", [_at(Rm, r * r + j, r), _at(Rm, j * r + j)], [_at(X, j, r)], nrhs)
        if j > 0:
            prog.call("bsc" + tag, [_at(Rm, r * r, r), _at(Rm, j * r), _at(X, j, r)],
                      [_at(Rm, r * r, r)], nrhs)  # fmt: skip


def _equilibrated_solve(prog, A: Ref, r: int, tag: str, Rm: Ref, d: Ref, x: Ref, rc: Ref):
    """``x`` = the solution of ``G x = g`` (r x r) by the QR factorisation of
    the Jacobi-equilibrated ``G`` (``d = sqrt|diag G|``); ``rc`` = min |R_ii|
    / max |R_ii|.  ``A`` holds ``[G, g]`` (r x (r + 1)) and is overwritten."""
    prog.call("eqd", [_at(A, 0, r + 1)], [_at(d, 0, 1)], r)
    prog.call("eqs" + tag, [_at(A, 0, r), d, _at(d, 0, 1)], [_at(A, 0, r)], r)
    prog.call("eqg" + tag, [_at(A, r * r), d], [_at(A, r * r)])
    _gram_schmidt(prog, A, Rm, r, r + 1, tag)
    _back_substitute(prog, Rm, r, 1, x, tag)
    prog.call("eqx" + tag, [x, d], [x])
    prog.call("rc" + tag, [Rm], [rc])


def _solve_program(fn, prog: Program, R: _Refs) -> None:
    """The window's IV solve, the auxiliary state's fit and the safeguard's
    quadratic; outputs in ``out``: theta (p), z_next (2n), rcond, rcond_h,
    J_hat, curv, slope, and with ``cov`` z0 (2n).  The solves work in place
    on the window's state (the next window starts from zero): ``[G, g]`` and
    ``[H, h]`` become Q, the IV solve's R goes where ``[RR, Rr]`` was once the
    safeguard's quadratic is formed (with ``cov`` G is kept: copies)."""
    p, q, N = fn.p, fn.q, 2 * fn.n
    s = lambda name, off=0, stride=0: Ref("s_" + name, off, stride)  # noqa: E731
    o = lambda off: Ref("out", off)  # noqa: E731
    # J(theta) = min_c |R [theta; c] - r|^2 = theta' Q theta - 2 theta' b + J_c: the
    # prefiltered equation error, which at the prefilter model theta_hat is its output
    # error over the window (sum theta_hat_j phi_j(y) = y)
    pN = p * q  # RR[:, p:] starts at column p
    prog.copy(s("Xs", 0, N), R.S("RR", pN + p, q), N, N)  # RR[p:, p:]
    prog.copy(s("Xs", N * N, N), R.S("RR", p, q), N, p)  # RR[p:, :p]
    prog.copy(s("Xs", N * (N + p)), R.S("Rr", p), N)  # Rr[p:]
    _gram_schmidt(prog, s("Xs"), s("RX"), N, N + p + 1, "N")
    _back_substitute(prog, s("RX"), N, p + 1, s("X"), "N")
    prog.copy(s("B", 0, p), R.S("RR", pN, q), p, N)  # RR[:p, p:]
    prog.call("qcol", [R.S("RR", 0, q), s("B"), s("X", 0, N)], [s("Q", 0, p)], p)
    prog.call("qcol", [R.S("Rr"), s("B"), s("X", p * N)], [s("Q", p * p)])  # b
    prog.call("jc", [R.S("rr"), R.S("Rr", p), s("X", p * N)], [s("Jc")])
    # the IV step
    if fn.cov:
        prog.copy(s("Gs"), R.S("G"), q * (q + 1))
        A, Rm = s("Gs"), s("GR")
    else:
        A, Rm = R.S("G"), R.S("RR")  # [G, g] and [RR, Rr]: q x (q + 1) each
    _equilibrated_solve(prog, A, q, "q", Rm, s("Gd"), s("x"), o(p + N))
    prog.copy(o(0), s("x"), p)
    # Psi times the window's initial state
    _equilibrated_solve(prog, R.S("H"), N, "N", s("HR"), s("Hd"), s("z"), o(p + N + 1))
    prog.call("mv", [R.P("E"), s("z")], [s("t")])
    prog.call("mv", [R.S("F"), s("t")], [s("t2")])
    prog.call("addN", [s("t2"), R.Sf("xu")], [o(p)])
    prog.call("subp", [o(0), Ref("th0")], [s("dt")])
    prog.call("dotp", [s("Q", 0, p), Ref("th0")], [s("Qt", 0, 1)], p)  # Q^T theta_hat
    prog.call("dotp", [s("Q", 0, p), s("dt")], [s("Qd", 0, 1)], p)
    prog.call("sg", [Ref("th0"), s("Qt"), s("Q", p * p), s("Jc"), s("dt"), s("Qd")],
              [o(p + N + 2), o(p + N + 3), o(p + N + 4)])  # fmt: skip
    if fn.cov:
        prog.call("mv", [R.P("Psinv"), s("z")], [o(p + N + 5)])


def _foh_program(prog, R: _Refs, fn, tau_kernel: str, reg: str, k: int, dst: tuple) -> None:
    """``e^(A H) - I`` and the first-order-hold input matrices at ``H = h``
    or ``D h`` into the prefilter parts ``dst`` (dPhi, L0, L1): the series at
    ``H / 2^s`` (:data:`TAYLOR_TERMS` terms), then s doublings, all in the
    delta form (``D = Phi - I``: ``D <- 2 D + D D``, ``Gam <- 2 Gam + D Gam``,
    ``Lam <- (Gam + 2 Lam + D Lam) / 2``)."""
    n, N = fn.n, 2 * fn.n
    c = lambda name, off=0, stride=0: Ref("p_" + name, off, stride)  # noqa: E731
    prog.squarings(c("rho", k), reg, c("pow2", k))
    prog.call(tau_kernel, [Ref("h"), c("pow2", k)], [c("tau")])
    prog.call("sc", [c("A", 0, N), c("tau")], [c("At", 0, N)], N)
    prog.zero(c("pk"), N * N)
    prog.call("one", [], [c("pk", 0, N + 1)], N)
    for name in ("phi", "s1", "s2"):
        prog.zero(c(name), N * N)
    pk, pk2 = "pk", "pk2"
    for j in range(TAYLOR_TERMS + 1):  # phi: e^(A tau) - I, the delta form
        f = [Ref("fact", j + i) for i in range(3)]
        if j == 0:
            prog.call("ser0", [c("s1", 0, N), c("s2", 0, N), c(pk, 0, N), *f[1:]],
                      [c("s1", 0, N), c("s2", 0, N)], N)  # fmt: skip
        else:
            prog.call("ser", [c("phi", 0, N), c("s1", 0, N), c("s2", 0, N), c(pk, 0, N), *f],
                      [c("phi", 0, N), c("s1", 0, N), c("s2", 0, N)], N)  # fmt: skip
        if j < TAYLOR_TERMS:
            prog.call("mv", [c(pk), c("At", 0, N)], [c(pk2, 0, N)], N)
            pk, pk2 = pk2, pk
    for S_, G_ in (("s1", "gam"), ("s2", "lam")):
        prog.call("mv", [c(S_), c("Bf", 0, N)], [c(G_, 0, N)], n)
        prog.call("sc", [c(G_, 0, N), c("tau")], [c(G_, 0, N)], n)
    with prog.repeat(reg):
        prog.call("mv", [c("phi"), c("lam", 0, N)], [c("m1", 0, N)], n)
        prog.call("h3", [c("gam", 0, N), c("lam", 0, N), c("m1", 0, N)], [c("lam2", 0, N)], n)
        prog.call("mv", [c("phi"), c("gam", 0, N)], [c("m2", 0, N)], n)
        prog.call("g2m", [c("gam", 0, N), c("m2", 0, N)], [c("gam2", 0, N)], n)
        # (I + D)^2 - I = 2 D + D D
        prog.call("mv", [c("phi"), c("phi", 0, N)], [c("phi2", 0, N)], N)
        prog.call("g2m", [c("phi", 0, N), c("phi2", 0, N)], [c("phi2", 0, N)], N)
        prog.copy(c("lam"), c("lam2"), N * n)
        prog.copy(c("gam"), c("gam2"), N * n)
        prog.copy(c("phi"), c("phi2"), N * N)
    prog.copy(R.P(dst[0]), c("phi"), N * N)
    prog.call("subN", [c("gam", 0, N), c("lam", 0, N)], [R.P(dst[1], 0, N)], n)
    prog.copy(R.P(dst[2]), c("lam"), N * n)


def _prefilter_program(fn, prog: Program, R: _Refs) -> None:
    """The packed prefilter of the model ``th0`` at the sample time ``h``
    from the auxiliary state ``zc`` (see :meth:`._efficient.IVFunctions.prefilter`)."""
    n, D, N = fn.n, fn.D, 2 * fn.n
    c = lambda name, off=0, stride=0: Ref("p_" + name, off, stride)  # noqa: E731
    prog.call("model", [Ref("th0"), Ref("h")],
              [c("A"), c("Bf"), R.P("A21"), R.P("A22"), R.P("Minv"), c("rho"), c("rho", 1),
               c("mcond")])  # fmt: skip
    _foh_program(prog, R, fn, "tau", "s_h", 0, ("dPhi_h", "L0_h", "L1_h"))
    _foh_program(prog, R, fn, "tauH", "s_H", 1, ("dPhi", "L0", "L1"))
    # Psi = the mean of Phi_h^i, i < D: the block average of the free response
    prog.zero(c("psi"), N * N)
    prog.zero(c("pk"), N * N)
    prog.call("one", [], [c("pk", 0, N + 1)], N)
    pk, pk2 = "pk", "pk2"
    for i in range(D):
        prog.call("ps", [c("psi", 0, N), c(pk, 0, N)], [c("psi", 0, N)], N)
        if i < D - 1:
            prog.call("mvr", [c(pk), R.P("dPhi_h", 0, N), c(pk, 0, N)], [c(pk2, 0, N)], N)
            pk, pk2 = pk2, pk
    # the state at the window's last sample is Phi_h^W z; after the last complete
    # block F = Phi^(J-1), and W = J D (D > 1: the window's last sample starts a
    # block) or W = J - 1 (D = 1): E = Psi^-1 Phi carries a fitted Psi z there
    if D > 1:
        prog.copy(c("pk2"), R.P("dPhi"), N * N)  # Phi = I + dPhi
        prog.call("inc", [c("pk2", 0, N + 1)], [c("pk2", 0, N + 1)], N)
        _psi_solve(prog, fn, c, c("pk2"), R.P("E"))
    else:
        prog.zero(R.P("E"), N * N)
        prog.call("one", [], [R.P("E", 0, N + 1)], N)
    prog.call("mv", [c("psi"), Ref("zc")], [R.P("zbar")])
    if fn.cov:
        if D > 1:
            prog.zero(c("pk"), N * N)
            prog.call("one", [], [c("pk", 0, N + 1)], N)
            _psi_solve(prog, fn, c, c("pk"), R.P("Psinv"))
        else:
            prog.zero(R.P("Psinv"), N * N)
            prog.call("one", [], [R.P("Psinv", 0, N + 1)], N)
        prog.copy(R.P("wts"), Ref("wts"), n)


def _psi_solve(prog, fn, c, rhs: Ref, dst: Ref) -> None:
    """``dst = Psi^-1 rhs`` (2n x 2n) by Gram-Schmidt on ``[Psi, rhs]``."""
    N = 2 * fn.n
    prog.copy(c("Ms"), c("psi"), N * N)
    prog.copy(c("Ms", N * N), rhs, N * N)
    _gram_schmidt(prog, c("Ms"), c("RM"), N, 2 * N, "N")
    _back_substitute(prog, c("RM"), N, N, dst, "N")
