"""Batch evaluation of the estimator: blocks of samples through one CasADi
Function (``mapaccum`` of the per-sample step), evaluated by CasADi's virtual
machine or compiled just in time."""

from __future__ import annotations

import functools
import tempfile
import warnings

import casadi as ca
import numpy as np

from ..toolchain import c_compiler
from ._regressors import Regressors

__all__ = ["BLOCK", "BlockRunner", "block_function", "live_block_function"]

#: Samples per call of the compiled batch function.
BLOCK = 1024


_BLOCK_CACHE: dict = {}


class BlockRunner:
    """Evaluates a block Function through CasADi's buffer interface: inputs
    and outputs are numpy arrays passed without conversion (a (K, n) row-major
    block of samples is the (n, K) column-major matrix CasADi expects)."""

    def __init__(self, fn, reg, n, m, block=BLOCK):
        K, p = block, reg.model.n_params
        self.K = K
        self.reg = reg
        self.S = np.zeros(reg.n_state)
        self.X, self.U = np.zeros((K, n)), np.zeros((K, m))
        self.s, self.h, self.T = np.zeros(K), np.zeros(1), np.zeros(1)
        self.S_next = np.zeros(reg.n_state)
        self.theta, self.rcond, self.resid = np.zeros((K, p)), np.zeros(K), np.zeros(K)
        args = [self.S, self.X, self.U, self.s, self.h, self.T]
        self.live = None
        if fn.n_in() == 7:  # a block Function: its steps past the samples keep the state
            self.live = np.zeros(K)
            args.append(self.live)
        self.buf, self._eval = fn.buffer()
        for i, a in enumerate(args):
            self.buf.set_arg(i, memoryview(a))
        for i, r in enumerate((self.S_next, self.theta, self.rcond, self.resid)):
            self.buf.set_res(i, memoryview(r))

    def __call__(self, S, y, u, s0, h, T):
        """Steps s0, s0 + 1, ... over the samples y, u (at most K of them);
        returns the state after the last sample's step and per-sample theta,
        rcond, residual (copies).  Fewer than K samples (the last block of a
        window or record) go through the same Function, padded with zeros:
        its steps past the last sample leave the state as it was (``live``),
        so the final state is exactly that of the last sample."""
        K = y.shape[0]
        if K > self.K or (K < self.K and self.live is None):
            raise ValueError(f"a block of {K} samples for a Function of {self.K}")
        self.S[:] = S
        self.X[:K], self.U[:K] = y, u
        self.X[K:], self.U[K:] = 0.0, 0.0
        self.s[:] = np.arange(s0, s0 + self.K)
        self.h[0], self.T[0] = h, T
        if self.live is not None:
            self.live[:K], self.live[K:] = 1.0, 0.0
        self._eval()
        return (
            self.S_next.copy(),
            self.theta[:K].copy(),
            self.rcond[:K].copy(),
            self.resid[:K].copy(),
        )


def block_function(reg: Regressors, K: int, jit: bool) -> ca.Function:
    """``K`` samples of ``step_solve`` as one Function:
    ``(S, X[n x K], U[m x K], s[1 x K], h, T, live[1 x K]) -> (S_K, theta[p x K],
    rcond[1 x K], residual[1 x K])``; a step whose ``live`` is 0 leaves the
    state unchanged (a selection, not arithmetic: the state stays bit for bit
    that of the last live step), so one compiled Function serves blocks of
    any length up to K."""
    key = (id(reg), K, jit)
    fn = _BLOCK_CACHE.get(key)
    if fn is not None:
        return fn
    n, m = reg.model.n, reg.n_u
    S = ca.MX.sym("S", reg.n_state)
    X, U = ca.MX.sym("X", n, K), ca.MX.sym("U", m, K)
    s, h, T = ca.MX.sym("s", 1, K), ca.MX.sym("h"), ca.MX.sym("T")
    live = ca.MX.sym("live", 1, K)
    S_all, th, rc, rs = _live_step(reg).mapaccum(K)(
        S, X, U, s, ca.repmat(h, 1, K), ca.repmat(T, 1, K), live
    )
    fn = _compiled(
        f"msd_est_block{K}",
        [S, X, U, s, h, T, live],
        [S_all[:, -1], th, rc, rs],
        ["S", "X", "U", "s", "h", "T", "live"],
        ["S_next", "theta", "rcond", "residual"],
        jit,
    )
    _BLOCK_CACHE[key] = fn
    return fn


