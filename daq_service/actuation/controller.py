"""The actuation controller: the one owner of the motors' state (enabled, homed, busy, the goal,
the setpoints) and of their safety, stepped by the acquisition loop once a sample.

Data path, top to bottom, each sample (``step``, on the loop's thread, after the estimate):
the drives' state is read (``winding`` gives the estimator each cable's winding); the safety checks
run (a drive's fault, a cable's tension outside its range, a motor's following error, encoders and
springs that disagree, spring sensors that stop being usable: each stops the motors and FAULTs);
the commands that came since the last sample are taken in order; the mode makes the next motor
targets (a hold, a move's trajectory, the newest servo setpoint, the watchdog's hold), and the
drives are sent them.

Commands (``submit``) come from any thread (zenoh's, the web's): each is checked there, a goal
solved there (so that the loop never pays for a solve), and is either refused at once with the
reason (an event too) or queued for the loop. ``disable`` is not queued: it disables the drives at
once from the caller's thread, whatever the loop is doing, and the loop holds from its next sample.

Motion: a ``move_cp`` is a straight line of P (and a slerp of A's orientation) at ``move_speed``,
timed by a minimum-jerk profile; it is solved at ``MOVE_KNOTS`` points when accepted (every one of
them must be reachable, with every cable in range, or the move is refused) and followed by
interpolating the motor angles between them. A ``move_jp`` is a straight line in the motors'
angles. Both are busy until the trajectory is done and the measured position has settled. A
``servo_cp`` or ``servo_jp`` is followed at once, never busy, and held by the watchdog if the next
one does not come within ``watchdog_s``; its targets are followed no faster than ``servo_speed`` of
each motor's top speed (a setpoint that came late is caught up, not jumped to), and one farther
than ``servo_step_rad`` from the present target is refused. The load the springs measure (low-passed) is taken into
each solve, so the motors carry it and P stays where it was sent.

Nothing moves before ``enable`` and ``home``: home drives every motor to its zero (the bench as
sensed: each cable at its preload, the estimator's reference), and only then is ``is_homed`` true.
"""

from __future__ import annotations

import enum
import itertools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import chi2

from daq_service.actuation.drives import Drives, DriveState
from daq_service.actuation.planner import Planner, parse_cp, parse_jp
from drivers.base import DriverError
from estimators.mechanism import Mechanism
from estimators.statics import solve_unloaded_balance

if TYPE_CHECKING:
    from daq_service.reading import Reading

log = logging.getLogger(__name__)
commands_log = logging.getLogger("daq_service.actuation.commands")  # every command taken, with its source
SERVO_LOG_EVERY = 1000  # a stream of servo setpoints: its first, then every 1000th, is logged
REFUSAL_EVERY_S = 1.0  # refused servo setpoints: an event (and a log line) at most this often, with the count

WINDING_TRUSTED_M = 2e-6  # windings known worse than this (1 sigma) neither count toward nor clear a disagreement run
GIVEN_KEPT = 1000  # the targets given, kept for that allowance (1 s at 1 kHz)
SERVO_AHEAD_S = 0.003  # a servo stream is carried on at its rate this long past its newest setpoint ...
SERVO_STEP_MAX_RAD = 3.0  # the servo step limit's most (15 mm of cable on bench II's drums)
SERVO_RATE_GAP_S = 0.02  # ... its rate taken from two setpoints at most this far apart (else none)
MOVE_KNOTS = 50  # a move_cp is solved at this many points along its path when it is accepted
SERVO_DRIFT = 0.002  # each servo_cp's tensions move this fraction toward the middle of the range
# The load the motors carry: the springs' valid readings, low-passed over about 170 samples (1 Hz at 1 kHz).
LOAD_GAIN = 0.006
COMMANDS = ("state_command", "move_cp", "servo_cp", "move_jp", "servo_jp")
STATE_COMMANDS = ("enable", "disable", "home", "pause", "resume")


