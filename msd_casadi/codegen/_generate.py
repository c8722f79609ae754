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
``<prefix>_controller.h/.c``, ``<prefix>_controller_kernels.c``
    The GPI controller, when the model allows it.
``CMakeLists.txt``, ``<prefix>Config.cmake.in``, ``<prefix>.mk``
    Its build: the static library ``<prefix>_module`` (ALIAS
    ``<prefix>::module``) for ``add_subdirectory``, ``cmake --install`` for
    ``find_package(<prefix>)``, and the file list and flags for make.

A file of these names that :func:`generate` did not write is never
overwritten (:class:`msd_casadi.InputError`).

The pipeline has four stages: the kernels (CasADi Functions, and the loop
forms that replace some of them on large models, :func:`build_kernels`),
the description and its hash (:func:`describe`), the files rendered from
``templates/`` (:func:`render_files`), and writing them.

No timestamps: files carry a hash of what they were generated from, so
regenerating the same description gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .._version import __version__
from ..errors import InputError
from ..identification import (
    FLOAT_MAX_WINDOW_STEPS,
    RCOND_GROWTH,
    RCOND_REPLACE_GROWTH,
    RCOND_REPLACE_MIN,
    REJECT_FACTOR,
    REJECT_FLOOR,
    REJECT_MEMORY,
    parameter_bounds,
    regressors_for,
    settings_from,
)
from ..model import Model, chain
from ..status import Status
from ._build import compiler_flags
from ._controller import controller_kernels, controller_sizes
from ._iv import iv_stage_files
from ._kernels import in_place, kernel_sources
from ._layout import template_values
from ._loops import (
    BlockSolve,
    CarriageAccumulate,
    CarriageAdvance,
    LevelRebuild,
    RowAccumulate,
    chain_loop_c,
)
from ._options import CodegenOptions
from ._render import render

__all__ = [
    "generate",
    "GeneratedModule",
    "Kernels",
    "build_kernels",
    "choose_banks",
    "describe",
    "render_files",
]

#: kernels declared by the fixed part of <prefix>_kernels.h
_CORE_KERNELS = ("init", "start", "rebuild_chain", "advance", "integrand", "accumulate", "solve")


@dataclass
class GeneratedModule:
    """What :func:`generate` wrote.

    Parameters
    ----------
    directory : str
        Absolute path of the module's folder.
    prefix, precision : str
        As in :class:`CodegenOptions`.
    files : list of str
        Paths of the files written.
    digest : str
        Hash of the description (16 hex digits), also in every file.
    sizes : dict
        The sizes and settings of ``<prefix>_config.h`` (``N_DOF``, ``N_Z``...).
    functions : dict
        name -> CasADi Function of every generated kernel whose C
        (``<prefix>_kernel_<name>``) takes that Function's arguments: all but
        ``start`` and ``advance`` of a module with the implicit history
        (``CodegenOptions.implicit_newest``), whose C keeps only the history's
        level-1 integrands.
    """

    directory: str
    prefix: str
    precision: str
    files: list[str] = field(default_factory=list)
    digest: str = ""
    sizes: dict = field(default_factory=dict)
    functions: dict = field(default_factory=dict)

    @property
    def sources(self) -> list[str]:
        """The C sources among :attr:`files`."""
        return [f for f in self.files if f.endswith(".c")]


@dataclass
class Kernels:
    """The kernels of a module and the loop forms chosen (:func:`build_kernels`).

    Attributes
    ----------
    reg : Regressors
        The estimator's regressors (kernels, sizes, settings).
    functions : dict
        name -> CasADi Function of the estimator's kernels.
    controller : dict
        name -> CasADi Function of the controller's kernels (empty: none).
    loop_chains : bool
        The chain update is a loop over block kernels.
    chain_loop : str
        Its C (empty when unrolled).
    carriage : CarriageAdvance or None
        The chain update as one kernel looping over the carriages, if used
        (its C replaces the unrolled ``advance``'s, same interface).
    compact : list or None
        Per element of the chains its index in the C's arrays when they
        hold only the active levels (-1: inactive), None when they hold all.
    accumulate : RowAccumulate or None
        The row loop of the normal equations, if used.
    rebuild : LevelRebuild or None
        The start-up's rebuild of a chain as a loop over its levels, if used
        (its C replaces the unrolled ``rebuild_chain``'s, same interface).
    rows : CarriageAccumulate or None
        The normal equations' channels computed in a loop over the carriages,
        if used (its C replaces the unrolled ``accumulate``'s, same interface).
    solve : BlockSolve or None
        The block loops of the solve, if used.
    z_banks, a_banks : int
        Banks of the chains ``z`` and of the normal equations ``A, b, c`` in
        the estimator's struct: 1 when every kernel that updates them was
        checked to do so in place (:func:`choose_banks`), else 2.
    ring : int
        Slots of the integrand history: ``N_HIST`` when the new integrand
        may overwrite the oldest in place, else ``N_HIST + 1``; ``N_HIST - 1``
        with ``implicit``.
    implicit : bool
        The carriage loop recomputes the integrand at the last sample from
        the chains (:meth:`CarriageAdvance.enable_implicit`): the struct keeps
        of it only the level-1 integrand of every chain (``newest``).
    """

    reg: object
    functions: dict
    controller: dict
    loop_chains: bool
    chain_loop: str = ""
    carriage: CarriageAdvance | None = None
    compact: list | None = None
    accumulate: RowAccumulate | None = None
    rows: CarriageAccumulate | None = None
    rebuild: LevelRebuild | None = None
    solve: BlockSolve | None = None
    z_banks: int = 2
    a_banks: int = 2
    ring: int = 0
    implicit: bool = False


