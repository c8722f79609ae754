"""The GPI controller as static-memory C (``<prefix>_controller.h/.c``).

Kernels: ``msd_gpi_step`` and ``msd_gpi_transfer`` of
:mod:`msd_casadi.control`, and one rest-to-rest reference segment whose
polynomial is :data:`msd_casadi.plant.PSI` (the same coefficients the
Python reference evaluates).  The wrapper keeps the controller state, the
parameters, the gains and up to ``MAX_SEGMENTS`` reference segments per
channel in a caller-owned ``<prefix>_controller_t``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..control import gpi_function, gpi_transfer_function
from ..plant import PSI

MAX_SEGMENTS = 8


def reference_segment_function() -> ca.Function:
    """``msd_ref_segment(t, t_start, t_end, delta) -> r, dr, ddr``: the
    increment ``delta * psi(s)``, ``s = (t - t_start) / (t_end - t_start)``
    clipped to [0, 1], and its first two time derivatives."""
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
    return {
        "gpi_step": gpi_function(model, integrals),
        "gpi_transfer": gpi_transfer_function(model, integrals),
        "ref_segment": reference_segment_function(),
    }


def controller_sizes(model, integrals: int = 1) -> dict:
    step = gpi_function(model, integrals)
    return dict(
        CTRL_N_XI=step.nnz_in(0),
        CTRL_ORDER=integrals + 2,
        CTRL_N_GAINS=step.nnz_in(7),
        MAX_SEGMENTS=MAX_SEGMENTS,
    )


CONTROLLER_H = """#ifndef {P}_CONTROLLER_H
#define {P}_CONTROLLER_H

/*
 * GPI output-feedback tracking controller (positions only).
 *
 * Every sample: {p}_controller_update(c, t, y, u) reads the positions y (m)
 * at time t (s) and writes the forces u (N) to hold until the next sample.
 * The velocities are reconstructed by integrals of the forces and positions;
 * the {P}_CTRL_ORDER - 2 integral(s) of the tracking error reject the
 * reconstruction's offset.  With exact parameters each channel's error obeys
 * s^{P}_CTRL_ORDER + k[order-1] s^(order-1) + ... + k[0] = 0.
 *
 * Gains: gains[i * {P}_CTRL_ORDER + j] multiplies s^j for channel i (the
 * columns of msd_casadi.control.Gains.k).  Parameters in the estimator's order.
 *
 * Reference: each channel starts at start[i] (m) and moves by rest-to-rest
 * segments (Bezier-type polynomial, derivatives to order 4 continuous):
 * {p}_controller_add_segment(c, i, t_start, t_end, target), at most
 * {P}_MAX_SEGMENTS per channel, each starting at or after the previous end.
 *
 * {p}_controller_set_parameters() switches parameters at the next update,
 * bumplessly: the error integral is shifted so the force does not jump.
 */

#include "{p}_config.h"

#define {P}_CTRL_N_XI {CTRL_N_XI}
#define {P}_CTRL_ORDER {CTRL_ORDER}
#define {P}_CTRL_N_GAINS {CTRL_N_GAINS}
#define {P}_MAX_SEGMENTS {MAX_SEGMENTS}

typedef struct {{
    {p}_real xi[2][{P}_CTRL_N_XI];         /* controller state, two banks */
    {p}_real theta[{P}_N_PARAMS];
    {p}_real theta_next[{P}_N_PARAMS];
    {p}_real gains[{P}_CTRL_N_GAINS];
    {p}_real u_ext[{P}_N_INPUTS];          /* known additive force (excitation) */
    {p}_real start[{P}_N_DOF];
    {p}_real seg[{P}_N_DOF][{P}_MAX_SEGMENTS][3];  /* t_start, t_end, target */
    {p}_real h;
    int n_seg[{P}_N_DOF];
    int bank, pending;
}} {p}_controller_t;

