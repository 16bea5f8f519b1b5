"""The actuation controller on the simulated bench with motors, stepped sample by sample through the
acquisition's own pipeline (the simulator's frames, the estimator, the controller, in the loop's
order): the goals it takes and refuses, and its safety, against the simulator's truth."""

from __future__ import annotations

import re
import threading
import time

import numpy as np
import pytest

from daq_service.actuation.controller import Actuator, Refused, Safety, State
from daq_service.actuation.drives import DriveState, SimulatedDrives, winding_resolution_m
from daq_service.pipeline import Pipeline
from drivers.base import DriverError, Sample, Status
from drivers.sim import SimDriver
from estimators.estimator import Estimator
from estimators.mechanism import load_mechanism
from simulated_hw.motors import COUNTS_PER_REV

MECH = load_mechanism("mm2_bench_ii_motors")


class Rig:
    """The bench, its pipeline and the controller; ``run(n)`` steps n samples (1 ms of device time each)."""

    def __init__(self, safety: Safety | None = None, drives=None, behind_s: float = 0.0) -> None:
        self.driver = SimDriver(MECH, schedule="none", noise_m=1e-6)
        self.bench = self.driver.bench
        resolution = np.hypot(1e-7, winding_resolution_m(MECH, COUNTS_PER_REV))
        self.pipeline = Pipeline(self.driver, Estimator(MECH, resolution_m=resolution))
        self.events: list[dict] = []
        self.drives = drives(self.bench.motors) if drives else SimulatedDrives(self.bench.motors)
        # The samples' times and the controller's clock are the bench's (1 ms a sample), however fast
        # this runs; the loop processing each sample behind_s after it was taken.
        self.t0 = time.time()
        self.act = Actuator(
            MECH,
            self.drives,
            safety,
            on_event=self.events.append,
            clock=lambda: self.t0 + self.bench.seq / 1000 + behind_s,
        )
        self.pipeline.actuator = self.act
        self.truth: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # after each sample

    def run(self, n: int, until=None) -> None:
        scale = self.bench.scale
        for _ in range(n):
            frame = self.bench.tick()
            values = frame.counts * scale.scale + scale.offset
            self.pipeline.process(
                Sample(
                    frame.seq,
                    time.monotonic(),
                    self.t0 + frame.seq / 1000,
                    frame.t_device_us * 1e-6,
                    values,
                    Status(0),
                )
            )
            self.truth.append(self.bench.truth())
            if until is not None and until():
                return

    def command(self, command: str, payload: dict) -> None:
        self.act.submit(command, payload, "test")

    def ready(self) -> None:
        self.run(50)
        self.command("state_command", {"command": "enable"})
        self.command("state_command", {"command": "home"})
        self.run(5000, until=lambda: self.act.homed and not self.act.busy)
        assert self.act.homed and self.act.state is State.ENABLED


def kinds(events: list[dict]) -> list[str]:
    return [e["event"] for e in events]


def test_nothing_moves_before_enable_and_home():
    rig = Rig()
    rig.run(50)
    goal = {"position": (rig.bench.truth()[0] + [1e-3, 0, 0]).tolist()}
    with pytest.raises(Refused, match="DISABLED"):
        rig.command("move_cp", goal)
    rig.command("state_command", {"command": "enable"})
    rig.run(5)
    with pytest.raises(Refused, match="not homed"):
        rig.command("move_cp", goal)
    with pytest.raises(Refused, match="not homed"):
        rig.command("servo_jp", {"position": [0.1] * 8})
    rig.run(100)
    assert np.all(rig.bench.motors.angles == 0.0)  # refused: nothing moved
    assert kinds(rig.events) == ["refused", "state", "refused", "refused"]
    assert rig.events[0]["reason"] == "move_cp: the motors are DISABLED" and rig.events[0]["source"] == "test"
    rig.command("state_command", {"command": "home"})
    rig.run(1)
    assert rig.act.busy and not rig.act.homed
    rig.run(5000, until=lambda: rig.act.homed)
    assert rig.act.homed and not rig.act.busy and "homed" in kinds(rig.events)


