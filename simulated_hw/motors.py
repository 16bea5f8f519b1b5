"""The simulated bench's motors (the actuated mode): one servo drive per cable, in cyclic
synchronous position mode, as a CiA 402 drive runs it.

Each drive follows its target angle with a position loop of its own bandwidth (first order,
``bandwidth_hz``) and the target's own rate fed forward (as CSP drives do: the EPOS4's velocity
feed-forward), no faster than the motor's speed limit; a positive angle pays cable out, r
theta / G of it (drum radius r, gear ratio G). The torque a motor holds is its cable's tension
times r / G: beyond the motor's limit it cannot wind in further and is driven back (paying out at
its top speed) until the torque is within the limit again, and the drive says so (``torque_limited``).
A disabled drive holds its shaft where it is (the brake of a servo motor), so the bench stays as
it was; only an enabled drive follows its target. The encoders count ``COUNTS_PER_REV`` a turn.

Time: a target given with ``over_s`` (a CSP drive's interpolation between SYNCs) is a path in the
clock's time, and each step is taken at the time it stands for (``step``'s ``at``: the bench's
tick as the host's clock has it), not at the moment the host gets round to computing it. A bench
stepped late, in a burst, then moves as it would have in real time, and its shafts at a tick are
where a drive's encoder, sampled at that tick's time, says they are.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from estimators.mechanism import Motor

COUNTS_PER_REV = 4 * 4096  # a 4096-line quadrature encoder
PATH_KEPT_S = 0.25  # the targets' path is kept this far back (a bench stepped that late still follows it)
BANDWIDTH_HZ = 200.0  # each drive's position loop (assumed: a small servo drive's, well above the 1 Hz circles)


class SimulatedMotors:
    """The motors of every cable, stepped with the bench at each tick (``step``); the other methods
    are the drives' side, called from any thread (a command is taken at the next step)."""

    def __init__(
        self,
        motors: Sequence[Motor],
        bandwidth_hz: float = BANDWIDTH_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.motors = tuple(motors)
        n = len(self.motors)
        self.radius = np.array([m.pulley_radius_m for m in self.motors])
        self.gear = np.array([m.gear_ratio for m in self.motors])
        self.speed_max = np.array([m.speed_max_rad_s for m in self.motors])
        self.torque_max = np.array([m.torque_max_nm for m in self.motors])
        self.angle_min = np.array([m.angle_min_rad for m in self.motors])
        self.angle_max = np.array([m.angle_max_rad for m in self.motors])
        self.gain = 2.0 * math.pi * bandwidth_hz  # 1/s
        self.angles = np.zeros(n)  # rad, the true shaft angles (0: the sensing bench)
        self.velocities = np.zeros(n)  # rad/s
        self.torques = np.zeros(n)  # N m, each motor's load
        self.torque_limited = np.zeros(n, dtype=bool)
        self._target = np.zeros(n)
        self._last_target = np.zeros(n)  # the target at the previous step: its rate is fed forward
        # The targets' path in the clock's time: (s, rad) knots, straight between them, held after the last.
        self._path: list[tuple[float, np.ndarray]] = []
        self._clock = clock
        self.stepped_at = clock()  # the time the last step stood for
        self.after_step: Callable[[], None] | None = None  # told after each step (the CANopen drives' TPDOs)
        self._enabled = False
        self._lock = threading.Lock()

    @property
    def n(self) -> int:
        return len(self.motors)

    @property
    def enabled(self) -> bool:
        return self._enabled

    def enable(self) -> None:
        """Operation enabled: the drives follow their targets, which start where the shafts are."""
        with self._lock:
            self._target = self.angles.copy()
            self._last_target = self.angles.copy()
            self._path = []
            self._enabled = True

    def disable(self) -> None:
        """The drives let go of their targets and hold their shafts (the brake) from the next step."""
        with self._lock:
            self._enabled = False

    def command(self, target_rad: np.ndarray, over_s: float = 0.0) -> None:
        """Each drive's target angle (rad), taken at the next step, or reached along a straight line
        over the next ``over_s`` of the clock (a CSP drive's interpolation between the targets of
        two SYNCs, CiA 402's 0x60C2: the bus's time, which is the host's), from where the path is at
        the clock now; ignored while disabled."""
        target = np.asarray(target_rad, dtype=float)
        if target.shape != self.angles.shape or not np.all(np.isfinite(target)):
            raise ValueError(f"a motor target of shape {target.shape}: give {self.n} finite angles (rad)")
        with self._lock:
            if self._enabled:
                goal = np.clip(target, self.angle_min, self.angle_max)
                if over_s > 0.0:
                    now = self._clock()
                    here = self._along(now)
                    # What is still ahead is replaced; what is behind is kept a while, for a step that comes late.
                    kept = [k for k in self._path if now - PATH_KEPT_S < k[0] < now]
                    self._path = [*kept, (now, here), (now + over_s, goal)]
                else:
                    self._target, self._path = goal, []

    def winding(self) -> np.ndarray:
        """The cable each motor has paid out from its zero (m): r theta / G."""
        return self.radius * self.angles / self.gear

    def encoder_counts(self) -> np.ndarray:
        return np.rint(self.angles * (COUNTS_PER_REV / (2.0 * math.pi))).astype(np.int64)

    def _along(self, t: float) -> np.ndarray:
        """The targets' path at time t (the lock held): the target itself when there is none."""
        path = self._path
        if not path:
            return self._target
        k = bisect.bisect_right(path, t, key=lambda knot: knot[0])
        if k == 0:
            return path[0][1]
        if k == len(path):
            return path[-1][1]
        (t0, a0), (t1, a1) = path[k - 1], path[k]
        return a0 + (a1 - a0) * ((t - t0) / (t1 - t0))

    def step(self, dt: float, tensions: np.ndarray, at: float | None = None) -> None:
        """Advance the shafts by dt (s) under their cables' tensions (N), to the time ``at`` (the
        clock's; None: the clock now)."""
        now = self._clock() if at is None else at
        with self._lock:
            if self._path:  # along the interpolation, where it is at the time this step stands for
                self._target = self._along(now)
            enabled, target = self._enabled, self._target
        self.torques = np.asarray(tensions, float) * self.radius / self.gear
        self.torque_limited = self.torques > self.torque_max
        if not enabled:
            self.velocities = np.zeros(self.n)
        else:
            self._follow(dt, target)
        self.stepped_at = now  # after the shafts: a reader of both never pairs a new time with old angles
        if self.after_step is not None:
            self.after_step()

    def _follow(self, dt: float, target: np.ndarray) -> None:
        # The target's rate fed forward, plus the position loop, no faster than the motor can go;
        # the loop's part of a step never overshoots the target.
        feed = (target - self._last_target) / dt
        self._last_target = target
        error = target - (self.angles + feed * dt)
        loop = self.gain * error
        loop = np.where(np.abs(loop * dt) > np.abs(error), error / dt, loop)
        v = np.clip(feed + loop, -self.speed_max, self.speed_max)
        # A motor over its torque cannot wind in: the cable drives it back.
        v = np.where(self.torque_limited, self.speed_max, v)
        self.angles = np.clip(self.angles + v * dt, self.angle_min, self.angle_max)
        self.velocities = v
