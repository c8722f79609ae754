"""Static-memory C for firmware, generated from the estimator's CasADi Functions.

:func:`generate` writes a self-contained C99 module into a folder:

``<prefix>_config.h``
    ``<prefix>_real`` (float or double), sizes, status codes, parameter
    order, the content hash of the description.
``<prefix>_kernels.h/.c``
    The estimator kernels (``init``, ``start``, ``step``, ``solve`` of
    :attr:`msd_casadi.identification.Regressors.kernels`) as CasADi's code
    generator writes them, with the generator's run-time scaffolding
    (metadata queries, null-pointer guards, helper functions) removed and
    every symbol prefixed.
``<prefix>_estimator.h/.c``
    The firmware API: a caller-owned, fixed-size ``<prefix>_estimator_t``,
    status codes, windows, readiness; no dynamic memory, no I/O, no
    mutable globals.

No timestamps: files carry a hash of what they were generated from, so
regenerating the same description gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .._version import __version__
from ..errors import InputError
from ..identification import regressors_for, settings_from
from ..model import Model, chain
from ._controller import CONTROLLER_C, CONTROLLER_H, controller_kernels, controller_sizes
from ._loops import BlockSolve, RowAccumulate, chain_loop_c

#: kernels declared by the fixed part of <prefix>_kernels.h
_CORE_KERNELS = ("init", "start", "rebuild_chain", "advance", "integrand", "accumulate", "solve")

__all__ = ["generate", "GeneratedModule", "kernel_sources"]

_PREFIX_RE = re.compile(r"[a-z][a-z0-9_]{0,15}")


@dataclass
class GeneratedModule:
    """What :func:`generate` wrote."""

    directory: str
    prefix: str
    precision: str
    files: list[str] = field(default_factory=list)
    digest: str = ""
    sizes: dict = field(default_factory=dict)
    #: name -> CasADi Function of every generated kernel (C: <prefix>_kernel_<name>)
    functions: dict = field(default_factory=dict)

    @property
    def sources(self) -> list[str]:
        return [f for f in self.files if f.endswith(".c")]


def kernel_sources(functions: dict, prefix: str, precision: str) -> str:
    """C source of kernels (``{name: casadi.Function}``), from CasADi's code
    generator.

    CasADi writes each Function as ``static int casadi_fN(arg, res, iw, w,
    mem)`` plus public wrappers and metadata queries.  Only the bodies are
    kept, renamed ``<prefix>_kernel_<name>(arg, res)``: they use neither
    ``iw``, ``w`` nor ``mem`` (checked here), and the wrapper always passes
    every argument, so the generator's null-pointer guards are dropped.
    Anything else of the generator's found in a body is an error: the
    output must be plain arithmetic on ``<prefix>_real``.
    """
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
    out = []
    helpers = set()
    for k in names:
        body = bodies[k]
        body = re.sub(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0", r"arg[\1][\2]", body)
        body = re.sub(r"if \(res\[(\d+)\]!=0\) ", "", body)
        body = re.sub(r"\n\s*return 0;\s*$", "", body)
        body = body.replace("casadi_real", f"{prefix}_real")
        for used in re.findall(r"\bcasadi_(\w+)\(", body):
            helpers.add(used)
        body = re.sub(r"\bcasadi_(sq|fabs)\(", rf"{prefix}_\1(", body)
        body = re.sub(r"\bcasadi_nan\b", f"(({prefix}_real)NAN)", body)  # math.h macro
        if re.search(r"\b(iw|w|mem)\b", body):
            raise RuntimeError(
                f"kernel {k} uses CasADi work arrays; the wrapper does not provide them"
            )
        if re.search(r"\bcasadi_|arg\[\d+\]\?|res\[\d+\]!=0", body):
            raise RuntimeError(f"kernel {k} still references CasADi run-time code")
        if precision == "float":
            body = _float_literals(body)
        fn = functions[k]
        sig = f"void {prefix}_kernel_{k}(const {prefix}_real **arg, {prefix}_real **res)"
        doc = (
            f"/* {fn.name()}: ({', '.join(f'{n}[{fn.nnz_in(i)}]' for i, n in enumerate(fn.name_in()))})"
            f" -> ({', '.join(f'{n}[{fn.nnz_out(i)}]' for i, n in enumerate(fn.name_out()))}) */"
        )
        out.append(f"{doc}\n{sig} {{\n{body}\n}}\n")
    unknown = helpers - {"sq", "fabs"}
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
    head += "\n" if head else ""
    return head + "\n".join(out)


_FLOAT_LIT = re.compile(r"(?<![\w.])(\d+\.\d*(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")


def _float_literals(body: str) -> str:
    """Suffix floating-point literals with ``f`` (no double arithmetic);
    magnitudes beyond the float range become the largest float."""

    def fix(m):
        return (m.group(1) if float(m.group(1)) < 3.4e38 else "3.40282347e+38") + "f"

    return _FLOAT_LIT.sub(fix, body)


def generate(
    model: Model | None = None,
    out_dir: str = "msd_module",
    *,
    dof: int | None = None,
    precision: str = "double",
    prefix: str = "msd",
    solve_every: int = 1,
    settings=None,
    extra_integrations: int | None = None,
    quadrature: str | None = None,
    filter_rate: float | None = None,
    weight_power: float | None = None,
    modulation: str | None = None,
    min_rcond: float | None = None,
    loop_chains: bool | None = None,
    loop_accumulate: bool | None = None,
    chain_block: int = 16,
    loop_solve: bool | None = None,
    acc_rows: int = 8,
    controller: bool | None = None,
    integrals: int = 1,
) -> GeneratedModule:
    """Write the C module of the estimator of ``model`` (or the ``dof``-carriage
    chain) into ``out_dir``.

    Parameters
    ----------
    model : Model, optional
        Any topology; default ``chain(dof)``.
    out_dir : str
        Output folder (created if needed).
    precision : {"double", "float"}
        ``<prefix>_real``.  The float module contains no double-precision
        operation (literals are suffixed, no libm calls).
    prefix : str
        Prefix of every exported symbol and file (lower case, <= 16 chars).
    solve_every : int
        Solve the normal equations every K samples (and at window ends);
        the default 1 matches the Python estimator sample for sample.
    settings : EstimatorSettings or str, optional
        The estimator's settings or a preset name (default: the default
        preset); the keywords below override single fields.
    extra_integrations, quadrature, filter_rate, weight_power, modulation, min_rcond :
        As for :class:`msd_casadi.AlgebraicEstimator` (same defaults,
        :class:`msd_casadi.EstimatorSettings`); ``min_rcond`` is the default
        readiness threshold (changeable at run time).
    loop_chains : bool, optional
        Update the integral chains in a loop over one generated per-chain
        kernel instead of one unrolled kernel.  Unrolled is faster while the
        code fits the instruction cache; the loop keeps the code size
        independent of the model size.  Default: loop above 96 chain levels
        in all (above 12 carriages for the chain).
    loop_accumulate : bool, optional
        Update the normal equations in a loop over the rows of the regressor
        instead of one unrolled kernel: row kernels derived from the
        regressor and from the accumulate kernel's own expression (its scale
        factor), ``acc_rows`` consecutive rows of one class composed per
        kernel call; each call adds its rows' terms to the partial sums of
        the rows before (in row order, as the unrolled kernel adds them) and
        finishes the entries no later row touches.  Arrays are passed as
        pointers to contiguous runs or through small buffers, with index
        tables computed here.  Used only if it reproduces the unrolled kernel
        bit for bit on random inputs (checked at generation) and the rows
        fall into at most 8 runs of identical rows (the chain: 3).  Default:
        above 48 positions (rows of the regressor; 48 carriages for the chain), where the
        unrolled kernel no longer fits the instruction cache; ``True`` raises
        if the structure does not allow it.
    acc_rows : int
        With ``loop_accumulate``: rows per kernel call (default 8).
    loop_solve : bool, optional
        Solve the normal equations by loops over block kernels instead of
        one straight-line kernel: the same operations (CasADi's LDL^T on
        its ordering, the substitutions, the pivot figure and residual of
        ``Regressors._solve_expr``) traced ``q`` pivots at a time, blocks
        with the same trace sharing one generated kernel, index tables in
        the C.  Needs a periodic structure (the chain: 3 runs of blocks);
        checked bit for bit against the straight-line kernel at generation.
        Blocks are a multiple of the structure's period near 18 pivots.
        Default: above 37 unknowns (12 carriages for the chain), when the structure
        allows it; ``True`` raises if it does not.
    chain_block : int
        With ``loop_chains``: chains per call of the generated chain kernel
        (default 16).
    controller : bool, optional
        Also write ``<prefix>_controller.h/.c``, the GPI controller of
        :func:`msd_casadi.control.gpi_function` with ``integrals`` integrals
        of the tracking error.  It needs the positions to be flat outputs
        (square, invertible B); default: write it when they are.
    """
    if model is None:
        if dof is None:
            raise InputError("generate needs a model or dof")
        model = chain(dof)
    if precision not in ("double", "float"):
        raise InputError(f"precision must be 'double' or 'float', got {precision!r}")
    if not _PREFIX_RE.fullmatch(prefix or ""):
        raise InputError(
            f"prefix must be a lower-case C identifier of at most 16 characters, got {prefix!r}"
        )
    if int(solve_every) != solve_every or solve_every < 1:
        raise InputError(f"solve_every must be an integer >= 1, got {solve_every!r}")
    st = settings_from(
        settings,
        extra_integrations=extra_integrations,
        quadrature=quadrature,
        filter_rate=filter_rate,
        weight_power=weight_power,
        modulation=modulation,
        min_rcond=min_rcond,
    )
    extra_integrations, quadrature, min_rcond = st.extra_integrations, st.quadrature, st.min_rcond
    reg = regressors_for(model, st)
    P = prefix.upper()
    real = "double" if precision == "double" else "float"
    # sizes at which the loop forms pay (measured on the host, codegen/README.md): the
    # chain update by its active levels, the solve by the unknowns, the rows by the positions
    levels = sum(c[3] for c in reg.chains)
    loop = levels > 96 if loop_chains is None else bool(loop_chains)
    large = model.n_params > 37
    for name, v in (("chain_block", chain_block), ("acc_rows", acc_rows)):
        if int(v) != v or v < 1:
            raise InputError(f"{name} must be an integer >= 1, got {v!r}")
    chain_update = ("integrand",) if loop else ("advance",)
    loop_acc = None
    if model.n > 48 if loop_accumulate is None else loop_accumulate:
        loop_acc = RowAccumulate(reg, prefix, rows_per_call=int(acc_rows))
        if not loop_acc.ok:
            if loop_accumulate:
                raise InputError(f"loop_accumulate: not available for this model ({loop_acc.why})")
            loop_acc = None
    functions = {
        k: reg.kernels[k]
        for k in ("init", "start", "rebuild_chain", *chain_update)
        if k in reg.kernels
    }
    chain_loop = ""
    if loop:
        chain_loop, block_kernels = chain_loop_c(
            reg.kernels["integrand"],
            reg.kernels["advance_chain"],
            int(chain_block),
            reg.n_chains,
            reg.levels,
            prefix,
            prefix.upper(),
        )
        functions.update(block_kernels)
    if loop_acc is not None:
        functions.update(loop_acc.functions())
    else:
        functions["accumulate"] = reg.kernels["accumulate"]
    block_solve = None
    if large if loop_solve is None else loop_solve:
        block_solve = BlockSolve(reg, prefix)
        if not block_solve.ok:
            if loop_solve:
                raise InputError(f"loop_solve: not available for this model ({block_solve.why})")
            block_solve = None
    if block_solve is not None:
        functions.update(block_solve.functions())
    else:
        functions["solve"] = reg.kernels["solve"]
    extra_protos = "".join(
        f"void {prefix}_kernel_{k}(const {prefix}_real **arg, {prefix}_real **res);\n"
        for k in functions
        if k not in _CORE_KERNELS
    )
    ctrl_sizes, ctrl_functions = {}, {}
    if controller is None:
        B = model.B
        controller = B.shape[0] == B.shape[1] and abs(np.linalg.det(B)) > 1e-12
    if controller:
        try:
            ctrl_functions = controller_kernels(model, integrals)
        except InputError as exc:
            raise InputError(
                f"no controller for this model ({exc}); use controller=False"
            ) from None
        ctrl_sizes = controller_sizes(model, integrals)
    kernels = kernel_sources(functions, prefix, precision)
    ctrl_kernels = kernel_sources(ctrl_functions, prefix, precision) if controller else ""
    sizes = dict(
        N_DOF=model.n,
        N_INPUTS=model.n_inputs,
        N_PARAMS=model.n_params,
        N_Z=reg.n_z,
        N_CHAINS=reg.n_chains,
        N_LEVELS=reg.levels,
        N_HIST=reg.depth,
        N_A=reg.A_sparsity.nnz(),
        N_START=reg.n_start,
        SOLVE_EVERY=int(solve_every),
        FILTER_RATE=repr(reg.filter_rate),
        WEIGHT_POWER=repr(reg.weight_power),
        NU=reg.nu,
        MODULATION=reg.modulation,
    )
    description = "\n".join(
        [
            model.key(),
            f"nu={extra_integrations}",
            f"quadrature={quadrature}",
            f"filter_rate={reg.filter_rate!r}",
            f"weight_power={reg.weight_power!r}",
            f"modulation={reg.modulation}",
            f"precision={precision}",
            f"prefix={prefix}",
            f"solve_every={solve_every}",
            f"min_rcond={min_rcond!r}",
            f"loop_chains={loop}",
            f"loop_accumulate={loop_acc is not None}",
            f"chain_block={chain_block}",
            f"loop_solve={block_solve is not None}",
            f"acc_rows={acc_rows}",
            f"controller={controller}",
            f"integrals={integrals}",
            ctrl_kernels,
            f"casadi={ca.__version__}",
            f"msd_casadi={__version__}",
            kernels,
        ]
    )
    digest = hashlib.sha256(description.encode()).hexdigest()[:16]
    os.makedirs(out_dir, exist_ok=True)
    fmt = dict(
        p=prefix,
        P=P,
        real=real,
        digest=digest,
        version=__version__,
        casadi=ca.__version__,
        names=", ".join(model.names),
        min_rcond=repr(float(min_rcond)),
        lit="f" if precision == "float" else "",
        **sizes,
        **ctrl_sizes,
        chain_loop=chain_loop,
        extra_protos=extra_protos,
        acc_loop=loop_acc.c_code(prefix) if loop_acc is not None else "",
        solve_loop=block_solve.c_code(prefix) if block_solve is not None else "",
    )
    files = {
        f"{prefix}_config.h": _CONFIG_H,
        f"{prefix}_kernels.h": _KERNELS_H,
        f"{prefix}_estimator.h": _ESTIMATOR_H,
        f"{prefix}_estimator.c": _ESTIMATOR_C,
    }
    written = []
    if controller:
        files[f"{prefix}_controller.h"] = _BANNER + CONTROLLER_H
        files[f"{prefix}_controller.c"] = _BANNER + CONTROLLER_C
    for name, template in files.items():
        text = template.format(**fmt)
        if not reg.n_start:
            text = _drop_block(text, "START")
        text = _drop_block(text, "UNROLL" if loop else "LOOP")
        text = _drop_block(text, "ACCUNROLL" if loop_acc is not None else "ACCLOOP")
        text = _drop_block(text, "SOLVEUNROLL" if block_solve is not None else "SOLVELOOP")
        if not controller:
            text = _drop_block(text, "CTRL")
        written.append(_write(out_dir, name, text))
    kc = _KERNELS_C_HEAD.format(**fmt) + kernels
    written.append(_write(out_dir, f"{prefix}_kernels.c", kc))
    if controller:  # a file of its own: the estimator's size stays measurable alone
        kc = _KERNELS_C_HEAD.format(**fmt) + ctrl_kernels
        written.append(_write(out_dir, f"{prefix}_controller_kernels.c", kc))
    return GeneratedModule(
        directory=os.path.abspath(out_dir),
        prefix=prefix,
        precision=precision,
        files=written,
        digest=digest,
        sizes=sizes,
        functions={**functions, **ctrl_functions},
    )


def _drop_block(text: str, tag: str) -> str:
    """Remove the blocks between ``/*TAG*/`` and ``/*END TAG*/`` (optional
    parts of the templates: START for the start-up kernels, LOOP/UNROLL for
    the per-chain or unrolled chain update)."""
    return re.sub(rf"/\*{tag}\*/.*?/\*END {tag}\*/", "", text, flags=re.S)


def _write(out_dir, name, text):
    path = os.path.join(out_dir, name)
    text = re.sub(
        r"/\*(END )?(START|LOOP|UNROLL|ACCLOOP|ACCUNROLL|SOLVELOOP|SOLVEUNROLL|CTRL)\*/", "", text
    )
    with open(path, "w") as fh:
        fh.write(text)
    return path


_BANNER = """/* Generated by msd_casadi {version} (CasADi {casadi}) -- do not edit.
 * Description hash {digest}: regenerating the same description gives this same file. */