def test_move_cp_settles_at_its_goal_with_every_cable_in_range():
    rig = Rig()
    rig.ready()
    start = rig.bench.truth()[0]
    goal = start + np.array([1e-3, 0.0, 0.0])
    rig.truth.clear()
    rig.command("move_cp", {"position": goal.tolist(), "orientation": [0, 0, 0, 1]})
    rig.run(1)
    assert rig.act.busy
    rig.run(10_000, until=lambda: not rig.act.busy)
    assert not rig.act.busy and kinds(rig.events)[-1] == "reached"
    tip = rig.bench.truth()[0]
    error = float(np.linalg.norm(tip - goal))
    tensions = np.array([t[1] for t in rig.truth])
    span = f"{tensions.min():.2f}-{tensions.max():.2f} N"
    print(f"move_cp 1 mm: {len(rig.truth)} samples to settle, error {error * 1e6:.3f} um, tensions {span}")
    assert error < 10e-6
    assert tensions.min() >= MECH.tension_range_n[0] and tensions.max() <= MECH.tension_range_n[1]
    # Planned inside the range by its margin, and no motor faster than a move_jp's (the tensions'
    # redistribution after home moves the motors far more than P's 1 mm).
    assert rig.act._plan is not None and rig.act._plan.min() >= rig.act.planner.plan_min - 1e-9
    speeds = np.abs(np.diff([t[2] for t in rig.truth], axis=0)).max(axis=0) * 1000.0  # rad/s, 1 ms a sample
    top = np.array([m.speed_max_rad_s for m in MECH.motors])
    assert np.all(speeds <= 1.05 * rig.act.safety.move_joint_speed * top), speeds
    # The path is the straight line: no point of P's path strays from it by more than a few um.
    path = np.array([t[0] for t in rig.truth]) - start
    off_line = np.linalg.norm(path - np.outer(path @ [1, 0, 0], [1, 0, 0]), axis=1)
    assert off_line.max() < 20e-6, off_line.max()


def test_servo_cp_tracks_a_1_mm_circle_at_1_hz():
    """A setpoint a sample (1 kHz) on a 1 mm circle at 1 Hz, for 3 s: P's RMS error against the
    simulator's truth, after the first turn."""
    rig = Rig()
    rig.ready()
    start = rig.bench.truth()[0]
    centre, errors = start - np.array([1e-3, 0.0, 0.0]), []
    for k in range(3000):
        a = 2 * np.pi * k / 1000
        setpoint = centre + 1e-3 * np.array([np.cos(a), np.sin(a), 0.0])
        rig.command("servo_cp", {"position": setpoint.tolist()})
        rig.run(1)
        errors.append(np.linalg.norm(rig.bench.truth()[0] - setpoint))
    rms = float(np.sqrt(np.mean(np.square(errors[1000:]))))
    print(f"servo_cp 1 mm circle at 1 Hz, 1 kHz setpoints: RMS error {rms * 1e6:.2f} um (truth)")
    assert rig.act.state is State.ENABLED and not rig.act.busy
    assert rms < 20e-6


def test_servo_setpoints_that_come_in_bursts_are_carried_on_at_their_rate():
    """The same circle with the setpoints of 1 to 3 samples taken at once (a USB device's frames, a
    busy host: the newest of each burst): the drives' targets ramp on between them, and P tracks
    about as well as with a setpoint each cycle (12 um; a staircase of targets instead: 16 um)."""
    rig = Rig()
    rig.ready()
    rng = np.random.default_rng(1)
    start = rig.bench.truth()[0]
    centre, errors, wait = start - np.array([1e-3, 0.0, 0.0]), [], 0
    for k in range(3000):
        setpoint = centre + 1e-3 * np.array([np.cos(2 * np.pi * k / 1000), np.sin(2 * np.pi * k / 1000), 0.0])
        if wait == 0:
            rig.command("servo_cp", {"position": setpoint.tolist()})
            wait = int(rng.integers(1, 4))
        wait -= 1
        rig.run(1)
        errors.append(np.linalg.norm(rig.bench.truth()[0] - setpoint))
    rms = float(np.sqrt(np.mean(np.square(errors[1000:]))))
    print(f"servo_cp circle, setpoints in bursts of 1-3 samples: RMS error {rms * 1e6:.2f} um (truth)")
    assert rig.act.state is State.ENABLED and rms < 13e-6