def choose_banks(built: Kernels, kernels_c: str, prefix: str) -> None:
    """Set ``built.z_banks`` and ``built.a_banks`` to 1 where the kernels may
    update their state in place (:func:`~msd_casadi.codegen._kernels.in_place`
    on their C): the chain update (``advance`` or the chain loop's block
    kernels, and ``start``) for ``z``, the unrolled ``accumulate`` for ``A``,
    ``b``, ``c`` (its row loop carries partial sums: two banks).
    One bank halves that part of the state and changes no operation.  Also
    sets ``built.ring``, the slots of the integrand history.

    Parameters
    ----------
    built : Kernels
        The kernels (:func:`build_kernels`); changed in place.
    kernels_c : str
        Their C (:func:`~msd_casadi.codegen.kernel_sources`).
    prefix : str
        Prefix of the C symbols.
    """
    fns = built.functions

    def ok(name, pairs):
        return name in fns and in_place(kernels_c, prefix, name, fns[name], pairs)

    z_pair = [("z", "z_next")]
    car = built.carriage.carriage if built.carriage is not None else None
    if built.loop_chains:  # blocks of consecutive chains: each block in place
        z_ok = all(ok(k, z_pair) for k in ("advance_block", "advance_rem") if k in fns)
    elif car is not None:  # carriages: disjoint elements, each carriage in place
        z_ok = in_place(kernels_c, prefix, "advance_carriage", car, z_pair)
    else:
        z_ok = ok("advance", z_pair)
    z_ok = z_ok and ("start" not in fns or ok("start", z_pair))
    built.z_banks = 1 if z_ok else 2
    # the integrand ring: the new sample's slot is the oldest one the chain
    # update reads (f<N_HIST-1>) when it reads each element before writing it;
    # the start-up steps read only f0, the rebuild gets t0 from e->first
    depth = built.reg.depth
    f_pair = [(f"f{depth - 1}", "f_next")]
    if built.loop_chains:
        f_ok = all(ok(k, f_pair) for k in ("advance_block", "advance_rem") if k in fns)
    elif car is not None:
        f_ok = in_place(kernels_c, prefix, "advance_carriage", car, f_pair)
    else:
        f_ok = ok("advance", f_pair)
    if "start" in fns:
        f_ok = f_ok and depth == 3  # the rebuild of templates/estimator.c.in: t0..t3
    built.ring = depth if f_ok else depth + 1
    if built.implicit:  # the loop writes the recomputed sample after its reads
        built.ring = depth - 1
    a_pairs = [("A", "A_next"), ("b", "b_next"), ("c", "c_next")]
    if built.rows is not None:  # the rows' kernel is what updates A, b, c
        a_ok = in_place(kernels_c, prefix, "accumulate_rows", built.rows.rows, a_pairs)
    else:
        a_ok = built.accumulate is None and ok("accumulate", a_pairs)
    built.a_banks = 1 if a_ok else 2


def _check_settings(st, options):
    """Settings the C cannot serve fail before anything is written."""
    if st.method not in ("equation-error", "efficient"):
        raise InputError(
            f"the generated C implements methods 'equation-error' and 'efficient'; method "
            f"{st.method!r} has no C (generate with method='equation-error')"
        )
    if st.method == "efficient" and not st.decimation:
        raise InputError(
            "method 'efficient' in C needs its decimation fixed at generation: decimation=D (--decimation D) "
            "(blocks of D samples, D dt <= 1 ms, D dividing the window's steps; 10 at 10 kHz)"
        )
    if st.forgetting > 0 and options.precision == "float":
        raise InputError(
            f"forgetting = {st.forgetting:g} s needs one unending window, which float modules "
            "refuse (their sums lose accuracy): generate it in double"
        )


