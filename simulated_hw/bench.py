"""The simulated bench as a device: at each tick, the spring sensors' counts under the current load."""

from __future__ import annotations

import dataclasses

import numpy as np

from drivers.base import ChannelScale, Status
from drivers.serial.codec import Frame
from estimators.mechanism import Mechanism
from simulated_hw.dynamics import Dynamics
from simulated_hw.physics import Balance, BenchPhysics
from simulated_hw.schedule import LoadSchedule

COUNT_LIMIT = 2**31 - 1
NOISE_BLOCK = 1024  # noise drawn this many ticks at a time: the same numbers as one draw a tick


class SimulatedBench:
    """Spring-stretch sensors on every cable: noise (m, 1 sigma), then quantisation to counts.

    A device clock ticks at ``rate_hz``; each tick is one frame. Statically, balances are solved once
    per load step (and once per load set by hand), so a tick costs only the noise (drawn in blocks)
    and the rounding; with ``damping_n_s_per_m`` the bench moves instead (``dynamics``), one
    integration step per tick, and load steps ring or creep.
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
    ) -> None:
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
        self.mech, self.schedule, self.rate_hz = mech, schedule, rate_hz
        self._file_gravity = np.asarray(mech.gravity, float).copy()
        self.noise_m, self.scale = noise_m, scale or ChannelScale()
        self.physics = BenchPhysics(mech)
        self._rng = np.random.default_rng(seed)
        self._noise = np.empty((0, mech.n_cables))
        self._noise_at = 0
        self._inv_scale = 1.0 / self.scale.scale
        self._balances: dict[int, Balance] = {}
        for i, step in enumerate(schedule.steps):
            self._balances[i] = self.physics.balance(step.force)
        self.seq = 0
        self._override: tuple[np.ndarray, Balance] | None = None  # one reference: swapped atomically
        self.dynamics = Dynamics(mech, damping_n_s_per_m) if damping_n_s_per_m is not None else None

    @property
    def gravity(self) -> np.ndarray:
        """Gravity as the bench has it now, m/s^2, B frame (the file's until turned)."""
        return np.asarray(self.mech.gravity, float).copy()

    def set_gravity(self, gravity: np.ndarray | None) -> None:
        """Turn the bench: gravity in B (m/s^2) in place of the file's, or None to go back to it. The
        static bench finds its balances under the new gravity (the schedule's, and a load set by
        hand), and goes to them at the next tick; the bench with dynamics cannot be turned yet."""
        if self.dynamics is not None:
            raise ValueError("the simulated bench with dynamics cannot be turned yet: run it without --sim-damping")
        g = self._file_gravity if gravity is None else np.asarray(gravity, float)
        xyz = np.asarray(self.mech.vector3(g.tolist(), "gravity (m/s^2, B frame)"), dtype=np.float64)
        mech = dataclasses.replace(self.mech, gravity=xyz[: self.mech.dim])
        physics = BenchPhysics(mech)
        balances = {i: physics.balance(step.force) for i, step in enumerate(self.schedule.steps)}
        held = self._override
        # Each reference swapped whole: a tick sees the old bench or the new one (at most one tick a mix
        # of the schedule's new balances and an old load set by hand).
        self._balances, self.physics, self.mech = balances, physics, mech
        self._override = None if held is None else (held[0], physics.balance(held[0]))

    def set_load(self, force: np.ndarray | None) -> None:
        """Hang a load at P (N, B frame; 3 numbers) in place of the schedule's, or None to go back to it."""
        if force is None:
            self._override = None
            return
        force = np.asarray(force, dtype=float)
        self._override = (force, self.physics.balance(force))  # solved once here, not at every tick

    def balance_at(self, t: float) -> Balance:
        if (override := self._override) is not None:
            return override[1]
        return self._balances[self.schedule.index_at(t)]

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

    def measure(self) -> tuple[int, float, np.ndarray]:
        """The next tick of the device clock: (sequence number, time s, noisy spring stretch m)."""
        seq, t = self.seq, self.seq / self.rate_hz
        if self.dynamics is not None:
            stretch, _ = self.dynamics.step(1.0 / self.rate_hz, self.load_at(t)[: self.mech.dim])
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
