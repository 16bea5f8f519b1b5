"""CiA 402 servo drives on CANopen (the profile of a Maxon EPOS4) as the actuated mode's ``Drives``:
one drive per cable, in cable order, in cyclic synchronous position mode (CSP, 0x6060 = 8), through
the ``canopen`` library (a ``RemoteNode`` per drive, its object dictionary ``cia402.eds``).

Start (the constructor). The bus is opened from a python-can config as it is (``interface``,
``channel`` and the interface's options); each node is asked its device type (0x1000: CiA 402) over
SDO, put in PRE-OPERATIONAL, given its PDOs, heartbeat and mode of operation over SDO, then started
(NMT OPERATIONAL), and SYNC is produced every ``sync_period_s`` (``network.sync``). The drives stay
in the CiA 402 state they were in (a drive just powered up: "switch on disabled"): nothing moves
until ``enable``.

PDOs, written over SDO at start rather than trusted to a drive's defaults (an EPOS4 ships other
mappings; the EDS's defaults are these same ones). Predefined COB-IDs, transmission type 1
(synchronous: a TPDO goes out at every SYNC with the values sampled at it, an RPDO is applied at the
SYNC after it arrived):

- RPDO1 (0x200 + id): controlword 0x6040 (u16), target position 0x607A (i32, encoder counts);
- TPDO1 (0x180 + id): statusword 0x6041 (u16), position actual value 0x6064 (i32, counts);
- TPDO2 (0x280 + id): velocity actual value 0x606C (i32), torque actual value 0x6077 (i16, per
  thousand of the motor rated torque 0x6076);
- every other PDO the EDS lists: not valid.

The state machine runs through RPDO1's controlword, not SDO: a controlword written over SDO would be
overwritten by the next RPDO, which carries one too, so there is one path, and each step is seen in
the next TPDOs' statusword. RPDOs are sent on each step of ``enable``
and ``disable``, and, while enabled, once a SYNC: right after a SYNC's first TPDO1 the newest
target ``command`` was given goes out (the same one again if none came since), and with
transmission type 1 each drive takes it at the next SYNC. So ``command`` may be called at any
rate (the control loop's, at the sample rate) and loads the bus with one RPDO a drive a SYNC.
``state(at)`` gives each drive's angle at the time a reading's springs were sampled, from the
TPDOs' bus timestamps and velocities (see ``state``). A python-can cyclic task is not used: it is not
aligned with SYNC. While disabled nothing is sent but the state machine's steps (a disabled drive
ignores targets anyway).

``disable`` is "disable operation" (controlword 0x07, transition 5: operation enabled -> switched
on): the drive stops following its target at the next SYNC and holds its shaft, its power stage
still on, so that ``enable`` is one step again. Holding is then the drive's: an EPOS4 closes its
holding brake in "switched on" (after a ramp, by its 0x605C); the simulator's drive holds as a brake
does. "Disable voltage" (0x00) and "shutdown" (0x06) cut the power stage, and a cable under tension
back-drives a motor without a brake; "quick stop" (0x02) decelerates on a ramp first, and ends in
"quick stop active" or "switch on disabled" by the drive's 0x605A.

Heartbeats. Each drive produces one (0x1017; set at start to a quarter of the timeout when it is off
or longer than half of it). ``state`` reports as a fault a node whose heartbeat has not been heard
for longer than ``heartbeat_timeout_s`` (the host's monotonic clock at reception, not the frame's
timestamp, which on socketcand is the gateway's clock), a node not OPERATIONAL, and a node whose
TPDOs stopped for as long (SYNC or its PDOs lost); ``enabled`` is then false, whatever the last
statusword said.

Units on the bus: positions in encoder counts (``counts_per_rev`` a motor turn), velocity in
``velocity_unit_rad_s`` (default one count per second, as the EDS says; an EPOS4 reports rpm,
2 pi / 60, unless its 0x60A9 says otherwise), torque in per thousand of the rated torque
(``rated_torque_nm``, or each drive's 0x6076 in mN m when it is not given). Everything this class
takes and returns is SI.
"""

from __future__ import annotations

import contextlib
import enum
import functools
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.pdo.base import PDO_NOT_VALID, PdoMap
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from daq_service.actuation.drives import DriveState
from drivers.base import DriverError
from simulated_hw.motors import COUNTS_PER_REV

EDS_PATH = Path(__file__).with_name("cia402.eds")  # package data (pyproject: drivers = ["canopen/*.eds"])

# python-can's socketcand client warns on every TCP read that ends mid-frame, which is normal.
logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
log = logging.getLogger(__name__)

