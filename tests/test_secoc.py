"""Tests of SecOC-style authentication of ECU_COMMAND (bus_tools.can.secoc + codec)."""

from __future__ import annotations

import hashlib
import hmac
import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_tools.can.codec import DatabaseError, Packer, Parser, load_database, profile5_crc
from bus_tools.errors import MooseHilError
from bus_tools.can.secoc import (
    DEVELOPMENT_KEY,
    SECOC_KEY_ENV_VAR,
    SecocConfig,
    SecocError,
    _HmacSha256,
    reconstruct_freshness,
)

DB = load_database()
COMMAND = DB.get_message_by_name("ECU_COMMAND")
DATA_ID = 256  # E2EDataID of ECU_COMMAND
KEY_HEX = "00112233445566778899aabbccddeeff0123456789abcdef"
OTHER_KEY = bytes(range(100, 132))


def command_signals(tick: int = 7, steer_rate: float = 0.25, brake: float = -1500.0) -> dict:
    return {"tick_answered": tick, "steer_rate": steer_rate, "brake_torque_1": brake,
            "brake_torque_2": brake, "brake_torque_3": brake / 2, "brake_torque_4": brake / 2}


def copy_frame(frame: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id,
                       is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch, data=data)


def with_crc(data: bytes | bytearray) -> bytes:
    """What a rogue node that knows the CRC does: recompute bytes 0-1."""
    crc = profile5_crc(bytes(data), DATA_ID)
    return bytes((crc & 0xFF, crc >> 8)) + bytes(data[2:])


def state_of(parser: Parser):
    return (parser.last_valid("ECU_COMMAND"), parser.latest_freshness("ECU_COMMAND"),
            parser.accepted["ECU_COMMAND"], dict(parser._last_counter))


def command_stream(count: int, secoc=None, **kwargs) -> list[can.Message]:
    packer = Packer(DB, "ECU", secoc=secoc)
    return [packer.pack("ECU_COMMAND", command_signals(tick=k, **kwargs)) for k in range(count)]


def rogue_frame(counter: int, freshness: int, mac: bytes = bytes(8), **values) -> can.Message:
    """A command built by a node that knows the DBC and the CRC but not the key."""
    payload = bytearray(COMMAND.encode(command_signals(**values) | {"e2e_crc": 0,
                                                                   "e2e_counter": counter}))
    payload[20:24] = (freshness & 0xFFFFFFFF).to_bytes(4, "little")
    payload[24:32] = mac
    return can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, bitrate_switch=True,
                       data=with_crc(payload))


# ---------------------------------------------------------------- authentic frames

def test_an_authentic_command_is_accepted_with_the_documented_layout():
    frames = command_stream(3)
    parser = Parser(DB, "PLANT")
    for k, frame in enumerate(frames):
        decoded = parser.parse(frame, k)
        assert decoded is not None and decoded.signals["tick_answered"] == k
        assert "secoc_freshness" not in decoded.signals and "secoc_mac" not in decoded.signals
    assert parser.latest_freshness("ECU_COMMAND") == 3 and parser.rejected == 0
    data = bytes(frames[2].data)
    assert len(data) == 32
    freshness = int.from_bytes(data[20:24], "little")
    assert freshness == 3  # the first frame carries 1
    reference = hmac.new(DEVELOPMENT_KEY,
                         DATA_ID.to_bytes(2, "little") + data[2:20] + (3).to_bytes(8, "little"),
                         "sha256").digest()[:8]
    assert data[24:32] == reference
    assert profile5_crc(data, DATA_ID) == data[0] | data[1] << 8  # CRC over the whole frame


def test_a_long_stream_is_accepted_through_the_counter_wrap():
    parser = Parser(DB, "PLANT")
    frames = command_stream(600)
    assert all(parser.parse(frame, k) is not None for k, frame in enumerate(frames))
    assert parser.latest_freshness("ECU_COMMAND") == 600 and parser.rejected == 0


def test_the_freshness_survives_the_32_bit_wrap_of_the_transmitted_bits():
    packer, parser = Packer(DB, "ECU"), Parser(DB, "PLANT")
    start = (1 << 32) - 3
    packer._next_freshness["ECU_COMMAND"] = start
    parser._latest_freshness["ECU_COMMAND"] = start - 1
    for k in range(6):
        assert parser.parse(packer.pack("ECU_COMMAND", command_signals(tick=k)), k) is not None
    assert parser.latest_freshness("ECU_COMMAND") == start + 5 > 1 << 32