def test_a_goal_outside_the_workspace_is_refused_and_nothing_moves():
    rig = Rig()
    rig.ready()
    before = rig.bench.motors.angles.copy()
    with pytest.raises(Refused, match="outside the workspace"):
        rig.command("move_cp", {"position": [0.03, 0.0, 0.015]})
    with pytest.raises(Refused, match="outside the workspace"):
        rig.command("servo_cp", {"position": [0.0, 0.03, 0.015]})
    with pytest.raises(Refused, match="beyond its travel"):
        rig.command("move_jp", {"position": [100.0] * 8})
    with pytest.raises(Refused, match="not a unit quaternion"):
        rig.command("move_cp", {"position": [0.0, 0.0, 0.015], "orientation": [0, 0, 0, 2]})
    rig.run(200)
    np.testing.assert_array_equal(rig.bench.motors.angles, before)
    assert kinds(rig.events)[-4:] == ["refused"] * 4 and not rig.act.busy


def test_disable_stops_the_motors_at_the_next_cycle_whatever_else_is_going_on():
    rig = Rig()
    rig.ready()
    rig.command("move_cp", {"position": (rig.bench.truth()[0] + [1e-3, 0, 0]).tolist()})
    rig.run(150)  # under way
    assert rig.act.busy and np.any(rig.bench.motors.velocities != 0.0)
    t = threading.Thread(target=rig.act.disable, args=("another thread",))
    t.start()
    t.join()
    held = rig.bench.motors.angles.copy()
    rig.run(1)  # one control cycle
    np.testing.assert_array_equal(rig.bench.motors.angles, held)
    assert rig.act.state is State.DISABLED and not rig.act.busy
    assert kinds(rig.events)[-1] == "disabled" and "fault" not in kinds(rig.events)  # off on purpose
    rig.run(300)
    np.testing.assert_array_equal(rig.bench.motors.angles, held)
    # An enable queued after the disable is taken after it, and holds where the motors are.
    rig.command("state_command", {"command": "enable"})
    rig.run(50)
    assert rig.act.state is State.ENABLED and rig.act.homed
    np.testing.assert_allclose(rig.bench.motors.angles, held, atol=2 * np.pi / COUNTS_PER_REV)  # its encoder's count


def test_the_watchdog_holds_when_servo_setpoints_stop():
    rig = Rig(Safety(watchdog_s=0.05))
    rig.ready()
    start = rig.bench.truth()[0]
    for k in range(20):
        rig.command("servo_cp", {"position": (start + np.array([k * 5e-6, 0, 0])).tolist()})
        rig.run(1)
    assert rig.act.mode == "servo_cp" and not rig.act.busy
    deadline = time.monotonic() + 10
    while "watchdog" not in kinds(rig.events) and time.monotonic() < deadline:
        rig.run(1)
    assert "watchdog" in kinds(rig.events) and rig.act.mode == "hold"
    held = rig.act.target.copy()
    rig.run(500)
    np.testing.assert_array_equal(rig.act.target, held)
    np.testing.assert_allclose(rig.bench.truth()[0], start + np.array([95e-6, 0, 0]), atol=2e-6)  # at the last setpoint


def test_a_cable_beyond_its_tension_range_stops_the_motors_and_faults():
    rig = Rig()
    rig.ready()
    rig.bench.set_load(np.array([0.0, 0.0, -60.0]))  # far more than the range can carry
    rig.run(2000, until=lambda: rig.act.state is State.FAULT)
    assert rig.act.state is State.FAULT, rig.act.fault
    assert "N, above its maximum" in rig.act.fault or "N, below its minimum" in rig.act.fault, rig.act.fault
    assert not rig.bench.motors.enabled and kinds(rig.events)[-1] == "fault"
    with pytest.raises(Refused, match="FAULT"):
        rig.command("move_jp", {"position": [0.0] * 8})


class JammedMotor(SimulatedDrives):
    """The simulator's drives with cable 0's motor jammed: it never moves from where it is."""

    def command(self, position_rad: np.ndarray, at: float | None = None) -> None:
        position = np.array(position_rad, float)
        position[0] = self._m.angles[0]
        super().command(position)


