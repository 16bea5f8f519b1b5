"""The motor drives' seam: what the actuation controller asks of any set of drives (the simulator's
in this process, or CANopen CiA 402 drives on a CAN bus), one drive per cable in cable order.

Angles are the motors' shaft angles (rad; a positive angle pays cable out), torques the motors'
loads (N m). ``command`` is a cyclic synchronous position target: each drive runs its own position
loop toward it. A disabled drive holds its shaft (brake or zero-velocity hold) and ignores targets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from estimators.mechanism import Mechanism
from simulated_hw.motors import COUNTS_PER_REV, SimulatedMotors


@dataclass(frozen=True, slots=True)
class DriveState:
    """The drives as last read: angles (rad), velocities (rad/s), torques (N m), one per cable."""

    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    torque_nm: np.ndarray
    enabled: bool  # every drive in operation (following its target)
    fault: str = ""  # why a drive is in fault; "" when none is
    # rad, 1 sigma: how well the angles are known at the time asked, beyond their count (drives read
    # between their samples: CANopen's TPDOs); None: to their count
    position_sigma_rad: np.ndarray | None = None


def winding_resolution_m(mech: Mechanism, counts_per_rev: int) -> np.ndarray:
    """One encoder count as cable paid out (m, per cable): r 2 pi / (G counts). The estimator adds it
    to each spring's resolution, since a cable's length is its winding plus its spring's stretch."""
    assert mech.motors is not None
    return np.array([m.pulley_radius_m * 2.0 * np.pi / (m.gear_ratio * counts_per_rev) for m in mech.motors])


class Drives(Protocol):
    """One drive per cable, in cable order."""

    @property
    def n(self) -> int: ...

    @property
    def label(self) -> str:
        """What the drives are and where, for people (REST's status)."""
        ...

    @property
    def latency_s(self) -> float:
        """How long after ``command`` a target reaches the shafts, beyond the drives' own following (s)."""
        ...

    def enable(self) -> None:
        """Bring every drive to operation enabled, its target where its shaft is."""

    def disable(self) -> None:
        """Every drive stops following its target and holds its shaft, at once."""

    def command(self, position_rad: np.ndarray, at: float | None = None) -> None:
        """The next target angle of each drive (rad), for the time ``at`` (the host's unix clock:
        the reading it was made from; None: now)."""

    def state(self, at: float | None = None) -> DriveState:
        """The drives' state, their angles at the time ``at`` (the host's unix clock: the time a
        reading's springs were sampled, so that its winding and its stretch are of one moment;
        None: now)."""

    def close(self) -> None:
        """Disable, and let go of the transport."""


class SimulatedDrives:
    """The simulated bench's motors (``simulated_hw.motors``) as drives, in this process."""

    def __init__(self, motors: SimulatedMotors) -> None:
        self._m = motors

    @property
    def n(self) -> int:
        return self._m.n

    @property
    def label(self) -> str:
        return "the simulator's motors, called in this process"

    @property
    def latency_s(self) -> float:
        return 0.0  # taken at the bench's next step

    def enable(self) -> None:
        self._m.enable()

    def disable(self) -> None:
        self._m.disable()

    def command(self, position_rad: np.ndarray, at: float | None = None) -> None:
        self._m.command(position_rad)

    def state(self, at: float | None = None) -> DriveState:
        """The motors as the bench's last tick left them: in this process the bench ticks for the
        sample being read, so they are at that sample's time whatever ``at`` says."""
        m = self._m
        limited = [i for i, x in enumerate(m.torque_limited) if x]
        return DriveState(
            m.encoder_counts() * (2.0 * np.pi / COUNTS_PER_REV),
            m.velocities.copy(),
            m.torques.copy(),
            m.enabled,
            "" if not limited else f"motor {limited[0]} over its torque limit",
        )

    def close(self) -> None:
        self._m.disable()
