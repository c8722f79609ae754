"""Loop forms of the estimator kernels for large models (used by :mod:`.codegen`).

The straight-line kernels of :attr:`Regressors.kernels` grow with the model:
at 96 carriages they are hundreds of kilobytes of code, streamed from L2 every
sample.  For a model with a periodic structure (the chain) the same
arithmetic can run as a loop over a few small CasADi-generated kernels with
index tables computed here, in Python:

* :func:`chain_block` -- the per-chain kernel ``advance_chain`` applied to
  ``B`` consecutive chains at once (one call per ``B`` chains, not one per
  chain);
* :class:`RowAccumulate` -- the normal-equation update ``accumulate`` as a
  loop over the rows of ``P``: kernels of a few consecutive rows that add
  their terms (from ``reg.regressor``) to the partial sums of the rows
  before, in the order CasADi's ``mtimes`` adds them, and finish
  ``A + scale * sum`` for the entries no later row touches, the scale
  factor read from the accumulate kernel's own expression graph;
* :class:`BlockSolve` -- the solve: the operations of the straight-line
  ``solve`` kernel (CasADi's ``casadi_ldl`` / ``casadi_ldl_solve`` on its
  AMD ordering, the pivot figure and residual of ``solve_expression`` (identification._normal)) traced a
  block of pivots at a time; blocks with the same trace share one kernel.

:class:`_Loop` writes the C of such loops: the kernels take contiguous runs
of the estimator's arrays as pointers, other entries through small buffers.

Every loop form is checked here against the straight-line kernel on random
inputs and used only when it gives the same numbers **bit for bit** (the
operations are the same, only their grouping into functions changes); if
not, :mod:`.codegen` keeps the straight-line kernel.  Nothing here copies the
model's mathematics: the kernels are the Regressors' Functions and
expressions evaluated on local symbols; :class:`BlockSolve` replays the
order of CasADi's LDL routines and of ``solve_expression`` (identification._normal) and is checked against
the kernel they produce.
"""

from __future__ import annotations

import re

import casadi as ca
import numpy as np

from ._layout import ARGS, RESULTS
from ._layout import integrand as _integrand
from ._render import render

__all__ = [
    "chain_block",
    "CarriageAccumulate",
    "CarriageAdvance",
    "LevelRebuild",
    "RowAccumulate",
    "RowsLoop",
    "SCALAR_ARGS",
]

#: C expression of the wrapper's scalar kernel arguments, by input name (from _layout)
SCALAR_ARGS = {n: ARGS[n] for n in ("h", "T", "s")}

_PER_CHAIN = ("z", "g", "keep")


def _per_chain(name: str) -> bool:
    return name in _PER_CHAIN or (name.startswith("f") and name[1:].isdigit())


def chain_block(advance_chain: ca.Function, B: int, name: str) -> ca.Function:
    """``advance_chain`` on ``B`` consecutive chains.

    Parameters
    ----------
    advance_chain : casadi.Function
        The per-chain kernel of :attr:`Regressors.kernels`.
    B : int
        Chains per call.
    name : str
        Name of the new Function (its C symbol).

    Returns
    -------
    casadi.Function
        Per-chain inputs and outputs stacked (contiguous in the estimator's
        arrays), scalar inputs (``h``, ...) shared.
    """
    ins, calls = [], [[] for _ in range(B)]
    for i, nm in enumerate(advance_chain.name_in()):
        k = advance_chain.nnz_in(i)
        if _per_chain(nm):
            sym = ca.SX.sym(nm, k * B)
            for b in range(B):
                calls[b].append(sym[b * k : (b + 1) * k])
        else:
            sym = ca.SX.sym(nm, advance_chain.sparsity_in(i))
            for b in range(B):
                calls[b].append(sym)
        ins.append(sym)
    outs = [advance_chain.call(c) for c in calls]
    res = [ca.vertcat(*[o[j] for o in outs]) for j in range(advance_chain.n_out())]
    return ca.Function(name, ins, res, advance_chain.name_in(), advance_chain.name_out())


def _deps(expr, sym):
    return [i for i, d in enumerate(ca.which_depends(expr, sym, 1, False)) if d]


