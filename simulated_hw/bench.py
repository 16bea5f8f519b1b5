"""The simulated bench as a device: at each tick, the spring sensors' counts under the current load."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.base import ChannelScale, Status
from drivers.serial.codec import Frame
from estimators.mechanism import Mechanism
from simulated_hw.dynamics import Dynamics
from simulated_hw.motors import SimulatedMotors
from simulated_hw.physics import Balance, BenchPhysics
from simulated_hw.schedule import LoadSchedule, OrientationSchedule, gravity_in

COUNT_LIMIT = 2**31 - 1
NOISE_BLOCK = 1024  # noise drawn this many ticks at a time: the same numbers as one draw a tick
NO_DYNAMICS = "the simulated bench with dynamics cannot be turned yet: run it without --sim-damping"
# A bench with motors moves (its dynamics): each cable damped this much unless said (N s/m; assumed,
# about a fifth of critical for bench II, so that a move rings little and a servoed circle lags little).
MOTOR_BENCH_DAMPING = 0.5


class Truth(NamedTuple):
    """The simulated bench at one sample, for tests and consoles to check the service against."""

    tip: np.ndarray  # P in B, m
    tensions: np.ndarray  # each cable's elastic tension, N
    motors: np.ndarray | None  # each motor's shaft angle, rad (None: no motors)
    seq: int  # the sample it is at (-1: none measured yet)


@dataclass(frozen=True)
class _Pose:
    """The bench held in one orientation: gravity in B, its statics, the load schedule's balances."""

    gravity: np.ndarray  # m/s^2, B frame (3)
    rotation: Rotation | None  # B in the world; None when only gravity is known (or the file's)
    mech: Mechanism  # the bench's mechanism under that gravity
    physics: BenchPhysics
    balances: tuple[Balance, ...]  # one per load step


