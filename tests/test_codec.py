"""Tests of the bus contract (dbc/moose_hil.dbc) and of bus_tools.can.codec."""

from __future__ import annotations

import math
import random
import shutil
import struct

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_tools.can.codec import (
    DBC_PATH_ENV_VAR,
    DEFAULT_DBC_PATH,
    E2E_COUNTER_SIGNAL,
    E2E_CRC_SIGNAL,
    CodecError,
    DatabaseError,
    Decoded,
    Packer,
    Parser,
    SignalRangeError,
    SignalValueError,
    UnknownMessageError,
    WrongSenderError,
    load_database,
)

DB = load_database()
NODES = ("ECU", "PLANT")
MESSAGE_NAMES = sorted(message.name for message in DB.messages)
CAN_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
HYPOTHESIS = settings(deadline=None, max_examples=60,
                      suppress_health_check=[HealthCheck.function_scoped_fixture])


# ---------------------------------------------------------------- helpers

def sender_of(name: str) -> str:
    return DB.get_message_by_name(name).senders[0]


def receiver_of(name: str) -> str:
    return next(node for node in NODES if node != sender_of(name))


def packer_for(name: str) -> Packer:
    return Packer(DB, sender_of(name))


def parser_for(name: str, **kwargs) -> Parser:
    return Parser(DB, receiver_of(name), **kwargs)


def mux_values(name: str) -> list[int | None]:
    message = DB.get_message_by_name(name)
    ids = sorted({i for s in message.signals for i in (s.multiplexer_ids or ())})
    return ids or [None]


def application_signals(name: str, mux: int | None):
    message = DB.get_message_by_name(name)
    return [s for s in message.signals
            if s.name not in (E2E_CRC_SIGNAL, E2E_COUNTER_SIGNAL)
            and (s.multiplexer_ids is None or mux in s.multiplexer_ids)]


def is_integer_signal(signal) -> bool:
    return not signal.is_float and signal.scale == 1 and float(signal.offset).is_integer()


def typical_signals(name: str, mux: int | None = None) -> dict:
    """Mid-range values (the multiplexer set to ``mux``)."""
    values = {}
    for signal in application_signals(name, mux):
        if signal.is_multiplexer:
            values[signal.name] = mux
        elif is_integer_signal(signal):
            values[signal.name] = int(signal.minimum)
        else:
            values[signal.name] = (signal.minimum + signal.maximum) / 2
    return values


def as_float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def as_number(signal, value):
    if isinstance(value, str):
        return next(number for number, choice in signal.choices.items() if str(choice) == value)
    return value


def assert_round_trip(name: str, sent: dict, decoded: Decoded) -> None:
    message = DB.get_message_by_name(name)
    assert decoded.name == name
    assert set(decoded.signals) == set(sent), "decoded signals differ from the sent ones"
    for signal_name, value in sent.items():
        signal = message.get_signal_by_name(signal_name)
        got = as_number(signal, decoded.signals[signal_name])
        want = as_number(signal, value)
        if signal.is_float:
            assert got == pytest.approx(want, rel=2 ** -23, abs=1e-38), signal_name
        elif is_integer_signal(signal):
            assert got == want, signal_name
        else:
            half_step = abs(signal.scale) / 2
            assert abs(got - want) <= half_step * (1 + 1e-6) + 1e-12 * abs(want), (
                f"{name}.{signal_name}: sent {want}, got {got}, half step {half_step}")