def test_a_motor_that_cannot_follow_faults():
    rig = Rig(drives=JammedMotor)
    rig.ready()  # home: every motor at 0 already, the jammed one too
    rig.command("move_jp", {"position": [2.0] + [0.0] * 7})
    rig.run(3000, until=lambda: rig.act.state is State.FAULT)
    assert rig.act.state is State.FAULT and "following error beyond 1 rad" in rig.act.fault, rig.act.fault
    assert not rig.bench.motors.enabled


class LateJammedMotor(JammedMotor):
    """The same, on drives that take a target 20 ms after it is given (a CANopen bus's latency)."""

    @property
    def latency_s(self) -> float:
        return 0.02


@pytest.mark.parametrize("behind", [0.0, 0.3], ids=["loop on time", "loop 0.3 s behind"])
@pytest.mark.parametrize("drives", [JammedMotor, LateJammedMotor], ids=["in-process", "20 ms latency"])
def test_a_motor_that_stalls_while_its_target_moves_faults_within_its_latency(drives, behind):
    """A servo_jp ramp at 10 rad/s on cable 0's motor, which is jammed: the following error's
    allowance (what the target moved in the drives' latency, and in the loop's lag behind the
    bench, twice the latency at most) delays the fault by that, no more: at 1 rad + 10 rad/s x
    (latency + lag) from its target, within a few samples. A loop far behind does not loosen it."""
    rig = Rig(drives=drives, behind_s=behind)
    rig.ready()
    start = rig.act.cycles
    for k in range(1, 400):
        rig.command("servo_jp", {"position": [10.0 * k / 1000] + [0.0] * 7})
        rig.run(1)
        if rig.act.state is State.FAULT:
            break
    assert rig.act.state is State.FAULT and "following error beyond 1 rad" in rig.act.fault, rig.act.fault
    latency = rig.drives.latency_s
    took = rig.act.cycles - start  # samples, 1 ms each
    print(f"\na motor stalled under a 10 rad/s ramp, drives' latency {latency * 1e3:.0f} ms, "
          f"the loop {behind:g} s behind: FAULT after {took} samples")  # fmt: skip
    assert took <= (1.0 / 10.0 + latency + min(behind, 2 * latency)) * 1000 + 10


class DelayedDrives(SimulatedDrives):
    """The simulator's drives taking each target 20 samples (20 ms) after it is given, as on a bus."""

    latency_s = 0.02

    def __init__(self, motors) -> None:
        super().__init__(motors)
        self._queue: list[np.ndarray] = []

    def command(self, position_rad: np.ndarray, at: float | None = None) -> None:
        self._queue.append(np.array(position_rad, float))
        if len(self._queue) > 20:
            super().command(self._queue.pop(0))


def test_drives_that_take_their_targets_late_do_not_fault_on_following_while_they_keep_up():
    """Cable 0's motor wound in 1.2 rad and back at 30 rad/s (servo_jp) on drives 20 ms late: it
    trails its target by 0.6 rad, over a stated following error of 0.3 rad, as any drive on a bus
    would; the allowance for what the target moved in that latency keeps it from faulting (without
    it: FAULT)."""
    rig = Rig(safety=Safety(following_error_rad=0.3), drives=DelayedDrives)
    rig.ready()
    trail = []
    for k in range(1, 200):
        angle = -0.03 * min(k, max(80 - k, 0))  # rad: 40 ms in at 30 rad/s, 40 ms out, then held
        rig.command("servo_jp", {"position": [angle] + [0.0] * 7})
        rig.run(1)
        trail.append(float(np.max(np.abs(rig.act.target - rig.bench.motors.angles))))
    assert rig.act.state is State.ENABLED, rig.act.fault
    assert max(trail) > 0.5  # the drives did trail by more than the stated following error


def test_a_servo_setpoint_that_jumps_is_refused():
    """Further than the servo follows in the watchdog's time (half of 60 rad/s for 0.1 s: 3 rad)."""
    rig = Rig()
    rig.ready()
    with pytest.raises(Refused, match=r"3\.5 rad from its present setpoint, beyond 3 rad"):
        rig.command("servo_jp", {"position": [3.5] + [0.0] * 7})
    quick = Rig(Safety(watchdog_s=0.05))  # 1.5 rad; P 4 mm away needs 2.4 rad of some motor
    quick.ready()
    with pytest.raises(Refused, match=r"beyond 1\.5 rad a setpoint: servo setpoints must be continuous"):
        quick.command("servo_cp", {"position": (quick.bench.truth()[0] + np.array([4e-3, 0, 0])).tolist()})
    rig.command("servo_jp", {"position": [0.5] + [0.0] * 7})  # within the limit: taken, at half the top speed
    rig.run(5)
    assert 0.0 < rig.act.target[0] <= 5 * 0.5 * 60.0 * 1e-3 + 1e-12  # 30 mrad a cycle at most
    rig.run(100)
    assert rig.act.state is State.ENABLED and abs(rig.bench.motors.angles[0] - 0.5) < 1e-3