class RowAccumulate:
    """``accumulate`` as a loop over the rows of ``P`` (see the module doc).

    Every output nonzero of the accumulate kernel must read
    ``normal + f1 * (f2 * (... * S))`` with factors independent of the data
    (``h`` today, ``h w(s, h, T)`` or so tomorrow) -- read from the kernel's
    expression graph -- and ``S`` the sum over the rows of ``P`` of their
    terms (``P_ij P_ik``, ``P_ij Q_i``, ``Q_i^2``, from ``reg.regressor``).
    Each row kernel adds its terms to the partial sums of the rows before
    it and finishes the entries no later row touches; ``rows_per_call``
    consecutive rows of one class are composed into one kernel.

    ``ok`` False: not applicable, keep the straight-line kernel (``why``
    says why).  ``runs``: ``(class, first_row, calls)`` in row order;
    ``classes``: per class the kernel ``fn`` and per call its index tables
    ``tin``/``tout`` (arrays z, x, u, G, A, b, c / G, A_next, b_next,
    c_next; G holds partial sums carried to later rows).

    Parameters
    ----------
    reg : Regressors
        The regressors (``regressor``, the ``accumulate`` kernel).
    prefix : str
        Prefix of the C symbols.
    max_runs : int
        Most runs of identical rows accepted (else: no periodic structure).
    check : int
        Random inputs the loop is checked on, bit for bit.
    rows_per_call : int
        Consecutive rows of one class composed into one kernel.
    """

    def __init__(
        self, reg, prefix: str = "msd", max_runs: int = 8, check: int = 3, rows_per_call: int = 1
    ):
        self.ok, self.why = False, ""
        self.reg, self.prefix = reg, prefix
        acc = reg.kernels["accumulate"]
        names = acc.name_in()
        need = {"z", "A", "b", "c", "x", "u"}
        if not need <= set(names) or acc.name_out()[:3] != ["A_next", "b_next", "c_next"]:
            self.why = "accumulate kernel has unexpected inputs/outputs"
            return
        self.scalars = [n for n in names if n not in need]
        if any(n not in SCALAR_ARGS for n in self.scalars) or not {"s", "h", "T"} <= set(names):
            self.why = f"unexpected scalar inputs {self.scalars}"
            return
        sym = {n: ca.SX.sym(n, acc.sparsity_in(i)) for i, n in enumerate(names)}
        out = acc.call([sym[n] for n in names])
        data = ca.vertcat(sym["z"], sym["x"], sym["u"], sym["A"], sym["b"], sym["c"])
        # -- the final "normal + scale * sum" of every output nonzero --------
        Gs, fin = [], []
        for o, nrm in zip(out[:3], ("A", "b", "c")):
            g = ca.SX.sym("G" + nrm, o.nnz())
            f_o = []
            for k in range(o.nnz()):
                r = self._peel(o.nz[k], sym[nrm].nz[k], data, g[k])
                if r is None:
                    self.why = f"{nrm}_next[{k}] is not {nrm} + scale * sum"
                    return
                f_o.append(r[0])
            Gs.append(g)
            fin.append(f_o)
        self.n_terms = [g.nnz() for g in Gs]
        scal = [sym[n] for n in self.scalars]
        # -- the row terms, from the regressor ----------------------------------
        s, h = sym["s"], sym["h"]
        P, Q = reg.regressor((s + 1) * h, sym["z"], sym["x"], sym["u"], sym["T"])
        base = [0, self.n_terms[0], self.n_terms[0] + self.n_terms[1]]
        spA = reg.A_sparsity
        self._terms = []
        for i in range(P.shape[0]):
            Pi, Qi = P[i, :], Q[i]
            TA = ca.triu(ca.mtimes(Pi.T, Pi))
            Tb = ca.mtimes(Pi.T, Qi)
            terms, tab = [], []
            for (r_, c_), v in zip(zip(*TA.sparsity().get_triplet()), TA.nonzeros()):
                nz = spA.get_nz(r_, c_)
                if nz < 0:
                    self.why = "row term outside the sparsity of A"
                    return
                terms.append(v)
                tab.append(base[0] + nz)
            for r_, v in zip(Tb.sparsity().get_triplet()[0], Tb.nonzeros()):
                terms.append(v)
                tab.append(base[1] + r_)
            terms.append(ca.sumsqr(Qi))
            tab.append(base[2])
            self._terms.append((terms, tab))
        self.acc = acc
        self.sym_names = names
        self._build_rows(sym, fin, Gs, scal, prefix, max_runs)
        if self.why:
            return
        if rows_per_call > 1:
            self._block_rows(int(rows_per_call), prefix, max_runs)
            if self.why:
                return
        self.ok = self._check(check)
        if not self.ok:
            self.why = "the row loop does not reproduce accumulate bit for bit"

    @staticmethod
    def _peel(node, a_nz, data, g):
        """``node = a + f1 * (f2 * (... * S))`` with f's independent of the
        data: returns ``(a + f1 * (f2 * (... * g)), S)`` or None."""
        if node.op() != ca.OP_ADD:
            return None
        if ca.is_equal(node.dep(0), a_nz):
            rest = node.dep(1)
        elif ca.is_equal(node.dep(1), a_nz):
            rest = node.dep(0)
        else:
            return None
        factors = []
        while rest.op() == ca.OP_MUL:
            d0, d1 = rest.dep(0), rest.dep(1)
            if not ca.depends_on(d0, data):
                factors.append(d0)
                rest = d1
            elif not ca.depends_on(d1, data):
                factors.append(d1)
                rest = d0
            else:
                break
        if not factors:
            return None
        expr = g
        for f in reversed(factors):
            expr = f * expr
        return a_nz + expr, rest

    def _build_rows(self, sym, fin, Gs, scal, prefix, max_runs):
        nA, nb = self.n_terms[0], self.n_terms[1]

        def where(e):
            return ("A", e) if e < nA else (("b", e - nA) if e < nA + nb else ("c", 0))

        contrib = {}
        for i, (_, tab) in enumerate(self._terms):
            for e in tab:
                contrib.setdefault(e, []).append(i)
        self.classes, key_of, self.runs = [], {}, []
        for i, (terms, tab) in enumerate(self._terms):
            ins = {n: [] for n in ("Gin", "A", "b", "c")}
            in_sym = {n: [] for n in ins}
            outs = {n: [] for n in ("G", "A_next", "b_next", "c_next")}
            for t, e in zip(terms, tab):
                first, last = contrib[e][0] == i, contrib[e][-1] == i
                if first:
                    v = t
                else:
                    g = ca.SX.sym("g")
                    ins["Gin"].append(e)
                    in_sym["Gin"].append(g)
                    v = g + t
                if last:
                    nrm, k = where(e)
                    a = ca.SX.sym("a")
                    ins[nrm].append(k)
                    in_sym[nrm].append(a)
                    o = ("A", "b", "c").index(nrm)
                    f = ca.substitute(
                        fin[o][k], ca.vertcat(sym[nrm].nz[k], Gs[o][k]), ca.vertcat(a, v)
                    )
                    outs[nrm + "_next"].append((k, f))
                else:
                    outs["G"].append((e, v))
            texpr = ca.vertcat(*[f for n in outs for _, f in outs[n]])
            loc = {n: _deps(texpr, sym[n]) for n in ("z", "x", "u")}
            lsym = {n: ca.SX.sym(n, len(loc[n])) for n in loc}
            full = {}
            for n in loc:
                vv = ca.SX.zeros(sym[n].shape)
                for j, gi in enumerate(loc[n]):
                    vv[gi] = lsym[n][j]
                full[n] = vv
            res = [
                ca.substitute(
                    ca.vertcat(*[f for _, f in outs[n]]),
                    ca.vertcat(sym["z"], sym["x"], sym["u"]),
                    ca.vertcat(full["z"], full["x"], full["u"]),
                )
                for n in outs
            ]
            in_names = ["z", "x", "u", *ins]
            fn = ca.Function(
                "row",
                [lsym["z"], lsym["x"], lsym["u"], *[ca.vertcat(*in_sym[n]) for n in ins], *scal],
                res,
                [*in_names, *self.scalars],
                list(outs),
            )
            key = fn.serialize()
            if key not in key_of:
                key_of[key] = len(self.classes)
                self.classes.append(
                    dict(
                        fn=ca.Function(
                            f"{prefix}_kernel_acc_row{len(self.classes)}",
                            fn.sx_in(),
                            fn.call(fn.sx_in()),
                            fn.name_in(),
                            fn.name_out(),
                        ),
                        tin=[],
                        tout=[],
                    )
                )
            c = key_of[key]
            C = self.classes[c]
            C["tin"].append([loc["z"], loc["x"], loc["u"], *[ins[n] for n in ins]])
            C["tout"].append([[e for e, _ in outs[n]] for n in outs])
            if self.runs and self.runs[-1][0] == c:
                self.runs[-1][2] += 1
            else:
                self.runs.append([c, i, 1])
        if len(self.runs) > max_runs:
            self.why = f"{len(self.runs)} runs of row classes (> {max_runs}): no periodic structure"
            return
        self.run_start = []
        seen = [0] * len(self.classes)
        for c, _, count in self.runs:
            self.run_start.append(seen[c])
            seen[c] += count
        self.n_g = sum(self.n_terms)

    _ARR = {
        "z": "z",
        "x": "x",
        "u": "u",
        "Gin": "G",
        "A": "A",
        "b": "b",
        "c": "c",
        "G": "G",
        "A_next": "A_next",
        "b_next": "b_next",
        "c_next": "c_next",
    }

    def _block_rows(self, R, prefix, max_runs):
        """Calls of ``R`` consecutive rows of one class composed into one
        kernel (the same row kernels, partial sums passed inside)."""
        classes, key_of, runs = [], {}, []
        for (c, first, count), start in zip(self.runs, self.run_start):
            C = self.classes[c]
            fn = C["fn"]
            nd = len(C["tin"][0])
            for b0 in range(0, count, R):
                rows = range(start + b0, start + min(b0 + R, count))
                ctx = _Ctx(tuple(set(self._ARR.values())))
                scal = [ca.SX.sym(n) for n in fn.name_in()[nd:]]
                for r in rows:
                    args = [
                        ca.vertcat(*[ctx.get(self._ARR[n], i) for i in idx])
                        if len(idx)
                        else ca.SX(fn.sparsity_in(j))
                        for j, (n, idx) in enumerate(zip(fn.name_in()[:nd], C["tin"][r]))
                    ]
                    res = fn.call([*args, *scal])
                    for n, idx, v in zip(fn.name_out(), C["tout"][r], res):
                        for k, i in enumerate(idx):
                            ctx.set(self._ARR[n], i, v[k])
                arr_in = [a for a in ("z", "x", "u", "G", "A", "b", "c") if ctx.ins.get(a)]
                outs = {}
                for (a, i), v in ctx.outs.items():
                    outs.setdefault(a, []).append((i, v))
                arr_out = [a for a in ("G", "A_next", "b_next", "c_next") if a in outs]
                ins, tin = [], []
                for a in arr_in:
                    order = sorted(range(len(ctx.ins[a])), key=lambda t: ctx.ins[a][t])
                    ins.append(ca.vertcat(*[ctx.syms[a][t] for t in order]))
                    tin.append([ctx.ins[a][t] for t in order])
                for a in outs:
                    outs[a].sort(key=lambda iv: iv[0])
                f = ca.Function(
                    "blk",
                    [*ins, *scal],
                    [ca.vertcat(*[v for _, v in outs[a]]) for a in arr_out],
                    [*arr_in, *fn.name_in()[nd:]],
                    [a if a != "G" else "G_out" for a in arr_out],
                )
                key = f.serialize()
                if key not in key_of:
                    key_of[key] = len(classes)
                    classes.append(dict(fn=f, tin=[], tout=[]))
                k = key_of[key]
                classes[k]["tin"].append(tin)
                classes[k]["tout"].append([[i for i, _ in outs[a]] for a in arr_out])
                if runs and runs[-1][0] == k:
                    runs[-1][2] += 1
                else:
                    runs.append([k, first + b0, 1])
        if len(runs) > max_runs:
            self.why = f"{len(runs)} runs of row blocks (> {max_runs})"
            return
        for k, C in enumerate(classes):
            C["fn"] = ca.Function(
                f"{prefix}_kernel_acc_row{k}",
                C["fn"].sx_in(),
                C["fn"].call(C["fn"].sx_in()),
                C["fn"].name_in(),
                C["fn"].name_out(),
            )
        self.classes, self.runs = classes, runs
        self.run_start = []
        seen = [0] * len(classes)
        for c, _, count in runs:
            self.run_start.append(seen[c])
            seen[c] += count

    def _emulate(self, vals):
        """The loop, evaluated by CasADi and numpy in the C's order."""
        G = np.zeros(self.n_g)
        V = {
            "z": vals["z"],
            "x": vals["x"],
            "u": vals["u"],
            "Gin": G,
            "G": G,
            "A": vals["A"],
            "b": vals["b"],
            "c": vals["c"],
        }
        out = {
            "G": G,
            "G_out": G,
            "A_next": np.zeros(self.n_terms[0]),
            "b_next": np.zeros(self.n_terms[1]),
            "c_next": np.zeros(1),
        }
        scal = [vals[n] for n in self.scalars]
        for (c, _first, count), start in zip(self.runs, self.run_start):
            C = self.classes[c]
            fn = C["fn"]
            nd = len(C["tin"][0])
            for r in range(start, start + count):
                args = [
                    V[n][idx] if len(idx) else np.zeros(0)
                    for n, idx in zip(fn.name_in()[:nd], C["tin"][r])
                ]
                res = fn.call([*args, *scal])
                for n, idx, v in zip(fn.name_out(), C["tout"][r], res):
                    out[n][idx] = np.array(v).ravel()
        return [out["A_next"], out["b_next"], out["c_next"]]

    def _check(self, trials):
        rng = np.random.default_rng(12345)
        acc = self.acc
        for _trial in range(trials):
            vals = {}
            for i, n in enumerate(self.sym_names):
                k = acc.nnz_in(i)
                if n in ("s",):
                    vals[n] = np.array([float(rng.integers(3, 5000))])
                elif n == "h":
                    vals[n] = np.array([rng.uniform(1e-5, 1e-3)])
                elif n == "T":
                    vals[n] = np.array([rng.uniform(0.1, 2.0)])
                else:
                    vals[n] = rng.standard_normal(k) * 10.0 ** rng.uniform(-3, 3, k)
            ref = acc.call([vals[n] for n in self.sym_names])
            got = self._emulate(vals)
            for r, g in zip(ref[:3], got):
                if not np.array_equal(np.array(r).ravel(), g):
                    return False
        return True

    # ------------------------------------------------------------ C output
    def functions(self) -> dict:
        """The kernels the row loop calls.

        Returns
        -------
        dict
            name -> CasADi Function (C: ``<prefix>_kernel_<name>``).
        """
        return {f"acc_row{c}": lp.fn for c, lp in enumerate(self._loops())}

    def _loops(self):
        if not hasattr(self, "_loop_cache"):
            where = {**SCALAR_ARGS, "s": "sp"}
            L = []
            for c, C in enumerate(self.classes):
                fn = C["fn"]
                nd = len(C["tin"][0])
                ins = [(n, [t[j] for t in C["tin"]]) for j, n in enumerate(fn.name_in()[:nd])]
                ins += [(None, where[n]) for n in fn.name_in()[nd:]]
                outs = [(n, [t[j] for t in C["tout"]]) for j, n in enumerate(fn.name_out())]
                L.append(_Loop(fn, f"{self.prefix}_kernel_acc_row{c}", ins, outs))
            self._loop_cache = L
        return self._loop_cache

    def c_code(self, p: str) -> str:
        """C of ``static void <p>_accumulate(e, z, y, u, s, nb)``: the row loop.

        It updates the normal equations from bank ``e->bank`` into bank
        ``nb``.

        Parameters
        ----------
        p : str
            Prefix of the C symbols.

        Returns
        -------
        str
            The index tables and the function, C99.
        """
        # z, y, u, s: the parameters of <p>_accumulate; a pointer's address
        # expression in parentheses, as the loops index and offset it
        src = {
            "z": "z",
            "x": "y",
            "u": "u",
            "Gin": "G",
            "G": "G",
            "G_out": "G",
            **{n: _pointer(ARGS[n]) for n in ("A", "b", "c")},
            **{n: _pointer(RESULTS[n]) for n in ("A_next", "b_next", "c_next")},
        }
        bufs, tables, body = {}, [], []
        loops = self._loops()
        for (c, first, count), start in zip(self.runs, self.run_start):
            body.append(f"    /* rows {first}..{first + count - 1} of P */")
            body += loops[c].c_run(
                p, f"{p}_kernel_acc_row{c}", src, start, count, bufs, tables, f"acc{c}_{start}"
            )
        return render(
            "acc_loop.c.in",
            dict(
                p=p,
                tables="".join(tables),
                buffers=_buffers(p, bufs),
                body="\n".join(body),
                n_g=self.n_g,
                n_arg=max(lp.n_arg for lp in loops),
                n_res=max(lp.n_res for lp in loops),
            ),
        )


def _pointer(expr: str) -> str:
    """``expr`` as the base of ``base + offset`` or ``base[i]``."""
    return f"({expr})" if expr.startswith("&") else expr


def _buffers(p: str, bufs: dict) -> str:
    """Declarations of the local buffers ``{name: width}`` of a loop form."""
    return "".join(f"    {p}_real {b}[{w}];\n" for b, w in sorted(bufs.items()))


_WRAPPER_ARGS = {n: ARGS[n] for n in ("x", "u", *SCALAR_ARGS)}


def chain_loop_c(
    integrand: ca.Function,
    advance_chain: ca.Function,
    B: int,
    n_chains: int,
    levels: int,
    p: str,
    P: str,
) -> tuple[str, dict]:
    """C of the chain update as a loop over :func:`chain_block` kernels of
    ``B`` chains (and one of the remainder), and those kernels by name."""
    if advance_chain.name_out() != ["z_next", "f_next"]:
        # a bug of the package: the Regressors' kernels changed under this code
        raise RuntimeError(f"advance_chain outputs {advance_chain.name_out()}")
    B = max(1, min(B, n_chains))
    kernels = {"advance_block": chain_block(advance_chain, B, f"{p}_kernel_advance_block")}
    rem = n_chains % B
    if rem:
        kernels["advance_rem"] = chain_block(advance_chain, rem, f"{p}_kernel_advance_rem")
    # the integrand kernel gives every chain's level-1 input g (and, with the
    # exponential modulation, its flush factor keep); the block kernels read
    # both with stride 1
    per_chain = integrand.name_out()
    if per_chain not in (["g"], ["g", "keep"]):
        raise RuntimeError(f"integrand outputs {per_chain}")  # a bug, as above
    integrand_args = [
        f"        arg[{j}] = {_WRAPPER_ARGS[nm]};" for j, nm in enumerate(integrand.name_in())
    ]
    integrand_args += [f"        res[{j}] = {nm};" for j, nm in enumerate(per_chain)]
    advance_args, step = [], {}
    for j, nm in enumerate(advance_chain.name_in()):
        if nm == "z":
            src, step[j] = ARGS["z"], levels
        elif nm in per_chain:
            src, step[j] = nm, 1
        elif _per_chain(nm):
            src, step[j] = _integrand(p, int(nm[1:])), levels
        else:
            src = _WRAPPER_ARGS[nm]
        advance_args.append(f"        arg[{j}] = {src};")
    text = render(
        "chain_loop.c.in",
        dict(
            p=p,
            P=P,
            B=B,
            declarations="\n".join(f"        {p}_real {nm}[{P}_N_CHAINS];" for nm in per_chain),
            integrand_args="\n".join(integrand_args),
            advance_args="\n".join(advance_args),
            strides="\n".join(f"            arg[{j}] += {B * s};" for j, s in step.items()),
            block_stride=B * levels,
            z_next=f"e->z[{P}_Z_BANKS - 1 - e->zbank]",  # in place when checked
            f_next=RESULTS["f_next"],
        ),
        dict(remainder=rem),
    )
    return text, kernels