def crc16_ccitt_false(data: bytes) -> int:
    """Independent bitwise CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def profile5_crc_ok(frame_id: int, data: bytes) -> bool:
    expected = crc16_ccitt_false(bytes(data[2:]) + bytes([frame_id & 0xFF, frame_id >> 8]))
    return len(data) >= 4 and data[0] | (data[1] << 8) == expected


# ---------------------------------------------------------------- the DBC

def test_dbc_loads_with_the_contract_nodes_and_senders():
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH), strict=True)
    node_names = {node.name for node in db.nodes}
    assert set(NODES) <= node_names
    assert len(db.messages) >= 8
    for message in db.messages:
        assert len(message.senders) == 1 and message.senders[0] in NODES, message.name
        assert message.is_fd, f"{message.name} is not marked CAN FD"
        assert not message.is_extended_frame and message.frame_id < 0x800
        assert message.length in CAN_FD_LENGTHS
        assert message.cycle_time and message.cycle_time > 0, f"{message.name}: no cycle time"


def test_expected_messages_ids_and_priorities():
    names = {m.name for m in DB.messages}
    assert {"PLANT_STATE", "ECU_COMMAND", "ECU_STATUS", "PLANT_STATUS", "ENV_OBSTACLE",
            "ENV_ROAD", "ECU_PLAN_DIAG", "ECU_REFERENCE"} <= names
    ids = {m.name: m.frame_id for m in DB.messages}
    assert ids["ECU_COMMAND"] < ids["PLANT_STATE"] < min(
        ids[n] for n in names - {"ECU_COMMAND", "PLANT_STATE"})
    state = DB.get_message_by_name("PLANT_STATE")
    assert state.length == 64 and state.cycle_time == 1 and state.senders == ["PLANT"]
    command = DB.get_message_by_name("ECU_COMMAND")
    assert command.cycle_time == 1 and command.senders == ["ECU"]
    wanted_state = {"tick", "s", "e", "dpsi", "vx", "vy", "r", "delta", "vx_dot", "vy_dot"} | {
        f"{v}_{i}" for v in ("omega", "alpha", "Fz") for i in range(1, 5)}
    assert wanted_state <= {s.name for s in state.signals}
    assert {"tick_answered", "steer_rate"} | {f"brake_torque_{i}" for i in range(1, 5)} <= {
        s.name for s in command.signals}


def test_every_message_has_the_e2e_header():
    for message in DB.messages:
        crc = message.get_signal_by_name(E2E_CRC_SIGNAL)
        counter = message.get_signal_by_name(E2E_COUNTER_SIGNAL)
        assert (crc.start, crc.length, crc.byte_order) == (0, 16, "little_endian")
        assert (counter.start, counter.length, counter.byte_order) == (16, 8, "little_endian")


def test_ranges_fit_the_raw_bits_and_units_are_given():
    for message in DB.messages:
        for signal in message.signals:
            if signal.is_float:
                assert signal.length == 32
                continue
            raw_lo, raw_hi = ((-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1)
                              if signal.is_signed else (0, (1 << signal.length) - 1))
            phys = sorted((raw_lo * signal.scale + signal.offset,
                           raw_hi * signal.scale + signal.offset))
            assert phys[0] <= signal.minimum + 1e-9 and signal.maximum - 1e-9 <= phys[1], (
                f"{message.name}.{signal.name}: range [{signal.minimum}, {signal.maximum}] "
                f"does not fit {signal.length} bits at scale {signal.scale}: {phys}")
            if signal.scale != 1:
                assert signal.unit, f"{message.name}.{signal.name} has no unit"


@pytest.mark.parametrize("name, signal, at_least, at_most, resolution", [
    ("PLANT_STATE", "s", (0, 300), None, 1e-5),
    ("PLANT_STATE", "e", (-10, 10), None, 1e-5),
    ("PLANT_STATE", "dpsi", (-math.pi, math.pi), None, 1e-6),
    ("PLANT_STATE", "vx", (0, 30), None, 1e-5),
    ("PLANT_STATE", "vy", (-5, 5), None, 1e-5),
    ("PLANT_STATE", "r", (-2, 2), None, 1e-6),
    ("PLANT_STATE", "delta", (-0.6, 0.6), None, 1e-6),
    ("PLANT_STATE", "vx_dot", (-40, 40), None, 1e-4),
    ("PLANT_STATE", "omega_1", (0, 150), None, 1e-4),
    ("PLANT_STATE", "alpha_1", (-1.6, 1.6), None, 1e-6),
    ("PLANT_STATE", "Fz_1", (0, 25000), None, 0.02),
    ("ECU_COMMAND", "steer_rate", (-10, 10), None, 1e-5),
    ("ECU_COMMAND", "brake_torque_1", (-6000, 0), (None, 500), 0.01),
    ("ENV_ROAD", "kappa", (-0.2, 0.2), None, 1e-7),
    ("ENV_OBSTACLE", "edge", (-10, 10), None, 1e-5),
])
def test_ranges_and_resolution_cover_the_manoeuvre(name, signal, at_least, at_most, resolution):
    sig = DB.get_message_by_name(name).get_signal_by_name(signal)
    assert sig.minimum <= at_least[0] and sig.maximum >= at_least[1]
    if at_most is not None:
        assert sig.maximum <= at_most[1]
    assert abs(sig.scale) <= resolution * (1 + 1e-9)


def test_command_leaves_twelve_bytes_for_secoc():
    command = DB.get_message_by_name("ECU_COMMAND")
    assert command.dbc.attributes["SecOCReservedBytes"].value >= 12
    last_used_bit = max(s.start + s.length - 1 for s in command.signals)
    assert command.length - (last_used_bit // 8 + 1) >= 12


# ---------------------------------------------------------------- load_database

def test_missing_dbc_names_the_path(tmp_path):
    missing = tmp_path / "nope.dbc"
    with pytest.raises(DatabaseError, match="nope.dbc"):
        load_database(missing)


def test_dbc_path_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(DBC_PATH_ENV_VAR, str(tmp_path / "from_env.dbc"))
    with pytest.raises(DatabaseError, match="from_env.dbc"):
        load_database()
    copy = tmp_path / "copy.dbc"
    shutil.copy(DEFAULT_DBC_PATH, copy)
    monkeypatch.setenv(DBC_PATH_ENV_VAR, str(copy))
    assert {m.name for m in load_database().messages} == set(MESSAGE_NAMES)


def test_broken_dbc_raises_codec_error(tmp_path):
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ this is not a dbc\n")
    with pytest.raises(CodecError, match="broken.dbc"):
        load_database(broken)


# ---------------------------------------------------------------- round trips

def limit_cases():
    for name in MESSAGE_NAMES:
        for mux in mux_values(name):
            for end in ("minimum", "maximum"):
                yield name, mux, end


@pytest.mark.parametrize("name, mux, end", list(limit_cases()))
def test_round_trip_at_range_limits(name, mux, end):
    values = {}
    for signal in application_signals(name, mux):
        values[signal.name] = mux if signal.is_multiplexer else getattr(signal, end)
    frame = packer_for(name).pack(name, values)
    decoded = parser_for(name).parse(frame, now_ns=0)
    assert decoded is not None
    assert_round_trip(name, values, decoded)


def draw_value(data, signal):
    if is_integer_signal(signal):
        return data.draw(st.integers(int(signal.minimum), int(signal.maximum)), signal.name)
    if signal.is_float:  # what the wire can carry: float32 values inside the range
        return data.draw(st.floats(signal.minimum, signal.maximum).map(as_float32)
                         .filter(lambda v: signal.minimum <= v <= signal.maximum), signal.name)
    return data.draw(st.floats(signal.minimum, signal.maximum), signal.name)


def draw_signals(name: str, data) -> dict:
    """In-range values for every application signal of a random multiplexer layout; choices
    sometimes by name."""
    mux = data.draw(st.sampled_from(mux_values(name)), "mux")
    values = {}
    for signal in application_signals(name, mux):
        if signal.is_multiplexer:
            values[signal.name] = mux
        elif signal.choices and data.draw(st.booleans(), f"{signal.name} by name"):
            values[signal.name] = str(data.draw(st.sampled_from(list(signal.choices.values()))))
        else:
            values[signal.name] = draw_value(data, signal)
    return values


@pytest.mark.parametrize("name", MESSAGE_NAMES)
@HYPOTHESIS
@given(data=st.data())
def test_round_trip_random_in_range(name, data):
    values = draw_signals(name, data)
    frame = packer_for(name).pack(name, values)
    decoded = parser_for(name).parse(frame, now_ns=123)
    assert decoded is not None and decoded.timestamp_ns == 123
    assert_round_trip(name, values, decoded)


@pytest.mark.parametrize("name", MESSAGE_NAMES)
@HYPOTHESIS
@given(data=st.data())
def test_fast_path_bytes_and_values_equal_cantools(name, data):
    """The one-pass codec of plain messages writes the bytes of cantools' Message.encode and
    reads the values of Message.decode (the E2E and SecOC bytes aside, which cantools does not
    fill)."""
    values = draw_signals(name, data)
    packer = Packer(DB, sender_of(name), secoc=False)
    frame = packer.pack(name, values)
    message = DB.get_message_by_name(name)
    reference = message.encode({**values, E2E_CRC_SIGNAL: 0, E2E_COUNTER_SIGNAL: 0},
                               scaling=True, padding=True, strict=False)
    assert bytes(frame.data)[2:] == reference[2:]
    decoded = Parser(DB, receiver_of(name), secoc=False).parse(frame, now_ns=0)
    want = {k: (str(v) if not isinstance(v, (int, float)) else v)
            for k, v in message.decode(bytes(frame.data), decode_choices=True).items()
            if k not in (E2E_CRC_SIGNAL, E2E_COUNTER_SIGNAL)}
    assert decoded is not None and decoded.signals == want
    assert list(decoded.signals) == list(want)  # the same order as cantools


def test_the_plain_messages_take_the_fast_path():
    from bus_tools.can import codec
    specs = codec._frame_specs(DB)
    plain = sorted(name for name, spec in specs.items() if spec.fast is not None)
    assert {"ECU_COMMAND", "PLANT_STATE"} <= set(plain)
    assert specs["ENV_ROAD"].fast is None  # multiplexed: cantools' own encode and decode


def test_fast_path_still_names_a_bad_value():
    values = typical_signals("PLANT_STATE")
    values["vx"] = 1e9
    with pytest.raises(SignalRangeError, match=r"PLANT_STATE.*vx.*1e\+09|vx"):
        Packer(DB, "PLANT").pack("PLANT_STATE", values)
    values["vx"] = float("nan")
    with pytest.raises(SignalValueError, match="vx"):
        Packer(DB, "PLANT").pack("PLANT_STATE", values)


def test_enums_decode_to_names():
    frame = Packer(DB, "PLANT").pack("PLANT_STATUS", {"run_state": "aborted", "fallback": 1,
                                                      "mode": 1, "tick": 77})
    decoded = Parser(DB, "ECU").parse(frame, 0)
    assert decoded.signals == {"run_state": "aborted", "fallback": 1, "mode": "realtime",
                               "tick": 77}


# ---------------------------------------------------------------- Packer

@pytest.mark.parametrize("name", MESSAGE_NAMES)
def test_packed_frame_is_fd_with_brs_right_length_and_profile5_crc(name):
    frame = packer_for(name).pack(name, typical_signals(name, mux_values(name)[0]))
    message = DB.get_message_by_name(name)
    assert frame.is_fd and frame.bitrate_switch and not frame.is_extended_id
    assert frame.arbitration_id == message.frame_id
    assert len(frame.data) == frame.dlc == message.length
    assert profile5_crc_ok(message.frame_id, bytes(frame.data))


def test_counter_counts_per_message_and_wraps():
    packer = Packer(DB, "PLANT")
    counters = [packer.pack("PLANT_STATE", typical_signals("PLANT_STATE")).data[2]
                for _ in range(258)]
    assert counters[:3] == [0, 1, 2] and counters[255:] == [255, 0, 1]
    assert packer.pack("PLANT_STATUS", typical_signals("PLANT_STATUS")).data[2] == 0


@pytest.mark.parametrize("signal_name, value", [
    ("vx", 45.5), ("vx", -3.0), ("e", 10.5), ("Fz_2", -1.0), ("alpha_4", 2.5), ("tick", -1)])
def test_out_of_range_raises_naming_signal_range_and_value(signal_name, value):
    values = typical_signals("PLANT_STATE") | {signal_name: value}
    with pytest.raises(SignalRangeError) as info:
        Packer(DB, "PLANT").pack("PLANT_STATE", values)
    text = str(info.value)
    signal = DB.get_message_by_name("PLANT_STATE").get_signal_by_name(signal_name)
    assert signal_name in text and repr(value) in text
    assert f"{signal.minimum:g}" in text and f"{signal.maximum:g}" in text
    assert isinstance(info.value, CodecError)


@pytest.mark.parametrize("change, fragment", [
    ({"vx": float("nan")}, "vx"),
    ({"vx": "fast"}, "vx"),
    ({"no_such_signal": 1.0}, "no_such_signal"),
    ({E2E_COUNTER_SIGNAL: 3}, E2E_COUNTER_SIGNAL),
    ({"tick": 1.5}, "tick"),
])
def test_bad_values_raise_codec_error(change, fragment):
    with pytest.raises(SignalValueError, match=fragment):
        Packer(DB, "PLANT").pack("PLANT_STATE", typical_signals("PLANT_STATE") | change)


def test_missing_signal_unknown_message_wrong_sender_unknown_choice():
    values = typical_signals("PLANT_STATE")
    del values["Fz_3"]
    with pytest.raises(SignalValueError, match="Fz_3"):
        Packer(DB, "PLANT").pack("PLANT_STATE", values)
    with pytest.raises(UnknownMessageError):
        Packer(DB, "PLANT").pack("NO_SUCH_MESSAGE", {})
    with pytest.raises(WrongSenderError):
        Packer(DB, "ECU").pack("PLANT_STATE", typical_signals("PLANT_STATE"))
    with pytest.raises(SignalValueError, match="run_state"):
        Packer(DB, "PLANT").pack("PLANT_STATUS", typical_signals("PLANT_STATUS")
                                 | {"run_state": "sleeping"})
    with pytest.raises(SignalRangeError, match="segment_index"):
        Packer(DB, "PLANT").pack("ENV_ROAD", typical_signals("ENV_ROAD", 0)
                                 | {"segment_index": 99})
    with pytest.raises(CodecError):
        Packer(DB, "GATEWAY")


def test_float_signal_is_range_checked_as_float32():
    diag = typical_signals("ECU_PLAN_DIAG")
    limit = DB.get_message_by_name("ECU_PLAN_DIAG").get_signal_by_name("objective").maximum
    frame = Packer(DB, "ECU").pack("ECU_PLAN_DIAG", diag | {"objective": limit})
    assert Parser(DB, "PLANT").parse(frame, 0).signals["objective"] == as_float32(limit)
    for value in (1e300, -1e300, 2 * limit):
        with pytest.raises(SignalRangeError, match="objective"):
            Packer(DB, "ECU").pack("ECU_PLAN_DIAG", diag | {"objective": value})


def test_a_failed_pack_does_not_use_up_a_counter():
    packer = Packer(DB, "PLANT")
    with pytest.raises(SignalRangeError):
        packer.pack("PLANT_STATE", typical_signals("PLANT_STATE") | {"vx": 99.0})
    assert packer.pack("PLANT_STATE", typical_signals("PLANT_STATE")).data[2] == 0


# ---------------------------------------------------------------- Parser

def state_frames(count: int) -> list[can.Message]:
    packer = Packer(DB, "PLANT")
    return [packer.pack("PLANT_STATE", typical_signals("PLANT_STATE") | {"tick": k})
            for k in range(count)]


def copy_frame(frame: can.Message, data: bytes | None = None, **changes) -> can.Message:
    fields = dict(arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id,
                  is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch,
                  data=bytes(frame.data) if data is None else data)
    fields.update(changes)
    return can.Message(**fields)


def test_accepts_a_stream_through_the_counter_wrap():
    parser = Parser(DB, "ECU")
    frames = state_frames(300)
    assert all(parser.parse(frame, k) is not None for k, frame in enumerate(frames))
    assert parser.accepted["PLANT_STATE"] == 300 and parser.rejected == 0


@pytest.mark.parametrize("name", MESSAGE_NAMES)
def test_a_tampered_byte_anywhere_is_rejected_and_changes_nothing(name):
    packer, parser = packer_for(name), parser_for(name)
    mux = mux_values(name)[0]
    first = packer.pack(name, typical_signals(name, mux))
    second = packer.pack(name, typical_signals(name, mux))
    assert parser.parse(first, 1) is not None
    before = parser.last_valid(name)
    for index in range(len(second.data)):
        for mask in (0x01, 0x80, 0xFF):
            data = bytearray(second.data)
            data[index] ^= mask
            assert parser.parse(copy_frame(second, bytes(data)), 2) is None
    assert parser.rejected_by_reason["bad_crc"] == parser.rejected == 3 * len(second.data)
    assert parser.last_valid(name) is before and parser.accepted[name] == 1
    assert not parser.is_fresh(name, 2 + 10, timeout_ns=10)  # freshness not renewed at t=2
    assert parser.parse(second, 3) is not None  # the counter state did not move either


@HYPOTHESIS
@given(index=st.integers(0, 63), mask=st.integers(1, 255))
def test_tampered_state_frame_hypothesis(index, mask):
    first, second = state_frames(2)
    parser = Parser(DB, "ECU")
    parser.parse(first, 0)
    data = bytearray(second.data)
    data[index] ^= mask
    assert parser.parse(copy_frame(second, bytes(data)), 1) is None
    assert parser.rejected_by_reason["bad_crc"] == 1
    assert parser.last_valid("PLANT_STATE").signals["tick"] == 0
    assert parser.parse(second, 2).signals["tick"] == 1


def test_a_replayed_frame_is_rejected():
    first, second = state_frames(2)
    parser = Parser(DB, "ECU")
    assert parser.parse(first, 10) is not None
    assert parser.parse(first, 20) is None
    assert parser.rejected_by_reason["repeated_counter"] == 1
    assert parser.last_valid("PLANT_STATE").timestamp_ns == 10
    assert parser.parse(second, 30) is not None


def test_a_skipped_counter_is_rejected_then_the_stream_resyncs():
    frames = state_frames(5)
    parser = Parser(DB, "ECU")
    assert parser.parse(frames[0], 0) is not None
    assert parser.parse(frames[2], 2) is None  # frame 1 lost
    assert parser.rejected_by_reason["skipped_counter"] == 1
    assert parser.last_valid("PLANT_STATE").signals["tick"] == 0
    assert parser.is_fresh("PLANT_STATE", 2, timeout_ns=1) is False
    assert parser.parse(frames[3], 3).signals["tick"] == 3  # resynchronised on frame 2


def test_max_delta_counter_tolerates_lost_frames():
    frames = state_frames(6)
    parser = Parser(DB, "ECU", max_delta_counter=2)
    assert parser.parse(frames[0], 0) is not None
    assert parser.parse(frames[2], 1) is not None
    assert parser.parse(frames[5], 2) is None
    assert parser.rejected_by_reason["skipped_counter"] == 1
    with pytest.raises(CodecError):
        Parser(DB, "ECU", max_delta_counter=0)


@pytest.mark.parametrize("length", [0, 8, 48, 63])
def test_a_wrong_length_is_rejected(length):
    frame = state_frames(1)[0]
    parser = Parser(DB, "ECU")
    assert parser.parse(copy_frame(frame, bytes(frame.data[:length])), 0) is None
    assert parser.rejected_by_reason["wrong_length"] == 1
    assert parser.last_valid("PLANT_STATE") is None


def test_a_classic_frame_for_an_fd_message_is_rejected():
    status = Packer(DB, "PLANT").pack("PLANT_STATUS", typical_signals("PLANT_STATUS"))
    parser = Parser(DB, "ECU")
    assert parser.parse(copy_frame(status, is_fd=False, bitrate_switch=False), 0) is None
    assert parser.rejected_by_reason["wrong_format"] == 1


def test_unknown_ids_are_rejected():
    frame = state_frames(1)[0]
    parser = Parser(DB, "ECU")
    assert parser.parse(copy_frame(frame, arbitration_id=0x7FF), 0) is None
    assert parser.parse(copy_frame(frame, is_extended_id=True), 0) is None
    assert parser.rejected_by_reason["unknown_id"] == 2 and parser.rejected == 2


def test_error_frames_are_rejected():
    parser = Parser(DB, "ECU")
    assert parser.parse(can.Message(is_error_frame=True), 0) is None
    assert parser.rejected_by_reason["not_data_frame"] == 1


def test_own_frames_are_ignored_not_rejected():
    frame = state_frames(1)[0]
    plant_parser = Parser(DB, "PLANT")
    assert plant_parser.parse(frame, 0) is None
    assert plant_parser.own_frames == 1 and plant_parser.rejected == 0
    assert plant_parser.accepted["PLANT_STATE"] == 0
    monitor = Parser(DB, None)
    assert monitor.parse(frame, 0) is not None and monitor.own_frames == 0
    with pytest.raises(CodecError):
        Parser(DB, "ecu")


def test_freshness_times_out():
    frames = state_frames(2)
    parser = Parser(DB, "ECU")
    assert not parser.is_fresh("PLANT_STATE", 0, timeout_ns=10**9)  # never received
    parser.parse(frames[0], 1_000)
    assert parser.is_fresh("PLANT_STATE", 1_000 + 5_000, timeout_ns=5_000)
    assert not parser.is_fresh("PLANT_STATE", 1_000 + 5_001, timeout_ns=5_000)
    assert not parser.is_fresh("ECU_COMMAND", 1_000, timeout_ns=5_000)
    parser.parse(frames[1], 9_000)
    assert parser.is_fresh("PLANT_STATE", 9_000 + 5_000, timeout_ns=5_000)
    with pytest.raises(UnknownMessageError):
        parser.is_fresh("NO_SUCH_MESSAGE", 0, 1)


def test_a_valid_crc_with_an_out_of_range_value_is_rejected():
    frame = state_frames(1)[0]
    data = bytearray(frame.data)
    vx = DB.get_message_by_name("PLANT_STATE").get_signal_by_name("vx")
    raw = (1 << vx.length) - 1  # 39.94 m/s, above the DBC maximum 39.9
    bits = int.from_bytes(data, "little")
    bits &= ~(((1 << vx.length) - 1) << vx.start)
    bits |= raw << vx.start
    data = bytearray(bits.to_bytes(len(data), "little"))
    crc = crc16_ccitt_false(bytes(data[2:]) + bytes([frame.arbitration_id & 0xFF,
                                                     frame.arbitration_id >> 8]))
    data[0], data[1] = crc & 0xFF, crc >> 8
    parser = Parser(DB, "ECU")
    assert parser.parse(copy_frame(frame, bytes(data)), 0) is None
    assert parser.rejected_by_reason["out_of_range"] == 1


# ---------------------------------------------------------------- fuzz

KNOWN_IDS = [m.frame_id for m in DB.messages]


@settings(deadline=None, max_examples=300)
@given(arbitration_id=st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF),
                                st.integers(0, 0x1FFFFFFF)),
       is_extended=st.booleans(), is_fd=st.booleans(),
       payload=st.integers(0, 64).flatmap(lambda n: st.binary(min_size=n, max_size=n)),
       receiver=st.sampled_from(["ECU", "PLANT", None]))
def test_fuzz_parse_never_raises(arbitration_id, is_extended, is_fd, payload, receiver):
    if not is_extended:
        arbitration_id &= 0x7FF
    frame = can.Message(arbitration_id=arbitration_id, is_extended_id=is_extended,
                        is_fd=is_fd, data=payload, check=False)
    parser = Parser(DB, receiver)
    result = parser.parse(frame, 0)
    if result is not None:  # only a frame whose CRC genuinely verifies may get through
        assert profile5_crc_ok(arbitration_id, payload)
        assert len(payload) == DB.get_message_by_frame_id(arbitration_id).length
    else:
        assert parser.rejected + parser.own_frames == 1


def test_random_payloads_are_essentially_never_accepted():
    rng = random.Random(20240521)
    parser = Parser(DB, None)
    trials = 0
    for message in DB.messages:
        for _ in range(4000):
            payload = bytes(rng.getrandbits(8) for _ in range(message.length))
            parser.parse(can.Message(arbitration_id=message.frame_id, is_extended_id=False,
                                     is_fd=True, data=payload), trials)
            trials += 1
    assert sum(parser.accepted.values()) <= 3  # expected about trials / 65536 = 0.5
    assert parser.rejected + sum(parser.accepted.values()) == trials


@given(st.binary(min_size=4, max_size=64), st.integers(min_value=0, max_value=0xFFFF))
def test_fast_profile5_crc_equals_cantools(payload, data_id):
    from cantools.autosar.end_to_end import compute_profile5_crc
    from bus_tools.can.codec import profile5_crc
    assert profile5_crc(payload, data_id) == compute_profile5_crc(payload, data_id)
