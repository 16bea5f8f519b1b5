"""The actuated mode's statics against the simulator's (its own code): inverse kinematics and the
force distribution that holds A at a goal pose within the cables' tension range."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import null_space

from estimators.actuation import cable_lengths, distribute, motor_angles, pose_for_tip
from estimators.mechanism import load_mechanism
from estimators.statics import Model
from simulated_hw.physics import BenchPhysics


@pytest.fixture(scope="module")
def bench_ii():
    return load_mechanism("mm2_bench_ii")


def test_inverse_kinematics_gives_the_simulators_lengths(bench_ii):
    physics = BenchPhysics(bench_ii)
    for load in ([0.0, 0.0, 0.0], [1.0, -2.0, -5.0], [0.0, 3.0, 2.0]):
        bal = physics.balance(np.array(load))
        np.testing.assert_allclose(cable_lengths(bench_ii, bal.position, bal.rotation), bal.lengths, atol=1e-15)
        np.testing.assert_allclose(pose_for_tip(bench_ii, bal.tip, bal.rotation), bal.position, atol=1e-15)


def balance_residual(mech, p, S, tensions, force=None, gravity=None):
    model = Model(mech)
    force = np.zeros(3) if force is None else force
    if gravity is not None:
        model.weight = mech.mass_kg * gravity
    Q, _ = model.cables(p, S)
    load = np.concatenate([force, np.cross(S @ model.point_p, force)])
    return (Q @ tensions + model.gravity_wrench(S) + load)[list(mech.dofs)]


@pytest.mark.parametrize("force", [[0.0, 0.0, 0.0], [0.5, -0.3, -2.0]])
def test_the_distribution_holds_a_within_the_range_nearest_its_middle(bench_ii, force):
    p, S = np.array([0.3e-3, -0.2e-3, 0.5e-3]), np.eye(3)
    d = distribute(bench_ii, p, S, 2.0, 12.0, force=np.array(force))
    assert d.feasible, d.reason
    assert np.max(np.abs(balance_residual(bench_ii, p, S, d.tensions, np.array(force)))) < 1e-9
    assert np.all(d.tensions >= 2.0 - 1e-12) and np.all(d.tensions <= 12.0 + 1e-12)
    # The nearest the middle: no balanced move within the range brings it closer.
    model = Model(bench_ii)
    Q, _ = model.cables(p, S)
    N = null_space(Q[list(bench_ii.dofs)])
    assert N.shape[1] == 2  # 8 cables, 6 degrees of freedom
    cost = np.sum((d.tensions - 7.0) ** 2)
    rng = np.random.default_rng(1)
    for step in rng.normal(0, 0.05, (200, 2)):
        moved = d.tensions + N @ step
        if np.all((moved >= 2.0) & (moved <= 12.0)):
            assert np.sum((moved - 7.0) ** 2) >= cost - 1e-9


def test_a_goal_no_tensions_in_the_range_can_hold_is_refused(bench_ii):
    d = distribute(bench_ii, np.zeros(3), np.eye(3), 1.0, 5.0, force=np.array([40.0, 0.0, 0.0]))
    assert not d.feasible and d.tensions is None
    assert "no tensions within [1, 5] N hold A at this pose" in d.reason and "outside the workspace" in d.reason


def test_a_planar_mechanism_and_a_turned_base(bench_ii):
    planar = load_mechanism("mm2_bench_i")
    d = distribute(planar, np.array([0.5e-3, 0.0, 0.0]), np.eye(3), 1.0, 30.0)
    assert d.feasible, d.reason
    assert np.max(np.abs(balance_residual(planar, np.array([0.5e-3, 0, 0]), np.eye(3), d.tensions))) < 1e-9
    # Gravity along B's x (the base on its side): the tensions change, the balance holds.
    upright = distribute(bench_ii, np.zeros(3), np.eye(3), 2.0, 12.0)
    turned = distribute(bench_ii, np.zeros(3), np.eye(3), 2.0, 12.0, gravity=np.array([9.80665, 0.0, 0.0]))
    assert turned.feasible and not np.allclose(turned.tensions, upright.tensions)
    g = np.array([9.80665, 0.0, 0.0])
    assert np.max(np.abs(balance_residual(bench_ii, np.zeros(3), np.eye(3), turned.tensions, gravity=g))) < 1e-9
    assert np.max(np.abs(balance_residual(bench_ii, np.zeros(3), np.eye(3), turned.tensions))) > 1e-3


def test_bad_limits_are_one_line(bench_ii):
    with pytest.raises(ValueError, match="give 0 <= minimum < maximum"):
        distribute(bench_ii, np.zeros(3), np.eye(3), 5.0, 5.0)


def test_motor_angles_put_the_simulated_bench_at_the_goal(bench_ii):
    """End to end on the statics: a goal pose -> lengths -> tensions -> motor angles; the simulator's
    own bench with its springs' rest moved by those angles (its own solver, from the nominal pose)
    comes to rest at the goal, under gravity and a load at P."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    motors = load_mechanism("mm2_bench_ii_motors")
    lo, hi = motors.tension_range_n
    goal_p = np.array([0.4e-3, -0.3e-3, 0.6e-3])
    goal_S = Rotation.from_euler("xyz", [1.0, -0.5, 2.0], degrees=True).as_matrix()
    load = np.array([0.3, 0.0, -1.5])
    d = distribute(motors, goal_p, goal_S, lo, hi, force=load)
    assert d.feasible, d.reason
    theta, why = motor_angles(motors, d.lengths, d.tensions)
    assert theta is not None, why
    r = np.array([m.pulley_radius_m for m in motors.motors])
    moved = dataclasses.replace(motors, preload=motors.preload - motors.k_eq * r * theta)  # gear ratio 1
    bal = BenchPhysics(moved).balance(load)
    np.testing.assert_allclose(bal.position, goal_p, atol=1e-12)
    np.testing.assert_allclose(bal.rotation, goal_S, atol=1e-12)
    np.testing.assert_allclose(bal.tensions, d.tensions, atol=1e-9)
    # At the nominal pose with every cable at its preload, the motors are at 0: the sensing bench.
    zero, _ = motor_angles(motors, motors.l_nominal, motors.preload)
    np.testing.assert_allclose(zero, 0.0, atol=1e-15)


