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
                n=2,
                elements=[
                    Element("spring", 0, 1, name="k"),
                    Element("spring", 1, GROUND, name="k"),
                ],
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
    # the textbook oscillator m x'' + c x' + k x = u: w_n = sqrt(k / m)
    m = chain(1)
    A, B, C, D = m.state_space([2.0, 0.4, 150.0])
    # measured exactly equal (1 x 1 solves and eigenvalues); rtol 1e-15 (default
    # 1e-7) leaves a few ulp for another LAPACK's rounding
    np.testing.assert_allclose(A, [[0.0, 1.0], [-75.0, -0.2]], rtol=1e-15, atol=0)
    np.testing.assert_allclose(B, [[0.0], [0.5]], rtol=1e-15, atol=0)
    w = m.natural_frequencies([2.0, 0.4, 150.0])
    np.testing.assert_allclose(w, [np.sqrt(75.0)], rtol=1e-15, atol=0)


# -- structural identifiability -----------------------------------------------------
def test_chain_of_one_is_the_textbook_oscillator():
    m = chain(1)
    assert m.names == ["m1", "c1", "k1"] and m.kind == "chain"
    M, C, K = m.matrices([2.0, 0.4, 150.0])
    assert (M.tolist(), C.tolist(), K.tolist()) == ([[2.0]], [[0.4]], [[150.0]])
    np.testing.assert_array_equal(m.B, [[1.0]])
    assert m.parallel_groups == () and m.identifiability_message() is None


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_the_paper_chain_has_nothing_in_parallel(n):
    m = chain(n)
    assert m.n_params == 3 * n + 1  # unchanged for n >= 2
    assert m.parallel_groups == () and m.identifiability_message() is None


def test_parallel_springs_to_ground_are_named():
    # the old 1-DOF chain: k1 and k(n+1) both join the carriage to ground
    m = Topology(
        1,
        elements=[
            Element("damper", 0, GROUND),
            Element("spring", GROUND, 0),
            Element("spring", 0, GROUND),
        ],
    ).build()
    assert m.names == ["m1", "c1", "k1", "k2"]
    assert m.parallel_groups == (("k1", "k2"),)
    assert m.identifiability_message() == (
        "k1 and k2 act in parallel on carriage 1: only k1 + k2 can be identified"
    )


def test_parallel_dampers_between_carriages_and_three_springs_are_named():
    m = Topology(
        3,
        elements=[
            Element("damper", 0, 1),
            Element("damper", 2, GROUND),
            Element("damper", 1, 0, name="cb"),  # same pair, the other order
            Element("spring", 1, 2),
            Element("spring", 0, GROUND),
            Element("spring", 2, 1),
            Element("spring", 1, 2, name="kc"),
        ],
    ).build()
    assert m.parallel_groups == (("c1", "cb"), ("k1", "k3", "kc"))
    assert m.identifiability_message() == (
        "c1 and cb act in parallel on carriages 1 and 2: only c1 + cb can be identified; "
        "k1, k3 and kc act in parallel on carriages 2 and 3: only k1 + k3 + kc can be identified"
    )


def test_a_known_element_beside_an_unknown_one_is_not_parallel():
    m = Topology(
        1, elements=[Element("spring", 0, GROUND), Element("spring", 0, GROUND, value=10.0)]
    ).build()
    assert m.names == ["m1", "k1"]
    assert m.parallel_groups == () and m.identifiability_message() is None


def test_a_model_without_parallel_elements_has_none():
    m = Topology(
        2,
        masses=[None, 2.0],
        elements=[
            Element("spring", GROUND, 0),
            Element("spring", 0, 1),
            Element("spring", 1, GROUND),
            Element("damper", 0, 1),
            Element("damper", 0, GROUND),
        ],
        inputs=[1],
    ).build()
    assert m.parallel_groups == () and m.identifiability_message() is None


def test_carriages_no_force_reaches_are_named():
    # carriage 2 hangs on its own spring and damper, with no force: free decay only
    m = Topology(
        2,
        elements=[
            Element("damper", 1, GROUND),
            Element("spring", 0, GROUND),
            Element("spring", 1, GROUND),
        ],
        inputs=[0],
    ).build()
    assert m.parallel_groups == ()
    assert m.identifiability_message() == (
        "m2, c1 and k2 act only on carriage 2, which no force and no known element reaches: "
        "only their ratios can be identified"
    )
    # a known mass on carriage 2 fixes the scale; so does a spring to carriage 1
    for fix in (dict(masses=[None, 1.0]), dict(elements=[Element("spring", 0, 1)])):
        topo = Topology(
            2,
            masses=fix.get("masses"),
            elements=[Element("damper", 1, GROUND), Element("spring", 0, GROUND)]
            + fix.get("elements", [Element("spring", 1, GROUND)]),
            inputs=[0],
        )
        assert topo.build().identifiability_message() is None


def test_hand_built_dependences_are_found_from_the_expressions():
    th = ca.SX.sym("theta", 4)
    M = ca.diag(ca.vertcat(th[0], th[1]))
    C = ca.SX.zeros(2, 2)
    K = ca.diag(ca.vertcat(2 * th[2], 3 * th[2] + th[3] - th[3]))  # th[3] cancels
    m = Model(th, M, C, K, np.eye(2), ["ma", "mb", "ka", "kb"])
    assert m.parallel_groups == ()
    assert m.identifiability_message() == "kb does not enter M, C or K: cannot be identified"
    # a column that is a multiple of another (not equal: not "parallel")
    K2 = ca.diag(ca.vertcat(th[2] + 2 * th[3], 2 * th[2] + 4 * th[3]))
    msg = Model(th, M, C, K2, np.eye(2), ["ma", "mb", "ka", "kb"]).identifiability_message()
    assert msg == (
        "the regressor columns of ka and kb are linearly dependent for every record: "
        "only 1 combination of them can be identified"
    )


def test_an_unidentifiable_model_can_still_be_simulated():
    from msd_casadi import simulate

    m = Topology(1, elements=[Element("spring", 0, GROUND), Element("spring", 0, GROUND)]).build()
    t = np.arange(5) * 0.01
    rec = simulate(m, [1.0, 50.0, 50.0], t, np.ones((5, 1)))
    ref = simulate(chain(1), [1.0, 0.0, 100.0], t, np.ones((5, 1)))
    np.testing.assert_array_equal(rec.y, ref.y)


def test_check_theta_names_the_problem():
    with pytest.raises(InputError, match="3 entries"):
        chain(2).check_theta([1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="NaN"):
        chain(1).check_theta([1.0, np.nan, 1.0])
