"""CRTK commands as ROS 2 topics on rmw_zenoh: a console that publishes as rmw_zenoh_cpp does (the
data key with the type's RIHS01 hash, CDR from rosbags' own typestore, the 33-byte attachment)
enables, homes and moves the simulated bench II with motors; bad messages are refused with the
reason on the events key; the node's subscriptions are in its liveliness tokens (ros2 topic list)."""

from __future__ import annotations

import json
import struct
import threading
import time

import httpx
import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ..conftest import free_port, wait_until, zenoh_session_to
from ..ros2.test_rmw_zenoh_hil import dds
from .test_crtk_hil import _get

pytestmark = pytest.mark.hil
DOMAIN, DEVICE = 9, "rosarm"
STORE = get_typestore(Stores.ROS2_JAZZY)
STORE.register(get_types_from_msg("std_msgs/Header header\nstring string", "crtk_msgs/msg/StringStamped"))
STORE.register(
    get_types_from_msg(
        "std_msgs/Header header\nstring state\nbool is_homed\nbool is_busy", "crtk_msgs/msg/OperatingState"
    )
)
Header, Time = STORE.types["std_msgs/msg/Header"], STORE.types["builtin_interfaces/msg/Time"]
GID = bytes(range(16))  # this console's publisher


class RosConsole:
    def __init__(self, session) -> None:
        self.session, self.seq, self.events, self.states = session, 0, [], []
        self.lock = threading.Lock()
        session.declare_subscriber(f"miri/{DEVICE}/events", self._on)
        name = "crtk_msgs/msg/OperatingState"
        key = f"{DOMAIN}/miri/{DEVICE}/operating_state/{dds(name)}/{STORE.hash_rihs01(name)}"
        session.declare_subscriber(key, self._on_state)

    def _on_state(self, sample) -> None:
        m = STORE.deserialize_cdr(sample.payload.to_bytes(), "crtk_msgs/msg/OperatingState")
        with self.lock:
            self.states.append((m.state, m.is_homed, m.is_busy))

    def _on(self, sample) -> None:
        with self.lock:
            self.events.append(json.loads(sample.payload.to_bytes()))

    def publish(self, topic: str, type_name: str, cdr: bytes) -> int:
        """On rmw_zenoh's data key, with its attachment; the number of events heard before."""
        with self.lock:
            n = len(self.events)
        self.seq += 1
        key = f"{DOMAIN}/miri/{DEVICE}/{topic}/{dds(type_name)}/{STORE.hash_rihs01(type_name)}"
        self.session.put(key, cdr, attachment=struct.pack("<qqB16s", self.seq, time.time_ns(), 16, GID))
        return n

    def send(self, topic: str, msg) -> int:
        return self.publish(topic, msg.__msgtype__, bytes(STORE.serialize_cdr(msg, msg.__msgtype__)))

    def wait(self, kind: str, after: int) -> dict:
        def found():
            with self.lock:
                return next((e for e in self.events[after:] if e.get("event") == kind), None)

        return wait_until(found, 30)