# ---------------------------------------------------------------- the solve


class _Ctx:
    """Values of the solve's arrays while one block is traced: reads of
    values written outside the block become inputs (fresh symbols, gathered
    by the C through tables), writes become outputs (scattered)."""

    def __init__(self, arrays, formula=None, numeric=None):
        self.arrays = arrays
        self.formula = formula
        self.numeric = numeric  # global values (straight-line/numeric trace)
        self.ins = {a: [] for a in arrays}
        self.syms = {a: [] for a in arrays}
        self.local = {}
        self.outs = {}  # (arr, i) -> value, in order of first write
        self._fa = {}

    def get(self, arr, i):
        if (arr, i) in self.local:
            return self.local[(arr, i)]
        if self.numeric is not None:
            return self.numeric[arr][i]
        s = ca.SX.sym(f"{arr}_{len(self.ins[arr])}")
        self.ins[arr].append(i)
        self.syms[arr].append(s)
        self.local[(arr, i)] = s
        return s

    def set(self, arr, i, v):
        self.local[(arr, i)] = v
        self.outs[(arr, i)] = v
        if self.numeric is not None:
            self.numeric[arr][i] = v

    def a_full(self, q):
        """Nonzero q of the full symmetric A (from the triu nonzeros)."""
        if q not in self._fa:
            src, f = self.formula[q]
            self._fa[q] = f(self.get("A", src))
        return self._fa[q]


