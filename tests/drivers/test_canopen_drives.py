"""CanopenDrives (CiA 402 drives in CSP, through the canopen library) against CanopenDriveSimulator
(a LocalNode per simulated motor): on python-can's virtual bus in this process, and through the
simulator's socketcand gateway on TCP loopback. The test steps the motors itself, as the simulated
bench does; every wait is a wait-until on values, never a timing."""

from __future__ import annotations

import contextlib
import re
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from drivers.canopen.cia402 import CARRY_MAX_S, STAMP_SIGMA_S, CanopenDriveError, CanopenDrives, State, angles_at
from estimators import load_mechanism
from simulated_hw.canopen_drives import CanopenDriveSimulator
from simulated_hw.motors import COUNTS_PER_REV, SimulatedMotors

from ..conftest import free_port, wait_until

pytestmark = pytest.mark.hil
MOTORS = load_mechanism("mm2_bench_ii_motors").motors[:3]  # three cables: a light bus on a shared machine
NODES = [3, 7, 12]  # not 1..n: the master must use the ids it is given, in cable order
COUNT = 2.0 * np.pi / COUNTS_PER_REV  # one encoder count (rad)
SYNC_S = 0.004
TIMEOUT_S = 0.3  # heartbeat timeout: 15 heartbeats of 20 ms


@dataclass
class Rig:
    motors: SimulatedMotors
    sim: CanopenDriveSimulator
    drives: CanopenDrives
    tensions: np.ndarray

    def run_until(self, predicate: Callable[[], Any], timeout: float = 5.0) -> Any:
        """Step the motors in real time under ``tensions`` until ``predicate`` holds."""
        deadline = last = time.monotonic()
        deadline += timeout
        while time.monotonic() < deadline:
            now = time.monotonic()
            self.motors.step(min(now - last, 0.005), self.tensions)
            last = now
            if value := predicate():
                return value
            time.sleep(0.001)
        raise AssertionError(f"not within {timeout} s: state {self.drives.state()}, simulator {self.sim.states}")


@contextlib.contextmanager
def no_new_threads() -> Iterator[None]:
    before = set(threading.enumerate())
    yield
    wait_until(lambda: set(threading.enumerate()) <= before, 5.0)


@contextlib.contextmanager
def make_rig(transport: str, **drive_options: Any) -> Iterator[Rig]:
    with no_new_threads():
        motors = SimulatedMotors(MOTORS)
        channel = f"canopen-{uuid.uuid4().hex[:8]}"
        sim = CanopenDriveSimulator(motors, NODES, channel=channel, socketcand=transport == "socketcand")
        drives = None
        try:
            options = {"sync_period_s": SYNC_S, "heartbeat_timeout_s": TIMEOUT_S, **drive_options}
            drives = CanopenDrives(sim.bus_config, NODES, **options)
            yield Rig(motors, sim, drives, np.zeros(len(NODES)))
        finally:
            if drives is not None:
                drives.close()
            sim.close()
        if sim.gateway is not None:  # the gateway's socket is gone too
            with pytest.raises(ConnectionRefusedError):
                socket.create_connection(("127.0.0.1", sim.gateway.port), timeout=1.0).close()


