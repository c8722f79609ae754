import casadi as ca
import numpy as np
import pytest

from msd_casadi import GROUND, Element, InputError, Model, Topology, chain


def test_chain_names_and_order():
    m = chain(3)
    assert m.names == ["m1", "m2", "m3", "c1", "c2", "c3", "k1", "k2", "k3", "k4"]
    assert m.n_params == 3 * 3 + 1


def test_chain_matrices_match_paper_equations():
    # eq. (1) written out by hand for n = 3
    th = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 10.0, 20.0, 30.0, 40.0])
    M, C, K = chain(3).matrices(th)
    np.testing.assert_array_equal(M, np.diag([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(C, np.diag([0.1, 0.2, 0.3]))
    np.testing.assert_array_equal(K, [[30.0, -20.0, 0.0], [-20.0, 50.0, -30.0], [0.0, -30.0, 70.0]])


def test_topology_known_and_unknown_elements():
    topo = Topology(
        2,
        masses=[None, 2.0],
        elements=[
            Element("spring", GROUND, 0, name="ka"),
            Element("spring", 0, 1, value=50.0),
            Element("damper", 0, 1, name="cab"),
        ],
        inputs=[1],
    )
    model = topo.build()
    assert model.names == ["m1", "cab", "ka"]
    M, C, K = model.matrices([3.0, 0.5, 100.0])
    np.testing.assert_array_equal(M, np.diag([3.0, 2.0]))
    np.testing.assert_array_equal(C, [[0.5, -0.5], [-0.5, 0.5]])
    np.testing.assert_array_equal(K, [[150.0, -50.0], [-50.0, 50.0]])
    np.testing.assert_array_equal(model.B, [[0.0], [1.0]])


@pytest.mark.parametrize(
    "bad, message",
    [
        (dict(n=2, elements=[Element("spring", 0, 5)]), "carriage 5"),
        (dict(n=2, masses=[1.0]), "masses has 1"),
        (dict(n=2, inputs=[3]), "input on carriage 3"),
        (
            dict(
                n=2, elements=[Element("spring", 0, 1, name="k"), Element("damper", 0, 1, name="k")]
            ),
            "used twice",
        ),
    ],
)
def test_topology_rejects_bad_descriptions(bad, message):
    with pytest.raises(InputError, match=message):
        Topology(**bad).build()


def test_element_rejects_self_loop_and_bad_kind():
    with pytest.raises(InputError, match="itself"):
        Element("spring", 1, 1)
    with pytest.raises(InputError, match="kind"):
        Element("mass", 0, 1)


def test_model_rejects_nonlinear_or_asymmetric():
    th = ca.SX.sym("theta", 2)
    eye = ca.SX.eye(2)
    with pytest.raises(InputError, match="not affine"):
        Model(th, eye * th[0] ** 2, eye, eye, np.eye(2), ["a", "b"])
    K = ca.SX.zeros(2, 2)
    K[0, 1] = th[1]
    with pytest.raises(InputError, match="not symmetric"):
        Model(th, eye, eye, K, np.eye(2), ["a", "b"])


def test_state_space_and_natural_frequency_single_dof():
    # one carriage between two springs: w_n = sqrt((k1 + k2) / m)
    m = chain(1)
    A, B, C, D = m.state_space([2.0, 0.4, 100.0, 50.0])
    # measured exactly equal (1 x 1 solves and eigenvalues); rtol 1e-15 (default
    # 1e-7) leaves a few ulp for another LAPACK's rounding
    np.testing.assert_allclose(A, [[0.0, 1.0], [-75.0, -0.2]], rtol=1e-15, atol=0)
    np.testing.assert_allclose(B, [[0.0], [0.5]], rtol=1e-15, atol=0)
    w = m.natural_frequencies([2.0, 0.4, 100.0, 50.0])
    np.testing.assert_allclose(w, [np.sqrt(75.0)], rtol=1e-15, atol=0)


def test_check_theta_names_the_problem():
    with pytest.raises(InputError, match="3 entries"):
        chain(2).check_theta([1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="NaN"):
        chain(1).check_theta([1.0, np.nan, 1.0, 1.0])
