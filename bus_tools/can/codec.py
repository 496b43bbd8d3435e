"""DBC codec for the moose-hil bus: encode and decode frames with E2E protection.

Pure code: no bus I/O and no clock. Time comes in as integer nanoseconds.

E2E protection, in the manner of AUTOSAR E2E profile 5, for every message that has
the signals ``e2e_crc`` (bits 0-15, little-endian, bytes 0-1) and ``e2e_counter``
(bits 16-23, byte 2):

* the CRC is CRC-16/CCITT-FALSE (AUTOSAR CRC16) over bytes 2..end of the frame, then
  the low and the high byte of the message's data id: exactly cantools'
  ``cantools.autosar.end_to_end.compute_profile5_crc`` (given the data id as an int, it
  protects the whole payload), computed with ``binascii.crc_hqx`` for speed;
* the data id is the DBC message attribute ``E2EDataID`` (the frame id when absent);
* the alive counter counts frames of one message, 0..255, wrapping.

The ``Packer`` fills counter and CRC itself; the caller never supplies them. The
``Parser`` checks them and returns the application signals only.

SecOC (``bus_tools.can.secoc``, which documents the layout and the keys): a message with a non-zero
DBC attribute ``SecOCReservedBytes`` (ECU_COMMAND) ends in a 12-byte trailer outside the DBC
signals, a 32-bit truncated freshness value then a 64-bit truncated HMAC-SHA256 over data id,
bytes 2.. of the frame up to the trailer and the full 64-bit freshness value. The ``Packer``
fills it (then the CRC, over the whole frame, trailer included); the ``Parser`` checks the CRC,
a repeated counter, then the freshness (``stale_freshness``) and the MAC (``bad_mac``), and only
then a skipped counter, so that no frame without the key can move any receiver state. Both
default to SecOC with the public development key (FOR THE EMULATION ONLY); ``secoc=False``
switches it off, a ``SecocConfig`` gives the key.

Enum signals (DBC ``VAL_``) are encoded from their name (``"running"``) or their
number; they decode to their name as a ``str`` (an undefined number decodes to int).
"""

from __future__ import annotations

import importlib.resources
import logging
import math
import numbers
import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import binascii
import can
import cantools

from cantools.autosar.end_to_end import compute_profile5_crc  # noqa: F401 - the reference
from cantools.database.can import Database
from cantools.database.can.message import Message as DbcMessage
from cantools.database.can.signal import Signal as DbcSignal
from cantools.database.utils import create_encode_decode_formats

from bus_tools.errors import MooseHilError
from bus_tools.can.secoc import (
    FRESHNESS_MAX,
    FRESHNESS_TX_BYTES,
    FRESHNESS_TX_MODULO,
    MAC_BYTES,
    SECOC_RESERVED_BYTES_ATTRIBUTE,
    TRAILER_BYTES,
    SecocConfig,
    as_config,
    reconstruct_freshness,
)

logger = logging.getLogger(__name__)

def _packaged_dbc_path() -> Path:
    """The bus contract as the package has it: an installed wheel ships ``dbc/`` as the
    package data of ``bus_tools.dbc``; a checkout (and its editable install, which cannot map
    a sub-package onto another folder) has it at the top of the repository."""
    try:
        resource = importlib.resources.files("bus_tools.dbc") / "moose_hil.dbc"
        if resource.is_file():
            return Path(str(resource))
    except ModuleNotFoundError:
        pass
    return Path(__file__).resolve().parents[2] / "dbc" / "moose_hil.dbc"


DEFAULT_DBC_PATH = _packaged_dbc_path()
DBC_PATH_ENV_VAR = "MOOSE_HIL_DBC"

E2E_CRC_SIGNAL = "e2e_crc"
E2E_COUNTER_SIGNAL = "e2e_counter"
E2E_SIGNALS = frozenset({E2E_CRC_SIGNAL, E2E_COUNTER_SIGNAL})
E2E_COUNTER_MODULO = 256
E2E_DATA_ID_ATTRIBUTE = "E2EDataID"
CANFD_BRS_ATTRIBUTE = "CANFD_BRS"

