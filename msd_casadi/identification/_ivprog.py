"""Kernel programs: the efficient method's per-block and per-window work as
calls of small CasADi kernels on one flat workspace.

The efficient method (:mod:`._efficient`) is too large to be one straight-line
Function per step in generated C (at 6 DOF its block step is 44k operations,
its solve 96k and its prefilter 128k: 3 MB of code).  So it is written as a
*program*: a list of calls of small kernels (a matrix-vector product, a
column of the normal equations, a Gram-Schmidt projection, ...), each call
optionally repeated ``count`` times with its arguments at strided offsets of
a workspace of named arrays.  The same program is

* composed (:meth:`Program.function`): one MX Function per step whose nodes
  are the kernels' calls (``map`` for a repeated call), which Python
  evaluates (and compiles); no simplification crosses a kernel's boundary;
* interpreted (:meth:`Program.run`): numerically, call by call, as the
  generated C does it (``msd_casadi.codegen``), for the tests;
* written as tables for the generated C's interpreter.

The operations are the same in the three (the kernels' own), so the C in
double gives Python's numbers bit for bit.  Nothing here is mathematics: the
kernels are the efficient method's expressions, the program only says which
kernel reads and writes which part of the workspace.

Instructions (``Program.code``), each a tuple:

``("call", kernel, count, ins, outs)``
    For ``t`` in ``range(count)``: ``kernel`` on its inputs read at
    ``Ref.at(t)`` (``nnz_in`` consecutive entries each), its outputs written
    at ``Ref.at(t)``.  The inputs of one call are read before its outputs are
    written (the C checks that a kernel writing over its input reads each
    element before writing it).
``("copy", count, dst, src, length)``
    ``length`` entries from ``src.at(t)`` to ``dst.at(t)``.
``("zero", dst, length)``
    ``length`` zeros from ``dst``.
``("squarings", rho, reg, pow2)``
    ``reg = squarings(w[rho])`` (see :func:`._efficient.squarings`) and
    ``w[pow2] = 2^reg``.
``("repeat", reg, body)``
    The instructions ``body`` (a list), ``reg`` times.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["Ref", "Workspace", "Program"]


@dataclass(frozen=True)
class Ref:
    """A place in the workspace: array ``array`` at ``off``, ``stride``
    entries further at each repetition of a call."""

    array: str
    off: int = 0
    stride: int = 0

    def at(self, ws: Workspace, t: int = 0) -> int:
        """The workspace offset of repetition ``t``."""
        return ws.offset[self.array] + self.off + t * self.stride


class Workspace:
    """Named arrays laid out one after the other; ``scratch`` arrays of
    different programs share one region (the programs never run at once)."""

    def __init__(self):
        self.size: dict[str, int] = {}
        self.scratch: dict[str, str] = {}  # array -> the program that owns it
        self.offset: dict[str, int] = {}
        self.length = 0

    def add(self, name: str, size: int, scratch: str | None = None) -> str:
        if name in self.size:
            raise ValueError(f"workspace array {name!r} declared twice")
        self.size[name] = int(size)
        if scratch is not None:
            self.scratch[name] = scratch
        return name

    def layout(self) -> None:
        """Offsets: the persistent arrays first, then one scratch region sized
        for the largest program's scratch."""
        k = 0
        for name, size in self.size.items():
            if name not in self.scratch:
                self.offset[name] = k
                k += size
        base, top = k, k
        for owner in dict.fromkeys(self.scratch.values()):
            j = base
            for name, o in self.scratch.items():
                if o == owner:
                    self.offset[name] = j
                    j += self.size[name]
            top = max(top, j)
        self.length = top

    def slice(self, name: str) -> slice:
        o = self.offset[name]
        return slice(o, o + self.size[name])


