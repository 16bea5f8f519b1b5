from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from cobs import cobs

from drivers.serial.codec import Frame, FrameError, StreamDecoder, decode, encode


def frame(seq=7, n=8):
    return Frame(seq, 123_456_789, 0b101, np.arange(n, dtype=np.int64) * 1000 - 3000)


def test_round_trip_and_byte_layout():
    f = frame()
    wire = encode(f)
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    raw = cobs.decode(wire[:-1])
    assert len(raw) == 17 + 4 * 8 + 4
    assert struct.unpack_from("<BBIQBH", raw) == (1, 1, 7, 123_456_789, 8, 0b101)
    assert struct.unpack_from("<I", raw, len(raw) - 4)[0] == zlib.crc32(raw[:-4])
    g = decode(wire[:-1])
    assert (g.seq, g.t_device_us, g.status) == (7, 123_456_789, 0b101)
    np.testing.assert_array_equal(g.counts, f.counts)


def test_sequence_wraps_at_32_bits():
    assert decode(encode(frame(seq=2**32 + 5))[:-1]).seq == 5


@pytest.mark.parametrize(
    "mutate,why",
    [
        (lambda raw: raw[:-1] + bytes([raw[-1] ^ 1]), "CRC mismatch"),
        (lambda raw: b"\x02" + raw[1:-4] + struct.pack("<I", zlib.crc32(b"\x02" + raw[1:-4])), "unsupported version 2"),
        (lambda raw: raw[:10], "short frame"),
    ],
)
def test_bad_frames_say_why(mutate, why):
    raw = cobs.decode(encode(frame())[:-1])
    with pytest.raises(FrameError, match=why):
        decode(cobs.encode(mutate(raw)))


def test_stream_resynchronises_after_garbage_in_any_chunking():
    good = [encode(frame(seq=i)) for i in range(20)]
    corrupt = bytearray(good[5])
    corrupt[10] ^= 0xFF
    stream = b"\x13\x37garbage" + b"".join(good[:5]) + bytes(corrupt) + b"\xff\xfe" + b"".join(good[6:])
    dec = StreamDecoder()
    frames = []
    rng = np.random.default_rng(0)
    i = 0
    while i < len(stream):
        step = int(rng.integers(1, 40))
        frames += dec.feed(stream[i : i + step])
        i += step
    seqs = [f.seq for f in frames]
    # Garbage with no zero in it spoils the frame it runs into, and nothing more: the reader is back
    # in step at the next delimiter.
    assert seqs == [i for i in range(20) if i not in (0, 5, 6)]
    assert dec.bad_frames == 3