def test_only_the_command_carries_secoc_and_the_other_messages_are_unchanged():
    state = {s.name: (s.minimum if s.scale == 1 else 0.0)
             for s in DB.get_message_by_name("ECU_STATUS").signals
             if not s.name.startswith("e2e_")}
    with_secoc = Packer(DB, "ECU").pack("ECU_STATUS", state)
    without = Packer(DB, "ECU", secoc=False).pack("ECU_STATUS", state)
    assert with_secoc.data == without.data
    assert Packer(DB, "ECU").next_freshness("ECU_STATUS") is None
    assert Packer(DB, "ECU").next_freshness("ECU_COMMAND") == 1


def test_cantools_decodes_a_secoc_frame():
    frame = command_stream(1)[0]
    decoded = DB.decode_message(0x100, frame.data)
    assert decoded["tick_answered"] == 0 and decoded["steer_rate"] == pytest.approx(0.25)
    last_bit = max(s.start + s.length for s in COMMAND.signals)
    assert last_bit <= 160  # the trailer (bytes 20..31) is outside every DBC signal


# ---------------------------------------------------------------- a rogue node

def test_a_rogue_without_the_key_is_rejected_as_bad_mac_and_changes_nothing():
    frames = command_stream(3)
    parser = Parser(DB, "PLANT")
    assert parser.parse(frames[0], 0) is not None
    before = state_of(parser)
    forged = [
        rogue_frame(counter=1, freshness=2, brake=0.0),  # next counter, next freshness
        rogue_frame(counter=1, freshness=2, mac=bytes(frames[1].data[24:32]), brake=0.0),
        rogue_frame(counter=5, freshness=9, brake=0.0),  # skipped counter: must not resync
    ]
    # ... or it takes the genuine next frame and changes the values, keeping its trailer
    altered = bytearray(COMMAND.encode(command_signals(tick=1, brake=0.0)
                                       | {"e2e_crc": 0, "e2e_counter": 1}))
    altered[20:32] = frames[1].data[20:32]
    forged.append(copy_frame(frames[1], with_crc(altered)))
    for k, frame in enumerate(forged):
        assert parser.parse(frame, 10 + k) is None
    assert parser.rejected_by_reason["bad_mac"] == len(forged) == parser.rejected
    assert state_of(parser) == before
    assert not parser.is_fresh("ECU_COMMAND", 10, timeout_ns=5)
    assert parser.parse(frames[1], 20).signals["tick_answered"] == 1  # nothing moved
    assert parser.parse(frames[2], 21) is not None


def test_a_rogue_with_a_wrong_key_is_rejected_as_bad_mac():
    rogue = command_stream(2, secoc=SecocConfig(key=OTHER_KEY, source="key file"))
    parser = Parser(DB, "PLANT")
    assert parser.parse(rogue[0], 0) is None and parser.parse(rogue[1], 1) is None
    assert parser.rejected_by_reason["bad_mac"] == 2 and parser.latest_freshness("ECU_COMMAND") == 0
    assert parser.parse(command_stream(1)[0], 2) is not None


def test_without_secoc_the_same_rogue_would_steer_and_even_desynchronise_the_stream():
    """Why SecOC: CRC and counter alone stop accidents, not a node that knows them."""
    frames = command_stream(3, secoc=False)
    parser = Parser(DB, "PLANT", secoc=False)
    assert parser.parse(frames[0], 0) is not None
    forged = rogue_frame(counter=1, freshness=0, brake=0.0)
    assert parser.parse(forged, 1).signals["brake_torque_1"] == 0.0
    with_secoc = Parser(DB, "PLANT")
    assert with_secoc.parse(command_stream(1)[0], 0) is not None
    assert with_secoc.parse(forged, 1) is None