class Program:
    """A list of instructions (see the module doc) on a :class:`Workspace`.

    Parameters
    ----------
    ws : Workspace
        The workspace its references name.
    kernels : dict
        Kernel name -> casadi.Function (dense column-vector inputs and
        outputs, no work arrays), shared by the programs of one model.
    """

    def __init__(self, ws: Workspace, kernels: dict):
        self.ws, self.kernels = ws, kernels
        self.code: list = []
        self._stack: list = []

    # -- building ---------------------------------------------------------------
    def call(self, kernel: str, ins, outs, count: int = 1) -> None:
        fn = self.kernels[kernel]
        if len(ins) != fn.n_in() or len(outs) != fn.n_out():
            raise ValueError(f"kernel {kernel}: {len(ins)} inputs / {len(outs)} outputs")
        if count > 1:
            self._independent(fn, kernel, count, ins, outs)
        if count > 0:
            self.code.append(("call", kernel, int(count), tuple(ins), tuple(outs)))

    def _independent(self, fn, kernel, count, ins, outs) -> None:
        """A repeated call's repetitions must not read or write what another
        writes: then all at once (``map``) is the same as one after another (C)."""

        def span(r, t, size):
            a = (r.array, r.off + t * r.stride)
            return {(a[0], a[1] + e) for e in range(size)}

        written = [set().union(*[span(r, t, fn.nnz_out(j)) for j, r in enumerate(outs)])
                   for t in range(count)]  # fmt: skip
        for t in range(count):
            reads = set().union(*[span(r, t, fn.nnz_in(i)) for i, r in enumerate(ins)])
            for u in range(count):
                if u != t and (written[u] & reads or (u > t and written[u] & written[t])):
                    raise ValueError(f"kernel {kernel}: repetitions {t} and {u} overlap")

    def copy(self, dst: Ref, src: Ref, length: int, count: int = 1) -> None:
        if count > 0 and length > 0:
            self.code.append(("copy", int(count), dst, src, int(length)))

    def zero(self, dst: Ref, length: int) -> None:
        if length > 0:
            self.code.append(("zero", dst, int(length)))

    def squarings(self, rho: Ref, reg: str, pow2: Ref) -> None:
        self.code.append(("squarings", rho, reg, pow2))

    def repeat(self, reg: str):
        """Context manager: the instructions added inside run ``reg`` times."""
        prog = self

        class _Body:
            def __enter__(self):
                prog._stack.append(prog.code)
                prog.code = []

            def __exit__(self, *exc):
                body, prog.code = prog.code, prog._stack.pop()
                prog.code.append(("repeat", reg, body))

        return _Body()

    # -- running ------------------------------------------------------------------
    def run(self, w: np.ndarray, regs: dict | None = None, squarings=None) -> dict:
        """Interpret the program on the numeric workspace ``w`` (in place),
        call by call as the generated C does; returns the registers."""
        regs = {} if regs is None else regs
        self._run(self.code, w, regs, squarings)
        return regs

    def _run(self, code, w, regs, squarings) -> None:
        ws = self.ws
        for ins in code:
            op = ins[0]
            if op == "call":
                _, k, count, refs_in, refs_out = ins
                fn = self.kernels[k]
                for t in range(count):
                    args = []
                    for i, r in enumerate(refs_in):
                        a = r.at(ws, t)
                        args.append(w[a : a + fn.nnz_in(i)].copy())
                    res = fn.call(args)
                    for j, r in enumerate(refs_out):
                        a = r.at(ws, t)
                        w[a : a + fn.nnz_out(j)] = np.array(res[j]).ravel()
            elif op == "copy":
                _, count, dst, src, n = ins
                for t in range(count):
                    a, b = dst.at(ws, t), src.at(ws, t)
                    w[a : a + n] = w[b : b + n].copy()
            elif op == "zero":
                a = ins[1].at(ws)
                w[a : a + ins[2]] = 0.0
            elif op == "squarings":
                _, rho, reg, pow2 = ins
                regs[reg] = squarings(float(w[rho.at(ws)]))
                w[pow2.at(ws)] = float(2 ** regs[reg])
            elif op == "repeat":
                for _ in range(int(regs[ins[1]])):
                    self._run(ins[2], w, regs, squarings)
            else:  # pragma: no cover - the builder makes no other
                raise ValueError(f"unknown instruction {op!r}")

    def _compose(self, code, w: dict, regs: dict) -> None:
        """The program on MX arrays ``w`` (name -> MX column, replaced by new
        expressions): each kernel a call node (``map`` for a repeated call),
        so no simplification crosses a kernel's boundary, as in the C."""

        def index(r: Ref, count: int, size: int):
            return [r.off + t * r.stride + e for t in range(count) for e in range(size)]

        def read(r: Ref, count, size):
            x = w[r.array][index(r, count, size)]
            return ca.reshape(x, size, count) if count > 1 else x

        def write(r: Ref, count, size, val):
            x = ca.MX(w[r.array])
            x[index(r, count, size)] = ca.vec(val)
            w[r.array] = x

        for ins in code:
            op = ins[0]
            if op == "call":
                _, k, count, refs_in, refs_out = ins
                fn = self.kernels[k]
                args = [read(r, 1 if r.stride == 0 else count, fn.nnz_in(i))
                        for i, r in enumerate(refs_in)]  # fmt: skip
                if fn.n_in() == 0:
                    res = [ca.repmat(ca.MX(fn()[fn.name_out(j)]), 1, count)
                           for j in range(fn.n_out())]  # fmt: skip
                else:
                    res = (fn.map(count) if count > 1 else fn).call(args)
                for j, r in enumerate(refs_out):
                    write(r, count, fn.nnz_out(j), res[j])
            elif op == "copy":
                _, count, dst, src, n = ins
                write(dst, count, n, read(src, count, n))
            elif op == "zero":
                write(ins[1], 1, ins[2], ca.MX.zeros(ins[2]))
            elif op == "squarings":
                _, _rho, reg, pow2 = ins
                write(pow2, 1, 1, ca.MX(float(2 ** regs[reg])))
            elif op == "repeat":
                for _ in range(int(regs[ins[1]])):
                    self._compose(ins[2], w, regs)

    def function(self, name, inputs: dict, outputs: dict, regs=None, constants=None):
        """The program composed into one Function.

        Parameters
        ----------
        name : str
            The Function's name.
        inputs : dict
            Input name -> list of workspace arrays (concatenated) read at the
            start; every other array starts at 0 (or its ``constants``).
        outputs : dict
            Output name -> list of arrays or ``(array, offset, size)`` parts,
            concatenated, at the end.
        regs : dict, optional
            The registers of ``repeat``/``squarings`` (``repeat`` unrolled, ``squarings`` a constant).
        constants : dict, optional
            Array name -> numeric values it holds from the start.
        """
        ws = self.ws
        w = {a: ca.MX.zeros(k) for a, k in ws.size.items()}
        for a, vals in (constants or {}).items():
            w[a] = ca.MX(ca.DM(np.asarray(vals, dtype=float)))
        syms = []
        for nm, arrays in inputs.items():
            s = ca.MX.sym(nm, sum(ws.size[a] for a in arrays))
            k = 0
            for a in arrays:
                w[a] = s[k : k + ws.size[a]]
                k += ws.size[a]
            syms.append(s)
        self._compose(self.code, w, dict(regs or {}))
        outs = []
        for parts in outputs.values():
            elems = []
            for part in parts:
                a, off, size = (part, 0, ws.size[part]) if isinstance(part, str) else part
                elems.append(w[a][off : off + size])
            outs.append(ca.vertcat(*elems))
        return ca.Function(name, syms, outs, list(inputs), list(outputs))