"""

_CONFIG_H = (
    _BANNER
    + """#ifndef {P}_CONFIG_H
#define {P}_CONFIG_H

/** Real type of the module ({real} precision). */
typedef {real} {p}_real;

#define {P}_N_DOF {N_DOF}          /**< positions (carriages) */
#define {P}_N_INPUTS {N_INPUTS}       /**< forces */
#define {P}_N_PARAMS {N_PARAMS}       /**< unknown parameters, order below */
#define {P}_N_Z {N_Z}            /**< integral-chain states */
#define {P}_N_HIST {N_HIST}          /**< integrand samples kept for the quadrature */
#define {P}_N_CHAINS {N_CHAINS}        /**< integral chains (one per weighted signal) */
#define {P}_N_LEVELS {N_LEVELS}        /**< integrations per chain */
#define {P}_N_A {N_A}            /**< nonzeros of the upper triangle of the normal matrix */
#define {P}_N_START {N_START}         /**< start-up steps of a window */
#define {P}_SOLVE_EVERY {SOLVE_EVERY}     /**< samples between solves of the normal equations */
#define {P}_EXTRA_INTEGRATIONS {NU}  /**< nu: the chains have nu + 2 levels */
/** Rate l (rad/s) of the chains' low-pass filters 1/(s + l) (0: pure integrators) */
#define {P}_FILTER_RATE {FILTER_RATE}
/** Power q of the row weight 1/max(tau/T, 0.1)^q of the normal equations (0: none) */
#define {P}_WEIGHT_POWER {WEIGHT_POWER}
/** Modulating function phi(tau) that removes the initial conditions:
    "tau2" (the paper's tau^2) or "exp" (1 - (1 + l tau) e^(-l tau)) */
