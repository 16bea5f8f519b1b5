"""Readings as ROS 2 messages (CRTK's names and types), for rmw_zenoh and for MCAP recordings.

    measured_cf            geometry_msgs/msg/WrenchStamped   the wrench at P in B, tared and calibrated
    measured_cf_filtered   geometry_msgs/msg/WrenchStamped   the same through the low-pass (when configured)
    measured_cp            geometry_msgs/msg/PoseStamped     P's position in B, A's orientation in B
    measured_js            sensor_msgs/msg/JointState        cables as joints: length (m) as position,
                                                             its rate (m/s) as velocity, tension (N) as effort
    operating_state        crtk_msgs/msg/OperatingState      DISABLED, ENABLED or FAULT; is_homed, is_busy (a
                                                             sensor's: true, false)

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

    def lengths_and_velocity(self, r: Reading) -> tuple[np.ndarray, np.ndarray]:
        """The cables' lengths (m) and their rates (m/s) against the previous reading, which this
        encoder remembers: NaN unless both are valid and consecutive."""
        e, s = r.estimate, r.sample
        n = len(e.tensions)
        lengths = np.asarray(e.lengths, float) if e.lengths is not None else np.full(n, np.nan)
        velocity = np.full(n, np.nan)
        prev = self._prev
        if r.valid and prev is not None and prev[0] == s.seq - 1 and s.t_device > prev[1]:
            velocity = (lengths - prev[2]) / (s.t_device - prev[1])
        self._prev = (s.seq, s.t_device, lengths) if r.valid else None
        return lengths, velocity

    def joint_state(self, r: Reading) -> Any:
        lengths, velocity = self.lengths_and_velocity(r)
        e = r.estimate
        return self._joint_state(
            header=self._stamp(r),
            name=self.cable_names,
            position=lengths,
            velocity=velocity,
            effort=np.asarray(e.tensions, float),
        )

    def operating_state(self, state: str, t: float, is_homed: bool = True, is_busy: bool = False) -> Any:
        return self._operating_state(header=self.header(t), state=state, is_homed=is_homed, is_busy=is_busy)

    @staticmethod
    def cdr(message: Any) -> bytes:
        return serialize(message)


def stamp_s(header: Any) -> float:
    """A decoded header's stamp in unix seconds (0 for an invalid reading's)."""
    return header.stamp.sec + header.stamp.nanosec * 1e-9


class CdrEncoder:
    """``RosEncoder``'s messages as CDR bytes, made by filling in one message object per type
    (none built per sample) and serialising it with rosbags' generated functions for the type:
    what the loop's publisher uses. The bytes are the same as ``RosEncoder``'s (tested); measured per
    reading (wrench, pose, joint state), 19.5 us against 25 us for building each message anew."""

    def __init__(self, frame_id: str, cable_names: tuple[str, ...]) -> None:
        self._enc = RosEncoder(frame_id, cable_names)  # for the velocity's memory
        self._store = store = typestore()
        t = store.types

        def header() -> Any:
            return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=frame_id)

        v3 = t["geometry_msgs/msg/Vector3"]
        self._wrench: Any = t["geometry_msgs/msg/WrenchStamped"](
            header=header(),
            wrench=t["geometry_msgs/msg/Wrench"](force=v3(x=0.0, y=0.0, z=0.0), torque=v3(x=0.0, y=0.0, z=0.0)),
        )
        self._pose: Any = t["geometry_msgs/msg/PoseStamped"](
            header=header(),
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
        )
        n = len(cable_names)
        self._js: Any = t["sensor_msgs/msg/JointState"](
            header=header(), name=list(cable_names), position=np.zeros(n), velocity=np.zeros(n), effort=np.zeros(n)
        )
        self._defs = {id(m): store.get_msgdef(m.__msgtype__) for m in (self._wrench, self._pose, self._js)}

    def _cdr(self, message: Any) -> bytearray:
        md = self._defs[id(message)]
        buf = bytearray(4 + md.getsize_cdr(0, message, self._store))
        buf[1] = 1  # the encapsulation header 00 01 00 00: CDR, little-endian
        md.serialize_cdr_le(memoryview(buf)[4:], 0, message, self._store)
        return buf

    @staticmethod
    def _set_stamp(header: Any, t: float | None) -> None:
        ns = 0 if t is None else round(t * 1e9)
        header.stamp.sec, header.stamp.nanosec = divmod(ns, 1_000_000_000)

    def wrench(
        self, r: Reading, force: np.ndarray | None = None, torque: np.ndarray | None = None, valid: bool | None = None
    ) -> bytearray:
        f = r.force if force is None else force
        m = r.torque if torque is None else torque
        w = self._wrench
        self._set_stamp(w.header, r.sample.t_wall if (r.valid if valid is None else valid) else None)
        wf, wt = w.wrench.force, w.wrench.torque
        wf.x, wf.y, wf.z = float(f[0]), float(f[1]), float(f[2])
        wt.x, wt.y, wt.z = float(m[0]), float(m[1]), float(m[2])
        return self._cdr(w)

    def pose(self, r: Reading) -> bytearray:
        p, q = r.estimate.position, r.estimate.orientation
        m = self._pose
        self._set_stamp(m.header, r.sample.t_wall if r.valid else None)
        pos, ori = m.pose.position, m.pose.orientation
        pos.x, pos.y, pos.z = float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0
        ori.x, ori.y, ori.z, ori.w = float(q[0]), float(q[1]), float(q[2]), float(q[3])
        return self._cdr(m)

    def joint_state(self, r: Reading) -> bytearray:
        lengths, velocity = self._enc.lengths_and_velocity(r)
        m = self._js
        self._set_stamp(m.header, r.sample.t_wall if r.valid else None)
        m.position, m.velocity, m.effort = lengths, velocity, np.asarray(r.estimate.tensions, float)
        return self._cdr(m)
