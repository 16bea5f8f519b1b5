"""Gravity in B (m/s^2, the base's frame) at each sample, from one of three sources.

- ``fixed``: one gravity for every sample: the mechanism file's, until a bench tilted by hand is
  said to be (``PUT /api/v1/gravity``, the bench controller's to set).
- ``driver``: the driver's own, sample by sample: the simulator's (it turns its bench, and knows
  the truth) or a recording's (what was recorded with each sample); the fixed gravity for a sample
  that carries none (a recording made before gravity was recorded: the file's).
- ``arm``: a robot arm's pose on zenoh, CRTK ``measured_cp`` as JSON or
  ``geometry_msgs/msg/PoseStamped`` in CDR as rmw_zenoh carries it. Gravity in B is the world's
  (-z) turned into B through the arm's base in the world (``world_rotation``), the arm's pose, and
  the instrument's mount on the arm (``mount_rotation``). Each spring sample takes the gravity at
  its own time: interpolated between the two poses around it, or the newest while the sample is
  newer than every pose; a newest pose older than ``max_age_s`` makes the reading invalid, saying
  so, and never lets the last pose stand in silently.

Times: by default both a spring sample's and a pose's are the host's wall clock when each arrived
(``clock = "arrival"``: no clock to synchronise); ``clock = "stamp"`` takes the pose's own stamp
(its header, or JSON "t"), for an arm whose clock is synchronised with this host's.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.base import Sample

log = logging.getLogger(__name__)

G = 9.80665  # m/s^2, standard gravity
WORLD_GRAVITY = np.array([0.0, 0.0, -G])
MAX_G = 20.0  # m/s^2: a larger gravity is a mistake (units), not a bench
MIN_G = 0.1
POSES_HELD = 1024  # an arm's poses kept for pairing: 1 s at 1 kHz


class GravityError(ValueError):
    """A gravity or a rotation that cannot be used; the message says what to give."""


@dataclass(frozen=True, slots=True)
class GravityAt:
    """The gravity a sample is estimated under, and why a reading under it cannot be valid ("")."""

    gravity: np.ndarray  # m/s^2, B frame (3); never changed in place
    reason: str = ""


class GravitySource(Protocol):
    """Where a sample's gravity comes from (``Pipeline.gravity``)."""

    name: str

    def at(self, sample: Sample) -> GravityAt:
        """The gravity in B at ``sample``'s time, with the reason a reading cannot be valid."""
        ...

    def describe(self) -> dict[str, Any]:
        """What the source is and holds, JSON-safe (GET /api/v1/gravity, health)."""
        ...

    def close(self) -> None: ...


def check_gravity(values: Any, what: str = "gravity") -> np.ndarray:
    """Three finite numbers of m/s^2 between ``MIN_G`` and ``MAX_G`` long, or a GravityError."""
    try:
        g = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise GravityError(f"{what} {values!r}: give three numbers (x, y, z), m/s^2, B frame") from None
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise GravityError(f"{what} {values!r}: give three finite numbers (x, y, z), m/s^2, B frame")
    size = float(np.linalg.norm(g))
    if not MIN_G <= size <= MAX_G:
        raise GravityError(
            f"{what} {g.tolist()}: |g| is {size:.3g} m/s^2, not between {MIN_G} and {MAX_G}: give it in m/s^2 "
            f"(standard gravity is {G})"
        )
    return g


def check_rotation(values: Any, what: str = "rotation") -> Rotation:
    """A unit quaternion x, y, z, w (within 1 % of unit length: normalised), or a GravityError."""
    try:
        q = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise GravityError(f"{what} {values!r}: give a unit quaternion [x, y, z, w]") from None
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise GravityError(f"{what} {values!r}: give a unit quaternion, four finite numbers [x, y, z, w]")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 0.01:
        raise GravityError(
            f"{what} {q.tolist()}: its norm is {norm:.4g}, not 1: give a unit quaternion [x, y, z, w] (scalar last)"
        )
    return Rotation.from_quat(q / norm)