def generate(
    model: Model | None = None,
    out_dir: str = "msd_module",
    *,
    dof: int | None = None,
    options: CodegenOptions | None = None,
    settings=None,
    extra_integrations: int | None = None,
    quadrature: str | None = None,
    filter_rate: float | None = None,
    weight_power: float | None = None,
    modulation: str | None = None,
    min_rcond: float | None = None,
    **option_kw,
) -> GeneratedModule:
    """Write the C module of the estimator of a model into a folder.

    The model is ``model``, or the ``dof``-carriage chain.

    Parameters
    ----------
    model : Model, optional
        Any topology; default ``chain(dof)``.
    out_dir : str
        Output folder (created if needed).
    dof : int, optional
        Carriages of the chain, when no model is given.
    options : CodegenOptions, optional
        How to write the module; or give its fields as keywords
        (``precision="float"``, ``prefix="abc"``, ...), not both.
    settings : EstimatorSettings or str, optional
        The estimator's settings or a preset name (default: the default
        preset), as for :class:`msd_casadi.AlgebraicEstimator`.
    extra_integrations, quadrature, filter_rate, weight_power, modulation, min_rcond : optional
        Single fields of ``settings`` (:class:`msd_casadi.EstimatorSettings`);
        ``min_rcond`` is the module's default readiness threshold
        (changeable at run time).
    **option_kw
        Fields of :class:`CodegenOptions`.

    Returns
    -------
    GeneratedModule
        The folder, the files, the description's hash, the sizes and the
        kernels' CasADi Functions.

    Raises
    ------
    msd_casadi.InputError
        A bad option or setting, or a model that does not allow what was
        asked (``controller=True``, ``loop_solve=True``...).

    Examples
    --------
    >>> import os, tempfile
    >>> from msd_casadi.codegen import generate
    >>> with tempfile.TemporaryDirectory() as out:
    ...     mod = generate(dof=2, out_dir=out, precision="float")
    >>> mod.sizes["N_PARAMS"], sorted(os.path.basename(f) for f in mod.sources)
    (7, ['msd_controller.c', 'msd_controller_kernels.c', 'msd_estimator.c', 'msd_kernels.c'])
    """
    if options is None:
        options = CodegenOptions(**option_kw)
    elif option_kw:
        raise InputError(f"give options or their keywords {sorted(option_kw)}, not both")
    if model is None:
        if dof is None:
            raise InputError("generate needs a model or dof")
        model = chain(dof)
    st = settings_from(
        settings,
        extra_integrations=extra_integrations,
        quadrature=quadrature,
        filter_rate=filter_rate,
        weight_power=weight_power,
        modulation=modulation,
        min_rcond=min_rcond,
    )
    _check_settings(st, options)
    reg, lines = _estimator(model, st)
    built = build_kernels(model, reg, options)
    kernels_c = _kernels_c(built, options)
    ctrl_c = (
        kernel_sources(built.controller, options.prefix, options.precision)
        if built.controller
        else ""
    )
    iv_files = None
    if st.method == "efficient":
        iv_files = iv_stage_files(model, st.decimation, options.prefix, options.precision, reg)
    description = describe(model, st, lines, options, built, kernels_c, ctrl_c)
    if iv_files:
        description += "".join(iv_files.values())
    digest = hashlib.sha256(description.encode()).hexdigest()[:16]
    files = render_files(model, st, options, built, digest, kernels_c, ctrl_c, iv_files)
    _refuse_foreign_files(out_dir, files)
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name, text in files.items():
        path = os.path.join(out_dir, name)
        with open(path, "w") as fh:
            fh.write(text)
        written.append(path)
    return GeneratedModule(
        directory=os.path.abspath(out_dir),
        prefix=options.prefix,
        precision=options.precision,
        files=written,
        digest=digest,
        sizes=_sizes(model, built, options),
        functions={**_same_signature(built), **built.controller},
    )


def _same_signature(built) -> dict:
    """The kernels whose C takes their Function's arguments: with the implicit
    history (``implicit_newest``) ``start`` and ``advance`` read and write only
    the level-1 integrands of the last sample (and ``advance`` also the
    recomputed sample), checked against their Functions at generation
    (``CarriageAdvance._check_newest``) and by the replay instead."""
    skip = ("start", "advance") if built.implicit else ()
    return {k: f for k, f in built.functions.items() if k not in skip}


