"""The C of the efficient method's IV stage: its kernels, its programs as
tables, and the interpreter that runs them (templates ``iv.h.in``, ``iv.c.in``).

The kernels are the Functions of :func:`msd_casadi.identification._ivbuild.build_kernels`
through CasADi's code generator (:func:`._kernels.kernel_sources`); the
programs are those Python composes (``IVFunctions.programs``), written as
integer tables: so the C does Python's operations in Python's order.  A call
whose output overlaps an input must be one the kernel may do in place
(:func:`._kernels.in_place`), which is checked here.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..identification import (
    FACTORIALS,
    IV_MIN_RCOND,
    MAX_STEP_NORM,
    SAFEGUARD_TOL,
    iv_functions,
)
from ..model import Model
from ._kernels import in_place, kernel_sources
from ._render import render

__all__ = ["iv_stage_files", "write_iv_stage"]

_OPS = {"call": 0, "copy": 1, "zero": 2, "squarings": 3, "repeat": 4}
_REGS = {"s_h": 0, "s_H": 1}


def _encode(code, ws, kid: dict) -> list[int]:
    out: list[int] = []
    for ins in code:
        op = ins[0]
        if op == "call":
            _, k, count, refs_in, refs_out = ins
            out += [_OPS[op], kid[k], count]
            for r in (*refs_in, *refs_out):
                out += [r.at(ws), r.stride]
        elif op == "copy":
            _, count, dst, src, n = ins
            out += [_OPS[op], count, dst.at(ws), dst.stride, src.at(ws), src.stride, n]
        elif op == "zero":
            out += [_OPS[op], ins[1].at(ws), ins[2]]
        elif op == "squarings":
            _, rho, reg, pow2 = ins
            out += [_OPS[op], rho.at(ws), _REGS[reg], pow2.at(ws)]
        else:
            if any(b[0] == "repeat" for b in ins[2]):
                raise RuntimeError("the C interpreter runs repeats one level deep")
            body = _encode(ins[2], ws, kid)
            out += [_OPS[op], _REGS[ins[1]], len(body), *body]
    return out


def _check_in_place(code, ws, kernels, kernels_c, prefix) -> None:
    """Every call writing over one of its inputs does it as the kernel may."""
    for ins in code:
        if ins[0] == "repeat":
            _check_in_place(ins[2], ws, kernels, kernels_c, prefix)
        if ins[0] != "call":
            continue
        _, k, _count, refs_in, refs_out = ins
        fn = kernels[k]
        for i, a in enumerate(refs_in):
            ra = range(a.at(ws), a.at(ws) + fn.nnz_in(i))
            for j, b in enumerate(refs_out):
                rb = range(b.at(ws), b.at(ws) + fn.nnz_out(j))
                if ra.start >= rb.stop or rb.start >= ra.stop:
                    continue
                pair = [(fn.name_in(i), fn.name_out(j))]
                if (
                    ra != rb
                    or a.stride != b.stride
                    or not in_place(kernels_c, prefix, "iv_" + k, fn, pair)
                ):
                    raise RuntimeError(f"kernel {k} cannot write {fn.name_out(j)} over its input")


def iv_stage_files(
    model: Model, D: int, prefix: str = "msd", precision: str = "double", reg=None
) -> dict:
    """The C files of the IV stage of ``model`` with blocks of ``D`` samples.

    Parameters
    ----------
    model : Model
        A linear model with one sensor kind on every carriage and a diagonal
        mass matrix.
    D : int
        Samples per block (the decimation).
    prefix : str, default "msd"
        Prefix of the C symbols; the module's ``<prefix>_config.h`` gives the
        real type.
    precision : {"double", "float"}
        For float, literals are float.
    reg : Regressors, optional
        The estimator's: the stage then also has ``<prefix>_iv_fit_error``
        (``reg.fit_function``), which the estimator uses at a window's end.

    Returns
    -------
    dict
        File name -> text: ``<prefix>_iv.h`` and ``<prefix>_iv.c``.
    """
    fn = iv_functions(model, D)
    ws, progs = fn.ws, fn.programs
    if not np.isfinite(float(fn.kernels["model"](np.ones(fn.p), 1e-3)[7])):
        raise InputError(
            "method 'efficient' in C needs a diagonal mass matrix (the prefilter's M^-1); "
            "this model couples its masses (use method='equation-error')"
        )
    used = []
    for prog in progs.values():
        for k in _kernel_names(prog.code):
            if k not in used:
                used.append(k)
    kid = {k: i for i, k in enumerate(used)}
    funcs = {"iv_" + k: fn.kernels[k] for k in [*used, "fine_init", "fine"]}
    if reg is not None:
        funcs["iv_fit"] = reg.fit_function
    kernels_c = kernel_sources(funcs, prefix, precision)
    for prog in progs.values():
        _check_in_place(prog.code, ws, fn.kernels, kernels_c, prefix)
    kernels_c = kernels_c.replace(
        f"\nvoid {prefix}_kernel_iv_", f"\nstatic void {prefix}_kernel_iv_"
    )
    if kernels_c.startswith(f"void {prefix}_kernel_iv_"):
        kernels_c = "static " + kernels_c
    if precision == "float":
        kernels_c = kernels_c.replace("sqrt(", "sqrtf(")
        # the conditioning figure's guard 1e-300 is 0 in float: the smallest normal
        kernels_c = re.sub(r"\b1\.0+e-300f", "1.17549435e-38f", kernels_c)
    for k, f in funcs.items():
        if f.n_in() == 0:  # the signature is shared: the argument is not used
            sig = f"{prefix}_kernel_{k}(const {prefix}_real **arg, {prefix}_real **res) {{\n"
            kernels_c = kernels_c.replace(sig, sig + "  (void)arg;\n")
    tables, longest = [], 0
    for name, prog in progs.items():
        words = _encode(prog.code, ws, kid)
        longest = max(longest, *words)
        tables.append(f"static const {prefix}_iv_idx {prefix}_iv_prog_{name}[] = {{\n"
                      + _wrap(words) + "\n};")  # fmt: skip
    first = progs["prefilter"].code[0]
    if first[0] != "call" or first[1] != "model":
        raise RuntimeError("the prefilter program must start with the model's matrices")
    lit = (lambda x: f"{x!r}f") if precision == "float" else repr
    p = prefix
    values = dict(
        p=p,
        P=p.upper(),
        D=fn.D,
        WS=ws.length,
        N_FINE=fn.n_fine,
        idx="uint16_t" if longest < 2**16 else "uint32_t",
        kernels=kernels_c,
        max_in=max(fn.kernels[k].n_in() for k in used),
        max_out=max(fn.kernels[k].n_out() for k in used),
        nin=", ".join(str(fn.kernels[k].n_in()) for k in used),
        nout=", ".join(str(fn.kernels[k].n_out()) for k in used),
        dispatch="\n".join(
            f"    case {i}: {p}_kernel_iv_{k}(arg, res); break;" for k, i in kid.items()
        ),  # fmt: skip
        tables="\n\n".join(tables),
        off_S=ws.offset["S"],
        off_Sf=ws.offset["Sf"],
        off_P=ws.offset["P"],
        off_th0=ws.offset["th0"],
        off_zc=ws.offset["zc"],
        off_h=ws.offset["h"],
        off_fact=ws.offset["fact"],
        off_out=ws.offset["out"],
        off_rho=ws.offset["p_rho"],
        off_mcond=ws.offset["p_mcond"],
        N_DOF=fn.n,
        N_INPUTS=fn.m,
        N_PARAMS=fn.p,
        N_STATE=fn.n_state,
        fact=", ".join(lit(f) for f in FACTORIALS),
        model_len=3 + 2 * (fn.kernels["model"].n_in() + fn.kernels["model"].n_out()),
        max_step_norm=lit(float(MAX_STEP_NORM)),
        min_rcond=lit(float(IV_MIN_RCOND)),
        safeguard_tol_p=lit(float(SAFEGUARD_TOL * fn.p)),
    )
    flags = {"fit": reg is not None}
    return {
        f"{p}_iv.h": render("iv.h.in", values, flags),
        f"{p}_iv.c": render("iv.c.in", values, flags),
    }


def _kernel_names(code):
    for ins in code:
        if ins[0] == "call":
            yield ins[1]
        elif ins[0] == "repeat":
            yield from _kernel_names(ins[2])


def _wrap(words, per_line: int = 16) -> str:
    lines = [
        ", ".join(str(w) for w in words[i : i + per_line]) for i in range(0, len(words), per_line)
    ]
    return ",\n".join("    " + ln for ln in lines)


def write_iv_stage(model: Model, out_dir, D: int, prefix="msd", precision="double") -> list[Path]:
    """Write :func:`iv_stage_files` into ``out_dir`` (which must hold the
    module's ``<prefix>_config.h``); returns the paths.  Existing files of
    these names are not overwritten (FileExistsError)."""
    out = Path(out_dir)
    if not (out / f"{prefix}_config.h").is_file():
        raise FileNotFoundError(
            f"{out / (prefix + '_config.h')} not found: generate the module first"
        )
    files = iv_stage_files(model, D, prefix, precision)
    paths = [out / name for name in files]
    for path in paths:
        if path.exists():
            raise FileExistsError(f"{path} exists: not overwritten")
    for path, text in zip(paths, files.values(), strict=True):
        path.write_text(text)
    return paths
