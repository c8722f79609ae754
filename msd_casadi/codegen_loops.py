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
  loop over the rows of ``P``: a row kernel per class of rows with the same
  local expression, sums into a work array in the order CasADi's
  ``mtimes`` adds them, then the final ``A + h (..)`` by a chunk kernel
  whose scale factor is taken from the accumulate kernel's own expression
  graph.

Every loop form is checked here against the straight-line kernel on random
inputs and used only when it gives the same numbers **bit for bit** (the
operations are the same, only their grouping into functions changes); if
not, :mod:`.codegen` keeps the straight-line kernel.  Nothing here copies the
model's mathematics: the kernels are the Regressors' Functions and
expressions, evaluated on local symbols.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["chain_block", "RowAccumulate", "SCALAR_ARGS"]

#: C expression of the wrapper's scalar kernel arguments, by input name
SCALAR_ARGS = {"h": "&e->h", "T": "&e->T", "s": "&s"}

_PER_CHAIN = ("z", "g")


def _per_chain(name: str) -> bool:
    return name in _PER_CHAIN or (name.startswith("f") and name[1:].isdigit())


def chain_block(advance_chain: ca.Function, B: int, name: str) -> ca.Function:
    """``advance_chain`` on ``B`` consecutive chains: per-chain inputs and
    outputs stacked (contiguous in the estimator's arrays), scalar inputs
    (``h``, ...) shared."""
    ins, calls = [], [[] for _ in range(B)]
    for i, nm in enumerate(advance_chain.name_in()):
        k = advance_chain.nnz_in(i)
        if _per_chain(nm):
            sym = ca.SX.sym(nm, k * B)
            for b in range(B):
                calls[b].append(sym[b * k:(b + 1) * k])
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

    Attributes after construction (``ok`` False: not applicable, keep the
    straight-line kernel; ``why`` says why):

    ``runs``: list of ``(class, first_row, rows)`` in row order;
    ``classes``: per class a dict with the row kernel ``fn`` (inputs: the
    row's local z, x, u entries, then the scalars; output: its terms),
    per-row gather tables ``z``, ``x``, ``u`` and scatter table ``t`` (into
    the work array ``G`` = [A terms, b terms, c term]);
    ``finish``: ``(fn, sizes)`` the chunk kernels ``A + scale * G``.
    """

    def __init__(self, reg, prefix: str = "msd", max_runs: int = 8, chunk: int = 16,
                 check: int = 3):
        self.ok, self.why = False, ""
        self.reg = reg
        acc = reg.kernels["accumulate"]
        names = acc.name_in()
        need = {"z", "A", "b", "c", "x", "u"}
        if not need <= set(names) or acc.name_out()[:3] != ["A_next", "b_next", "c_next"]:
            self.why = "accumulate kernel has unexpected inputs/outputs"
            return
        self.scalars = [n for n in names if n not in need]
        if any(n not in SCALAR_ARGS for n in self.scalars):
            self.why = f"unknown scalar inputs {self.scalars}"
            return
        sym = {n: ca.SX.sym(n, acc.sparsity_in(i)) for i, n in enumerate(names)}
        out = acc.call([sym[n] for n in names])
        data = ca.vertcat(sym["z"], sym["x"], sym["u"], sym["A"], sym["b"], sym["c"])
        # -- the final "normal + scale * sum" of every output nonzero --------
        Gs, fin, sums = [], [], []
        for o, nrm in zip(out[:3], ("A", "b", "c")):
            g = ca.SX.sym("G" + nrm, o.nnz())
            f_o, s_o = [], []
            for k in range(o.nnz()):
                node = o.nz[k]
                r = self._peel(node, sym[nrm].nz[k], data, g[k])
                if r is None:
                    self.why = f"{nrm}_next[{k}] is not {nrm} + scale * sum"
                    return
                f_o.append(r[0])
                s_o.append(r[1])
            Gs.append(g)
            fin.append(f_o)
            sums.append(s_o)
        self.n_terms = [g.nnz() for g in Gs]
        # chunked finish kernels (one scale per output; chunks of A, b and c)
        self.finish = []
        scal = [sym[n] for n in self.scalars]
        for nrm, g, f_o in zip(("A", "b", "c"), Gs, fin):
            n_o = g.nnz()
            a_sym = sym[nrm]
            exprs = [str(ca.substitute(f, ca.vertcat(a_sym.nz[k], g[k]), ca.vertcat(ca.SX.sym("a"), ca.SX.sym("g"))))
                     for k, f in enumerate(f_o)]
            if len(set(exprs)) != 1:
                self.why = f"{nrm}: the scale differs between nonzeros"
                return
            # one nonzero's finish, applied to a chunk
            a1, g1 = ca.SX.sym("a"), ca.SX.sym("g")
            f1 = ca.Function("f1", [a1, g1, *scal], [ca.substitute(f_o[0], ca.vertcat(a_sym.nz[0], g[0]),
                                                                  ca.vertcat(a1, g1))])
            kernels = {}
            for size in sorted({min(chunk, n_o), n_o % min(chunk, n_o)} - {0}):
                av, gv = ca.SX.sym(nrm, size), ca.SX.sym("G", size)
                kernels[size] = ca.Function(
                    f"{prefix}_kernel_acc_fin_{nrm}{size}", [av, gv, *scal],
                    [ca.vertcat(*[f1(av[i], gv[i], *scal) for i in range(size)])],
                    [nrm, "G", *self.scalars], [f"{nrm}_next"])
            self.finish.append((nrm, n_o, min(chunk, n_o), kernels))
        # -- the row terms, from the regressor ----------------------------------
        h = sym["h"] if "h" in sym else None
        s = sym["s"] if "s" in sym else None
        if h is None or s is None or "T" not in sym:
            self.why = "accumulate has no s, h, T"
            return
        P, Q = reg.regressor((s + 1) * h, sym["z"], sym["x"], sym["u"], sym["T"])
        n_rows = P.shape[0]
        base = [0, self.n_terms[0], self.n_terms[0] + self.n_terms[1]]
        spA = reg.A_sparsity
        rows = []
        for i in range(n_rows):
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
            texpr = ca.vertcat(*terms)
            loc = {n: _deps(texpr, sym[n]) for n in ("z", "x", "u")}
            lsym = {n: ca.SX.sym(n, len(loc[n])) for n in loc}
            full = {}
            for n in loc:
                v = ca.SX.zeros(sym[n].shape)
                for j, gi in enumerate(loc[n]):
                    v[gi] = lsym[n][j]
                full[n] = v
            lexpr = ca.substitute(texpr, ca.vertcat(sym["z"], sym["x"], sym["u"]),
                                  ca.vertcat(full["z"], full["x"], full["u"]))
            fn = ca.Function("row", [lsym["z"], lsym["x"], lsym["u"], *scal], [lexpr],
                             ["z", "x", "u", *self.scalars], ["t"])
            rows.append((fn.serialize(), ([lsym["z"], lsym["x"], lsym["u"], *scal], lexpr), loc, tab))
        # -- classes of identical rows, runs in row order ----------------------
        self.classes, key_of, self.runs = [], {}, []
        for i, (key, (fin_, lexpr), loc, tab) in enumerate(rows):
            if key not in key_of:
                key_of[key] = len(self.classes)
                cl = len(self.classes)
                self.classes.append(dict(
                    fn=ca.Function(f"{prefix}_kernel_acc_row{cl}", fin_, [lexpr],
                                   ["z", "x", "u", *self.scalars], ["t"]),
                    z=[], x=[], u=[], t=[]))
            c = key_of[key]
            C = self.classes[c]
            if len(tab) != C["fn"].nnz_out(0):
                self.why = "rows of one class with different term counts"
                return
            for n in ("z", "x", "u"):
                C[n].append(loc[n])
            C["t"].append(tab)
            if self.runs and self.runs[-1][0] == c:
                self.runs[-1][2] += 1
            else:
                self.runs.append([c, i, 1])
        if len(self.runs) > max_runs:
            self.why = f"{len(self.runs)} runs of row classes (> {max_runs}): no periodic structure"
            return
        # tables per class are indexed by the row's position within the class
        self.run_start = []
        seen = [0] * len(self.classes)
        for c, first, count in self.runs:
            self.run_start.append(seen[c])
            seen[c] += count
        self.acc = acc
        self.sym_names = names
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

    def _emulate(self, vals):
        """The loop, evaluated by CasADi and numpy in the C's order."""
        scal = [vals[n] for n in self.scalars]
        G = np.full(sum(self.n_terms), -0.0)
        for (c, first, count), start in zip(self.runs, self.run_start):
            C = self.classes[c]
            for r in range(start, start + count):
                t = np.array(C["fn"](vals["z"][C["z"][r]], vals["x"][C["x"][r]],
                                     vals["u"][C["u"][r]], *scal)).ravel()
                for k, gi in enumerate(C["t"][r]):
                    G[gi] = G[gi] + t[k]
        out, off = [], 0
        for nrm, n_o, ch, kernels in self.finish:
            a = vals[nrm]
            g = G[off:off + n_o]
            res = []
            for i0 in range(0, n_o, ch):
                size = min(ch, n_o - i0)
                res.append(np.array(kernels[size](a[i0:i0 + size], g[i0:i0 + size], *scal)).ravel())
            out.append(np.concatenate(res))
            off += n_o
        return out

    def _check(self, trials):
        rng = np.random.default_rng(12345)
        acc = self.acc
        for trial in range(trials):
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
        """name -> Function of every kernel the loop calls."""
        out = {}
        for c, C in enumerate(self.classes):
            out[f"acc_row{c}"] = C["fn"]
        for nrm, n_o, ch, kernels in self.finish:
            for size, fn in kernels.items():
                out[f"acc_fin_{nrm}{size}"] = fn
        return out

    def c_code(self, p: str, lit: str) -> str:
        """C of ``static void <p>_accumulate(e, z, y, u, s)``: the row loop
        and the finish into the other bank."""
        real = f"{p}_real"
        tables, body = [], []
        n_g = sum(self.n_terms)
        max_loc = max(max(C["fn"].nnz_in(j) for j in range(3)) for C in self.classes)
        max_t = max(C["fn"].nnz_out(0) for C in self.classes)
        for c, C in enumerate(self.classes):
            for n in ("z", "x", "u", "t"):
                tab = C[n]
                width = len(tab[0])
                if width == 0:
                    continue
                rows = ",\n    ".join("{" + ", ".join(map(str, r)) + "}" for r in tab)
                tables.append(f"static const int {p}_acc{c}_{n}[{len(tab)}][{width}] = {{\n    {rows}\n}};\n")
        n_scal = len(self.scalars)
        where = {**SCALAR_ARGS, "s": "sp"}
        scal_args = "".join(f"    arg[{3 + j}] = {where[n]};\n" for j, n in enumerate(self.scalars))
        for (c, first, count), start in zip(self.runs, self.run_start):
            C = self.classes[c]
            fn = C["fn"]
            lines = [f"    /* rows {first}..{first + count - 1} of P */",
                     f"    for (r = {start}; r < {start + count}; ++r) {{"]
            for j, (n, src) in enumerate((("z", "z"), ("x", "y"), ("u", "u"))):
                w = fn.nnz_in(j)
                if w:
                    lines.append(f"        for (k = 0; k < {w}; ++k) {{")
                    lines.append(f"            loc[{j}][k] = {src}[{p}_acc{c}_{n}[r][k]];")
                    lines.append("        }")
            lines.append(f"        {p}_kernel_acc_row{c}(arg, res);")
            lines.append(f"        for (k = 0; k < {fn.nnz_out(0)}; ++k) {{")
            lines.append(f"            G[{p}_acc{c}_t[r][k]] += t[k];")
            lines.append("        }")
            lines.append("    }")
            body.append("\n".join(lines))
        fin, off = [], 0
        for nrm, n_o, ch, kernels in self.finish:
            dst = {"A": "e->A[nb]", "b": "e->b[nb]", "c": "&e->c[nb]"}[nrm]
            src = {"A": "e->A[e->bank]", "b": "e->b[e->bank]", "c": "&e->c[e->bank]"}[nrm]
            full = n_o - n_o % ch
            fin.append(f"    for (k = 0; k < {full}; k += {ch}) {{\n"
                       f"        arg[0] = {src} + k;\n        arg[1] = G + {off} + k;\n"
                       f"        res[0] = {dst} + k;\n        {p}_kernel_acc_fin_{nrm}{ch}(arg, res);\n    }}")
            if n_o % ch:
                rem = n_o % ch
                fin.append(f"    arg[0] = {src} + {full};\n    arg[1] = G + {off + full};\n"
                           f"    res[0] = {dst} + {full};\n    {p}_kernel_acc_fin_{nrm}{rem}(arg, res);")
            off += n_o
        fin_scal = "".join(f"    arg[{2 + j}] = {where[n]};\n" for j, n in enumerate(self.scalars))
        return ("".join(tables) + f"""
/* A += h P^T P (and b, c) one row of P at a time: the row kernels' terms are
 * summed into G in row order, as the straight-line kernel sums them, then
 * the other bank gets normal + scale * G (the same operations, bit for bit) */
static void {p}_accumulate({p}_estimator_t *e, const {real} *z, const {real} *y,
                          const {real} *u, const {real} *sp, int nb)
{{
    {real} G[{n_g}];
    {real} loc[3][{max_loc}];
    {real} t[{max_t}];
    const {real} *arg[{3 + n_scal}];
    {real} *res[1];
    int r, k;
    (void)z;
    (void)y;
    (void)u;
    (void)sp;
    for (k = 0; k < {n_g}; ++k) {{
        G[k] = -0.0{lit};    /* -0 + x is x for every x: G starts as no term */
    }}
    arg[0] = loc[0];
    arg[1] = loc[1];
    arg[2] = loc[2];
{scal_args}    res[0] = t;
""" + "\n".join(body) + "\n" + fin_scal + "\n".join(fin) + "\n}\n")


_WRAPPER_ARGS = {"x": "y", "u": "u", **SCALAR_ARGS}


def chain_loop_c(integrand: ca.Function, advance_chain: ca.Function, B: int, n_chains: int,
                 levels: int, p: str, P: str) -> tuple[str, dict]:
    """C of the chain update as a loop over :func:`chain_block` kernels of
    ``B`` chains (and one of the remainder), and those kernels by name."""
    if advance_chain.name_out() != ["z_next", "f_next"]:
        raise ValueError(f"advance_chain outputs {advance_chain.name_out()}")
    B = max(1, min(B, n_chains))
    kernels = {"advance_block": chain_block(advance_chain, B, f"{p}_kernel_advance_block")}
    rem = n_chains % B
    if rem:
        kernels["advance_rem"] = chain_block(advance_chain, rem, f"{p}_kernel_advance_rem")
    lines = [f"        /* {B} chains per call: code size independent of the model size */",
             f"        {p}_real g[{P}_N_CHAINS];", "        int c;", "        (void)k;"]
    for j, nm in enumerate(integrand.name_in()):
        lines.append(f"        arg[{j}] = {_WRAPPER_ARGS[nm]};")
    lines += ["        res[0] = g;", f"        {p}_kernel_integrand(arg, res);"]
    step = {}
    for j, nm in enumerate(advance_chain.name_in()):
        if nm == "z":
            src, step[j] = "e->z[e->zbank]", levels
        elif nm == "g":
            src, step[j] = "g", 1
        elif _per_chain(nm):
            src, step[j] = f"e->hist[{p}_slot(e, {int(nm[1:])})]", levels
        else:
            src = _WRAPPER_ARGS[nm]
        lines.append(f"        arg[{j}] = {src};")
    lines += ["        res[0] = e->z[1 - e->zbank];", "        res[1] = e->hist[next];",
              f"        for (c = 0; c + {B} <= {P}_N_CHAINS; c += {B}) {{",
              f"            {p}_kernel_advance_block(arg, res);"]
    lines += [f"            arg[{j}] += {B * s};" for j, s in step.items()]
    lines += [f"            res[0] += {B * levels};", f"            res[1] += {B * levels};", "        }"]
    if rem:
        lines.append(f"        {p}_kernel_advance_rem(arg, res);")
    return "\n".join(lines) + "\n", kernels
