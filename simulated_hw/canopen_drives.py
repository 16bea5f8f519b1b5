"""The simulated bench's motors as CiA 402 servo drives on CANopen: one ``canopen.LocalNode`` per
motor (node ids given, in cable order) with the object dictionary ``drivers/canopen/cia402.eds``, so
that ``drivers.canopen.cia402.CanopenDrives`` runs against them as against EPOS4s.

Served on python-can's virtual bus (a channel, in this process), or behind a socketcand gateway of
its own on 127.0.0.1 (channel ``can0``) that bridges its TCP client to a private virtual channel the
nodes are on. ``simulated_hw.can_device.SocketcandDevice`` is not reused for that: it only sends,
paced by a ``CanFrameSource``, and never reads a client's ``< send >``; sharing its handshake would
mean refactoring it.

Each node, as the library gives it: SDO served from the object dictionary; NMT (boot-up, then
PRE-OPERATIONAL, heartbeat every 0x1017 ms, restarted when a master writes it). Added here:

- PDOs as the node's dictionary says: the EDS's defaults until a master writes 0x1400-0x1A01, taken
  at the next SYNC or NMT command (a PDO is changed while not valid, CiA 301); only in OPERATIONAL.
  An RPDO of transmission type 0-240 is applied at the next SYNC (latched, as a CSP drive takes its
  target), of 254-255 at once; a TPDO of type n goes out at every n-th SYNC with the values sampled
  at that SYNC. Event-driven TPDOs (254-255) are not produced.
- CiA 402: the controlword drives the state machine (``transition``); only mode 8 (CSP) is taken
  (an SDO write of another is refused, 0x06090030); "quick stop active" holds until "disable
  voltage" or "enable operation" (quick stop option codes 5-8); no "fault reaction active" step.
- A fault when its motor is over its torque limit (``torque_limited``) while the drive is powered
  and following (operation enabled, quick stop active): error code 0x8611 (following error: a motor
  at its limit, driven back, does not follow), an EMCY, error register bit 0. A fault reset (rising
  bit 7) clears it once the torque is within the limit again.
- Consumer heartbeat (0x1016) is not monitored: a non-zero entry is refused (0x06090030).
- NMT reset node / communication: the node boots again (the library's slave only changes state).

At each SYNC, in the network's thread: faults, then the TPDOs are sampled, then the latched
RPDOs, then the motors: enabled when every drive is in operation enabled in CSP, disabled as soon
as one leaves it; the targets of all drives given together (``SimulatedMotors.command`` takes the
vector). The physics (``motors.step``) is stepped elsewhere, by the simulated bench: this relays.

A TPDO carries its drive as it was at the SYNC, and its frame the SYNC's time as its timestamp (as
a CAN adapter stamps a frame): the motors' physics is stepped by the bench at the ticks' times,
which on a busy host come after the SYNC that falls between them, so a SYNC's TPDOs go out at the
first step past it, its angles interpolated between the steps on either side (a bench more than
``MAX_TPDO_WAIT_S`` behind, or not stepping at all: at once, carried on at the last step's
velocity). The statusword is the SYNC's.
"""

from __future__ import annotations

import copy
import functools
import logging
import math
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import can
import canopen
import numpy as np
from can.interfaces.virtual import VirtualBus
from canopen.objectdictionary import ODVariable
from canopen.pdo.base import PdoMap
from canopen.sdo import SdoAbortedError

from drivers.canopen.cia402 import CW_FAULT_RESET, EDS_PATH, INT32, MODE_CSP, State
from simulated_hw.motors import COUNTS_PER_REV, SimulatedMotors

log = logging.getLogger(__name__)

ERROR_FOLLOWING = 0x8611  # CiA 402: following error
MAX_INTERPOLATION_S = 0.05  # a SYNC later than this after the last: its targets are taken within this
MAX_TPDO_WAIT_S = 0.15  # a SYNC's TPDOs wait this long at most for the bench's physics to pass it ...
BENCH_IDLE_S = 0.02  # ... and not at all when the bench has not stepped the motors for this long
ABORT_VALUE_RANGE = 0x06090030  # SDO abort: value range of parameter exceeded
POWERED = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
FOLLOWING = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)  # where the motor holds a load itself


