"""Fuzzing the frame decoder (hypothesis): random frames never crash a node's parser, corrupted
frames are never accepted, and no frame the fuzzer makes up passes as an ECU_COMMAND.

About CRC16 and byte flips: CRC-16/CCITT-FALSE detects every error burst of at most 16 bits
(so every single-byte flip and every flip of two adjacent bytes) and every error of at most
3 bits (Hamming distance 4 at these lengths). It does NOT detect every flip of two distant
bytes: for a 32-byte frame 507 of the 496 * 255^2 such patterns (about 2^-16) leave the CRC
valid. For ECU_COMMAND SecOC catches those; for the other messages they are the residual
2^-16 that E2E profile 5 accepts by design. The tests below assert exactly that.
"""

from __future__ import annotations

import binascii
import itertools

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_tools.can.codec import Packer, Parser, load_database, profile5_crc

DB = load_database()
MESSAGES = sorted(DB.messages, key=lambda m: m.frame_id)
MESSAGE_NAMES = [m.name for m in MESSAGES]
KNOWN_IDS = [m.frame_id for m in MESSAGES]
COMMAND = DB.get_message_by_name("ECU_COMMAND")
RECEIVERS = ("ECU", "PLANT")
FAST = settings(deadline=None, max_examples=300,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def sender_of(name: str) -> str:
    return DB.get_message_by_name(name).senders[0]


def receiver_of(name: str) -> str:
    return next(node for node in RECEIVERS if node != sender_of(name))


def typical_signals(name: str) -> dict:
    message = DB.get_message_by_name(name)
    values = {}
    for signal in message.signals:
        if signal.name.startswith("e2e_") or (signal.multiplexer_ids
                                               and 0 not in signal.multiplexer_ids):
            continue
        if signal.is_multiplexer:
            values[signal.name] = 0
        elif signal.scale == 1 and not signal.is_float:
            values[signal.name] = int(signal.minimum)
        else:
            values[signal.name] = (signal.minimum + signal.maximum) / 3
    return values


def valid_pair(name: str) -> tuple[can.Message, can.Message]:
    """Two consecutive authentic frames of a message."""
    packer = Packer(DB, sender_of(name))
    return (packer.pack(name, typical_signals(name)), packer.pack(name, typical_signals(name)))


PAIRS = {name: valid_pair(name) for name in MESSAGE_NAMES}


def with_data(frame: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id,
                       is_fd=frame.is_fd, bitrate_switch=frame.bitrate_switch, data=data)


def primed_parser(name: str) -> Parser:
    """A receiver of ``name`` that accepted the first frame of the pair."""
    parser = Parser(DB, receiver_of(name))
    assert parser.parse(PAIRS[name][0], 0) is not None
    return parser


def crc_sees(length: int, flips: dict[int, int]) -> bool:
    """Whether the E2E CRC of a ``length``-byte frame detects XOR-ing ``flips`` {index: mask}
    into it (the CRC is linear: the flip is invisible iff its syndrome is zero)."""
    error = bytearray(length)  # bytes 2.. then two zero bytes for the (unchanged) data id
    stored = 0
    for index, mask in flips.items():
        if index < 2:
            stored ^= mask << (8 * index)
        else:
            error[index - 2] ^= mask
    return binascii.crc_hqx(bytes(error), 0) != stored


# ---------------------------------------------------------------- random frames

@settings(deadline=None, max_examples=1500)
@given(arbitration_id=st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF),
                                st.integers(0, 0x1FFFFFFF)),
       is_extended=st.booleans(), is_fd=st.booleans(), brs=st.booleans(),
       kind=st.sampled_from(["data", "data", "data", "remote", "error"]),
       payload=st.integers(0, 64).flatmap(lambda n: st.binary(min_size=n, max_size=n)),
       receiver=st.sampled_from(RECEIVERS))
def test_random_frames_never_raise_and_never_pass_unchecked(arbitration_id, is_extended, is_fd,
                                                           brs, kind, payload, receiver):
    if not is_extended:
        arbitration_id &= 0x7FF
    frame = can.Message(arbitration_id=arbitration_id, is_extended_id=is_extended,
                        is_fd=is_fd, bitrate_switch=brs and is_fd, data=payload,
                        is_remote_frame=kind == "remote", is_error_frame=kind == "error",
                        check=False)
    parser = Parser(DB, receiver)
    result = parser.parse(frame, 0)
    assert parser.rejected + parser.own_frames + sum(parser.accepted.values()) == 1
    if result is not None:
        message = DB.get_message_by_frame_id(arbitration_id)
        assert kind == "data" and not is_extended and is_fd and message.name != "ECU_COMMAND"
        assert len(payload) == message.length and receiver not in message.senders
        assert profile5_crc(payload, arbitration_id) == payload[0] | payload[1] << 8