def _kernels_c(built, options) -> str:
    """The estimator kernels' C, the banks chosen (:func:`choose_banks`) and
    the carriage loops' C in place of the unrolled kernels they replace."""
    extra = built.carriage.functions() if built.carriage is not None else {}
    for form in (built.rows, built.rebuild):
        if form is not None:
            extra.update(form.functions())
    kernels_c = kernel_sources(
        {**built.functions, **extra}, options.prefix, options.precision, options.interleave_outputs
    )
    choose_banks(built, kernels_c, options.prefix)
    if built.carriage is not None:  # the loop over the carriages replaces advance's C
        kernels_c = built.carriage.rewrite(kernels_c, options.prefix)
    if built.rows is not None:  # and the loop over the carriages' channels accumulate's
        kernels_c = built.rows.rewrite(kernels_c, options.prefix)
    if built.rebuild is not None:  # the loop over a chain's levels rebuild_chain's
        kernels_c = built.rebuild.rewrite(kernels_c, options.prefix)
    return kernels_c


#: what the first lines of every generated file say (banner.in, banner_hash.in)
_GENERATED_MARK = "Generated by msd_casadi "


def _refuse_foreign_files(out_dir, files) -> None:
    """Raise InputError when a file to be written exists and was not written by
    :func:`generate` (a user's CMakeLists.txt, say): it is never overwritten."""
    for name in files:
        path = os.path.join(out_dir, name)
        if not os.path.lexists(path):
            continue
        if os.path.isdir(path) or os.path.islink(path):
            raise InputError(f"refusing to write {path}: it is a directory or a link")
        with open(path, "rb") as fh:
            head = fh.read(200)
        if _GENERATED_MARK.encode() not in head:
            raise InputError(f"refusing to overwrite {path}: it was not written by msd_casadi")


def _estimator(model, settings):
    """The regressors of the estimator's settings and the settings' lines of
    the description (the same lines as before the settings object: the
    content hash of a description does not change)."""
    reg = regressors_for(model, settings)
    return reg, [
        f"nu={settings.extra_integrations}",
        f"quadrature={settings.quadrature}",
        f"filter_rate={reg.filter_rate!r}",
        f"weight_power={reg.weight_power!r}",
        f"modulation={reg.modulation}",
    ]


def build_kernels(model: Model, reg, options: CodegenOptions) -> Kernels:
    """The kernels of the module: the estimator's Functions, the loop forms that
    replace some of them (by the model's size or as ``options`` ask), and the
    controller's.

    Parameters
    ----------
    model : Model
        The model.
    reg : Regressors
        Its regressors with the estimator's settings.
    options : CodegenOptions
        The loop forms asked for (``None``: by the model's size) and the controller.

    Returns
    -------
    Kernels
        The Functions by kernel name and the loop forms used.

    Raises
    ------
    msd_casadi.InputError
        A loop form or the controller asked for (``True``) that the model does
        not allow.
    """
    prefix = options.prefix
    # sizes at which the loop forms pay (measured on the host, codegen/README.md): the
    # chain update by its active levels, the solve by the unknowns, the rows by the positions
    levels = sum(c[3] for c in reg.chains)
    loop = levels > 96 if options.loop_chains is None else options.loop_chains
    update = ("integrand",) if loop else ("advance",)
    functions = {
        k: reg.kernels[k] for k in ("init", "start", "rebuild_chain", *update) if k in reg.kernels
    }
    built = Kernels(reg, functions, {}, loop)
    if not loop:
        built.carriage = _loop_form(
            "loop_carriages",
            options.loop_carriages,
            True,  # wherever the chain loop is not used: less flash, same operations
            lambda: CarriageAdvance(reg),
        )
        if built.carriage is not None:
            functions["advance_shared"] = built.carriage.shared
    if loop:
        built.chain_loop, blocks = chain_loop_c(
            reg.kernels["integrand"],
            reg.kernels["advance_chain"],
            options.chain_block,
            reg.n_chains,
            reg.levels,
            prefix,
            options.upper,
        )
        functions.update(blocks)
    built.accumulate = _loop_form(
        "loop_accumulate",
        options.loop_accumulate,
        model.n > 48,
        lambda: RowAccumulate(reg, prefix, rows_per_call=options.acc_rows),
    )
    if built.accumulate is not None:
        functions.update(built.accumulate.functions())
    else:
        functions["accumulate"] = reg.kernels["accumulate"]
    _compact(built, options)
    built.implicit = _implicit(built, options)
    built.rows = _carriage_rows(built, options)
    if "rebuild_chain" in functions:
        built.rebuild = _loop_form(
            "loop_rebuild", options.loop_rebuild, True, lambda: LevelRebuild(reg)
        )
    built.solve = _loop_form(
        "loop_solve", options.loop_solve, model.n_params > 37, lambda: BlockSolve(reg, prefix)
    )
    if built.solve is not None:
        functions.update(built.solve.functions())
    else:
        functions["solve"] = reg.kernels["solve"]
    if model.n_signals:  # w(y, y_prev): the chains' inputs after the forces
        functions["signals"] = model.signals
    built.controller = _controller(model, options)
    return built


