"""Flatness, gains, GPI and flatness controllers, references: against analytic truth."""

from math import factorial

import numpy as np
import pytest
import scipy.linalg as sla

import msd_casadi as msd
from msd_casadi import (
    BENCHMARK_THETA,
    GROUND,
    Element,
    Flatness,
    FlatnessController,
    GPIController,
    InputError,
    Multisine,
    Reference,
    Topology,
    chain,
    closed_loop_poles,
    flat_gains,
    gpi_gains,
    hurwitz_gains,
    simulate,
)
from msd_casadi.control import (
    MAX_POLE_DT,
    gpi_function,
    gpi_transfer_function,
    simulate_closed_loop,
    zoh_discretize,
)
from msd_casadi.plant import PSI_PEAK_RATE, psi


def general_topology():
    """Three carriages, springs and dampers between carriages and to ground,
    one known spring, forces through a non-diagonal (invertible) B."""
    topo = Topology(
        3,
        elements=[
            Element("spring", GROUND, 0),
            Element("spring", 0, 1),
            Element("spring", 1, 2, value=800.0),
            Element("spring", 0, 2),
            Element("damper", GROUND, 0),
            Element("damper", 0, 1),
            Element("damper", 2, GROUND),
        ],
        B=np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.2, 0.0, 1.0]]),
    )
    model = topo.build()
    theta = np.array([1.0, 1.5, 0.8] + [1.0, 0.5, 2.0] + [900.0, 1100.0, 600.0])
    assert model.n_params == theta.size
    return model, theta


def smooth_reference(n, T=0.6):
    """Two rest-to-rest segments per channel, different on every channel."""
    return Reference(
        np.linspace(0.0, 1e-3, n),
        [
            [(0.02 + 0.01 * i, 0.25 + 0.02 * i, 5e-3 * (i + 1)), (0.3 + 0.01 * i, T - 0.05, -2e-3)]
            for i in range(n)
        ],
    )


# -- references ----------------------------------------------------------------------
def test_psi_is_rest_to_rest_with_four_vanishing_derivatives():
    from msd_casadi.plant import PSI

    P = np.polynomial.Polynomial(PSI)
    assert P(0.0) == 0.0 and P(1.0) == 1.0
    for j in range(1, 5):  # the polynomial itself: integer arithmetic, exactly zero
        assert P.deriv(j)(0.0) == 0.0 and P.deriv(j)(1.0) == 0.0
    assert P.deriv(5)(0.0) != 0.0  # C^4, not C^5
    assert psi(-0.5) == 0.0 and psi(1.5) == 1.0
    for j in range(1, 5):
        assert float(psi(-0.1, j)) == 0.0 and float(psi(1.1, j)) == 0.0
        # continuous at the ends: near 0 psi^(j) is below its leading term
        # 252 5!/(5-j)! s^(5-j) (the next term has the opposite sign)
        eps = 1e-3
        lead = 252 * factorial(5) / factorial(5 - j) * eps ** (5 - j)
        assert 0.9 * lead < float(psi(eps, j)) <= lead
    # independent closed form of the first derivative: 1260 s^4 (1 - s)^5
    s = np.linspace(0, 1, 101)
    # (the monomial form cancels terms of size ~1e4 near s = 1: measured absolute
    # error 6.9e-13; 7.3x)
    np.testing.assert_allclose(psi(s, 1), 1260 * s**4 * (1 - s) ** 5, rtol=1e-12, atol=5e-12)
    # measured 6.7e-16 (3 ulp); 7.5x
    assert float(psi(4 / 9, 1)) == pytest.approx(PSI_PEAK_RATE, rel=5e-15)
    assert psi(s, 1).max() <= PSI_PEAK_RATE * (1 + 1e-14)