def test_a_replayed_authentic_frame_is_rejected_as_stale():
    frames = command_stream(6)
    parser = Parser(DB, "PLANT")
    for k in range(4):
        assert parser.parse(frames[k], k) is not None
    before = state_of(parser)
    # as recorded (counter 1 after counter 3: skipped, but it is stale first)
    assert parser.parse(frames[1], 10) is None
    # with the next counter and a recomputed CRC
    replay = bytearray(frames[2].data)
    replay[2] = 4
    assert parser.parse(copy_frame(frames[2], with_crc(replay)), 11) is None
    assert parser.rejected_by_reason["stale_freshness"] == 2
    # with a fresh freshness value too: the MAC no longer matches
    replay[20:24] = (5).to_bytes(4, "little")
    assert parser.parse(copy_frame(frames[2], with_crc(replay)), 12) is None
    assert parser.rejected_by_reason["bad_mac"] == 1
    # the latest frame again (a duplicate) is a repeated counter, as without SecOC
    assert parser.parse(frames[3], 13) is None
    assert parser.rejected_by_reason["repeated_counter"] == 1
    assert state_of(parser) == before
    assert parser.parse(frames[4], 14).signals["tick_answered"] == 4


@pytest.mark.parametrize("index", range(32))
def test_a_tampered_byte_is_rejected_and_changes_nothing(index):
    frames = command_stream(2)
    parser = Parser(DB, "PLANT")
    assert parser.parse(frames[0], 0) is not None
    before = state_of(parser)
    for mask in (0x01, 0x10, 0x80, 0xFF):
        data = bytearray(frames[1].data)
        data[index] ^= mask
        assert parser.parse(copy_frame(frames[1], bytes(data)), 1) is None  # bad CRC
        if index >= 2:  # a rogue that also fixes the CRC
            assert parser.parse(copy_frame(frames[1], with_crc(data)), 1) is None
    reasons = {k: v for k, v in parser.rejected_by_reason.items() if v}
    assert reasons.pop("bad_crc") == 4
    if index == 2:  # the counter byte: repeated or (authenticated, so) bad MAC
        assert set(reasons) <= {"repeated_counter", "bad_mac"}
    elif 20 <= index < 24:  # the freshness value: stale/too far ahead, or a bad MAC
        assert set(reasons) <= {"stale_freshness", "bad_mac"} and sum(reasons.values()) == 4
    elif index >= 2:
        assert reasons == {"bad_mac": 4}
    assert state_of(parser) == before
    assert parser.parse(frames[1], 2) is not None


def test_lost_frames_within_the_window_resynchronise_on_an_authentic_frame():
    config = SecocConfig(key=DEVELOPMENT_KEY, source="development key", acceptance_window=4)
    frames = command_stream(12, secoc=config)
    parser = Parser(DB, "PLANT", max_delta_counter=10, secoc=config)
    assert parser.parse(frames[0], 0) is not None
    assert parser.parse(frames[4], 1) is not None  # 3 lost: freshness 5 after 1, within 4
    assert parser.parse(frames[10], 2) is None  # 5 lost: beyond the acceptance window
    assert parser.rejected_by_reason["stale_freshness"] == 1
    strict = Parser(DB, "PLANT", secoc=config)  # max_delta_counter=1
    assert strict.parse(frames[0], 0) is not None
    assert strict.parse(frames[2], 1) is None and strict.rejected_by_reason["skipped_counter"] == 1
    assert strict.latest_freshness("ECU_COMMAND") == 3  # authentic: resynchronised
    assert strict.parse(frames[3], 2) is not None


def test_a_monitor_with_the_key_verifies_too():
    frames = command_stream(2)
    monitor = Parser(DB, None)
    assert monitor.parse(frames[0], 0) is not None
    assert monitor.parse(rogue_frame(counter=1, freshness=2), 1) is None
    assert monitor.rejected_by_reason["bad_mac"] == 1


# ---------------------------------------------------------------- SecOC off, mismatches

def test_secoc_off_explicitly():
    off = SecocConfig.from_sources(enabled=False, env={SECOC_KEY_ENV_VAR: KEY_HEX})
    assert not off.enabled and off.summary == "off"
    frames = command_stream(2, secoc=off)
    assert bytes(frames[0].data[20:32]) == b"\xff" * 12
    parser = Parser(DB, "PLANT", secoc=False)
    assert parser.parse(frames[0], 0) is not None
    assert parser.parse(command_stream(2)[1], 1) is not None  # the trailer is ignored
    assert Parser(DB, "PLANT").parse(frames[0], 0) is None  # a SecOC receiver refuses them
    assert Packer(DB, "ECU", secoc=True).secoc.summary == "development key"
    assert Packer(DB, "ECU").secoc.is_development_key
    with pytest.raises(SecocError):
        Parser(DB, "PLANT", secoc="off")