# Rejection reasons counted by Parser.rejected_by_reason (stable keys).
REJECT_NOT_DATA_FRAME = "not_data_frame"
REJECT_UNKNOWN_ID = "unknown_id"
REJECT_WRONG_FORMAT = "wrong_format"
REJECT_WRONG_LENGTH = "wrong_length"
REJECT_BAD_CRC = "bad_crc"
REJECT_REPEATED_COUNTER = "repeated_counter"
REJECT_SKIPPED_COUNTER = "skipped_counter"
REJECT_DECODE_ERROR = "decode_error"
REJECT_OUT_OF_RANGE = "out_of_range"
REJECT_STALE_FRESHNESS = "stale_freshness"
REJECT_BAD_MAC = "bad_mac"
REJECTION_REASONS = (
    REJECT_NOT_DATA_FRAME,
    REJECT_UNKNOWN_ID,
    REJECT_WRONG_FORMAT,
    REJECT_WRONG_LENGTH,
    REJECT_BAD_CRC,
    REJECT_REPEATED_COUNTER,
    REJECT_SKIPPED_COUNTER,
    REJECT_DECODE_ERROR,
    REJECT_OUT_OF_RANGE,
    REJECT_STALE_FRESHNESS,
    REJECT_BAD_MAC,
)


class CodecError(MooseHilError):
    """Root of the codec's (and bus load's) errors; a MooseHilError, so the CLI reports it."""


class DatabaseError(CodecError):
    """The DBC file is missing, unreadable or breaks the codec's layout rules."""


class UnknownMessageError(CodecError):
    """A message name that the DBC does not define."""


class WrongSenderError(CodecError):
    """A node tried to pack a message that the DBC says another node sends."""


class SignalValueError(CodecError):
    """A signal value that cannot be encoded (missing, unknown, not finite, out of range)."""

    def __init__(self, message_name: str, signal_name: str, value: Any, reason: str) -> None:
        self.message_name = message_name
        self.signal_name = signal_name
        self.value = value
        super().__init__(f"{message_name}.{signal_name}: {reason} (value {value!r})")


class SignalRangeError(SignalValueError):
    """A signal value outside the DBC range [minimum, maximum]. Never clipped."""

    def __init__(self, message_name: str, signal_name: str, value: Any,
                 minimum: float, maximum: float, unit: str) -> None:
        self.minimum = minimum
        self.maximum = maximum
        unit_text = f" {unit}" if unit else ""
        super().__init__(message_name, signal_name, value,
                         f"outside range [{minimum:g}, {maximum:g}]{unit_text}")


def resolve_dbc_path(path: str | os.PathLike[str] | None = None) -> Path:
    """The DBC path: ``path`` if given, else $MOOSE_HIL_DBC, else the package's DBC."""
    if path is not None:
        return Path(path)
    from_env = os.environ.get(DBC_PATH_ENV_VAR)
    if from_env:
        return Path(from_env)
    return DEFAULT_DBC_PATH


def load_database(path: str | os.PathLike[str] | None = None) -> Database:
    """Load and check the bus contract (see ``resolve_dbc_path`` for which file)."""
    dbc_path = resolve_dbc_path(path)
    origin = "" if path is not None or not os.environ.get(DBC_PATH_ENV_VAR) \
        else f" (from ${DBC_PATH_ENV_VAR})"
    if not dbc_path.is_file():
        raise DatabaseError(f"DBC file not found: {dbc_path}{origin}")
    try:
        db = cantools.database.load_file(str(dbc_path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types for a bad file
        raise DatabaseError(f"cannot load DBC file {dbc_path}{origin}: {exc}") from exc
    if not isinstance(db, Database):
        raise DatabaseError(f"DBC file {dbc_path} is not a CAN database")
    for message in db.messages:
        _FrameSpec(message)  # raises DatabaseError on a layout the codec cannot serve
    logger.debug("loaded DBC %s: %d messages", dbc_path, len(db.messages))
    return db


def _attribute_value(message: DbcMessage, name: str) -> Any:
    if message.dbc is None:
        return None
    attribute = message.dbc.attributes.get(name)
    if attribute is not None:
        return attribute.value
    definition = message.dbc.attribute_definitions.get(name) \
        if message.dbc.attribute_definitions else None
    return definition.default_value if definition is not None else None


def profile5_crc(payload: bytes, data_id: int) -> int:
    """AUTOSAR E2E profile 5 CRC, identical to cantools' ``compute_profile5_crc``.

    CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor) over the payload
    after the two CRC bytes, then the data id low byte and high byte. ``binascii.crc_hqx`` is
    that CRC in C: about 0.5 us per 64-byte frame instead of about 90 us for cantools' pure
    Python ``crccheck`` at 1 kHz on both nodes (tests check the two agree).
    """
    return binascii.crc_hqx(bytes(payload[2:]) + bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)),
                            0xFFFF)