def test_reference_derivatives_match_finite_differences():
    ref = smooth_reference(3)
    ref.excitation = Multisine([1e-3, 2e-3, 0.5e-3], [1.0, 3.0, 7.0], 0.1, 0.5, 0.05, 3, seed=1)
    # away from the break points, where the fifth derivative jumps and central
    # differences of the fourth order lose their accuracy
    breaks = np.array(
        [b for chan in ref.segments for sg in chan for b in (sg.t_start, sg.t_end)]
        + [0.1, 0.15, 0.45, 0.5]
    )
    t = np.linspace(0.0, 0.7, 1401)
    t = t[np.abs(t[:, None] - breaks[None, :]).min(axis=1) > 1e-4]
    d = 1e-6
    Y = ref.evaluate(t, 4)
    for j in range(4):
        fd = (ref.evaluate(t + d, 4)[j] - ref.evaluate(t - d, 4)[j]) / (2 * d)
        # central differences: error ~ d^2 |y^(j+3)| / 6 plus round-off / d; measured
        # 4.5e-9 - 2.3e-8 relative (j = 3 the worst); 8.5x
        scale = np.abs(Y[j + 1]).max()
        assert np.abs(fd - Y[j + 1]).max() < 2e-7 * scale, j


def test_reference_segments_chain_and_rest():
    ref = Reference([0.0, 1.0], [[(0.0, 1.0, 2.0), (1.5, 2.0, -1.0)], []])
    Y = ref.evaluate([0.0, 0.5, 1.0, 1.25, 1.75, 2.0, 3.0])
    half = 19.9375 / 32  # psi(1/2) by hand: (252 - 525 + 450 - 196.875 + 43.75 - 3.9375) / 2^5
    np.testing.assert_allclose(
        Y[0, :, 0], [0.0, 2 * half, 2.0, 2.0, 2.0 - 3 * half, -1.0, -1.0], atol=1e-12
    )
    np.testing.assert_allclose(Y[0, :, 1], 1.0)
    assert np.all(Y[1:, [0, 2, 3, 5, 6], :] == 0.0)  # at rest at the segment ends and between
    assert ref.t_end == 2.0
    assert ref(0.5).shape == (3, 2)


def test_reference_refuses_bad_segments():
    with pytest.raises(InputError, match="overlaps"):
        Reference([0.0], [[(0.0, 1.0, 1.0), (0.5, 2.0, 0.0)]])
    with pytest.raises(InputError, match="not after its start"):
        Reference([0.0], [[(1.0, 1.0, 1.0)]])
    with pytest.raises(InputError, match="channel segment lists"):
        Reference([0.0, 0.0], [[]])
    with pytest.raises(InputError, match="order"):
        Reference([0.0], [[]]).evaluate(0.0, 5)
    with pytest.raises(InputError, match="t_off - t_on >= 2 ramp"):
        Multisine(1e-3, [1.0], 0.0, 0.1, 0.06, 1)


def test_multisine_is_zero_with_its_derivatives_outside_its_interval():
    exc = Multisine([1e-3, 2e-3], [2.0, 9.0], 0.2, 0.6, 0.05, 2, seed=3)
    t = np.r_[np.linspace(-0.5, 0.2, 50), np.linspace(0.6, 1.5, 50)]
    assert np.all(exc.evaluate(t) == 0.0)
    inside = exc.evaluate(np.linspace(0.25, 0.55, 200))[0]
    assert np.abs(inside).max() > 1e-3  # full amplitude between the ramps