#define {P}_MODULATION "{MODULATION}"
#define {P}_DEFAULT_MIN_RCOND {min_rcond}
#define {P}_DESCRIPTION_HASH "{digest}"

/** Parameter order (SI units: kg, N s/m, N/m): {names} */
#define {P}_PARAM_NAMES "{names}"

#define {P}_OK 0            /**< an estimate is available */
#define {P}_NOT_READY 1     /**< no estimate yet (normal matrix not well conditioned) */
#define {P}_BAD_INPUT (-1)  /**< NaN/Inf or out-of-range argument; nothing changed */

#endif /* {P}_CONFIG_H */
"""
)

_KERNELS_H = (
    _BANNER
    + """#ifndef {P}_KERNELS_H
#define {P}_KERNELS_H

#include "{p}_config.h"

/* Internal kernels, called by {p}_estimator.c.  Every argument and result
 * pointer must be valid (no NULL); results must not alias arguments. */
void {p}_kernel_init(const {p}_real **arg, {p}_real **res);
/*START*/void {p}_kernel_start(const {p}_real **arg, {p}_real **res);
void {p}_kernel_rebuild_chain(const {p}_real **arg, {p}_real **res);
/*END START*//*UNROLL*/void {p}_kernel_advance(const {p}_real **arg, {p}_real **res);
/*END UNROLL*//*LOOP*/void {p}_kernel_integrand(const {p}_real **arg, {p}_real **res);
/*END LOOP*//*ACCUNROLL*/void {p}_kernel_accumulate(const {p}_real **arg, {p}_real **res);
/*END ACCUNROLL*//*SOLVEUNROLL*/void {p}_kernel_solve(const {p}_real **arg, {p}_real **res);
/*END SOLVEUNROLL*/
{extra_protos}
/*CTRL*/void {p}_kernel_gpi_step(const {p}_real **arg, {p}_real **res);
void {p}_kernel_gpi_transfer(const {p}_real **arg, {p}_real **res);
void {p}_kernel_ref_segment(const {p}_real **arg, {p}_real **res);
/*END CTRL*/
#endif /* {P}_KERNELS_H */
"""
)

_KERNELS_C_HEAD = (
    _BANNER
    + """/* Kernels of the estimator (and controller), written by CasADi's code
 * generator from the Functions of msd_casadi.identification.Regressors.kernels
 * (and msd_casadi.control). */