def _is_integer_signal(signal: DbcSignal) -> bool:
    return (not signal.is_float and float(signal.scale) == 1.0
            and float(signal.offset).is_integer())


@dataclass(frozen=True)
class _SignalLimits:
    minimum: float
    maximum: float
    tolerance: float  # accepted overshoot when checking decoded values
    unit: str


class _FrameSpec:
    """What the codec needs to know about one DBC message."""

    def __init__(self, message: DbcMessage) -> None:
        self.message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended_id: bool = message.is_extended_frame
        self.is_fd: bool = bool(message.is_fd)
        self.length: int = message.length
        self.senders: frozenset[str] = frozenset(message.senders)
        brs = _attribute_value(message, CANFD_BRS_ATTRIBUTE)
        self.bitrate_switch: bool = self.is_fd and str(brs if brs is not None else "1") == "1"
        data_id = _attribute_value(message, E2E_DATA_ID_ATTRIBUTE)
        self.data_id: int = int(data_id) if data_id else message.frame_id
        names = {signal.name for signal in message.signals}
        self.has_e2e: bool = E2E_SIGNALS <= names
        if names & E2E_SIGNALS and not self.has_e2e:
            raise DatabaseError(f"{self.name}: has only one of {sorted(E2E_SIGNALS)}")
        if self.has_e2e:
            self._check_e2e_layout()
        # SecOC trailer: bytes secoc_offset .. length-1 (None: the message carries no SecOC)
        self.secoc_offset: int | None = None
        reserved = _attribute_value(message, SECOC_RESERVED_BYTES_ATTRIBUTE)
        if reserved:
            self._check_secoc_layout(int(reserved))
            self.secoc_offset = self.length - TRAILER_BYTES
        self.multiplexer: DbcSignal | None = next(
            (signal for signal in message.signals if signal.is_multiplexer), None)
        self.mux_ids: frozenset[int] = frozenset(
            mux_id for signal in message.signals for mux_id in (signal.multiplexer_ids or ()))
        self.limits: dict[str, _SignalLimits] = {}
        for signal in message.signals:
            if signal.minimum is None or signal.maximum is None:
                raise DatabaseError(f"{self.name}.{signal.name}: the DBC gives no range")
            self.limits[signal.name] = _SignalLimits(
                minimum=float(signal.minimum), maximum=float(signal.maximum),
                tolerance=abs(float(signal.scale)) * 1e-6, unit=signal.unit or "")
        # the fast path of _checked_value: plain in-range numbers of plain signals (no choices,
        # no float32, not integer-only), checked with two comparisons at 1 kHz
        self.fast_limits: dict[str, tuple[float, float]] = {
            signal.name: (self.limits[signal.name].minimum, self.limits[signal.name].maximum)
            for signal in message.signals
            if not signal.choices and not signal.is_float and not _is_integer_signal(signal)}
        self.fast: _FastLayout | None = _FastLayout(self) if self.multiplexer is None else None

    def _check_e2e_layout(self) -> None:
        crc = self.message.get_signal_by_name(E2E_CRC_SIGNAL)
        counter = self.message.get_signal_by_name(E2E_COUNTER_SIGNAL)
        if self.length < 4:
            raise DatabaseError(f"{self.name}: E2E needs at least 4 bytes, has {self.length}")
        for signal, start, length in ((crc, 0, 16), (counter, 16, 8)):
            if (signal.start, signal.length, signal.byte_order, signal.is_signed) != \
                    (start, length, "little_endian", False):
                raise DatabaseError(
                    f"{self.name}.{signal.name}: must be unsigned little-endian at bit "
                    f"{start}, {length} bits (profile 5 layout)")
        if not 0 <= self.data_id <= 0xFFFF:
            raise DatabaseError(f"{self.name}: E2E data id {self.data_id} is not 16-bit")

    def _check_secoc_layout(self, reserved: int) -> None:
        if reserved != TRAILER_BYTES:
            raise DatabaseError(
                f"{self.name}: {SECOC_RESERVED_BYTES_ATTRIBUTE} is {reserved}, the SecOC trailer "
                f"is {TRAILER_BYTES} bytes ({FRESHNESS_TX_BYTES} freshness + {MAC_BYTES} MAC)")
        if not self.has_e2e:
            raise DatabaseError(f"{self.name}: SecOC needs the E2E header (CRC over the trailer)")
        offset = self.length - TRAILER_BYTES
        if offset < 4:
            raise DatabaseError(f"{self.name}: {self.length} bytes leave no room for a SecOC "
                                f"trailer of {TRAILER_BYTES} bytes after the E2E header")
        for signal in self.message.signals:
            if signal.byte_order != "little_endian":
                raise DatabaseError(f"{self.name}.{signal.name}: SecOC messages must use "
                                    f"little-endian signals")
            if signal.start + signal.length > 8 * offset:
                raise DatabaseError(f"{self.name}.{signal.name}: overlaps the SecOC trailer "
                                    f"(bytes {offset}..{self.length - 1})")

    def application_signals(self, mux_value: int | None) -> list[DbcSignal]:
        """The signals the caller supplies for a frame with this multiplexer value."""
        return [signal for signal in self.message.signals
                if signal.name not in E2E_SIGNALS
                and (signal.multiplexer_ids is None
                     or (mux_value is not None and mux_value in signal.multiplexer_ids))]