# -- gains ----------------------------------------------------------------------------
def test_gains_from_zeta_omega_and_real_pole():
    z, w, p = 0.7, 40.0, 25.0
    g = gpi_gains(zeta=z, omega_n=w, real_pole=p, n=4)
    # (s + p)(s^2 + 2 z w s + w^2) expanded by hand
    expected = [p * w**2, w**2 + 2 * z * w * p, p + 2 * z * w]
    np.testing.assert_allclose(g.k, np.tile(np.array(expected)[:, None], (1, 4)), rtol=1e-14)
    f = flat_gains(zeta=z, omega_n=w, n=2)
    np.testing.assert_allclose(f.k[:, 0], [w**2, 2 * z * w], rtol=1e-14)
    g2 = gpi_gains(zeta=1.0, omega_n=10.0, real_pole=10.0, n=1, integrals=2)
    np.testing.assert_allclose(g2.k[:, 0], [1e4, 4e3, 600.0, 40.0], rtol=1e-14)  # (s + 10)^4
    # per-channel poles
    g3 = hurwitz_gains([[-1.0, -2.0, -3.0], [-1.0, -1.0 + 1j, -1.0 - 1j]], 3, 2)
    np.testing.assert_allclose(g3.k[:, 0], [6.0, 11.0, 6.0])
    np.testing.assert_allclose(g3.k[:, 1], [2.0, 4.0, 3.0])


@pytest.mark.parametrize(
    "poles, message",
    [
        ([-1.0, -2.0, 3.0], "not in the open left half plane"),
        ([-1.0, 0.0, -2.0], "not in the open left half plane"),
        ([-1.0, 1j, -1j], "not in the open left half plane"),
        ([-1.0, -1.0 + 2j, -1.0 + 2j], "no conjugate"),
        ([-1.0, -1.0 + 2j, -3.0], "no conjugate"),
        ([-1.0, -2.0], "expected 3 poles"),
        ([-1.0, np.nan, -2.0], "NaN"),
    ],
)
def test_gains_refuse_unstable_or_unpaired_poles(poles, message):
    with pytest.raises(InputError, match=message):
        gpi_gains(poles, n=2)


def test_gains_refuse_bad_zeta_omega_and_fast_poles():
    with pytest.raises(InputError, match="zeta"):
        gpi_gains(zeta=-0.1, omega_n=10, real_pole=10, n=1)
    with pytest.raises(InputError, match="zeta"):
        gpi_gains(zeta=0.0, omega_n=10, real_pole=10, n=1)
    with pytest.raises(InputError, match="omega_n"):
        gpi_gains(zeta=0.5, omega_n=0.0, real_pole=10, n=1)
    with pytest.raises(InputError, match="real_pole"):
        gpi_gains(zeta=0.5, omega_n=10, real_pole=-5, n=1)
    g = gpi_gains(zeta=1, omega_n=2000, real_pole=2000, n=6)
    with pytest.raises(InputError, match="too fast for the sample time"):
        GPIController(chain(6), g, 1e-4, BENCHMARK_THETA)
    assert 1900 * 1e-4 > MAX_POLE_DT


# -- flatness -------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["chain", "general"])
def test_flatness_forward_inverts_reverse(case):
    model, theta = (
        (chain(4), msd.random_chain_theta(4, seed=3)) if case == "chain" else general_topology()
    )
    flat = Flatness(model)
    rng = np.random.default_rng(0)
    y, dy, ddy = (rng.standard_normal(model.n) for _ in range(3))
    x, u = flat.reverse(theta, y, dy, ddy)
    yf, dyf, ddyf = flat.forward(theta, x, u)
    # measured at most 6.6e-14 (chain), 2.0e-14 (general) on values of order 1;
    # rtol + atol = 2e-13 against |a| <= 3: 3x - 9x
    for a, b in ((y, yf), (dy, dyf), (ddy, ddyf)):
        np.testing.assert_allclose(np.array(b).ravel(), a, rtol=1e-13, atol=1e-13)
    # independent check of eq. (3) on the chain: u_i by hand
    if case == "chain":
        n = model.n
        m, c, k = theta[:n], theta[n : 2 * n], theta[2 * n :]
        yp = np.r_[0.0, y, 0.0]
        hand = m * ddy + c * dy + k[:n] * (y - yp[:n]) + k[1:] * (y - yp[2:])
        np.testing.assert_allclose(np.array(u).ravel(), hand, rtol=1e-15)  # measured 1.1e-16