#include "{p}_kernels.h"

#include <math.h>   /* NAN: a macro, no libm call */

"""
)

_ESTIMATOR_H = (
    _BANNER
    + """#ifndef {P}_ESTIMATOR_H
#define {P}_ESTIMATOR_H

/*
 * On-line algebraic estimator of mass, damping and stiffness.
 *
 * Feed one sample of positions y (m) and forces u (N) per call of
 * {p}_estimator_update().  The estimate (order {P}_PARAM_NAMES) is available
 * once the normal matrix of the current window is well conditioned
 * (rcond > min_rcond); before that {p}_estimator_parameters() returns
 * {P}_NOT_READY and writes nothing.
 *
 * Windows: with window > 0 the integral chains restart every
 * round(window / dt) samples; the last completed window's estimate is
 * reported while a new one fills (hold = 1, default) or replaced as soon as
 * the new window is ready (hold = 0).
 *
 * Memory: everything lives in the caller's {p}_estimator_t (no malloc, no
 * globals); sizeof({p}_estimator_t) bytes, plus the stack of one call.
 * Not thread-safe for one struct; separate structs are independent.
 * Do not compile with -ffast-math: NaN checks must work.
 */

#include "{p}_config.h"

typedef struct {{
    {p}_real z[2][{P}_N_Z];                /* integral chains, two banks */
    {p}_real A[2][{P}_N_A];                /* normal matrix (upper triangle nonzeros) */
    {p}_real b[2][{P}_N_PARAMS];           /* right-hand side */
    {p}_real c[2];                         /* integral of |Q|^2 */
    {p}_real hist[{P}_N_HIST + 1][{P}_N_Z];  /* integrand history, a ring */
    {p}_real theta_buf[2][{P}_N_PARAMS];   /* current window's latest ready estimate: [tw] */
    {p}_real theta_last[{P}_N_PARAMS];     /* last completed window's estimate */
    {p}_real rcond;                        /* conditioning figure at the last solve */
    {p}_real residual;                     /* relative fit residual at the last solve */
    {p}_real dt, h, T, min_rcond;
    long window_steps;                     /* 0: a single window */
    long steps;                            /* steps taken in the current window */
    long since_solve;
    long samples;                          /* samples accepted since reset */
    int bank, zbank, ring, tw;             /* banks of A/b/c, z, theta_buf; f_n in hist[ring] */
    int started, restart_pending, window_ready, have_last, hold, solve_every;
}} {p}_estimator_t;

