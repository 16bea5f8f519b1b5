"""Schedules: which force the bench's weights put on P at each moment, and how B is turned in the world."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

BENCH_I_LOADS_N = (6.46, 7.48, 8.49, 9.85, 10.94)
BENCH_II_LOADS_N = (3.25, 4.26, 5.27, 6.46, 7.48, 8.49, 9.57)
SCHEDULES = ("bench_ii", "none")
ORIENTATIONS = ("none", "tilt")
STANDARD_GRAVITY = 9.80665  # m/s^2
WORLD_GRAVITY = np.array([0.0, 0.0, -STANDARD_GRAVITY])  # m/s^2, world frame: down is -z
POSE_FORM = "an axis and degrees (x:90, y:-45, z:30), or 0 for upright"


@dataclass(frozen=True)
class LoadStep:
    start_s: float
    force: np.ndarray  # N, B frame


class LoadSchedule:
    """Loads in steps, repeating after ``period_s``; with ``ramp_s`` each step ramps linearly from
    the previous load over that time (a bench engineer lowering a weight) instead of jumping.
    A static bench (balances cached per step) jumps; the bench in motion follows the ramps."""

    def __init__(self, steps: list[LoadStep], period_s: float, ramp_s: float = 0.0) -> None:
        self.steps, self.period_s, self.ramp_s = steps, period_s, ramp_s
        self._starts = [s.start_s for s in steps]

    def index_at(self, t: float) -> int:
        return bisect.bisect_right(self._starts, t % self.period_s) - 1

    def force_at(self, t: float) -> np.ndarray:
        i = self.index_at(t)
        into = t % self.period_s - self.steps[i].start_s
        if self.ramp_s <= 0.0 or into >= self.ramp_s:
            return self.steps[i].force
        previous = self.steps[i - 1].force  # step 0's predecessor is the last step: the period repeats
        if t < self.period_s and i == 0:
            previous = np.zeros(3)
        return previous + (self.steps[i].force - previous) * (into / self.ramp_s)


def bench_ii_schedule(planar: bool, hold_s: float = 2.0, tilt_deg: float = 25.0, ramp_s: float = 0.0) -> LoadSchedule:
    """Unloaded first (the tare), then bench II's loads in turn, the direction turning each step.

    The weights pull along -z (planar: -y) tilted by ``tilt_deg``, the tilt turning 105 degrees
    about the axis per step so that the demo moves in every direction.
    """
    steps = [LoadStep(0.0, np.zeros(3))]
    tilt = np.radians(tilt_deg)
    for k, magnitude in enumerate(BENCH_II_LOADS_N):
        turn = np.radians(105.0 * k)
        if planar:
            direction = np.array([np.sin(tilt) * np.sign(np.cos(turn) or 1.0), -np.cos(tilt), 0.0])
        else:
            direction = np.array([np.sin(tilt) * np.cos(turn), np.sin(tilt) * np.sin(turn), -np.cos(tilt)])
        steps.append(LoadStep(hold_s * (k + 1), magnitude * direction))
    return LoadSchedule(steps, hold_s * len(steps), ramp_s)


def make_schedule(name: str, planar: bool, ramp_s: float = 0.0) -> LoadSchedule:
    if name == "bench_ii":
        return bench_ii_schedule(planar, ramp_s=ramp_s)
    if name == "none":
        return LoadSchedule([LoadStep(0.0, np.zeros(3))], 1.0)
    raise ValueError(f"unknown schedule {name!r}; known: {', '.join(SCHEDULES)}")


def gravity_in(rotation: Rotation, planar: bool = False) -> np.ndarray:
    """Gravity in B (m/s^2, 3) with B turned by ``rotation`` in the world. A planar mechanism feels
    the part in its plane only (z = 0): its plane's guide carries the rest."""
    g = rotation.inv().apply(WORLD_GRAVITY)
    if planar:
        g[2] = 0.0
    return np.asarray(g, dtype=np.float64)


class OrientationStep(NamedTuple):
    start_s: float
    rotation: Rotation  # B in the world