class BlockSolve:
    """The ``solve`` kernel as loops over small block kernels.

    ``solve`` is the LDL^T on CasADi's ordering, ``ldl_solve``, the pivot
    figure and the residual of
    :func:`~msd_casadi.identification._normal.solve_expression`.

    The operations are those of CasADi's ``casadi_ldl`` / ``casadi_ldl_solve``
    on the same ordering and of ``solve_expression`` (identification._normal), traced block by block of
    ``q`` consecutive pivots; blocks with the same traced kernel share one
    generated kernel, called in a loop with index tables.  The trace is
    checked against ``reg.kernels["solve"]`` bit for bit on random inputs at
    generation; if it differs (e.g. ``solve_expression`` changed), ``ok`` is
    False and the straight-line kernel is kept.

    Parameters
    ----------
    reg : Regressors
        The regressors (``A_sparsity``, the ``solve`` kernel).
    prefix : str
        Prefix of the C symbols.
    max_runs : int
        Most runs of identical blocks accepted (else: no periodic structure).
    periods : iterable of int
        Block sizes tried for the structure's period.
    check : int
        Random systems the trace is checked on.
    target : int
        Pivots per block aimed at (a multiple of the period).
    """

    ARRAYS = ("A", "b", "LT", "D", "W", "ST")

    def __init__(self, reg, prefix="msd", max_runs=8, periods=range(1, 9), check=4, target=18):
        self.ok, self.why = False, ""
        self.reg, self.prefix = reg, prefix
        sp = reg.A_sparsity
        p = sp.size1()
        self.p = p
        x = ca.SX.sym("A", sp.nnz())
        Au = ca.SX(sp, x)
        A = Au + Au.T - ca.diag(ca.diag(Au))
        D, LT, perm = ca.ldl(A, True)
        self.perm = [int(v) for v in perm]
        self.lt_colind = list(LT.sparsity().colind())
        self.lt_row = list(LT.sparsity().row())
        self.n_lt = LT.nnz()
        spA = A.sparsity()
        self.a_colind, self.a_row = list(spA.colind()), list(spA.row())
        self.formula = []
        a1 = ca.SX.sym("a")
        for q in range(A.nnz()):
            dep = _deps(A.nz[q], x)
            if len(dep) != 1:
                self.why = "full A entry not a function of one triu nonzero"
                return
            self.formula.append(
                (dep[0], ca.Function("fa", [a1], [ca.substitute(A.nz[q], x[dep[0]], a1)]))
            )
        best = None
        for q in periods:
            blocks = self._blocks(q)
            if blocks is None:
                continue
            trace = self._trace_blocks(blocks)
            n_runs = max(len(trace["F"]["runs"]), len(trace["B"]["runs"]))
            if best is None or n_runs < best[0]:
                best = (n_runs, q, blocks, trace)
            if n_runs <= 3:
                break
        if best is None or best[0] > max_runs:
            self.why = "no periodic block structure"
            return
        # blocks of a multiple of the period near ``target`` pivots: fewer
        # calls (measured on the host, 96 carriages: 6 -> 18 pivots, -7 %)
        q0 = best[1]
        q = q0 * max(1, round(target / q0))
        blocks = self._blocks(q) if q != q0 else None
        if blocks is not None:
            trace = self._trace_blocks(blocks)
            n_runs = max(len(trace["F"]["runs"]), len(trace["B"]["runs"]))
            if n_runs <= best[0]:
                best = (n_runs, q, blocks, trace)
        _, self.q, self.blocks, self.trace = best
        self.tail = self._tail_kernel()
        self.ok = self._check(check)
        if not self.ok:
            self.why = "the block loops do not reproduce solve bit for bit"

    def _blocks(self, q):
        p = self.p
        if p < 2 * q:
            return None
        starts = list(range(0, (p // q) * q, q))
        blocks = [list(range(s, min(s + q, p))) for s in starts]
        blocks[-1] = list(range(starts[-1], p))  # the last block takes the remainder
        return blocks

    # -- the operations, per column (casadi_ldl, casadi_ldl_trs, solve_expression)
    def _forward_column(self, ctx, c, first):
        ci, row, perm = self.lt_colind, self.lt_row, self.perm
        pc = perm[c]
        # sparse copy of column p[c] of A into the column of L' and d
        col = {self.a_row[k]: k for k in range(self.a_colind[pc], self.a_colind[pc + 1])}
        lt = {}
        for k in range(ci[c], ci[c + 1]):
            r0 = perm[row[k]]
            lt[k] = ctx.a_full(col[r0]) if r0 in col else ca.SX(0)
        d = ctx.a_full(col[pc]) if pc in col else ca.SX(0)
        w = {}
        for k in range(ci[c], ci[c + 1]):
            r = row[k]
            for k2 in range(ci[r], ci[r + 1]):
                # casadi_ldl's w is zero off the pattern: SX folds x - l * 0 to x
                lt[k] = lt[k] - ctx.get("LT", k2) * w.get(row[k2], ca.SX(0))
            w[r] = lt[k]
            lt[k] = lt[k] / ctx.get("D", r)
            d = d - w[r] * lt[k]
        for k in range(ci[c], ci[c + 1]):
            ctx.set("LT", k, lt[k])
        ctx.set("D", c, d)
        # forward substitution (L), then division by d
        y = ctx.get("b", pc)
        for k in range(ci[c], ci[c + 1]):
            y = y - lt[k] * ctx.get("Y", row[k])
        ctx.set("Y", c, y)
        ctx.set("W", c, y / d)
        # pivot of the equilibrated matrix: running sum (the NaN guard) and minimum
        dA = ctx.a_full(col[pc]) if pc in col else ca.SX(0)
        rel = d / dA
        if first:
            ctx.set("ST", 0, rel)
            ctx.set("ST", 1, rel)
        else:
            ctx.set("ST", 0, ctx.get("ST", 0) + rel)
            mn = ctx.get("ST", 1)
            ctx.set("ST", 1, ca.fmin(rel, mn))

    def _backward_column(self, ctx, c):
        ci, row = self.lt_colind, self.lt_row
        wc = ctx.get("W", c)
        for k in range(ci[c + 1] - 1, ci[c] - 1, -1):
            ctx.set("W", row[k], ctx.get("W", row[k]) - ctx.get("LT", k) * wc)

    def _trace_blocks(self, blocks):
        out = {}
        for phase in ("F", "B"):
            seq = (
                list(enumerate(blocks)) if phase == "F" else list(reversed(list(enumerate(blocks))))
            )
            classes, key_of, runs = [], {}, []
            for j, cols in seq:
                ctx = _Ctx(self.ARRAYS + ("Y",), self.formula)
                if phase == "F":
                    for c in cols:
                        self._forward_column(ctx, c, c == 0)
                else:
                    for c in reversed(cols):
                        self._backward_column(ctx, c)
                arrs_in = [a for a in ctx.ins if ctx.ins[a]]
                outs = {}
                for (a, i), v in ctx.outs.items():
                    outs.setdefault(a, []).append((i, v))
                arrs_out = [a for a in ("LT", "D", "Y", "W", "ST") if a in outs]
                # inputs and outputs in index order (contiguous ranges: pointers)
                for a in arrs_in:
                    order = sorted(range(len(ctx.ins[a])), key=lambda t: ctx.ins[a][t])
                    ctx.ins[a] = [ctx.ins[a][t] for t in order]
                    ctx.syms[a] = [ctx.syms[a][t] for t in order]
                for a in outs:
                    outs[a].sort(key=lambda iv: iv[0])
                ins = [ca.vertcat(*ctx.syms[a]) for a in arrs_in]
                res = [ca.vertcat(*[v for _, v in outs[a]]) for a in arrs_out]
                fn = ca.Function("blk", ins, res, arrs_in, [a + "_next" for a in arrs_out])
                key = fn.serialize()
                if key not in key_of:
                    key_of[key] = len(classes)
                    classes.append(dict(fn=fn, ins=arrs_in, outs=arrs_out, tin=[], tout=[]))
                k = key_of[key]
                C = classes[k]
                C["tin"].append([ctx.ins[a] for a in arrs_in])
                C["tout"].append([[i for i, _ in outs[a]] for a in arrs_out])
                if runs and runs[-1][0] == k:
                    runs[-1][2] += 1
                else:
                    runs.append([k, j, 1, len(C["tin"]) - 1])
            out[phase] = dict(classes=classes, runs=runs)
        return out

    def _tail_kernel(self):
        """theta is W permuted back; residual and rcond from the running
        figures (as solve_expression: J = c - b.theta, rcond = the smallest pivot
        if it and the pivots' sum are positive)."""
        p = self.p
        b, th, c = ca.SX.sym("b", p), ca.SX.sym("theta", p), ca.SX.sym("c")
        st = ca.SX.sym("ST", 2)
        J = c - ca.dot(b, th)
        residual = ca.if_else(J > 0, J, 0) / c
        rcond = ca.if_else(st[1] > 0, ca.if_else(st[0] > 0, st[1], 0), 0)
        return J, residual, rcond, (b, th, c, st)

    # -- numeric emulation of the C loops, to check against the kernel -------
    def _emulate(self, Anz, bv, cv):
        V = {
            "A": list(Anz),
            "b": list(bv),
            "LT": [None] * self.n_lt,
            "D": [None] * self.p,
            "Y": [None] * self.p,
            "W": [None] * self.p,
            "ST": [None] * 2,
        }
        for phase in ("F", "B"):
            T = self.trace[phase]
            for k, _j, count, start in T["runs"]:
                C = T["classes"][k]
                for r in range(start, start + count):
                    args = [
                        np.array([V[a][i] for i in idx]) for a, idx in zip(C["ins"], C["tin"][r])
                    ]
                    res = C["fn"].call(args)
                    for a, idx, v in zip(C["outs"], C["tout"][r], res):
                        for i, x in zip(idx, np.array(v).ravel()):
                            V[a][i] = float(x)
        theta = np.zeros(self.p)
        for i, pi in enumerate(self.perm):
            theta[pi] = V["W"][i]
        J, residual, rcond, (b, th, c, st) = self._tail_kernel()
        f = ca.Function("tail", [b, th, c, st], [rcond, residual])
        rc, rs = f(bv, theta, cv, np.array(V["ST"]))
        return theta, float(rc), float(rs)

    def _check(self, trials):
        rng = np.random.default_rng(7)
        sp = self.reg.A_sparsity
        solve = self.reg.kernels["solve"]
        rows, cols = sp.get_triplet()
        for t in range(trials):
            # random SPD matrices on the pattern (and an indefinite one)
            Aful = np.zeros((self.p, self.p))
            vals = rng.standard_normal(len(rows)) * 10.0 ** rng.uniform(-3, 3, len(rows))
            for r_, c_, v in zip(rows, cols, vals):
                Aful[r_, c_] = Aful[c_, r_] = v
            if t < trials - 1:
                Aful += np.diag(np.abs(Aful).sum(1) * rng.uniform(1.0, 3.0, self.p))
            Anz = np.array([Aful[r_, c_] for r_, c_ in zip(rows, cols)])
            bv, cv = rng.standard_normal(self.p), float(rng.uniform(1, 10))
            th_ref, rc_ref, rs_ref = solve(Anz, bv, cv)
            th, rc, rs = self._emulate(Anz, bv, cv)
            if not (
                np.array_equal(np.array(th_ref).ravel(), th)
                and float(rc_ref) == rc
                and float(rs_ref) == rs
            ):
                return False
        return True

    # ------------------------------------------------------------ C output
    def _loops(self):
        if not hasattr(self, "_loop_cache"):
            L = {}
            for phase in ("F", "B"):
                for k, C in enumerate(self.trace[phase]["classes"]):
                    ins = [(a, [t[j] for t in C["tin"]]) for j, a in enumerate(C["ins"])]
                    outs = [(a, [t[j] for t in C["tout"]]) for j, a in enumerate(C["outs"])]
                    L[(phase, k)] = _Loop(
                        C["fn"], f"{self.prefix}_kernel_solve_{phase}{k}", ins, outs
                    )
            self._loop_cache = L
        return self._loop_cache

    def functions(self) -> dict:
        """The kernels the loops call.

        Returns
        -------
        dict
            name -> CasADi Function (C: ``<prefix>_kernel_<name>``): the block
            kernels and ``solve_tail``.
        """
        out = {f"solve_{ph}{k}": lp.fn for (ph, k), lp in self._loops().items()}
        J, residual, rcond, (b, th, c, st) = self._tail_kernel()
        out["solve_tail"] = ca.Function(
            f"{self.prefix}_kernel_solve_tail",
            [b, th, c, st],
            [rcond, residual],
            ["b", "theta", "c", "ST"],
            ["rcond", "residual"],
        )
        return out

    def c_code(self, p: str) -> str:
        """C of ``static void <p>_solve_blocks(A, b, c, theta, rcond, residual)``.

        Parameters
        ----------
        p : str
            Prefix of the C symbols.

        Returns
        -------
        str
            The index tables and the function, C99.
        """
        src = {a: a for a in ("A", "b", "LT", "D", "Y", "W", "ST")}
        bufs, tables, body = {}, [], []
        loops = self._loops()
        n_arg = max(lp.n_arg for lp in loops.values())
        n_res = max(lp.n_res for lp in loops.values())
        for phase in ("F", "B"):
            T = self.trace[phase]
            for k, _j0, count, start in T["runs"]:
                C = T["classes"][k]
                # arrays read and written at the same places go through buffers
                alias = {
                    a
                    for j, a in enumerate(C["ins"])
                    if a in C["outs"]
                    and any(
                        set(ti[j]) & set(to[C["outs"].index(a)])
                        for ti, to in zip(C["tin"], C["tout"])
                    )
                }
                what = "factor, forward substitution" if phase == "F" else "back substitution"
                body.append(f"    /* {what}: {count} block(s) of {self.q} pivots */")
                body += loops[(phase, k)].c_run(
                    p,
                    f"{p}_kernel_solve_{phase}{k}",
                    src,
                    start,
                    count,
                    bufs,
                    tables,
                    f"sv{phase}{k}_{start}",
                    alias,
                )
        tables.append(_c_table(f"{p}_sv_perm", [self.perm]))
        return render(
            "solve_loop.c.in",
            dict(
                p=p,
                tables="".join(tables),
                buffers=_buffers(p, bufs),
                body="\n".join(body),
                q=self.q,
                n_lt=self.n_lt,
                n_params=self.p,
                n_arg=max(n_arg, 4),
                n_res=max(n_res, 2),
            ),
        )


def _affine_slots(rows, max_width=64):
    """Per slot ``(i0, step)`` with index ``i0 + step * r`` in row r, or None."""
    if not rows or len(rows[0]) > max_width:
        return None
    out = []
    for t in range(len(rows[0])):
        col = [r[t] for r in rows]
        step = col[1] - col[0] if len(col) > 1 else 0
        if any(v != col[0] + step * i for i, v in enumerate(col)):
            return None
        out.append((col[0], step))
    return out


def _affine(i0, step, start):
    return f"{i0} + {step} * (r - {start})" if step else f"{i0}"


def _c_table(name, rows):
    body = ",\n    ".join("{" + ", ".join(map(str, r)) + "}" for r in rows)
    return f"static const int {name}[{len(rows)}][{len(rows[0])}] = {{\n    {body}\n}};\n"


# ------------------------------------------- loops over kernels, in C

MIN_RUN = 4  #: shortest contiguous run passed to a loop kernel as a pointer


def _segments(rows, min_run=None):
    """Slot positions split into runs that are contiguous in every row
    (``min_run`` or more entries: passed as a pointer) and the groups of
    shorter runs between them (moved through a buffer):
    ``[(t0, length, contiguous), ...]``."""
    min_run = MIN_RUN if min_run is None else min_run
    n = len(rows[0]) if rows else 0
    runs, t0 = [], 0
    for t in range(1, n + 1):
        if t == n or any(r[t] != r[t - 1] + 1 for r in rows):
            runs.append((t0, t - t0))
            t0 = t
    segs = []
    for t0, ln in runs:
        if ln >= min_run:
            segs.append((t0, ln, True))
        elif segs and not segs[-1][2]:
            segs[-1] = (segs[-1][0], segs[-1][1] + ln, False)
        else:
            segs.append((t0, ln, False))
    return segs


class _Loop:
    """One class of loop kernels and its C: every array input and output is
    split into runs contiguous in every call, so that a run whose start is
    affine in the loop index is passed as a pointer into the array (no copy);
    other runs go through a local buffer (affine unrolled moves or tables).

    ``ins``/``outs``: lists of ``(array, rows)`` (rows: per call, the array
    indices of the Function's input/output entries, in order) -- or
    ``(None, c_expr)`` for a scalar input passed by pointer."""

    def __init__(self, fn: ca.Function, name: str, ins, outs):
        self.ins, self.outs = ins, outs
        self.seg_in = [(_segments(r) if a is not None else None) for a, r in ins]
        self.seg_out = [_segments(r) for a, r in outs]
        new_in, args, names_in = [], [], []
        for j, ((_a, _r), segs) in enumerate(zip(ins, self.seg_in)):
            if segs is None:
                s = ca.SX.sym(fn.name_in(j), fn.sparsity_in(j))
                new_in.append(s)
                names_in.append(fn.name_in(j))
                args.append(s)
                continue
            parts = []
            for t0, ln, _ in segs:
                s = ca.SX.sym(f"{fn.name_in(j)}_{t0}", ln)
                parts.append(s)
                new_in.append(s)
                names_in.append(f"{fn.name_in(j)}_{t0}")
            args.append(ca.vertcat(*parts) if parts else ca.SX(fn.sparsity_in(j)))
        res = fn.call(args)
        new_out, names_out = [], []
        for j, segs in enumerate(self.seg_out):
            for t0, ln, _ in segs:
                new_out.append(res[j][t0 : t0 + ln])
                names_out.append(f"{fn.name_out(j)}_{t0}")
        self.fn = ca.Function(name, new_in, new_out, names_in, names_out)
        self.n_arg, self.n_res = len(new_in), len(new_out)

    def c_run(self, p, kernel, src, start, count, bufs, tables, tag, alias=()):
        """C lines of the calls ``start .. start + count - 1`` of this class."""
        setup, pre, gather, scatter = [], [], [], []
        # an array read and written at the same place in one call goes
        # through buffers (kernel results must not alias its arguments)
        alias = set(alias)
        for a_in, r_in in self.ins:
            for a_out, r_out in self.outs:
                if (
                    a_in is not None
                    and src[a_in] == src[a_out]
                    and any(set(ri) & set(ro) for ri, ro in zip(r_in, r_out))
                ):
                    alias |= {a_in, a_out}

        def bind(vec, items, segments, load):
            """Pointers ``vec[k]`` (arg or res) of the call: into the arrays where
            the run is affine in r and free of aliasing, else through a buffer
            filled (load) or emptied after the call; returns those moves."""
            buf, tab = ("in", "i") if load else ("out", "o")
            moves, k = [], 0
            for (a, rows), segs in zip(items, segments):
                if segs is None:  # a fixed pointer (scalar inputs)
                    setup.append(f"    {vec}[{k}] = {rows};")
                    k += 1
                    continue
                rows = rows[start : start + count]
                for t0, ln, contiguous in segs:
                    aff = _affine_slots([[r[t0]] for r in rows]) if contiguous else None
                    if aff is not None and a not in alias:
                        pre.append(
                            f"        {vec}[{k}] = {src[a]} + "
                            f"{_affine(aff[0][0], aff[0][1], start)};"
                        )
                    else:
                        b = f"{buf}{k}"
                        bufs[b] = max(bufs.get(b, 0), ln)
                        setup.append(f"    {vec}[{k}] = {b};")
                        moves += _moves(
                            [r[t0 : t0 + ln] for r in rows],
                            f"{b}[{{t}}]",
                            f"{src[a]}[{{i}}]",
                            start,
                            p,
                            tables,
                            f"{tag}_{tab}{k}",
                            load,
                        )
                    k += 1
            return moves

        gather += bind("arg", self.ins, self.seg_in, True)
        scatter += bind("res", self.outs, self.seg_out, False)
        return (
            setup
            + [f"    for (r = {start}; r < {start + count}; ++r) {{"]
            + pre
            + gather
            + [f"        {kernel}(arg, res);"]
            + scatter
            + ["    }"]
        )


def _moves(rows, local, glob, start, p, tables, name, load):
    """Unrolled affine moves between a local buffer and an array, or a
    table-driven loop."""
    slots = _affine_slots(rows)
    if slots is not None:
        out = []
        for t, (i0, st) in enumerate(slots):
            lo, gl = local.format(t=t), glob.format(i=_affine(i0, st, start))
            out.append(f"        {lo} = {gl};" if load else f"        {gl} = {lo};")
        return out
    tables.append(_c_table(f"{p}_{name}", rows))
    lo, gl = local.format(t="k"), glob.format(i=f"{p}_{name}[r - {start}][k]")
    return [
        f"        for (k = 0; k < {len(rows[0])}; ++k) {{",
        f"            {lo} = {gl};" if load else f"            {gl} = {lo};",
        "        }",
    ]


# ------------------------------------------------ the chain update by carriage


class CarriageAdvance:
    """The chain update and the start-up step as kernels that loop over the carriages.

    ``advance`` and ``start``: :meth:`Regressors.carriage_functions` splits ``advance`` into what every
    chain shares at a sample (``advance_shared(s, h, T) -> co``: the
    modulation's input and flush factors) and the update of one carriage's
    chains (``advance_carriage``: one chain of every kind, the quadrature's
    coefficients computed in it), and ``start`` likewise
    (``start_carriage``).  The C keeps the interface of the unrolled
    ``<prefix>_kernel_advance`` and ``<prefix>_kernel_start`` (the same
    arguments, in place the same way): each calls the shared kernel once,
    into a small array on its stack, then runs CasADi's body of the
    carriage's kernel in a loop over the carriages, its element ``j`` of
    kind ``q`` read and written at ``(kinds[q] + strides[q] * i) * L + j % L``
    of the estimator's arrays (``L`` levels a chain), or, with the chains
    compacted, at the active level's place (:meth:`compact_index`).  One carriage's code instead
    of every carriage's: less flash for a few instructions per carriage.

    ``ok`` is False (``why`` says why) unless the split reproduces the
    kernels bit for bit on random inputs (checked here, in CasADi's
    evaluation of the same expressions) and the model has one chain of
    every kind per carriage.

    Parameters
    ----------
    reg : Regressors
        The regressors (``advance``, ``start``, ``carriage_functions``).
    check : int
        Random inputs the split is checked on.
    """

    def __init__(self, reg, check: int = 4):
        self.ok, self.why = False, ""
        self.reg = reg
        parts = reg.carriage_functions()
        if parts is None:
            self.why = "the chains are not one of every kind per carriage"
            return
        self.shared, self.kinds, self.strides = parts["shared"], parts["kinds"], parts["strides"]
        #: kernel name -> the Function of one carriage that replaces its C
        self.carriages = {"advance": parts["advance"]}
        if parts["start"] is not None:
            self.carriages["start"] = parts["start"]
        self.n, self.levels = reg.model.n, reg.levels
        #: compact_index() when the C's chains hold only active levels (set by codegen)
        self.compact = None
        #: the integrand at the last sample recomputed from the chains (enable_implicit)
        self.implicit = False
        self.newest = reg.carriage_newest(self.kinds)
        self.ok = all(self._check(k, check) for k in self.carriages)
        if not self.ok:
            self.why = "the carriage loop does not reproduce advance bit for bit"

    @property
    def carriage(self) -> ca.Function:
        """The carriage's kernel of ``advance``."""
        return self.carriages["advance"]

    def functions(self) -> dict:
        """The carriages' kernels by name (C replaced by :meth:`rewrite`).

        Returns
        -------
        dict
            ``<kernel>_carriage`` -> casadi.Function of one carriage.
        """
        out = {f"{k}_carriage": fn for k, fn in self.carriages.items()}
        if self.implicit:
            out["advance_newest"] = self.newest
        return out

    def enable_implicit(self, check: int = 6) -> bool:
        """Keep of the integrand at the last sample only each chain's level 1.

        Its other levels are recomputed in the loop from the chains
        (:meth:`Regressors.carriage_newest`): each carriage's first reads its
        chains and the level-1 integrands (an array of one value per chain,
        in the order the chains are stored), then the carriage's body runs
        on those values, stores its new level-1 integrands over the old and
        writes the recomputed integrand where the oldest one it read was
        (``res[2]``: the history keeps ``N_HIST - 1`` whole samples).  The
        start-up steps store their level-1 inputs the same way, the last
        sample's copied to ``res[2]`` first.  Used (True) only with the
        chains compacted, a start-up and three samples kept (the
        fourth-order rule), when the recomputed values equal what
        ``advance`` and ``rebuild_chain`` store, on random inputs
        (:meth:`_check_newest`).

        Parameters
        ----------
        check : int
            Random inputs the recomputation is checked on.

        Returns
        -------
        bool
            Whether the loop now recomputes the integrand (``implicit``).
        """
        reg = self.reg
        if self.compact is None or reg.depth != 3 or "start" not in self.carriages:
            return False
        firsts = sorted(self.compact[c * self.levels] for c in range(reg.n_chains))
        self._rank = {at: r for r, at in enumerate(firsts)}
        if any(self._newest_index(q) is None for q in range(len(self.kinds))):
            return False
        self.implicit = self._check_newest(check)
        return self.implicit

    def _newest_index(self, q: int):
        """Kind q's level-1 integrand in the array of one value per chain
        stored: (index for the first carriage, stride), None if not affine."""
        L = self.levels
        at = [
            self._rank[self.compact[(self.kinds[q] + self.strides[q] * i) * L]]
            for i in range(self.n)
        ]
        step = at[1] - at[0] if self.n > 1 else 0
        return (at[0], step) if all(a == at[0] + step * i for i, a in enumerate(at)) else None

    def _check_newest(self, trials) -> bool:
        """advance's and rebuild_chain's stored integrands, from their chains
        and level-1 integrands by ``newest``: the same values (a flushed chain's
        zeros may differ in sign; they multiply and add as zeros)."""
        reg, L, nk = self.reg, self.levels, len(self.kinds)
        full, rng = reg.kernels["advance"], np.random.default_rng(2029)
        names = full.name_in()
        active = [j for j in range(nk * L) if j % L < reg.chains[self.kinds[j // L]][3]]
        for _ in range(trials):
            v = {n: rng.standard_normal(full.nnz_in(k)) for k, n in enumerate(names)}
            v["s"] = np.array([float(rng.integers(3, 20000))])
            v["h"], v["T"] = np.array([rng.uniform(1e-5, 1e-3)]), np.array([rng.uniform(0.1, 2)])
            z1, f1 = (np.array(o).ravel() for o in full(*[v[n] for n in names]))
            for i in range(self.n):
                idx = [self._index(j, i) for j in range(nk * L)]
                got = np.array(self.newest(z1[idx], f1[idx][::L], v["T"])).ravel()
                if not np.array_equal(got[active], f1[idx][active]):
                    return False
        rebuild = reg.kernels["rebuild_chain"]
        for t in range(trials):
            h, T = rng.uniform(1e-5, 1e-2 if t else 0.05), rng.uniform(0.1, 2.0)
            zs, fs = [], []
            for _ in range(nk):
                z3, f3, *_ = (np.array(o).ravel() for o in rebuild(*rng.standard_normal(4), h, T))
                zs.append(z3)
                fs.append(f3)
            z, f = np.concatenate(zs), np.concatenate(fs)
            got = np.array(self.newest(z, f[::L], T)).ravel()
            if not np.array_equal(got[active], f[active]):
                return False
        return True

    def _index(self, j: int, i: int = 0) -> int:
        """Element j of carriage i's chains in the Python layout."""
        q, lev = divmod(j, self.levels)
        return (self.kinds[q] + self.strides[q] * i) * self.levels + lev

    def compact_index(self) -> list:
        """Where the C keeps each chain element when it keeps only the active levels.

        Carriage by carriage, each carriage's chains in the order of the
        kinds with their active levels (one stride for every array of the
        carriage loop), the kinds with fewer active levels first (the
        start-up's rebuild writes every level of a chain: the extra one
        lands on the next chain stored).

        Returns
        -------
        list of int
            Per element of the chains (Python layout, ``chain * levels +
            level``) its index in the C's arrays; -1 for an inactive level
            (always zero, read by nothing).
        """
        active = [self.reg.chains[c][3] for c in self.kinds]
        width = sum(active)
        order = sorted(range(len(active)), key=active.__getitem__)
        before = {q: sum(active[r] for r in order[: order.index(q)]) for q in order}
        kind_of = {
            f + s * i: q
            for q, (f, s) in enumerate(zip(self.kinds, self.strides))
            for i in range(self.n)
        }
        out = []
        for c, (_, i, _, _) in enumerate(self.reg.chains):
            q = kind_of[c]
            at = i * width + before[q]
            out += [at + j if j < active[q] else -1 for j in range(self.levels)]
        return out

    def _c_index(self, j: int):
        """Element j of a carriage's chains in the C's arrays: (index for the
        first carriage, stride per carriage), None for an inactive level."""
        if self.compact is None:
            return self._index(j), self.strides[j // self.levels] * self.levels
        q, lev = divmod(j, self.levels)
        first = self.compact[self.kinds[q] * self.levels + lev]
        width = sum(self.reg.chains[c][3] for c in self.kinds)
        return (first, width) if first >= 0 else None

    def _check(self, kernel, trials) -> bool:
        full, car = self.reg.kernels[kernel], self.carriages[kernel]
        names = full.name_in()
        rng = np.random.default_rng(2024)
        idx = [[self._index(j, i) for j in range(car.nnz_out(0))] for i in range(self.n)]
        for t in range(trials):
            v = {n: rng.standard_normal(full.nnz_in(k)) for k, n in enumerate(names)}
            v["s"] = np.array([float(rng.integers(3, 5000)) if t else 0.0])
            v["h"] = np.array([rng.uniform(1e-5, 1e-3) if t < trials - 1 else 0.05])
            v["T"] = np.array([rng.uniform(0.1, 2.0)])
            ref = [np.array(o).ravel() for o in full(*[v[n] for n in names])]
            co = self.shared(v["s"], v["h"], v["T"])
            got = [np.zeros_like(r) for r in ref]
            for i in range(self.n):
                args = []
                for n in car.name_in():
                    if n == "co":
                        args.append(co)
                    elif n in ("x", "u"):
                        args.append(v[n][i])
                    elif n in ("h", "T"):
                        args.append(v[n])
                    else:
                        args.append(v[n][idx[i]])
                for o, val in zip(got, car(*args)):
                    o[idx[i]] = np.array(val).ravel()
            if not all(np.array_equal(a, b) for a, b in zip(ref, got)):
                return False
        return True

    def rewrite(self, kernels_c: str, p: str) -> str:
        """The kernels' C with the unrolled kernels replaced by their loop forms.

        The loop forms are named as the unrolled kernels (the wrapper's
        calls unchanged); the carriages' own kernels are removed (their
        bodies are the loops').

        Parameters
        ----------
        kernels_c : str
            The kernels' C (:func:`~msd_casadi.codegen.kernel_sources`),
            with the carriages' kernels among them.
        p : str
            Prefix of the C symbols.

        Returns
        -------
        str
            The C with the loop forms.
        """
        for name in self.carriages:
            kernels_c = self._rewrite(kernels_c, p, name)
        return kernels_c

    def _rewrite(self, kernels_c, p, name):
        car, full = self.carriages[name], self.reg.kernels[name]
        text, _ = _cut_kernel(kernels_c, p, name)
        text, body = _cut_kernel(text, p, f"{name}_carriage")
        a_in = {n: k for k, n in enumerate(full.name_in())}
        c_in = car.name_in()
        head, tail = "", ""
        if self.implicit:
            text, head, tail = self._implicit_parts(text, p, name, a_in)

        def arg(m):
            k, j = int(m.group(1)), int(m.group(2))
            nm = c_in[k]
            if nm == "co":
                return f"co[{j}]"
            if nm == "f0" and self.implicit:
                return f"fz[{j}]"
            if nm in ("x", "u"):
                return f"arg[{a_in[nm]}][i]"
            if nm in ("h", "T"):
                return f"arg[{a_in[nm]}][{j}]"
            at = self._c_index(j)
            if at is None:  # a bug: an inactive level is read by nothing
                raise RuntimeError(f"{car.name()} reads the inactive element {nm}[{j}]")
            return f"arg[{a_in[nm]}][{at[0]} + {at[1]} * i]"

        def res(m):
            k, j = int(m.group(1)), int(m.group(2))
            if self.implicit and k == 1:  # only the level-1 integrands are stored
                if j % self.levels:
                    return ""
                at = self._newest_index(j // self.levels)
                return f"res[1][{at[0]} + {at[1]} * i]"
            at = self._c_index(j)
            return "" if at is None else f"res[{k}][{at[0]} + {at[1]} * i]"

        lines = body.split("\n")
        decl, stmts = (lines[0], lines[1:]) if "=" not in lines[0] else ("", lines)
        if decl and not re.fullmatch(rf"\s*{p}_real [\w, ]+;", decl):
            raise RuntimeError(f"unexpected first line of the carriage kernel: {decl!r}")
        stmts = [re.sub(r"\barg\[(\d+)\]\[(\d+)\]", arg, st) for st in stmts]
        stmts = [re.sub(r"\bres\[(\d+)\]\[(\d+)\]", res, st) for st in stmts]
        # the stores of inactive levels (zeros) are dropped with their element
        stmts = [st for st in stmts if not re.match(r"\s*=", st)]
        sh = self.shared
        ins = ", ".join(f"{n}[{full.nnz_in(i)}]" for i, n in enumerate(full.name_in()))
        outs = ", ".join(f"{n}[{full.nnz_out(i)}]" for i, n in enumerate(full.name_out()))
        doc = (
            f"/* {full.name()}: ({ins}) -> ({outs}),\n"
            f" * one carriage at a time: {car.name()} in a loop, with the values of\n"
            f" * {sh.name()} computed once */"
        )
        if self.implicit:
            doc = doc[:-3] + (
                ";\n * f0 and f_next: the level-1 integrand of every chain only, the other levels\n"
                f" * at the last sample recomputed from z ({self.newest.name()}) and stored\n"
                " * in res[2], over the oldest sample read */"
            )
        fz = f"  {p}_real fz[{car.nnz_out(0)}];\n" if self.implicit and name == "advance" else ""
        loop_body, inv_decl, inv = _invariants(
            head + "\n".join("  " + st for st in stmts) + "\n" + tail, p
        )
        loop = (
            f"{doc}\nvoid {p}_kernel_{name}(const {p}_real **arg, {p}_real **res) {{\n"
            + (f"{decl}\n" if decl else "")
            + fz
            + inv_decl
            + f"  {p}_real co[{sh.nnz_out(0)}];\n"
            f"  const {p}_real *sarg[{sh.n_in()}];\n"
            f"  {p}_real *sres[1];\n"
            f"  int i;\n"
            + "".join(f"  sarg[{k}] = arg[{a_in[n]}];\n" for k, n in enumerate(sh.name_in()))
            + "  sres[0] = co;\n"
            f"  {p}_kernel_advance_shared(sarg, sres);\n"
            + inv
            + f"  for (i = 0; i < {self.n}; ++i) {{\n"
            + loop_body
            + "  }\n}\n"
        )
        return text.rstrip("\n") + "\n\n" + loop

    def _implicit_parts(self, text, p, name, a_in):
        """The kernels' C without ``advance_newest``, and the C before and
        after a carriage's body in the implicit form (:meth:`enable_implicit`)."""
        L, nk = self.levels, len(self.kinds)
        if name == "start":  # the last sample's level-1 inputs go to res[2] first
            head = "".join(
                f"    res[2][{self._c_index(q * L)[0]} + {self._c_index(q * L)[1]} * i]"
                f" = arg[1][{g[0]} + {g[1]} * i];\n"
                for q, g in ((q, self._newest_index(q)) for q in range(nk))
            )
            return text, head, ""
        text, body = _cut_kernel(text, p, "advance_newest")

        def new_arg(k, j):
            if k == 0:
                at = self._c_index(j)
                return f"arg[0][{at[0]} + {at[1]} * i]"
            if k == 1:
                at = self._newest_index(j)
                return f"arg[1][{at[0]} + {at[1]} * i]"
            return f"arg[{a_in['T']}][{j}]"

        head = _block(body, p, new_arg, lambda k, j: f"fz[{j}]")
        head = "".join("  " + ln + "\n" for ln in head.rstrip("\n").split("\n"))
        tail = "".join(
            f"    res[2][{at[0]} + {at[1]} * i] = fz[{j}];\n"
            for j, at in ((j, self._c_index(j)) for j in range(nk * L))
            if at is not None
        )
        return text, head, tail


def _invariants(body: str, p: str) -> tuple[str, str, str]:
    """A carriage loop's body with the values that are the same for every
    carriage read once before the loop: the scalar inputs ``arg[k][0]`` (of
    the shared ones: ``h``, ``T``) and the shared values ``co[j]`` as locals.
    Their addresses are not taken, so the compiler may compute what depends
    only on them once, outside the loop (the same operations on the same
    values: the same results); read through the arrays, a store of the loop
    might change them.  Returns the body, the locals' declaration and their
    assignments (after the shared values are computed)."""
    found = sorted(set(re.findall(r"\barg\[\d+\]\[0\]|\bco\[\d+\]", body)))
    # an input read at another index is an array of the carriages, not a scalar
    names = [
        n for n in found if n.startswith("co") or not re.search(rf"{re.escape(n[:-3])}\[[^0]", body)
    ]
    if not names:
        return body, "", ""
    local = {n: "v_" + re.sub(r"\W+", "_", n).strip("_") for n in names}
    body = re.sub("|".join(re.escape(n) for n in names), lambda m: local[m.group(0)], body)
    decl = f"  {p}_real {', '.join(local.values())};\n"
    return body, decl, "".join(f"  {v} = {n};\n" for n, v in local.items())


def _cut_kernel(text: str, p: str, name: str) -> tuple[str, str]:
    """``text`` without kernel ``<p>_kernel_<name>`` (and its comment), and that kernel's body."""
    m = re.search(
        rf"/\* [^\n]*\*/\nvoid {p}_kernel_{name}\(const {p}_real \*\*arg, "
        rf"{p}_real \*\*res\) \{{\n(.*?)\n\}}\n",
        text,
        re.S,
    )
    if m is None:  # a bug of the package: kernel_sources changed
        raise RuntimeError(f"kernel {name} not found in the kernels' C")
    return text[: m.start()] + text[m.end() :], m.group(1)


def _block(body: str, p: str, arg, res) -> str:
    """A kernel's body as a C block, its ``arg[k][j]`` and ``res[k][j]``
    replaced by ``arg(k, j)`` and ``res(k, j)`` (C expressions)."""
    lines = body.split("\n")
    decl = [ln for ln in lines if re.fullmatch(rf"\s*{p}_real [\w, ]+;", ln)]
    stmts = [ln for ln in lines if ln not in decl]
    stmts = [
        re.sub(r"\barg\[(\d+)\]\[(\d+)\]", lambda m: arg(int(m.group(1)), int(m.group(2))), st)
        for st in stmts
    ]
    stmts = [
        re.sub(r"\bres\[(\d+)\]\[(\d+)\]", lambda m: res(int(m.group(1)), int(m.group(2))), st)
        for st in stmts
    ]
    return "  {\n" + "\n".join("  " + ln for ln in decl + stmts) + "\n  }\n"


class CarriageAccumulate:
    """The normal-equation update as a loop over the carriages' channels.

    :meth:`Regressors.carriage_accumulate` splits ``accumulate`` into the
    values the channels share at a sample (``accumulate_shared(s, h, T) ->
    co``), the channels of one carriage (``accumulate_carriage(z, x, u, co)
    -> ch``: its ``a``, ``b``, ``d``, ``q`` from its chains) and the rows
    they make added to the normal equations (``accumulate_rows(ch, A, b, c,
    s, h, T)``, straight-line).  The C keeps the interface of the unrolled
    ``<prefix>_kernel_accumulate``: the shared values once, CasADi's body of
    the carriage's kernel in a ``for`` over the carriages (its chains read
    where :class:`CarriageAdvance` keeps them, the channels into a small
    array on the stack), then the rows' body; ``A``, ``b``, ``c`` in place
    when the rows' kernel reads each element before it writes it.

    ``ok`` is False (``why`` says why) unless the parts reproduce
    ``accumulate`` bit for bit on random inputs (checked here, in CasADi's
    evaluation).

    Parameters
    ----------
    reg : Regressors
        The regressors (``accumulate``, ``carriage_accumulate``).
    advance : CarriageAdvance
        The carriage loop of the chain update: the chains' kinds, strides
        and, once set, their places in the C's arrays.
    check : int
        Random inputs the split is checked on.
    loop_rows : bool, optional
        The rows added in a loop (:class:`RowsLoop`) where they allow it
        (None), always (True: ``ok`` False if they do not) or never (False).
    """

    def __init__(self, reg, advance, check: int = 4, loop_rows=None):
        self.ok, self.why = False, ""
        self.reg, self.advance = reg, advance
        #: the rows' loop (:class:`RowsLoop`), if used
        self.loop = None
        parts = reg.carriage_accumulate(advance.kinds, advance.strides)
        if parts is None:
            self.why = "the channels are not one carriage's chains, position and force"
            return
        self.shared, self.carriage, self.rows = parts["shared"], parts["carriage"], parts["rows"]
        self.ok = self._check(check)
        if not self.ok:
            self.why = "the carriage loop does not reproduce accumulate bit for bit"
            return
        if loop_rows is not False:
            loop = RowsLoop(reg, parts, check)
            if loop.ok:
                self.loop = loop
            elif loop_rows:
                self.ok, self.why = False, f"loop_rows: {loop.why}"

    def functions(self) -> dict:
        """The parts by kernel name (their C combined by :meth:`rewrite`).

        Returns
        -------
        dict
            ``accumulate_shared``, ``accumulate_carriage``, ``accumulate_rows``
            -> casadi.Function.
        """
        out = {
            "accumulate_shared": self.shared,
            "accumulate_carriage": self.carriage,
            "accumulate_rows": self.rows,
        }
        if self.loop is not None:
            out.update(
                accumulate_head=self.loop.head,
                accumulate_body=self.loop.body,
                accumulate_tail=self.loop.tail,
            )
        return out

    def _check(self, trials) -> bool:
        full, n, adv = self.reg.kernels["accumulate"], self.reg.model.n, self.advance
        rng = np.random.default_rng(2025)
        width = self.carriage.nnz_in(0)
        for t in range(trials):
            v = {nm: rng.standard_normal(full.nnz_in(k)) for k, nm in enumerate(full.name_in())}
            v["s"] = np.array([float(rng.integers(3, 5000)) if t else 0.0])
            v["h"] = np.array([rng.uniform(1e-5, 1e-3) if t < trials - 1 else 0.05])
            v["T"] = np.array([rng.uniform(0.1, 2.0)])
            ref = [np.array(o).ravel() for o in full(*[v[k] for k in full.name_in()])]
            co = self.shared(v["s"], v["h"], v["T"])
            ch = np.zeros(self.rows.nnz_in(0))
            for i in range(n):
                zi = v["z"][[adv._index(j, i) for j in range(width)]]
                ch[i::n] = np.array(self.carriage(zi, v["x"][i], v["u"][i], co)).ravel()
            got = self.rows(ch, *[v[k] for k in self.rows.name_in()[1:]])
            if not all(np.array_equal(a, np.array(b).ravel()) for a, b in zip(ref, got)):
                return False
        return True

    def rewrite(self, kernels_c: str, p: str) -> str:
        """The kernels' C with ``accumulate`` replaced by its loop form.

        Parameters
        ----------
        kernels_c : str
            The kernels' C (:func:`~msd_casadi.codegen.kernel_sources`), with
            the parts of :meth:`functions` among them.
        p : str
            Prefix of the C symbols.

        Returns
        -------
        str
            The C with the parts' kernels removed and ``accumulate`` the loop.
        """
        full, n = self.reg.kernels["accumulate"], self.reg.model.n
        a_in = {nm: k for k, nm in enumerate(full.name_in())}
        text, _ = _cut_kernel(kernels_c, p, "accumulate")
        text, sh = _cut_kernel(text, p, "accumulate_shared")
        text, car = _cut_kernel(text, p, "accumulate_carriage")
        text, rows = _cut_kernel(text, p, "accumulate_rows")
        sh_in, car_in, rows_in = self.shared.name_in(), self.carriage.name_in(), self.rows.name_in()

        def car_arg(k, j):
            nm = car_in[k]
            if nm == "co":
                return f"co[{j}]"
            if nm in ("x", "u"):
                return f"arg[{a_in[nm]}][i]"
            at = self.advance._c_index(j)
            if at is None:  # a bug: an inactive level is read by nothing
                raise RuntimeError(f"{self.carriage.name()} reads the inactive element z[{j}]")
            return f"arg[{a_in['z']}][{at[0]} + {at[1]} * i]"

        def rows_arg(k, j):
            return f"ch[{j}]" if rows_in[k] == "ch" else f"arg[{a_in[rows_in[k]]}][{j}]"

        if self.loop is None:
            rows_c = _block(rows, p, rows_arg, lambda k, j: f"res[{k}][{j}]")
        else:
            text, rows_c = self.loop.c_code(text, p, a_in)

        ins = ", ".join(f"{nm}[{full.nnz_in(i)}]" for i, nm in enumerate(full.name_in()))
        outs = ", ".join(f"{nm}[{full.nnz_out(i)}]" for i, nm in enumerate(full.name_out()))
        return (
            text.rstrip("\n") + f"\n\n/* {full.name()}: ({ins}) -> ({outs}),\n"
            f" * the regressor's channels carriage by carriage ({self.carriage.name()}\n"
            f" * in a loop, the values of {self.shared.name()} computed once), then the\n"
            f" * rows they make added ({self.rows.name()}) */\n"
            f"void {p}_kernel_accumulate(const {p}_real **arg, {p}_real **res) {{\n"
            f"  {p}_real co[{self.shared.nnz_out(0)}], ch[{self.rows.nnz_in(0)}];\n"
            "  int i;\n"
            + _block(sh, p, lambda k, j: f"arg[{a_in[sh_in[k]]}][{j}]", lambda k, j: f"co[{j}]")
            + f"  for (i = 0; i < {n}; ++i)\n"
            + _block(car, p, car_arg, lambda k, j: f"ch[{j * n} + i]")
            + rows_c
            + "}\n"
        )


class LevelRebuild:
    """The start-up's rebuild of a chain as a loop over its levels.

    :meth:`~msd_casadi.identification.AdamsMoulton4.rebuild_level_functions`
    gives the rebuild of one level (``rebuild_first`` for the first, which
    reads the chain's input at t0; ``rebuild_next`` for the others, whose
    input there is 0), with the values every level shares
    (``rebuild_shared(h, T) -> co``) as an input.  The C keeps the interface
    of ``<prefix>_kernel_rebuild_chain``: the shared values, the first level,
    then CasADi's body of ``rebuild_next`` in a ``for`` over the other
    levels, each level's values at t1..t3 the next one's inputs.

    ``ok`` is False (``why`` says why) unless the levels reproduce
    ``rebuild_chain`` bit for bit on random inputs (checked here).

    Parameters
    ----------
    reg : Regressors
        The regressors (``rebuild_chain``, the quadrature, the filter rate).
    check : int
        Random inputs the split is checked on.
    """

    def __init__(self, reg, check: int = 6):
        self.ok, self.why = False, ""
        self.reg = reg
        if "rebuild_chain" not in reg.kernels:
            self.why = "the quadrature has no start-up"
            return
        self.parts = reg.quadrature_.rebuild_level_functions(reg._lam)
        self.ok = self._check(check)
        if not self.ok:
            self.why = "the level loop does not reproduce rebuild_chain bit for bit"

    def functions(self) -> dict:
        """The parts by kernel name (their C combined by :meth:`rewrite`).

        Returns
        -------
        dict
            ``rebuild_shared``, ``rebuild_first``, ``rebuild_next`` ->
            casadi.Function.
        """
        return {f"rebuild_{k}": fn for k, fn in self.parts.items()}

    def _check(self, trials) -> bool:
        full, L, pt = self.reg.kernels["rebuild_chain"], self.reg.levels, self.parts
        rng = np.random.default_rng(2026)
        for t in range(trials):
            g = rng.standard_normal(4)
            h, T = rng.uniform(1e-5, 1e-2 if t else 0.05), rng.uniform(0.1, 2.0)
            ref = [np.array(o).ravel() for o in full(*g, h, T)]
            co, gi = pt["shared"](h, T), g
            got = [np.zeros(L) for _ in ref]
            for j in range(L):
                z, d = pt["first" if j == 0 else "next"](gi, co)
                gi = np.array(z).ravel()
                got[0][j] = gi[2]
                for r in range(3):
                    got[1 + r][j] = float(d[r])
            if not all(a.tobytes() == b.tobytes() for a, b in zip(ref, got)):
                return False
        return True

    def rewrite(self, kernels_c: str, p: str) -> str:
        """The kernels' C with ``rebuild_chain`` replaced by its level loop.

        Parameters
        ----------
        kernels_c : str
            The kernels' C, with the parts of :meth:`functions` among them.
        p : str
            Prefix of the C symbols.

        Returns
        -------
        str
            The C with the parts' kernels removed and ``rebuild_chain`` the loop.
        """
        full, L = self.reg.kernels["rebuild_chain"], self.reg.levels
        text, _ = _cut_kernel(kernels_c, p, "rebuild_chain")
        text, sh = _cut_kernel(text, p, "rebuild_shared")
        text, first = _cut_kernel(text, p, "rebuild_first")
        text, nxt = _cut_kernel(text, p, "rebuild_next")
        g_in = {nm: k for k, nm in enumerate(full.name_in())}
        sh_in = self.parts["shared"].name_in()

        def level_res(j):
            return lambda k, i: f"zt[{i}]" if k == 0 else f"res[{i + 1}][{j}]"

        ins = ", ".join(f"{nm}[{full.nnz_in(i)}]" for i, nm in enumerate(full.name_in()))
        outs = ", ".join(f"{nm}[{full.nnz_out(i)}]" for i, nm in enumerate(full.name_out()))
        return (
            text.rstrip("\n")
            + f"\n\n/* {full.name()}: ({ins}) -> ({outs}),\n"
            " * one level at a time (msd_kernel_rebuild_first, then msd_kernel_rebuild_next\n"
            " * in a loop, each level's values at t1..t3 the next one's inputs; the values\n"
            " * of msd_kernel_rebuild_shared computed once) */\n".replace("msd_", f"{p}_")
            + f"void {p}_kernel_rebuild_chain(const {p}_real **arg, {p}_real **res) {{\n"
            f"  {p}_real co[{self.parts['shared'].nnz_out(0)}], g[3], zt[3];\n"
            "  int j;\n"
            + _block(sh, p, lambda k, i: f"arg[{g_in[sh_in[k]]}][{i}]", lambda k, i: f"co[{i}]")
            + _block(
                first,
                p,
                lambda k, i: f"arg[{g_in[f'g{i}']}][0]" if k == 0 else f"co[{i}]",
                level_res(0),
            )
            + "  res[0][0] = zt[2];\n"
            + f"  for (j = 1; j < {L}; ++j) {{\n"
            "    g[0] = zt[0];\n    g[1] = zt[1];\n    g[2] = zt[2];\n"
            + _block(nxt, p, lambda k, i: f"g[{i}]" if k == 0 else f"co[{i}]", level_res("j"))
            + "    res[0][j] = zt[2];\n  }\n}\n"
        )


def _sum(terms):
    """``t0 + t1 + ...`` left to right (as CasADi's products sum their terms)."""
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


class RowsLoop:
    """The rows of :class:`CarriageAccumulate` with those of one shape in a loop.

    ``accumulate_rows`` row by row: each row ``i`` of ``P`` adds its terms (``P_ij P_ik`` to ``A``, ``P_ij
    Q_i`` to ``b``, ``Q_i^2`` to ``c``) to entries that it alone touches
    (finished there: ``A + hw * t``), that the row before also touches
    (``A + hw * (carry + t)``) or that the next row also touches (its term
    carried); ``c`` is a running sum.  Where consecutive rows have the same
    shape, their entries and channels at constant steps (the chain's
    interior carriages), one row's code runs in a loop; the rows before and
    after it stay straight-line (``rows_head``, ``rows_tail``).  The
    terms are the kernel's own (``reg.carriage_accumulate``'s ``P``, ``Q``,
    their products as CasADi's ``mtimes`` forms them); ``ok`` only if the
    parts reproduce ``accumulate_rows`` bit for bit on random inputs.

    Parameters
    ----------
    reg : Regressors
        The regressors.
    parts : dict
        :meth:`Regressors.carriage_accumulate`'s Functions and terms.
    check : int
        Random inputs the loop is checked on.
    """

    def __init__(self, reg, parts, check: int = 4):
        self.ok, self.why = False, ""
        if reg.settings.forgetting > 0:
            self.why = "forgetting scales the sums"
            return
        self.full = parts["rows"]
        t = parts["terms"]
        self.t = t
        self._terms(t, reg.A_sparsity)
        if not self._reconstructs(check):
            self.why = "the row terms do not reproduce accumulate_rows bit for bit"
            return
        if not self._run():
            self.why = "no run of identical rows"
            return
        self._build()
        self.ok = self._check(check)
        if not self.ok:
            self.why = "the row loop does not reproduce accumulate_rows bit for bit"

    def _terms(self, t, spA):
        P, Q = t["P"], t["Q"]
        self.n = P.shape[0]
        self.rows, self.contrib = [], {}
        for i in range(self.n):
            Pi, Qi = P[i, :], Q[i]
            TA, Tb = ca.triu(ca.mtimes(Pi.T, Pi)), ca.mtimes(Pi.T, Qi)
            ent = [
                ("A", spA.get_nz(r, c), v)
                for (r, c), v in zip(zip(*TA.sparsity().get_triplet()), TA.nonzeros())
            ]
            ent += [("b", r, v) for r, v in zip(Tb.sparsity().get_triplet()[0], Tb.nonzeros())]
            ent.sort(key=lambda e: (e[0], e[1]))
            self.rows.append((ent, ca.sumsqr(Qi)))
            for arr, k, _ in ent:
                self.contrib.setdefault((arr, k), []).append(i)

    def _final(self, key, terms):
        arr, k = key
        return self.t[arr][k] + self.t["hw"] * _sum(terms)

    def _reconstructs(self, trials) -> bool:
        t = self.t
        by = {key: [] for key in self.contrib}
        for ent, _ in self.rows:
            for arr, k, v in ent:
                by[(arr, k)].append(v)
        outs = [
            ca.vertcat(*[self._final(("A", k), by[("A", k)]) for k in range(t["A"].numel())]),
            ca.vertcat(*[self._final(("b", k), by[("b", k)]) for k in range(t["b"].numel())]),
            t["c"] + t["hw"] * _sum([tc for _, tc in self.rows]),
        ]
        if set(by) != {("A", k) for k in range(t["A"].numel())} | {
            ("b", k) for k in range(t["b"].numel())
        }:
            return False
        ins = [t[nm] for nm in self.full.name_in()]
        rec = ca.Function("rec", ins, outs)
        return _same(self.full, rec, self.full.name_in(), trials)

    def _kind(self, i, key):
        rows = self.contrib[key]
        if rows == [i]:
            return "own"
        if rows == [i - 1, i]:
            return "in"
        if rows == [i, i + 1]:
            return "out"
        return None

    def _shape(self, i):
        ent, tc = self.rows[i]
        kinds = tuple((arr, self._kind(i, (arr, k))) for arr, k, _ in ent)
        deps = [
            j
            for j in range(self.t["ch"].numel())
            if ca.depends_on(ca.vertcat(*[v for _, _, v in ent], tc), self.t["ch"][j])
        ]
        return kinds, [k for _, k, _ in ent], deps

    def _run(self) -> bool:
        shapes = [self._shape(i) for i in range(self.n)]
        best = None
        for lo in range(1, self.n - 1):
            k0, e0, d0 = shapes[lo]
            if any(kd is None for _, kd in k0):
                continue
            hi = lo + 1
            while hi < self.n:
                k1, e1, d1 = shapes[hi]
                if k1 != k0 or len(d1) != len(d0):
                    break
                se = [b - a for a, b in zip(e0, shapes[lo + 1][1])]
                sd = [b - a for a, b in zip(d0, shapes[lo + 1][2])]
                steps = hi - lo
                if [a + s * steps for a, s in zip(e0, se)] != e1 or [
                    a + s * steps for a, s in zip(d0, sd)
                ] != d1:
                    break
                hi += 1
            if hi - lo >= 2 and (best is None or hi - lo > best[1] - best[0]):
                best = (lo, hi, se, sd)
        if best is None:
            return False
        self.lo, self.hi, self.e_step, self.d_step = best
        return True

    def _rows_part(self, rows, cy_in, cc_in):
        """Finished entries (keys, values), carries out and the c partial
        (None: c unfinished) of consecutive rows, from carries ``cy_in`` of
        the row before and its c partial ``cc_in`` (None: the first row)."""
        keys, vals, cc = [], [], cc_in
        cy = list(cy_in)
        for i in rows:
            ent, tc = self.rows[i]
            nxt = []
            for arr, k, v in ent:
                kind = self._kind(i, (arr, k))
                if kind == "out":
                    nxt.append(v)
                    continue
                keys.append((arr, k))
                vals.append(self._final((arr, k), [cy.pop(0), v] if kind == "in" else [v]))
            cy = nxt
            cc = tc if cc is None else cc + tc
        return keys, vals, cy, cc

    def _build(self):
        t, lo, hi = self.t, self.lo, self.hi
        head = self._rows_part(range(lo), [], None)
        self.head_keys = head[0]
        self.n_carry = len(head[2])
        hw, cy, cc = ca.SX.sym("hw"), ca.SX.sym("cy", self.n_carry), ca.SX.sym("cc")
        self._head = head
        # one row of the run: its own symbols for what it reads
        _, _, deps = self._shape(lo)
        x = ca.SX.sym("x", len(deps))
        keys, vals, outs, cnew = self._rows_part([lo], [cy[k] for k in range(self.n_carry)], cc)
        self.body_keys = keys
        old = ca.SX.sym("old", len(keys))
        olds = ca.vertcat(*[t[a][k] for a, k in keys])
        expr = ca.substitute(
            ca.substitute([ca.vertcat(*vals), ca.vertcat(*outs), cnew], [olds], [old]),
            [ca.vertcat(*[t["ch"][j] for j in deps]), t["hw"]],
            [x, hw],
        )
        # what the rows share (1 / T^2, ...): computed once, by the head
        sizes = [0] + list(np.cumsum([e.numel() for e in expr]))
        ex, pc, pv = ca.extract_parametric(ca.vertcat(*expr), ca.vertcat(t["s"], t["h"], t["T"]))
        pc, pv = ca.vertcat(*pc), ca.vertcat(*pv)
        self.body = ca.Function(
            "msd_kernel_accumulate_body",
            [x, old, cy, cc, hw, pc, t["s"], t["h"], t["T"]],
            ca.vertsplit(ex, sizes),
            ["x", "old", "cy", "cc", "hw", "pc", "s", "h", "T"],
            ["fin", "cy_next", "cc_next"],
        )
        self.deps = deps
        head = self._head
        self.head = ca.Function(
            "msd_kernel_accumulate_head",
            [t["ch"], t["A"], t["b"], t["s"], t["h"], t["T"]],
            [ca.vertcat(*head[1]), ca.vertcat(*head[2]), head[3], t["hw"], pv],
            ["ch", "A", "b", "s", "h", "T"],
            ["fin", "cy", "cc", "hw", "pc"],
        )
        tail = self._rows_part(range(hi, self.n), [cy[k] for k in range(self.n_carry)], cc)
        self.tail_keys = tail[0]
        fin = ca.substitute(ca.vertcat(*tail[1]), t["hw"], hw)
        self.tail = ca.Function(
            "msd_kernel_accumulate_tail",
            [t["ch"], t["A"], t["b"], t["c"], cy, cc, hw, t["s"], t["h"], t["T"]],
            [fin, t["c"] + hw * tail[3]],
            ["ch", "A", "b", "c", "cy", "cc", "hw", "s", "h", "T"],
            ["fin", "c_next"],
        )

    def _emulate(self, v):
        """The parts in CasADi's evaluation on numeric inputs ``v`` (by name)."""
        out = {"A": np.array(v["A"], float), "b": np.array(v["b"], float)}
        fin, cy, cc, hw, pc = (
            np.array(o).ravel() for o in self.head(*[v[k] for k in self.head.name_in()])
        )
        for (arr, k), val in zip(self.head_keys, fin):
            out[arr][k] = val
        ch = np.asarray(v["ch"], float)
        for i in range(self.lo, self.hi):
            step = i - self.lo
            x = ch[[d + s * step for d, s in zip(self.deps, self.d_step)]]
            at = [(a, k + s * step) for (a, k), s in zip(self.body_keys, self._key_steps())]
            old = [v[a][k] for a, k in at]
            fin, cy, cc = (
                np.array(o).ravel()
                for o in self.body(x, old, cy, cc, hw, pc, v["s"], v["h"], v["T"])
            )
            for (a, k), val in zip(at, fin):
                out[a][k] = val
        fin, c = self.tail(ch, v["A"], v["b"], v["c"], cy, cc, hw, v["s"], v["h"], v["T"])
        for (arr, k), val in zip(self.tail_keys, np.array(fin).ravel()):
            out[arr][k] = val
        return [out["A"], out["b"], np.array(c).ravel()]

    def _key_steps(self):
        """Step per row of each of the body's finished entries."""
        _, e0, _ = self._shape(self.lo)
        ent = self.rows[self.lo][0]
        steps = {(a, k): s for (a, k, _), s in zip(ent, self.e_step)}
        return [steps[key] for key in self.body_keys]

    def _check(self, trials) -> bool:
        rng = np.random.default_rng(2027)
        full = self.full
        for _ in range(trials):
            v = {nm: rng.standard_normal(full.nnz_in(k)) for k, nm in enumerate(full.name_in())}
            v["s"] = np.array([float(rng.integers(3, 5000))])
            v["h"] = np.array([rng.uniform(1e-5, 1e-3)])
            v["T"] = np.array([rng.uniform(0.1, 2.0)])
            ref = [np.array(o).ravel() for o in full(*[v[k] for k in full.name_in()])]
            got = self._emulate(v)
            if not all(a.tobytes() == b.tobytes() for a, b in zip(ref, got)):
                return False
        return True

    def c_code(self, text: str, p: str, a_in: dict) -> tuple[str, str]:
        """The C of the rows: the head, the loop over the run's rows, the tail.

        Each part reads an entry of ``A`` or ``b`` only to finish it, before
        writing it: in place as the unrolled kernel.

        Parameters
        ----------
        text : str
            The kernels' C, with the parts (``accumulate_head``, ``_body``,
            ``_tail``) among them.
        p : str
            Prefix of the C symbols.
        a_in : dict
            The accumulate kernel's inputs by name (their ``arg`` index); the
            channels are in ``ch``, on the stack.

        Returns
        -------
        text : str
            ``text`` without the parts' kernels.
        rows : str
            The C block of the rows, for the accumulate kernel.
        """
        text, head = _cut_kernel(text, p, "accumulate_head")
        text, body = _cut_kernel(text, p, "accumulate_body")
        text, tail = _cut_kernel(text, p, "accumulate_tail")
        out = {"A": 0, "b": 1}
        lo, hi = self.lo, self.hi

        def common(name, j):
            if name == "ch":
                return f"ch[{j}]"
            if name in ("cy", "pc"):
                return f"{name}[{j}]"
            if name in ("cc", "hw"):
                return name
            return f"arg[{a_in[name]}][{j}]"

        def affine(first, step):
            return f"{first - step * lo} + {step} * i" if step else str(first)

        def head_res(k, j):
            nm = self.head.name_out()[k]
            if nm == "fin":
                arr, e = self.head_keys[j]
                return f"res[{out[arr]}][{e}]"
            return common(nm, j)

        def tail_res(k, j):
            if self.tail.name_out()[k] == "c_next":
                return "res[2][0]"
            arr, e = self.tail_keys[j]
            return f"res[{out[arr]}][{e}]"

        steps = self._key_steps()

        def body_arg(k, j):
            nm = self.body.name_in()[k]
            if nm == "x":
                return f"ch[{affine(self.deps[j], self.d_step[j])}]"
            if nm == "old":
                arr, e = self.body_keys[j]
                return f"arg[{a_in[arr]}][{affine(e, steps[j])}]"
            return common(nm, j)

        def body_res(k, j):
            nm = self.body.name_out()[k]
            if nm == "fin":
                arr, e = self.body_keys[j]
                return f"res[{out[arr]}][{affine(e, steps[j])}]"
            return f"cn[{j}]" if nm == "cy_next" else "cc"

        nc, npc = self.n_carry, self.head.nnz_out(4)
        copy = "".join(f"    cy[{j}] = cn[{j}];\n" for j in range(nc))
        c = (
            f"  {p}_real hw, cc, cy[{max(nc, 1)}], cn[{max(nc, 1)}], pc[{max(npc, 1)}];\n"
            + _block(head, p, lambda k, j: common(self.head.name_in()[k], j), head_res)
            + f"  for (i = {lo}; i < {hi}; ++i) {{\n"
            + _block(body, p, body_arg, body_res)
            .replace("\n  ", "\n    ")
            .replace("  {", "    {", 1)
            + copy
            + "  }\n"
            + _block(tail, p, lambda k, j: common(self.tail.name_in()[k], j), tail_res)
        )
        return text, "  {\n" + c + "  }\n"


def _same(f, g, names, trials) -> bool:
    """f and g give the same bits on random inputs (the scalars s, h, T in range)."""
    rng = np.random.default_rng(2028)
    for _ in range(trials):
        v = [rng.standard_normal(f.nnz_in(k)) for k in range(f.n_in())]
        for k, nm in enumerate(names):
            if nm == "s":
                v[k] = np.array([float(rng.integers(3, 5000))])
            elif nm in ("h", "T"):
                v[k] = np.array([rng.uniform(1e-5, 1e-3) if nm == "h" else rng.uniform(0.1, 2.0)])
        if not all(np.array(a).tobytes() == np.array(b).tobytes() for a, b in zip(f(*v), g(*v))):
            return False
    return True
