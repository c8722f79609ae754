"""The kernels' C: CasADi's code generator output reduced to plain arithmetic."""

from __future__ import annotations

import os
import re
import tempfile

import casadi as ca

__all__ = ["kernel_sources", "in_place"]


def kernel_sources(functions: dict, prefix: str, precision: str, interleave: bool = False) -> str:
    """C source of kernels (``{name: casadi.Function}``) from CasADi's generator.

    CasADi writes each Function as ``static int casadi_fN(arg, res, iw, w,
    mem)`` plus public wrappers and metadata queries.  Only the bodies are
    kept, renamed ``<prefix>_kernel_<name>(arg, res)``: they use neither
    ``iw``, ``w`` nor ``mem`` (checked here), and the wrapper always passes
    every argument, so the generator's null-pointer guards are dropped.
    Anything else of the generator's found in a body is an error: the
    output must be plain arithmetic on ``<prefix>_real``.

    Parameters
    ----------
    functions : dict
        Kernel name -> CasADi Function (SX, no work arrays).
    prefix : str
        Prefix of the C symbols (``<prefix>_kernel_<name>``, ``<prefix>_real``).
    precision : {"double", "float"}
        For float, literals are suffixed ``f`` (no double arithmetic).
    interleave : bool
        Generate a kernel whose outputs all have the same number of nonzeros
        (the chain update's ``z_next`` and ``f_next``) from one Function of the
        same expressions with the outputs' elements interleaved (element 0 of
        each, then element 1...), and write its stores back to the separate
        outputs.  CasADi's generator computes the values in the order the
        outputs need them, so ``f_next[j]`` is then computed right after
        ``z_next[j]`` instead of at the end, with every ``z_next`` still live:
        the same operations (the same bits), without the compiler's spills
        (6-DOF ``advance`` on the Cortex-M4F: 5,800 -> 4,316 B, stack 360 ->
        32 B).

    Returns
    -------
    str
        The kernels' C, each preceded by a comment of its inputs and outputs.

    Raises
    ------
    RuntimeError
        CasADi's output is not what this reduction expects (work arrays,
        helpers it does not provide, a kernel not found).
    """
    gen = {k: _interleaved(fn) if interleave else None for k, fn in functions.items()}
    bodies = _casadi_bodies({k: gen[k] or fn for k, fn in functions.items()}, prefix)
    out, helpers = [], set()
    for k, fn in functions.items():
        body = _plain_body(k, bodies[k], prefix, helpers)
        if gen[k] is not None:  # res[0][i] of the interleaved output: output i % n, element i // n
            n = fn.n_out()
            body = re.sub(
                r"\bres\[0\]\[(\d+)\]=",
                lambda m, n=n: f"res[{int(m.group(1)) % n}][{int(m.group(1)) // n}]=",
                body,
            )
        if precision == "float":
            body = _float_literals(body)
        sig = f"void {prefix}_kernel_{k}(const {prefix}_real **arg, {prefix}_real **res)"
        doc = (
            f"/* {fn.name()}: ({', '.join(f'{n}[{fn.nnz_in(i)}]' for i, n in enumerate(fn.name_in()))})"
            f" -> ({', '.join(f'{n}[{fn.nnz_out(i)}]' for i, n in enumerate(fn.name_out()))}) */"
        )
        out.append(f"{doc}\n{sig} {{\n{body}\n}}\n")
    unknown = helpers - {"sq", "fabs", "fmin", "fmax"}
    if unknown:
        raise RuntimeError(
            f"kernels use CasADi helpers {sorted(unknown)} this generator does not provide"
        )
    head = ""
    if "sq" in helpers:
        head += f"static {prefix}_real {prefix}_sq({prefix}_real x) {{ return x * x; }}\n"
    if "fabs" in helpers:  # no libm
        head += (
            f"static {prefix}_real {prefix}_fabs({prefix}_real x) {{ return x < 0 ? -x : x; }}\n"
        )
    if "fmin" in helpers:  # fmin's: a NaN argument gives the other; no libm
        head += (
            f"static {prefix}_real {prefix}_fmin({prefix}_real x, {prefix}_real y) "
            "{ return x < y ? x : y; }\n"
        )
    if "fmax" in helpers:  # C's fmax: a NaN argument gives the other; no libm
        head += (
            f"static {prefix}_real {prefix}_fmax({prefix}_real x, {prefix}_real y) "
            "{ return x != x ? y : (y != y ? x : (x > y ? x : y)); }\n"
        )
    head += "\n" if head else ""
    return head + "\n".join(out)


def _interleaved(fn):
    """``fn`` with its outputs' elements interleaved into one output (the same
    expressions), or None unless it has several outputs of one dense size."""
    n = fn.n_out()
    sizes = {fn.nnz_out(i) for i in range(n)}
    if n < 2 or len(sizes) != 1 or not all(fn.sparsity_out(i).is_dense() for i in range(n)):
        return None
    ins = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    outs = fn.call(ins)
    flat = [ca.vec(o) for o in outs]
    mixed = ca.vertcat(*[flat[j][i] for i in range(sizes.pop()) for j in range(n)])
    out = ca.Function(fn.name(), ins, [mixed], fn.name_in(), ["interleaved"])
    # the same operations, or not at all (a re-evaluation that simplified one away)
    return out if out.n_instructions() == fn.n_instructions() else None