@pytest.mark.parametrize("case", ["chain", "general"])
def test_flatness_input_reproduces_reference_on_exact_plant(case):
    model, theta = (chain(6), BENCHMARK_THETA) if case == "chain" else general_topology()
    flat = Flatness(model)
    ref = smooth_reference(model.n)
    h = 1e-4
    t = np.arange(6001) * h

    def run(oversample):
        rec = simulate(
            model,
            theta,
            t,
            lambda tt: flat.inputs(theta, ref.evaluate(tt)),
            x0=flat.states(ref.evaluate(0.0)),
            oversample=oversample,
        )
        return np.abs(rec.x - ref.evaluate(t, 0)[0]).max()

    amp = np.abs(ref.evaluate(t, 0)[0]).max()
    e4, e8 = run(4), run(8)
    # The simulator holds the force linearly between its internal steps
    # (h / oversample): an O(step^2) error, measured 3.8e-9 (chain) and 3.1e-9
    # (general) of the 30 mm motion at oversample 8 (2.6x); halving the step
    # divides it by 4 (measured 4.000005 and 4.0002: |ratio - 4| <= 2.0e-4, 10x),
    # which shows it is the hold and not the parametrisation.
    assert e8 < 1e-8 * amp, e8 / amp
    assert abs(e4 / e8 - 4.0) < 2e-3, e4 / e8


def test_non_flat_topology_refused():
    model = Topology(
        2, elements=[Element("spring", GROUND, 0), Element("spring", 0, 1)], inputs=[0]
    ).build()
    with pytest.raises(InputError, match="square and invertible"):
        Flatness(model)
    with pytest.raises(InputError, match="square and invertible"):
        GPIController(
            model, gpi_gains(zeta=1, omega_n=10, real_pole=10, n=2), 1e-4, np.ones(model.n_params)
        )


# -- GPI controller ---------------------------------------------------------------------
def _ode_solution(gains, e0_derivs, t):
    """Solution of e^(o) + k_(o-1) e^(o-1) + ... + k0 e = 0 per channel from
    the initial derivatives e0_derivs (o, n), by the exact matrix exponential."""
    o, n = gains.k.shape
    out = np.zeros((t.size, n))
    h = t[1] - t[0]
    for i in range(n):
        A = np.zeros((o, o))
        A[:-1, 1:] = np.eye(o - 1)
        A[-1] = -gains.k[:, i]
        Phi = sla.expm(A * h)
        z = np.array(e0_derivs[:, i], dtype=float)
        for k in range(t.size):
            out[k, i] = z[0]
            z = Phi @ z
    return out


def _hold_bound(gains, h):
    """Ceiling on the relative deviation of the sampled loop's error from the
    continuous error ODE.  The zero-order hold applies each force for one
    sample, on average half a sample late; to first order that perturbs the
    error dynamics by a delay h/2, a relative change of the error of about
    (h/2) times the speed of the dynamics, at most the sum of the pole
    magnitudes of a channel.  Twice that is the ceiling; the real check is
    that the deviation is first order in h (it doubles with h)."""
    return 2 * 0.5 * h * np.abs(gains.poles).sum(axis=1).max()


def _gpi_exact_error(h, integrals=1, case="chain"):
    model, theta = (chain(6), BENCHMARK_THETA) if case == "chain" else general_topology()
    n, q = model.n, integrals
    g = gpi_gains(
        poles=[[-40.0 - 10 * i] * q + [-30 + 20j, -30 - 20j] for i in range(n)], n=n, integrals=q
    )
    ref = Reference(np.zeros(n), [[(0.05, 0.25, 0.01 * (i + 1))] for i in range(n)])
    x0 = np.r_[np.linspace(-1e-3, 1e-3, n), np.linspace(5e-3, -5e-3, n)]
    res = simulate_closed_loop(model, theta, ref, g, 0.4, dt=h, x0=x0)
    M, C, K = model.matrices(theta)
    R = ref.evaluate(res.t[:1], 2)[:, 0]
    e0 = res.e[0]
    de0 = x0[n:] - R[1]
    # plant acceleration under the first held force
    dde0 = np.linalg.solve(M, model.B @ res.u[0] - C @ x0[n:] - K @ x0[:n]) - R[2]
    derivs = [e0, de0, dde0]
    if q == 2:  # third derivative at t = 0 from the error ODE (the error integrals start at 0)
        derivs.append(-g.k[3] * dde0 - g.k[2] * de0 - g.k[1] * e0)
    return res, _ode_solution(g, np.array(derivs), res.t), g


