"""CRTK commands as ROS 2 topics on rmw_zenoh, subscribed by the node ``miri_daq`` in
``/miri/<device>`` (with ``--ros2`` and ``--accept-commands``), what a dVRK-style console publishes:

    /miri/<device>/state_command        crtk_msgs/msg/StringStamped   "enable" | "disable" | "home" | "pause" | "resume"
    /miri/<device>/move_cp, servo_cp    geometry_msgs/msg/PoseStamped P in B (m), A's orientation (B's frame_id, or "")
    /miri/<device>/move_jp, servo_jp    sensor_msgs/msg/JointState    the motors' angles (rad), by name or cable order

Each message becomes the JSON command's body and goes to the same ``Dispatch`` (servo setpoints
newest-wins), so that the checks, the refusals (an event on ``events``, and the JSON key) and the
log are the zenoh keys' own. The source a command is logged with is the publisher's GID.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh

from daq_service.actuation.crtk import Dispatch
from daq_service.ros2.interfaces import deserialize
from daq_service.ros2.rmw_zenoh import Ros2Node, read_attachment

TOPICS = {
    "state_command": "crtk_msgs/msg/StringStamped",
    "move_cp": "geometry_msgs/msg/PoseStamped",
    "servo_cp": "geometry_msgs/msg/PoseStamped",
    "move_jp": "sensor_msgs/msg/JointState",
    "servo_jp": "sensor_msgs/msg/JointState",
}


def body_of(command: str, cdr: bytes, frame_id: str = "B", cables: tuple[str, ...] = ()) -> dict[str, Any]:
    """A command's CDR message as its JSON body; a ValueError that names what is wrong. A pose is in
    the base's frame (``frame_id``, the node's own headers', or unsaid); a JointState's ``name``
    lists ``cables`` in any order (the angles are then put in cable order), or is empty."""
    type_name = TOPICS[command]
    try:
        msg = deserialize(cdr, type_name)
    except Exception as exc:  # noqa: BLE001 - whatever rosbags raises on bytes that are not this type
        raise ValueError(f"not a CDR {type_name} ({type(exc).__name__}): publish that type on this topic") from None
    if command == "state_command":
        return {"command": msg.string}
    if command.endswith("_jp"):
        angles, names = [float(x) for x in msg.position], list(msg.name)
        if not names:
            return {"position": angles}
        if sorted(names) != sorted(cables) or len(names) != len(angles):
            raise ValueError(
                f"joint names {names} with {len(angles)} positions: name each cable once ({', '.join(cables)}), "
                "or leave name empty for cable order"
            )
        by_name = dict(zip(names, angles, strict=True))
        return {"position": [by_name[c] for c in cables]}
    if msg.header.frame_id not in ("", frame_id):
        raise ValueError(
            f"a pose in frame {msg.header.frame_id!r}: give P in the base's frame (header.frame_id {frame_id!r})"
        )
    p, q = msg.pose.position, msg.pose.orientation
    return {"position": [p.x, p.y, p.z], "orientation": [q.x, q.y, q.z, q.w]}


class Ros2Commands:
    """The command topics' subscriptions of one ROS 2 node, feeding ``dispatch``."""

    def __init__(self, node: Ros2Node, dispatch: Dispatch, frame_id: str, cables: tuple[str, ...]) -> None:
        self.dispatch, self.frame_id, self.cables = dispatch, frame_id, cables
        for command, type_name in TOPICS.items():
            node.subscribe(command, type_name, self._handler(command))

    def _handler(self, command: str) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            raw = sample.payload.to_bytes()
            self.dispatch.offer(command, lambda: body_of(command, raw, self.frame_id, self.cables), _source(sample))

        return on


def _source(sample: zenoh.Sample) -> str:
    if sample.attachment is None:
        return "ros2"
    try:
        _, _, gid = read_attachment(sample.attachment)
    except Exception:  # noqa: BLE001 - an attachment that is not rmw_zenoh's: the source is unnamed
        return "ros2"
    return f"ros2 publisher {gid.hex()}"
