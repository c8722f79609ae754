"""Where the estimator wrapper keeps what its kernels read and write.

``<prefix>_estimator_t`` (``templates/estimator.h.in``) holds the integral
chains ``z`` (current bank: ``e->zbank``) and the normal equations ``A``,
``b``, ``c`` (current bank: ``e->bank``), each in ``<P>_Z_BANKS`` /
``<P>_A_BANKS`` banks: one when the kernel that updates them was checked to
do so in place (:func:`~msd_casadi.codegen._kernels.in_place`; the bank index
is then always 0), two otherwise (the loop forms), and a ring of integrand
samples ``hist`` (the latest at ``e->ring``; ``<prefix>_slot(e, k)`` is the
slot ``k`` samples back).  The wrapper (``templates/estimator.c.in``) and the
loop forms (:mod:`._loops`) pass these to the kernels through the C
expressions below, keyed by the kernels' input and output names: one table,
so that the two cannot disagree on where a bank lives.

The expressions are valid inside ``<prefix>_step`` (and the other helpers of
the wrapper): ``e`` is the estimator, ``y`` and ``u`` the sample, ``s`` the
sample count as a real, ``nb`` the bank being written and ``next`` the ring
slot the new integrand goes to.
"""

from __future__ import annotations

__all__ = ["ARGS", "RESULTS", "integrand", "template_values"]

#: kernel inputs by name: the state after the last sample, the sample, the scalars
ARGS = {
    "z": "e->z[e->zbank]",  # integral chains
    "A": "e->A[e->bank]",  # normal matrix (upper-triangle nonzeros)
    "b": "e->b[e->bank]",  # right-hand side
    "c": "&e->c[e->bank]",  # integral of |Q|^2
    "f0": "e->hist[e->ring]",  # integrand at the last sample
    "x": "y",  # positions of the new sample
    "u": "u",  # forces of the new sample
    "s": "&s",  # samples since the window's start
    "h": "&e->h",  # normalised time step dt / T
    "T": "&e->T",  # window length (s; 1 for a single window)
}

#: kernel outputs by name: the state after the new sample, with two banks
#: (the loop forms of :mod:`._loops` always have two)
RESULTS = {
    "z_next": "e->z[1 - e->zbank]",
    "f_next": "e->hist[next]",
    "A_next": "e->A[nb]",
    "b_next": "e->b[nb]",
    "c_next": "&e->c[nb]",
}


def integrand(prefix: str, back: str) -> str:
    """C of the integrand ``back`` samples before the last (a C expression)."""
    return f"e->hist[{prefix}_slot(e, {back})]"


def template_values(prefix: str, z_banks: int = 2, a_banks: int = 2) -> dict:
    """The table as values of ``templates/estimator.c.in``: with one bank of
    ``z`` (or of ``A``, ``b``, ``c``) the wrapper addresses bank 0 itself,
    with two the current one (the loop forms of :mod:`._loops` use the
    table above: their bank index is then 0)."""
    P = prefix.upper()
    values = {
        **ARGS,
        **RESULTS,
        "z_next": f"e->z[{P}_Z_BANKS - 1 - e->zbank]",
        "f_k": integrand(prefix, "k"),
        "f_3_minus_k": integrand(prefix, "3 - k"),
    }
    if z_banks == 1:
        values.update(z="e->z[0]", z_next="e->z[0]")
    if a_banks == 1:
        values.update(
            A="e->A[0]",
            b="e->b[0]",
            c="&e->c[0]",
            A_next="e->A[0]",
            b_next="e->b[0]",
            c_next="&e->c[0]",
        )
    return values
