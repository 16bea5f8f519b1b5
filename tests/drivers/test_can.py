"""The CAN frames against the DBC, the cycle assembler, and channel scaling."""

from __future__ import annotations

import math

import can
import pytest

from drivers.base import Status
from drivers.can.assembler import CycleAssembler
from drivers.can.channels import ChannelConfig
from drivers.can.driver import CanDriver
from drivers.can.protocol import (
    ChannelFrame,
    FrameError,
    SyncFrame,
    crc8,
    database,
    decode,
    encoder_frame,
    spring_frame,
    sync_frame,
)


def test_frames_match_the_dbc():
    db = database()
    assert {m.name: (m.frame_id, m.length) for m in db.messages} == {
        "Sync": (0x080, 8), "Encoder": (0x180, 8), "Spring": (0x280, 6)}
    can_id, data = spring_frame(3, -123456, 2, 21)
    assert can_id == 0x283
    fields = db.get_message_by_name("Spring").decode(data)
    assert fields["Adc"] == -123456 and fields["Status"] == 2 and fields["Cycle"] == 21 % 16
    assert fields["Crc"] == crc8(0x283, data[:-1])
    can_id, data = encoder_frame(5, 2**31 - 1, -300, 1, 7)
    fields = db.get_message_by_name("Encoder").decode(data)
    assert (can_id, fields["Position"], fields["Velocity"], fields["Cycle"]) == (0x185, 2**31 - 1, -300, 7)
    can_id, data = sync_frame(2**32 + 9, 123_000)
    assert decode(can_id, data) == SyncFrame(9, 123_000)


def test_corruption_and_wrong_lengths_are_refused_and_foreign_ids_ignored():
    can_id, data = spring_frame(1, 1000, 0, 0)
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x04
        with pytest.raises(FrameError, match="CRC mismatch"):
            decode(can_id, bytes(bad))
    with pytest.raises(FrameError, match="5 bytes, expected 6"):
        decode(can_id, data[:5])
    assert decode(0x123, b"\x00" * 8) is None


def test_a_cycle_with_a_missing_frame_is_incomplete_and_cycles_never_mix():
    asm = CycleAssembler([("spring", 1), ("spring", 2)])
    f = lambda node, counts, cycle: ChannelFrame("spring", node, counts, 0, 0, cycle)
    assert asm.add(f(1, 10, 0)) is None and asm.add(f(2, 20, 0)) is None
    c = asm.add(SyncFrame(0, 0))
    assert list(c.counts) == [10, 20] and c.missing == ()
    asm.add(f(1, 11, 1))  # node 2's frame of cycle 1 is lost
    c = asm.add(SyncFrame(1, 1000))
    assert c.missing == (1,) and asm.counters.incomplete_cycles == 1
    asm.add(f(1, 12, 2))
    asm.add(f(2, 22, 2))  # Sync of cycle 2 lost; cycle 3's frames arrive
    asm.add(f(1, 13, 3))
    c = asm.add(SyncFrame(3, 3000))
    assert c.counter == 3 and c.missing == (1,) and c.counts[0] == 13  # nothing of cycle 2 in cycle 3
    assert asm.counters.late_frames == 1


def test_encoder_channels_are_cable_displacement_r_theta():
    ch = ChannelConfig(cable="a", kind="encoder", node=1, counts_per_rev=4096, gear_ratio=10.0, pulley_radius_mm=3.4577)
    assert ch.m_per_count == pytest.approx(2 * math.pi * 3.4577e-3 / 40960)
    with pytest.raises(ValueError, match="range_m"):
        ChannelConfig(cable="a", node=1, range_m=(0.01, -0.01))


def test_the_driver_flags_saturation_and_gaps_from_frames():
    chans = [ChannelConfig(cable="a", node=1, range_m=(-0.001, 0.001)), ChannelConfig(cable="b", kind="encoder", node=2)]
    drv = CanDriver({}, ("a", "b"), chans, stuck_after=0)

    def cycle(counter, adc):
        out = None
        for can_id, data in (spring_frame(1, adc, 0, counter), encoder_frame(2, 4096, 0, 0, counter),
                             sync_frame(counter, counter * 1000)):
            out = drv.feed(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), 0.0) or out
        return out

    s = cycle(0, 5000)
    assert s.status == Status(0) and s.values[0] == pytest.approx(5e-4)
    assert s.values[1] == pytest.approx(2 * math.pi * 3.4577e-3)  # one turn of the pulley
    s = cycle(1, 20000)  # 2 mm: beyond the 1 mm range
    assert s.status & Status.SATURATED
    s = cycle(5, 0)
    assert s.status & Status.GAP_BEFORE and drv.counters.gaps == 3