/** Configure and reset.  dt > 0 (s); window >= 0 (s, 0: one window).
 *  Returns {P}_OK, or {P}_BAD_INPUT (non-finite, non-positive dt, or a
 *  window shorter than {P}_N_START + 2 samples) leaving *e unchanged. */
int {p}_estimator_init({p}_estimator_t *e, {p}_real dt, {p}_real window);

/** Forget all data and estimates; keep the configuration. */
void {p}_estimator_reset({p}_estimator_t *e);

/** Start a new window at the next sample. */
void {p}_estimator_restart({p}_estimator_t *e);

/** Readiness threshold on rcond, in (0, 1).  {P}_OK or {P}_BAD_INPUT. */
int {p}_estimator_set_min_rcond({p}_estimator_t *e, {p}_real min_rcond);

/** Reporting policy: hold = 1 keeps the last completed window's estimate
 *  while a new window fills, 0 switches as soon as the new one is ready. */
void {p}_estimator_set_hold({p}_estimator_t *e, int hold);

/** One sample.  Returns {P}_OK if an estimate is available, {P}_NOT_READY,
 *  or {P}_BAD_INPUT (NULL pointer, NaN or Inf in y or u: state unchanged). */
int {p}_estimator_update({p}_estimator_t *e, const {p}_real y[{P}_N_DOF],
                         const {p}_real u[{P}_N_INPUTS]);

