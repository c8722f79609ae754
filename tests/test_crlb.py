"""Cramer-Rao bound: against an independent Fisher matrix built in numpy from
finite differences of the exact simulation (msd_casadi.plant)."""

import numpy as np
import pytest

import msd_casadi as msd
from msd_casadi import InputError
from msd_casadi.analysis import OutputErrorModel, crlb, group_max


def fd_jacobian(model, theta, t, u, x0, rel=1e-4):
    """d y / d [theta, x0] (N, n, p + 2n): central differences of the exact
    simulation in theta; the response is linear in x0, so its columns are
    free responses to unit initial states.  The step 1e-4 balances the
    O(h^2) truncation (~4e-8 relative) against round-off of the simulation
    divided by h (~1e-7 at h = 1e-5 for the weakest damper)."""
    cols = []
    for j in range(model.n_params):
        h = rel * abs(theta[j])
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        cols.append(
            (msd.simulate(model, tp, t, u, x0=x0).x - msd.simulate(model, tm, t, u, x0=x0).x)
            / (2 * h)
        )
    zero_u = np.zeros_like(u)
    for i in range(2 * model.n):
        e = np.zeros(2 * model.n)
        e[i] = 1.0
        cols.append(msd.simulate(model, theta, t, zero_u, x0=e).x)
    return np.stack(cols, axis=2)


def fisher_crlb(S, sigma, p):
    J = S.reshape(-1, S.shape[2])
    F = J.T @ J / sigma**2
    cov = np.linalg.inv(F)
    return np.sqrt(np.diag(cov)[:p]), F


@pytest.fixture(scope="module")
def short6():
    return msd.benchmark_record(duration=0.2, oversample=1)


@pytest.fixture(scope="module")
def fd6(short6):
    rec = short6
    return fd_jacobian(msd.chain(6), rec.theta, rec.t, rec.u, rec.x0)


def test_sensitivities_match_finite_differences(short6, fd6):
    rec = short6
    model = msd.chain(6)
    oe = OutputErrorModel(model, rec.t, rec.u)
    y, S = oe.sensitivities(rec.theta, rec.x0)
    # two propagations of the same FOH recursion: measured 2.2e-18 m (motions of
    # 1e-3 m, ulp 2e-19); 9.2x
    np.testing.assert_allclose(y, rec.x, rtol=0, atol=2e-17)
    scale = np.abs(fd6).max(axis=(0, 1))
    # the finite differences' own error (see fd_jacobian): measured 3.7e-8; 8.1x
    assert np.max(np.abs(S - fd6) / scale) < 3e-7


def test_crlb_agrees_with_independent_fisher(short6, fd6):
    rec = short6
    model = msd.chain(6)
    sigma = 1e-5
    ref_std, ref_F = fisher_crlb(fd6, sigma, model.n_params)
    b = crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=sigma)
    assert b["names"] == model.names
    assert b["std"].shape == (19,) and b["cov"].shape == (19, 19) and b["fisher"].shape == (31, 31)
    # the reference's finite differences (~4e-8) set the agreement: measured
    # 7.4e-8 on the std, 4.5e-11 of the largest Fisher entry; 9.4x and 8.9x
    assert np.max(np.abs(b["std"] / ref_std - 1)) < 7e-7
    np.testing.assert_allclose(b["fisher"], ref_F, rtol=0, atol=4e-10 * np.abs(ref_F).max())
    np.testing.assert_allclose(b["rel_std"], b["std"] / rec.theta)


def test_crlb_general_topology_agrees_with_finite_differences():
    """A non-chain network: a known coupling spring, an unknown coupling damper,
    one force on the second carriage only."""
    E = msd.Element
    topo = msd.Topology(
        2,
        masses=[None, 1.5],
        elements=[
            E("spring", msd.GROUND, 0, name="k1"),
            E("spring", 0, 1, value=800.0),
            E("spring", 1, msd.GROUND, name="k3"),
            E("damper", 0, 1, name="c12"),
            E("damper", 1, msd.GROUND, name="c2"),
        ],
        inputs=[1],
    )
    model = topo.build()
    theta = np.array([0.8, 1.2, 2.0, 900.0, 1100.0])  # m1, c12, c2, k1, k3
    assert model.names == ["m1", "c12", "c2", "k1", "k3"]
    t = np.arange(3001) * 1e-4
    u = msd.multisine(t, 1, seed=3)
    x0 = np.array([1e-3, -2e-3, 1e-2, 0.0])
    S = fd_jacobian(model, theta, t, u, x0)
    ref_std, _ = fisher_crlb(S, 1e-5, model.n_params)
    b = crlb(model, theta, t, u, x0, noise_y=1e-5)
    assert np.max(np.abs(b["std"] / ref_std - 1)) < 5e-7  # measured 5.8e-8; 8.6x