class _FastLayout:
    """One pass per frame over a plain (not multiplexed) message, on cantools' own bit layout.

    ``Message.encode``/``decode`` walk the signals twice in Python (conversion, then our range
    checks) at 30-60 us per 64-byte frame, twice per node per 1 ms tick. This does the check and
    the conversion in one loop with the scale and offset of cantools' conversion objects, and
    packs with the bitstruct formats from cantools' ``create_encode_decode_formats``: the bytes
    are those of ``Message.encode(..., padding=True)`` and the values those of
    ``Message.decode`` (tests compare both on every message of the DBC).
    """

    def __init__(self, spec: _FrameSpec) -> None:
        message = spec.message
        self.length = message.length
        self.formats = create_encode_decode_formats(message.signals, message.length)
        self.has_big_endian = any(signal.byte_order == "big_endian" for signal in message.signals)
        self.padding = self.formats.padding_mask & int.from_bytes(
            [message.unused_bit_pattern] * message.length, "big")
        self.names = frozenset(signal.name for signal in message.signals
                               if signal.name not in E2E_SIGNALS)
        encode, decode = [], []
        for signal in message.signals:
            if signal.name in E2E_SIGNALS:
                continue  # filled by the packer, checked by the parser
            conversion = signal.conversion
            # (name, lo, hi, offset, scale, signal); an empty range (0, -1) sends every value
            # of a signal without a fast path through the full check
            low, high = spec.fast_limits.get(signal.name, (0.0, -1.0))
            encode.append((signal.name, low, high, conversion.offset, conversion.scale, signal))
            limits = spec.limits[signal.name]
            linear = not signal.choices and type(conversion).__name__ in (
                "LinearConversion", "IdentityConversion")
            decode.append((signal.name, conversion.scale, conversion.offset,
                           limits.minimum - limits.tolerance, limits.maximum + limits.tolerance,
                           None if linear else conversion))
        self.encode_plan = tuple(encode)
        self.decode_plan = tuple(decode)

    def pack(self, raw: dict[str, int | float]) -> bytes:
        packed = int.from_bytes(self.formats.little_endian.pack(raw), "little")
        if self.has_big_endian:
            packed |= int.from_bytes(self.formats.big_endian.pack(raw), "big")
        return (packed | self.padding).to_bytes(self.length, "big")

    def unpack(self, data: bytes) -> dict[str, int | float]:
        raw = self.formats.little_endian.unpack(data[::-1])
        if self.has_big_endian:
            raw = {**self.formats.big_endian.unpack(data), **raw}
        return raw


def _frame_specs(db: Database) -> dict[str, _FrameSpec]:
    if not isinstance(db, Database):
        raise CodecError(f"expected a cantools CAN database, got {type(db).__name__}")
    return {message.name: _FrameSpec(message) for message in db.messages}


@dataclass(frozen=True)
class Decoded:
    """One accepted frame: application signals (no E2E fields) and when it arrived."""

    name: str
    signals: dict[str, Any]
    timestamp_ns: int
    counter: int | None = None