class OrientationSchedule:
    """Orientations of B in the world in steps, each held until the next, repeating after
    ``period_s``: the instrument on a robot arm that carries it from pose to pose. Steps are given
    as (start s, rotation), the first at 0 s."""

    def __init__(self, steps: Sequence[tuple[float, Rotation]], period_s: float) -> None:
        self.steps = [OrientationStep(float(start), rotation) for start, rotation in steps]
        self.period_s = float(period_s)
        self._starts = [s.start_s for s in self.steps]
        if not self.steps or self._starts[0] != 0.0:
            raise ValueError("an orientation schedule starts with a step at 0 s")
        if not all(a < b for a, b in zip(self._starts, self._starts[1:], strict=False)):
            raise ValueError(f"an orientation schedule's steps start in increasing order, got {self._starts} s")
        if not self._starts[-1] < self.period_s < math.inf:
            raise ValueError(
                f"an orientation schedule's period ({period_s} s) is finite and ends after its last step starts"
                f" ({self._starts[-1]} s)"
            )
        for s in self.steps:
            if not isinstance(s.rotation, Rotation) or not s.rotation.single:
                raise ValueError(f"the orientation at {s.start_s} s is not one scipy Rotation")
        # Gravity in B per step, spatial and planar, found once: a tick looks it up.
        self._gravity = {planar: [gravity_in(s.rotation, planar) for s in self.steps] for planar in (False, True)}

    @classmethod
    def held(cls, rotations: Sequence[Rotation], hold_s: float = 3.0) -> OrientationSchedule:
        """The rotations in turn, each held ``hold_s``, then the first again."""
        if not hold_s > 0.0:
            raise ValueError(f"an orientation is held a positive time, got {hold_s} s")
        return cls([(k * hold_s, r) for k, r in enumerate(rotations)], hold_s * len(rotations))

    def index_at(self, t: float) -> int:
        return bisect.bisect_right(self._starts, t % self.period_s) - 1

    def rotation_at(self, t: float) -> Rotation:
        """B's orientation in the world at time t (s)."""
        return self.steps[self.index_at(t)].rotation

    def gravity_at(self, t: float, planar: bool = False) -> np.ndarray:
        """Gravity in B at time t (s): m/s^2, 3 numbers (planar: z = 0)."""
        return self._gravity[planar][self.index_at(t)].copy()


def make_orientations(name: str, hold_s: float = 3.0) -> OrientationSchedule | None:
    """A named orientation schedule: "none" (None: the bench stays as the file has it, unturned), or
    "tilt": upright, then +90 and -90 degrees about x, +90 and -90 about y, each held ``hold_s``."""
    if name == "none":
        return None
    if name == "tilt":
        return OrientationSchedule.held(parse_orientations("0,x:90,x:-90,y:90,y:-90"), hold_s)
    raise ValueError(f"unknown orientations {name!r}; known: {', '.join(ORIENTATIONS)}")


def parse_orientations(text: str) -> list[Rotation]:
    """Poses written as "0,x:90,y:-45": each an axis (x, y or z) and degrees about it, or 0 for
    upright, comma-separated; the poses listed, in order, and no others."""
    tokens = [token.strip() for token in text.split(",")]
    if tokens == [""]:
        raise ValueError(f"no orientations in {text!r}: expected {POSE_FORM}, comma-separated")
    return [_parse_pose(token, text) for token in tokens]


def _parse_pose(token: str, text: str) -> Rotation:
    if not token:
        raise ValueError(f"an empty orientation in {text!r}: expected {POSE_FORM}, comma-separated")
    if token == "0":
        return Rotation.identity()
    axis, colon, degrees = token.partition(":")
    axis = axis.strip().lower()
    if not colon or axis not in ("x", "y", "z"):
        raise ValueError(f"orientation {token!r}: expected {POSE_FORM}")
    try:
        angle = float(degrees)
    except ValueError:
        angle = math.nan
    if not math.isfinite(angle):
        number = degrees.strip()
        raise ValueError(f"orientation {token!r}: {number!r} is not a finite number of degrees; expected {POSE_FORM}")
    return Rotation.from_euler(axis, angle, degrees=True)
