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
from ..identification import DEFAULTS, _regressors, check_settings
from ..model import Model, chain
from ..status import Status
from ._controller import controller_kernels, controller_sizes
from ._layout import template_values
from ._loops import BlockSolve, RowAccumulate, chain_loop_c
from ._render import render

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
    extra_integrations: int | None = None,
    quadrature: str = "am4",
    filter_rate: float | None = None,
    weight_power: float | None = None,
    modulation: str | None = None,
    min_rcond: float = 1e-6,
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
    extra_integrations, quadrature, filter_rate, weight_power, modulation :
        As for :class:`msd_casadi.AlgebraicEstimator` (same defaults,
        ``msd_casadi.identification.DEFAULTS``).
    min_rcond : float
        Default readiness threshold (changeable at run time).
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
    cfg = dict(DEFAULTS)
    for key, val in (
        ("extra_integrations", extra_integrations),
        ("filter_rate", filter_rate),
        ("weight_power", weight_power),
        ("modulation", modulation),
    ):
        if val is not None:
            cfg[key] = val
    extra_integrations = cfg["extra_integrations"]
    check_settings(
        extra_integrations, quadrature, cfg["filter_rate"], cfg["weight_power"], cfg["modulation"]
    )
    reg = _regressors(
        model,
        int(extra_integrations),
        quadrature,
        float(cfg["filter_rate"]),
        float(cfg["weight_power"]),
        cfg["modulation"],
    )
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
    values = dict(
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
        **template_values(prefix),
        status_codes=status_codes(P),
        chain_loop=chain_loop,
        extra_protos=extra_protos,
        acc_loop=loop_acc.c_code(prefix) if loop_acc is not None else "",
        solve_loop=block_solve.c_code(prefix) if block_solve is not None else "",
    )
    flags = dict(
        start=bool(reg.n_start),
        loop_chains=loop,
        loop_accumulate=loop_acc is not None,
        loop_solve=block_solve is not None,
        controller=bool(controller),
    )
    banner = render("banner.in", values)
    files = {
        f"{prefix}_config.h": render("config.h.in", values),
        f"{prefix}_kernels.h": render("kernels.h.in", values, flags),
        f"{prefix}_estimator.h": render("estimator.h.in", values),
        f"{prefix}_estimator.c": render("estimator.c.in", values, flags),
    }
    if controller:
        files[f"{prefix}_controller.h"] = render("controller.h.in", values)
        files[f"{prefix}_controller.c"] = render("controller.c.in", values)
    head = render("kernels.c.in", values)
    files[f"{prefix}_kernels.c"] = head + kernels
    if controller:  # a file of its own: the estimator's size stays measurable alone
        files[f"{prefix}_controller_kernels.c"] = head + ctrl_kernels
    written = [_write(out_dir, name, banner + text) for name, text in files.items()]
    return GeneratedModule(
        directory=os.path.abspath(out_dir),
        prefix=prefix,
        precision=precision,
        files=written,
        digest=digest,
        sizes=sizes,
        functions={**functions, **ctrl_functions},
    )


def status_codes(P: str) -> str:
    """The ``#define <P>_<NAME> <code> /**< doc */`` lines of :class:`msd_casadi.status.Status`,
    comments aligned (negative codes in parentheses)."""
    items = [(f"{m.name} {m.code if m.code >= 0 else f'({m.code})'}", m.doc) for m in Status]
    width = max(len(text) for text, _ in items) + 2
    return "".join(f"#define {P}_{text.ljust(width)}/**< {doc} */\n" for text, doc in items)


def _write(out_dir, name, text):
    path = os.path.join(out_dir, name)
    with open(path, "w") as fh:
        fh.write(text)
    return path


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
    from ..identification import READY, AlgebraicEstimator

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
            st = 0 if H["status"][k] == READY else 1
            th = " ".join("nan" if not np.isfinite(v) else float(v).hex() for v in H["theta"][k])
            fh.write(
                " ".join(float(v).hex() for v in y[k])
                + " "
                + " ".join(float(v).hex() for v in u[k])
                + f" {st} {th}\n"
            )
    return H["theta"]