/** Copy the reported estimate into theta.  {P}_OK, or {P}_NOT_READY (theta
 *  untouched). */
int {p}_estimator_parameters(const {p}_estimator_t *e, {p}_real theta[{P}_N_PARAMS]);

/** Conditioning figure of the current window's normal matrix (0 if none). */
{p}_real {p}_estimator_rcond(const {p}_estimator_t *e);

/** Relative fit residual at the last solve (at a window's end: of the window
 *  just closed), int |P theta - Q|^2 / int |Q|^2 (1 before any solve):
 *  about the noise level on a good model, large when the model misses an
 *  element (a damage or model-change indicator).  Meaningful when that
 *  solve gave an estimate. */
{p}_real {p}_estimator_residual(const {p}_estimator_t *e);

#endif /* {P}_ESTIMATOR_H */
"""
)

_ESTIMATOR_C = (
    _BANNER
    + """#include "{p}_estimator.h"
#include "{p}_kernels.h"

#include <math.h>   /* isfinite: a macro, no libm call */

/* 1 if every v[i] is finite: an Inf or NaN makes the sum non-finite, and the
 * scale 2^-100 keeps any sum of finite values far from overflow (one test
 * instead of one per value, no branch in the loop) */
static int {p}_all_finite(const {p}_real *v, int n)
{{
    {p}_real sum = 0.0{lit};
    int i;
    for (i = 0; i < n; ++i) {{
        sum += v[i] * 7.8886090522101181e-31{lit};
    }}
    return isfinite(sum) ? 1 : 0;
}}

static void {p}_zero({p}_real *v, int n)
{{
    int i;
    for (i = 0; i < n; ++i) {{
        v[i] = 0.0{lit};
    }}
}}

static void {p}_copy({p}_real *dst, const {p}_real *src, int n)
{{
    int i;
    for (i = 0; i < n; ++i) {{
        dst[i] = src[i];
    }}
}}

/* ring slot of the integrand k samples back */
static int {p}_slot(const {p}_estimator_t *e, int k)
{{
    return (e->ring + ({P}_N_HIST + 1) - k) % ({P}_N_HIST + 1);
}}

/* first sample of a window: chains and normal equations zero, history f_0 */
static void {p}_begin_window({p}_estimator_t *e, const {p}_real *y, const {p}_real *u)
{{
    const {p}_real *arg[2];
    {p}_real *res[1];
    int k;
    e->bank = 0;
    e->zbank = 0;
    e->ring = 0;
    {p}_zero(e->z[0], {P}_N_Z);
    {p}_zero(e->A[0], {P}_N_A);
    {p}_zero(e->b[0], {P}_N_PARAMS);
    e->c[0] = 0.0{lit};
    for (k = 1; k <= {P}_N_HIST; ++k) {{
        {p}_zero(e->hist[k], {P}_N_Z);
    }}
    arg[0] = y;
    arg[1] = u;
    res[0] = e->hist[0];
    {p}_kernel_init(arg, res);
    e->steps = 0;
    e->since_solve = 0;
    e->window_ready = 0;
    e->rcond = 0.0{lit};   /* the residual stays the last solve's (a closed window's) */
}}

static void {p}_end_window({p}_estimator_t *e)
{{
    if (e->window_ready) {{
        {p}_copy(e->theta_last, e->theta_buf[e->tw], {P}_N_PARAMS);
        e->have_last = 1;
    }}
    e->window_ready = 0;
}}

{solve_loop}static void {p}_solve({p}_estimator_t *e)
{{
    {p}_real *theta = e->theta_buf[1 - e->tw];  /* becomes the estimate if ready */
    {p}_real rcond, residual;
/*SOLVELOOP*/    {p}_solve_blocks(e->A[e->bank], e->b[e->bank], &e->c[e->bank], theta, &rcond, &residual);
/*END SOLVELOOP*//*SOLVEUNROLL*/    const {p}_real *arg[3];
    {p}_real *res[3];
    arg[0] = e->A[e->bank];
    arg[1] = e->b[e->bank];
    arg[2] = &e->c[e->bank];
    res[0] = theta;
    res[1] = &rcond;
    res[2] = &residual;
    {p}_kernel_solve(arg, res);
/*END SOLVEUNROLL*/    e->rcond = rcond;
    e->residual = residual;
    e->since_solve = 0;
    if (rcond > e->min_rcond && {p}_all_finite(theta, {P}_N_PARAMS)) {{
        e->tw = 1 - e->tw;
        e->window_ready = 1;
    }}
}}

