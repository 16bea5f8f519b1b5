"""Every packaged mechanism: no slack across the paper's loads, and the exact estimator recovers them."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import Estimator, load_mechanism, packaged_mechanisms
from simulated_hw import BenchPhysics
from simulated_hw.schedule import BENCH_I_LOADS_N, BENCH_II_LOADS_N

REDUCED = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
PLANAR_DIRECTIONS = [(0, -1), (1, 0), (-1, 0), (0.6, -0.8), (0, 1)]
CASES = {
    "mm2_bench_i": (BENCH_I_LOADS_N, [(0, -1)]),  # weights hung at P
    "mm2_reduced": (REDUCED, PLANAR_DIRECTIONS),
    "mm1_reduced": (REDUCED, PLANAR_DIRECTIONS),
    "mm3_planar": ((0.5, 1.0, 1.5, 2.0), [(1, 0), (-1, 0)]),  # its load direction, both ways
    "mm2_bench_ii": (BENCH_II_LOADS_N, [(0, 0, -1), (0.42, 0, -0.9), (0, -0.57, -0.82)]),
    # bench II with motors: the same geometry and springs, sensing with the motors at 0
    "mm2_bench_ii_motors": (BENCH_II_LOADS_N, [(0, 0, -1), (0.42, 0, -0.9), (0, -0.57, -0.82)]),
}


def test_every_packaged_file_has_a_case():
    assert set(packaged_mechanisms()) == set(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_no_slack_and_exact_recovery_across_the_papers_loads(name):
    mech = load_mechanism(name)
    physics, est = BenchPhysics(mech), Estimator(mech)
    loads, directions = CASES[name]
    for given in directions:
        d = np.array(given, float) / np.linalg.norm(given)
        for magnitude in loads:
            bal = physics.balance(magnitude * d)
            assert bal.tensions.min() > 1.0, f"{name}: a cable nearly slack under {magnitude} N along {d}"
            e = est.update(bal.spring_stretch - physics.unloaded.spring_stretch)
            assert e.valid, e.reason
            np.testing.assert_allclose(e.force[: len(d)], magnitude * d, atol=1e-9 * magnitude)
            np.testing.assert_allclose(e.displacement[: len(d)], (bal.tip - physics.unloaded.tip)[: len(d)], atol=1e-10)


def test_mm3_has_one_degree_of_freedom_and_senses_the_moment_about_o():
    mech = load_mechanism("mm3_planar")
    assert mech.dof == 1 and mech.load_direction.tolist() == [1.0, 0.0]
    physics, est = BenchPhysics(mech), Estimator(mech)
    bal = physics.balance(np.array([1.5, 0.0]))
    assert np.linalg.norm(bal.position) == 0.0  # the joint holds O
    e = est.update(bal.spring_stretch - physics.unloaded.spring_stretch)
    angle = 2 * np.arctan2(e.orientation[2], e.orientation[3])
    assert angle > 0.02  # a push along +x turns the hanging link counter-clockwise
    np.testing.assert_allclose(e.torque, 0.0)


def test_amplification_values_scale_only_the_papers_model():
    mech = load_mechanism("mm2_bench_i")
    assert (mech.vf, mech.vd) == (1.9, 0.25)
    physics = BenchPhysics(mech)
    elong = physics.balance(np.array([0.0, -6.46])).spring_stretch - physics.unloaded.spring_stretch
    paper, exact = Estimator(mech, "paper").update(elong), Estimator(mech, "exact").update(elong)
    Q0 = Estimator(mech).Q0
    raw = -(Q0 @ (mech.k_spring * elong))[:3]
    np.testing.assert_allclose(paper.force, 1.9 * raw, atol=1e-9)
    np.testing.assert_allclose(paper.displacement, 0.25 * exact.displacement, atol=1e-12)
    np.testing.assert_allclose(exact.force[:2], [0.0, -6.46], atol=1e-9)