def test_different_keys_on_the_two_nodes_reject_every_command():
    frames = command_stream(3, secoc=SecocConfig.from_hex(KEY_HEX))
    parser = Parser(DB, "PLANT", secoc=SecocConfig(key=OTHER_KEY, source="key file"))
    assert all(parser.parse(frame, k) is None for k, frame in enumerate(frames))
    assert parser.rejected_by_reason["bad_mac"] == 3
    same = Parser(DB, "PLANT", secoc=SecocConfig.from_sources(env={SECOC_KEY_ENV_VAR: KEY_HEX}))
    assert all(same.parse(frame, k) is not None for k, frame in enumerate(frames))


# ---------------------------------------------------------------- keys

def test_key_sources_and_their_precedence(tmp_path):
    hex_file = tmp_path / "key.hex"
    hex_file.write_text("  0x" + KEY_HEX[:24] + "\n" + KEY_HEX[24:].upper() + "\n")
    raw_file = tmp_path / "key.bin"
    raw_key = bytes(range(200, 232))
    raw_file.write_bytes(raw_key)
    env = {SECOC_KEY_ENV_VAR: KEY_HEX}
    from_file = SecocConfig.from_sources(key_file=hex_file, env=env)
    assert from_file.key == bytes.fromhex(KEY_HEX) and from_file.summary == "key file"
    assert from_file.origin == str(hex_file)
    assert SecocConfig.from_sources(key_file=raw_file, env={}).key == raw_key
    from_env = SecocConfig.from_sources(env=env)
    assert from_env.key == bytes.fromhex(KEY_HEX) and from_env.summary == "environment"
    default = SecocConfig.from_sources(env={})
    assert default.key == DEVELOPMENT_KEY and default.summary == "development key"
    assert KEY_HEX not in repr(from_env) and "key=" not in repr(from_env)


def test_from_sources_reads_os_environ_by_default(monkeypatch):
    monkeypatch.setenv(SECOC_KEY_ENV_VAR, KEY_HEX)
    assert SecocConfig.from_sources().summary == "environment"
    monkeypatch.delenv(SECOC_KEY_ENV_VAR)
    assert SecocConfig.from_sources().summary == "development key"


@pytest.mark.parametrize("content, fragment", [
    (b"00112233", "too short (4 bytes)"),
    (b"0011223344556677889900112233445", "odd number"),
    (b"my secret passphrase that is long", "not hex"),
    (b"\x00\x01\x02\x03", "too short (4 bytes)"),
    (b"", "too short (0 bytes)"),
    (b"\n\n", "too short"),
])
def test_a_malformed_key_file_names_the_file_and_what_was_expected(tmp_path, content, fragment):
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    with pytest.raises(SecocError) as info:
        SecocConfig.from_sources(key_file=path, env={})
    message = str(info.value)
    assert f"key file {path}" in message and fragment in message
    assert "expected at least 32 hex digits (16 bytes) or at least 16 raw bytes" in message
    assert isinstance(info.value, MooseHilError)


def test_a_missing_or_huge_key_file_names_the_file(tmp_path):
    with pytest.raises(SecocError, match=f"key file {tmp_path / 'nope'}: cannot read"):
        SecocConfig.from_sources(key_file=tmp_path / "nope", env={})
    with pytest.raises(SecocError, match="is a directory"):
        SecocConfig.from_sources(key_file=tmp_path, env={})
    big = tmp_path / "big"
    big.write_bytes(b"\x00" * 10_000)
    with pytest.raises(SecocError, match="too large"):
        SecocConfig.from_sources(key_file=big, env={})