/** dt > 0 (s), gains and nominal parameters finite.  {P}_OK or {P}_BAD_INPUT. */
int {p}_controller_init({p}_controller_t *c, {p}_real dt,
                        const {p}_real gains[{P}_CTRL_N_GAINS],
                        const {p}_real theta[{P}_N_PARAMS]);

/** New parameters, applied bumplessly at the next update.  {P}_OK or {P}_BAD_INPUT. */
int {p}_controller_set_parameters({p}_controller_t *c, const {p}_real theta[{P}_N_PARAMS]);

/** Reference start positions (m), before the first segment. */
int {p}_controller_set_start({p}_controller_t *c, const {p}_real start[{P}_N_DOF]);

/** Append a segment to channel i.  {P}_BAD_INPUT if full, out of order or not finite. */
int {p}_controller_add_segment({p}_controller_t *c, int i, {p}_real t_start, {p}_real t_end,
                               {p}_real target);

/** Known additive force added to the output (N), e.g. an identification excitation. */
int {p}_controller_set_excitation({p}_controller_t *c, const {p}_real u_ext[{P}_N_INPUTS]);

/** Reference and its first two derivatives at time t. */
void {p}_controller_reference(const {p}_controller_t *c, {p}_real t, {p}_real r[{P}_N_DOF],
                              {p}_real dr[{P}_N_DOF], {p}_real ddr[{P}_N_DOF]);

/** One sample: {P}_OK and u written, or {P}_BAD_INPUT (NaN/Inf or NULL:
 *  u and the state untouched). */
int {p}_controller_update({p}_controller_t *c, {p}_real t, const {p}_real y[{P}_N_DOF],
                          {p}_real u[{P}_N_INPUTS]);

#endif /* {P}_CONTROLLER_H */
"""

CONTROLLER_C = """#include "{p}_controller.h"
#include "{p}_kernels.h"

#include <math.h>   /* isfinite: a macro, no libm call */

static int {p}_c_finite(const {p}_real *v, int n)
{{
    int i;
    for (i = 0; i < n; ++i) {{
        if (!isfinite(v[i])) {{
            return 0;
        }}
    }}
    return 1;
}}

/* copy n finite values, or refuse (nothing written) */
static int {p}_c_set({p}_real *dst, const {p}_real *src, int n)
{{
    int i;
    if (src == 0 || !{p}_c_finite(src, n)) {{
        return {P}_BAD_INPUT;
    }}
    for (i = 0; i < n; ++i) {{
        dst[i] = src[i];
    }}
    return {P}_OK;
}}

int {p}_controller_init({p}_controller_t *c, {p}_real dt,
                        const {p}_real gains[{P}_CTRL_N_GAINS],
                        const {p}_real theta[{P}_N_PARAMS])
{{
    int i, j;
    if (c == 0 || gains == 0 || theta == 0 || !isfinite(dt) || !(dt > 0.0{lit})
        || !{p}_c_finite(gains, {P}_CTRL_N_GAINS) || !{p}_c_finite(theta, {P}_N_PARAMS)) {{
        return {P}_BAD_INPUT;
    }}
    c->h = dt;
    for (i = 0; i < {P}_CTRL_N_GAINS; ++i) {{
        c->gains[i] = gains[i];
    }}
    for (i = 0; i < {P}_N_PARAMS; ++i) {{
        c->theta[i] = theta[i];
        c->theta_next[i] = theta[i];
    }}
    for (i = 0; i < {P}_CTRL_N_XI; ++i) {{
        c->xi[0][i] = 0.0{lit};
        c->xi[1][i] = 0.0{lit};
    }}
    for (i = 0; i < {P}_N_INPUTS; ++i) {{
        c->u_ext[i] = 0.0{lit};
    }}
    for (i = 0; i < {P}_N_DOF; ++i) {{
        c->start[i] = 0.0{lit};
        c->n_seg[i] = 0;
        for (j = 0; j < {P}_MAX_SEGMENTS; ++j) {{
            c->seg[i][j][0] = c->seg[i][j][1] = c->seg[i][j][2] = 0.0{lit};
        }}
    }}
    c->bank = 0;
    c->pending = 0;
    return {P}_OK;
}}

