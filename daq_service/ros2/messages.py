"""Readings as ROS 2 messages (CRTK's names and types), for rmw_zenoh and for MCAP recordings.

    measured_cf            geometry_msgs/msg/WrenchStamped   the wrench at P in B, tared and calibrated
    measured_cf_filtered   geometry_msgs/msg/WrenchStamped   the same through the low-pass (when configured)
    measured_cp            geometry_msgs/msg/PoseStamped     P's position in B, A's orientation in B
    measured_js            sensor_msgs/msg/JointState        cables as joints: length (m) as position,
                                                             its rate (m/s) as velocity, tension (N) as effort
    operating_state        crtk_msgs/msg/OperatingState      DISABLED, ENABLED or FAULT; is_homed true, is_busy false

Every header's ``frame_id`` is the mechanism's base frame (its file's ``frame_id``, "B" unless it
says). The stamp is the host's time of the frame's arrival (the JSON streams' ``t``); an invalid
reading goes out with a zero stamp, as CRTK asks, and its numbers as they are (NaN where undefined).
A cable's velocity is the difference of its lengths over the device's time step, NaN for the first
sample, after a gap and next to an invalid one."""

from __future__ import annotations

from typing import Any

import numpy as np

from daq_service.reading import Reading
from daq_service.ros2.interfaces import serialize, typestore

TYPES = {
    "measured_cf": "geometry_msgs/msg/WrenchStamped",
    "measured_cf_filtered": "geometry_msgs/msg/WrenchStamped",
    "measured_cp": "geometry_msgs/msg/PoseStamped",
    "measured_js": "sensor_msgs/msg/JointState",
    "operating_state": "crtk_msgs/msg/OperatingState",
}


class RosEncoder:
    """Builds and serialises the messages of one device; ``joint_state`` keeps the previous
    lengths for the velocity (one encoder per stream of readings)."""

    def __init__(self, frame_id: str, cable_names: tuple[str, ...]) -> None:
        t = typestore().types
        self._time, self._header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self._vec, self._wrench, self._wrench_stamped = (
            t["geometry_msgs/msg/Vector3"],
            t["geometry_msgs/msg/Wrench"],
            t["geometry_msgs/msg/WrenchStamped"],
        )
        self._point, self._quat = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"]
        self._pose, self._pose_stamped = t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/PoseStamped"]
        self._joint_state = t["sensor_msgs/msg/JointState"]
        self._operating_state = t["crtk_msgs/msg/OperatingState"]
        self.frame_id, self.cable_names = frame_id, list(cable_names)
        self._zero = self._header(stamp=self._time(sec=0, nanosec=0), frame_id=frame_id)
        self._prev: tuple[int, float, np.ndarray] | None = None  # seq, t_device, lengths of a valid reading

    def header(self, t: float | None) -> Any:
        """A header stamped ``t`` (unix s), or zero for None (an invalid reading)."""
        if t is None:
            return self._zero
        ns = round(t * 1e9)
        return self._header(
            stamp=self._time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=self.frame_id
        )

    def _stamp(self, r: Reading, valid: bool | None = None) -> Any:
        return self.header(r.sample.t_wall if (r.valid if valid is None else valid) else None)

    def wrench(
        self, r: Reading, force: np.ndarray | None = None, torque: np.ndarray | None = None, valid: bool | None = None
    ) -> Any:
        f = r.force if force is None else force
        m = r.torque if torque is None else torque
        v = self._vec
        return self._wrench_stamped(
            header=self._stamp(r, valid),
            wrench=self._wrench(
                force=v(x=float(f[0]), y=float(f[1]), z=float(f[2])),
                torque=v(x=float(m[0]), y=float(m[1]), z=float(m[2])),
            ),
        )

    def pose(self, r: Reading) -> Any:
        p, q = r.estimate.position, r.estimate.orientation
        z = float(p[2]) if len(p) > 2 else 0.0
        return self._pose_stamped(
            header=self._stamp(r),
            pose=self._pose(
                position=self._point(x=float(p[0]), y=float(p[1]), z=z),
                orientation=self._quat(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
            ),
        )

    def joint_state(self, r: Reading) -> Any:
        e, s = r.estimate, r.sample
        n = len(e.tensions)
        lengths = np.asarray(e.lengths, float) if e.lengths is not None else np.full(n, np.nan)
        velocity = np.full(n, np.nan)
        prev = self._prev
        if r.valid and prev is not None and prev[0] == s.seq - 1 and s.t_device > prev[1]:
            velocity = (lengths - prev[2]) / (s.t_device - prev[1])
        self._prev = (s.seq, s.t_device, lengths) if r.valid else None
        return self._joint_state(
            header=self._stamp(r),
            name=self.cable_names,
            position=lengths,
            velocity=velocity,
            effort=np.asarray(e.tensions, float),
        )

    def operating_state(self, state: str, t: float) -> Any:
        return self._operating_state(header=self.header(t), state=state, is_homed=True, is_busy=False)

    @staticmethod
    def cdr(message: Any) -> bytes:
        return serialize(message)


def stamp_s(header: Any) -> float:
    """A decoded header's stamp in unix seconds (0 for an invalid reading's)."""
    return header.stamp.sec + header.stamp.nanosec * 1e-9
