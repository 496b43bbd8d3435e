"""Tests of bus_tools.can.busload against hand calculations and an independent bit stuffer."""

from __future__ import annotations

import random

import pytest

from bus_tools.can.busload import (
    BusLoadError,
    FrameBits,
    can_fd_dlc_code,
    compute_load,
    format_report,
    frame_bits,
)
from bus_tools.can.codec import CodecError, load_database

DB = load_database()


def bits_msb_first(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def stuff(bits: list[int]) -> list[int]:
    """Independent reference stuffer: the stuffed bit stream."""
    out: list[int] = []
    for bit in bits:
        out.append(bit)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append(1 - bit)
    return out


def fd_header_bits(frame_id: int, dlc: int) -> list[int]:
    # SOF, 11-bit id, RRS, IDE, FDF, res, BRS | ESI, DLC
    return [0] + bits_msb_first(frame_id, 11) + [0, 0, 1, 0, 1] + [0] + bits_msb_first(dlc, 4)


def payload_bits(data: bytes) -> list[int]:
    return [bit for byte in data for bit in bits_msb_first(byte, 8)]


def test_plant_state_frame_by_hand():
    # PLANT_STATE: id 0x110 = 001 0001 0000, 64 bytes (DLC 15), BRS, 500 kbit/s / 2 Mbit/s.
    # Nominal: SOF+ID+RRS+IDE+FDF+res+BRS = 17 bits, plus 1 stuff bit (the id's last four
    # 0s and RRS 0 make five 0s), plus CRC delimiter, ACK slot, ACK delimiter, EOF 7,
    # IFS 3 = 13 bits: 17 + 1 + 13 = 31 bits = 62 us.
    # Data, no dynamic stuffing: ESI 1 + DLC 4 + 512 + stuff count 4 + CRC21 + 7 fixed
    # stuff bits = 549 bits = 274.5 us; total 336.5 us.
    # Worst case: the DLC ends with a run of four 1s, so the payload can add a stuff bit
    # after 1 bit and then every 4 bits: (512 + 4 - 1) // 4 = 128; 677 bits = 338.5 us.
    header = fd_header_bits(0x110, 15)
    assert len(stuff(header)) - len(header) == 1
    best = frame_bits(0x110, 64, stuffing="none")
    assert best == FrameBits(nominal=31, data=549)
    assert best.duration_us(500_000, 2_000_000) == pytest.approx(336.5)
    worst = frame_bits(0x110, 64, stuffing="worst")
    assert worst == FrameBits(nominal=31, data=677)
    assert worst.duration_us(500_000, 2_000_000) == pytest.approx(400.5)
    typical = frame_bits(0x110, 64, stuffing="typical")
    assert 549 < typical.data < 677 and typical.nominal == 31


def test_command_frame_by_hand():
    # ECU_COMMAND: id 0x100 = 001 0000 0000, 32 bytes (DLC 13 = 1101), CRC21.
    # Header stuffing: SOF 0, id 0 0 1, then 0 0 0 0 0 -> stuff, 0 0 0 + RRS 0 + IDE 0 ->
    # stuff: 2 stuff bits, both before BRS: nominal 17 + 2 + 13 = 32 bits.
    # Data: 1 + 4 + 256 + worst (256 + 1 - 1) // 4 = 64 + 4 + 21 + 7 = 357 bits.
    assert frame_bits(0x100, 32) == FrameBits(nominal=32, data=357)
    assert frame_bits(0x100, 32).duration_us(500_000, 2_000_000) == pytest.approx(242.5)


def test_small_fd_frame_uses_crc17():
    # 8 bytes: data phase 1 + 4 + 64 + 4 + CRC17 + 6 fixed stuff bits = 96 without stuffing.
    assert frame_bits(0x188, 8, stuffing="none").data == 96
    assert frame_bits(0x188, 16, stuffing="none").data == 96 + 64
    assert frame_bits(0x188, 20, stuffing="none").data == 1 + 4 + 160 + 4 + 21 + 7


def test_classic_frame_by_hand():
    # Classic, id 0, 8 bytes: SOF + 11 id + RTR + IDE + r0 = 15 zeros -> 3 stuff bits,
    # DLC 1000; 19 header bits; payload 64 + CRC15 = 79 stuffed bits; tail 13.
    # No dynamic stuffing in payload/CRC: 19 + 3 + 79 + 13 = 114 (the textbook 111 + 3).
    # Worst: the header ends on a run of three 0s: (79 + 3 - 1) // 4 = 20 -> 134.
    assert frame_bits(0, 8, is_fd=False, stuffing="none") == FrameBits(nominal=114, data=0)
    assert frame_bits(0, 8, is_fd=False) == FrameBits(nominal=134, data=0)
    with pytest.raises(BusLoadError):
        frame_bits(0, 12, is_fd=False)


def test_fd_without_brs_is_all_nominal():
    with_brs = frame_bits(0x110, 64)
    without = frame_bits(0x110, 64, bitrate_switch=False)
    assert without == FrameBits(nominal=with_brs.nominal + with_brs.data, data=0)


def test_extended_fd_frame():
    # SOF, 11 base id bits, SRR, IDE, 18 id bits, RRS, FDF, res, BRS: 36 arbitration bits.
    frame_id = 0x1ABCDE5
    header = ([0] + bits_msb_first(frame_id >> 18, 11) + [1, 1]
              + bits_msb_first(frame_id & 0x3FFFF, 18) + [0, 1, 0, 1] + [0] + [1, 1, 1, 1])
    header_stuff = len(stuff(header)) - len(header)
    extended = frame_bits(frame_id, 64, is_extended=True, stuffing="none")
    assert extended.nominal + extended.data == 36 + 13 + 1 + 4 + 512 + 4 + 21 + 7 + header_stuff
    assert extended.data >= 549
    with pytest.raises(BusLoadError):
        frame_bits(0x800, 8)


def worst_payload(run_bit: int, run_length: int, n_bits: int) -> list[int]:
    """Payload continuing the header's final run so that stuffing is maximal."""
    bits, bit, run = [], run_bit, run_length
    while len(bits) < n_bits:
        bits.append(bit)
        run += 1
        if run == 5:  # the stuffer inserts 1 - bit; continue with it for 4 more
            bit, run = 1 - bit, 1
    return bits


@pytest.mark.parametrize("frame_id, length", [(0x110, 64), (0x100, 32), (0x188, 8),
                                              (0x128, 20), (0x7FF, 64), (0x000, 12)])
def test_worst_case_bounds_the_real_stuffing_and_is_reached(frame_id, length):
    header = fd_header_bits(frame_id, can_fd_dlc_code(length))
    header_stuff = len(stuff(header)) - len(header)
    none = frame_bits(frame_id, length, stuffing="none")
    worst = frame_bits(frame_id, length, stuffing="worst")
    worst_payload_stuff = (worst.nominal + worst.data) - (none.nominal + none.data)
    assert (none.nominal + none.data) == 17 + 13 + 1 + 4 + 8 * length + 4 + (
        17 + 6 if length <= 16 else 21 + 7) + header_stuff
    rng = random.Random(frame_id)
    for _ in range(200):
        data = bytes(rng.getrandbits(8) for _ in range(length))
        bits = header + payload_bits(data)
        assert len(stuff(bits)) - len(bits) - header_stuff <= worst_payload_stuff
    stuffed_header = stuff(header)
    last = stuffed_header[-1]
    run = next((i for i, b in enumerate(reversed(stuffed_header)) if b != last),
               len(stuffed_header))
    bits = header + worst_payload(last, run, 8 * length)
    assert len(stuff(bits)) - len(bits) - header_stuff == worst_payload_stuff


def test_default_bus_load_is_under_70_percent():
    report = compute_load(DB)
    assert (report.bitrate, report.data_bitrate, report.stuffing) == (500_000, 2_000_000,
                                                                       "worst")
    assert report.total_percent < 70.0
    assert report.total_percent == pytest.approx(sum(r.load_percent for r in report.rows))
    assert {r.name for r in report.rows} == {m.name for m in DB.messages}
    for row in report.rows:
        message = DB.get_message_by_name(row.name)
        assert row.frame_id == message.frame_id and row.dlc_bytes == message.length
        assert row.cycle_ms == message.cycle_time
        assert row.time_us_per_frame == pytest.approx(
            row.bits_nominal / 0.5 + row.bits_data / 2.0)
        assert row.load_percent == pytest.approx(
            100 * row.time_us_per_frame / (1000 * row.cycle_ms))
        assert row.is_fd and row.bitrate_switch
    state = next(r for r in report.rows if r.name == "PLANT_STATE")
    assert 300 <= state.time_us_per_frame <= 420


def test_multiplexed_road_counts_one_frame_per_cycle():
    report = compute_load(DB)
    road = next(r for r in report.rows if r.name == "ENV_ROAD")
    assert road.load_percent == pytest.approx(road.time_us_per_frame / (20 * 1000) * 100)


def test_load_falls_with_data_bitrate_and_with_milder_stuffing_assumptions():
    worst_2m = compute_load(DB).total_percent
    assert compute_load(DB, data_bitrate=4_000_000).total_percent < worst_2m
    typical = compute_load(DB, stuffing="typical").total_percent
    none = compute_load(DB, stuffing="none").total_percent
    assert none <= typical < worst_2m
    with pytest.raises(BusLoadError):
        compute_load(DB, data_bitrate=250_000)
    with pytest.raises(CodecError):
        compute_load(DB, stuffing="optimistic")


def test_format_report_lists_every_message_and_the_total():
    report = compute_load(DB)
    text = format_report(report)
    for message in DB.messages:
        assert message.name in text and f"0x{message.frame_id:03X}" in text
    assert f"{report.total_percent:.2f}" in text
    assert "500 kbit/s" in text and "2 Mbit/s" in text and "worst" in text


def test_dlc_codes():
    assert [can_fd_dlc_code(n) for n in (0, 8, 12, 16, 20, 24, 32, 48, 64)] == [
        0, 8, 9, 10, 11, 12, 13, 14, 15]
    with pytest.raises(BusLoadError):
        can_fd_dlc_code(13)
