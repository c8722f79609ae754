"""Reference vectors for the C replay programs (``harness/replay.c``,
``harness/controller_replay.c``): what the Python side computes, sample by
sample, as exact hexadecimal floats."""

from __future__ import annotations

import numpy as np

from ..control import gpi_function, gpi_transfer_function
from ..identification import AlgebraicEstimator

__all__ = ["write_vectors", "write_controller_vectors"]


def write_vectors(
    path,
    t,
    y,
    u,
    window: float | None = None,
    min_rcond: float | None = None,
    hold: bool = True,
    **estimator_kw,
) -> np.ndarray:
    """Run the Python estimator over a record and write the C replay's vectors.

    The file is what the replay program (``harness/replay.c``) reads.

    Parameters
    ----------
    path : str or Path
        The vector file to write: a header (sizes, dt, window, min_rcond,
        hold), then per sample the positions, the forces, the status (0
        ready, 1 not) and the reported estimate, as exact hexadecimal floats.
    t, y, u : ndarray
        The record: times (N,), positions (N, n), forces (N, m).
    window : float, optional
        Window length (s); ``None``: one window.
    min_rcond : float, optional
        Readiness threshold (default: the settings').
    hold : bool
        Report the last completed window's estimate while a new one fills.
    **estimator_kw
        Further settings of :class:`msd_casadi.AlgebraicEstimator` (``model``,
        ``quadrature``, ...): the same as the module's.

    Returns
    -------
    ndarray (N, p)
        The reported estimates (NaN while not ready).
    """
    est = AlgebraicEstimator(window=window, min_rcond=min_rcond, hold=hold, **estimator_kw)
    est.fit(t, y, u, verdict=False)
    H = est.history_
    dt = est.dt
    with open(path, "w") as fh:
        fh.write(f"msd-vectors 1 {t.size} {y.shape[1]} {u.shape[1]} {est.model.n_params}\n")
        fh.write(
            f"{float(dt).hex()} {float(window or 0.0).hex()} {float(est.min_rcond).hex()} "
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
    """Run the controller's Functions over a record and write the C replay's vectors.

    The file is what ``harness/controller_replay.c`` reads, as exact
    hexadecimal floats.

    Parameters
    ----------
    path : str or Path
        The vector file to write.
    model : Model
        The model (flat outputs: square, invertible B).
    gains : array_like (integrals + 2, n)
        The gains, :attr:`msd_casadi.control.Gains.k`.
    theta0 : array_like (p,)
        The parameters the controller starts with.
    reference : msd_casadi.plant.Reference
        The reference trajectory.
    t, y : ndarray
        Times (N,) and positions (N, n).
    theta_new : array_like (p,), optional
        Parameters that replace ``theta0`` (bumplessly) at sample ``k_switch``.
    k_switch : int
        The sample of the switch (-1: none).
    integrals : int
        Integrals of the tracking error.

    Returns
    -------
    ndarray (N, m)
        The forces.
    """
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
