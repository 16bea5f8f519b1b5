"""The simulated bench's motors: drives that follow their targets within their limits, and a bench
whose springs' rest moves with them, so that the statics' motor angles bring A to its goal."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.actuation import distribute, motor_angles, pose_for_tip
from estimators.mechanism import load_mechanism
from simulated_hw.bench import SimulatedBench
from simulated_hw.motors import SimulatedMotors
from simulated_hw.schedule import make_schedule

RATE_HZ = 1000.0


@pytest.fixture(scope="module")
def mech():
    return load_mechanism("mm2_bench_ii_motors")


def bench(mech) -> SimulatedBench:
    return SimulatedBench(mech, make_schedule("none", mech.planar, 0.0), RATE_HZ, 0.0)


def goal_angles(mech, tip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = distribute(mech, pose_for_tip(mech, tip, np.eye(3)), np.eye(3), *mech.tension_range_n)
    theta, why = motor_angles(mech, d.lengths, d.tensions)
    assert theta is not None, why
    return theta, d.tensions


def test_the_motor_angles_of_a_goal_bring_the_moving_bench_there(mech):
    b = bench(mech)
    assert b.dynamics is not None and b.motors is not None  # a bench with motors moves
    goal = b.dynamics.tip + np.array([1e-3, -0.5e-3, 0.3e-3])
    theta, tensions = goal_angles(mech, goal)
    b.motors.enable()
    b.motors.command(theta)
    for _ in range(2000):
        b.measure()
    np.testing.assert_allclose(b.motors.angles, theta, atol=1e-12)
    np.testing.assert_allclose(b.dynamics.tip, goal, atol=1e-9)
    np.testing.assert_allclose(b.dynamics.tensions, tensions, atol=1e-6)
    # The springs read the tensions the distribution chose: the force is still sensed.
    _, _, stretch = b.measure()
    np.testing.assert_allclose(stretch * mech.k_spring, tensions, atol=1e-6)


def test_a_disabled_drive_holds_and_ignores_targets(mech):
    b = bench(mech)
    theta, _ = goal_angles(mech, b.dynamics.tip + np.array([1e-3, 0.0, 0.0]))
    b.motors.command(theta)  # not enabled: ignored
    for _ in range(50):
        b.measure()
    assert np.all(b.motors.angles == 0.0)
    b.motors.enable()
    b.motors.command(theta)
    for _ in range(5):
        b.measure()
    held = b.motors.angles.copy()
    assert np.any(held != 0.0)
    b.motors.disable()
    for _ in range(100):
        b.measure()
    np.testing.assert_array_equal(b.motors.angles, held)  # stopped at the next step, where it was


def test_the_drives_keep_to_their_speed_and_travel(mech):
    m = SimulatedMotors(mech.motors)
    m.enable()
    m.command(np.full(m.n, 59.0))
    dt, steps = 1e-3, 100
    for _ in range(steps):
        before = m.angles.copy()
        m.step(dt, np.zeros(m.n))
        assert np.all(np.abs(m.angles - before) <= m.speed_max * dt + 1e-12)
    np.testing.assert_allclose(m.angles, m.speed_max * dt * steps)  # at top speed all the way
    m.command(np.full(m.n, 1e3))  # beyond the travel: clipped to it
    for _ in range(2000):
        m.step(dt, np.zeros(m.n))
    np.testing.assert_allclose(m.angles, m.angle_max)


def test_a_motor_over_its_torque_is_driven_back(mech):
    m = SimulatedMotors(mech.motors)
    m.enable()
    tensions = np.full(m.n, 5.0)
    tensions[2] = 1.01 * m.torque_max[2] * m.gear[2] / m.radius[2]  # just over the limit
    m.command(np.full(m.n, -1.0))  # wind in
    for _ in range(10):
        m.step(1e-3, tensions)
    assert m.torque_limited[2] and not m.torque_limited[[0, 1, 3]].any()
    assert m.angles[2] > 0.0 and np.all(m.angles[[0, 1, 3]] < 0.0)  # paid out while the others wound in
    with pytest.raises(ValueError, match="give 8 finite angles"):
        m.command(np.zeros(3))


def test_the_springs_still_sense_a_load_once_the_motors_have_moved_a(mech):
    """Sensitive-actuated: told each motor's winding (its encoder), the exact model reads a load hung
    at the moved pose, and the tip's position, from the springs as in the sensing mode."""
    from estimators.estimator import Estimator

    b = bench(mech)
    _, _, tare = b.measure()
    est, paper = Estimator(mech), Estimator(mech, model="paper")
    goal = b.dynamics.tip + np.array([1e-3, 0.5e-3, -0.3e-3])
    load = np.array([0.3, -0.2, -1.0])
    d = distribute(mech, pose_for_tip(mech, goal, np.eye(3)), np.eye(3), *mech.tension_range_n, force=load)
    theta, _ = motor_angles(mech, d.lengths, d.tensions)
    b.motors.enable()
    b.motors.command(theta)
    b.set_load(load)
    for _ in range(3000):
        b.measure()
    _, _, stretch = b.measure()
    unaware = est.update(stretch - tare)  # as if the motors were at zero: a wrong force
    assert np.linalg.norm(unaware.force - load) > 0.1
    for e in (est, paper):
        e.set_winding(b.motors.winding())
    e = est.update(stretch - tare)
    assert e.valid, e.reason
    np.testing.assert_allclose(e.force, load, atol=1e-9)
    np.testing.assert_allclose(e.position, goal, atol=1e-12)
    np.testing.assert_allclose(e.lengths, d.lengths, atol=1e-12)
    # The paper's model is linear about the reference's pose: not stood behind once A has moved.
    p = paper.update(stretch - tare)
    assert not p.valid and "the motors have moved the cables" in p.reason


def test_a_target_given_over_a_period_is_followed_along_a_line(mech):
    """A CSP drive's interpolation between two SYNCs' targets (CiA 402's 0x60C2), in the bus's time:
    0.1 rad over 5 ms is 20 mrad a ms of it, on the line, and there at the end, however the bench's
    steps fall (here two of 1 ms at each ms of the clock, then one); a target given at once is a step."""
    now = [0.0]
    motors = SimulatedMotors(mech.motors, clock=lambda: now[0])
    motors.enable()
    motors.command(np.full(motors.n, 0.1), over_s=0.005)
    angles = []
    for k in range(7):
        now[0] = (k + 1) * 1e-3
        motors.step(1e-3, mech.preload)
        angles.append(motors.angles[0])
        if k == 1:
            motors.step(1e-3, mech.preload)  # a second step at the same time: the target has not moved on
            assert motors.angles[0] == angles[-1]
    np.testing.assert_allclose(angles[:5], [0.02, 0.04, 0.06, 0.08, 0.1], atol=1e-12)
    assert angles[5] == angles[6] == pytest.approx(0.1, abs=1e-12)
    motors.command(np.full(motors.n, 0.15))
    motors.step(1e-3, mech.preload)
    assert motors.angles[0] == pytest.approx(0.15, abs=1e-12)  # 50 rad/s: within its 60