def transition(state: State, controlword: int, previous: int, fault_present: bool) -> State:
    """The CiA 402 state machine: the state a drive goes to on a controlword (its transitions 2-16)."""
    if state is State.FAULT:
        reset = controlword & CW_FAULT_RESET and not previous & CW_FAULT_RESET
        return State.SWITCH_ON_DISABLED if reset and not fault_present else State.FAULT
    if state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON) or controlword & CW_FAULT_RESET:
        return state
    if not controlword & 0x02:  # disable voltage: transitions 7, 9, 10, 12
        return State.SWITCH_ON_DISABLED if state in POWERED else state
    if not controlword & 0x04:  # quick stop: 7, 10, 11
        if state is State.OPERATION_ENABLED:
            return State.QUICK_STOP_ACTIVE
        return State.SWITCH_ON_DISABLED if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON) else state
    if not controlword & 0x01:  # shutdown: 2, 6, 8
        ready_from = (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED)
        return State.READY_TO_SWITCH_ON if state in ready_from else state
    if not controlword & 0x08:  # switch on (3), disable operation (5)
        on_from = (State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED)
        return State.SWITCHED_ON if state in on_from else state
    # enable operation: 4, 16, and 3 + 4 from ready to switch on
    enable_from = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.QUICK_STOP_ACTIVE)
    return State.OPERATION_ENABLED if state in enable_from else state