def _live_step(reg_or_fn) -> ca.Function:
    """``step_solve`` (or a Function whose first input and output are the
    state) with a last input ``live``: 0 keeps the state."""
    f = reg_or_fn.step_solve if isinstance(reg_or_fn, Regressors) else reg_or_fn
    ins = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    live = ca.MX.sym("live")
    outs = f(*ins)
    outs = list(outs) if isinstance(outs, (list, tuple)) else [outs]
    return ca.Function(
        f"{f.name()}_live",
        [*ins, live],
        [ca.if_else(live, outs[0], ins[0]), *outs[1:]],
        [*f.name_in(), "live"],
        f.name_out(),
    )


def _compiled(name, ins, outs, names_in, names_out, jit: bool) -> ca.Function:
    """A Function of MX expressions, compiled just in time with the system C
    compiler when ``jit`` (CasADi's VM if compilation fails, with a warning)."""
    opts = {}
    if jit:
        opts = {
            "jit": True,
            "compiler": "shell",
            "jit_cleanup": True,
            "jit_name": name.replace("_est_block", "_block"),
            "jit_options": {
                "compiler": c_compiler(),
                "flags": ["-O2"],
                "verbose": False,
                "directory": _jit_dir(),
            },
        }
    try:
        return ca.Function(name, ins, outs, names_in, names_out, opts)
    except RuntimeError as exc:  # compiler present but failing: use the VM
        warnings.warn(
            f"JIT compilation failed, using CasADi's VM ({exc})", RuntimeWarning, stacklevel=3
        )
        return ca.Function(name, ins, outs, names_in, names_out)


def live_block_function(step: ca.Function, K: int, jit: bool, name: str) -> ca.Function:
    """``K`` samples of a per-sample ``step(S, y, u, P) -> S_next`` as one
    Function ``(S, Y[n x K], U[m x K], P, live[1 x K]) -> S_K``: ``P`` is
    the same at every sample, and a step whose ``live`` is 0 leaves the state
    unchanged (see :func:`block_function`).

    Parameters
    ----------
    step : casadi.Function
        The per-sample step; its first input and output are the state.
    K : int
        Samples per call.
    jit : bool
        Compile just in time (when a C compiler is found).
    name : str
        Prefix of the Function's name.

    Returns
    -------
    casadi.Function
        The block Function (cached per step, K and jit).
    """
    key = (id(step), K, jit and c_compiler() is not None)
    fn = _BLOCK_CACHE.get(key)
    if fn is not None:
        return fn
    S = ca.MX.sym("S", step.sparsity_in(0))
    Y = ca.MX.sym("Y", step.size1_in(1), K)
    U = ca.MX.sym("U", step.size1_in(2), K)
    P = ca.MX.sym("P", step.sparsity_in(3))
    live = ca.MX.sym("live", 1, K)
    S_all = _live_step(step).mapaccum(K)(S, Y, U, ca.repmat(P, 1, K), live)
    fn = _compiled(
        f"{name}_block{K}",
        [S, Y, U, P, live],
        [S_all[:, -1]],
        ["S", "Y", "U", "P", "live"],
        ["S_next"],
        key[2],
    )
    _BLOCK_CACHE[key] = fn
    _KEEP.append(step)  # the key holds its id: keep it alive
    return fn


_KEEP: list = []


@functools.lru_cache(maxsize=1)
def _jit_dir():
    """A private folder for the just-in-time compiler's files (never the
    working directory)."""
    return tempfile.mkdtemp(prefix="msd_casadi_jit_")
