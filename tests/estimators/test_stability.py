from __future__ import annotations

import numpy as np
import pytest

from estimators import Estimator, load_mechanism
from estimators.stability import analyze
from simulated_hw import BenchPhysics


def test_mm2_is_stable_and_mm1_is_not_section_2_4():
    """MM1's cable lines cross near the centre of rotation: the preload's geometric stiffness is
    negative there and the elastic one small, so one mode has negative stiffness (Fig. 9)."""
    mm1, mm2 = analyze(load_mechanism("mm1_reduced")), analyze(load_mechanism("mm2_reduced"))
    assert mm2.stable and mm2.min_eigenvalue > 1000
    assert not mm1.stable and mm1.min_eigenvalue < mm2.min_eigenvalue
    for name in ("mm2_bench_i", "mm2_bench_ii", "mm3_planar"):
        assert analyze(load_mechanism(name)).stable, name


def test_stiffness_matches_finite_differences_of_the_simulators_balance():
    """K from the analysis against how far the simulator's A moves under a small extra force."""
    mech = load_mechanism("mm2_bench_i")
    st = analyze(mech)
    physics = BenchPhysics(mech)
    df = 0.01  # N
    for axis in (0, 1):
        f = np.zeros(2)
        f[axis] = df
        dx = physics.balance(f).position[:2] - physics.unloaded.position[:2]
        # Under a force at P both translation and rotation move; solve K x = [f; p_P x f] instead.
        arm = mech.point_p
        wrench = np.array([f[0], f[1], (arm[0] * f[1] - arm[1] * f[0]) / st.length_scale_m])
        predicted = np.linalg.solve(st.stiffness, wrench)[:2]
        np.testing.assert_allclose(dx, predicted, rtol=2e-3, atol=1e-9)


def test_geometric_term_grows_with_preload():
    mech = load_mechanism("mm2_reduced")
    st = analyze(mech)
    assert np.abs(st.geometric).max() > 0.1 * np.abs(st.elastic).max()
    assert st.condition_q == pytest.approx(
        np.linalg.cond(np.diag([1, 1, 1 / st.length_scale_m]) @ Estimator(mech).Q0[[0, 1, 5]]), rel=1e-3
    )


@pytest.mark.parametrize("name", ["mm2_bench_ii", "mm2_bench_i", "mm1_reduced"])
def test_analytic_geometric_jacobian_matches_finite_differences(name):
    from estimators import kernels
    from estimators.statics import Model

    mech = load_mechanism(name)
    est = Estimator(mech)
    m = est.m
    T = est.T0 + 0.5  # any tensions: the Jacobian is taken at fixed tensions
    G = kernels.balance_jacobian(m.fixed, m.mobile, m.com, m.weight, est.p0, est.S0, T, m.dofs)
    h = 1e-7
    for col, dof in enumerate(m.dofs):
        w = []
        for sign in (1, -1):
            twist = np.zeros(6)
            twist[dof] = sign * h
            S = kernels.rotate_by(twist[3:].copy(), est.S0)
            Q, _ = Model.cables(m, est.p0 + twist[:3], S)
            w.append(Q @ T + m.gravity_wrench(S))
        np.testing.assert_allclose(G[:, col], (w[0] - w[1]) / (2 * h), rtol=1e-5, atol=1e-6 * np.abs(G).max())