def _compact(built, options) -> None:
    """The chains without their inactive levels in the C (``built.compact``),
    where the carriage loop is used, the normal equations are unrolled and
    some level is inactive.  The kernels that read or write the chains
    (``init``, ``accumulate``, and ``advance``, ``start`` whose C is the
    carriage loop's) become the same expressions on the active levels, the
    C's interface of each (an inactive level is read by nothing, checked
    here); the carriage loop addresses them directly and the start-up's
    rebuild writes each chain's levels in storage order."""
    asked = options.compact_chains
    car = built.carriage
    possible = car is not None and built.accumulate is None
    if asked is False or (asked is None and not possible):
        return
    if not possible:
        raise InputError("compact_chains needs loop_carriages and the unrolled accumulate")
    index = car.compact_index()
    keep = sorted((j for j, at in enumerate(index) if at >= 0), key=index.__getitem__)
    if len(keep) == len(index):
        return  # every level active: nothing to drop
    # the rebuild writes every level of a chain: the chain stored last must have them all
    last = max(range(len(index)), key=index.__getitem__) // built.reg.levels
    if built.reg.n_start and built.reg.chains[last][3] != built.reg.levels:
        if asked:
            raise InputError("compact_chains: no chain with every level to store last")
        return
    fns = built.functions
    names = [k for k in ("init", "advance", "start", "accumulate") if k in fns]
    compacted = {k: _on_active(fns[k], index, keep) for k in names}
    if any(fn is None for fn in compacted.values()):
        if asked:
            raise InputError("compact_chains: a kernel reads an inactive chain level")
        return
    fns.update(compacted)
    car.compact = index
    built.compact = index


def _implicit(built, options) -> bool:
    """Whether the carriage loop recomputes the integrand at the last sample
    from the chains (``options.implicit_newest`` None or True and
    :meth:`CarriageAdvance.enable_implicit` accepts)."""
    asked = options.implicit_newest
    if asked is False:
        return False
    if built.carriage is not None and built.carriage.enable_implicit():
        return True
    if asked:
        raise InputError(
            "implicit_newest needs loop_carriages, compact_chains and the fourth-order quadrature"
        )
    return False


def _carriage_rows(built, options) -> CarriageAccumulate | None:
    """The channels of the normal equations in a loop over the carriages,
    where the chain update's carriage loop and the unrolled normal equations
    are used (``options.carriage_rows`` None or True) and it reproduces
    ``accumulate`` bit for bit."""
    asked = options.carriage_rows
    if asked is False:
        if options.loop_rows:
            raise InputError("loop_rows needs carriage_rows")
        return None
    if built.carriage is None or built.accumulate is not None:
        if asked:
            raise InputError("carriage_rows needs loop_carriages and the unrolled accumulate")
        return None
    if options.loop_rows and asked is None:
        asked = True
    return _loop_form(
        "carriage_rows",
        asked,
        True,
        lambda: CarriageAccumulate(built.reg, built.carriage, loop_rows=options.loop_rows),
    )


def _is_chain_array(name: str) -> bool:
    """Inputs and outputs holding a value per chain level (z, the integrand samples)."""
    return name in ("z", "z_next", "f_next") or (name[:1] == "f" and name[1:].isdigit())


def _on_active(fn, index, keep):
    """``fn`` with its chain arrays holding only the active levels (in the C's
    order ``index``), or None if it reads an inactive level: the same
    expressions, the inactive levels (always zero) neither read nor written."""
    nz = len(index)
    ins, call, dropped = [], [], []
    for k, name in enumerate(fn.name_in()):
        if _is_chain_array(name) and fn.nnz_in(k) == nz:
            full = ca.SX.sym(name, nz)
            dropped.append(full[[j for j, at in enumerate(index) if at < 0]])
            ins.append(ca.SX.sym(name, len(keep)))
            call.append(full)
        else:
            ins.append(ca.SX.sym(name, fn.sparsity_in(k)))
            call.append(ins[-1])
    outs = fn.call(call)
    if dropped and ca.depends_on(ca.vertcat(*[ca.vec(o) for o in outs]), ca.vertcat(*dropped)):
        return None
    args = []
    for sym, full in zip(ins, call):
        if sym is full:
            args.append(sym)
            continue
        vals = [ca.SX(0)] * nz
        for j in keep:
            vals[j] = sym[index[j]]
        args.append(ca.vertcat(*vals))
    outs = fn.call(args)
    outs = [
        o[keep] if _is_chain_array(nm) and fn.nnz_out(k) == nz else o
        for k, (nm, o) in enumerate(zip(fn.name_out(), outs))
    ]
    return ca.Function(fn.name(), ins, outs, fn.name_in(), fn.name_out())