class State(enum.StrEnum):
    """CRTK operating states of the motors."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


class Refused(ValueError):
    """A command not taken: the reason, in one line."""


@dataclass(frozen=True)
class Safety:
    """The stated limits (SI). Tensions: the mechanism's [actuation] range."""

    watchdog_s: float = 0.1  # no servo setpoint for this long: hold
    following_error_rad: float = 1.0  # a motor this far from its target: FAULT (5 mm of cable on bench II)
    disagreement_false_alarm: float = 1e-6  # the lengths' chi-square beyond this test's (encoders + springs) ...
    disagreement_samples: int = 20  # ... for this many samples in a row: FAULT
    unusable_samples: int = 20  # spring sensors unusable this many samples in a row: FAULT
    # A servo setpoint further (any motor) from the present target than this is refused. None: as
    # far as the servo follows in the watchdog's time (servo_speed x top speed x watchdog_s; 3 rad
    # on bench II's motors), so that a stream whose gaps the watchdog lets by is not refused, and
    # SERVO_STEP_MAX_RAD at most whatever the watchdog.
    servo_step_rad: float | None = None
    servo_speed: float = 0.5  # servo targets are followed no faster than this fraction of each motor's top speed
    move_speed_m_s: float = 5e-3  # a move_cp's P, at its fastest
    move_joint_speed: float = 0.25  # a move's (and home's) fastest motor, as a fraction of each motor's top speed
    settle_m: float = 2e-6  # a move is done once P is this near its goal ...
    settle_rad: float = 2e-3  # ... and each motor this near its target (move_jp, home)
    settle_s: float = 1.0  # a move not settled this long after its trajectory ends: done anyway, with an event


@dataclass
class _Trajectory:
    """Motor angles at knots in time (s from its start): interpolated linearly between them."""

    times: np.ndarray
    angles: np.ndarray  # (knots, n)
    cp: tuple[np.ndarray, Rotation] | None  # the goal of P and A (move_cp), for the setpoint and the settling
    kind: str
    points: np.ndarray | None = None  # (knots, 3) P along a move_cp's path, m
    quats: np.ndarray | None = None  # (knots, 4) A's orientation along it
    started: float = math.nan  # the device time of its first sample

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def at(self, t: float) -> np.ndarray:
        return _interp_rows(self.times, self.angles, t)


def _interp_rows(times: np.ndarray, rows: np.ndarray, t: float) -> np.ndarray:
    """Rows (knots, m) at time t, linear between knots and held beyond the ends: one search a
    sample, not one np.interp a column (this runs in the loop, each sample of a move)."""
    k = int(np.searchsorted(times, t))
    if k <= 0:
        return rows[0].copy()
    if k >= len(times):
        return rows[-1].copy()
    w = (t - times[k - 1]) / (times[k] - times[k - 1])
    return rows[k - 1] + w * (rows[k] - rows[k - 1])