int {p}_controller_set_parameters({p}_controller_t *c, const {p}_real theta[{P}_N_PARAMS])
{{
    if (c == 0 || {p}_c_set(c->theta_next, theta, {P}_N_PARAMS) != {P}_OK) {{
        return {P}_BAD_INPUT;
    }}
    c->pending = 1;
    return {P}_OK;
}}

int {p}_controller_set_start({p}_controller_t *c, const {p}_real start[{P}_N_DOF])
{{
    return c == 0 ? {P}_BAD_INPUT : {p}_c_set(c->start, start, {P}_N_DOF);
}}

int {p}_controller_add_segment({p}_controller_t *c, int i, {p}_real t_start, {p}_real t_end,
                               {p}_real target)
{{
    int k;
    if (c == 0 || i < 0 || i >= {P}_N_DOF || !isfinite(t_start) || !isfinite(t_end)
        || !isfinite(target) || !(t_end > t_start)) {{
        return {P}_BAD_INPUT;
    }}
    k = c->n_seg[i];
    if (k >= {P}_MAX_SEGMENTS || (k > 0 && t_start < c->seg[i][k - 1][1])) {{
        return {P}_BAD_INPUT;
    }}
    c->seg[i][k][0] = t_start;
    c->seg[i][k][1] = t_end;
    c->seg[i][k][2] = target;
    c->n_seg[i] = k + 1;
    return {P}_OK;
}}

int {p}_controller_set_excitation({p}_controller_t *c, const {p}_real u_ext[{P}_N_INPUTS])
{{
    return c == 0 ? {P}_BAD_INPUT : {p}_c_set(c->u_ext, u_ext, {P}_N_INPUTS);
}}

void {p}_controller_reference(const {p}_controller_t *c, {p}_real t, {p}_real r[{P}_N_DOF],
                              {p}_real dr[{P}_N_DOF], {p}_real ddr[{P}_N_DOF])
{{
    const {p}_real *arg[4];
    {p}_real *res[3];
    {p}_real delta, ri, dri, ddri;
    int i, k;
    for (i = 0; i < {P}_N_DOF; ++i) {{
        {p}_real from = c->start[i];
        r[i] = c->start[i];
        dr[i] = 0.0{lit};
        ddr[i] = 0.0{lit};
        for (k = 0; k < c->n_seg[i]; ++k) {{
            delta = c->seg[i][k][2] - from;
            from = c->seg[i][k][2];
            arg[0] = &t;
            arg[1] = &c->seg[i][k][0];
            arg[2] = &c->seg[i][k][1];
            arg[3] = &delta;
            res[0] = &ri;
            res[1] = &dri;
            res[2] = &ddri;
            {p}_kernel_ref_segment(arg, res);
            r[i] += ri;
            dr[i] += dri;
            ddr[i] += ddri;
        }}
    }}
}}

