"""The serial wire format, version 1 (documented byte by byte in the README).

Payload, little-endian:
  0  u8   version (1)
  1  u8   frame type (1 = sample)
  2  u32  sequence number, wrapping
  6  u64  device timestamp, microseconds
  14 u8   channel count n
  15 u16  status bits (drivers.base.Status, low byte)
  17 i32  counts, n of them
  .. u32  CRC-32 (zlib/IEEE 802.3) of every byte before it
The payload is COBS-encoded and ends with one 0x00 byte, so a reader resynchronises at the next
zero after any garbage.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np
from cobs import cobs

VERSION = 1
TYPE_SAMPLE = 1
HEADER = struct.Struct("<BBIQBH")
CRC = struct.Struct("<I")
MAX_CHANNELS = 64
SEQ_MODULO = 1 << 32


@dataclass(frozen=True, slots=True)
class Frame:
    seq: int
    t_device_us: int
    status: int
    counts: np.ndarray


def encode(frame: Frame) -> bytes:
    counts = np.asarray(frame.counts, dtype="<i4")
    body = (
        HEADER.pack(VERSION, TYPE_SAMPLE, frame.seq % SEQ_MODULO, frame.t_device_us, len(counts), frame.status)
        + counts.tobytes()
    )
    return cobs.encode(body + CRC.pack(zlib.crc32(body))) + b"\x00"


class FrameError(ValueError):
    pass


def decode(packet: bytes) -> Frame:
    """One COBS packet (without its 0x00) -> Frame; FrameError says what is wrong."""
    try:
        raw = cobs.decode(packet)
    except cobs.DecodeError as exc:
        raise FrameError(f"bad COBS: {exc}") from exc
    if len(raw) < HEADER.size + CRC.size:
        raise FrameError(f"short frame: {len(raw)} bytes")
    body, (crc,) = raw[:-4], CRC.unpack(raw[-4:])
    if zlib.crc32(body) != crc:
        raise FrameError("CRC mismatch")
    version, kind, seq, t_us, n, status = HEADER.unpack_from(body)
    if version != VERSION:
        raise FrameError(f"unsupported version {version}")
    if kind != TYPE_SAMPLE:
        raise FrameError(f"unknown frame type {kind}")
    if n > MAX_CHANNELS or len(body) != HEADER.size + 4 * n:
        raise FrameError(f"channel count {n} does not match a {len(body)}-byte frame")
    return Frame(seq, t_us, status, np.frombuffer(body, dtype="<i4", offset=HEADER.size).astype(np.int64))


class StreamDecoder:
    """Bytes in any chunking -> frames; counts what it had to throw away."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[Frame]:
        self._buf += data
        *packets, rest = self._buf.split(b"\x00")
        self._buf = bytearray(rest)
        frames = []
        for packet in packets:
            if not packet:
                continue
            try:
                frames.append(decode(bytes(packet)))
            except FrameError:
                self.bad_frames += 1
        if len(self._buf) > 4096:  # no delimiter for far too long: garbage, not a frame
            self._buf.clear()
            self.bad_frames += 1
        return frames