def test_a_motor_beyond_its_travel_or_torque_is_refused():
    motors = load_mechanism("mm2_bench_ii_motors")
    far = motors.l_nominal + 0.5  # half a metre of cable each: beyond +-60 rad of a 5 mm drum
    theta, why = motor_angles(motors, far, motors.preload)
    assert theta is None and "beyond its travel [-60, 60] rad" in why
    theta, why = motor_angles(motors, motors.l_nominal, np.full(8, 100.0))
    assert theta is None and "would hold 0.5 N m, beyond its 0.3 N m" in why
    with pytest.raises(ValueError, match="has no motors"):
        motor_angles(load_mechanism("mm2_bench_ii"), motors.l_nominal, motors.preload)


def test_a_windings_uncertainty_widens_the_lengths_chi_square_by_its_own_share():
    """A cable 50 um longer than its winding says (an encoder read between its samples while the
    motor turns): told nothing, the lengths' chi-square sees 50 um against the springs' 1 um noise;
    told the winding is uncertain by 50 um on that cable, the kernel's noise row takes exactly that
    share (through k_eq / k_spring, since the winding is length already) and the chi-square falls to
    what the declared noise explains; told None again, the row is the declared noise."""
    from estimators.estimator import Estimator
    from estimators.mechanism import load_mechanism

    mech = load_mechanism("mm2_bench_ii_motors")
    est = Estimator(mech, sensor_noise_m=1e-6)
    declared = est._args[3][4].copy()
    off = np.zeros(mech.n_cables)
    off[3] = 50e-6
    est.set_winding(-off)  # the length the estimator builds is 50 um short of the bench's on cable 3
    blind = est.update(np.zeros(mech.n_cables))
    sigma = np.full(mech.n_cables, 1e-9)
    sigma[3] = 50e-6
    est.set_winding(-off, sigma)
    springs = est._args[3]
    np.testing.assert_allclose(springs[4], np.sqrt(declared**2 + (sigma * springs[1] / springs[0]) ** 2))
    told = est.update(np.zeros(mech.n_cables))
    assert blind.chi2 > 100 and told.chi2 < 0.1 * blind.chi2, (blind.chi2, told.chi2)
    est.set_winding(-off)
    np.testing.assert_array_equal(est._args[3][4], declared)