int {p}_controller_update({p}_controller_t *c, {p}_real t, const {p}_real y[{P}_N_DOF],
                          {p}_real u[{P}_N_INPUTS])
{{
    const {p}_real *arg[11];
    {p}_real *res[5];
    {p}_real r[{P}_N_DOF], dr[{P}_N_DOF], ddr[{P}_N_DOF];
    {p}_real uu[{P}_N_INPUTS], v_hat[{P}_N_DOF], e[{P}_N_DOF], du[{P}_N_INPUTS], status;
    int i, nb;
    if (c == 0 || y == 0 || u == 0 || !isfinite(t) || !{p}_c_finite(y, {P}_N_DOF)) {{
        return {P}_BAD_INPUT;
    }}
    {p}_controller_reference(c, t, r, dr, ddr);
    nb = 1 - c->bank;
    /* arguments 1-5 are the same for the transfer and the step */
    arg[1] = y;
    arg[2] = r;
    arg[3] = dr;
    arg[4] = ddr;
    arg[5] = c->u_ext;
    if (c->pending) {{
        /* bumpless: shift the error integral so the force is continuous */
        arg[0] = c->xi[c->bank];
        arg[6] = c->theta;
        arg[7] = c->theta_next;
        arg[8] = c->gains;
        arg[9] = &c->h;
        res[0] = c->xi[nb];
        res[1] = du;
        res[2] = &status;
        {p}_kernel_gpi_transfer(arg, res);
        if (!(status > 0.5{lit})) {{
            return {P}_BAD_INPUT;
        }}
        for (i = 0; i < {P}_N_PARAMS; ++i) {{
            c->theta[i] = c->theta_next[i];
        }}
        c->pending = 0;
        c->bank = nb;
        nb = 1 - c->bank;
    }}
    arg[0] = c->xi[c->bank];
    arg[6] = c->theta;
    arg[7] = c->gains;
    arg[8] = &c->h;
    res[0] = uu;
    res[1] = c->xi[nb];
    res[2] = v_hat;
    res[3] = e;
    res[4] = &status;
    {p}_kernel_gpi_step(arg, res);
    if (!(status > 0.5{lit}) || !{p}_c_finite(uu, {P}_N_INPUTS)) {{
        return {P}_BAD_INPUT;
    }}
    for (i = 0; i < {P}_N_INPUTS; ++i) {{
        u[i] = uu[i];
    }}
    c->bank = nb;
    return {P}_OK;
}}
"""


def write_controller_vectors(
    path,
    model,
    gains,
    theta0,
    reference,
    t,
    y,
    *,
    theta_new=None,
    k_switch: int = -1,
    integrals: int = 1,
):
    """Run the controller's CasADi Functions over positions ``y`` (N, n) at
    times ``t`` with a :class:`msd_casadi.plant.Reference` and write what
    ``codegen/tests/controller_replay.c`` needs, as exact hexadecimal floats.
    ``theta_new`` replaces ``theta0`` (bumplessly) at sample ``k_switch``.
    Returns the forces (N, m)."""
    step = gpi_function(model, integrals)
    transfer = gpi_transfer_function(model, integrals)
    n, m, p = model.n, model.n_inputs, model.n_params
    K = np.asarray(gains, dtype=float).reshape(integrals + 2, n)
    h = float(t[1] - t[0])
    R = reference.evaluate(t, order=2)
    theta = np.asarray(theta0, dtype=float)
    th_new = theta if theta_new is None else np.asarray(theta_new, dtype=float)
    xi = np.zeros(step.nnz_in(0))
    zero = np.zeros(m)
    U = np.zeros((len(t), m))
    for k in range(len(t)):
        args = (y[k], R[0][k], R[1][k], R[2][k], zero)
        if k == k_switch:
            xi = np.array(transfer(xi, *args, theta, th_new, K, h)[0]).ravel()
            theta = th_new
        out = step(xi, *args, theta, K, h)
        U[k] = np.array(out[0]).ravel()
        xi = np.array(out[1]).ravel()
    segs = [(i, s) for i, chan in enumerate(reference.segments) for s in chan]

    def hx(v):
        return float(v).hex()

    with open(path, "w") as fh:
        fh.write(
            f"msd-ctrl-vectors 1 {len(t)} {n} {m} {p} {integrals + 2} {len(segs)} {k_switch}\n"
        )
        fh.write(hx(h) + "\n")
        fh.write(" ".join(hx(v) for v in K.T.ravel()) + "\n")  # gains[i * order + j] = K[j, i]
        fh.write(" ".join(hx(v) for v in np.asarray(theta0, dtype=float)) + "\n")
        fh.write(" ".join(hx(v) for v in th_new) + "\n")
        fh.write(" ".join(hx(v) for v in reference.initial) + "\n")
        for i, sg in segs:
            fh.write(f"{i} {hx(sg.t_start)} {hx(sg.t_end)} {hx(sg.target)}\n")
        for k in range(len(t)):
            fh.write(" ".join(hx(v) for v in (t[k], *y[k], *U[k])) + "\n")
    return U