def _loop_form(name, asked, large, make):
    """The loop form ``make()`` if asked for (or, asked ``None``, if ``large``)
    and applicable; ``asked=True`` and not applicable raises."""
    if not (large if asked is None else asked):
        return None
    form = make()
    if form.ok:
        return form
    if asked:
        raise InputError(f"{name}: not available for this model ({form.why})")
    return None


def _controller(model, options) -> dict:
    """The controller's kernels, or ``{}`` when not written."""
    wanted = options.controller
    if wanted is None:
        B = model.B
        wanted = B.shape[0] == B.shape[1] and abs(np.linalg.det(B)) > 1e-12
    if not wanted:
        return {}
    try:
        return controller_kernels(model, options.integrals)
    except InputError as exc:
        raise InputError(f"no controller for this model ({exc}); use controller=False") from None


def describe(model, settings, lines, options, built, kernels_c, ctrl_c) -> str:
    """The description a module is generated from: what its hash covers.

    Parameters
    ----------
    model : Model
        The model (its stable key).
    settings : EstimatorSettings
        The estimator's settings.
    lines : list of str
        The settings that define the kernels, one ``key=value`` line each.
    options : CodegenOptions
        The options.
    built : Kernels
        The kernels and loop forms used.
    kernels_c, ctrl_c : str
        The kernels' C (estimator, controller).

    Returns
    -------
    str
        One line per item, the versions of CasADi and msd_casadi included:
        the same description always gives the same files.
    """
    o = options
    return "\n".join(
        [
            model.key(),
            *lines,
            f"precision={o.precision}",
            f"prefix={o.prefix}",
            f"solve_every={o.solve_every}",
            f"min_rcond={settings.min_rcond!r}",
            f"loop_chains={built.loop_chains}",
            *(["loop_carriages=True"] if built.carriage is not None else []),
            *(["compact_chains=True"] if built.compact is not None else []),
            *(["implicit_newest=True"] if built.implicit else []),
            *(["carriage_rows=True"] if built.rows is not None else []),
            *(["loop_rebuild=True"] if built.rebuild is not None else []),
            *(["loop_rows=True"] if built.rows is not None and built.rows.loop else []),
            f"loop_accumulate={built.accumulate is not None}",
            f"chain_block={o.chain_block}",
            f"loop_solve={built.solve is not None}",
            f"acc_rows={o.acc_rows}",
            f"banks={built.z_banks},{built.a_banks}",
            f"ring={built.ring}",
            f"size_wrapper={o.size_wrapper}",
            f"interleave_outputs={o.interleave_outputs}",
            f"controller={bool(built.controller)}",
            f"integrals={o.integrals}",
            ctrl_c,
            f"casadi={ca.__version__}",
            f"msd_casadi={__version__}",
            kernels_c,
        ]
    )


def _sizes(model, built, options) -> dict:
    reg = built.reg
    return dict(
        N_DOF=model.n,
        N_INPUTS=model.n_inputs,
        N_SIGNALS=model.n_signals,
        N_CHAIN_INPUTS=reg.n_u,
        N_PARAMS=model.n_params,
        N_Z=reg.n_z if built.compact is None else sum(i >= 0 for i in built.compact),
        N_CHAINS=reg.n_chains,
        N_LEVELS=reg.levels,
        N_HIST=reg.depth,
        N_A=reg.A_sparsity.nnz(),
        N_START=reg.n_start,
        N_RING=built.ring,
        Z_BANKS=built.z_banks,
        A_BANKS=built.a_banks,
        SOLVE_EVERY=options.solve_every,
        FILTER_RATE=repr(reg.filter_rate),
        WEIGHT_POWER=repr(reg.weight_power),
        NU=reg.nu,
        MODULATION=reg.modulation,
    )


