"""Bus load computed from the DBC: bits on the wire per frame and load per message.

Frame model (ISO 11898-1:2015):

* CAN FD frame (FBFF / FEFF). Arbitration phase at the nominal bit rate: SOF, identifier
  (11 bits; extended: 11 + SRR + IDE + 18), RRS, IDE, FDF, res, BRS; after the data
  phase: CRC delimiter, ACK slot, ACK delimiter, EOF (7), intermission IFS (3). With BRS
  the data phase runs at the data bit rate: ESI, DLC (4), the payload, the stuff count
  (3 bits Gray code + parity), CRC17 (payload <= 16 bytes) or CRC21, and the fixed stuff
  bits of the CRC field (one before the stuff count, then one after every 4 bits: 6 for
  CRC17, 7 for CRC21). Counting BRS and the CRC delimiter as nominal bits is the
  conservative side of the half-bit where the rate switches. Without BRS every bit is
  nominal.
* Classic CAN frame: SOF, identifier, RTR, IDE, r0 (extended: SRR, IDE, 18 bits, RTR,
  r1, r0), DLC, payload, CRC15, CRC delimiter, ACK, ACK delimiter, EOF, IFS.

Dynamic stuff bits: the header (SOF to DLC) is known from the frame id and length, so its
stuff bits are counted exactly. The payload (and for classic CAN the CRC) is unknown:

* ``stuffing="worst"`` (default): the worst case, one stuff bit after the first run of
  five equal bits and then one per 4 bits (continuing the run the header ended with);
* ``stuffing="typical"``: the expectation for random bits, 1 stuff bit per 30 bits (the
  stationary rate of the 5-equal-bits rule on fair coin flips), rounded up;
* ``stuffing="none"``: no dynamic stuff bits in the payload (the lower bound).

A multiplexed message (ENV_ROAD) counts one frame per cycle.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from cantools.database.can import Database

from bus_tools.can.codec import CodecError

logger = logging.getLogger(__name__)

DEFAULT_BITRATE = 500_000
DEFAULT_DATA_BITRATE = 2_000_000
STUFFING_MODES = ("worst", "typical", "none")
TYPICAL_STUFF_RATE = 1.0 / 30.0

CAN_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

# Bits after the CRC field, all nominal: CRC delimiter, ACK slot, ACK delimiter, EOF, IFS.
_TAIL_BITS = 1 + 1 + 1 + 7 + 3


class BusLoadError(CodecError):
    """A frame or bit rate the load model cannot compute."""


@dataclass(frozen=True)
class FrameBits:
    """Bits of one frame: ``nominal`` at the arbitration rate, ``data`` at the data rate."""

    nominal: int
    data: int

    def duration_us(self, bitrate: int, data_bitrate: int) -> float:
        return 1e6 * (self.nominal / bitrate + self.data / data_bitrate)


@dataclass(frozen=True)
class LoadRow:
    name: str
    frame_id: int
    dlc_bytes: int
    cycle_ms: float | None  # None: no cycle time in the DBC (load counted as 0)
    is_fd: bool
    bitrate_switch: bool
    bits_nominal: int
    bits_data: int
    time_us_per_frame: float
    load_percent: float


@dataclass(frozen=True)
class LoadReport:
    rows: list[LoadRow]
    total_percent: float
    bitrate: int
    data_bitrate: int
    stuffing: str


def can_fd_dlc_code(length: int) -> int:
    """The 4-bit DLC code of a CAN FD payload length."""
    if length not in CAN_FD_LENGTHS:
        raise BusLoadError(f"{length} bytes is not a CAN FD payload length {CAN_FD_LENGTHS}")
    return CAN_FD_LENGTHS.index(length)


def _bits_msb_first(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def _identifier_bits(frame_id: int, is_extended: bool) -> list[int]:
    """SOF and identifier, up to (not including) RTR/RRS."""
    if is_extended:
        if not 0 <= frame_id < 1 << 29:
            raise BusLoadError(f"extended frame id 0x{frame_id:X} is not 29-bit")
        base, extension = frame_id >> 18, frame_id & ((1 << 18) - 1)
        return [0] + _bits_msb_first(base, 11) + [1, 1] + _bits_msb_first(extension, 18)
    if not 0 <= frame_id < 1 << 11:
        raise BusLoadError(f"standard frame id 0x{frame_id:X} is not 11-bit")
    return [0] + _bits_msb_first(frame_id, 11)


def count_stuff_bits(bits: list[int], last_nominal_index: int | None = None
                     ) -> tuple[int, int, int]:
    """Apply the bit-stuffing rule (a complement bit after 5 equal bits) to ``bits``.

    ``last_nominal_index`` is the index of the last bit sent at the nominal rate (BRS);
    a stuff bit following it or a later bit goes out at the data rate. None: all nominal.
    Returns (nominal stuff bits, data-rate stuff bits, length of the run of equal bits
    at the end, stuff bits included).
    """
    stuff_nominal = stuff_data = 0
    run, previous = 0, None
    for index, bit in enumerate(bits):
        if bit == previous:
            run += 1
        else:
            run, previous = 1, bit
        if run == 5:
            # The stuff bit goes out right after this bit; after BRS it is at the data rate.
            if last_nominal_index is None or index < last_nominal_index:
                stuff_nominal += 1
            else:
                stuff_data += 1
            run, previous = 1, 1 - bit
    return stuff_nominal, stuff_data, run


def _payload_stuff_bits(payload_bits: int, run_at_start: int, stuffing: str) -> int:
    if payload_bits <= 0 or stuffing == "none":
        return 0
    if stuffing == "worst":
        return (payload_bits + run_at_start - 1) // 4
    if stuffing == "typical":
        return math.ceil(payload_bits * TYPICAL_STUFF_RATE)
    raise BusLoadError(f"stuffing must be one of {STUFFING_MODES}, got {stuffing!r}")


def frame_bits(frame_id: int, payload_bytes: int, *, is_extended: bool = False,
               is_fd: bool = True, bitrate_switch: bool = True,
               stuffing: str = "worst") -> FrameBits:
    """Bits on the wire of one data frame (IFS included)."""
    if stuffing not in STUFFING_MODES:
        raise BusLoadError(f"stuffing must be one of {STUFFING_MODES}, got {stuffing!r}")
    header = _identifier_bits(frame_id, is_extended)
    if is_fd:
        dlc = can_fd_dlc_code(payload_bytes)
        # RRS, IDE (extended: already in the identifier bits), FDF, res, BRS; then ESI, DLC.
        header += ([0] if is_extended else [0, 0]) + [1, 0, 1]
        last_nominal_index = len(header) - 1  # BRS
        header += [0] + _bits_msb_first(dlc, 4)
        stuff_nominal, stuff_header_data, run = count_stuff_bits(header, last_nominal_index)
        payload_bits = 8 * payload_bytes
        crc_bits, fixed_stuff_bits = (17, 6) if payload_bytes <= 16 else (21, 7)
        nominal = last_nominal_index + 1 + stuff_nominal + _TAIL_BITS
        data = (1 + 4 + stuff_header_data + payload_bits
                + _payload_stuff_bits(payload_bits, run, stuffing)
                + 4 + crc_bits + fixed_stuff_bits)
        if not bitrate_switch:
            return FrameBits(nominal=nominal + data, data=0)
        return FrameBits(nominal=nominal, data=data)
    if not 0 <= payload_bytes <= 8:
        raise BusLoadError(f"a classic CAN frame carries 0..8 bytes, not {payload_bytes}")
    # RTR, IDE, r0 (extended: RTR, r1, r0; SRR and IDE are in the identifier bits), DLC.
    header += [0, 0, 0] + _bits_msb_first(payload_bytes, 4)
    stuff_header, _, run = count_stuff_bits(header)
    stuffed_bits = 8 * payload_bytes + 15  # payload and CRC15 are stuffed too
    nominal = (len(header) + stuff_header + stuffed_bits
               + _payload_stuff_bits(stuffed_bits, run, stuffing) + _TAIL_BITS)
    return FrameBits(nominal=nominal, data=0)


def compute_load(db: Database, bitrate: int = DEFAULT_BITRATE,
                 data_bitrate: int = DEFAULT_DATA_BITRATE,
                 stuffing: str = "worst") -> LoadReport:
    """Load of every message of ``db`` sent at its GenMsgCycleTime."""
    if bitrate <= 0 or data_bitrate <= 0:
        raise BusLoadError(f"bit rates must be positive, got {bitrate} and {data_bitrate}")
    if data_bitrate < bitrate:
        raise BusLoadError(f"data bit rate {data_bitrate} below the nominal {bitrate}")
    rows = []
    for message in sorted(db.messages, key=lambda m: m.frame_id):
        is_fd = bool(message.is_fd)
        brs = is_fd and _bitrate_switch(message)
        bits = frame_bits(message.frame_id, message.length,
                          is_extended=message.is_extended_frame, is_fd=is_fd,
                          bitrate_switch=brs, stuffing=stuffing)
        time_us = bits.duration_us(bitrate, data_bitrate)
        cycle_ms = float(message.cycle_time) if message.cycle_time else None
        if cycle_ms is None:
            logger.warning("%s has no GenMsgCycleTime: not counted in the bus load",
                           message.name)
        load = 100.0 * time_us / (cycle_ms * 1000.0) if cycle_ms else 0.0
        rows.append(LoadRow(name=message.name, frame_id=message.frame_id,
                            dlc_bytes=message.length, cycle_ms=cycle_ms, is_fd=is_fd,
                            bitrate_switch=brs, bits_nominal=bits.nominal,
                            bits_data=bits.data, time_us_per_frame=time_us,
                            load_percent=load))
    return LoadReport(rows=rows, total_percent=sum(row.load_percent for row in rows),
                      bitrate=bitrate, data_bitrate=data_bitrate, stuffing=stuffing)


def _bitrate_switch(message) -> bool:
    if message.dbc is None:
        return True
    attribute = message.dbc.attributes.get("CANFD_BRS")
    if attribute is None:
        definition = (message.dbc.attribute_definitions or {}).get("CANFD_BRS")
        value = definition.default_value if definition is not None else "1"
    else:
        value = attribute.value
    return str(value) == "1"


def format_report(report: LoadReport) -> str:
    """The report as a text table."""
    header = (f"{'message':<16} {'id':>6} {'bytes':>5} {'cycle ms':>8} {'format':>7} "
              f"{'bits nom':>8} {'bits data':>9} {'us/frame':>9} {'load %':>7}")
    lines = [f"bus load: nominal {report.bitrate / 1e3:g} kbit/s, data "
             f"{report.data_bitrate / 1e6:g} Mbit/s, stuff bits: {report.stuffing}",
             header, "-" * len(header)]
    for row in report.rows:
        kind = ("FD+BRS" if row.bitrate_switch else "FD") if row.is_fd else "classic"
        cycle = f"{row.cycle_ms:g}" if row.cycle_ms else "event"
        lines.append(f"{row.name:<16} 0x{row.frame_id:03X} {row.dlc_bytes:>6} {cycle:>8} "
                     f"{kind:>7} {row.bits_nominal:>8} {row.bits_data:>9} "
                     f"{row.time_us_per_frame:>9.1f} {row.load_percent:>7.2f}")
    lines.append("-" * len(header))
    lines.append(f"{'total':<16} {'':>6} {'':>5} {'':>8} {'':>7} {'':>8} {'':>9} {'':>9} "
                 f"{report.total_percent:>7.2f}")
    return "\n".join(lines)


__all__ = [
    "BusLoadError",
    "CAN_FD_LENGTHS",
    "DEFAULT_BITRATE",
    "DEFAULT_DATA_BITRATE",
    "FrameBits",
    "LoadReport",
    "LoadRow",
    "STUFFING_MODES",
    "can_fd_dlc_code",
    "compute_load",
    "count_stuff_bits",
    "format_report",
    "frame_bits",
]