@pytest.mark.parametrize("integrals, case", [(1, "chain"), (2, "chain"), (1, "general")])
def test_gpi_exact_parameters_error_follows_designed_ode(integrals, case):
    res, ode, g = _gpi_exact_error(1e-4, integrals, case)
    dev = np.abs(res.e - ode).max() / np.abs(res.e).max()
    # measured 4.5e-3 (one integral), 2.7e-3 (two), 3.6e-3 (general topology)
    assert dev < _hold_bound(g, 1e-4), dev
    res2, ode2, _ = _gpi_exact_error(2e-4, integrals, case)
    dev2 = np.abs(res2.e - ode2).max() / np.abs(res2.e).max()
    # first order in h: the discrepancy is the hold's (measured 1.997, 2.005, 1.995: 10x)
    assert abs(dev2 / dev - 2.0) < 0.05
    # the reference does not enter the error dynamics: moves of 10-60 mm, error from 1 mm
    # (measured 3.7e-5 - 6.4e-5 of the largest error; 1.6x - 2.7x)
    assert np.abs(res.e[-1]).max() < 1e-4 * np.abs(res.e).max()


def test_gpi_rejects_the_reconstruction_offset():
    """The reconstructed velocity is off by a constant (minus the unknown initial
    velocity); the GPI's integral action rejects it, the flatness controller
    fed with the same offset velocity does not (steady error -k1 delta / k0)."""
    model, theta = chain(3), msd.random_chain_theta(3, seed=1)
    h, T = 1e-4, 0.8
    v0 = np.array([0.05, -0.03, 0.02])  # m/s, unknown to the controller
    x0 = np.r_[np.zeros(3), v0]
    ref = Reference(np.zeros(3), [[(0.1, 0.4, 0.01)], [], [(0.2, 0.5, -0.005)]])
    g = gpi_gains(zeta=0.9, omega_n=40, real_pole=30, n=3)
    ctrl = GPIController(model, g, h, theta)
    A, Bs, _, _ = model.state_space(theta)
    Ad, Bd = zoh_discretize(A, Bs, h)
    x = x0.copy()
    offset = []
    N = int(T / h)
    R = ref.evaluate(np.arange(N) * h, 2)
    for k in range(N):
        u = ctrl.update(x[:3], R[:, k])
        offset.append(ctrl.v_hat - x[3:])
        x = Ad @ x + Bd @ u
    offset = np.array(offset)
    # constant offset -v0 (to the O(h^2) trapezoid error of int y; measured 1.5e-7 m/s: 6.5x)
    np.testing.assert_allclose(
        offset[10:], np.broadcast_to(-v0, offset[10:].shape), rtol=0, atol=1e-6
    )
    e_end = x[:3] - ref.evaluate(T, 0)[0]
    assert np.abs(e_end).max() < 1e-9  # measured 1.1e-10 m; 8.9x

    # flatness controller with the same velocity offset: steady error -k1 delta / k0
    fg = flat_gains(zeta=0.9, omega_n=40, n=3)
    fc = FlatnessController(model, fg, theta, dt=h)
    x = x0.copy()
    for k in range(N):
        u = fc.update(x[:3], x[3:] - v0, R[:, k])
        x = Ad @ x + Bd @ u
    e_flat = x[:3] - ref.evaluate(T, 0)[0]
    # u = M v + C (y' - delta) + K y, v = y*'' - k1 (y' - delta - y*') - k0 e with
    # delta = v0 gives e'' + k1 e' + k0 e = (k1 - c/m) delta (chain: C diagonal)
    m, c = theta[:3], theta[3:6]
    # the steady state is reached to round-off by T: measured 2.1e-9 relative; 9.5x
    np.testing.assert_allclose(e_flat, (fg.k[1] - c / m) * v0 / fg.k[0], rtol=2e-8)