class Packer:
    """Encodes the messages that ``sender`` (a DBC node) sends, with counter and CRC.

    ``secoc``: a ``SecocConfig``; None or True: SecOC with the public development key (FOR THE
    EMULATION ONLY); False: no SecOC (the trailer stays 0xFF). Messages with a SecOC trailer get
    their freshness value (1, 2, ... per message) and MAC before the CRC.
    """

    def __init__(self, db: Database, sender: str,
                 secoc: SecocConfig | bool | None = None) -> None:
        self._specs = _frame_specs(db)
        node_names = {node.name for node in db.nodes}
        if sender not in node_names:
            raise CodecError(f"sender {sender!r} is not a DBC node (nodes: {sorted(node_names)})")
        self.sender = sender
        self.secoc: SecocConfig = as_config(secoc)
        self._next_counter: dict[str, int] = {name: 0 for name in self._specs}
        self._next_freshness: dict[str, int] = {
            name: 1 for name, spec in self._specs.items() if spec.secoc_offset is not None}

    def next_freshness(self, message_name: str) -> int | None:
        """The full freshness value the next frame of a SecOC message will carry (else None)."""
        if message_name not in self._specs:
            raise UnknownMessageError(f"unknown message {message_name!r}")
        return self._next_freshness.get(message_name)

    def pack(self, message_name: str, signals: Mapping[str, Any]) -> can.Message:
        """Encode ``signals`` (application signals only) into a ready-to-send frame."""
        spec = self._specs.get(message_name)
        if spec is None:
            raise UnknownMessageError(f"unknown message {message_name!r}")
        if self.sender not in spec.senders:
            raise WrongSenderError(
                f"{message_name} is sent by {sorted(spec.senders)}, not by {self.sender}")
        counter = self._next_counter[message_name]
        fast = spec.fast
        if fast is not None and signals.keys() == fast.names:
            payload = self._fast_payload(spec, fast, signals, counter)
        else:
            values = self._checked_values(spec, signals)
            if spec.has_e2e:
                values[E2E_CRC_SIGNAL] = 0
                values[E2E_COUNTER_SIGNAL] = counter
            try:
                # every value was range-checked above (naming signal, limit and value): cantools'
                # own strict check would repeat that at about 40 us per frame
                payload = spec.message.encode(values, scaling=True, padding=True, strict=False)
            except Exception as exc:  # cantools EncodeError and friends, after our own checks
                raise CodecError(f"{message_name}: cannot encode: {exc}") from exc
        freshness: int | None = None
        if spec.secoc_offset is not None and self.secoc.enabled:
            freshness = self._next_freshness[message_name]
            if freshness > FRESHNESS_MAX:
                raise CodecError(f"{message_name}: SecOC freshness value exhausted")
            offset = spec.secoc_offset
            payload = (bytes(payload[:offset])
                       + (freshness % FRESHNESS_TX_MODULO).to_bytes(FRESHNESS_TX_BYTES, "little"))
            payload += self.secoc.mac(spec.data_id, payload[2:offset], freshness)
        if spec.has_e2e:  # last: the CRC covers the SecOC trailer too
            crc = profile5_crc(payload, spec.data_id)
            payload = bytes((crc & 0xFF, crc >> 8)) + bytes(payload[2:])
        self._next_counter[message_name] = (counter + 1) % E2E_COUNTER_MODULO
        if freshness is not None:
            self._next_freshness[message_name] = freshness + 1
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=spec.is_extended_id,
                           is_fd=spec.is_fd, bitrate_switch=spec.bitrate_switch,
                           data=payload)

    @staticmethod
    def _fast_payload(spec: _FrameSpec, fast: _FastLayout, signals: Mapping[str, Any],
                      counter: int) -> bytes:
        raw: dict[str, int | float] = {}
        for name, low, high, offset, scale, signal in fast.encode_plan:
            value = signals[name]
            if type(value) is float and low <= value <= high:
                raw[name] = round((value - offset) / scale)  # cantools' numeric_scaled_to_raw
            else:  # choices, integers, float32, or a value the full check must name
                checked = _checked_value(spec, signal, value)
                raw[name] = signal.conversion.numeric_scaled_to_raw(checked)
        if spec.has_e2e:
            raw[E2E_CRC_SIGNAL] = 0
            raw[E2E_COUNTER_SIGNAL] = counter
        try:
            return fast.pack(raw)
        except Exception as exc:  # bitstruct errors, after our own checks
            raise CodecError(f"{spec.name}: cannot encode: {exc}") from exc

    @staticmethod
    def _checked_values(spec: _FrameSpec, signals: Mapping[str, Any]) -> dict[str, Any]:
        name = spec.name
        supplied_e2e = E2E_SIGNALS & set(signals)
        if supplied_e2e and spec.has_e2e:
            signal_name = sorted(supplied_e2e)[0]
            raise SignalValueError(name, signal_name, signals[signal_name],
                                   "E2E fields are filled by the codec, do not supply them")
        mux_value: int | None = None
        if spec.multiplexer is not None:
            mux_name = spec.multiplexer.name
            if mux_name not in signals:
                raise SignalValueError(name, mux_name, None, "multiplexer signal missing")
            mux_value = _checked_value(spec, spec.multiplexer, signals[mux_name])
            if spec.mux_ids and mux_value not in spec.mux_ids:
                raise SignalValueError(name, mux_name, signals[mux_name],
                                       f"no multiplexed layout for this value (defined: "
                                       f"{min(spec.mux_ids)}..{max(spec.mux_ids)})")
        expected = spec.application_signals(mux_value)
        expected_names = {signal.name for signal in expected}
        extra = sorted(set(signals) - expected_names)
        if extra:
            raise SignalValueError(name, extra[0], signals[extra[0]],
                                   "not a signal of this message"
                                   + (f" for {spec.multiplexer.name}={mux_value}"
                                      if spec.multiplexer is not None else ""))
        values: dict[str, Any] = {}
        for signal in expected:
            if signal.name not in signals:
                raise SignalValueError(name, signal.name, None, "signal missing")
            values[signal.name] = _checked_value(spec, signal, signals[signal.name])
        return values