def minimum_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on s in [0, 1]: at rest at both ends."""
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


class Actuator:
    """The motors of one mechanism, their commands and their safety."""

    def __init__(
        self,
        mech: Mechanism,
        drives: Drives,
        safety: Safety | None = None,
        on_event: Callable[[dict[str, Any]], None] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.planner = Planner(mech)  # refuses a mechanism without motors
        self._clock = clock  # the host's unix clock, which the samples' times are on (a test may give the bench's)
        self.mech, self.drives = mech, drives
        assert mech.motors is not None
        self.safety = safety or Safety()
        self.on_event = on_event
        self._r = np.array([m.pulley_radius_m for m in mech.motors])
        self._gear = np.array([m.gear_ratio for m in mech.motors])
        self._speed = np.array([m.speed_max_rad_s for m in mech.motors])
        self._lo = np.array([m.angle_min_rad for m in mech.motors])
        self._hi = np.array([m.angle_max_rad for m in mech.motors])
        self.t_min, self.t_max = self.planner.t_min, self.planner.t_max
        s = self.safety
        self._servo_step = (
            np.minimum(s.servo_speed * self._speed * s.watchdog_s, SERVO_STEP_MAX_RAD)
            if s.servo_step_rad is None
            else np.full(mech.n_cables, s.servo_step_rad)
        )
        redundancy = mech.n_cables - mech.dof
        self._chi2_limit = float(chi2.isf(self.safety.disagreement_false_alarm, redundancy)) if redundancy else math.inf
        self._mid = np.full(mech.n_cables, (self.t_min + self.t_max) / 2)
        self._plan: np.ndarray | None = None  # N, the last solve's tensions (None: as measured)
        self._measured_tensions = mech.preload.copy()
        # P and A at home (every motor at its zero): the mechanism's unloaded balance under its
        # gravity, the estimator's reference; a move_cp after home starts from there.
        model = self.planner.model
        p, S = solve_unloaded_balance(model)
        self._home_cp = (model.tip(p, S), Rotation.from_matrix(S).as_quat())
        n = mech.n_cables
        # Owned by the loop's thread (read by others as whole references).
        self.state = State.DISABLED
        self.fault = ""
        self.homed = False
        self.busy = False
        self.mode = "hold"
        self.target = np.zeros(n)  # rad, the drives' last target
        self.setpoint_cp: tuple[np.ndarray, np.ndarray] | None = None  # (P m, quaternion) of the last cp goal
        self.drive_state: DriveState = drives.state()
        self.load = np.zeros(3)  # N at P, B frame: the springs' valid readings, low-passed
        self.cycles = 0
        self._seq = -1  # the sample of the newest control cycle (events say it)
        self._trajectory: _Trajectory | None = None
        self._settle_since: float | None = None
        self._servo: np.ndarray | None = None  # the newest servo target (rad)
        self._servo_at = 0.0  # host monotonic time it came
        self._servo_t = 0.0  # device time (s) of the cycle that took it
        self._servo_rate = np.zeros(mech.n_cables)  # rad/s, the stream's between its last two cycles' setpoints
        self._servo_dt = 0.0  # s between those two cycles (0: no rate)
        self._servo_base = np.zeros(mech.n_cables)  # the earlier cycle's setpoint
        self._disagree = 0
        self._unusable = 0
        self._measured_tip: np.ndarray | None = None  # P, m, B frame: the newest valid reading's
        self._measured_q = np.array([0.0, 0.0, 0.0, 1.0])
        self._commands: deque[tuple[str, Any, str]] = deque()
        self._last_t: float | None = None  # the device time of the last control cycle
        self._servos = 0  # servo setpoints taken
        self._refusals = 0  # servo setpoints refused since the last said
        self._refusal_said = -math.inf
        self._lock = threading.Lock()  # one command checked at a time
        self._stopping = False  # a disable or halt is queued (set by any thread, cleared by the loop's)
        self._disable_seq = -1  # the cycle before the newest disable came
        self._hold_goal: np.ndarray | None = None  # after the watchdog: the newest setpoint, reached then held
        self._sample_at = math.nan  # the host's unix time this sample's springs (and drives) were read for
        self._given: deque[tuple[float, np.ndarray]] = deque(maxlen=GIVEN_KEPT)  # (sample time, target) sent
        # Set when the loop has taken every servo setpoint queued (cleared by each one queued): a
        # stream faster than the loop is solved no faster than the loop takes it (Dispatch waits).
        self.servo_taken = threading.Event()
        self.servo_taken.set()

    # --- What the loop and every consumer read -------------------------------------------------

    def winding(self) -> np.ndarray:
        """Cable each motor has paid out from its zero (m), from the encoders: r theta / G."""
        return self._r * self.drive_state.position_rad / self._gear

    def winding_sigma(self) -> np.ndarray | None:
        """How well ``winding`` is known beyond the encoders' count (m, 1 sigma; None: to the count)."""
        sigma = self.drive_state.position_sigma_rad
        return None if sigma is None else self._r * sigma / self._gear

    def status(self) -> dict[str, Any]:
        """Everything REST shows, JSON-safe: the streams' messages (``setpoints``, ``motors_message``) as lists."""
        setpoint_js, setpoint_cp = self.setpoints()
        return {
            "state": self.state.value,
            "fault": self.fault,
            "is_homed": self.homed,
            "is_busy": self.busy,
            "mode": self.mode,
            "setpoint_js": _listed(setpoint_js),
            "setpoint_cp": None if setpoint_cp is None else _listed(setpoint_cp),
            "motors": {**_listed(self.motors_message()), "enabled": self.drive_state.enabled},
            "drives": self.drives.label,
            "tension_range_n": [self.t_min, self.t_max],
            "watchdog_s": self.safety.watchdog_s,
        }

    # --- Commands, from any thread --------------------------------------------------------------

    def submit(self, command: str, payload: Any, source: str) -> None:
        """Check one CRTK command and queue it for the loop, or refuse it (``Refused``, and an event)."""
        try:
            with self._lock:
                self._submit(command, payload, source)
        except Refused as exc:
            if not command.startswith("servo_"):
                commands_log.warning("refused %s from %s: %s", command, source, exc)
                self._event("refused", command=command, source=source, reason=str(exc))
                raise
            # A console refused at 1 kHz must flood neither the log nor the events: the first of a
            # run, then one a second with the count since the last one said.
            self._refusals += 1
            now = time.monotonic()
            if now - self._refusal_said >= REFUSAL_EVERY_S:
                commands_log.warning(
                    "refused %s from %s (%d since the last said): %s", command, source, self._refusals, exc
                )
                self._event("refused", command=command, source=source, reason=str(exc), count=self._refusals)
                self._refusal_said, self._refusals = now, 0
            raise
        if command.startswith("servo_"):
            self._servos += 1
            if self._servos % SERVO_LOG_EVERY != 1:
                return
            commands_log.info(
                "accepted %s from %s (setpoint %d of this service): %s", command, source, self._servos, payload
            )
            return
        commands_log.info("accepted %s from %s: %s", command, source, payload)

    def _submit(self, command: str, payload: Any, source: str) -> None:
        if command == "state_command":
            what = payload.get("command") if isinstance(payload, dict) else None
            if what not in STATE_COMMANDS:
                raise Refused(f'state_command {payload!r}: give {{"command": one of {", ".join(STATE_COMMANDS)}}}')
            if what == "disable":
                self.disable(source)
                return
            self._commands.append((what, None, source))
            return
        if command not in COMMANDS:
            raise Refused(f"unknown command {command!r}: one of {', '.join(COMMANDS)}")
        if self.state is not State.ENABLED:
            raise Refused(f"{command}: the motors are {self.state.value}" + (f" ({self.fault})" if self.fault else ""))
        if not self.homed:
            raise Refused(f"{command}: the motors are not homed: send state_command home first")
        try:
            if command in ("move_jp", "servo_jp"):
                angles = parse_jp(payload, self.mech.n_cables)
                beyond = np.flatnonzero((angles < self._lo) | (angles > self._hi))
                if beyond.size:
                    i = int(beyond[0])
                    raise Refused(
                        f"{command}: motor of cable {self.mech.cable_names[i]} to {angles[i]:.4g} rad, beyond its "
                        f"travel [{self._lo[i]:g}, {self._hi[i]:g}] rad"
                    )
                self._check_step(command, angles)
                if command == "servo_jp":
                    self.servo_taken.clear()
                self._commands.append((command, angles, source))
                return
            position, rotation, quat = parse_cp(payload)
        except ValueError as exc:
            if isinstance(exc, Refused):
                raise
            raise Refused(f"{command}: {exc}") from None
        load = self.load.copy()
        plan = self._measured_tensions.copy() if self._plan is None else self._plan
        if command == "servo_cp":  # the tensions drift toward the middle of the range, setpoint by setpoint
            sol = self.planner.solve(position, rotation, load, plan + SERVO_DRIFT * (self._mid - plan))
            if sol.angles is None:
                raise Refused(f"servo_cp to {_mm(position)}: {sol.reason}")
            self._check_step(command, sol.angles)
            self._plan = sol.tensions
            self.servo_taken.clear()
            self._commands.append((command, (sol.angles, position, quat), source))
            return
        self._commands.append((command, self._plan_cp(position, rotation, load, plan), source))

    def _check_step(self, command: str, angles: np.ndarray) -> None:
        """Servo setpoints are a continuous stream: one far from where the motors are sent now (a
        console's jump, or a stream resumed after the watchdog held) is refused, never followed."""
        if not command.startswith("servo_"):
            return
        step = np.abs(angles - self.target)
        beyond = np.flatnonzero(step > self._servo_step)
        if beyond.size:
            i = int(beyond[np.argmax(step[beyond])])
            raise Refused(
                f"{command}: cable {self.mech.cable_names[i]}'s motor {step[i]:.3g} rad from its present setpoint, "
                f"beyond {self._servo_step[i]:.3g} rad a setpoint: servo setpoints must be continuous; "
                "use move_cp or move_jp to get there"
            )

    def _plan_cp(self, position: np.ndarray, rotation: np.ndarray, load: np.ndarray, plan: np.ndarray) -> _Trajectory:
        """A move_cp from the present setpoint, solved at every knot (each must be reachable)."""
        start_p, start_q = self._cp_now()
        goal_q = Rotation.from_matrix(rotation)
        distance = float(np.linalg.norm(position - start_p))
        turn = float((start_q.inv() * goal_q).magnitude()) * self.mech.size_m  # a turn as the arc at A's size
        duration = max(max(distance, turn) / self.safety.move_speed_m_s * 1.875, 0.05)  # 1.875: min-jerk's peak
        s = minimum_jerk(np.linspace(0.0, 1.0, MOVE_KNOTS))
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([start_q, goal_q]))
        angles = np.empty((MOVE_KNOTS, self.mech.n_cables))
        points = start_p + s[:, None] * (position - start_p)
        turns = slerp(s)
        tensions = np.empty_like(angles)
        for k, (sk, p, rot) in enumerate(zip(s, points, turns.as_matrix(), strict=True)):
            # From the tensions there are to the middle of the range, along the same profile.
            sol = self.planner.solve(p, rot, load, (1.0 - sk) * plan + sk * self._mid)
            if sol.angles is None:
                where = "the goal" if k == MOVE_KNOTS - 1 else f"{sk * 100:.0f} % of the way, at {_mm(p)}"
                raise Refused(f"move_cp to {_mm(position)}: {where}: {sol.reason}")
            angles[k] = sol.angles
            assert sol.tensions is not None
            tensions[k] = sol.tensions
        self._plan = tensions[-1]
        # From where the motors are sent now, not from the model's start: the difference (the
        # tensions' redistribution when the last setpoint was not this model's, as after home)
        # fades out along the same profile.
        angles += (1.0 - s)[:, None] * (self.target - angles[0])
        # No motor faster than a move_jp's: a short move of P that redistributes the tensions (the
        # springs' stretch is cable too) takes as long as the motors need.
        travel = np.sum(np.abs(np.diff(angles, axis=0)), axis=0)
        duration = max(duration, float(np.max(travel / (self.safety.move_joint_speed * self._speed))) * 1.875)
        times = np.linspace(0.0, duration, MOVE_KNOTS)
        return _Trajectory(times, angles, (position, goal_q), "move_cp", points, turns.as_quat())

    def _cp_now(self) -> tuple[np.ndarray, Rotation]:
        """Where a move_cp starts: the last cp setpoint, else the tip as measured (upright)."""
        cp = self.setpoint_cp
        if cp is not None:
            return cp[0].copy(), Rotation.from_quat(cp[1])
        tip = self._measured_tip
        if tip is None:
            raise Refused("move_cp: no valid reading of the tip yet to start from")
        return tip.copy(), Rotation.from_quat(self._measured_q)

    def refuse(self, command: str, source: str, reason: str) -> None:
        """A command refused before it could be read (a body that is not JSON): its event."""
        self._event("refused", command=command, source=source, reason=reason)

    def motors_message(self) -> dict[str, Any]:
        """The motors for measured_js (numpy arrays, as the wire's encoder takes them)."""
        ds = self.drive_state
        return {"position": ds.position_rad, "velocity": ds.velocity_rad_s, "effort": ds.torque_nm}

    def setpoints(self) -> tuple[dict[str, Any], dict[str, Any] | None]:
        """(setpoint_js, setpoint_cp): the drives' targets (rad), and P's and A's goal now (None: none)."""
        cp = self.setpoint_cp
        js = {"position": self.target}
        return js, None if cp is None else {"position": cp[0], "orientation": cp[1]}

    def disable(self, source: str = "local") -> None:
        """Disable the drives now, from this thread; the loop holds from its next sample (queued
        behind what came before it, so that an enable sent earlier cannot undo it)."""
        self._disable_seq = self._seq  # the last cycle before it came: the "disabled" event says it
        self._commands.append(("disable", None, source))  # first: the loop's _stop clears _stopping
        self._stopping = True  # the drives are off on purpose: not a fault of theirs
        commands_log.info("disable from %s", source)
        self._disable_drives_now()

    def halt(self, reason: str) -> None:
        """Stop the motors now, from this thread, and FAULT with ``reason`` at the loop's next sample
        (the acquisition's own fault, or its end)."""
        self._commands.append(("fault", reason, "service"))
        self._stopping = True
        self._disable_drives_now()
        if self.state is not State.FAULT:
            self.state, self.fault, self.busy = State.FAULT, reason, False  # said at once: no sample may come
        log.error("motors stopped: %s", reason)

    def _disable_drives_now(self) -> None:
        """The drives disabled from the caller's thread, a stop already queued: a disable they do not
        confirm is said here, and the loop's _stop tries again and FAULTs saying so."""
        try:
            self.drives.disable()
        except DriverError as exc:
            log.error("motors: the drives did not confirm their disable: %s", exc)

    # --- The loop's step ---------------------------------------------------------------------------

    def read_drives(self, at: float | None = None) -> None:
        """The drives' state for this sample (before the estimate: its winding), at the time ``at``
        its springs were sampled (the host's unix clock; None: now)."""
        self.drive_state = self.drives.state(at)
        self._sample_at = self._clock() if at is None else at

    def step(self, reading: Reading) -> None:
        """One control cycle at one sample, on the loop's thread."""
        self.cycles += 1
        self._seq = reading.seq
        now_device = reading.sample.t_device
        e = reading.estimate
        if not reading.sample.status.unusable:
            self._measured_tensions = e.tensions
        if reading.valid:
            self._measured_tip, self._measured_q = e.position.copy(), e.orientation.copy()
            self.load += LOAD_GAIN * (reading.force - self.load)
        if self.state in (State.ENABLED, State.PAUSED):
            self._check(reading)
        while self._commands:
            self._apply(*self._commands.popleft(), now_device)
        self.servo_taken.set()
        if self.state is State.ENABLED:
            self._follow(reading, now_device)
        elif self.state is State.PAUSED:
            self.drives.command(self.target, self._sample_at)

    def _check(self, reading: Reading) -> None:
        if self._stopping:  # a disable or a halt is queued: it says why the drives are off
            return
        ds, s, e = self.drive_state, self.safety, reading.estimate
        names = self.mech.cable_names
        if ds.fault:
            return self._fault(f"drive fault: {ds.fault}")
        if not ds.enabled:
            return self._fault("a drive left operation enabled on its own")
        if reading.sample.status.unusable:
            self._unusable += 1
            if self._unusable >= s.unusable_samples:
                self._fault(f"the spring sensors have been unusable for {self._unusable} samples ({reading.reason})")
            return
        self._unusable = 0
        low, high = np.flatnonzero(e.tensions < self.t_min), np.flatnonzero(e.tensions > self.t_max)
        if low.size:
            i = int(low[0])
            return self._fault(f"cable {names[i]} at {e.tensions[i]:.3g} N, below its minimum {self.t_min:g} N")
        if high.size:
            i = int(high[0])
            return self._fault(f"cable {names[i]} at {e.tensions[i]:.3g} N, above its maximum {self.t_max:g} N")
        lag = np.abs(ds.position_rad - self.target)
        if np.any(lag > s.following_error_rad) and np.any(lag > (allowed := self._following_allowance())):
            i = int(np.argmax(lag - allowed))
            return self._fault(
                f"motor of cable {names[i]} {lag[i]:.3g} rad from its target (following error beyond "
                f"{s.following_error_rad:g} rad, {allowed[i]:.3g} rad with the targets given since the "
                "drives could have taken them)"
            )
        if e.chi2 > self._chi2_limit:  # NaN (no redundancy, or no estimate) never faults here
            self._disagree += 1
            if self._disagree >= s.disagreement_samples:
                self._fault(
                    f"encoders and springs disagree: the cables' lengths (winding plus stretch) fit no pose of A, "
                    f"chi2 {e.chi2:.3g} above {self._chi2_limit:.3g} for {self._disagree} samples"
                )
        elif (
            not self._windings_uncertain()
        ):  # uncertain windings (drives turning fast between their samples) clear nothing
            self._disagree = 0

    def _windings_uncertain(self) -> bool:
        """The windings known worse than ``WINDING_TRUSTED_M`` now (drives read between their samples)."""
        sigma = self.winding_sigma()
        return sigma is not None and float(np.max(sigma)) > WINDING_TRUSTED_M

    def _following_allowance(self) -> np.ndarray:
        """The following error each motor may have now (rad): the stated one, plus how far its
        target has moved since the drives could have taken it. The drives are read at the sample's
        time, and a target reaches a shaft ``drives.latency_s`` after it is given: the targets given
        for the samples after (sample time - latency - how far the loop is behind the bench) have not
        reached it yet, and on a loop that runs behind (a busy host) that is more than a sample.
        The loop's lag counts only for drives with a latency (on a bus: in this process the bench
        steps with the sample it is read for), and no more than twice that latency: a loop further
        behind faults rather than loosening the limit."""
        latency = self.drives.latency_s
        behind = self._clock() - self._sample_at if latency > 0 and math.isfinite(self._sample_at) else 0.0
        since = self._sample_at - min(max(behind, 0.0), 2.0 * latency) - latency
        recent = [t for _, t in itertools.takewhile(lambda g: g[0] >= since, reversed(self._given))] or [self.target]
        return self.safety.following_error_rad + np.max(np.abs(np.array(recent) - self.target), axis=0)

    def _apply(self, command: str, arg: Any, source: str, now: float) -> None:
        if command == "disable":
            self._stop(State.DISABLED, "", "disabled", came_after_seq=self._disable_seq)
            return
        if command == "fault":
            self._stop(State.FAULT, arg, "fault")
            return
        if command == "enable":
            if self.state is State.FAULT and self.drive_state.fault:
                self._event(
                    "refused", command="enable", source=source, reason=f"still faulted: {self.drive_state.fault}"
                )
                return
            self.drives.enable()
            self.target = self.drive_state.position_rad.copy()
            self.state, self.fault, self.mode, self.busy = State.ENABLED, "", "hold", False
            self._disagree = self._unusable = 0
            self._event("state", state=self.state.value, source=source)
            return
        if command in ("pause", "resume"):
            if command == "pause" and self.state is State.ENABLED:
                self.state, self.mode, self.busy, self._trajectory = State.PAUSED, "hold", False, None
            elif command == "resume" and self.state is State.PAUSED:
                self.state = State.ENABLED
            else:
                self._event("refused", command=command, source=source, reason=f"the motors are {self.state.value}")
                return
            self._event("state", state=self.state.value, source=source)
            return
        if self.state is not State.ENABLED:  # came while the motors were being stopped
            self._event("refused", command=command, source=source, reason=f"the motors are {self.state.value}")
            return
        self._hold_goal = None
        if command in ("home", "move_jp", "servo_jp"):
            self._plan = None  # the tensions are what the joints make them: measured from here
        if command == "home":
            self._trajectory = self._joint_path(np.zeros(self.mech.n_cables), "home")
            self.mode, self.busy, self.setpoint_cp = "home", True, self._home_cp
        elif command == "move_jp":
            self._trajectory = self._joint_path(arg, "move_jp")
            self.mode, self.busy, self.setpoint_cp = "move_jp", True, None
        elif command == "move_cp":
            self._trajectory = arg
            self.mode, self.busy = "move_cp", True
        elif command == "servo_jp":
            self._take_servo(arg, now, "servo_jp")
            self._servo_at = time.monotonic()
            self.mode, self.busy, self._trajectory, self.setpoint_cp = "servo_jp", False, None, None
        elif command == "servo_cp":
            angles, position, quat = arg
            self._take_servo(angles, now, "servo_cp")
            self._servo_at = time.monotonic()
            self.setpoint_cp = (position, quat)
            self.mode, self.busy, self._trajectory = "servo_cp", False, None
        self._settle_since = None

    def _take_servo(self, angles: np.ndarray, now: float, mode: str) -> None:
        """A servo setpoint taken at device time ``now``: the stream's rate from the one before it."""
        dt, last = now - self._servo_t, self._servo
        if (
            last is None
            or self.mode != mode
            or not 0.0 <= dt <= SERVO_RATE_GAP_S
            or (dt == 0.0 and self._servo_dt == 0.0)
        ):
            self._servo_rate, self._servo_dt, self._servo_base, self._servo_t = np.zeros_like(angles), 0.0, angles, now
        elif dt > 0.0:  # a new cycle: the rate from the last cycle's setpoint
            self._servo_rate, self._servo_dt, self._servo_base, self._servo_t = (angles - last) / dt, dt, last, now
        else:  # another in the same cycle: still from the last cycle's
            self._servo_rate = (angles - self._servo_base) / self._servo_dt
        self._servo = angles

    def _joint_path(self, goal: np.ndarray, kind: str) -> _Trajectory:
        start = self.target.copy()
        speed = self.safety.move_joint_speed * self._speed
        duration = max(float(np.max(np.abs(goal - start) / speed)) * 1.875, 0.05)
        s = minimum_jerk(np.linspace(0.0, 1.0, MOVE_KNOTS))
        return _Trajectory(np.linspace(0.0, duration, MOVE_KNOTS), start + s[:, None] * (goal - start), None, kind)

    def _follow(self, reading: Reading, now: float) -> None:
        traj = self._trajectory
        # At most servo_speed of each motor's top speed: a late setpoint is caught up, not jumped to.
        step = self.safety.servo_speed * self._speed * (now - self._last_t if self._last_t is not None else 0.0)
        if traj is not None:
            if math.isnan(traj.started):
                traj.started = now
            t = now - traj.started
            self.target = traj.at(t)
            if traj.points is not None and traj.quats is not None:
                k = min(int(np.searchsorted(traj.times, t)), len(traj.times) - 1)
                here = _interp_rows(traj.times, traj.points, t)
                self.setpoint_cp = (here, traj.quats[k])
            if t >= traj.duration:
                self._settle(reading, traj, now)
        elif self.mode in ("servo_cp", "servo_jp") and self._servo is not None:
            if time.monotonic() - self._servo_at > self.safety.watchdog_s:
                self._event(
                    "watchdog",
                    reason=f"no {self.mode} setpoint for {self.safety.watchdog_s:g} s: holding at the newest",
                )
                # Held where the newest setpoint is (reached at the servo's speed, below, if the target
                # lags), which is what setpoint_cp says.
                self.mode, self._hold_goal, self._servo = "hold", self._servo, None
            else:
                # Between setpoints the stream is carried on at its rate, as far ahead as its setpoints
                # come apart and SERVO_AHEAD_S at most, then held there until the next: setpoints that
                # come two or three to a cycle (a USB device's frames, a busy host) make a ramp, not a
                # staircase, of the drives' targets, and a slower stream never makes them turn back.
                ahead = min(max(now - self._servo_t, 0.0), self._servo_dt, SERVO_AHEAD_S)
                goal = np.clip(self._servo + self._servo_rate * ahead, self._lo, self._hi)
                self.target = self.target + np.clip(goal - self.target, -step, step)
        if self.mode == "hold" and self._hold_goal is not None:
            self.target = self.target + np.clip(self._hold_goal - self.target, -step, step)
            if np.array_equal(self.target, self._hold_goal):
                self._hold_goal = None
        self._last_t = now
        self._given.append((self._sample_at, self.target))
        self.drives.command(self.target, self._sample_at)

    def _settle(self, reading: Reading, traj: _Trajectory, now: float) -> None:
        s = self.safety
        if self._settle_since is None:
            self._settle_since = now
        joints_there = float(np.max(np.abs(self.drive_state.position_rad - traj.angles[-1]))) <= s.settle_rad
        if traj.cp is not None:
            there = (
                joints_there
                and reading.valid
                and float(np.linalg.norm(reading.estimate.position - traj.cp[0])) <= s.settle_m
            )
        else:
            there = joints_there
        late = now - self._settle_since > s.settle_s
        if not (there or late):
            return
        if late and not there:
            self._event(
                "unsettled",
                command=traj.kind,
                reason=f"not settled {s.settle_s:g} s after its trajectory",
            )
        if traj.kind == "home":
            self.homed = True
            self._event("homed")
        self._trajectory, self.busy, self.mode, self._settle_since = None, False, "hold", None
        self._event("reached", command=traj.kind)

    def _fault(self, reason: str) -> None:
        self._stop(State.FAULT, reason, "fault")

    def _stop(self, state: State, reason: str, event: str, **fields: Any) -> None:
        self._stopping = False
        try:
            self.drives.disable()
        except DriverError as exc:  # not confirmed: whatever was asked, this is a fault
            state, event = State.FAULT, "fault"
            reason = (reason + "; " if reason else "") + f"the drives did not confirm their disable ({exc})"
        self.state, self.fault = state, reason
        self.mode, self.busy, self._trajectory, self._servo = "hold", False, None, None
        self.target = self.drive_state.position_rad.copy()
        if reason:
            log.error("motors stopped: %s", reason)
        self._hold_goal = None
        self._event(event, state=state.value, **({"reason": reason} if reason else {}), **fields)

    def _event(self, kind: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event({"type": "actuation", "event": kind, "t": time.time(), "seq": self._seq, **fields})


def _listed(message: dict[str, np.ndarray]) -> dict[str, list[float]]:
    return {k: v.tolist() for k, v in message.items()}


def _mm(p: np.ndarray) -> str:
    return "[" + ", ".join(f"{x * 1e3:.4g}" for x in p) + "] mm"