def header(frame: str = "B"):
    now = time.time_ns()
    return Header(stamp=Time(sec=now // 10**9, nanosec=now % 10**9), frame_id=frame)


def command(text: str):
    return STORE.types["crtk_msgs/msg/StringStamped"](header=header(), string=text)


def pose(p, frame: str = "B"):
    T = STORE.types
    return T["geometry_msgs/msg/PoseStamped"](
        header=header(frame),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
    )


def test_a_ros2_console_enables_homes_and_moves_p_and_bad_messages_are_refused(procs, tmp_path):
    port, api = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    svc = procs.start(
        "run", "--sim", "--mechanism", "mm2_bench_ii_motors", "--accept-commands", "--ros2", "--ros-domain-id",
        str(DOMAIN), "--schedule", "none", "--zenoh-listen", ep, "--api-port", str(api), "--device-id", DEVICE,
        "--quiet", "--data-dir", str(tmp_path),
    )  # fmt: skip
    session = zenoh_session_to(ep, svc)
    try:
        console = RosConsole(session)

        def tokens():
            return [str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=5.0)]

        subscriptions = wait_until(lambda: [t for t in tokens() if "/MS/" in t] or None, 30)
        for topic in ("state_command", "move_cp", "servo_cp", "move_jp", "servo_jp"):
            assert any(f"%miri%{DEVICE}%{topic}/" in t for t in subscriptions), (topic, subscriptions)
        wait_until(lambda: _get(f"http://127.0.0.1:{api}/api/v1/actuation"), 30)

        n = console.send("state_command", command("enable"))
        assert console.wait("state", n)["state"] == "ENABLED"
        n = console.send("state_command", command("home"))
        console.wait("homed", n)
        # ROS 2's operating_state says it too: homed and idle (busy during the move below).
        wait_until(lambda: console.states and console.states[-1] == ("ENABLED", True, False), 10)
        start = np.array(httpx.get(f"http://127.0.0.1:{api}/api/v1/sim/truth", timeout=5).json()["tip"])
        goal = start + np.array([1e-3, 0.0, 0.0])
        n = console.send("move_cp", pose(goal))
        assert console.wait("reached", n)["command"] == "move_cp"
        assert ("ENABLED", True, True) in console.states  # busy while it moved (0.4 s)
        tip = np.array(httpx.get(f"http://127.0.0.1:{api}/api/v1/sim/truth", timeout=5).json()["tip"])
        assert np.linalg.norm(tip - goal) < 10e-6, (tip, goal)

        n = console.send("move_cp", pose(goal, frame="world"))  # a pose in another frame
        refused = console.wait("refused", n)
        assert "frame 'world'" in refused["reason"] and refused["source"] == f"ros2 publisher {GID.hex()}", refused
        n = console.publish("move_jp", "sensor_msgs/msg/JointState", b"\x00\x01\x00\x00garbage")
        assert "not a CDR sensor_msgs/msg/JointState" in console.wait("refused", n)["reason"]
        # Joints by name, in another order than the cables': put in cable order.
        cables = httpx.get(f"http://127.0.0.1:{api}/api/v1/mechanism", timeout=5).json()["cables"]
        angles = {c: 0.01 * (i + 1) for i, c in enumerate(cables)}
        T = STORE.types
        names = list(reversed(cables))
        joints = T["sensor_msgs/msg/JointState"](
            header=header(), name=names, position=np.array([angles[c] for c in names]),
            velocity=np.array([], float), effort=np.array([], float),
        )  # fmt: skip
        n = console.send("move_jp", joints)
        assert console.wait("reached", n)["command"] == "move_jp"
        targets = httpx.get(f"http://127.0.0.1:{api}/api/v1/actuation", timeout=5).json()["setpoint_js"]["position"]
        np.testing.assert_allclose(targets, [angles[c] for c in cables], atol=1e-12)
        n = console.send("state_command", command("disable"))
        console.wait("disabled", n)
    finally:
        session.close()


def test_the_messages_decoded_as_the_json_commands():
    from daq_service.ros2.commands import body_of

    T = STORE.types
    cdr = lambda m: bytes(STORE.serialize_cdr(m, m.__msgtype__))  # noqa: E731
    assert body_of("state_command", cdr(command("home"))) == {"command": "home"}
    assert body_of("move_cp", cdr(pose([0.001, 0.002, 0.015], frame="base_link")), "base_link") == {
        "position": [0.001, 0.002, 0.015],
        "orientation": [0.0, 0.0, 0.0, 1.0],
    }
    assert body_of("servo_cp", cdr(pose([0, 0, 0.01], frame="")))["position"] == [0, 0, 0.01]
    with pytest.raises(ValueError, match=r"frame 'B'.*header\.frame_id 'base_link'"):
        body_of("move_cp", cdr(pose([0, 0, 0.01])), "base_link")  # the node's frame is base_link here

    def joints(names, position):
        return cdr(T["sensor_msgs/msg/JointState"](
            header=header(), name=names, position=np.array(position, float),
            velocity=np.array([], float), effort=np.array([], float),
        ))  # fmt: skip

    assert body_of("servo_jp", joints([], [1, 2, 3]), cables=("a", "b", "c")) == {"position": [1, 2, 3]}
    assert body_of("move_jp", joints(["c", "a", "b"], [3, 1, 2]), cables=("a", "b", "c")) == {"position": [1, 2, 3]}
    with pytest.raises(ValueError, match="name each cable once"):
        body_of("move_jp", joints(["a", "a", "b"], [1, 1, 2]), cables=("a", "b", "c"))
    with pytest.raises(ValueError, match="not a CDR geometry_msgs/msg/PoseStamped"):
        body_of("move_cp", b"\x00\x01\x00\x00nonsense")