def render_files(model, settings, options, built, digest, kernels_c, ctrl_c, iv_files=None) -> dict:
    """The module's files, rendered from ``templates/``.

    Parameters
    ----------
    model : Model
        The model (sizes, parameter names).
    settings : EstimatorSettings
        The estimator's settings (the default readiness threshold).
    options : CodegenOptions
        The options.
    built : Kernels
        The kernels and loop forms (:func:`build_kernels`).
    digest : str
        The description's hash, written into every file.
    kernels_c, ctrl_c : str
        The kernels' C (:func:`~msd_casadi.codegen.kernel_sources`).
    iv_files : dict, optional
        Method "efficient": the IV stage's files (``iv_stage_files``).

    Returns
    -------
    dict
        File name -> text, in the order they are written.
    """
    p = options.prefix
    values = dict(
        p=p,
        P=options.upper,
        real=options.real,
        digest=digest,
        version=__version__,
        version_numeric=".".join(map(str, _version_numbers())),
        version_major=_version_numbers()[0],
        version_minor=_version_numbers()[1],
        version_patch=_version_numbers()[2],
        real_is_float=int(options.precision == "float"),
        casadi=ca.__version__,
        names=", ".join(model.names),
        sensors="".join(model.sensors),
        min_rcond=repr(settings.min_rcond),
        lit="f" if options.precision == "float" else "",
        **_safety_values(model, options),
        **_sizes(model, built, options),
        **(controller_sizes(model, options.integrals) if built.controller else {}),
        **template_values(p, built.z_banks, built.a_banks),
        status_codes=status_codes(options.upper),
        chain_loop=built.chain_loop,
        extra_protos="".join(
            f"void {p}_kernel_{k}(const {p}_real **arg, {p}_real **res);\n"
            for k in built.functions
            if k not in _CORE_KERNELS
        ),
        acc_loop=built.accumulate.c_code(p) if built.accumulate is not None else "",
        solve_loop=built.solve.c_code(p) if built.solve is not None else "",
        **_chain_tables(built),
    )
    flags = dict(
        start=bool(built.reg.n_start),
        loop_chains=built.loop_chains,
        loop_accumulate=built.accumulate is not None,
        loop_solve=built.solve is not None,
        controller=bool(built.controller),
        float=options.precision == "float",
        size_wrapper=options.size_wrapper,
        first=bool(built.reg.n_start) and (built.ring == built.reg.depth or built.implicit),
        implicit=built.implicit,
        signals=bool(model.n_signals),
        compact=built.compact is not None,
        zbanks=built.z_banks > 1,
        abanks=built.a_banks > 1,
        efficient=bool(iv_files),
    )
    names = ["config.h", "kernels.h", "estimator.h", "estimator.c"]
    if built.controller:
        names += ["controller.h", "controller.c"]
    files = {f"{p}_{n}": render(f"{n}.in", values, flags) for n in names}
    head = render("kernels.c.in", values)
    files[f"{p}_kernels.c"] = head + kernels_c
    if built.controller:  # a file of its own: the estimator's size stays measurable alone
        files[f"{p}_controller_kernels.c"] = head + ctrl_c
    files.update(iv_files or {})
    banner = render("banner.in", values)
    files = {name: banner + text for name, text in files.items()}
    files.update(_build_files(p, options, values, list(files)))
    return files


def _chain_tables(built) -> dict:
    """Where the chains start in the C's compacted arrays, in the order they
    are stored (the start-up's rebuild and the window's first inputs), as a
    C initialiser."""
    L, n = built.reg.levels, built.reg.n_chains
    if built.compact is None:
        return dict(chain_at="")
    return dict(chain_at=", ".join(str(a) for a in sorted(built.compact[c * L] for c in range(n))))


def _build_files(p, options, values, names) -> dict:
    """``CMakeLists.txt``, ``<p>Config.cmake.in`` and ``<p>.mk`` of the module
    whose C files are ``names``: its build for CMake (add_subdirectory,
    find_package) and for make, with the flags of ``harness/flags.cmake``."""
    flags = compiler_flags()
    sources = [n for n in names if n.endswith(".c")]
    headers = [n for n in names if n.endswith(".h")]
    single = options.precision == "float"
    values = dict(
        values,
        std_flags=" ".join(flags["MSD_STD_FLAGS"]),
        warnings=" ".join(flags["MSD_WARNINGS"]),
        float_warnings=" ".join(flags["MSD_FLOAT_WARNINGS"]),
        strict_float="".join(f" {f}" for f in flags["MSD_FLOAT_WARNINGS"]) if single else "",
        sources="\n".join(f"    {n}" for n in sources),
        headers="\n".join(f'            "${{CMAKE_CURRENT_SOURCE_DIR}}/{n}"' for n in headers),
        mk_sources=" ".join(f"$({options.upper}_DIR)/{n}" for n in sources),
        mk_headers=" ".join(f"$({options.upper}_DIR)/{n}" for n in headers),
    )
    banner = render("banner_hash.in", values)
    fl = dict(float=single)
    return {
        "CMakeLists.txt": banner + render("CMakeLists.txt.in", values, fl),
        f"{p}Config.cmake.in": banner + render("Config.cmake.in", values),
        f"{p}.mk": banner + render("module.mk.in", values),
    }


def _version_numbers() -> tuple[int, int, int]:
    """major, minor, patch of msd_casadi's version (a suffix such as .dev1 dropped)."""
    m = re.match(r"(\d+)\.(\d+)(?:\.(\d+))?", __version__)
    if not m:  # a bug of the package: _version.py is ours
        raise RuntimeError(f"msd_casadi version {__version__!r} does not start with N.N")
    return int(m.group(1)), int(m.group(2)), int(m.group(3) or 0)