class SimulatedBench:
    """Spring-stretch sensors on every cable: noise (m, 1 sigma), then quantisation to counts.

    A device clock ticks at ``rate_hz``; each tick is one frame. Statically, balances are solved once
    per load step (and once per load set by hand), so a tick costs only the noise (drawn in blocks)
    and the rounding; with ``damping_n_s_per_m`` the bench moves instead (``dynamics``), one
    integration step per tick, and load steps ring or creep.

    With ``orientations`` the static bench turns like an instrument on a robot arm: its balances are
    solved at construction for every (orientation, load step), and each tick takes the pair of its
    device time t = seq / rate_hz.
    """

    def __init__(
        self,
        mech: Mechanism,
        schedule: LoadSchedule,
        rate_hz: float = 1000.0,
        noise_m: float = 1e-6,
        scale: ChannelScale | None = None,
        seed: int | None = 0,
        damping_n_s_per_m: float | None = None,
        stiffness_scale: float = 1.0,
        mass_scale: float = 1.0,
        com_offset_m: np.ndarray | None = None,
        orientations: OrientationSchedule | None = None,
    ) -> None:
        if mech.motors is not None and damping_n_s_per_m is None:
            damping_n_s_per_m = MOTOR_BENCH_DAMPING  # motors move A: the bench has dynamics
        if orientations is not None and damping_n_s_per_m is not None:
            raise ValueError(f"{NO_DYNAMICS}, or without orientations")
        # The bench may differ from the file: model errors that calibration must find. Springs S
        # times stiffer; A's mass S times the file's; its centre of mass moved (m, A frame).
        if stiffness_scale != 1.0:
            mech = dataclasses.replace(mech, k_spring=mech.k_spring * stiffness_scale)
        if mass_scale != 1.0:
            mech = dataclasses.replace(mech, mass_kg=mech.mass_kg * mass_scale)
        if com_offset_m is not None and np.any(com_offset_m):
            xyz = mech.vector3(np.asarray(com_offset_m, float).tolist(), "the simulated centre of mass's offset (m)")
            offset = np.asarray(xyz, dtype=np.float64)
            mech = dataclasses.replace(mech, com=mech.com + offset[: mech.dim])
        self.schedule, self.rate_hz, self.orientations = schedule, rate_hz, orientations
        self._base, self._dim = mech, mech.dim
        self._file_gravity = np.asarray(mech.vector3(mech.gravity.tolist(), "the file's gravity"), dtype=np.float64)
        self.noise_m, self.scale = noise_m, scale or ChannelScale()
        self._rng = np.random.default_rng(seed)
        self._noise = np.empty((0, mech.n_cables))
        self._noise_at = 0
        self._inv_scale = 1.0 / self.scale.scale
        if orientations is None:
            poses: tuple[_Pose, ...] = (self._pose(self._file_gravity, None),)
        else:  # one solve per gravity: turns about the vertical share it
            solved: dict[tuple[float, ...], _Pose] = {}
            turned = []
            for step in orientations.steps:
                g = gravity_in(step.rotation, mech.planar)
                key = tuple((np.round(g, 9) + 0.0).tolist())
                if key not in solved:
                    solved[key] = self._pose(g, step.rotation)
                turned.append(dataclasses.replace(solved[key], gravity=g, rotation=step.rotation))
            poses = tuple(turned)
        self.seq = 0
        # One reference each, swapped whole; an orientation's index is valid in both (a bench with
        # a schedule is never turned by hand; one without has one pose).
        self._poses = poses
        self._override: tuple[np.ndarray, tuple[Balance, ...]] | None = None  # a balance per pose
        self.dynamics = Dynamics(mech, damping_n_s_per_m) if damping_n_s_per_m is not None else None
        # The motors of an actuated mechanism (the drives' side: simulated_hw.motors), stepped at each tick.
        self.motors = SimulatedMotors(mech.motors) if mech.motors is not None else None
        # The host's monotonic time of tick 0, when a driver paces the bench in real time (SimDriver):
        # each tick's motors then step at the time the tick stands for. None: at the host's now.
        self.clock_origin: float | None = None
        if self.dynamics is not None:  # swapped whole after each step, so that a reader gets one sample's
            angles = None if self.motors is None else self.motors.angles.copy()
            self._truth = Truth(self.dynamics.tip.copy(), self.dynamics.tensions.copy(), angles, -1)

    def _pose(self, gravity: np.ndarray, rotation: Rotation | None) -> _Pose:
        """The bench under gravity (m/s^2, B frame, 3), its load schedule's balances solved."""
        mech = dataclasses.replace(self._base, gravity=np.asarray(gravity, np.float64)[: self._dim].copy())
        physics = BenchPhysics(mech)
        balances = tuple(physics.balance(step.force) for step in self.schedule.steps)
        return _Pose(np.asarray(gravity, np.float64).copy(), rotation, mech, physics, balances)

    def _pose_index(self, t: float) -> int:
        return 0 if self.orientations is None else self.orientations.index_at(t)

    def _now(self) -> _Pose:
        return self._poses[self._pose_index(self.seq / self.rate_hz)]

    @property
    def mech(self) -> Mechanism:
        """The bench's mechanism as it is now: the file's, with the model errors, under the present gravity."""
        return self._now().mech

    @property
    def physics(self) -> BenchPhysics:
        """The bench's statics under the present gravity."""
        return self._now().physics

    @property
    def gravity(self) -> np.ndarray:
        """Gravity as the bench has it now (at the present tick), m/s^2, B frame, 3 numbers."""
        return self.gravity_at(self.seq / self.rate_hz)

    def gravity_at(self, t: float) -> np.ndarray:
        """Gravity in B at device time t (s): m/s^2, 3 numbers (planar: z = 0). The orientation
        schedule's; without one, the file's, or the one the bench was turned to."""
        return self._poses[self._pose_index(t)].gravity.copy()

    def rotation_at(self, t: float) -> list[float] | None:
        """B's orientation in the world at device time t (s), as a quaternion [x, y, z, w]; None when
        the bench has no orientation schedule and was not turned by a rotation (set_rotation)."""
        rotation = self._poses[self._pose_index(t)].rotation
        return None if rotation is None else [float(q) for q in rotation.as_quat()]

    def set_gravity(self, gravity: np.ndarray | None) -> None:
        """Turn the bench: gravity in B (m/s^2) in place of the file's, or None to go back to it. The
        static bench finds its balances under the new gravity (the schedule's, and a load set by
        hand), and goes to them at the next tick; the bench with dynamics cannot be turned yet, and
        one with an orientation schedule follows it."""
        self._refuse_turning()
        g = self._file_gravity if gravity is None else np.asarray(gravity, float)
        xyz = np.asarray(self._base.vector3(g.tolist(), "gravity (m/s^2, B frame)"), dtype=np.float64)
        self._turn(self._pose(xyz, None))

    def set_rotation(self, rotation: Rotation | Sequence[float] | None) -> None:
        """Turn the bench to an orientation of B in the world (a scipy Rotation, or a quaternion
        [x, y, z, w]), or None to go back to the file's gravity: as set_gravity, with gravity
        R.inv() (0, 0, -9.80665) m/s^2 in B (planar: its z dropped), and rotation_at knows it."""
        self._refuse_turning()
        if rotation is None:
            self._turn(self._pose(self._file_gravity, None))
            return
        if not isinstance(rotation, Rotation):
            q = np.asarray(rotation, dtype=float)
            if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.any(q):
                raise ValueError(f"a rotation {q.tolist()}: give a scipy Rotation or 4 finite numbers [x, y, z, w]")
            rotation = Rotation.from_quat(q)
        self._turn(self._pose(gravity_in(rotation, self._base.planar), rotation))

    def _refuse_turning(self) -> None:
        if self.orientations is not None:
            raise ValueError(
                "the simulated bench follows its orientation schedule: it cannot be turned by hand"
                " (run it without orientations to turn it)"
            )
        if self.dynamics is not None:
            raise ValueError(NO_DYNAMICS)

    def _turn(self, pose: _Pose) -> None:
        held = self._override
        override = None if held is None else (held[0], (pose.physics.balance(held[0]),))
        # Each reference swapped whole: a tick sees the old bench or the new one (at most one tick a mix
        # of the schedule's new balances and an old load set by hand).
        self._poses = (pose,)
        self._override = override

    def set_load(self, force: np.ndarray | None) -> None:
        """Hang a load at P (N, B frame; 3 numbers) in place of the schedule's, or None to go back to
        it. Solved here under every orientation (once per gravity), not at every tick."""
        if force is None:
            self._override = None
            return
        force = np.asarray(force, dtype=float)
        solved: dict[int, Balance] = {}
        balances = []
        for pose in self._poses:
            if id(pose.physics) not in solved:
                solved[id(pose.physics)] = pose.physics.balance(force)
            balances.append(solved[id(pose.physics)])
        self._override = (force, tuple(balances))

    def balance_at(self, t: float) -> Balance:
        """The bench's balance at device time t (s): the load's (the schedule's or set by hand) under
        the orientation's gravity."""
        poses, override = self._poses, self._override
        j = self._pose_index(t)
        if override is not None:
            return override[1][j]
        return poses[j].balances[self.schedule.index_at(t)]

    def load_at(self, t: float) -> np.ndarray:
        override = self._override
        return override[0] if override is not None else self.schedule.force_at(t)

    def hung_load(self) -> np.ndarray:
        """The load hung at P at the device's present tick (N, B frame)."""
        return self.load_at(self.seq / self.rate_hz)

    def override(self) -> np.ndarray | None:
        """The load set by hand (set_load), or None while the schedule runs."""
        override = self._override
        return None if override is None else override[0].copy()

    def truth(self) -> Truth:
        """The bench at its newest sample: P in B (m), each cable's elastic tension (N), each motor's
        angle (rad, or None) and that sample's number (-1: none yet), taken together."""
        if self.dynamics is not None:
            return self._truth
        seq = self.seq - 1
        balance = self.balance_at(max(seq, 0) / self.rate_hz)
        return Truth(balance.tip.copy(), balance.tensions.copy(), None, seq)

    def measure(self) -> tuple[int, float, np.ndarray]:
        """The next tick of the device clock: (sequence number, time s, noisy spring stretch m)."""
        seq, t = self.seq, self.seq / self.rate_hz
        if self.dynamics is not None:
            if self.motors is not None:  # the drives move first, under the tensions they last felt
                at = None if self.clock_origin is None else self.clock_origin + t
                self.motors.step(1.0 / self.rate_hz, self.dynamics.tensions, at)
                self.dynamics.winding = self.motors.winding()
                self.dynamics.winding_rate = self.motors.radius * self.motors.velocities / self.motors.gear
            stretch, _ = self.dynamics.step(1.0 / self.rate_hz, self.load_at(t)[: self._dim])
            # No copies: the dynamics and the motors make new arrays at each step (never in place).
            motors = None if self.motors is None else self.motors.angles
            self._truth = Truth(self.dynamics.tip, self.dynamics.tensions, motors, seq)
        else:
            stretch = self.balance_at(t).spring_stretch
        if self.noise_m:
            if self._noise_at == len(self._noise):
                self._noise = self._rng.normal(0.0, self.noise_m, (NOISE_BLOCK, len(stretch)))
                self._noise_at = 0
            stretch = stretch + self._noise[self._noise_at]
            self._noise_at += 1
        self.seq += 1
        return seq, t, stretch

    def tick(self) -> Frame:
        """The next serial frame of the device clock."""
        seq, t, stretch = self.measure()
        counts = np.rint((stretch - self.scale.offset) * self._inv_scale)
        status = 0
        if not -COUNT_LIMIT <= counts.min() <= counts.max() <= COUNT_LIMIT:  # NaN too
            status = int(Status.SATURATED)
            counts = np.clip(np.nan_to_num(counts), -COUNT_LIMIT, COUNT_LIMIT)
        return Frame(seq, round(t * 1e6), status, counts.astype(np.int64))
