"""The options of the C generation: one frozen object, checked once."""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..errors import InputError

__all__ = ["CodegenOptions"]

_PREFIX_RE = re.compile(r"[a-z][a-z0-9_]{0,15}")


@dataclass(frozen=True)
class CodegenOptions:
    """How :func:`~msd_casadi.codegen.generate` writes a C module.

    Everything but the model and the estimator's settings.

    Checked when made (:class:`msd_casadi.InputError` naming the problem);
    integer fields are stored as ``int``.  The ``None`` defaults choose by
    the model's size, at the sizes where the loop forms pay (measured on the
    host, ``codegen/README.md``).

    Parameters
    ----------
    precision : {"double", "float"}
        ``<prefix>_real``.  The float module contains no double-precision
        operation (literals are suffixed, no libm calls).
    prefix : str
        Prefix of every exported symbol and file: a lower-case C identifier
        of at most 16 characters.
    solve_every : int
        Solve the normal equations every K samples (and at window ends);
        the default 1 matches the Python estimator sample for sample.
    loop_chains : bool, optional
        Update the integral chains in a loop over one generated per-chain
        kernel instead of one unrolled kernel.  Unrolled is faster while the
        code fits the instruction cache; the loop keeps the code size
        independent of the model size.  Default: loop above 96 chain levels
        in all (above 12 carriages for the chain).
    chain_block : int
        With ``loop_chains``: chains per call of the generated chain kernel.
    loop_carriages : bool, optional
        Without ``loop_chains``: the chain update as one kernel that runs one
        carriage's chains in a loop over the carriages
        (:class:`~msd_casadi.codegen.CarriageAdvance`), the modulation's
        factors computed once per sample; the same operations as the
        unrolled kernel (checked bit for bit at generation).  Needs one chain
        of every kind per carriage (the chain model, every carriage forced).
        Default: used whenever ``loop_chains`` is not and the model allows it
        (6-DOF float on the Cortex-M4F: 4,056 B less flash, 79 instructions
        more per update); ``True`` raises if the model does not allow it.
    compact_chains : bool, optional
        With the carriage loop and the unrolled normal equations: the C's
        chains and integrand ring hold only the active levels (the filtered
        layouts' force and plain position chains use 3 of their 4), the
        kernels address them directly; no operation changes.  6-DOF float:
        192 B less state.  Default: wherever possible.
    implicit_newest : bool, optional
        With the compacted chains and the fourth-order quadrature: the
        integrand at the last sample is kept only at each chain's first
        level; the carriage loop recomputes the other levels from the chains
        (``z[j-1] - l T z[j]``, what the chain update stored: checked at
        generation) and stores them where the oldest sample was, so the ring
        keeps ``N_HIST - 1`` whole samples.  No operation of the estimate
        changes.  6-DOF float: 168 B less state.  Default: wherever possible.
    carriage_rows : bool, optional
        With the carriage loop and the unrolled normal equations: the
        regressor's channels (the row of each carriage) computed in a loop
        over the carriages, the values they share once per sample, the
        rows' products and sums straight-line
        (:class:`~msd_casadi.codegen.CarriageAccumulate`); the same
        operations as the unrolled kernel (checked bit for bit at
        generation).  Default: wherever possible.
    loop_rows : bool, optional
        With ``carriage_rows``: the rows of the normal equations that have
        one shape (their entries of ``A`` and ``b`` and their channels at
        constant steps: the chain's interior carriages) added in a loop over
        one row's code, the terms an entry gets from two rows carried from
        one to the next (:class:`~msd_casadi.codegen.RowsLoop`); the first
        and last rows straight-line.  The same operations (checked bit for
        bit at generation).  Default: wherever possible; ``True`` raises if
        the structure does not allow it.
    loop_rebuild : bool, optional
        The start-up's rebuild of each chain (fourth-order quadrature) as a
        loop over its levels (:class:`~msd_casadi.codegen.LevelRebuild`):
        the same operations (checked bit for bit at generation), the values
        the levels share computed once per chain.  Default: wherever the
        quadrature has a start-up.
    loop_accumulate : bool, optional
        Update the normal equations in a loop over the rows of the regressor
        instead of one unrolled kernel: row kernels derived from the
        regressor and from the accumulate kernel's own expression (its scale
        factor), ``acc_rows`` consecutive rows of one class composed per
        kernel call; each call adds its rows' terms to the partial sums of
        the rows before (in row order, as the unrolled kernel adds them) and
        finishes the entries no later row touches.  Arrays are passed as
        pointers to contiguous runs or through small buffers, with index
        tables computed at generation.  Used only if it reproduces the
        unrolled kernel bit for bit on random inputs (checked at generation)
        and the rows fall into at most 8 runs of identical rows (the chain:
        3).  Default: above 48 positions (rows of the regressor; 48 carriages
        for the chain), where the unrolled kernel no longer fits the
        instruction cache; ``True`` raises if the structure does not allow it.
    acc_rows : int
        With ``loop_accumulate``: rows per kernel call.
    loop_solve : bool, optional
        Solve the normal equations by loops over block kernels instead of
        one straight-line kernel: the same operations (CasADi's LDL^T on its
        ordering, the substitutions, the pivot figure and residual of
        ``identification._normal.solve_expression``) traced ``q`` pivots at a time, blocks
        with the same trace sharing one generated kernel, index tables in
        the C.  Needs a periodic structure (the chain: 3 runs of blocks);
        checked bit for bit against the straight-line kernel at generation.
        Blocks are a multiple of the structure's period near 18 pivots.
        Default: above 37 unknowns (12 carriages for the chain), when the
        structure allows it; ``True`` raises if it does not.
    controller : bool, optional
        Also write ``<prefix>_controller.h/.c``, the GPI controller of
        :func:`msd_casadi.control.gpi_function` with ``integrals`` integrals
        of the tracking error.  It needs the positions to be flat outputs
        (square, invertible B); default: write it when they are.
    integrals : int
        Integrals of the tracking error in the controller (>= 1).
    size_wrapper : bool
        Compile ``<prefix>_estimator.c`` (the wrapper, not the kernels) for
        size with gcc (``#pragma GCC optimize("Os")`` in the file; other
        compilers use the build's flags).  On the Cortex-M4F, 6-DOF float:
        386 B less flash and 8 B less stack, 10 instructions more per update
        (``codegen/README.md``, "Size").
    interleave_outputs : bool
        Generate the kernels whose outputs have one size (the chain update's
        ``z_next``, ``f_next``) with their elements computed in interleaved
        order (:func:`~msd_casadi.codegen.kernel_sources`): the same
        operations without the register spills of keeping every ``z_next``
        live until the ``f_next`` part (6-DOF float, Cortex-M4F: 1,480 B less
        flash, 187 instructions less per update, the chain kernel's stack
        360 -> 32 B).

    Examples
    --------
    >>> from msd_casadi.codegen import CodegenOptions
    >>> CodegenOptions(precision="float", prefix="axis").real
    'float'
    >>> CodegenOptions(prefix="Axis")
    Traceback (most recent call last):
    ...
    msd_casadi.errors.InputError: prefix must be a lower-case C identifier of at most 16 characters, got 'Axis'
    """

    precision: str = "double"
    prefix: str = "msd"
    solve_every: int = 1
    loop_chains: bool | None = None
    chain_block: int = 16
    loop_carriages: bool | None = None
    compact_chains: bool | None = None
    implicit_newest: bool | None = None
    carriage_rows: bool | None = None
    loop_rows: bool | None = None
    loop_rebuild: bool | None = None
    loop_accumulate: bool | None = None
    acc_rows: int = 8
    loop_solve: bool | None = None
    controller: bool | None = None
    integrals: int = 1
    size_wrapper: bool = True
    interleave_outputs: bool = True

    def __post_init__(self):
        if self.precision not in ("double", "float"):
            raise InputError(f"precision must be 'double' or 'float', got {self.precision!r}")
        if not isinstance(self.prefix, str) or not _PREFIX_RE.fullmatch(self.prefix):
            raise InputError(
                "prefix must be a lower-case C identifier of at most 16 characters, "
                f"got {self.prefix!r}"
            )
        for name in ("solve_every", "chain_block", "acc_rows", "integrals"):
            object.__setattr__(self, name, _count(name, getattr(self, name)))
        for name in ("size_wrapper", "interleave_outputs"):
            if not _is_bool(getattr(self, name)):
                raise InputError(f"{name} must be True or False, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        for name in (
            "loop_chains",
            "loop_carriages",
            "compact_chains",
            "implicit_newest",
            "carriage_rows",
            "loop_rows",
            "loop_rebuild",
            "loop_accumulate",
            "loop_solve",
            "controller",
        ):
            value = getattr(self, name)
            if value is None:
                continue
            if not _is_bool(value):
                raise InputError(f"{name} must be True, False or None, got {value!r}")
            object.__setattr__(self, name, bool(value))

    @property
    def real(self) -> str:
        """The C type of ``<prefix>_real``."""
        return self.precision

    @property
    def upper(self) -> str:
        """The prefix of the macros (``MSD``)."""
        return self.prefix.upper()


def _is_bool(value) -> bool:
    try:
        return bool(value in (True, False))
    except (TypeError, ValueError):  # arrays
        return False


def _count(name, value) -> int:
    """``value`` as an integer >= 1 (integral floats and bools accepted, as ``int()`` does)."""
    try:
        ok = int(value) == value and value >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)