def _safety_values(model, options) -> dict:
    """The readiness floor, the window limit, the flush threshold and the
    table of physical bounds, as values of the templates."""
    single = options.precision == "float"
    lit = "f" if single else ""
    lower, strict = parameter_bounds(model)
    kinds = [0 if not np.isfinite(lo) else (2 if st else 1) for lo, st in zip(lower, strict)]
    return dict(
        RCOND_GROWTH=f"{RCOND_GROWTH:.1e}{lit}",
        RCOND_REPLACE_GROWTH=f"{RCOND_REPLACE_GROWTH:.1e}{lit}",
        RCOND_REPLACE_FLOOR=f"{_replace_floor(single)!r}{lit}",
        REJECT_FACTOR=f"{REJECT_FACTOR!r}{lit}",
        REJECT_MEMORY=str(REJECT_MEMORY),
        REJECT_FLOOR=f"{_reject_floor(single)!r}{lit}",
        eps_macro="FLT_EPSILON" if single else "DBL_EPSILON",
        min_macro="FLT_MIN" if single else "DBL_MIN",
        bits_t="uint32_t" if single else "uint64_t",
        exp_mask="0x7F800000u" if single else "0x7FF0000000000000u",
        exp_low="0x00800000u" if single else "0x0010000000000000u",
        sign_bit="0x80000000u" if single else "0x8000000000000000u",
        MAX_WINDOW_STEPS=str(FLOAT_MAX_WINDOW_STEPS if single else 2**53),
        physical_test=_physical_test(lower, kinds, lit),
        param_bounds=", ".join(map(str, kinds)),
    )


#: Rounding growth of the relative fit residual: noise-free float modules
#: leave up to 6e-6 = 50 eps at a window's end (8 s benchmark), so 1e3 eps
#: keeps a margin of 20 above what rounding alone gives.
REJECT_GROWTH = 1e3


def _eps(single: bool) -> float:
    """Machine epsilon of the module's real type."""
    return float(np.finfo(np.float32 if single else np.float64).eps)


def _replace_floor(single: bool) -> float:
    """rcond above which, without hold, a new window's estimate replaces the
    held one (:data:`msd_casadi.identification.RCOND_REPLACE_FLOOR` in double)."""
    return max(RCOND_REPLACE_MIN, RCOND_REPLACE_GROWTH * _eps(single))


def _reject_floor(single: bool) -> float:
    """Relative residual below which no window is rejected: the model-error
    floor of Python (:data:`msd_casadi.identification.REJECT_FLOOR`), or what
    the working precision resolves when that is coarser (float: 1.2e-4)."""
    return max(REJECT_FLOOR, REJECT_GROWTH * _eps(single))


def _physical_test(lower, kinds, lit) -> str:
    """C statements setting ``bad`` when a parameter is outside its physical
    range: one comparison each, in a loop over each run of at least
    ``_PHYSICAL_RUN`` consecutive parameters with the same bound (the chain:
    the masses, then the dampers and springs), unrolled otherwise."""
    tests = {2: "bad |= !(theta[{i}] > {lo});", 1: "bad |= theta[{i}] < {lo};"}
    runs, lines = [], []
    for i, (lo, kind) in enumerate(zip(lower, kinds)):
        key = (kind, float(lo) if kind else 0.0)
        if runs and runs[-1][0] == key:
            runs[-1][2] = i + 1
        else:
            runs.append([key, i, i + 1])
    for (kind, lo), start, stop in runs:
        if kind == 0:
            continue
        test = tests[kind].replace("{lo}", f"{lo!r}{lit}")
        if stop - start >= _PHYSICAL_RUN:
            lines.append(f"    for (i = {start}; i < {stop}; ++i) {{")
            lines.append("        " + test.format(i="i"))
            lines.append("    }")
        else:
            lines += ["    " + test.format(i=i) for i in range(start, stop)]
    if not lines:
        return "    (void)theta;"
    return "\n".join((["    int i;"] if any("for (" in ln for ln in lines) else []) + lines)


#: The shortest run of parameters with one bound that the physical test loops
#: over (6-DOF float on the Cortex-M4F: 19 comparisons unrolled are 340 B of
#: flash; two loops about 40 B, for about 30 instructions more per new estimate)
_PHYSICAL_RUN = 3


def status_codes(P: str) -> str:
    """The ``#define <P>_<NAME> <code> /**< doc */`` lines of
    :class:`msd_casadi.status.Status`, comments aligned (negative codes in
    parentheses).

    Parameters
    ----------
    P : str
        The macros' prefix (``MSD``).

    Returns
    -------
    str
        One line per status, each ending with a newline.
    """
    items = [(f"{m.name} {m.code if m.code >= 0 else f'({m.code})'}", m.doc) for m in Status]
    width = max(len(text) for text, _ in items) + 2
    return "".join(f"#define {P}_{text.ljust(width)}/**< {doc} */\n" for text, doc in items)
