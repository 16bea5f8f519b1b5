"""The simulated bench turned by an orientation schedule, as an instrument on a moving robot arm.

World gravity is -z; B turned by R in the world feels R^-1 (0, 0, -g). The answers here are written
out by hand: +90 degrees about x puts B's y axis up (gravity -y in B), +90 about y puts B's x axis
down (gravity +x in B); each balance is solved again by a BenchPhysics built apart under that gravity.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimators import load_mechanism
from simulated_hw.bench import SimulatedBench
from simulated_hw.physics import BenchPhysics
from simulated_hw.schedule import (
    OrientationSchedule,
    make_orientations,
    make_schedule,
    parse_orientations,
)

G = 9.80665
S45 = np.sqrt(0.5)
# The "tilt" preset, step by step: gravity in B (spatial) and B's quaternion [x, y, z, w] in the world.
TILT_GRAVITY = np.array([[0.0, 0.0, -G], [0.0, -G, 0.0], [0.0, G, 0.0], [G, 0.0, 0.0], [-G, 0.0, 0.0]])
TILT_QUAT = np.array([[0, 0, 0, 1], [S45, 0, 0, S45], [-S45, 0, 0, S45], [0, S45, 0, S45], [0, -S45, 0, S45]])
HOLD_S = 3.0  # the preset's default hold: 5 poses, a 15 s period
LOAD_HOLD_S = 2.0  # bench II's load schedule: the tare and 7 loads, a 16 s period
SPATIAL = load_mechanism("mm2_bench_ii")
PLANAR = load_mechanism("mm2_bench_i")


# --- the parser -------------------------------------------------------------------------------


def test_a_spec_is_the_poses_listed_in_order():
    x90, xm90, y90, ym90 = parse_orientations("x:90,x:-90,y:90,y:-90")
    np.testing.assert_allclose(x90.apply([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-15)  # y up
    np.testing.assert_allclose(xm90.apply([0.0, 1.0, 0.0]), [0.0, 0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(y90.apply([1.0, 0.0, 0.0]), [0.0, 0.0, -1.0], atol=1e-15)  # x down
    np.testing.assert_allclose(ym90.apply([1.0, 0.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-15)


def test_a_spec_takes_0_for_upright_and_any_angle_about_any_axis():
    upright, y45, z30 = parse_orientations(" 0 , y:-45, Z: 30.0")
    np.testing.assert_allclose(upright.as_matrix(), np.eye(3), atol=0)
    # About y by -45 degrees: x goes to (cos 45, 0, sin 45).
    np.testing.assert_allclose(y45.apply([1.0, 0.0, 0.0]), [S45, 0.0, S45], atol=1e-15)
    np.testing.assert_allclose(z30.apply([1.0, 0.0, 0.0]), [np.sqrt(3) / 2, 0.5, 0.0], atol=1e-15)
    assert len(parse_orientations("0")) == 1


FORM = "an axis and degrees (x:90, y:-45, z:30), or 0 for upright"


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("", f"no orientations in '': expected {FORM}, comma-separated"),
        ("  ", f"no orientations in '  ': expected {FORM}, comma-separated"),
        ("x:90,,y:0", f"an empty orientation in 'x:90,,y:0': expected {FORM}, comma-separated"),
        ("x:90,", f"an empty orientation in 'x:90,': expected {FORM}, comma-separated"),
        ("0,90", f"orientation '90': expected {FORM}"),
        ("x90", f"orientation 'x90': expected {FORM}"),
        ("w:90", f"orientation 'w:90': expected {FORM}"),
        ("xy:90", f"orientation 'xy:90': expected {FORM}"),
        ("upright", f"orientation 'upright': expected {FORM}"),
        ("x:ninety", f"orientation 'x:ninety': 'ninety' is not a finite number of degrees; expected {FORM}"),
        ("y:", f"orientation 'y:': '' is not a finite number of degrees; expected {FORM}"),
        ("z:90:5", f"orientation 'z:90:5': '90:5' is not a finite number of degrees; expected {FORM}"),
        ("x:inf", f"orientation 'x:inf': 'inf' is not a finite number of degrees; expected {FORM}"),
        ("0,x:nan", f"orientation 'x:nan': 'nan' is not a finite number of degrees; expected {FORM}"),
    ],
)
def test_a_bad_spec_is_refused_in_one_line_naming_the_token(spec, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        parse_orientations(spec)


# --- the schedule -----------------------------------------------------------------------------


def test_the_tilt_preset_holds_five_poses_then_repeats():
    tilt = make_orientations("tilt")
    assert tilt is not None
    assert [s.start_s for s in tilt.steps] == [0.0, 3.0, 6.0, 9.0, 12.0]
    assert tilt.period_s == 15.0
    for k in range(5):
        for t in (HOLD_S * k, HOLD_S * k + 1.5, HOLD_S * k + 2.999, HOLD_S * k + 15.0, HOLD_S * k + 151.5):
            assert tilt.index_at(t) == k, t
            np.testing.assert_allclose(tilt.gravity_at(t), TILT_GRAVITY[k], atol=1e-14)
            np.testing.assert_allclose(tilt.rotation_at(t).as_quat(), TILT_QUAT[k], atol=1e-15)
    assert make_orientations("tilt", hold_s=0.5).period_s == 2.5
    assert make_orientations("none") is None
    with pytest.raises(ValueError, match=r"^unknown orientations 'roll'; known: none, tilt$"):
        make_orientations("roll")


def test_a_planar_mechanism_feels_gravity_in_its_plane_only():
    tilt = make_orientations("tilt")
    assert tilt is not None
    for k in range(5):
        in_plane = TILT_GRAVITY[k] * [1.0, 1.0, 0.0]
        np.testing.assert_allclose(tilt.gravity_at(HOLD_S * k + 1.0, planar=True), in_plane, atol=1e-14)
        assert tilt.gravity_at(HOLD_S * k + 1.0, planar=True)[2] == 0.0
    # Tilted about x by 30 degrees: in the plane g sin 30 along -y, the guide takes g cos 30.
    tilted = OrientationSchedule([(0.0, Rotation.from_euler("x", 30, degrees=True))], 1.0)
    np.testing.assert_allclose(tilted.gravity_at(0.2), [0.0, -G / 2, -G * np.sqrt(3) / 2], atol=1e-14)
    np.testing.assert_allclose(tilted.gravity_at(0.2, planar=True), [0.0, -G / 2, 0.0], atol=1e-14)


def test_a_schedule_that_does_not_start_at_0_or_overruns_its_period_is_refused():
    r = Rotation.identity()
    with pytest.raises(ValueError, match="starts with a step at 0 s"):
        OrientationSchedule([(1.0, r)], 5.0)
    with pytest.raises(ValueError, match="starts with a step at 0 s"):
        OrientationSchedule([], 5.0)
    with pytest.raises(ValueError, match="in increasing order"):
        OrientationSchedule([(0.0, r), (2.0, r), (2.0, r)], 5.0)
    with pytest.raises(ValueError, match="ends after its last step starts"):
        OrientationSchedule([(0.0, r), (5.0, r)], 5.0)
    with pytest.raises(ValueError, match="held a positive time"):
        OrientationSchedule.held([r], 0.0)


# --- the bench --------------------------------------------------------------------------------


def test_the_turning_bench_stretches_its_springs_as_a_bench_built_under_each_gravity():
    """The 240 s in which 15 s of poses and 16 s of loads come round together, at 2 Hz: every pose
    meets every load, each tick against BenchPhysics built apart under the gravity written above."""
    loads = make_schedule("bench_ii", planar=False)
    bench = SimulatedBench(SPATIAL, loads, rate_hz=2.0, noise_m=0.0, orientations=make_orientations("tilt"))
    apart = [BenchPhysics(dataclasses.replace(SPATIAL, gravity=g)) for g in TILT_GRAVITY]
    expected: dict[tuple[int, int], np.ndarray] = {}
    for n in range(2 * 240):
        now_g = bench.gravity
        seq, t, stretch = bench.measure()
        assert (seq, t) == (n, n / 2.0)  # the device clock: t = seq / rate_hz
        k, i = int(t % 15.0 // HOLD_S), int(t % 16.0 // LOAD_HOLD_S)
        if (k, i) not in expected:
            expected[k, i] = apart[k].balance(loads.steps[i].force).spring_stretch
        np.testing.assert_allclose(stretch, expected[k, i], rtol=0, atol=1e-12, err_msg=f"t = {t} s")
        np.testing.assert_allclose(now_g, TILT_GRAVITY[k], atol=1e-14)
        np.testing.assert_allclose(bench.gravity_at(t), TILT_GRAVITY[k], atol=1e-14)
        np.testing.assert_allclose(bench.rotation_at(t), TILT_QUAT[k], atol=1e-15)
    assert len(expected) == 40  # 5 poses, the tare and 7 loads
    # A millisecond either side of each turn (the load steps are at even seconds, the turns at 3 k).
    for k in range(1, 6):
        for t, pose in ((HOLD_S * k - 1e-3, k - 1), (HOLD_S * k + 1e-3, k % 5)):
            i = int(t % 16.0 // LOAD_HOLD_S)
            want = apart[pose].balance(loads.steps[i].force).spring_stretch
            np.testing.assert_allclose(bench.balance_at(t).spring_stretch, want, atol=1e-12, err_msg=f"t = {t} s")
            np.testing.assert_allclose(bench.gravity_at(t), TILT_GRAVITY[pose], atol=1e-14)
            np.testing.assert_allclose(bench.rotation_at(t), TILT_QUAT[pose], atol=1e-15)
    # Upright is the file's own gravity: the bench as the file has it.
    np.testing.assert_allclose(
        bench.balance_at(0.5).spring_stretch, BenchPhysics(SPATIAL).unloaded.spring_stretch, atol=1e-12
    )
    # Gravity does move the springs: turned on its side, the tare is not the upright one.
    assert np.max(np.abs(bench.balance_at(3.5).spring_stretch - bench.balance_at(0.5).spring_stretch)) > 1e-5


def test_a_load_set_by_hand_is_balanced_in_every_pose():
    bench = SimulatedBench(
        SPATIAL, make_schedule("none", False), rate_hz=10.0, noise_m=0.0, orientations=make_orientations("tilt")
    )
    load = np.array([0.5, -0.3, -4.0])
    bench.set_load(load)
    for k, g in enumerate(TILT_GRAVITY):
        want = BenchPhysics(dataclasses.replace(SPATIAL, gravity=g)).balance(load).spring_stretch
        np.testing.assert_allclose(bench.balance_at(HOLD_S * k + 1.0).spring_stretch, want, atol=1e-12)
    bench.set_load(None)
    np.testing.assert_allclose(
        bench.balance_at(4.0).spring_stretch,
        BenchPhysics(dataclasses.replace(SPATIAL, gravity=TILT_GRAVITY[1])).unloaded.spring_stretch,
        atol=1e-12,
    )


def test_a_planar_bench_drops_z_and_on_its_side_is_the_file_bench():
    bench = SimulatedBench(
        PLANAR, make_schedule("none", True), rate_hz=10.0, noise_m=0.0, orientations=make_orientations("tilt")
    )
    for k in range(5):
        g = bench.gravity_at(HOLD_S * k + 1.0)
        np.testing.assert_allclose(g, TILT_GRAVITY[k] * [1.0, 1.0, 0.0], atol=1e-14)
        assert g[2] == 0.0
    # The file stands the plane up, gravity -y: that is +90 degrees about x.
    np.testing.assert_allclose(PLANAR.gravity, [0.0, -G])
    np.testing.assert_allclose(
        bench.balance_at(4.0).spring_stretch, BenchPhysics(PLANAR).unloaded.spring_stretch, atol=1e-12
    )
    # Upright, the plane lies flat: no weight in it at all.
    flat = BenchPhysics(dataclasses.replace(PLANAR, gravity=np.zeros(2))).unloaded.spring_stretch
    np.testing.assert_allclose(bench.balance_at(1.0).spring_stretch, flat, atol=1e-12)


def test_a_bench_without_a_schedule_keeps_the_file_gravity_until_turned():
    bench = SimulatedBench(SPATIAL, make_schedule("none", False), rate_hz=10.0, noise_m=0.0)
    assert bench.rotation_at(0.0) is None
    np.testing.assert_allclose(bench.gravity_at(123.4), [0.0, 0.0, -G])
    bench.set_rotation(Rotation.from_euler("x", -90, degrees=True))  # B's y axis down: gravity +y
    np.testing.assert_allclose(bench.gravity, [0.0, G, 0.0], atol=1e-14)
    np.testing.assert_allclose(bench.rotation_at(5.0), [-S45, 0.0, 0.0, S45], atol=1e-15)
    want = BenchPhysics(dataclasses.replace(SPATIAL, gravity=np.array([0.0, G, 0.0]))).unloaded.spring_stretch
    np.testing.assert_allclose(bench.measure()[2], want, atol=1e-12)
    bench.set_rotation([0.0, S45, 0.0, S45])  # +90 about y, as a quaternion: gravity +x
    np.testing.assert_allclose(bench.gravity, [G, 0.0, 0.0], atol=1e-14)
    bench.set_gravity(np.array([0.0, 0.0, -9.0]))  # gravity alone: the rotation is not known
    assert bench.rotation_at(0.0) is None
    np.testing.assert_allclose(bench.gravity_at(0.0), [0.0, 0.0, -9.0])
    bench.set_rotation(None)
    assert bench.rotation_at(0.0) is None
    np.testing.assert_allclose(bench.gravity, [0.0, 0.0, -G])
    with pytest.raises(ValueError, match=re.escape("a rotation [0.0, 0.0, 0.0]: give a scipy Rotation or 4")):
        bench.set_rotation([0.0, 0.0, 0.0])
    planar = SimulatedBench(PLANAR, make_schedule("none", True), rate_hz=10.0, noise_m=0.0)
    np.testing.assert_allclose(planar.gravity, [0.0, -G, 0.0])  # the file's, as 3 numbers
    planar.set_rotation(Rotation.from_euler("y", 90, degrees=True))
    np.testing.assert_allclose(planar.gravity, [G, 0.0, 0.0], atol=1e-14)


def test_a_bench_on_its_schedule_is_not_turned_by_hand():
    bench = SimulatedBench(
        SPATIAL, make_schedule("none", False), rate_hz=10.0, noise_m=0.0, orientations=make_orientations("tilt")
    )
    message = r"^the simulated bench follows its orientation schedule: [^\n]*$"
    with pytest.raises(ValueError, match=message):
        bench.set_gravity(np.array([0.0, G, 0.0]))
    with pytest.raises(ValueError, match=message):
        bench.set_gravity(None)
    with pytest.raises(ValueError, match=message):
        bench.set_rotation(Rotation.identity())
    np.testing.assert_allclose(bench.gravity_at(4.0), TILT_GRAVITY[1], atol=1e-14)  # still on it


def test_a_bench_with_dynamics_takes_no_schedule():
    with pytest.raises(ValueError, match=r"^the simulated bench with dynamics cannot be turned yet: [^\n]*$"):
        SimulatedBench(
            PLANAR, make_schedule("none", True), damping_n_s_per_m=5.0, orientations=make_orientations("tilt")
        )
