"""The bench's CAN frames, laid out in ``miri.dbc`` and coded with cantools.

One cycle (one sample) is one data frame per channel, then a Sync frame:
- Spring, 0x280 + node, 6 bytes: Adc int32, Status u4, Cycle u4, Crc u8;
- Encoder, 0x180 + node, 8 bytes: Position int32, Velocity int16, Status u4, Cycle u4, Crc u8;
- Sync, 0x080, 8 bytes: Counter u32 (the sample's sequence number), DeviceTime u32 (us).
Cycle is Counter mod 16, so a frame can never be taken into the wrong cycle; Crc is CRC-8
(polynomial 0x1D, init 0xFF) over the identifier's two bytes and the payload before it, which
catches a corrupted payload that the bus's own CRC let through (a gateway, a faulty adapter).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib import resources

import cantools

SYNC_ID, ENCODER_BASE, SPRING_BASE = 0x080, 0x180, 0x280
MAX_NODE = 0x7F
CYCLE_MODULO = 16


@cache
def database() -> cantools.database.Database:
    with resources.as_file(resources.files("drivers.can") / "miri.dbc") as path:
        return cantools.database.load_file(str(path))


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_TABLE = _crc_table()


def crc8(can_id: int, payload: bytes) -> int:
    crc = 0xFF
    for b in can_id.to_bytes(2, "little") + payload:
        crc = _TABLE[crc ^ b]
    return crc


class FrameError(ValueError):
    pass


@dataclass(frozen=True, slots=True)
class ChannelFrame:
    kind: str  # "spring" or "encoder"
    node: int
    counts: int
    velocity: int
    status: int
    cycle: int


@dataclass(frozen=True, slots=True)
class SyncFrame:
    counter: int
    device_time_us: int


def _encode(name: str, can_id: int, fields: dict) -> bytes:
    msg = database().get_message_by_name(name)
    raw = bytearray(msg.encode({**fields, "Crc": 0}))
    raw[-1] = crc8(can_id, bytes(raw[:-1]))
    return bytes(raw)


def spring_frame(node: int, adc: int, status: int, cycle: int) -> tuple[int, bytes]:
    can_id = SPRING_BASE + node
    return can_id, _encode("Spring", can_id, {"Adc": adc, "Status": status, "Cycle": cycle % CYCLE_MODULO})


def encoder_frame(node: int, position: int, velocity: int, status: int, cycle: int) -> tuple[int, bytes]:
    can_id = ENCODER_BASE + node
    return can_id, _encode("Encoder", can_id, {"Position": position, "Velocity": velocity, "Status": status,
                                               "Cycle": cycle % CYCLE_MODULO})


def sync_frame(counter: int, device_time_us: int) -> tuple[int, bytes]:
    fields = {"Counter": counter % 2**32, "DeviceTime": device_time_us % 2**32}
    return SYNC_ID, database().get_message_by_name("Sync").encode(fields)


def decode(can_id: int, data: bytes) -> ChannelFrame | SyncFrame | None:
    """A frame of ours -> its fields; None for an identifier that is not ours; FrameError if broken."""
    db = database()
    if can_id == SYNC_ID:
        msg = db.get_message_by_name("Sync")
    elif SPRING_BASE < can_id <= SPRING_BASE + MAX_NODE:
        msg = db.get_message_by_name("Spring")
    elif ENCODER_BASE < can_id <= ENCODER_BASE + MAX_NODE:
        msg = db.get_message_by_name("Encoder")
    else:
        return None
    if len(data) != msg.length:
        raise FrameError(f"{msg.name} 0x{can_id:03X}: {len(data)} bytes, expected {msg.length}")
    fields = msg.decode(bytes(data), decode_choices=False, scaling=False)
    if msg.name == "Sync":
        return SyncFrame(fields["Counter"], fields["DeviceTime"])
    if crc8(can_id, bytes(data[:-1])) != fields["Crc"]:
        raise FrameError(f"{msg.name} 0x{can_id:03X}: CRC mismatch")
    if msg.name == "Spring":
        return ChannelFrame("spring", can_id - SPRING_BASE, fields["Adc"], 0, fields["Status"], fields["Cycle"])
    return ChannelFrame("encoder", can_id - ENCODER_BASE, fields["Position"], fields["Velocity"], fields["Status"],
                        fields["Cycle"])