# Controlword (0x6040) commands, CiA 402's names.
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07  # from operation enabled: "disable operation" (transition 5)
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80  # on its rising edge
SW_FAULT = 0x0008  # statusword bit 3
MODE_CSP = 8  # 0x6060: cyclic synchronous position
NMT_OPERATIONAL = 5

RPDO1 = struct.Struct("<Hi")  # controlword, target position: the layout written at start
TPDO1 = struct.Struct("<Hi")  # statusword, position actual value
TPDO2 = struct.Struct("<ih")  # velocity actual value, torque actual value
INT32 = (-(2**31), 2**31 - 1)
HISTORY = 64  # TPDOs kept a drive (320 ms at a 5 ms SYNC): a reading as late as that is paired with its own
CARRY_MAX_S = 0.05  # a TPDO's angle is carried on at its velocity this far at most
TARGET_RATE_GAP_S = 0.02  # two targets further apart than this: no rate between them (a new stream)
STAMP_SIGMA_S = 1e-4  # a TPDO's timestamp against the springs' sample time (1 sigma)
SAME_CLOCK_S = 0.001  # a frame's timestamp this far ahead of the host's clock is still taken as one of it


class State(enum.Enum):
    """The CiA 402 power state machine's states: (statusword mask, value) for each."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")


def drive_state(statusword: int) -> State | None:
    """The state a statusword says, or None for a combination of bits CiA 402 does not define."""
    for s in State:
        mask, value = s.value
        if statusword & mask == value:
            return s
    return None


def toward_enabled(state: State | None, controlword: int) -> int:
    """The next controlword on the way to operation enabled, one transition at a time (each is seen
    in a statusword before the next is sent); a fault is reset by a rising edge of bit 7."""
    if state is State.FAULT:
        return CW_DISABLE_VOLTAGE if controlword & CW_FAULT_RESET else CW_FAULT_RESET
    if state is State.SWITCH_ON_DISABLED:
        return CW_SHUTDOWN
    if state is State.READY_TO_SWITCH_ON:
        return CW_SWITCH_ON
    if state in (State.SWITCHED_ON, State.OPERATION_ENABLED):
        return CW_ENABLE_OPERATION
    # Quick stop active: back through switch on disabled (transition 16 depends on the drive's
    # 0x605A); not ready to switch on, fault reaction active: the drive moves on by itself.
    return CW_DISABLE_VOLTAGE


def holding(state: State | None) -> int:
    """The controlword that stops a drive following its target without cutting a held shaft loose:
    disable operation where the power stage is on, and no transition anywhere else."""
    if state in (State.OPERATION_ENABLED, State.SWITCHED_ON):
        return CW_SWITCH_ON
    if state is State.READY_TO_SWITCH_ON:
        return CW_SHUTDOWN
    if state is State.QUICK_STOP_ACTIVE:
        return CW_QUICK_STOP
    return CW_DISABLE_VOLTAGE


class CanopenDriveError(DriverError):
    """The bus or a drive: a one-line message naming which, and what to do about it."""

    code = "canopen_drive_error"


def angles_at(
    at: float, stamps: np.ndarray, angles: np.ndarray, velocities: np.ndarray, latest_velocity: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each drive's angle at time ``at`` from its TPDOs, and its uncertainty (1 sigma, the angle's
    unit). Rows: drives; columns: the history by TPDO count (column c - 1 holds the TPDO before
    column c's, cyclically), NaN stamps where empty. The last TPDO at or before ``at`` (else the
    earliest) is carried on at its velocity (the drive's latest where its TPDO2 was not matched) for
    at most ``CARRY_MAX_S``; how far off that can be is how much the velocity changed from the TPDO
    before (its own, else the mean between the two), over the time carried, plus the velocity over
    ``STAMP_SIGMA_S`` (the timestamps')."""
    rows = np.arange(stamps.shape[0])
    known = np.where(np.isnan(stamps), -np.inf, stamps)
    before = np.where(known <= at, known, -np.inf)
    j = np.argmax(before, axis=1)
    none_before = np.isinf(before[rows, j])
    if none_before.any():
        earliest = np.argmin(np.where(np.isnan(stamps), np.inf, stamps), axis=1)
        j = np.where(none_before, earliest, j)
    t, angle, v = stamps[rows, j], angles[rows, j], velocities[rows, j]
    v = np.where(np.isnan(v), latest_velocity, v)
    # The TPDO before (cyclically: column -1 is the last); its velocity unmatched, the mean between the two.
    v_before = velocities[rows, j - 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (angle - angles[rows, j - 1]) / (t - stamps[rows, j - 1])
    v_before = np.where(np.isnan(v_before), mean, v_before)
    change = np.where(np.isfinite(v_before), np.abs(v - v_before), np.abs(v))
    dt = np.clip(np.nan_to_num(at - t), -CARRY_MAX_S, CARRY_MAX_S)
    return angle + v * dt, change * np.abs(dt) + np.abs(v) * STAMP_SIGMA_S


def describe_bus(config: Mapping[str, Any]) -> str:
    """A bus config in words, for messages: 'socketcand can0 at 127.0.0.1:29536'."""
    where = f"{config.get('interface', '?')} {config.get('channel', '')}".strip()
    if "host" in config:
        where += f" at {config['host']}:{config.get('port', '?')}"
    return f"bus {where}"


# A few error codes (CiA 301, CiA 402) in words; the library's EmcyError knows only their class.
ERROR_CODES = {
    0x2310: "continuous over-current",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature device",
    0x7121: "motor blocked",
    0x8130: "heartbeat or life guard error",
    0x8611: "following error",
}


def _fault_reason(emcy: EmcyError | None, statusword: int) -> str:
    """Why a drive is in fault: its last EMCY's error code, else its statusword."""
    if emcy is None:
        return f"statusword 0x{statusword:04X}"
    return f"error code 0x{emcy.code:04X}, {ERROR_CODES.get(emcy.code) or emcy.get_desc() or 'unknown'}"


def _ms_up(seconds: float) -> float:
    """A silence to the millisecond above, so that one just past its timeout never reads as equal to it."""
    return math.ceil(seconds * 1000.0) / 1000.0


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def open_bus(config: Mapping[str, Any]) -> can.BusABC:
    """``can.Bus(**config)``, or a ``CanopenDriveError`` saying what to check. A socketcand host is
    tried first: python-can's client retries a refused connection for 10 s, logging each try. And
    socketcand gets ``tcp_tune`` unless the config says otherwise: without it (TCP_NODELAY,
    TCP_QUICKACK) Nagle holds the second and later RPDOs of a cycle until the first is acknowledged,
    which put every target 20 ms late on loopback (18 SYNCs at 1 ms), where with it a target is
    read back 2 SYNCs later, as on the virtual bus."""
    where = describe_bus(config)
    if config.get("interface") == "socketcand":
        config = {"tcp_tune": True, **config}
        try:
            with socket.create_connection((str(config["host"]), int(config["port"])), timeout=2.0):
                pass
        except (OSError, KeyError, ValueError) as e:
            raise CanopenDriveError(
                f"{where}: cannot connect ({_one_line(e)}): is socketcand running there, on that port?"
            ) from None
    try:
        return can.Bus(**config)
    except (can.CanError, ValueError, TypeError, OSError, ImportError) as e:
        raise CanopenDriveError(
            f"{where}: cannot open it ({_one_line(e)}): check the interface name, channel and options"
        ) from None


class CanopenDrives:
    """CiA 402 drives in CSP on one CAN bus, one node per cable in cable order (see the module)."""

    def __init__(
        self,
        bus: Mapping[str, Any],
        node_ids: Sequence[int],
        *,
        counts_per_rev: int = COUNTS_PER_REV,
        rated_torque_nm: float | Sequence[float] | None = None,
        sync_period_s: float = 1e-3,
        heartbeat_timeout_s: float = 0.1,
        velocity_unit_rad_s: float | None = None,
        eds: str | Path = EDS_PATH,
        sdo_timeout_s: float = 0.5,
        transition_timeout_s: float = 1.0,
    ) -> None:
        ids = [int(i) for i in node_ids]
        if not ids or len(set(ids)) != len(ids) or not all(1 <= i <= 127 for i in ids):
            raise ValueError(f"node ids {ids}: give one distinct id in 1-127 per cable")
        if not (sync_period_s > 0 and heartbeat_timeout_s > 0 and counts_per_rev > 0):
            raise ValueError("sync_period_s, heartbeat_timeout_s and counts_per_rev must be positive")
        self._ids = tuple(ids)
        self._where = describe_bus(bus)
        self._rad_per_count = 2.0 * math.pi / counts_per_rev
        self._counts_per_rev = counts_per_rev
        self._velocity_unit = self._rad_per_count if velocity_unit_rad_s is None else float(velocity_unit_rad_s)
        self._sync_period = float(sync_period_s)
        self._timeout = float(heartbeat_timeout_s)
        self._transition_timeout = float(transition_timeout_s)
        n = len(ids)
        self._lock = threading.Lock()  # the last TPDOs and heartbeats, written by the network's thread
        self._received = threading.Condition(self._lock)
        self._statusword = np.zeros(n, dtype=np.int64)
        self._position = np.zeros(n, dtype=np.int64)  # counts
        self._velocity = np.zeros(n, dtype=np.int64)  # velocity units
        self._torque = np.zeros(n, dtype=np.int64)  # per thousand of the rated torque
        self._tpdo1_count = np.zeros(n, dtype=np.int64)
        self._tpdo2_count = np.zeros(n, dtype=np.int64)
        now = time.monotonic()
        self._tpdo_at = np.full(n, now)  # a silence is counted from the start
        self._cycle = 0  # the newest SYNC cycle seen (the highest TPDO1 count)
        # Each drive's last HISTORY TPDOs: when they were on the bus (the host's unix clock), the
        # position (counts) and the velocity (rad/s, NaN until its TPDO2 is matched), by TPDO1 count.
        self._hist_t = np.full((n, HISTORY), np.nan)
        self._hist_pos = np.zeros((n, HISTORY))
        self._hist_vel = np.full((n, HISTORY), np.nan)
        # The newest target given (rad), the time it is for (the host's unix clock), and the stream's rate (rad/s).
        self._next: tuple[np.ndarray, float, np.ndarray] | None = None
        self._heartbeat_at = np.full(n, now)
        self._nmt = [0] * n
        self._emcy: list[EmcyError | None] = [None] * n
        self._op_lock = threading.RLock()  # one enable or disable at a time
        self._tx_lock = threading.Lock()  # _enabled, _controlword and the RPDOs sent with them
        self._enabled = False
        self._controlword = [CW_DISABLE_VOLTAGE] * n
        self._closed = False
        self._network = canopen.Network(open_bus(bus))
        self._network.NOTIFIER_CYCLE = 0.1  # how long its thread may take to notice a stop
        try:
            self._network.connect()
            self._nodes = [self._add_node(k, i, str(eds), sdo_timeout_s) for k, i in enumerate(ids)]
            self._rated_nm = self._rated_torques(rated_torque_nm)
            self._rpdo = [self._configure(k, node) for k, node in enumerate(self._nodes)]
            for node in self._nodes:
                node.nmt.state = "OPERATIONAL"
            self._await(lambda: all(s == NMT_OPERATIONAL for s in self._nmt), self._transition_timeout)
            for k, s in enumerate(self._nmt):
                if s != NMT_OPERATIONAL:
                    raise CanopenDriveError(
                        f"node {ids[k]} on {self._where} did not go OPERATIONAL (its heartbeat says "
                        f"{NMT_STATES.get(s, s)}): check its error register (0x1001) and EMCY messages"
                    )
            self._network.sync.start(self._sync_period)
            self._await(lambda: bool(np.all(self._tpdo1_count > 0) and np.all(self._tpdo2_count > 0)), 1.0)
            for k in range(n):
                if not (self._tpdo1_count[k] and self._tpdo2_count[k]):
                    raise CanopenDriveError(
                        f"node {ids[k]} on {self._where} sends no TPDO on SYNC: check its PDO configuration "
                        "(0x1800-0x1801, 0x1A00-0x1A01) and that it takes SYNC (COB-ID 0x080)"
                    )
        except BaseException:
            self._shutdown_network()
            raise

    # -- start -------------------------------------------------------------------------------

    def _add_node(self, k: int, node_id: int, eds: str, sdo_timeout_s: float) -> canopen.RemoteNode:
        node = self._network.add_node(node_id, eds)
        node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        node.nmt.add_heartbeat_callback(functools.partial(self._on_heartbeat, k))
        node.emcy.add_callback(functools.partial(self._on_emcy, k))
        try:
            device_type = int(node.sdo[0x1000].raw)
        except SdoCommunicationError:
            raise CanopenDriveError(
                f"node {node_id} does not answer SDO on {self._where} (no reply to a read of 0x1000 in "
                f"{sdo_timeout_s:g} s): check that the drive is powered and on this bus, that its node id is "
                f"{node_id}, and the bus's bit rate and termination"
            ) from None
        except SdoAbortedError as e:
            raise CanopenDriveError(f"node {node_id} refused a read of its device type 0x1000 ({e})") from None
        if device_type & 0xFFFF != 402:
            raise CanopenDriveError(
                f"node {node_id} on {self._where} is not a CiA 402 drive (device type 0x{device_type:08X}): "
                "give the node ids of the motor drives, in cable order"
            )
        return node

    def _rated_torques(self, given: float | Sequence[float] | None) -> np.ndarray:
        n = len(self._ids)
        if given is not None:
            rated = np.broadcast_to(np.asarray(given, dtype=float), (n,)).copy()
            if not np.all(rated > 0):
                raise ValueError(f"rated torques {rated.tolist()} N m: give positive ones")
            return rated
        rated = np.zeros(n)
        for k, node in enumerate(self._nodes):
            try:
                rated[k] = int(node.sdo[0x6076].raw) / 1000.0  # mN m
            except (SdoAbortedError, SdoCommunicationError) as e:
                raise CanopenDriveError(
                    f"node {self._ids[k]}: no motor rated torque (0x6076: {e}): give rated_torque_nm"
                ) from None
            if rated[k] <= 0:
                raise CanopenDriveError(
                    f"node {self._ids[k]} says its motor rated torque (0x6076) is 0 mN m: commission the "
                    "drive, or give rated_torque_nm"
                )
        return rated

    def _configure(self, k: int, node: canopen.RemoteNode) -> PdoMap:
        """PDOs, heartbeat, CSP, over SDO in PRE-OPERATIONAL; RPDO1 is returned, to send targets on."""
        node_id = self._ids[k]
        step = "PDO configuration (0x1400-0x1A01)"
        try:
            node.nmt.state = "PRE-OPERATIONAL"  # where a PDO mapping may be changed
            node.rpdo.read(from_od=True)  # the EDS's COB-IDs, without an SDO read of each entry
            node.tpdo.read(from_od=True)
            used = {
                (0x1400, 1): (0x6040, 0x607A),
                (0x1800, 1): (0x6041, 0x6064),
                (0x1800, 2): (0x606C, 0x6077),
            }
            for base, pdos in ((0x1400, node.rpdo), (0x1800, node.tpdo)):
                for number in list(pdos):
                    pdo_map = pdos[number]
                    objects = used.get((base, number))
                    if objects is None:
                        pdo_map.enabled = False
                        pdo_map.com_record[1].raw = (pdo_map.cob_id or 0) | PDO_NOT_VALID
                        continue
                    pdo_map.clear()
                    for index in objects:
                        if pdo_map.add_variable(index) is None:
                            raise CanopenDriveError(f"node {node_id}: the EDS has no object 0x{index:04X} to map")
                    pdo_map.trans_type = 1
                    pdo_map.enabled = True
                    pdo_map.save()
            step = "producer heartbeat time (0x1017)"
            heartbeat_ms = int(node.sdo[0x1017].raw)
            if heartbeat_ms == 0 or heartbeat_ms > self._timeout * 1000.0 / 2.0:
                node.sdo[0x1017].raw = max(1, int(self._timeout * 1000.0 / 4.0))
            step = "encoder resolution (0x608F)"
            with contextlib.suppress(KeyError, SdoAbortedError):  # an EDS or a drive without it
                increments, revolutions = int(node.sdo[0x608F][1].raw), int(node.sdo[0x608F][2].raw)
                if revolutions and increments != self._counts_per_rev * revolutions:
                    raise CanopenDriveError(
                        f"node {node_id}: its encoder resolution (0x608F) is {increments} counts in "
                        f"{revolutions} turns, not {self._counts_per_rev} a turn: give counts_per_rev="
                        f"{increments / revolutions:g}"
                    )
            step = "mode of operation CSP (0x6060 = 8)"
            node.sdo[0x6060].raw = MODE_CSP
            deadline = time.monotonic() + self._transition_timeout
            while (mode := int(node.sdo[0x6061].raw)) != MODE_CSP:
                if time.monotonic() > deadline:
                    raise CanopenDriveError(
                        f"node {node_id}: mode of operation display (0x6061) says {mode}, not {MODE_CSP} (CSP): "
                        "the drive does not run cyclic synchronous position"
                    )
                time.sleep(0.01)
        except SdoCommunicationError as e:
            raise CanopenDriveError(
                f"node {node_id} on {self._where} stopped answering SDO during its {step} ({e}): check the bus"
            ) from None
        except SdoAbortedError as e:
            raise CanopenDriveError(f"node {node_id} refused its {step} over SDO ({e})") from None
        node.tpdo[1].add_callback(functools.partial(self._on_tpdo1, k))
        node.tpdo[2].add_callback(functools.partial(self._on_tpdo2, k))
        rpdo: PdoMap = node.rpdo[1]
        return rpdo

    # -- the network's thread ----------------------------------------------------------------

    @staticmethod
    def _on_bus_at(pdo_map: PdoMap) -> float:
        """When a frame was on the bus, on the host's unix clock: its timestamp (SocketCAN's receive
        time, an adapter's, a socketcand gateway's) when it is one of the host's clock (from the
        last second, not ahead of now), else the time it is taken here. A gateway or adapter on a
        clock of its own must be synchronised with the host's (NTP, PTP): its stamps are taken as
        they are. They are not mapped by their least delays (``drivers.clock``): a frame's delay
        varies with the bus's load and the host's, and a second of late frames would read as an
        offset of the clocks."""
        now = time.time()
        stamp = pdo_map.timestamp
        return stamp if stamp and now - 1.0 <= stamp <= now + SAME_CLOCK_S else now

    def _on_tpdo1(self, k: int, pdo_map: PdoMap) -> None:
        statusword, position = TPDO1.unpack_from(pdo_map.data)
        now = time.monotonic()
        with self._lock:
            self._statusword[k], self._position[k] = statusword, position
            self._tpdo1_count[k] += 1
            self._tpdo_at[k] = now
            cycle = int(self._tpdo1_count[k])
            slot = cycle % HISTORY
            self._hist_t[k, slot], self._hist_pos[k, slot] = self._on_bus_at(pdo_map), position
            self._hist_vel[k, slot] = math.nan
            sync_at = self._hist_t[k, slot]
            new_cycle = cycle > self._cycle
            if new_cycle:  # this SYNC's first TPDO1
                self._cycle = cycle
            self._received.notify_all()
        if new_cycle:
            self._send_next(sync_at)

    def _on_tpdo2(self, k: int, pdo_map: PdoMap) -> None:
        velocity, torque = TPDO2.unpack_from(pdo_map.data)
        with self._lock:
            self._velocity[k], self._torque[k] = velocity, torque
            self._tpdo2_count[k] += 1
            # Sampled at the same SYNC as the drive's newest TPDO1 when it was on the bus within half a period of it.
            slot = int(self._tpdo1_count[k]) % HISTORY
            if abs(self._on_bus_at(pdo_map) - self._hist_t[k, slot]) < self._sync_period / 2:
                self._hist_vel[k, slot] = velocity * self._velocity_unit
            self._received.notify_all()

    def _on_heartbeat(self, k: int, nmt_state: int) -> None:
        with self._lock:
            self._heartbeat_at[k] = time.monotonic()
            self._nmt[k] = nmt_state
            self._received.notify_all()

    def _on_emcy(self, k: int, entry: EmcyError) -> None:
        with self._lock:
            self._emcy[k] = entry if entry.code & 0xFF00 else None  # 0x00xx: error reset

    def _await(self, predicate: Callable[[], bool], timeout: float) -> bool:
        with self._received:
            return self._received.wait_for(predicate, timeout)

    # -- the Drives protocol -----------------------------------------------------------------

    @property
    def n(self) -> int:
        return len(self._ids)

    @property
    def label(self) -> str:
        return f"CiA 402 drives in CSP, nodes {', '.join(map(str, self._ids))} on {self._where}, SYNC every " + (
            f"{self._sync_period * 1e3:g} ms"
        )

    @property
    def latency_s(self) -> float:
        """Four periods at most: a target waits for the next SYNC's TPDOs to be sent, is taken at
        the SYNC after (or, when those TPDOs were late on the bus, at the one after that), and is
        reached along a line over the period after it."""
        return 4.0 * self._sync_period

    @property
    def node_ids(self) -> tuple[int, ...]:
        return self._ids

    def enable(self) -> None:
        """Every drive to operation enabled, one transition a step, its target where its shaft is; a
        fault is reset on the way. A ``CanopenDriveError`` names a drive that does not get there."""
        self._check_open()
        with self._op_lock:
            if lost := self._link_faults(time.monotonic()):
                raise CanopenDriveError(f"cannot enable: {'; '.join(lost)}")
            deadline = time.monotonic() + self._transition_timeout
            controlwords = list(self._controlword)
            while True:
                with self._lock:
                    statuswords, counts = self._statusword.tolist(), self._position.copy()
                states = [drive_state(sw) for sw in statuswords]
                if all(s is State.OPERATION_ENABLED for s in states):
                    break
                if time.monotonic() > deadline:
                    raise self._not_enabled(states, statuswords)
                controlwords = [toward_enabled(s, cw) for s, cw in zip(states, controlwords, strict=True)]
                with self._tx_lock:
                    self._controlword = controlwords
                    self._send(controlwords, counts)
                self._await_tpdos(2, deadline)
            with self._tx_lock:  # what every later RPDO carries (the loop may not have run at all)
                self._controlword = [CW_ENABLE_OPERATION] * self.n
                self._enabled, self._next = True, None

    def disable(self) -> None:
        """Every drive to disable operation (switched on: holding, see the module) at the next SYNC;
        waits for their statuswords to say so."""
        self._check_open()
        with self._op_lock:
            deadline = time.monotonic() + self._transition_timeout
            while True:
                with self._lock:
                    statuswords, counts = self._statusword.tolist(), self._position.copy()
                states = [drive_state(sw) for sw in statuswords]
                with self._tx_lock:
                    self._enabled = False
                    self._controlword = [holding(s) for s in states]
                    self._send(self._controlword, counts)
                if not any(s is State.OPERATION_ENABLED for s in states):
                    return
                if lost := self._link_faults(time.monotonic()):  # sent, but no statusword will say so
                    raise CanopenDriveError(f"cannot confirm the disable: {'; '.join(lost)}")
                if time.monotonic() > deadline:
                    k = next(k for k, s in enumerate(states) if s is State.OPERATION_ENABLED)
                    raise CanopenDriveError(
                        f"node {self._ids[k]} is still in operation enabled {self._transition_timeout:g} s after "
                        "'disable operation' (controlword 0x07): it may not hold; cut its power stage (STO)"
                    )
                self._await_tpdos(2, deadline)

    def command(self, position_rad: np.ndarray, at: float | None = None) -> None:
        """Each drive's next target angle (rad): sent once a SYNC, in each drive's RPDO1 right after
        that SYNC's first TPDO1, and taken at the SYNC after (a caller at the sample rate loads the
        bus no more than one at the SYNC's); nothing while not enabled.

        A drive in CSP takes one target a SYNC and moves to it along a line over the period, so the
        targets must be the path at the SYNCs' instants. The caller's come at its own rate, out of
        step with SYNC, each for the time ``at`` (the host's unix clock: the reading it was made
        from; None: now): the newest is carried on at the stream's rate (from the one before it,
        when they are at most ``TARGET_RATE_GAP_S`` apart) to the SYNC that will take it. Sent as they
        came, a SYNC would take two of them and the next three, and the drive's speed would jump
        by a half from period to period."""
        target = np.asarray(position_rad, dtype=float)
        if target.shape != (self.n,) or not np.all(np.isfinite(target)):
            raise ValueError(f"a drive target of shape {target.shape}: give {self.n} finite angles (rad)")
        self._check_open()
        now = time.time() if at is None or math.isnan(at) else at
        with self._tx_lock:
            if self._enabled:
                last = self._next
                rate = (target - last[0]) / (now - last[1]) if last and 0 < now - last[1] <= TARGET_RATE_GAP_S else None
                self._next = (target.copy(), now, np.zeros(self.n) if rate is None else rate)

    def _send_next(self, sync_at: float) -> None:
        """The newest target carried on to the SYNC after the one on the bus at ``sync_at`` (the
        host's unix clock), once a SYNC (from the network's thread, at the SYNC's first TPDO1)."""
        with self._tx_lock:
            if not self._enabled or self._next is None or self._closed:
                return
            target, given_at, rate = self._next
            taken_at = sync_at + self._sync_period
            ahead = min(max(taken_at - given_at, 0.0), 2.0 * self._sync_period)
            counts = np.clip(np.rint((target + rate * ahead) / self._rad_per_count), *INT32).astype(np.int64)
            try:
                self._send(self._controlword, counts)
            except CanopenDriveError as e:  # said by the silence that follows (state's link faults)
                log.warning("%s", e)

    def state(self, at: float | None = None) -> DriveState:
        """The drives in SI, their angles at the time ``at`` (the host's unix clock; None: now), and
        a fault naming each node in fault, silent, or not OPERATIONAL.

        A TPDO is a drive sampled at a SYNC; a spring sensor's sample is taken at a time of its own.
        Each drive's angle at ``at`` is the TPDO on the bus last before it (of the last ``HISTORY``),
        carried on at that TPDO's velocity for the time between them (at most ``CARRY_MAX_S``), so
        that the winding and the springs' stretch a reading puts together are of one moment: a
        drive at 30 rad/s moves 30 mrad (150 um of cable on a 5 mm drum) in a millisecond."""
        at = time.time() if at is None or math.isnan(at) else at
        with self._lock:
            now = time.monotonic()
            statuswords = self._statusword.copy()
            heard, tpdo_at, nmt = self._heartbeat_at.copy(), self._tpdo_at.copy(), np.array(self._nmt)
            velocity, torque = self._velocity.copy(), self._torque.copy()
            stamps, positions, velocities = self._hist_t.copy(), self._hist_pos.copy(), self._hist_vel.copy()
            emcy = list(self._emcy)
        timeout = self._timeout
        faults: list[str] = []
        # Each sample asks: the words are made only when something is wrong.
        if np.any(
            (now - heard > timeout) | (nmt != NMT_OPERATIONAL) | (now - tpdo_at > timeout) | (statuswords & SW_FAULT)
        ):
            faults = self._link_faults(now)
            failing = {f.split(":", 1)[0] for f in faults}
            for k, sw in enumerate(statuswords.tolist()):
                if sw & SW_FAULT and f"node {self._ids[k]}" not in failing:
                    faults.append(f"node {self._ids[k]}: in fault ({_fault_reason(emcy[k], sw)})")
        mask, value = State.OPERATION_ENABLED.value
        enabled = not faults and bool(np.all(statuswords & mask == value))
        angles, sigma = angles_at(
            at, stamps, positions * self._rad_per_count, velocities, velocity * self._velocity_unit
        )
        return DriveState(
            angles,
            velocity * self._velocity_unit,
            torque * (self._rated_nm / 1000.0),
            enabled,
            "; ".join(faults),
            sigma,
        )

    def close(self) -> None:
        """Disable (holding), stop SYNC, and let go of the bus. The drives stay OPERATIONAL, switched on."""
        if self._closed:
            return
        try:
            self.disable()
        except CanopenDriveError as e:
            log.warning("closing the drives without confirming their disable: %s", e)
        finally:
            self._closed = True
            self._shutdown_network()

    def __enter__(self) -> CanopenDrives:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    # -- helpers -----------------------------------------------------------------------------

    def _send(self, controlwords: Sequence[int], counts: np.ndarray) -> None:
        """Every drive's RPDO1 (call with ``_tx_lock`` held, so that no two senders interleave)."""
        try:
            for k, pdo_map in enumerate(self._rpdo):
                pdo_map.data[:] = RPDO1.pack(controlwords[k], int(counts[k]))
                pdo_map.transmit()
        except (can.CanError, OSError) as e:
            raise CanopenDriveError(f"{self._where}: sending RPDOs failed ({_one_line(e)}): check the bus") from None

    def _await_tpdos(self, count: int, deadline: float) -> None:
        """Until every node sent ``count`` more TPDO1s (a step seen in a statusword), or the deadline."""
        with self._lock:
            want = self._tpdo1_count + count
        self._await(lambda: bool(np.all(self._tpdo1_count >= want)), max(0.0, deadline - time.monotonic()))

    def _link_faults(self, now: float) -> list[str]:
        """Nodes that went silent or left OPERATIONAL: their statuswords are not to be believed."""
        with self._lock:
            heard, tpdo_at, nmt = self._heartbeat_at.copy(), self._tpdo_at.copy(), list(self._nmt)
        faults = []
        for k, node_id in enumerate(self._ids):
            if (silent := now - heard[k]) > self._timeout:
                faults.append(f"node {node_id}: no heartbeat for {_ms_up(silent):g} s (timeout {self._timeout:g} s)")
            elif nmt[k] != NMT_OPERATIONAL:
                faults.append(f"node {node_id}: NMT state {NMT_STATES.get(nmt[k], nmt[k])}, not OPERATIONAL")
            elif (silent := now - tpdo_at[k]) > self._timeout:
                faults.append(
                    f"node {node_id}: no TPDO for {_ms_up(silent):g} s (timeout {self._timeout:g} s): "
                    "SYNC or its PDOs lost"
                )
        return faults

    def _not_enabled(self, states: list[State | None], statuswords: list[int]) -> CanopenDriveError:
        k = next(k for k, s in enumerate(states) if s is not State.OPERATION_ENABLED)
        node_id, sw = self._ids[k], statuswords[k]
        if lost := self._link_faults(time.monotonic()):
            return CanopenDriveError(f"cannot enable: {'; '.join(lost)}")
        state = states[k]
        if state is State.FAULT:
            return CanopenDriveError(
                f"node {node_id} is still in fault after a fault reset ({_fault_reason(self._emcy[k], sw)}): "
                "clear its cause, then enable again"
            )
        label = state.label if state else "not a CiA 402 state"
        return CanopenDriveError(
            f"node {node_id} did not reach operation enabled within {self._transition_timeout:g} s (statusword "
            f"0x{sw:04X}: {label}): check its power stage supply and its error code (0x603F)"
        )

    def _check_open(self) -> None:
        if self._closed:
            raise CanopenDriveError(f"the drives on {self._where} are closed")

    def _shutdown_network(self) -> None:
        self._network.sync.stop()
        try:
            self._network.disconnect()
        except (can.CanError, OSError, RuntimeError) as e:
            log.warning("%s: closing: %s", self._where, _one_line(e))
