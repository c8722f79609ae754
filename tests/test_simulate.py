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
    th = [1.0, 0.1, 10.0, 10.0]
    with pytest.raises(InputError, match="shape"):
        simulate(model, th, np.arange(5) * 0.1, np.zeros((4, 1)))
    with pytest.raises(InputError, match="uniformly"):
        simulate(model, th, [0.0, 0.1, 0.3], np.zeros((3, 1)))
    with pytest.raises(InputError, match="x0"):
        simulate(model, th, [0.0, 0.1], np.zeros((2, 1)), x0=[0.0])