class UnconfirmedDisable(SimulatedDrives):
    """The simulator's drives, whose disable is not confirmed (a CiA 402 drive whose statusword never
    leaves operation enabled) once asked."""

    failing = False

    def disable(self) -> None:
        super().disable()
        if self.failing:
            raise DriverError("node 3 is still in operation enabled 1 s after 'disable operation'")


def test_a_disable_the_drives_do_not_confirm_is_a_fault_and_the_checks_go_on():
    rig = Rig(drives=UnconfirmedDisable)
    rig.ready()
    rig.drives.failing = True
    rig.act.disable("test")  # said in the log, not raised to the caller
    rig.run(1)
    assert rig.act.state is State.FAULT and "did not confirm their disable" in rig.act.fault, rig.act.fault
    # Enabled again, the safety checks are back: a load beyond the range faults on its tension.
    rig.drives.failing = False
    rig.command("state_command", {"command": "enable"})
    rig.run(2)
    assert rig.act.state is State.ENABLED
    rig.bench.set_load(np.array([0.0, 0.0, -60.0]))
    rig.run(2000, until=lambda: rig.act.state is State.FAULT)
    assert rig.act.state is State.FAULT and re.search(r"N, (above its maximum|below its minimum)", rig.act.fault)


class SlippingEncoder(SimulatedDrives):
    """The simulator's drives with cable 2's encoder slipping 0.05 rad (250 um of cable) once asked."""

    slipped = False

    def state(self, at: float | None = None) -> DriveState:
        s = super().state(at)
        if not self.slipped:
            return s
        position = s.position_rad.copy()
        position[2] += 0.05
        return DriveState(position, s.velocity_rad_s, s.torque_nm, s.enabled, s.fault)


def test_encoders_and_springs_that_disagree_fault():
    rig = Rig(drives=SlippingEncoder)
    rig.ready()
    rig.run(300)
    assert rig.act.state is State.ENABLED  # in agreement: no fault
    rig.drives.slipped = True
    rig.run(200, until=lambda: rig.act.state is State.FAULT)
    assert rig.act.state is State.FAULT and "encoders and springs disagree" in rig.act.fault, rig.act.fault


def test_a_servo_stream_faster_than_the_loop_is_solved_once_a_cycle():
    """Setpoints offered as fast as this thread can, while the loop steps every 5 ms: Dispatch
    solves the newest once the loop has taken the one before, so the setpoints taken are about the
    cycles run, and the rest are superseded unsolved."""
    from daq_service.actuation.crtk import Dispatch

    rig = Rig()
    rig.ready()
    dispatch = Dispatch(rig.act)
    start_p, taken_before, cycles_before = rig.bench.truth()[0], rig.act._servos, rig.act.cycles
    done = threading.Event()

    def loop() -> None:
        for _ in range(40):
            rig.run(1)
            time.sleep(0.005)
        done.set()

    stepper = threading.Thread(target=loop)
    stepper.start()
    offered = 0
    try:
        while not done.is_set():
            p = start_p + np.array([1e-6 * (offered % 50), 0.0, 0.0])
            dispatch.offer("servo_cp", lambda p=p: {"position": p.tolist()}, "test")
            offered += 1
            time.sleep(0.0002)
    finally:
        stepper.join()
        dispatch.close()
    taken, cycles = rig.act._servos - taken_before, rig.act.cycles - cycles_before
    print(f"\n{offered} servo setpoints offered over {cycles} cycles: {taken} solved and taken, "
          f"{dispatch.superseded} superseded")  # fmt: skip
    assert offered > 4 * cycles and rig.act.state is State.ENABLED
    assert 0 < taken <= cycles + 2 and dispatch.superseded >= offered - taken - 2