/* chains and integrand history at the new sample: advance (or a start-up
 * step), then the normal equations unless still starting */
/*START*/static void {p}_rebuild({p}_estimator_t *e)
{{
    /* every chain rebuilt from the cubic through the window's first four
     * samples; hist holds the level-1 inputs at t0..t3 (copied first: the
     * chain's rebuilt history overwrites them in place) */
    const {p}_real *arg[6];
    {p}_real *res[4];
    {p}_real g[4];
    int c, k;
    for (c = 0; c < {P}_N_CHAINS; ++c) {{
        for (k = 0; k < 4; ++k) {{
            g[k] = e->hist[{p}_slot(e, 3 - k)][c * {P}_N_LEVELS];
            arg[k] = &g[k];
        }}
        arg[4] = &e->h;
        arg[5] = &e->T;
        res[0] = &e->z[e->zbank][c * {P}_N_LEVELS];
        for (k = 0; k < 3; ++k) {{
            res[1 + k] = &e->hist[{p}_slot(e, k)][c * {P}_N_LEVELS];
        }}
        {p}_kernel_rebuild_chain(arg, res);
    }}
}}

/*END START*/{acc_loop}static void {p}_step({p}_estimator_t *e, const {p}_real *y, const {p}_real *u)
{{
    const {p}_real *arg[{P}_N_HIST + 9];   /* the larger of advance and accumulate */
    {p}_real *res[3];
    {p}_real s = ({p}_real)e->steps;
    int next = (e->ring + 1) % ({P}_N_HIST + 1);
    int nb = 1 - e->bank;
    int k;
    arg[0] = e->z[e->zbank];
    res[0] = e->z[1 - e->zbank];
    res[1] = e->hist[next];
/*START*/    if (e->steps < {P}_N_START) {{
        arg[1] = e->hist[e->ring];
        arg[2] = y;
        arg[3] = u;
        arg[4] = &s;
        arg[5] = &e->h;
        arg[6] = &e->T;
        {p}_kernel_start(arg, res);
        e->ring = next;
        e->zbank = 1 - e->zbank;
        e->steps += 1;
        e->since_solve += 1;
        if (e->steps < {P}_N_START) {{
            return;             /* placeholders: the normal equations wait */
        }}
        {p}_rebuild(e);
    }} else
/*END START*/    {{
/*UNROLL*/        for (k = 0; k < {P}_N_HIST; ++k) {{
            arg[1 + k] = e->hist[{p}_slot(e, k)];
        }}
        arg[{P}_N_HIST + 1] = y;
        arg[{P}_N_HIST + 2] = u;
        arg[{P}_N_HIST + 3] = &s;
        arg[{P}_N_HIST + 4] = &e->h;
        arg[{P}_N_HIST + 5] = &e->T;
        {p}_kernel_advance(arg, res);
/*END UNROLL*//*LOOP*/{chain_loop}/*END LOOP*/        e->ring = next;
        e->zbank = 1 - e->zbank;
        e->steps += 1;
        e->since_solve += 1;
    }}
/*ACCLOOP*/    {p}_accumulate(e, e->z[e->zbank], y, u, &s, nb);
/*END ACCLOOP*//*ACCUNROLL*/    arg[0] = e->z[e->zbank];
    arg[1] = e->A[e->bank];
    arg[2] = e->b[e->bank];
    arg[3] = &e->c[e->bank];
    arg[4] = y;
    arg[5] = u;
    arg[6] = &s;
    arg[7] = &e->h;
    arg[8] = &e->T;
    res[0] = e->A[nb];
    res[1] = e->b[nb];
    res[2] = &e->c[nb];
    {p}_kernel_accumulate(arg, res);
/*END ACCUNROLL*/    e->bank = nb;
}}

int {p}_estimator_init({p}_estimator_t *e, {p}_real dt, {p}_real window)
{{
    long steps = 0;
    if (e == 0 || !isfinite(dt) || !isfinite(window) || !(dt > 0.0{lit}) || window < 0.0{lit}) {{
        return {P}_BAD_INPUT;
    }}
    if (window > 0.0{lit}) {{
        {p}_real ratio = window / dt;
        if (!(ratio < 2.0e9{lit})) {{
            return {P}_BAD_INPUT;
        }}
        steps = (long)(ratio + 0.5{lit});
        if (steps < {P}_N_START + 2) {{
            return {P}_BAD_INPUT;
        }}
    }}
    e->dt = dt;
    e->window_steps = steps;
    e->T = window > 0.0{lit} ? window : 1.0{lit};
    e->h = dt / e->T;
    e->min_rcond = ({p}_real){P}_DEFAULT_MIN_RCOND;
    e->hold = 1;
    e->solve_every = {P}_SOLVE_EVERY;
    {p}_estimator_reset(e);
    return {P}_OK;
}}