def gravity_in_b(base_in_world: Rotation) -> np.ndarray:
    """The world's gravity (-z) seen in B, B turned by ``base_in_world``."""
    return np.asarray(base_in_world.inv().apply(WORLD_GRAVITY), dtype=float)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two gravities, degrees."""
    c = float(a @ b) / (float(np.linalg.norm(a) * np.linalg.norm(b)) or 1.0)
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


class FixedGravity:
    """One gravity for every sample; ``set`` swaps it whole (one reference), between two samples."""

    name = "fixed"

    def __init__(self, gravity: np.ndarray, rotation: list[float] | None = None, origin: str = "file") -> None:
        self._state: tuple[GravityAt, list[float] | None, str] = (GravityAt(np.array(gravity, float)), rotation, origin)

    def set(self, gravity: np.ndarray, rotation: list[float] | None, origin: str) -> None:
        self._state = (GravityAt(np.array(gravity, float)), rotation, origin)

    @property
    def gravity(self) -> np.ndarray:
        return self._state[0].gravity.copy()

    @property
    def origin(self) -> str:
        """ "file" (the mechanism file's) or "set" (PUT /api/v1/gravity)."""
        return self._state[2]

    def at(self, sample: Sample) -> GravityAt:
        return self._state[0]

    def describe(self) -> dict[str, Any]:
        at, rotation, origin = self._state
        return {"source": self.name, "origin": origin, "gravity": at.gravity.tolist(), "rotation": rotation}

    def close(self) -> None:
        pass


class DriverGravity:
    """The driver's gravity with each sample (the simulator's, a recording's); ``fallback``'s for
    a sample without one."""

    name = "driver"

    def __init__(self, fallback: FixedGravity) -> None:
        self.fallback = fallback
        self._last: np.ndarray | None = None
        self._at = GravityAt(fallback.gravity)

    def at(self, sample: Sample) -> GravityAt:
        g = sample.gravity
        if g is None:
            return self.fallback.at(sample)
        if g is not self._last:  # the simulator hands the same array until it turns
            if math.isnan(g[0]):  # a recording's sample whose orientation was unknown live
                held = self._at.gravity
                self._last, self._at = g, GravityAt(held, "the base's orientation was unknown when this was recorded")
            else:
                self._last, self._at = g, GravityAt(g)
        return self._at

    def describe(self) -> dict[str, Any]:
        """The driver's latest gravity; with what was set by hand (the simulator is turned by it)."""
        if self._at.reason:  # a recording's sample whose orientation was unknown: none to show
            return {**self.fallback.describe(), "source": self.name, "gravity": None}
        g = self._at.gravity if self._last is not None else self.fallback.gravity
        return {**self.fallback.describe(), "source": self.name, "gravity": np.asarray(g).tolist()}

    def close(self) -> None:
        pass


Clock = Literal["arrival", "stamp"]


def decode_pose(payload: bytes) -> tuple[np.ndarray, float | None]:
    """An arm pose message as (quaternion x y z w, its stamp in s or None): JSON (CRTK measured_cp:
    ``orientation`` as [x, y, z, w] or {x, y, z, w}, alone or under ``pose``; ``t`` in s or a ROS
    ``header.stamp``) or CDR (geometry_msgs/msg/PoseStamped, as rmw_zenoh carries it). A ValueError
    names what is missing."""
    if payload[:1] in (b"{", b" ", b"\n"):
        doc = json.loads(payload)
        if not isinstance(doc, dict):
            raise ValueError("a JSON pose must be an object with an 'orientation'")
        pose = doc.get("pose", doc)
        q = pose.get("orientation") if isinstance(pose, dict) else None
        if isinstance(q, dict):
            q = [q.get(k) for k in "xyzw"]
        if not isinstance(q, list) or len(q) != 4 or not all(type(v) in (int, float) for v in q):  # no booleans
            raise ValueError("no 'orientation' [x, y, z, w] (or {x, y, z, w}) in the JSON pose")
        stamp = doc.get("t")
        header = doc.get("header")
        if stamp is None and isinstance(header, dict) and isinstance(header.get("stamp"), dict):
            sec, nanosec = header["stamp"].get("sec", 0), header["stamp"].get("nanosec", 0)
            if type(sec) is int and type(nanosec) is int:  # not booleans, not text
                stamp = sec + 1e-9 * nanosec
        return np.asarray(q, dtype=float), float(stamp) if type(stamp) in (int, float) and stamp else None
    from daq_service.ros2.interfaces import deserialize
    from daq_service.ros2.messages import stamp_s

    try:
        msg = deserialize(payload, "geometry_msgs/msg/PoseStamped")
    except Exception as exc:  # noqa: BLE001 - whatever rosbags raises on bytes that are no PoseStamped
        raise ValueError(f"neither JSON nor a CDR geometry_msgs/msg/PoseStamped ({type(exc).__name__})") from None
    o = msg.pose.orientation
    return np.array([o.x, o.y, o.z, o.w]), stamp_s(msg.header) or None


class ArmPose:
    """A robot arm's pose on zenoh, as the gravity in B at each sample's time (see the module)."""

    name = "arm"

    def __init__(
        self,
        session: Any,
        key: str,
        max_age_s: float,
        mount_rotation: Rotation | None = None,
        world_rotation: Rotation | None = None,
        clock: Clock = "arrival",
        hold: np.ndarray | None = None,
    ) -> None:
        self.key, self.max_age_s, self.clock = key, max_age_s, clock
        self.mount = mount_rotation or Rotation.identity()
        self.world = world_rotation or Rotation.identity()
        self._g_arm_base = tuple(float(v) for v in self.world.inv().apply(WORLD_GRAVITY))  # W^T g
        self._mount_t = self.mount.as_matrix().T.tolist()  # M^T
        self._poses: deque[tuple[float, np.ndarray]] = deque(maxlen=POSES_HELD)  # (time s, gravity in B)
        # zenoh's thread appends (dropping the oldest once full) while the loop searches: held briefly by both
        self._lock = threading.Lock()
        self.received = 0
        self.refused = 0  # undecodable, not a unit quaternion, or older than the newest
        self.last_error = ""
        self._logged = False
        self._hold = GravityAt(np.array(hold if hold is not None else WORLD_GRAVITY, float), "")
        self._subscriber = session.declare_subscriber(key, self._on_pose)

    def _on_pose(self, sample: Any) -> None:
        """On zenoh's thread, once per pose: plain floats, no SciPy (a pose costs the loop's
        interpreter lock a few microseconds, not the hundred a Rotation's would)."""
        arrived = time.time()
        try:
            q, stamp = decode_pose(bytes(sample.payload.to_bytes()))
            g = self._gravity_for(q)
        except (ValueError, GravityError) as exc:
            self._refuse(str(exc))
            return
        t = stamp if self.clock == "stamp" and stamp is not None else arrived
        with self._lock:
            last = self._poses[-1][0] if self._poses else -math.inf
            if t > last:
                self._poses.append((t, g))
                self.received += 1
        if t <= last:
            self._refuse(f"a pose stamped {t:.6f} s, not after the one before ({last:.6f} s)")

    def _gravity_for(self, q: np.ndarray) -> np.ndarray:
        """Gravity in B with the arm's tool at orientation q (x y z w): M^T R^T (W^T g_world)."""
        x, y, z, w = (float(v) for v in q)
        norm = math.sqrt(x * x + y * y + z * z + w * w)
        if not abs(norm - 1.0) <= 0.01:  # NaN too
            raise GravityError(f"the arm's orientation {[x, y, z, w]}: its norm is {norm:.4g}, not 1")
        x, y, z, w = x / norm, y / norm, z / norm, w / norm
        vx, vy, vz = self._g_arm_base
        # R^T v = v - 2 w (u x v) + 2 u x (u x v), u = (x, y, z): the inverse rotation of v
        cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
        dx, dy, dz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx
        rx, ry, rz = vx - 2 * w * cx + 2 * dx, vy - 2 * w * cy + 2 * dy, vz - 2 * w * cz + 2 * dz
        m = self._mount_t
        return np.array(
            [m[0][0] * rx + m[0][1] * ry + m[0][2] * rz, m[1][0] * rx + m[1][1] * ry + m[1][2] * rz,
             m[2][0] * rx + m[2][1] * ry + m[2][2] * rz]
        )  # fmt: skip

    def _refuse(self, why: str) -> None:
        self.refused += 1
        self.last_error = why
        if not self._logged:
            self._logged = True
            log.warning("arm pose on %s refused (logged once; counted): %s", self.key, why)

    def at(self, sample: Sample) -> GravityAt:
        with self._lock:
            return self._at(sample.t_wall)

    def _at(self, t: float) -> GravityAt:
        poses = self._poses
        if not poses:
            return GravityAt(self._hold.gravity, f"no arm pose yet on {self.key}: the base's orientation is unknown")
        t1, g1 = poses[-1]
        if t >= t1:
            age = t - t1
            if age > self.max_age_s:
                return GravityAt(
                    g1,
                    f"the arm's pose is {age:.3f} s old (limit {self.max_age_s:g} s, key {self.key}): the base's "
                    "orientation is unknown",
                )
            return GravityAt(g1)
        # The sample is older than the newest pose: the two around it, searched from the newest.
        i = len(poses) - 2
        while i >= 0 and poses[i][0] > t:
            i -= 1
        if i < 0:
            return GravityAt(poses[0][1], f"the sample is older than every arm pose held ({POSES_HELD})")
        (ta, ga), (tb, gb) = poses[i], poses[i + 1]
        w = (t - ta) / (tb - ta)
        x, y, z = (float(ga[k] + w * (gb[k] - ga[k])) for k in range(3))
        scale = G / math.sqrt(x * x + y * y + z * z)
        return GravityAt(np.array([x * scale, y * scale, z * scale]))

    def describe(self) -> dict[str, Any]:
        poses = self._poses
        newest = poses[-1] if poses else None
        return {
            "source": self.name,
            "key": self.key,
            "max_age_s": self.max_age_s,
            "clock": self.clock,
            "gravity": None if newest is None else newest[1].tolist(),
            "age_s": None if newest is None else max(time.time() - newest[0], 0.0),
            "poses_received": self.received,
            "poses_refused": self.refused,
            "last_error": self.last_error,
        }

    def close(self) -> None:
        self._subscriber.undeclare()