def test_crlb_full_inertia_matrix_agrees_with_finite_differences():
    """A Model built by hand with a coupled (non-diagonal) inertia matrix."""
    import casadi as ca

    th = ca.SX.sym("theta", 4)  # m1, m2, c, k
    M = ca.vertcat(ca.horzcat(th[0], 0.1), ca.horzcat(0.1, th[1]))
    C = ca.vertcat(ca.horzcat(th[2], 0), ca.horzcat(0, 0.5))
    K = ca.vertcat(ca.horzcat(th[3] + 500, -500), ca.horzcat(-500, 900))
    model = msd.Model(th, M, C, K, np.eye(2), ["m1", "m2", "c", "k"])
    theta = np.array([1.0, 1.4, 2.0, 700.0])
    t = np.arange(2001) * 1e-4
    u = msd.multisine(t, 2, seed=5)
    x0 = np.array([1e-3, 0.0, 0.0, -1e-2])
    ref_std, _ = fisher_crlb(fd_jacobian(model, theta, t, u, x0), 1e-5, 4)
    b = crlb(model, theta, t, u, x0, noise_y=1e-5)
    assert np.max(np.abs(b["std"] / ref_std - 1)) < 2e-7  # measured 2.1e-8; 9.4x


def test_crlb_scales_with_noise_and_initial_state_costs_information(short6):
    rec = short6
    model = msd.chain(6)
    b1 = crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=1e-5)
    b2 = crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=1e-4)
    np.testing.assert_allclose(b2["std"], 10 * b1["std"], rtol=4e-13)  # measured 4.5e-14
    # with x0 known the bound would be the inverse of the theta block: smaller
    p = model.n_params
    known_x0 = np.sqrt(np.diag(np.linalg.inv(b1["fisher"][:p, :p])))
    assert np.all(known_x0 <= b1["std"] * (1 + 1e-9))
    assert np.any(known_x0 < 0.9 * b1["std"])


def test_crlb_figures_on_the_benchmark_window():
    """Order of magnitude of the issue's reference (0.5 s, sigma = 1e-5 m:
    1.6e-4 / 2.8e-3 / 1.8e-4); the excitation differs, so within a factor 2."""
    rec = msd.benchmark_record(duration=0.5, oversample=1)
    model = msd.chain(6)
    g = group_max(model, crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=1e-5)["rel_std"])
    for key, ref in (("m", 1.6e-4), ("c", 2.8e-3), ("k", 1.8e-4)):
        assert ref / 2 < g[key] < 2 * ref, (key, g[key])


def test_force_noise_adds_output_variance_through_the_impulse_response(short6):
    rec = short6
    model = msd.chain(6)
    oe = OutputErrorModel(model, rec.t, rec.u)
    # independent: positions after one unit force sample, by the exact simulation
    j, N = 5, rec.t.size
    t_long = np.arange(N + j) * rec.dt
    energy = np.zeros(model.n)
    for i in range(model.n_inputs):
        spike = np.zeros((N + j, model.n_inputs))
        spike[j, i] = 1.0  # a sample of force noise, linear to its neighbours
        x = msd.simulate(model, rec.theta, t_long, spike).x
        energy += (x[j:] ** 2).sum(axis=0)  # the N samples from the spike on
    np.testing.assert_allclose(oe.impulse_energy(rec.theta), energy, rtol=2e-14)  # 2.4e-15
    b0 = crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=1e-5)
    b1 = crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=1e-5, noise_u=1e-2)
    # measured 2.2e-16 (1 ulp) here and below; 9x
    np.testing.assert_allclose(
        b1["sigma"] ** 2, 1e-10 + 1e-4 * oe.impulse_energy(rec.theta), rtol=2e-15
    )
    assert np.all(b1["std"] > b0["std"])
    bu = crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=0.0, noise_u=1e-2)  # force noise only
    np.testing.assert_allclose(bu["sigma"] ** 2, 1e-4 * oe.impulse_energy(rec.theta), rtol=2e-15)


def test_crlb_rejects_bad_input(short6):
    rec = short6
    model = msd.chain(6)
    with pytest.raises(InputError):
        crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=0.0)
    with pytest.raises(InputError):
        crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=-1e-5)
    with pytest.raises(InputError):
        crlb(model, rec.theta, rec.t, rec.u, rec.x0, noise_y=1e-5, noise_u=-1.0)
    with pytest.raises(InputError):
        crlb(model, rec.theta[:5], rec.t, rec.u, rec.x0, noise_y=1e-5)
    with pytest.raises(InputError):
        crlb(model, rec.theta, rec.t, rec.u[:, :3], rec.x0, noise_y=1e-5)
    with pytest.raises(InputError):
        crlb(model, rec.theta, rec.t, rec.u, rec.x0[:3], noise_y=1e-5)
