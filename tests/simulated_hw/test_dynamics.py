from __future__ import annotations

import numpy as np
import pytest

from estimators import load_mechanism
from simulated_hw import BenchPhysics
from simulated_hw.dynamics import Dynamics, motor_joint_mechanism, motor_pulley_radius, per_cable


def test_motor_joint_conversion_gives_bench_i_its_spring():
    """k = 2 pi k_eq R^2 / 360: bench I's 0.1416 N mm/deg at R = 3.4577 mm is the 0.6786 N/mm spring."""
    mech = load_mechanism("mm2_bench_i")
    assert per_cable(0.1416, motor_pulley_radius(mech)) == pytest.approx(678.6, rel=1e-3)
    assert motor_joint_mechanism(mech, 0.1416).k_spring[0] == pytest.approx(678.6, rel=1e-3)


@pytest.mark.parametrize("name,load", [("mm2_reduced", [0.3, -1.0]), ("mm3_planar", [1.0, 0.0])])
def test_dynamics_settle_on_the_static_balance(name, load):
    base = load_mechanism(name)
    mech = base if name == "mm3_planar" else motor_joint_mechanism(base, 3.3)
    dyn = Dynamics(mech, damping=20.0)
    for _ in range(3000):
        stretch, tip = dyn.step(1e-3, np.array(load))
    bal = BenchPhysics(mech).balance(np.array(load))
    np.testing.assert_allclose(tip, bal.tip, atol=1e-8)
    np.testing.assert_allclose(stretch, bal.spring_stretch, atol=1e-8)
    assert np.linalg.norm(dyn.state.v) < 1e-6


def test_light_damping_overshoots_and_heavy_damping_does_not():
    mech = motor_joint_mechanism(load_mechanism("mm2_reduced"), 3.3)
    tips = {}
    for c in (0.5, 2000.0):  # N s/m per cable
        dyn = Dynamics(mech, damping=c)
        y0 = dyn.physics.unloaded.tip[1]
        tips[c] = np.array([dyn.step(2e-4, np.array([0.0, -1.0]))[1][1] - y0 for _ in range(2500)])
    final = BenchPhysics(mech).balance(np.array([0.0, -1.0])).tip[1] - dyn.physics.unloaded.tip[1]
    assert tips[0.5].min() < 1.1 * final  # overshoots past the balance (final < 0)
    assert tips[2000.0].min() >= final * (1 + 1e-6)  # overdamped: creeps up to it, never past


def test_mm1_turns_away_from_its_balance_and_mm2_does_not():
    """Section 2.4 in the dynamics: soft joints, a micro-radian of misalignment, no load."""
    for name, expect_runaway in (("mm1_reduced", True), ("mm2_reduced", False)):
        dyn = Dynamics(motor_joint_mechanism(load_mechanism(name), 0.0033), damping=500.0)
        dyn.state.x[-1] += 1e-6
        angles = []
        for _ in range(120):
            dyn.step(0.01, np.zeros(2))
            angles.append(abs(dyn.state.x[-1]))
        grew = bool(angles[-1] > 100 * angles[0])
        assert grew is expect_runaway, (name, angles[0], angles[-1])
        if not expect_runaway:
            assert angles[-1] < angles[0]


def test_a_ramped_load_is_followed_by_the_bench_in_motion_and_the_estimate():
    from estimators import Estimator
    from simulated_hw.bench import SimulatedBench
    from simulated_hw.schedule import LoadSchedule, LoadStep

    mech = load_mechanism("mm2_bench_i")
    sched = LoadSchedule([LoadStep(0.0, np.zeros(3)), LoadStep(0.1, np.array([0.0, -6.46, 0.0]))], 100.0, ramp_s=1.0)
    assert sched.force_at(0.6)[1] == pytest.approx(-3.23)
    bench = SimulatedBench(mech, sched, rate_hz=1000.0, noise_m=0.0, damping_n_s_per_m=2.0)
    est = Estimator(mech)
    tare = BenchPhysics(mech).unloaded.spring_stretch
    for k in range(1, 1601):
        frame = bench.tick()
        if k in (600, 1100, 1600):
            stretch = frame.counts * bench.scale.scale
            f = est.update(stretch - tare).force[1]
            expected = sched.force_at((k - 1) / 1000.0)[1]
            assert f == pytest.approx(expected, abs=0.02), k  # quasi-static: the ramp is slow