FUZZED_COMMAND_PARSER = primed_parser("ECU_COMMAND")  # accepted counter 0, freshness 1


@settings(deadline=None, max_examples=5000,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(payload=st.binary(min_size=32, max_size=32), fix_crc=st.booleans(),
       fix_counter=st.booleans(), fresh=st.sampled_from([None, 0, 1, 2, 1000]))
def test_no_fuzzed_frame_passes_as_a_command(payload, fix_crc, fix_counter, fresh):
    """Even with the right CRC, counter and a fresh freshness value, 5000 made-up commands:
    0 accepted. (The fuzzer knows the DBC and the CRC, not the key.)"""
    parser = FUZZED_COMMAND_PARSER  # one parser for every example: its state must never move
    data = bytearray(payload)
    if fix_counter:
        data[2] = 1
    if fresh is not None:
        data[20:24] = (1 + fresh).to_bytes(4, "little")
    if fix_crc:
        crc = profile5_crc(bytes(data), COMMAND.frame_id)
        data[0:2] = bytes((crc & 0xFF, crc >> 8))
    assert parser.parse(with_data(PAIRS["ECU_COMMAND"][1], bytes(data)), 1) is None
    assert parser.accepted["ECU_COMMAND"] == 1 and parser.latest_freshness("ECU_COMMAND") == 1
    assert parser.last_valid("ECU_COMMAND").timestamp_ns == 0
    assert parser._last_counter["ECU_COMMAND"] == 0


# ---------------------------------------------------------------- corrupted valid frames

@FAST
@given(name=st.sampled_from(MESSAGE_NAMES), data=st.data())
def test_every_single_byte_flip_is_rejected_as_bad_crc(name, data):
    frame = PAIRS[name][1]
    index = data.draw(st.integers(0, len(frame.data) - 1))
    mask = data.draw(st.integers(1, 255))
    corrupted = bytearray(frame.data)
    corrupted[index] ^= mask
    parser = primed_parser(name)
    assert parser.parse(with_data(frame, bytes(corrupted)), 1) is None
    assert parser.rejected_by_reason["bad_crc"] == 1 == parser.rejected


@FAST
@given(name=st.sampled_from(MESSAGE_NAMES), data=st.data())
def test_every_burst_up_to_16_bits_and_every_3_bit_error_is_rejected_as_bad_crc(name, data):
    frame = PAIRS[name][1]
    bits = 8 * len(frame.data)
    if data.draw(st.booleans()):  # a burst: first and last bit flipped, any bits between
        length = data.draw(st.integers(1, 16))
        start = data.draw(st.integers(0, bits - length))
        inner = data.draw(st.integers(0, (1 << max(length - 2, 0)) - 1))
        pattern = (1 | (inner << 1) | (1 << (length - 1))) << start
    else:
        positions = data.draw(st.sets(st.integers(0, bits - 1), min_size=1, max_size=3))
        pattern = sum(1 << p for p in positions)
    corrupted = (int.from_bytes(frame.data, "little") ^ pattern).to_bytes(len(frame.data),
                                                                           "little")
    parser = primed_parser(name)
    assert parser.parse(with_data(frame, corrupted), 1) is None
    assert parser.rejected_by_reason["bad_crc"] == 1


@FAST
@given(name=st.sampled_from(MESSAGE_NAMES), data=st.data())
def test_a_double_byte_flip_is_accepted_only_where_crc16_is_blind_and_never_for_a_command(
        name, data):
    frame = PAIRS[name][1]
    first, second = data.draw(st.lists(st.integers(0, len(frame.data) - 1), min_size=2,
                                       max_size=2, unique=True))
    flips = {first: data.draw(st.integers(1, 255)), second: data.draw(st.integers(1, 255))}
    corrupted = bytearray(frame.data)
    for index, mask in flips.items():
        corrupted[index] ^= mask
    parser = primed_parser(name)
    result = parser.parse(with_data(frame, bytes(corrupted)), 1)
    if crc_sees(len(frame.data), flips):
        assert result is None and parser.rejected_by_reason["bad_crc"] == 1
    else:  # the 2^-16 residual of CRC16 (hypothesis rarely gets here; see the next test)
        assert parser.rejected_by_reason["bad_crc"] == 0
        if name == "ECU_COMMAND":
            assert result is None


def crc_blind_double_flip(length: int, low: int, high: int) -> dict[int, int]:
    """A flip of two bytes in low..high-1 that CRC16 does not see (exists: see module doc)."""
    syndromes = {}
    for index, mask in itertools.product(range(low, high), range(1, 256)):
        error = bytearray(length)
        error[index - 2] = mask
        syndrome = binascii.crc_hqx(bytes(error), 0)
        other = syndromes.get(syndrome)
        if other is not None and other[0] != index:
            return {other[0]: other[1], index: mask}
        syndromes.setdefault(syndrome, (index, mask))
    raise AssertionError("no CRC-blind double flip found")


def test_secoc_catches_the_double_byte_flips_that_crc16_misses():
    parser = primed_parser("ECU_COMMAND")
    frame = PAIRS["ECU_COMMAND"][1]
    for low, high in ((3, 20), (20, 32), (2, 32)):
        flips = crc_blind_double_flip(len(frame.data), low, high)
        assert not crc_sees(len(frame.data), flips)
        corrupted = bytearray(frame.data)
        for index, mask in flips.items():
            corrupted[index] ^= mask
        assert profile5_crc(bytes(corrupted), 256) == corrupted[0] | corrupted[1] << 8
        assert parser.parse(with_data(frame, bytes(corrupted)), 1) is None
    assert parser.rejected_by_reason["bad_crc"] == 0 and parser.accepted["ECU_COMMAND"] == 1
    assert parser.rejected == 3
    assert parser.parse(frame, 2) is not None
    # the same kind of flip in a message without SecOC passes: the CRC's residual risk
    state_parser = primed_parser("PLANT_STATE")
    state = PAIRS["PLANT_STATE"][1]
    corrupted = bytearray(state.data)
    flips = crc_blind_double_flip(len(state.data), 3, 6)  # tick, bytes 3..5
    for index, mask in flips.items():
        corrupted[index] ^= mask
    assert state_parser.parse(with_data(state, bytes(corrupted)), 1) is not None


# ---------------------------------------------------------------- a stream under attack

ACTIONS = st.lists(st.one_of(
    st.tuples(st.just("send")),
    st.tuples(st.just("flip"), st.integers(0, 31), st.integers(1, 255), st.booleans()),
    st.tuples(st.just("replay"), st.integers(0, 1000), st.booleans()),
    st.tuples(st.just("forge"), st.binary(min_size=17, max_size=17), st.integers(1, 3)),
), min_size=1, max_size=40)


@settings(deadline=None, max_examples=150)
@given(actions=ACTIONS)
def test_a_command_stream_under_attack_accepts_exactly_the_authentic_frames(actions):
    """The ECU sends; a rogue interleaves corrupted copies (CRC fixed or not), replays of
    any earlier frame (as recorded, or with the next counter and a fixed CRC) and forgeries
    (next counter, fresh freshness, right CRC, random MAC). The plant accepts every authentic
    frame, in order, and nothing else."""
    packer = Packer(DB, "ECU")
    parser = Parser(DB, "PLANT")
    sent: list[can.Message] = []
    accepted = 0

    def next_counter() -> int:
        return (int(sent[-1].data[2]) + 1) % 256 if sent else 0

    def fix_crc(data: bytearray) -> bytes:
        crc = profile5_crc(bytes(data), COMMAND.frame_id)
        data[0:2] = bytes((crc & 0xFF, crc >> 8))
        return bytes(data)

    for tick, action in enumerate(actions):
        kind = action[0]
        if kind == "send":
            frame = packer.pack("ECU_COMMAND", typical_signals("ECU_COMMAND")
                                | {"tick_answered": tick})
            sent.append(frame)
            decoded = parser.parse(frame, tick)
            assert decoded is not None and decoded.signals["tick_answered"] == tick
            accepted += 1
            continue
        if kind == "flip":
            if not sent:
                continue
            _, index, mask, recompute = action
            data = bytearray(packer.pack("ECU_COMMAND", typical_signals("ECU_COMMAND")
                                         | {"tick_answered": tick}).data)
            packer._next_freshness["ECU_COMMAND"] -= 1  # the ECU never sent that frame:
            packer._next_counter["ECU_COMMAND"] = (packer._next_counter["ECU_COMMAND"]
                                                   - 1) % 256  # it reuses its state
            data[index] ^= mask
            rogue = fix_crc(data) if recompute and index >= 2 else bytes(data)
        elif kind == "replay":
            if not sent:
                continue
            _, which, recount = action
            data = bytearray(sent[which % len(sent)].data)
            if recount:
                data[2] = next_counter()
            rogue = fix_crc(data)
        else:
            _, body, ahead = action
            data = bytearray(COMMAND.encode(typical_signals("ECU_COMMAND")
                                            | {"e2e_crc": 0, "e2e_counter": 0}))
            data[2] = next_counter()
            data[3:20] = body
            data[20:24] = (parser.latest_freshness("ECU_COMMAND") + ahead).to_bytes(4, "little")
            data[24:32] = body[:8]
            rogue = fix_crc(data)
        assert parser.parse(with_data(PAIRS["ECU_COMMAND"][0], rogue), tick) is None
    assert parser.accepted["ECU_COMMAND"] == accepted == len(sent)
    assert parser.latest_freshness("ECU_COMMAND") == len(sent)