void {p}_estimator_reset({p}_estimator_t *e)
{{
    if (e == 0) {{
        return;
    }}
    e->started = 0;
    e->restart_pending = 0;
    e->tw = 0;
    e->window_ready = 0;
    e->have_last = 0;
    e->samples = 0;
    e->steps = 0;
    e->since_solve = 0;
    e->rcond = 0.0{lit};
    e->residual = 1.0{lit};
}}

void {p}_estimator_restart({p}_estimator_t *e)
{{
    if (e != 0 && e->started) {{
        e->restart_pending = 1;
    }}
}}

int {p}_estimator_set_min_rcond({p}_estimator_t *e, {p}_real min_rcond)
{{
    if (e == 0 || !(min_rcond > 0.0{lit}) || !(min_rcond < 1.0{lit})) {{
        return {P}_BAD_INPUT;
    }}
    e->min_rcond = min_rcond;
    return {P}_OK;
}}

void {p}_estimator_set_hold({p}_estimator_t *e, int hold)
{{
    if (e != 0) {{
        e->hold = hold != 0;
    }}
}}

static int {p}_status(const {p}_estimator_t *e)
{{
    return (e->window_ready || e->have_last) ? {P}_OK : {P}_NOT_READY;
}}

int {p}_estimator_update({p}_estimator_t *e, const {p}_real y[{P}_N_DOF],
                         const {p}_real u[{P}_N_INPUTS])
{{
    if (e == 0 || y == 0 || u == 0 || !{p}_all_finite(y, {P}_N_DOF)
        || !{p}_all_finite(u, {P}_N_INPUTS)) {{
        return {P}_BAD_INPUT;
    }}
    e->samples += 1;
    if (!e->started || e->restart_pending) {{
        if (e->restart_pending) {{
            {p}_end_window(e);
        }}
        e->started = 1;
        e->restart_pending = 0;
        {p}_begin_window(e, y, u);
        return {p}_status(e);
    }}
    {p}_step(e, y, u);
    if (e->since_solve >= e->solve_every
        || (e->window_steps > 0 && e->steps >= e->window_steps)) {{
        {p}_solve(e);
    }}
    if (e->window_steps > 0 && e->steps >= e->window_steps) {{
        {p}_end_window(e);
        {p}_begin_window(e, y, u);
    }}
    return {p}_status(e);
}}

int {p}_estimator_parameters(const {p}_estimator_t *e, {p}_real theta[{P}_N_PARAMS])
{{
    const {p}_real *src;
    if (e == 0 || theta == 0) {{
        return {P}_BAD_INPUT;
    }}
    if (e->have_last && (e->hold || !e->window_ready)) {{
        src = e->theta_last;
    }} else if (e->window_ready) {{
        src = e->theta_buf[e->tw];
    }} else {{
        return {P}_NOT_READY;
    }}
    {p}_copy(theta, src, {P}_N_PARAMS);
    return {P}_OK;
}}

{p}_real {p}_estimator_rcond(const {p}_estimator_t *e)
{{
    return e == 0 ? 0.0{lit} : e->rcond;
}}

{p}_real {p}_estimator_residual(const {p}_estimator_t *e)
{{
    return e == 0 ? 1.0{lit} : e->residual;
}}
"""
)


def write_vectors(
    path,
    t,
    y,
    u,
    window: float | None = None,
    min_rcond: float = 1e-6,
    hold: bool = True,
    **estimator_kw,
) -> np.ndarray:
    """Run the Python estimator over a record and write what the C replay
    test needs: the samples and, per sample, the status and reported
    estimate, as exact hexadecimal floats.  Returns the reported estimates."""
    from ..identification import AlgebraicEstimator

    est = AlgebraicEstimator(window=window, min_rcond=min_rcond, hold=hold, **estimator_kw)
    est.fit(t, y, u)
    H = est.history_
    dt = est.dt
    with open(path, "w") as fh:
        fh.write(f"msd-vectors 1 {t.size} {y.shape[1]} {u.shape[1]} {est.model.n_params}\n")
        fh.write(
            f"{float(dt).hex()} {float(window or 0.0).hex()} {float(min_rcond).hex()} "
            f"{int(hold)} 1\n"
        )
        for k in range(t.size):
            st = int(H["status"][k])  # the C status code
            th = " ".join("nan" if not np.isfinite(v) else float(v).hex() for v in H["theta"][k])
            fh.write(
                " ".join(float(v).hex() for v in y[k])
                + " "
                + " ".join(float(v).hex() for v in u[k])
                + f" {st} {th}\n"
            )
    return H["theta"]