def test_flatness_controller_error_follows_second_order_ode():
    model, theta = chain(3), msd.random_chain_theta(3, seed=2)
    h = 1e-4
    fg = flat_gains(poles=[-30 + 10j, -30 - 10j], n=3)
    fc = FlatnessController(model, fg, theta, dt=h)
    ref = smooth_reference(3)
    A, Bs, _, _ = model.state_space(theta)
    Ad, Bd = zoh_discretize(A, Bs, h)
    N = 3000
    t = np.arange(N) * h
    R = ref.evaluate(t, 2)
    dv0 = np.array([0.0, 0.01, -0.01])
    x = np.r_[R[0, 0] + [1e-3, -1e-3, 5e-4], R[1, 0] + dv0]
    E = np.zeros((N, 3))
    for k in range(N):
        E[k] = x[:3] - R[0, k]
        x = Ad @ x + Bd @ fc.update(x[:3], x[3:], R[:, k])
    ode = _ode_solution(fg, np.array([E[0], dv0]), t)
    dev = np.abs(E - ode).max() / np.abs(E).max()
    assert dev < _hold_bound(fg, h), dev  # the hold's half-sample lag, as for the GPI (3.0e-3)


def test_gpi_with_noise_tracks_to_within_noise():
    model, theta = chain(6), BENCHMARK_THETA
    g = gpi_gains(zeta=1.0, omega_n=50, real_pole=50, n=6)
    ref = smooth_reference(6, T=1.0)
    sigma = 1e-5
    res = simulate_closed_loop(model, theta, ref, g, 1.0, noise_y=sigma, seed=4)
    clean = simulate_closed_loop(model, theta, ref, g, 1.0)
    # Without noise the error is the hold's lag during the 5-30 mm moves
    # (measured 1.7e-7 m); with noise, the loop of bandwidth ~50 rad/s passes
    # only a fraction ~sqrt(50 h) of the white position noise to the true
    # positions: RMS ~0.1 sigma.
    assert clean.rms(0.3) < 5e-7
    assert res.rms(0.3) < 0.3 * sigma
    assert res.rms(0.3) > 0.02 * sigma  # the noise does reach the positions


# -- bad input --------------------------------------------------------------------------
@pytest.fixture
def gpi6():
    return GPIController(
        chain(6), gpi_gains(zeta=1, omega_n=50, real_pole=50, n=6), 1e-4, BENCHMARK_THETA
    )


def test_gpi_bad_input_raises_and_keeps_state(gpi6):
    ref = np.zeros((3, 6))
    gpi6.update(np.full(6, 1e-3), ref)
    state = gpi6.state.copy()
    y = np.full(6, 1e-3)
    y[2] = np.nan
    with pytest.raises(InputError, match="y contains NaN"):
        gpi6.update(y, ref)
    with pytest.raises(InputError, match="y has 5 entries, expected 6"):
        gpi6.update(np.zeros(5), ref)
    with pytest.raises(InputError, match="ref must be"):
        gpi6.update(np.zeros(6), np.zeros((2, 6)))
    bad_ref = ref.copy()
    bad_ref[2, 0] = np.inf
    with pytest.raises(InputError, match="ref contains NaN or Inf"):
        gpi6.update(np.zeros(6), bad_ref)
    with pytest.raises(InputError, match="theta has 18 entries"):
        gpi6.update(np.zeros(6), ref, theta=BENCHMARK_THETA[:-1])
    th = BENCHMARK_THETA.copy()
    th[1] = -1.0
    with pytest.raises(InputError, match="non-positive mass"):
        gpi6.update(np.zeros(6), ref, theta=th)
    th[1] = np.nan
    with pytest.raises(InputError, match="theta contains NaN"):
        gpi6.set_theta(th)
    np.testing.assert_array_equal(gpi6.state, state)