def _checked_value(spec: _FrameSpec, signal: DbcSignal, value: Any) -> Any:
    """The value to hand to cantools, or SignalValueError naming signal, limit and value."""
    fast = spec.fast_limits.get(signal.name)
    if fast is not None and type(value) is float and fast[0] <= value <= fast[1]:
        return value  # NaN and infinities fail the comparison and take the full path below
    name = spec.name
    choices = signal.choices or {}
    if isinstance(value, str):
        by_name = {str(choice): number for number, choice in choices.items()}
        if value not in by_name:
            allowed = ", ".join(sorted(by_name)) if by_name else "none (numeric signal)"
            raise SignalValueError(name, signal.name, value, f"unknown choice; choices: {allowed}")
        return by_name[value]
    if isinstance(value, bool):
        value = int(value)
    if not isinstance(value, numbers.Real):
        raise SignalValueError(name, signal.name, value,
                               f"expected a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise SignalValueError(name, signal.name, value, "not a finite number")
    limits = spec.limits[signal.name]
    if signal.is_float and signal.length == 32:
        # Check what goes on the wire: the value rounded to float32.
        try:
            value = struct.unpack("<f", struct.pack("<f", value))[0]
        except OverflowError:
            raise SignalRangeError(name, signal.name, value, limits.minimum, limits.maximum,
                                   limits.unit) from None
    if not limits.minimum <= value <= limits.maximum:
        raise SignalRangeError(name, signal.name, value, limits.minimum, limits.maximum,
                               limits.unit)
    if _is_integer_signal(signal):
        if float(value) != int(value):
            raise SignalValueError(name, signal.name, value, "integer signal, got a fraction")
        return int(value)
    return float(value) if signal.is_float else value


class Parser:
    """Checks and decodes frames addressed to ``receiver`` (a DBC node, or None to monitor).

    Rejected frames (returned as None, counted by reason) change nothing, except that a
    skipped counter resynchronises the counter on that frame, so that the next frame in
    order is accepted (for a SecOC message only once the frame is authentic; it then also
    moves the freshness value). Frames sent by the receiver's own node are ignored and counted
    in ``own_frames`` (python-can's udp_multicast echoes a node's own frames).

    ``secoc``: as for ``Packer`` (None or True: the development key, EMULATION ONLY; False: the
    SecOC trailer is not checked). With SecOC, frames of a SecOC message whose freshness is not
    strictly newer (or too far ahead) are rejected as ``stale_freshness``, whose MAC does not
    verify as ``bad_mac``.
    """

    def __init__(self, db: Database, receiver: str | None, max_delta_counter: int = 1,
                 secoc: SecocConfig | bool | None = None) -> None:
        self._specs = _frame_specs(db)
        node_names = {node.name for node in db.nodes}
        if receiver is not None and receiver not in node_names:
            raise CodecError(
                f"receiver {receiver!r} is not a DBC node (nodes: {sorted(node_names)}; "
                f"None monitors every frame)")
        if not 1 <= max_delta_counter < E2E_COUNTER_MODULO - 1:
            raise CodecError(f"max_delta_counter must be in 1..{E2E_COUNTER_MODULO - 2}, "
                             f"got {max_delta_counter}")
        self.receiver = receiver
        self.max_delta_counter = max_delta_counter
        self.secoc: SecocConfig = as_config(secoc)
        self._latest_freshness: dict[str, int] = {}
        self._by_id = {(spec.frame_id, spec.is_extended_id): spec
                       for spec in self._specs.values()}
        self._last_counter: dict[str, int] = {}
        self._last_valid: dict[str, Decoded] = {}
        self._accepted: dict[str, int] = {name: 0 for name in self._specs}
        self._rejected_by_reason: dict[str, int] = {reason: 0 for reason in REJECTION_REASONS}
        self.own_frames = 0

    @property
    def rejected(self) -> int:
        return sum(self._rejected_by_reason.values())

    @property
    def rejected_by_reason(self) -> dict[str, int]:
        return dict(self._rejected_by_reason)

    @property
    def accepted(self) -> dict[str, int]:
        return dict(self._accepted)

    def latest_freshness(self, message_name: str) -> int:
        """The latest accepted full SecOC freshness value of a message (0: none yet)."""
        self._require_message(message_name)
        return self._latest_freshness.get(message_name, 0)

    def last_valid(self, message_name: str) -> Decoded | None:
        """The latest accepted frame of a message, or None if none yet."""
        self._require_message(message_name)
        return self._last_valid.get(message_name)

    def is_fresh(self, message_name: str, now_ns: int, timeout_ns: int) -> bool:
        """True while the latest accepted frame is at most ``timeout_ns`` old."""
        self._require_message(message_name)
        last = self._last_valid.get(message_name)
        return last is not None and now_ns - last.timestamp_ns <= timeout_ns

    def parse(self, msg: can.Message, now_ns: int) -> Decoded | None:
        """Decode a received frame, or return None (rejected, or one of our own)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return self._reject(REJECT_NOT_DATA_FRAME, msg, "error or remote frame")
        spec = self._by_id.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if spec is None:
            return self._reject(REJECT_UNKNOWN_ID, msg, "id not in the DBC")
        if self.receiver is not None and self.receiver in spec.senders:
            self.own_frames += 1
            return None
        if bool(msg.is_fd) != spec.is_fd:
            return self._reject(REJECT_WRONG_FORMAT, msg,
                                f"{spec.name} is {'CAN FD' if spec.is_fd else 'classic CAN'}")
        data = bytes(msg.data)
        if len(data) != spec.length:
            return self._reject(REJECT_WRONG_LENGTH, msg,
                                f"{spec.name} has {spec.length} bytes, got {len(data)}")
        counter: int | None = None
        freshness: int | None = None
        if spec.has_e2e:
            if len(data) < 4 or profile5_crc(data, spec.data_id) != data[0] | (data[1] << 8):
                return self._reject(REJECT_BAD_CRC, msg, spec.name)
            counter = data[2]
            last_counter = self._last_counter.get(spec.name)
            skipped = False
            if last_counter is not None:
                delta = (counter - last_counter) % E2E_COUNTER_MODULO
                if delta == 0:
                    return self._reject(REJECT_REPEATED_COUNTER, msg,
                                        f"{spec.name} counter {counter} again")
                skipped = delta > self.max_delta_counter
            offset = spec.secoc_offset
            if offset is not None and self.secoc.enabled:
                latest = self._latest_freshness.get(spec.name, 0)
                truncated = int.from_bytes(data[offset:offset + FRESHNESS_TX_BYTES], "little")
                freshness = reconstruct_freshness(latest, truncated,
                                                  self.secoc.acceptance_window)
                if freshness is None:
                    return self._reject(REJECT_STALE_FRESHNESS, msg,
                                        f"{spec.name} freshness {truncated:#x} after {latest:#x}")
                if not self.secoc.verify(spec.data_id, data[2:offset], freshness,
                                         data[offset + FRESHNESS_TX_BYTES:]):
                    return self._reject(REJECT_BAD_MAC, msg, spec.name)
            if skipped:
                self._last_counter[spec.name] = counter  # resync on this (authentic) frame
                if freshness is not None:
                    self._latest_freshness[spec.name] = freshness
                return self._reject(REJECT_SKIPPED_COUNTER, msg,
                                    f"{spec.name} counter {last_counter} -> {counter}")
        signals = (self._fast_decode(spec, spec.fast, data, msg) if spec.fast is not None
                   else self._slow_decode(spec, data, msg))
        if signals is None:
            return None  # rejected (and counted)
        if counter is not None:
            self._last_counter[spec.name] = counter
        if freshness is not None:
            self._latest_freshness[spec.name] = freshness
        decoded = Decoded(name=spec.name, signals=signals, timestamp_ns=now_ns, counter=counter)
        self._last_valid[spec.name] = decoded
        self._accepted[spec.name] += 1
        return decoded

    def _fast_decode(self, spec: _FrameSpec, fast: _FastLayout, data: bytes,
                     msg: can.Message) -> dict[str, Any] | None:
        try:
            raw = fast.unpack(data)
        except Exception as exc:  # bitstruct errors
            return self._reject(REJECT_DECODE_ERROR, msg, f"{spec.name}: {exc}")
        signals: dict[str, Any] = {}
        for name, scale, offset, low, high, conversion in fast.decode_plan:
            if conversion is None:
                value = raw[name] * scale + offset  # cantools' raw_to_scaled
            else:
                value = conversion.raw_to_scaled(raw[name], True)
                if not isinstance(value, (int, float)) or isinstance(value, bool):
                    signals[name] = str(value)  # a choice name
                    continue
            if not low <= value <= high:
                return self._reject(REJECT_OUT_OF_RANGE, msg,
                                    f"{spec.name}.{name} = {value!r} outside "
                                    f"[{spec.limits[name].minimum:g}, "
                                    f"{spec.limits[name].maximum:g}]")
            signals[name] = value
        return signals

    def _slow_decode(self, spec: _FrameSpec, data: bytes, msg: can.Message
                     ) -> dict[str, Any] | None:
        try:
            raw_signals = spec.message.decode(data, decode_choices=True, scaling=True)
        except Exception as exc:  # cantools DecodeError, bad multiplexer value, ...
            return self._reject(REJECT_DECODE_ERROR, msg, f"{spec.name}: {exc}")
        signals: dict[str, Any] = {}
        for signal_name, value in raw_signals.items():
            if signal_name in E2E_SIGNALS:
                continue
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                limits = spec.limits[signal_name]
                if not (limits.minimum - limits.tolerance <= value
                        <= limits.maximum + limits.tolerance):
                    return self._reject(
                        REJECT_OUT_OF_RANGE, msg,
                        f"{spec.name}.{signal_name} = {value!r} outside "
                        f"[{limits.minimum:g}, {limits.maximum:g}]")
                signals[signal_name] = value
            else:
                signals[signal_name] = str(value)  # a choice name
        return signals

    def count_rejection(self, reason: str) -> None:
        """Count a frame that passed the codec's checks but that the node itself rejects
        (for example a command answering a tick that was never sent: a replay)."""
        self._rejected_by_reason[reason] = self._rejected_by_reason.get(reason, 0) + 1

    def _reject(self, reason: str, msg: can.Message, detail: str) -> None:
        self._rejected_by_reason[reason] += 1
        logger.debug("rejected frame id 0x%X (%d bytes): %s: %s",
                     msg.arbitration_id, len(msg.data), reason, detail)
        return None

    def _require_message(self, message_name: str) -> None:
        if message_name not in self._specs:
            raise UnknownMessageError(f"unknown message {message_name!r}")


__all__ = [
    "CodecError",
    "DatabaseError",
    "Decoded",
    "DEFAULT_DBC_PATH",
    "DBC_PATH_ENV_VAR",
    "E2E_COUNTER_SIGNAL",
    "E2E_CRC_SIGNAL",
    "Packer",
    "Parser",
    "REJECTION_REASONS",
    "SecocConfig",
    "SignalRangeError",
    "SignalValueError",
    "UnknownMessageError",
    "WrongSenderError",
    "load_database",
    "resolve_dbc_path",
]
