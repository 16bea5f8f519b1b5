"""Gravity in every pose: the estimator against the simulator's statics (written apart from it).

A base turned with an arm puts A's weight along another direction of B. The exact model carries the
change between the unloaded balances at the tare's gravity and the present one; the paper's model
(eq. 5) has no gravity term, and says so once the base has turned.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimators.estimator import Estimator
from estimators.mechanism import load_mechanism
from simulated_hw.physics import BenchPhysics

G = 9.80665


def gravity_in_b(rotation: Rotation) -> np.ndarray:
    """World gravity (-z) seen in B, B turned by ``rotation`` in the world."""
    return rotation.inv().apply([0.0, 0.0, -G])


POSES = {
    "upright": Rotation.identity(),
    "+90 x": Rotation.from_euler("x", 90, degrees=True),
    "-90 x": Rotation.from_euler("x", -90, degrees=True),
    "+90 y": Rotation.from_euler("y", 90, degrees=True),
    "-90 y": Rotation.from_euler("y", -90, degrees=True),
    "upside down": Rotation.from_euler("x", 180, degrees=True),
}


def bench(mech, gravity, load=(0.0, 0.0, 0.0)):
    """The true spring stretch (m) of the bench turned so that gravity in B is ``gravity``."""
    turned = dataclasses.replace(mech, gravity=np.asarray(gravity, float)[: mech.dim])
    return BenchPhysics(turned).balance(np.asarray(load, float)).spring_stretch


@pytest.fixture(scope="module")
def mech():
    return load_mechanism("mm2_bench_ii")


@pytest.mark.parametrize("pose", list(POSES))
def test_an_unloaded_instrument_reads_zero_in_every_pose_after_an_upright_tare(mech, pose):
    est = Estimator(mech, "exact")
    tare = bench(mech, gravity_in_b(POSES["upright"]))
    g = gravity_in_b(POSES[pose])
    est.set_gravity(g)
    e = est.update(bench(mech, g) - tare)
    assert e.valid, e.reason
    np.testing.assert_allclose(e.force, 0.0, atol=1e-9)
    np.testing.assert_allclose(e.torque, 0.0, atol=1e-12)


def test_without_the_present_gravity_the_weight_reads_as_a_force(mech):
    """The failure the feature is for: the file's gravity kept while the base is on its side."""
    est = Estimator(mech, "exact")
    tare = bench(mech, gravity_in_b(POSES["upright"]))
    e = est.update(bench(mech, gravity_in_b(POSES["+90 x"])) - tare)
    weight = mech.mass_kg * G
    # Upright, the weight was -z; on its side it pulls along -y of B: the change reads as +z, -y.
    np.testing.assert_allclose(e.force, [0.0, -weight, weight], atol=1e-3 * weight)


@pytest.mark.parametrize(("tared", "now"), [("+90 x", "-90 y"), ("upside down", "+90 y"), ("-90 x", "upright")])
def test_a_tare_taken_at_one_pose_holds_at_another(mech, tared, now):
    est = Estimator(mech, "exact")
    g0, g1 = gravity_in_b(POSES[tared]), gravity_in_b(POSES[now])
    est.use(est.reference(g0))
    offsets = bench(mech, g0)
    est.set_gravity(g1)
    e = est.update(bench(mech, g1) - offsets)
    assert e.valid, e.reason
    np.testing.assert_allclose(e.force, 0.0, atol=1e-9)
    load = np.array([0.8, -1.2, 2.5])
    e = est.update(bench(mech, g1, load) - offsets)
    np.testing.assert_allclose(e.force, load, atol=1e-9)


def test_a_known_load_at_a_tilted_pose_reads_true(mech):
    est = Estimator(mech, "exact")
    tare = bench(mech, gravity_in_b(POSES["upright"]))
    g = gravity_in_b(Rotation.from_euler("xy", [35, -50], degrees=True))
    est.set_gravity(g)
    load = np.array([0.0, 0.0, -5.27])
    e = est.update(bench(mech, g, load) - tare)
    np.testing.assert_allclose(e.force, load, rtol=1e-9, atol=1e-9)


def test_the_papers_model_cannot_stand_behind_a_reading_once_the_base_has_turned(mech):
    """Eq. 5 is linear about the tare pose with A's weight held where it was: turned, the weight's
    change reads as a load, so the reading says why it is invalid; a tare at the new pose mends it."""
    paper = Estimator(mech, "paper")
    tare = bench(mech, gravity_in_b(POSES["upright"]))
    g = gravity_in_b(POSES["+90 y"])
    paper.set_gravity(g)
    e = paper.update(bench(mech, g) - tare)
    assert not e.valid
    assert "turned 90.0 deg since the tare" in e.reason
    assert np.linalg.norm(e.force) > 0.5 * mech.mass_kg * G  # what it would have passed off as a load
    batch = paper.estimate_batch((bench(mech, g) - tare)[None, :])
    assert batch.reason == [e.reason]
    paper.use(paper.reference(g))
    e = paper.update(bench(mech, g) - bench(mech, g))
    assert e.valid, e.reason
    np.testing.assert_allclose(e.force, 0.0, atol=1e-12)


def test_the_same_gravity_changes_nothing(mech):
    """The file's gravity given again, or given back after another, is the estimator of before, to
    the last bit; the other gravity in between changes the force."""
    a, b = Estimator(mech, "exact"), Estimator(mech, "exact")
    stretch = bench(mech, mech.gravity, (0.3, -0.2, 1.5)) - bench(mech, mech.gravity)
    b.set_gravity(np.asarray(mech.gravity, float))
    before = a.update(stretch).force
    assert np.array_equal(before, b.update(stretch).force)
    b.set_gravity(gravity_in_b(POSES["+90 y"]))
    assert not np.allclose(b.update(stretch).force, before, atol=1e-3)
    b.set_gravity(np.asarray(mech.gravity, float))
    b.reset()
    assert np.array_equal(b.update(stretch).force, Estimator(mech, "exact").update(stretch).force)


def test_gravity_with_the_wrong_number_of_components_is_refused(mech):
    est = Estimator(mech, "exact")
    with pytest.raises(ValueError, match="gravity has 4 components"):
        est.reference(np.zeros(4))
