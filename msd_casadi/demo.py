"""The paper's case end to end: 6-DOF MIMO chain, GPI control, on-line identification.

``msd-casadi demo [--out DIR]`` (and ``make demo``) runs :func:`run` and
prints its table.  The experiment (:data:`CASE`):

* plant: the 6-DOF benchmark chain (:data:`~msd_casadi.BENCHMARK_THETA`),
  simulated exactly between samples with the forces held (h = 1e-4 s);
* noise: white, seeded, the same in every run: 10 um on the measured
  positions, 0.02 N on the applied forces (an actuator disturbance the
  controller and the estimator do not see);
* controller: GPI output feedback (positions only), poles
  ``(s + 80)^2 (s^2 + 160 s + 80^2)`` on every channel, two integrals of the
  error (see below);
* nominal parameters: every mass, damper and spring off by 20-50 %
  (:data:`NOMINAL_FACTORS`);
* identification phase, 0-1 s: a smooth multisine (1-15 Hz, 2 mm per sine)
  is added to the zero reference; the estimator (one window) runs on-line.
  (The excitation is on the reference rather than on the forces: the loop
  rejects a force excitation: 2 N of it over the same second moved the
  carriages by 55 um at most, and the masses were still 60 % off at 1 s);
* quiet phase, 1-1.5 s: rest at zero; the switch is allowed from 1.5 s, to
  the latest settled estimate (relative spread below 5 % over 0.1 s),
  bumpless, blended over 50 ms;
* tracking phase, from 1.7 s: rest-to-rest moves of 6-12 mm on every
  channel, back to zero at the end.

Three runs under the same noise: true parameters, nominal parameters only,
adaptive-like (nominal, then identified).  The tracking-error RMS is taken
over ``[t_switch, end]`` for all three.

Why two integrals of the error.  DESIGN.md's GPI controller has one: it
rejects the constant offset of the velocity reconstruction, and with exact
parameters the error obeys ``e''' + k2 e'' + k1 e' + k0 e = 0`` (tested).
But a stiffness error ``dK`` makes the reconstruction drift at the rate
``M^-1 dK y``: while a carriage holds a position ``y``, that ramp leaves a
steady error ``k2 M^-1 dK y / k0``.  With the stiffnesses identified to
~0.1 % under this noise, that alone makes the one-integral controller's
error after the switch 1.7 times the true-parameter run's (``python -m
msd_casadi.demo --integrals 1``); a second integral of the error rejects the
ramp and brings the ratio to 1.04.  With exact parameters the error then obeys
the fourth-order ``e'''' + k3 e''' + k2 e'' + k1 e' + k0 e = 0`` (also tested).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from .control import SwitchSettings, closed_loop_poles, gpi_gains, simulate_closed_loop
from .errors import InputError
from .model import chain, unit_of
from .plant import BENCHMARK_THETA, Multisine, Reference

__all__ = [
    "CASE",
    "NOMINAL_FACTORS",
    "RATIO_LIMIT",
    "DemoCase",
    "run",
    "print_report",
    "write_figures",
    "figure_positions",
    "figure_errors",
    "figure_forces",
    "figure_estimates",
    "main",
]

#: Nominal / true for every parameter: masses, dampers, springs off by 20-50 %.
NOMINAL_FACTORS = np.array(
    [
        1.3,
        0.8,
        1.25,
        0.75,
        1.2,
        0.7,
        0.6,
        1.5,
        0.7,
        1.4,
        0.5,
        1.6,
        0.75,
        1.25,
        0.8,
        1.2,
        0.7,
        1.3,
        0.8,
    ]
)

#: Tracking-error ratio (adaptive-like / true parameters) the demo must reach.
RATIO_LIMIT = 1.2


@dataclass
class DemoCase:
    """Settings of the demo experiment (SI units)."""

    dt: float = 1e-4
    noise_y: float = 1e-5
    noise_u: float = 0.02
    seed: int = 3
    zeta: float = 1.0
    omega_n: float = 80.0
    real_pole: float = 80.0
    integrals: int = 2
    excitation_amplitude: float = 2e-3
    excitation_band: tuple = (1.0, 15.0)
    excitation_sines: int = 5
    excitation_ramp: float = 0.05
    t_identify: float = 1.0
    t_switch_min: float = 1.5
    t_moves: float = 1.7
    move_amplitudes: tuple = (10e-3, -8e-3, 12e-3, -6e-3, 9e-3, -11e-3)
    duration: float = 3.9
    settle_span: float = 0.1
    settle_tol: float = 0.05
    blend: float = 0.05

    @property
    def switch(self) -> SwitchSettings:
        """Switching criterion and blend of the adaptive-like run."""
        return SwitchSettings(
            check_every=0.01,
            span=self.settle_span,
            tol=self.settle_tol,
            t_min=self.t_switch_min,
            blend=self.blend,
        )

    def reference(self) -> Reference:
        """Identification multisine on [0, t_identify], then three moves per channel."""
        T0 = self.t_moves
        a = np.asarray(self.move_amplitudes)
        segs = [
            [
                (T0 + 0.04 * i, T0 + 0.4 + 0.04 * i, a[i]),
                (T0 + 0.8 + 0.03 * i, T0 + 1.1 + 0.03 * i, -0.5 * a[i]),
                (T0 + 1.5 + 0.05 * i, T0 + 1.9 + 0.05 * i, 0.0),
            ]
            for i in range(6)
        ]
        exc = Multisine(
            self.excitation_amplitude,
            np.geomspace(*self.excitation_band, self.excitation_sines),
            0.0,
            self.t_identify,
            self.excitation_ramp,
            6,
            seed=7,
        )
        return Reference(np.zeros(6), segs, excitation=exc)

    def gains(self):
        return gpi_gains(
            zeta=self.zeta,
            omega_n=self.omega_n,
            real_pole=self.real_pole,
            n=6,
            integrals=self.integrals,
        )


#: The demo's case.
CASE = DemoCase()


def run(case: DemoCase = CASE) -> dict:
    """Run the three closed loops of the demo.

    Returns
    -------
    dict
        ``results`` (``{"true", "nominal", "adaptive"}`` ->
        :class:`~msd_casadi.ClosedLoopResult`), ``summary`` (JSON-ready
        figures), ``model``, ``theta``, ``theta_nominal``, ``case``.
    """
    t0 = time.perf_counter()
    model = chain(6)
    theta = BENCHMARK_THETA.copy()
    theta_nom = theta * NOMINAL_FACTORS
    ref = case.reference()
    g = case.gains()
    common = dict(dt=case.dt, noise_y=case.noise_y, noise_u=case.noise_u, seed=case.seed)
    results = {
        "true": simulate_closed_loop(model, theta, ref, g, case.duration, **common),
        "nominal": simulate_closed_loop(
            model, theta, ref, g, case.duration, theta_control=theta_nom, **common
        ),
        "adaptive": simulate_closed_loop(
            model,
            theta,
            ref,
            g,
            case.duration,
            theta_control=theta_nom,
            adaptive=True,
            switch=case.switch,
            identify_until=case.t_identify,
            record_every=20,
            **common,
        ),
    }
    elapsed = time.perf_counter() - t0
    ad = results["adaptive"]
    ok = ad.t_switch is not None
    t_s = ad.t_switch if ok else case.t_moves
    rms = {k: r.rms(t_s) for k, r in results.items()}
    rms_moves = {k: r.rms(case.t_moves) for k, r in results.items()}
    win = (t_s - case.dt, t_s + case.blend + 0.05)
    steps = {k: r.max_force_step(*win) for k, r in results.items()}
    th_id = ad.theta_identified if ok else np.full(theta.size, np.nan)
    rel = th_id / theta - 1
    groups = {key: [j for j, nm in enumerate(model.names) if nm[0] == key] for key in "mck"}
    nominal_poles = closed_loop_poles(model, theta, theta_nom, g)
    summary = {
        "case": _jsonable(asdict(case)),
        "status": "ok" if ok else "not_switched",
        "identification": {
            "t_ready": ad.t_ready,
            "t_settled": ad.t_settled,
            "t_identified": ad.t_identified,
            "t_switch": ad.t_switch,
            "names": model.names,
            "true": theta.tolist(),
            "nominal": theta_nom.tolist(),
            "identified": th_id.tolist(),
            "relative_error": rel.tolist(),
            "max_relative_error": {k: float(np.max(np.abs(rel[idx]))) for k, idx in groups.items()},
        },
        "tracking": {
            "window": [t_s, float(results["true"].t[-1])],
            "rms_after_switch": rms,
            "ratio_to_true": {k: v / rms["true"] for k, v in rms.items()},
            "rms_moves": rms_moves,
            "ratio_moves": {k: v / rms_moves["true"] for k, v in rms_moves.items()},
            "limit": RATIO_LIMIT,
            "within_limit": bool(rms["adaptive"] / rms["true"] <= RATIO_LIMIT),
        },
        "switch": {
            "bumpless": case.switch.bumpless,
            "blend": case.blend,
            "force_step_caused_by_switch": ad.switch_step,
            "force_step_immediate_switch_without_transfer": ad.du_naive,
            "max_force_step_around_switch": steps,
            "window": list(win),
        },
        "nominal_closed_loop_slowest_pole": [
            float(nominal_poles[0].real),
            float(nominal_poles[0].imag),
        ],
        "runtime_s": elapsed,
    }
    return dict(
        results=results,
        summary=summary,
        model=model,
        theta=theta,
        theta_nominal=theta_nom,
        case=case,
        reference=ref,
    )


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def print_report(out: dict, file=None) -> None:
    """Print the demo's table: parameters, switch, tracking RMS of the three runs."""
    file = file or sys.stdout
    S = out["summary"]
    case = out["case"]
    idn, trk, sw = S["identification"], S["tracking"], S["switch"]

    pr = lambda *a: print(*a, file=file)  # noqa: E731
    pr(
        "msd_casadi demo: 6-DOF MIMO chain, GPI output feedback with on-line algebraic "
        "identification"
    )
    pr(
        f"h = {case.dt:g} s, position noise {case.noise_y:g} m, force noise {case.noise_u:g} N "
        f"(seed {case.seed}); poles (s + {case.real_pole:g})^{case.integrals} "
        f"(s^2 + {2 * case.zeta * case.omega_n:g} s + {case.omega_n:g}^2), "
        f"{case.integrals} integral(s) of the error\n"
    )
    head = f"{'parameter':<14}{'true':>11}{'nominal':>11}{'identified':>12}{'rel. error':>12}"
    pr(head)
    pr("-" * len(head))
    for j, name in enumerate(idn["names"]):
        pr(
            f"{name + ' [' + unit_of(name) + ']':<14}{idn['true'][j]:>11.6g}{idn['nominal'][j]:>11.6g}"
            f"{idn['identified'][j]:>12.6g}{idn['relative_error'][j]:>12.2e}"
        )
    mre = idn["max_relative_error"]
    pr(
        f"max relative error of the identified parameters: masses {mre['m']:.2e}, dampers "
        f"{mre['c']:.2e}, springs {mre['k']:.2e}"
    )
    fmt = lambda v: "never" if v is None else f"{v:.4g} s"  # noqa: E731
    pr(
        f"estimate ready at t = {fmt(idn['t_ready'])}, first settled at {fmt(idn['t_settled'])}, "
        f"estimate used from t = {fmt(idn['t_identified'])}, switch at {fmt(idn['t_switch'])}\n"
    )
    pr(
        f"tracking-error RMS over t = {trk['window'][0]:.4g} .. {trk['window'][1]:.4g} s "
        "(after the switch), same noise:"
    )
    pr(f"{'run':<22}{'RMS [m]':>12}{'ratio':>9}{'RMS moves [m]':>16}{'ratio':>9}")
    labels = {"true": "true parameters", "nominal": "nominal only", "adaptive": "adaptive-like"}
    for k, lab in labels.items():
        pr(
            f"{lab:<22}{trk['rms_after_switch'][k]:>12.3e}{trk['ratio_to_true'][k]:>9.3f}"
            f"{trk['rms_moves'][k]:>16.3e}{trk['ratio_moves'][k]:>9.3f}"
        )
    verdict = "within" if trk["within_limit"] else "NOT within"
    pr(
        f"adaptive-like / true = {trk['ratio_to_true']['adaptive']:.3f}: {verdict} the "
        f"{trk['limit']:g}x limit (nominal only: {trk['ratio_to_true']['nominal']:.1f}x)\n"
    )
    if sw["force_step_caused_by_switch"] is not None:
        st = sw["max_force_step_around_switch"]
        pr(
            f"switch: bumpless transfer, parameters blended over {sw['blend'] * 1e3:g} ms; force "
            f"step caused by the switch {sw['force_step_caused_by_switch']:.1e} N (an immediate "
            f"switch without transfer: {sw['force_step_immediate_switch_without_transfer']:.3g} N)"
        )
        pr(
            f"largest sample-to-sample force change around the switch (noise included): "
            f"adaptive-like {st['adaptive']:.3g} N, true parameters {st['true']:.3g} N, "
            f"nominal {st['nominal']:.3g} N"
        )
    pr(f"closed loops simulated in {S['runtime_s']:.1f} s")