class _StampedVirtualBus(VirtualBus):
    """python-can's virtual bus keeping a sent frame's timestamp (a TPDO's: its SYNC's time), and
    stamping the others (heartbeats, SDO, EMCY) with the time they are sent."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not msg.timestamp:  # a copy: a cyclic task (the heartbeat's) sends the same message again
            msg = copy.copy(msg)
            msg.timestamp = time.time()
        super().send(msg, timeout)


@dataclass(frozen=True)
class _SyncSample:
    """One SYNC's TPDOs, until the motors' physics has passed its time."""

    mono: float  # the host's monotonic clock at the SYNC
    wall: float  # its unix clock: the TPDOs' timestamps
    syncs: int  # the SYNC's count (a TPDO of transmission type n goes at every n-th)
    statuswords: tuple[int, ...]
    operational: tuple[bool, ...]


@dataclass(frozen=True)
class _Tpdo:
    """One synchronous TPDO as mapped: its COB-ID, every how many SYNCs, and its entries (index,
    subindex, byte offset, packing) when all are whole bytes (else None: packed by the library)."""

    pdo_map: PdoMap
    cob_id: int
    every: int
    size: int
    entries: tuple[tuple[int, int, int, struct.Struct], ...] | None

    @classmethod
    def of(cls, pdo_map: PdoMap) -> _Tpdo:
        entries: list[tuple[int, int, int, struct.Struct]] | None = []
        for var in pdo_map.map:
            kind, offset = var.od.data_type, var.offset
            st = None if kind is None else var.od.STRUCT_TYPES.get(kind)
            if entries is None or st is None or offset is None or offset % 8 or var.length != 8 * st.size:
                entries = None
                continue
            entries.append((var.index, var.subindex, offset // 8, st))
        size = sum(var.length for var in pdo_map.map) // 8
        assert pdo_map.cob_id is not None and pdo_map.trans_type is not None  # read from the dictionary
        return cls(pdo_map, pdo_map.cob_id, pdo_map.trans_type, size, None if entries is None else tuple(entries))


@dataclass
class _Drive:
    """One node's CiA 402 side; touched only in the network's thread."""

    k: int  # the motor's index
    node: canopen.LocalNode
    state: State = State.SWITCH_ON_DISABLED
    controlword: int = 0
    mode: int = 0
    target: int = 0  # counts
    error_code: int = 0
    pending: dict[tuple[int, int], bytes] = field(default_factory=dict)  # RPDO data for the next SYNC
    pdo_changed: bool = False
    tpdos: tuple[_Tpdo, ...] = ()  # the synchronous TPDOs as the dictionary maps them now

    def statusword(self, limited: bool) -> int:
        sw = self.state.value[1] | 0x0200  # remote: the controlword is obeyed
        if self.state in POWERED:
            sw |= 0x0010  # voltage enabled
        if self.state is State.OPERATION_ENABLED and self.mode == MODE_CSP:
            sw |= 0x1000  # CSP: the drive follows the command value
        if limited:
            sw |= 0x0800  # internal limit active
        return sw


def _packed(d: _Drive, tpdo: _Tpdo, sampled: dict[int, int]) -> bytes:
    """A TPDO's data: the sampled entries as sampled, the others from the node's dictionary."""
    if tpdo.entries is None:  # entries not of whole bytes: the library packs them
        for var in tpdo.pdo_map.map:
            if var.index in sampled:
                var.raw = sampled[var.index]
            else:
                var.set_data(d.node.get_data(var.index, var.subindex))
        return bytes(tpdo.pdo_map.data)
    data = bytearray(tpdo.size)
    for index, subindex, offset, st in tpdo.entries:
        if index in sampled:
            st.pack_into(data, offset, sampled[index])
        else:
            raw = d.node.get_data(index, subindex)
            data[offset : offset + len(raw)] = raw
    return bytes(data)


class CanopenDriveSimulator:
    """``motors`` served as CiA 402 drives, node ``node_ids[k]`` for motor k; on the virtual bus
    ``channel``, or with ``socketcand`` on a gateway at 127.0.0.1:``port`` (0: a free one). Starts
    at once; ``close`` stops every thread and socket. ``bus_config`` is what a master opens."""

    def __init__(
        self,
        motors: SimulatedMotors,
        node_ids: Sequence[int],
        *,
        channel: str = "miri-drives",
        socketcand: bool = False,
        port: int = 0,
        rated_torque_nm: float | Sequence[float] | None = None,
    ) -> None:
        if len(node_ids) != motors.n:
            raise ValueError(f"{len(node_ids)} node ids for {motors.n} motors: give one per motor")
        self.motors = motors
        self.node_ids = tuple(int(i) for i in node_ids)
        given = [m.torque_max_nm for m in motors.motors] if rated_torque_nm is None else rated_torque_nm
        self.rated_torque_nm = np.broadcast_to(np.asarray(given, dtype=float), (motors.n,)).copy()
        self.syncs = 0  # SYNCs received
        self._last_sync: float | None = None  # host monotonic time of the last SYNC
        self._period = 0.0  # s between the last two SYNCs: each SYNC's targets are interpolated over it
        self._rad_per_count = 2.0 * math.pi / COUNTS_PER_REV
        self._stepped_host = -math.inf  # the host's monotonic clock when the bench last stepped the motors
        self._pending: deque[_SyncSample] = deque()  # SYNCs whose TPDOs wait for the physics to pass them
        self._step_before: tuple[float, np.ndarray] = (motors.stepped_at, motors.angles.copy())
        self._tpdo_lock = threading.Lock()  # the TPDOs go out from the bench's thread or the network's
        self._closed = False
        self.gateway: SocketcandGateway | None = None
        if socketcand:
            channel = f"canopen-sim-{id(self):x}"  # the gateway's side of it, private to this process
            self.gateway = SocketcandGateway(channel, port)
        self.channel = channel
        self._bus = _StampedVirtualBus(channel, receive_own_messages=False, preserve_timestamps=True)
        self.network = canopen.Network(self._bus)
        self.network.NOTIFIER_CYCLE = 0.1
        self._drives = [self._create(k, node_id) for k, node_id in enumerate(self.node_ids)]
        self.network.subscribe(0x080, self._on_sync)
        self.network.subscribe(0x000, self._on_nmt)  # after the nodes' own NMT handlers
        self.network.connect()
        motors.after_step = self._on_step
        for d in self._drives:
            self._boot(d)
        if self.gateway is not None:
            self.gateway.start()

    @property
    def bus_config(self) -> dict[str, Any]:
        if self.gateway is not None:
            return {"interface": "socketcand", "host": "127.0.0.1", "port": self.gateway.port, "channel": "can0"}
        return {"interface": "virtual", "channel": self.channel}

    @property
    def states(self) -> tuple[State, ...]:
        return tuple(d.state for d in self._drives)

    def _create(self, k: int, node_id: int) -> _Drive:
        node = self.network.create_node(node_id, str(EDS_PATH))
        d = _Drive(k, node)
        node.add_read_callback(functools.partial(self._read, d))
        node.add_write_callback(functools.partial(self._write, d))
        for pdo_map in node.rpdo.values():
            pdo_map.add_callback(functools.partial(self._on_rpdo, d))
        return d

    def _boot(self, d: _Drive) -> None:
        """Power-up: the commissioned rated torque, PDOs from the dictionary, boot-up, PRE-OPERATIONAL."""
        d.node.data_store.clear()
        d.node.sdo.download(0x6076, 0, struct.pack("<I", round(self.rated_torque_nm[d.k] * 1000.0)))  # mN m
        d.state, d.controlword, d.mode, d.target, d.error_code = State.SWITCH_ON_DISABLED, 0, 0, 0, 0
        d.pending.clear()
        self._read_pdos(d)
        d.node.nmt.send_command(0x81)  # INITIALISING: sends the boot-up message
        d.node.nmt.send_command(0x80)  # PRE-OPERATIONAL: starts the heartbeat (0x1017)

    def _read_pdos(self, d: _Drive) -> None:
        d.pdo_changed = False
        d.node.rpdo.read()  # from the node's own dictionary (the data a master wrote, else the EDS's)
        d.node.tpdo.read()
        d.tpdos = tuple(
            _Tpdo.of(m)
            for m in d.node.tpdo.values()
            if m.enabled and m.trans_type is not None and 1 <= m.trans_type <= 240
        )

    # -- the object dictionary's live entries ------------------------------------------------

    def _sample(self, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (counts) at ``angles``, velocity (counts/s) and torque (per thousand of rated) of
        every motor at its last step."""
        m = self.motors
        angles = np.clip(angles, m.angle_min, m.angle_max)
        counts = np.clip(np.rint(angles * (COUNTS_PER_REV / (2.0 * math.pi))), *INT32).astype(np.int64)
        velocity = np.clip(np.rint(m.velocities / self._rad_per_count), *INT32).astype(np.int64)
        torque = np.clip(np.rint(m.torques / self.rated_torque_nm * 1000.0), -32768, 32767).astype(np.int64)
        return counts, velocity, torque

    def _read(self, d: _Drive, index: int, subindex: int, od: ODVariable) -> int | None:
        if index == 0x6041:
            return d.statusword(bool(self.motors.torque_limited[d.k]))
        if index in (0x6064, 0x606C, 0x6077):
            counts, velocity, torque = self._sample(self.motors.angles)
            return int({0x6064: counts, 0x606C: velocity, 0x6077: torque}[index][d.k])
        values = {0x6040: d.controlword, 0x6060: d.mode, 0x6061: d.mode, 0x607A: d.target, 0x603F: d.error_code}
        if index in values:
            return values[index]
        if index == 0x1001:
            return 0x01 if d.error_code else 0x00  # error register: generic error
        return None  # the stored value, else the EDS's

    def _write(self, d: _Drive, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        """Every write, over SDO or from an RPDO; a refusal is an SDO abort (an RPDO's is logged)."""
        if 0x1400 <= index < 0x1C00:
            d.pdo_changed = True
            return
        value = od.decode_raw(data)
        if index == 0x1016 and subindex > 0 and value != 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # consumer heartbeat monitoring: not simulated
        if index == 0x6040:
            limited = bool(self.motors.torque_limited[d.k])
            state = transition(d.state, int(value), d.controlword, limited)
            d.controlword = int(value)
            if d.state is State.FAULT and state is not State.FAULT:
                d.error_code = 0
                d.node.emcy.reset()
            d.state = state
        elif index == 0x6060:
            if value != MODE_CSP:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            d.mode = int(value)
        elif index == 0x607A:
            d.target = int(value)

    # -- the network's thread ----------------------------------------------------------------

    def _operational(self, d: _Drive) -> bool:
        return d.node.nmt.state == "OPERATIONAL"

    def _on_rpdo(self, d: _Drive, pdo_map: PdoMap) -> None:
        if not self._operational(d):
            return
        data = {(var.index, var.subindex): bytes(var.get_data()) for var in pdo_map.map}
        if pdo_map.trans_type is not None and pdo_map.trans_type <= 240:
            d.pending.update(data)  # taken at the next SYNC
        else:
            self._store(d, data)
            self._relay()

    def _store(self, d: _Drive, data: dict[tuple[int, int], bytes]) -> None:
        for (index, subindex), value in data.items():
            try:
                d.node.set_data(index, subindex, value, check_writable=True)
            except SdoAbortedError as e:
                log.warning("node %d: RPDO entry 0x%04X:%02X refused (%s)", d.node.id, index, subindex, e)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.syncs += 1
        now = time.monotonic()
        if self._last_sync is not None:  # the targets taken now are reached over one SYNC period
            self._period = min(now - self._last_sync, MAX_INTERPOLATION_S)
        self._last_sync = now
        limited = self.motors.torque_limited.copy()
        for d in self._drives:
            if d.pdo_changed:
                self._read_pdos(d)
            if limited[d.k] and d.state in FOLLOWING:
                d.state, d.error_code = State.FAULT, ERROR_FOLLOWING
                d.node.emcy.send(ERROR_FOLLOWING, 0x01)
        sample = _SyncSample(
            now,
            time.time(),
            self.syncs,
            tuple(d.statusword(bool(limited[d.k])) for d in self._drives),
            tuple(self._operational(d) for d in self._drives),
        )
        with self._tpdo_lock:
            self._pending.append(sample)
            m = self.motors
            # The bench not stepping (not started, or stopped), or far behind: those SYNCs' TPDOs at
            # once, the shafts carried on from their last step (a disabled drive's are held).
            idle = now - self._stepped_host > BENCH_IDLE_S
            while self._pending and (idle or self._pending[0].mono < now - MAX_TPDO_WAIT_S):
                late = self._pending.popleft()
                ahead = min(max(late.mono - m.stepped_at, 0.0), MAX_INTERPOLATION_S) if m.enabled else 0.0
                self._send_tpdos(late, m.angles + m.velocities * ahead)
        for d in self._drives:
            if d.pending:
                pending, d.pending = d.pending, {}
                self._store(d, pending)
        self._relay()

    def _on_step(self) -> None:
        """After each of the motors' steps (the bench's thread): the TPDOs of the SYNCs it passed."""
        m = self.motors
        t1, a1 = m.stepped_at, m.angles
        with self._tpdo_lock:
            self._stepped_host = time.monotonic()
            t0, a0 = self._step_before
            while self._pending and self._pending[0].mono <= t1:
                sync = self._pending.popleft()
                w = min(max((sync.mono - t0) / (t1 - t0), 0.0), 1.0) if t1 > t0 else 1.0
                self._send_tpdos(sync, a0 + (a1 - a0) * w)
            self._step_before = (t1, a1)

    def _send_tpdos(self, sync: _SyncSample, angles: np.ndarray) -> None:
        """One SYNC's TPDOs, the motors at ``angles`` (the lock held)."""
        counts, velocity, torque = self._sample(angles)
        try:
            for d in self._drives:
                if not sync.operational[d.k]:
                    continue
                sampled = {
                    0x6041: sync.statuswords[d.k],
                    0x6064: int(counts[d.k]),
                    0x606C: int(velocity[d.k]),
                    0x6077: int(torque[d.k]),
                }
                for tpdo in d.tpdos:
                    if sync.syncs % tpdo.every:
                        continue
                    data = _packed(d, tpdo, sampled)
                    self._bus.send(
                        can.Message(timestamp=sync.wall, arbitration_id=tpdo.cob_id, data=data, is_extended_id=False)
                    )
        except can.CanError as e:
            log.warning("TPDOs of SYNC %d not sent: %s", sync.syncs, e)

    def _relay(self) -> None:
        """The drives' state to the motors: all following in CSP, or all held."""
        m = self.motors
        if all(d.state is State.OPERATION_ENABLED and d.mode == MODE_CSP for d in self._drives):
            if not m.enabled:
                m.enable()
            m.command(np.array([d.target for d in self._drives], dtype=float) * self._rad_per_count, self._period)
        elif m.enabled:
            m.disable()

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, node_id = data[0], data[1]
        for d in self._drives:
            if node_id not in (0, d.node.id):
                continue
            if command in (0x81, 0x82):  # reset node, reset communication: boot again
                self._boot(d)
                self._relay()
            elif d.pdo_changed:
                self._read_pdos(d)

    # -- stop --------------------------------------------------------------------------------

    def close(self) -> None:
        """Power off: heartbeats, the network's thread and the gateway stop; the motors hold."""
        if self._closed:
            return
        self._closed = True
        if self.motors.after_step == self._on_step:
            self.motors.after_step = None
        for d in self._drives:
            d.node.nmt.stop_heartbeat()
        self.network.disconnect()
        if self.gateway is not None:
            self.gateway.close()
        self.motors.disable()

    def __enter__(self) -> CanopenDriveSimulator:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


class SocketcandGateway:
    """socketcand on 127.0.0.1 with one channel (``can0``) in raw mode, one client at a time (a new
    one replaces the old): the client's ``< send ID LEN B0 B1 ... >`` go onto the virtual bus
    ``virtual_channel``, and that bus's frames to the client as ``< frame ID SECS.USECS DATA >``.
    Two threads: one reads the client, one forwards the bus, each waking at least every 0.1 s
    to see a stop. Each frame is stamped with the time it was on the bus (the virtual bus's send
    time), as socketcand stamps a frame with its SocketCAN receive time, not the time it got round
    to forwarding it. Frames before the client is in raw mode go nowhere, as on a real gateway; those in
    the 50 ms after it are held until then, so that python-can reads its '< ok >' alone."""

    def __init__(self, virtual_channel: str, port: int = 0, channel: str = "can0") -> None:
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=virtual_channel, receive_own_messages=False)
        self.server = socket.create_server(("127.0.0.1", port))
        self.port: int = self.server.getsockname()[1]
        self.frames_in = 0  # from the client onto the bus
        self.frames_out = 0  # from the bus to the client
        self._client: socket.socket | None = None
        self._mode = "idle"
        self._raw_from = 0.0
        self._inbox = b""
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._serve, name="socketcand-gateway-in", daemon=True),
            threading.Thread(target=self._forward, name="socketcand-gateway-out", daemon=True),
        ]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            client = self._client
            try:
                ready, _, _ = select.select([self.server] + ([client] if client else []), [], [], 0.1)
            except (OSError, ValueError):  # the client was closed by the other thread meanwhile
                continue
            if self.server in ready:
                self._accept()
            elif client is not None and client in ready:
                self._read(client)

    def _accept(self) -> None:
        try:
            client, _ = self.server.accept()
        except OSError:
            return
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._drop()
        with self._send_lock:
            self._client, self._mode, self._inbox = client, "hello", b""
        self._reply(b"< hi >")

    def _read(self, client: socket.socket) -> None:
        try:
            data = client.recv(65536)
        except OSError:
            data = b""
        if not data:
            return self._drop()
        self._inbox += data
        while b">" in self._inbox:
            message, _, self._inbox = self._inbox.partition(b">")
            self._command(message.decode(errors="replace").strip().lstrip("<").split())

    def _command(self, words: list[str]) -> None:
        if not words:
            return
        if self._mode == "hello" and words[0] == "open":
            if words[1:] == [self.channel]:
                self._mode = "open"
                self._reply(b"< ok >")
            else:
                self._reply(b"< error unknown channel >")
        elif self._mode == "open" and words == ["rawmode"]:
            # python-can's client reads this '< ok >' in one recv: no frame may follow it at once.
            self._raw_from = time.monotonic() + 0.05
            self._mode = "raw"
            self._reply(b"< ok >")
        elif self._mode == "raw" and words[0] == "send" and len(words) >= 3:
            try:
                length = int(words[2], 16)
                payload = bytes(int(b, 16) for b in words[3 : 3 + length])
                message = can.Message(arbitration_id=int(words[1], 16), is_extended_id=len(words[1]) > 3, data=payload)
            except ValueError:
                log.warning("socketcand gateway: a bad frame %r", " ".join(words))
                return
            self.bus.send(message)
            self.frames_in += 1

    def _forward(self) -> None:
        while not self._stop.is_set():
            first = self.bus.recv(0.1)
            if first is None:
                continue
            batch = [first]
            while len(batch) < 64 and (m := self.bus.recv(0)) is not None:
                batch.append(m)
            if self._mode != "raw":
                continue
            if (wait := self._raw_from - time.monotonic()) > 0:
                time.sleep(wait)  # held, not dropped: the master's first SDO request may be on its way
            text = "".join(
                f"< frame {m.arbitration_id:08X} {m.timestamp:.6f} {m.data.hex().upper()} >"
                if m.is_extended_id
                else f"< frame {m.arbitration_id:03X} {m.timestamp:.6f} {m.data.hex().upper()} >"
                for m in batch
                if not (m.is_error_frame or m.is_remote_frame)
            )
            if text:
                self._reply(text.encode())
                self.frames_out += len(batch)

    def _reply(self, data: bytes) -> None:
        with self._send_lock:
            client = self._client
            if client is None:
                return
            try:
                client.sendall(data)
                return
            except OSError:
                pass
        self._drop()

    def _drop(self) -> None:
        with self._send_lock:
            if self._client is not None:
                self._client.close()
            self._client, self._mode = None, "idle"

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join(2.0)
        self._drop()
        self.server.close()
        self.bus.shutdown()
