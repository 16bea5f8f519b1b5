"""Gravity from a robot arm's pose on zenoh: a real session on loopback publishes the arm, the
service in this process pairs each spring sample with it, and a pose stream that stops makes the
readings invalid once its newest pose is older than the stated limit, never silently the last."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh
from rosbags.typesys.stores.ros2_jazzy import (
    builtin_interfaces__msg__Time as Time,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Point as Point,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Pose as Pose,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__PoseStamped as PoseStamped,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Quaternion as Quaternion,
)
from rosbags.typesys.stores.ros2_jazzy import (
    std_msgs__msg__Header as Header,
)
from scipy.spatial.transform import Rotation

from daq_service.bench.controller import Conflict
from daq_service.gravity.sources import ArmPose, decode_pose, gravity_in_b
from daq_service.ros2.interfaces import serialize
from daq_service.service import Service
from daq_service.settings import load_settings
from daq_service.sinks.zenoh_sink import zenoh_config

from ..conftest import free_port, wait_until

pytestmark = pytest.mark.hil
KEY = "arm/psm1/measured_cp"
MAX_AGE_S = 0.2


def pose_stamped(q) -> bytes:
    x, y, z, w = (float(v) for v in q)
    header = Header(stamp=Time(sec=int(time.time()), nanosec=0), frame_id="world")
    return serialize(
        PoseStamped(
            header=header, pose=Pose(position=Point(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=x, y=y, z=z, w=w))
        )
    )


@pytest.fixture
def arm_service(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    settings = load_settings(
        None,
        data_dir=tmp_path,
        status_line=False,
        api={"enabled": False},
        zenoh={"listen": [ep]},
        driver={"type": "sim", "schedule": "none"},
        gravity={"source": "arm", "arm_key": KEY, "max_age_s": MAX_AGE_S},
    )
    service = Service(settings)
    service.start()
    arm = wait_until(lambda: (s := zenoh.open(zenoh_config([], [ep]))) and list(s.info.peers_zid()) and s, 20)
    try:
        yield service, arm
    finally:
        arm.close()
        service.stop(summary=False)


class Arm:
    """Publishes one orientation at about 200 Hz until stopped; remembers when it last put."""

    def __init__(self, session, payload: bytes) -> None:
        self.session, self.payload, self.puts = session, payload, 0

    def publish_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.session.put(KEY, self.payload)
            self.puts += 1
            time.sleep(0.005)


def test_readings_take_the_arms_pose_and_go_invalid_when_it_stops(arm_service):
    service, session = arm_service
    turned = Rotation.from_euler("xy", [90, 30], degrees=True)
    g = gravity_in_b(turned)
    service.sim_bench.set_gravity(g)  # the bench turns as the arm says (the test is the arm)
    arm = Arm(session, json.dumps({"orientation": turned.as_quat().tolist()}).encode())

    # Before any pose: invalid, saying why.
    reading = wait_until(lambda: service.pipeline.snapshot().reading, 20)
    assert not reading.valid and "no arm pose yet" in reading.reason

    arm.publish_for(1.0)
    source = service.pipeline.gravity
    assert isinstance(source, ArmPose) and source.received > 0
    readings = service.pipeline.collect(200, 5.0)
    arm.publish_for(0.5)
    last_arrival = source._poses[-1][0]
    fresh = [r for r in readings if r.valid]
    assert len(fresh) >= 190, {r.reason for r in readings}
    for r in fresh:
        np.testing.assert_allclose(r.gravity, g, atol=1e-9)
    force = np.mean([r.force for r in fresh], axis=0)
    assert np.linalg.norm(force) < 0.01  # A's weight along B's y and x, compensated (0.196 N uncompensated)

    # The arm stops: once its newest pose is older than the limit, no reading is valid.
    after = service.pipeline.collect(int(3 * MAX_AGE_S * 1000), 5.0)
    late = [r for r in after if r.sample.t_wall - last_arrival > MAX_AGE_S]
    assert len(late) > 100
    assert not any(r.valid for r in late)
    assert all("the arm's pose is" in r.reason and f"limit {MAX_AGE_S:g} s" in r.reason for r in late)
    assert service.pipeline.counters.unknown_gravity >= len(late)
    # ... and a tare is refused while the orientation is unknown.
    with pytest.raises(Conflict, match="orientation was unknown during the tare"):
        service.bench.take_tare(50)
    # A gravity set by hand is refused while the arm gives it.
    with pytest.raises(Conflict, match="comes from the arm's pose"):
        service.bench.set_gravity([0.0, 0.0, -9.8])


def test_a_ros2_pose_stamped_in_cdr_is_taken_and_garbage_counted(arm_service):
    service, session = arm_service
    turned = Rotation.from_euler("y", -90, degrees=True)
    service.sim_bench.set_gravity(gravity_in_b(turned))
    session.put(KEY, b"not a pose")
    arm = Arm(session, pose_stamped(turned.as_quat()))
    arm.publish_for(0.5)
    source = service.pipeline.gravity
    assert source.refused >= 1 and "neither JSON nor a CDR" in source.last_error
    readings = service.pipeline.collect(100, 5.0)
    arm.publish_for(0.2)
    valid = [r for r in readings if r.valid]
    assert len(valid) >= 90
    np.testing.assert_allclose(valid[-1].gravity, gravity_in_b(turned), atol=1e-9)
    assert service.bench.describe_gravity()["poses_received"] == source.received


def test_poses_are_decoded_from_every_form_a_console_sends():
    q = [0.0, 0.0, 0.0, 1.0]
    assert decode_pose(json.dumps({"orientation": q, "t": 12.5}).encode())[1] == 12.5
    got, stamp = decode_pose(json.dumps({"pose": {"orientation": dict(zip("xyzw", q, strict=True))}}).encode())
    assert got.tolist() == q and stamp is None
    got, _ = decode_pose(pose_stamped([0.5, 0.5, 0.5, 0.5]))
    assert got.tolist() == [0.5, 0.5, 0.5, 0.5]
    with pytest.raises(ValueError, match="no 'orientation'"):
        decode_pose(b'{"position": [0, 0, 0]}')


def test_interpolation_between_two_poses_is_at_the_samples_own_time():
    """Two poses 10 ms apart, 90 degrees apart: a sample between them takes gravity between them (the
    subscriber's handler is called directly: the arithmetic needs no session)."""

    class Session:
        def declare_subscriber(self, key, handler):
            self.handler = handler
            return self

        def undeclare(self):
            pass

    class Payload:
        def __init__(self, data):
            self.data = data

        def to_bytes(self):
            return self.data

    class Message:
        def __init__(self, q, t):
            self.payload = Payload(json.dumps({"orientation": list(q), "t": t}).encode())

    from drivers.base import Sample, Status

    session = Session()
    source = ArmPose(session, KEY, 0.05, clock="stamp")
    a, b = Rotation.identity(), Rotation.from_euler("x", 90, degrees=True)
    session.handler(Message(a.as_quat(), 100.0))
    session.handler(Message(b.as_quat(), 100.010))
    session.handler(Message(b.as_quat(), 100.005))  # out of order: refused
    assert source.refused == 1

    def at(t):
        return source.at(Sample(0, 0.0, t, 0.0, np.zeros(8), Status(0)))

    mid = at(100.005)
    assert not mid.reason
    expected = (gravity_in_b(a) + gravity_in_b(b)) / 2
    np.testing.assert_allclose(mid.gravity, expected / np.linalg.norm(expected) * 9.80665, atol=1e-12)
    np.testing.assert_allclose(at(100.030).gravity, gravity_in_b(b), atol=1e-12)  # newest, within 50 ms
    assert "0.051 s old (limit 0.05 s" in at(100.061).reason


def test_the_mount_and_the_arms_base_turn_gravity_as_scipy_does():
    """Gravity in B = (W R M)^-1 g_world, worked out in plain floats on zenoh's thread, against SciPy."""

    class Session:
        def declare_subscriber(self, key, handler):
            return self

    world = Rotation.from_euler("zyx", [20, -35, 10], degrees=True)
    mount = Rotation.from_euler("xyz", [90, 15, -40], degrees=True)
    source = ArmPose(Session(), KEY, 0.1, mount, world)
    for arm in Rotation.random(20, random_state=3):
        np.testing.assert_allclose(source._gravity_for(arm.as_quat()), gravity_in_b(world * arm * mount), atol=1e-12)
    with pytest.raises(ValueError, match="its norm is 2"):
        source._gravity_for([0.0, 0.0, 0.0, 2.0])


def test_a_recording_keeps_which_readings_had_no_known_orientation(tmp_path):
    """Live, readings before the first pose and after the arm stopped are invalid; replayed, the same
    readings are invalid for the same want (each raw sample records that its gravity was unknown).
    A tilt said by hand before (gravity.json) is not used while the arm gives gravity, and said so."""
    from daq_service.recording.replay import replayer
    from daq_service.sinks.base import InlineRunner

    device_dir = tmp_path / "data" / "bench" / "mm2_bench_ii"
    device_dir.mkdir(parents=True)
    (device_dir / "gravity.json").write_text('{"gravity": [0.0, -9.80665, 0.0], "rotation": null, "set_at": ""}')
    ep = f"tcp/127.0.0.1:{free_port()}"
    settings = load_settings(
        None,
        data_dir=tmp_path / "data",
        status_line=False,
        api={"enabled": False},
        zenoh={"listen": [ep]},
        driver={"type": "sim", "schedule": "none"},
        gravity={"source": "arm", "arm_key": KEY, "max_age_s": MAX_AGE_S},
        record={"path": tmp_path / "arm.mcap"},
    )
    service = Service(settings)
    assert any("gravity.json not used" in w for w in service.bench.warnings), service.bench.warnings
    assert np.allclose(service.sim_bench.gravity, [0, 0, -9.80665])  # the bench was not turned by it

    class Keep:
        name = "keep"

        def __init__(self):
            self.valid = {}

        def handle(self, r):
            self.valid[r.seq] = r.valid

        def close(self):
            pass

    keep = Keep()
    service.pipeline.sinks.insert(0, InlineRunner(keep))
    service.start()
    session = wait_until(lambda: (s := zenoh.open(zenoh_config([], [ep]))) and list(s.info.peers_zid()) and s, 20)
    try:
        service.pipeline.collect(200, 5.0)  # no pose yet
        arm = Arm(session, json.dumps({"orientation": [0.0, 0.0, 0.0, 1.0]}).encode())
        arm.publish_for(0.6)
        service.pipeline.collect(int(2 * MAX_AGE_S * 1000), 5.0)  # the arm stopped
        arm.publish_for(0.4)
    finally:
        session.close()
        service.stop(summary=False)
    live = keep.valid
    assert sum(live.values()) > 300 and len(live) - sum(live.values()) > 300
    replayed = {r.seq: (r.valid, r.reason) for r in replayer(tmp_path / "arm.mcap").readings()}
    common = set(live) & set(replayed)
    assert len(common) >= 0.99 * len(live)
    differ = [s for s in common if live[s] != replayed[s][0]]
    assert not differ, differ[:5]
    assert any("unknown when this was recorded" in reason for valid, reason in replayed.values() if not valid)
