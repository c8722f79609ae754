import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm as scipy_expm

from msd_casadi import InputError, benchmark_record, chain, multisine, simulate
from msd_casadi.plant import expm


def test_expm_matches_scipy():
    rng = np.random.default_rng(1)
    for scale in (1e-3, 1.0, 30.0):
        A = scale * rng.standard_normal((7, 7))
        # two Pade [13/13] implementations agree to round-off: measured at most
        # 3.6e-14 of the largest entry (scale 1); 8.3x.  (rtol only matters for
        # the smallest entries, whose difference is below atol: left at 1e-12)
        np.testing.assert_allclose(
            expm(A), scipy_expm(A), rtol=1e-12, atol=3e-13 * np.abs(scipy_expm(A)).max()
        )


def test_simulation_matches_ode_solver_for_linear_force():
    # a force linear in time is represented exactly by the first-order hold,
    # so the sampled states must agree with a tight ODE solve
    model = chain(3)
    th = np.array([1.0, 1.5, 0.8, 0.5, 1.0, 0.7, 300.0, 500.0, 400.0, 200.0])
    t = np.linspace(0.0, 0.2, 201)
    u = np.column_stack([np.ones_like(t), 2 * t, -3 * t + 1])
    x0 = np.array([1e-3, -2e-3, 0.5e-3, 0.0, 1e-2, -1e-2])
    rec = simulate(model, th, t, u, x0=x0)
    A, B, _, _ = model.state_space(th)
    sol = solve_ivp(
        lambda tt, x: A @ x + B @ np.array([1.0, 2 * tt, -3 * tt + 1]),
        (0, 0.2),
        x0,
        t_eval=t,
        rtol=1e-12,
        atol=1e-15,
        method="DOP853",
    )
    # measured 1.1e-14 m on motions of 7e-3 m (DOP853 at rtol 1e-12); 9.2x
    np.testing.assert_allclose(rec.x, sol.y[:3].T, rtol=0, atol=1e-13)


def test_noise_is_seeded_and_has_requested_std():
    a = benchmark_record(duration=0.5, noise_y=1e-5, noise_u=0.1, seed=3)
    b = benchmark_record(duration=0.5, noise_y=1e-5, noise_u=0.1, seed=3)
    np.testing.assert_array_equal(a.y, b.y)
    # 5001 x 6 draws: the sample std is within 3 % of sigma with overwhelming probability
    assert abs(np.std(a.y - a.x) / 1e-5 - 1) < 0.03
    assert abs(np.std(a.u - a.u_applied) / 0.1 - 1) < 0.03


def test_multisine_band_and_amplitude():
    t = np.arange(0, 4, 1e-3)
    u = multisine(t, 2, seed=0)
    assert u.shape == (t.size, 2)
    # five unit sines: RMS sqrt(5/2); the band 0.5-20 Hz holds all the power
    assert abs(np.sqrt(np.mean(u**2)) / np.sqrt(2.5) - 1) < 1e-2  # measured 1.3e-3; 7.6x
    spec = np.abs(np.fft.rfft(u[:, 0])) ** 2
    f = np.fft.rfftfreq(t.size, 1e-3)
    assert spec[(f > 0.4) & (f < 21)].sum() / spec.sum() > 0.99


def test_simulate_rejects_bad_input():
    model = chain(1)
    th = [1.0, 0.1, 20.0]
    with pytest.raises(InputError, match="shape"):
        simulate(model, th, np.arange(5) * 0.1, np.zeros((4, 1)))
    with pytest.raises(InputError, match="uniformly"):
        simulate(model, th, [0.0, 0.1, 0.3], np.zeros((3, 1)))
    with pytest.raises(InputError, match="x0"):
        simulate(model, th, [0.0, 0.1], np.zeros((2, 1)), x0=[0.0])


def oscillator_response(t, m, c, k, x0, v0, freqs, phases):
    """Closed-form response of m x'' + c x' + k x = sum_j sin(w_j t + phi_j)
    (underdamped), from x(0) = x0, x'(0) = v0: the steady-state sines through
    H(i w) = 1 / (k - m w^2 + i c w) plus the free decay that matches the
    initial state."""
    w = 2 * np.pi * np.asarray(freqs)
    H = 1.0 / (k - m * w**2 + 1j * c * w)
    z = H[None, :] * np.exp(1j * (w[None, :] * t[:, None] + np.asarray(phases)[None, :]))
    xp, xp0, vp0 = z.imag.sum(axis=1), z[0].imag.sum(), (1j * w * z[0]).imag.sum()
    zeta_wn, wd = c / (2 * m), np.sqrt(k / m - (c / (2 * m)) ** 2)
    A = x0 - xp0
    B = (v0 - vp0 + zeta_wn * A) / wd
    return xp + np.exp(-zeta_wn * t) * (A * np.cos(wd * t) + B * np.sin(wd * t))


def test_one_dof_record_is_the_textbook_oscillator(tmp_path):
    """`simulate --dof 1` writes t,y1,u1 and m, c, k with one spring; the
    positions are the closed-form response to the recorded force (five unit
    sines at the documented frequencies, phases fitted to u1), not the
    package's own simulator."""
    from msd_casadi.cli import main
    from msd_casadi.io import read_record

    path = tmp_path / "x.csv"
    assert main(["simulate", "--dof", "1", "--out", str(path), "--seed", "3"]) == 0
    assert path.read_text().splitlines()[0] == "t,y1,u1"
    params = json.loads((tmp_path / "x.params.json").read_text())
    assert params["names"] == ["m1", "c1", "k1"]
    (m,), (c,), (k,) = (params["parameters"][key] for key in "mck")
    t, y, u = read_record(path)
    # the force: five unit sines log-spaced in 0.5-20 Hz (amplitude and phase
    # fitted per frequency; the fit is exact to round-off)
    freqs = np.geomspace(0.5, 20.0, 5)
    basis = np.hstack(
        [np.sin(2 * np.pi * freqs * t[:, None]), np.cos(2 * np.pi * freqs * t[:, None])]
    )
    coef = np.linalg.lstsq(basis, u[:, 0], rcond=None)[0]
    amp, phases = np.hypot(coef[:5], coef[5:]), np.arctan2(coef[5:], coef[:5])
    np.testing.assert_allclose(amp, 1.0, rtol=1e-12)  # measured 4e-15
    assert np.max(np.abs(basis @ coef - u[:, 0])) < 1e-12  # measured 5e-15
    x0, v0 = params["x0"]
    x = oscillator_response(t, m, c, k, x0, v0, freqs, phases)
    err = np.max(np.abs(y[:, 0] - x)) / np.max(np.abs(x))
    # the plant is driven by a first-order hold of the force on dt / 8: measured
    # 2.42e-8 (1.55e-6, 3.87e-7, 1.52e-9 with oversample 1, 2, 32: the hold's h^2)
    assert err < 1e-7, err