@pytest.mark.parametrize("value, fragment", [
    ("", "is empty"),
    ("   ", "is empty"),
    ("00112233445566778899aabbccddee", "too short (15 bytes)"),
    ("zz112233445566778899aabbccddeeff", "not hex (character 'z')"),
    ("0011223344556677889900aabbccddeef", "odd number"),
])
def test_a_malformed_environment_key_names_the_variable(value, fragment):
    with pytest.raises(SecocError) as info:
        SecocConfig.from_sources(env={SECOC_KEY_ENV_VAR: value})
    message = str(info.value)
    assert f"environment variable ${SECOC_KEY_ENV_VAR}" in message and fragment in message
    assert "expected at least 32 hex digits (16 bytes)" in message and "raw" not in message


def test_config_checks():
    with pytest.raises(SecocError, match="too short"):
        SecocConfig(key=b"short", source="key file")
    with pytest.raises(SecocError, match="acceptance window"):
        SecocConfig(key=DEVELOPMENT_KEY, source="development key", acceptance_window=0)


@settings(max_examples=60, deadline=None)
@given(key=st.binary(min_size=16, max_size=130), message=st.binary(max_size=64))
def test_the_fast_hmac_equals_the_stdlib(key, message):
    assert _HmacSha256(key).digest(message) == hmac.new(key, message, hashlib.sha256).digest()


def test_freshness_reconstruction():
    assert reconstruct_freshness(0, 1, 16) == 1
    assert reconstruct_freshness(5, 5, 16) is None  # not newer
    assert reconstruct_freshness(5, 4, 16) is None  # older (would be 2^32 + 4 ahead)
    assert reconstruct_freshness(5, 21, 16) == 21 and reconstruct_freshness(5, 22, 16) is None
    assert reconstruct_freshness((7 << 32) | 0xFFFFFFFE, 3, 16) == (8 << 32) | 3


def test_a_dbc_with_a_bad_secoc_layout_is_refused(tmp_path):
    from bus_tools.can.codec import DEFAULT_DBC_PATH
    text = DEFAULT_DBC_PATH.read_text()
    wrong_size = tmp_path / "size.dbc"
    wrong_size.write_text(text.replace('BA_ "SecOCReservedBytes" BO_ 256 12;',
                                       'BA_ "SecOCReservedBytes" BO_ 256 8;'))
    with pytest.raises(DatabaseError, match="SecOCReservedBytes is 8"):
        load_database(wrong_size)
    overlap = tmp_path / "overlap.dbc"
    overlap.write_text(text.replace('BA_ "SecOCReservedBytes" BO_ 256 12;',
                                    'BA_ "SecOCReservedBytes" BO_ 256 12;\n'
                                    'BA_ "SecOCReservedBytes" BO_ 272 12;'))
    with pytest.raises(DatabaseError, match="overlaps the SecOC trailer"):
        load_database(overlap)


# ---------------------------------------------------------------- cost (reported, not asserted)

def _per_frame_us(secoc, count: int = 3000) -> tuple[float, float]:
    packer, parser = Packer(DB, "ECU", secoc=secoc), Parser(DB, "PLANT", secoc=secoc)
    signals = command_signals()
    start = time.perf_counter()
    frames = [packer.pack("ECU_COMMAND", signals) for _ in range(count)]
    packed = time.perf_counter()
    for k, frame in enumerate(frames):
        parser.parse(frame, k)
    parsed = time.perf_counter()
    assert parser.accepted["ECU_COMMAND"] == count
    return (packed - start) / count * 1e6, (parsed - packed) / count * 1e6


def test_per_frame_cost_is_reported(capsys):
    _per_frame_us(True, 300)  # warm up
    best = {}
    for name, secoc in (("off", False), ("on", True)):
        runs = [_per_frame_us(secoc) for _ in range(3)]
        best[name] = (min(r[0] for r in runs), min(r[1] for r in runs))
    config = SecocConfig.development()
    authentic, count = bytes(18), 20000
    start = time.perf_counter()
    for freshness in range(count):
        config.mac(DATA_ID, authentic, freshness)
    mac_us = (time.perf_counter() - start) / count * 1e6
    with capsys.disabled():
        print(f"\nSecOC cost per ECU_COMMAND frame: MAC {mac_us:.2f} us; pack "
              f"{best['off'][0]:.1f} -> {best['on'][0]:.1f} us (+{best['on'][0] - best['off'][0]:.1f}),"
              f" parse {best['off'][1]:.1f} -> {best['on'][1]:.1f} us "
              f"(+{best['on'][1] - best['off'][1]:.1f})")