@pytest.fixture(params=["virtual", "socketcand"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    with make_rig(request.param) as r:
        yield r


@pytest.fixture
def virtual_rig() -> Iterator[Rig]:
    with make_rig("virtual", transition_timeout_s=0.5) as r:
        yield r


def test_enable_brings_every_drive_to_operation_enabled(rig):
    assert rig.sim.states == (State.SWITCH_ON_DISABLED,) * 3  # as powered up: nothing moves until enable
    before = rig.drives.state()
    assert not before.enabled and before.fault == ""
    rig.drives.enable()
    assert rig.sim.states == (State.OPERATION_ENABLED,) * 3
    assert rig.motors.enabled
    assert rig.drives.state().enabled
    assert rig.drives.n == 3


def test_enable_takes_over_drives_already_in_operation_enabled(virtual_rig):
    rig = virtual_rig
    for node_id in NODES:  # enabled by someone else (a commissioning tool, an earlier master)
        for controlword in (0x06, 0x07, 0x0F):
            rig.sim.network[node_id].sdo.download(0x6040, 0, controlword.to_bytes(2, "little"))
    rig.run_until(lambda: rig.sim.syncs > 2 and rig.drives.state().enabled)
    rig.drives.enable()  # nothing to do, but what it sends from now on must keep them enabled
    rig.drives.command(np.array([0.2, 0.2, 0.2]))
    rig.run_until(lambda: np.all(np.abs(rig.motors.angles - 0.2) < COUNT / 2))
    assert rig.sim.states == (State.OPERATION_ENABLED,) * 3


def test_a_command_moves_the_motors_and_reads_back_within_a_count(rig):
    rig.drives.enable()
    target = np.array([0.5, -0.25, 1.0])
    rig.tensions[:] = [5.0, 10.0, 20.0]
    rig.drives.command(target)
    rig.run_until(lambda: np.all(np.abs(rig.motors.angles - target) < COUNT / 2))
    state = rig.run_until(
        lambda: (
            not (s := rig.drives.state()).velocity_rad_s.any()
            and np.all(np.abs(s.position_rad - rig.motors.angles) <= COUNT)
            and s
        )
    )
    assert state.enabled and state.fault == ""
    # torque: per thousand of the rated torque (each motor's limit, 0.3 N m) on the bus
    load = rig.tensions * rig.motors.radius / rig.motors.gear
    np.testing.assert_allclose(state.torque_nm, load, atol=rig.sim.rated_torque_nm.max() / 1000.0)


def test_disable_stops_following_and_the_motors_hold(rig):
    rig.drives.enable()
    rig.drives.command(np.array([0.3, 0.3, 0.3]))
    rig.run_until(lambda: np.all(np.abs(rig.motors.angles - 0.3) < COUNT / 2))
    rig.drives.disable()
    assert not rig.drives.state().enabled
    assert rig.sim.states == (State.SWITCHED_ON,) * 3  # disable operation: power on, holding
    assert not rig.motors.enabled
    held = rig.motors.angles.copy()
    rig.drives.command(held + 1.0)  # ignored while disabled
    syncs = rig.sim.syncs
    rig.run_until(lambda: rig.sim.syncs >= syncs + 20)
    np.testing.assert_array_equal(rig.motors.angles, held)
    # enable again: one step from switched on, the target where the shafts are (no jump)
    rig.drives.enable()
    syncs = rig.sim.syncs
    rig.run_until(lambda: rig.sim.syncs >= syncs + 20)
    assert np.all(np.abs(rig.motors.angles - held) <= COUNT)
    assert rig.drives.state().enabled


def test_a_torque_limited_motor_faults_naming_its_node(virtual_rig):
    rig = virtual_rig
    rig.drives.enable()
    limit_n = MOTORS[1].torque_max_nm * MOTORS[1].gear_ratio / MOTORS[1].pulley_radius_m
    rig.tensions[1] = 1.2 * limit_n
    fault = rig.run_until(lambda: rig.drives.state().fault)
    assert fault == f"node {NODES[1]}: in fault (error code 0x8611, following error)"
    assert not rig.drives.state().enabled
    assert rig.sim.states == (State.OPERATION_ENABLED, State.FAULT, State.OPERATION_ENABLED)
    assert not rig.motors.enabled  # one drive out of operation: every motor holds
    with pytest.raises(CanopenDriveError, match=f"node {NODES[1]} is still in fault after a fault reset"):
        rig.drives.enable()  # its motor still over its limit
    rig.tensions[1] = 0.5 * limit_n
    rig.run_until(lambda: not rig.motors.torque_limited.any())
    rig.drives.enable()  # the fault reset now clears it
    state = rig.drives.state()
    assert state.enabled and state.fault == ""
    assert rig.motors.enabled


def test_a_silent_node_gives_the_heartbeat_fault(virtual_rig):
    rig = virtual_rig
    rig.drives.enable()
    rig.sim.close()  # every node goes silent, as a drive losing its supply
    # each node's heartbeat stops when its own thread does: wait for all three to be overdue
    fault = rig.run_until(lambda: (f := rig.drives.state().fault).count("no heartbeat") == 3 and f)
    for node_id, reason in zip(NODES, fault.split("; "), strict=True):
        assert re.fullmatch(rf"node {node_id}: no heartbeat for [0-9.]+ s \(timeout {TIMEOUT_S:g} s\)", reason), fault
        assert float(reason.split(" for ")[1].split(" s")[0]) > TIMEOUT_S
    assert not rig.drives.state().enabled
    with pytest.raises(CanopenDriveError, match="cannot enable: node 3: no heartbeat"):
        rig.drives.enable()


def test_the_master_writes_its_pdos_rather_than_trusting_the_defaults():
    with no_new_threads():
        motors = SimulatedMotors(MOTORS)
        sim = CanopenDriveSimulator(motors, NODES, channel=f"canopen-{uuid.uuid4().hex[:8]}")
        try:
            for node_id in NODES:  # a drive that was left with TPDO2 off and TPDO1 event-driven
                node = sim.network[node_id]
                node.sdo.download(0x1801, 1, (0x80000280 + node_id).to_bytes(4, "little"))
                node.sdo.download(0x1800, 2, bytes([255]))
            motors.torques[:] = 0.15
            with CanopenDrives(sim.bus_config, NODES, sync_period_s=SYNC_S, heartbeat_timeout_s=TIMEOUT_S) as drives:
                np.testing.assert_allclose(drives.state().torque_nm, 0.15, atol=0.3e-3)
                for node_id in NODES:
                    node = sim.network[node_id]
                    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064]
                    assert [v.index for v in node.tpdo[2].map] == [0x606C, 0x6077]
                    assert [v.index for v in node.rpdo[1].map] == [0x6040, 0x607A]
                    assert node.tpdo[1].trans_type == node.tpdo[2].trans_type == node.rpdo[1].trans_type == 1
                    assert not node.rpdo[2].enabled
                    assert int.from_bytes(node.sdo.upload(0x6060, 0), "little") == 8  # CSP
        finally:
            sim.close()


def test_a_bad_bus_or_node_gives_a_one_line_error():
    with no_new_threads():
        with pytest.raises(CanopenDriveError, match="no-such-interface") as bad:
            CanopenDrives({"interface": "no-such-interface", "channel": "x"}, NODES)
        port = free_port()
        with pytest.raises(CanopenDriveError, match=f"127.0.0.1:{port}: cannot connect") as refused:
            CanopenDrives({"interface": "socketcand", "host": "127.0.0.1", "port": port, "channel": "can0"}, NODES)
        motors = SimulatedMotors(MOTORS)
        with (
            CanopenDriveSimulator(motors, NODES, channel=f"canopen-{uuid.uuid4().hex[:8]}") as sim,
            pytest.raises(CanopenDriveError, match="node 99 does not answer SDO") as silent,
        ):
            CanopenDrives(sim.bus_config, [3, 7, 99], sdo_timeout_s=0.2)
        for e in (bad, refused, silent):
            assert "\n" not in str(e.value)
        with pytest.raises(ValueError, match="node ids"):
            CanopenDrives({"interface": "virtual", "channel": "x"}, [3, 3, 7])


def test_angles_at_takes_the_tpdo_before_the_time_and_carries_it_on_at_its_velocity():
    """A known-answer vector: two drives, three TPDOs each (stamps s, angles rad, velocities rad/s),
    and the uncertainty: the velocity's change from the TPDO before over the time carried, plus the
    velocity over the timestamps' 0.1 ms."""
    stamps = np.array([[10.000, 10.005, 10.010], [10.001, 10.006, np.nan]])
    angles = np.array([[1.0, 1.1, 1.2], [-2.0, -2.05, 0.0]])
    velocities = np.array([[20.0, 25.0, 20.0], [-10.0, np.nan, np.nan]])
    latest = np.array([21.0, -11.0])
    # Between the second and the third of drive 0; after drive 1's newest (its velocity unmatched: the latest)
    angle, sigma = angles_at(10.007, stamps, angles, velocities, latest)
    np.testing.assert_allclose(angle, [1.1 + 25 * 0.002, -2.05 - 11 * 0.001])
    np.testing.assert_allclose(sigma, [5 * 0.002 + 25 * STAMP_SIGMA_S, 1 * 0.001 + 11 * STAMP_SIGMA_S])
    # Before every TPDO of drive 0: its earliest, carried back (the one "before" it: the last, cyclically)
    angle, sigma = angles_at(9.999, stamps, angles, velocities, latest)
    np.testing.assert_allclose([angle[0], sigma[0]], [1.0 - 20 * 0.001, 0 * 0.001 + 20 * STAMP_SIGMA_S])
    # Far after: carried on CARRY_MAX_S at most
    far, _ = angles_at(20.0, stamps, angles, velocities, latest)
    np.testing.assert_allclose(far, [1.2 + 20 * CARRY_MAX_S, -2.05 - 11 * CARRY_MAX_S])


def test_a_moving_drive_reads_where_it_was_at_the_time_asked(rig):
    """The drive at 2 rad/s (10 mm/s of cable on bench II's drums): asked for the time of each step
    of the motors (a spring sample's time), the master's angle, from TPDOs stamped with their SYNC's
    time and carried on at their velocity, is the simulator's angle at that step within a few counts,
    where the TPDO as it stands (the angle of up to a period before) is off by tens of counts."""
    rig.drives.enable()
    start = rig.motors.angles.copy()
    errors, stale = [], []
    last = time.monotonic()
    t_end = last + 1.0
    while (now := time.monotonic()) < t_end:
        rig.drives.command(start + 2.0 * (now - (t_end - 1.0)))
        rig.motors.step(min(now - last, 0.005), rig.tensions)
        last = now
        at = time.time() - (time.monotonic() - rig.motors.stepped_at)  # the step's time on the unix clock
        if now > t_end - 0.6:  # moving at a steady speed by then
            errors.append(np.abs(rig.drives.state(at).position_rad - rig.motors.angles).max())
            with rig.drives._lock:
                stale.append(np.abs(rig.drives._position * COUNT - rig.motors.angles).max())
        time.sleep(0.001)
    errors_counts, stale_counts = np.array(errors) / COUNT, np.array(stale) / COUNT
    print(
        f"\nmoving at 2 rad/s: the angle at the time asked {np.median(errors_counts):.1f} counts off (median), "
        f"{np.percentile(errors_counts, 95):.1f} (95 %); the newest TPDO as it stands {np.median(stale_counts):.1f}"
    )
    assert len(errors) > 100
    assert np.median(errors_counts) < 3 and np.median(stale_counts) > 10


def test_a_reading_older_than_the_newest_tpdos_is_paired_with_the_tpdos_of_its_time(rig):
    """The loop behind (a busy host): a reading from 100-160 ms ago, asked for after newer TPDOs came.
    The drive ramped at 2 rad/s then stopped; its newest TPDOs are at rest, and carried back they
    would say it was already there (hundreds of counts off). The TPDOs of the reading's time say
    where it was, within a few counts."""
    rig.drives.enable()
    start = rig.motors.angles.copy()
    truths: list[tuple[float, np.ndarray]] = []  # (the step's time on the unix clock, the angles)
    last = t0 = time.monotonic()
    while (now := time.monotonic()) < t0 + 0.6:
        ramp = min(now - t0, 0.5)  # 2 rad/s for 0.5 s, then held 0.1 s
        rig.drives.command(start + 2.0 * ramp)
        rig.motors.step(min(now - last, 0.005), rig.tensions)
        last = now
        truths.append((time.time() - (time.monotonic() - rig.motors.stepped_at), rig.motors.angles.copy()))
        time.sleep(0.001)
    asked_at = time.time()
    old = [(at, a) for at, a in truths if asked_at - 0.16 < at < truths[0][0] + 0.5]  # the ramp's last 60 ms or so
    assert len(old) > 20, len(old)
    errors = np.array([np.abs(rig.drives.state(at).position_rad - a).max() for at, a in old]) / COUNT
    newest = rig.drives.state(asked_at).position_rad
    moved = np.abs(newest - old[0][1]).max() / COUNT  # how far the drive went after the oldest asked
    print(
        f"\nreadings 100-160 ms old: {np.median(errors):.1f} counts off (median), {errors.max():.1f} at most; "
        f"the newest TPDO is {moved:.0f} counts on"
    )
    assert moved > 100 and np.median(errors) < 3 and errors.max() < 20