def _casadi_bodies(functions: dict, prefix: str) -> dict:
    """Kernel name -> body of its ``casadi_fN`` as CasADi's generator writes it."""
    names = list(functions)
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            cg = ca.CodeGenerator(
                "kernels.c",
                {"casadi_real": f"{prefix}_real", "with_export": False, "with_header": False},
            )
            for k in names:
                cg.add(functions[k])
            cg.generate()
            text = open("kernels.c").read()
        finally:
            os.chdir(cwd)
    bodies = {}
    by_name = {fn.name(): k for k, fn in functions.items()}
    for m in re.finditer(
        r"/\* (\w+):.*?\*/\nstatic int casadi_f(\d+)\(const casadi_real\*\* arg, "
        r"casadi_real\*\* res, casadi_int\* iw, casadi_real\* w, int mem\) \{\n(.*?)\n\}\n",
        text,
        re.S,
    ):
        if m.group(1) in by_name:
            bodies[by_name[m.group(1)]] = m.group(3)
    if sorted(bodies) != sorted(names):
        raise RuntimeError(
            f"unexpected CasADi code generator output: found kernels {sorted(bodies)}"
        )
    return bodies


def _plain_body(k: str, body: str, prefix: str, helpers: set) -> str:
    """A body without CasADi's null-pointer guards and names (the helpers it
    calls added to ``helpers``); anything else of CasADi's left is an error."""
    body = re.sub(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0", r"arg[\1][\2]", body)
    body = re.sub(r"if \(res\[(\d+)\]!=0\) ", "", body)
    body = re.sub(r"\n\s*return 0;\s*$", "", body)
    body = body.replace("casadi_real", f"{prefix}_real")
    helpers.update(re.findall(r"\bcasadi_(\w+)\(", body))
    body = re.sub(r"\bcasadi_(sq|fabs|fmin|fmax)\(", rf"{prefix}_\1(", body)
    body = re.sub(r"\bcasadi_nan\b", f"(({prefix}_real)NAN)", body)  # math.h macro
    if re.search(r"\b(iw|w|mem)\b", body):
        raise RuntimeError(f"kernel {k} uses CasADi work arrays; the wrapper does not provide them")
    if re.search(r"\bcasadi_|arg\[\d+\]\?|res\[\d+\]!=0", body):
        raise RuntimeError(f"kernel {k} still references CasADi run-time code")
    return body


_FLOAT_LIT = re.compile(r"(?<![\w.])(\d+\.\d*(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")


def _float_literals(body: str) -> str:
    """Suffix floating-point literals with ``f`` (no double arithmetic);
    magnitudes beyond the float range become the largest float."""

    def fix(m):
        return (m.group(1) if float(m.group(1)) < 3.4e38 else "3.40282347e+38") + "f"

    return _FLOAT_LIT.sub(fix, body)


def in_place(kernels_c: str, prefix: str, name: str, fn, pairs) -> bool:
    """Whether kernel ``name`` of ``kernels_c`` may write outputs over inputs.

    For each ``(input, output)`` pair of names the two must have the same
    number of nonzeros, and the kernel's C must read every element ``j`` of the
    input (``arg[i][j]``) only before it first writes element ``j`` of the
    output (``res[o][j]=``), reads within a statement counting as before its
    write: then passing one array as both gives the same results, operation
    for operation.  Any other use of that input or output (a pointer passed on,
    a computed index) answers no.

    Parameters
    ----------
    kernels_c : str
        The kernels' C (:func:`kernel_sources`).
    prefix : str
        Prefix of the C symbols.
    name : str
        The kernel (``<prefix>_kernel_<name>``).
    fn : casadi.Function
        Its Function (the names and sizes of its inputs and outputs).
    pairs : iterable of (str, str)
        Input and output names to share one array.

    Returns
    -------
    bool
        True if every pair may share its array.
    """
    m = re.search(
        rf"\nvoid {prefix}_kernel_{name}\(const {prefix}_real \*\*arg, {prefix}_real \*\*res\) "
        r"\{\n(.*?)\n\}\n",
        kernels_c,
        re.S,
    )
    if m is None:
        return False
    statements = m.group(1).split(";")
    for in_name, out_name in pairs:
        i, o = fn.name_in().index(in_name), fn.name_out().index(out_name)
        if fn.nnz_in(i) != fn.nnz_out(o):
            return False
        read_use = re.compile(rf"\barg\[{i}\](\[(\d+)\])?")
        write_use = re.compile(rf"\bres\[{o}\](\[(\d+)\](=(?!=))?)?")
        written = set()
        for st in statements:
            for r in read_use.finditer(st):
                if r.group(2) is None or int(r.group(2)) in written:
                    return False
            for w in write_use.finditer(st):
                if w.group(3) is None:  # not a plain store res[o][j]=...
                    return False
                written.add(int(w.group(2)))
    return True