def test_casadi_step_status_and_nan_force_on_bad_input():
    model = chain(6)
    g = gpi_gains(zeta=1, omega_n=50, real_pole=50, n=6)
    f = gpi_function(model)
    assert f.name() == "msd_gpi_step"
    assert f.name_in() == ["xi", "y", "r", "dr", "ddr", "u_ext", "theta", "k", "h"]
    assert f.name_out() == ["u", "xi_next", "v_hat", "e", "status"]
    xi = np.zeros(f.size1_in(0))
    z = np.zeros(6)
    y = np.full(6, 1e-3)
    u, xn, _, _, st = f(xi, y, z, z, z, z, BENCHMARK_THETA, g.k, 1e-4)
    assert int(st) == 1 and np.all(np.isfinite(np.array(u)))
    y[4] = np.nan
    u, xn, _, _, st = f(xi, y, z, z, z, z, BENCHMARK_THETA, g.k, 1e-4)
    assert int(st) == 0
    assert np.all(np.isnan(np.array(u)))
    np.testing.assert_array_equal(np.array(xn).ravel(), xi)


def test_bumpless_transfer_gives_the_old_force(gpi6):
    ref = np.zeros((3, 6))
    rng = np.random.default_rng(0)
    for _ in range(50):
        gpi6.update(1e-3 * rng.standard_normal(6), ref)
    y = 1e-3 * rng.standard_normal(6)
    old = gpi6.force(y, ref)
    new_theta = BENCHMARK_THETA * 1.2
    tr = gpi_transfer_function(chain(6))
    xi_new, du, st = tr(
        gpi6.state,
        y,
        ref[0],
        ref[1],
        ref[2],
        np.zeros(6),
        BENCHMARK_THETA,
        new_theta,
        gpi6.gains.k,
        1e-4,
    )
    assert int(st) == 1
    naive = gpi6.function(gpi6.state, y, *ref, np.zeros(6), new_theta, gpi6.gains.k, 1e-4)[0]
    np.testing.assert_allclose(np.array(du).ravel(), np.array(naive).ravel() - old, rtol=1e-12)
    assert np.abs(np.array(du)).max() > 1e-3
    u = gpi6.update(y, ref, theta=new_theta)  # bumpless by default
    np.testing.assert_allclose(u, old, rtol=1e-10, atol=1e-12)


def test_closed_loop_poles_are_the_requested_ones():
    model = chain(6)
    poles = [-20.0, -35.0 + 15j, -35.0 - 15j]
    g = gpi_gains(poles, n=6)
    got = closed_loop_poles(model, BENCHMARK_THETA, BENCHMARK_THETA, g)
    assert got.size == 18
    # each requested pole six times (simple poles: round-off only).  Measured 4.3e-14
    # relative (LAPACK's eigenvalues of the closed-loop matrix); 1e-12 is 23x, not 10x:
    # the rounding of a nonsymmetric eigensolver differs between LAPACK builds
    for p in poles:
        assert np.sum(np.abs(got - p) < 1e-12 * abs(p)) == 6, p
    # stiffness 30 % low in the controller: slower but here still stable;
    # the simulated nominal loop decays at the same rate
    fac = np.ones(19)
    fac[12:] = 0.7
    p = closed_loop_poles(
        model,
        BENCHMARK_THETA,
        BENCHMARK_THETA * fac,
        gpi_gains(zeta=1, omega_n=50, real_pole=50, n=6),
    )
    assert p[0].real < 0
