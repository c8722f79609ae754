"""The GPI controller as static-memory C (``<prefix>_controller.h/.c``).

Kernels: ``msd_gpi_core`` and ``msd_gpi_shift`` of :mod:`msd_casadi.control`
(the step and the bumpless transfer of ``msd_gpi_step`` and
``msd_gpi_transfer`` without their per-input finiteness tests, which the
wrapper makes with one loop), and one rest-to-rest reference segment whose
polynomial is :data:`msd_casadi.plant.PSI` (the same coefficients the
Python reference evaluates).  The wrapper keeps the controller state, the
parameters, the gains and up to ``MAX_SEGMENTS`` reference segments per
channel in a caller-owned ``<prefix>_controller_t``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..control import gpi_core_function, gpi_function, gpi_shift_function
from ..plant import PSI

MAX_SEGMENTS = 8


def reference_segment_function() -> ca.Function:
    """The reference-segment kernel of the controller module.

    Returns
    -------
    casadi.Function
        ``msd_kernel_ref_segment(t, t_start, t_end, delta) -> r, dr, ddr``:
        the increment ``delta * psi(s)``, ``s = (t - t_start) / (t_end -
        t_start)`` clipped to [0, 1], and its first two time derivatives
        (``psi``: :data:`msd_casadi.plant.PSI`, by Horner's rule).
    """
    t, t0, t1, d = (ca.SX.sym(nm) for nm in ("t", "t_start", "t_end", "delta"))
    T = t1 - t0
    s = (t - t0) / T
    inside = ca.logic_and(s > 0, s < 1)
    coef = [np.asarray(PSI, dtype=float)]
    for _ in range(2):
        coef.append(np.polynomial.polynomial.polyder(coef[-1]))

    def horner(c):
        acc = ca.SX(0)
        for a in c[::-1]:
            acc = acc * s + float(a)
        return acc

    r = d * ca.if_else(s >= 1, 1, ca.if_else(inside, horner(coef[0]), 0))
    dr = d * ca.if_else(inside, horner(coef[1]), 0) / T
    ddr = d * ca.if_else(inside, horner(coef[2]), 0) / (T * T)
    return ca.Function(
        "msd_kernel_ref_segment",
        [t, t0, t1, d],
        [r, dr, ddr],
        ["t", "t_start", "t_end", "delta"],
        ["r", "dr", "ddr"],
    )


def controller_kernels(model, integrals: int = 1) -> dict:
    """The kernels of the controller module.

    Parameters
    ----------
    model : Model
        The model; its positions must be flat outputs (square, invertible B).
    integrals : int
        Integrals of the tracking error.

    Returns
    -------
    dict
        ``gpi_core``, ``gpi_shift`` (:func:`msd_casadi.control.gpi_core_function`,
        :func:`msd_casadi.control.gpi_shift_function`; the transfer is two
        core steps and the shift) and ``ref_segment``
        (:func:`reference_segment_function`), as CasADi Functions.

    Raises
    ------
    msd_casadi.InputError
        The model's positions are not flat outputs.
    """
    return {
        "gpi_core": gpi_core_function(model, integrals),
        "gpi_shift": gpi_shift_function(model, integrals),
        "ref_segment": reference_segment_function(),
    }


def controller_sizes(model, integrals: int = 1) -> dict:
    """The sizes of ``<prefix>_controller.h``.

    Parameters
    ----------
    model : Model
        The model (flat outputs).
    integrals : int
        Integrals of the tracking error.

    Returns
    -------
    dict
        ``CTRL_N_XI`` (controller states), ``CTRL_ORDER`` (``integrals + 2``),
        ``CTRL_N_GAINS`` and ``MAX_SEGMENTS`` (reference segments per channel).
    """
    step = gpi_function(model, integrals)
    return dict(
        CTRL_N_XI=step.nnz_in(0),
        CTRL_ORDER=integrals + 2,
        CTRL_N_GAINS=step.nnz_in(7),
        MAX_SEGMENTS=MAX_SEGMENTS,
    )