def _marks(ax, case, t_s):
    ax.axvspan(0, case.t_identify, color="0.92", zorder=0)
    if t_s is not None:
        ax.axvline(t_s, color="r", lw=0.8, ls=":")
    ax.grid(alpha=0.3)


def figure_positions(out: dict):
    """Positions of the nominal-only and adaptive-like runs against the references."""
    from matplotlib.figure import Figure

    res, case = out["results"], out["case"]
    ad, nm = res["adaptive"], res["nominal"]
    fig = Figure(figsize=(10, 7.5))
    axes = fig.subplots(3, 2, sharex=True)
    for i, ax in enumerate(axes.T.ravel()):
        ax.plot(ad.t, ad.ref[0][:, i], "k--", lw=1.0, label="reference")
        ax.plot(ad.t, nm.x[:, i], color="tab:orange", lw=0.9, label="nominal only")
        ax.plot(ad.t, ad.x[:, i], color="tab:blue", lw=0.9, label="adaptive-like")
        ax.set_ylabel(f"x{i + 1} [m]")
        _marks(ax, case, ad.t_switch)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Positions against references (grey: identification phase, red: switch)")
    fig.tight_layout()
    return fig


def figure_errors(out: dict):
    """Tracking error (RMS over the channels, log scale) of the three runs."""
    from matplotlib.figure import Figure

    res, case = out["results"], out["case"]
    fig = Figure(figsize=(10, 4.5))
    ax = fig.subplots()
    for key, label, col in (
        ("nominal", "nominal only", "tab:orange"),
        ("adaptive", "adaptive-like (= nominal before the switch)", "tab:blue"),
        ("true", "true parameters", "k"),
    ):
        r = res[key]
        ax.semilogy(r.t, np.sqrt(np.mean(r.e**2, axis=1)), color=col, lw=0.6, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tracking error, RMS over channels [m]")
    ax.set_title("Tracking error x - y* (grey: identification phase, red: switch)")
    ax.legend(fontsize=8, loc="upper right")
    _marks(ax, case, res["adaptive"].t_switch)
    fig.tight_layout()
    return fig


def figure_forces(out: dict):
    """Forces of the adaptive-like run, and a zoom around the switch."""
    from matplotlib.figure import Figure

    ad, case = out["results"]["adaptive"], out["case"]
    t, t_s = ad.t, ad.t_switch
    fig = Figure(figsize=(10, 6.5))
    axes = fig.subplots(2, 1)
    for i in range(ad.u.shape[1]):
        axes[0].plot(t, ad.u[:, i], lw=0.5, label=f"u{i + 1}")
    axes[0].set_ylabel("commanded force [N]")
    axes[0].set_xlabel("time [s]")
    axes[0].set_title("Forces, adaptive-like run")
    axes[0].legend(ncol=6, fontsize=7, loc="upper right")
    _marks(axes[0], case, t_s)
    if t_s is not None:
        sel = (t > t_s - 0.1) & (t < t_s + 0.15)
        for i in range(ad.u.shape[1]):
            axes[1].plot(t[sel], ad.u[sel, i], lw=0.7)
        axes[1].axvspan(t_s, t_s + case.blend, color="tab:red", alpha=0.1)
        axes[1].set_title(
            f"Around the switch (shaded: {case.blend * 1e3:g} ms blend; an "
            f"immediate switch without transfer would step by {ad.du_naive:.3g} N)"
        )
    axes[1].set_xlabel("time [s]")
    axes[1].set_ylabel("commanded force [N]")
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    return fig


def figure_estimates(out: dict):
    """On-line estimates of the adaptive-like run against time (true values
    dashed, nominal dotted) and the largest relative error of each kind."""
    from matplotlib.figure import Figure

    ad, model, theta = out["results"]["adaptive"], out["model"], out["theta"]
    th_nom, case = out["theta_nominal"], out["case"]
    sel = ad.t_theta <= case.t_identify + 1e-12
    tt, E = ad.t_theta[sel], ad.theta_estimate[sel]
    names = model.names
    labels = {"m": "mass", "c": "damping", "k": "stiffness"}
    fig = Figure(figsize=(9, 10))
    axes = fig.subplots(4, 1, sharex=True)
    for ax, key in zip(axes, "mck"):
        idx = [j for j, nm in enumerate(names) if nm[0] == key]
        for j in idx:
            (line,) = ax.plot(tt, E[:, j], lw=0.9, label=names[j])
            ax.axhline(theta[j], color=line.get_color(), ls="--", lw=0.8)
            ax.axhline(th_nom[j], color=line.get_color(), ls=":", lw=0.6)
        lo = min(theta[idx].min(), th_nom[idx].min())
        hi = max(theta[idx].max(), th_nom[idx].max())
        pad = 0.15 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(f"{labels[key]} [{unit_of(names[idx[0]])}]")
        ax.legend(ncol=7, fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    ax = axes[-1]
    for key in "mck":
        idx = [j for j, nm in enumerate(names) if nm[0] == key]
        err = np.abs(E[:, idx] / theta[idx] - 1).max(axis=1)  # NaN before ready: not drawn
        ax.semilogy(tt, err, lw=0.9, label=labels[key])
    if ad.t_identified is not None:
        ax.axvline(ad.t_identified, color="r", ls=":", lw=0.8, label="estimate used")
    ax.set_ylabel("largest relative error [-]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    axes[0].set_title("On-line estimates during identification (dashed: true, dotted: nominal)")
    fig.tight_layout()
    return fig


#: File name -> figure builder.
FIGURES = {
    "positions.png": figure_positions,
    "tracking_errors.png": figure_errors,
    "forces.png": figure_forces,
    "estimates.png": figure_estimates,
}


def write_figures(out: dict, directory: str) -> list:
    """Write the demo's PNG figures into ``directory``; returns their paths."""
    paths = []
    try:
        os.makedirs(directory, exist_ok=True)
        for name, build in FIGURES.items():
            path = os.path.join(directory, name)
            build(out).savefig(path, dpi=110)
            paths.append(path)
    except OSError as exc:
        raise InputError(f"cannot write the demo figures to {directory}: {exc.strerror}") from None
    return paths


def main(out_dir: str | None = None, case: DemoCase = CASE) -> int:
    """Run the demo, print the report, write figures and ``summary.json`` to
    ``out_dir`` (if given).  Returns the exit code (0)."""
    t0 = time.perf_counter()
    out = run(case)
    print_report(out)
    if out_dir:
        paths = write_figures(out, out_dir)
        out["summary"]["total_runtime_s"] = time.perf_counter() - t0
        with open(os.path.join(out_dir, "summary.json"), "w") as fh:
            json.dump(out["summary"], fh, indent=2)
        print(
            "wrote "
            + ", ".join(os.path.basename(p) for p in paths)
            + " and summary.json in "
            + out_dir
        )
    print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return 0


def _cli(argv=None) -> int:  # pragma: no cover - python -m msd_casadi.demo
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None)
    p.add_argument("--integrals", type=int, default=CASE.integrals)
    a = p.parse_args(argv)
    case = DemoCase(integrals=a.integrals)
    return main(a.out, case)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_cli())
