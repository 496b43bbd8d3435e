"""Bus logs in the formats CAN tools open, written and read by python-can (``--log PATH``).

The format is chosen by the file's suffix, through python-can's own writers (``can.Logger``)
and readers (``can.LogReader``):

    .blf   Vector binary logging format (CANalyzer, CANoe, most loggers)
    .asc   Vector ASCII
    .log   candump -L (can-utils), what ``--candump`` writes
    .csv   python-can's CSV (timestamp, id, flags, dlc, base64 data; no CAN FD flags)
    .trc   PEAK TRC 2.1 (PCAN-View)
    .mf4   ASAM MDF 4 (needs python-can's optional dependency ``asammdf``)

Two gaps of python-can 4.6 are filled here, and only these: its TRC writer drops CAN FD frames
(every frame of this bus is one), so :class:`FdTrcWriter` writes them as TRC 2.1 FD types
(``FB``: FD with bit-rate switch, ``FD`` without; the ``L`` column is the DLC code, as PEAK's
format defines); its TRC reader returns that DLC code as ``Message.dlc``, so :func:`read_log`
sets ``dlc`` to the data length, as every other reader does. CSV carries no FD or bit-rate
switch flag at all (python-can's format): a frame read back from CSV has the right id, data
and time but ``is_fd`` False.

Writing can be deferred (:meth:`FrameLog.defer`): in real time a node keeps the frames in
memory and writes them after the run, as it does with the Rerun recording, so that no file
write ever sits inside a 1 ms deadline.
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Iterable, Iterator
from pathlib import Path

import can

from bus_tools.errors import MooseHilError

log = logging.getLogger(__name__)

LOG_FORMATS = {
    ".blf": "Vector BLF",
    ".asc": "Vector ASC",
    ".log": "candump -L",
    ".csv": "python-can CSV",
    ".trc": "PEAK TRC 2.1",
    ".mf4": "ASAM MDF 4, needs asammdf",
}
"""Suffix -> format, every one python-can writes and reads."""

MF4_DEPENDENCY = "asammdf"


class LogFormatError(MooseHilError):
    """A log path whose suffix names no format this project writes (or whose writer is not
    installed)."""


def _expected() -> str:
    return "expected a file ending in one of " + ", ".join(
        f"{suffix} ({name})" for suffix, name in LOG_FORMATS.items())


def mf4_available() -> bool:
    return importlib.util.find_spec(MF4_DEPENDENCY) is not None


def check_log_path(path: str | Path) -> Path:
    """``path`` if its suffix names a format that can be written here, else LogFormatError."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LOG_FORMATS:
        raise LogFormatError(f"log file {str(path)!r}: unknown format "
                             f"{suffix or '(no suffix)'!r}; {_expected()}")
    if suffix == ".mf4" and not mf4_available():
        raise LogFormatError(f"log file {str(path)!r}: .mf4 needs python-can's optional "
                             f"dependency {MF4_DEPENDENCY} (pip install 'python-can[mf4]'), "
                             f"which is not installed; or one of "
                             f"{', '.join(s for s in LOG_FORMATS if s != '.mf4')}")
    return path


class FdTrcWriter(can.TRCWriter):
    """python-can's TRC 2.1 writer, with CAN FD frames (which it drops) as TRC FD types."""

    FD_FORMAT = ("{msgnr:>7} {time:13.3f} {type} {channel:>2} {id:>8} {dir:>2} -  {dlc:<4} "
                 "{data}")

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_fd:
            super().on_message_received(msg)
            return
        if self.first_timestamp is None:
            self.first_timestamp = msg.timestamp
        channel = can.util.channel2int(msg.channel)
        channel = self.channel if channel is None else channel + 1
        arb_id = f"{msg.arbitration_id:07X}" if msg.is_extended_id else \
            f"{msg.arbitration_id:04X}"
        kind = ("FE" if msg.bitrate_switch else "BI") if msg.error_state_indicator else \
            ("FB" if msg.bitrate_switch else "FD")
        line = self.FD_FORMAT.format(
            msgnr=self.msgnr, time=(msg.timestamp - self.first_timestamp) * 1000, type=kind,
            channel=channel, id=arb_id, dir="Rx" if msg.is_rx else "Tx",
            dlc=can.util.len2dlc(len(msg.data)), data=" ".join(f"{b:02X}" for b in msg.data))
        self.msgnr += 1
        self.log_event(line, msg.timestamp)


def open_writer(path: str | Path) -> can.Listener:
    """python-can's writer for ``path``'s suffix (after :func:`check_log_path`)."""
    path = check_log_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".trc":
        return FdTrcWriter(str(path))
    return can.Logger(str(path))


def read_log(path: str | Path) -> Iterator[can.Message]:
    """Every frame of a log, in file order, by python-can's reader for its suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LOG_FORMATS:
        raise LogFormatError(f"log file {str(path)!r}: unknown format "
                             f"{suffix or '(no suffix)'!r}; {_expected()}")
    if not path.is_file():
        raise LogFormatError(f"log file {str(path)!r} does not exist: expected a bus log "
                             "(--log or --candump of a run)")
    if suffix == ".mf4" and not mf4_available():
        raise LogFormatError(f"log file {str(path)!r}: reading .mf4 needs {MF4_DEPENDENCY} "
                             "(pip install 'python-can[mf4]')")
    try:
        for msg in can.LogReader(str(path)):
            if msg.is_fd and msg.dlc != len(msg.data):
                msg.dlc = len(msg.data)  # TRC: the reader gives the DLC code
            yield msg
    except Exception as exc:  # noqa: BLE001 - python-can's readers raise many kinds
        raise LogFormatError(f"log file {str(path)!r} cannot be read as "
                             f"{LOG_FORMATS[suffix]}: {exc}") from exc


class FrameLog:
    """Frames to one or more log files (python-can writers), now or deferred.

    ``channel``: the name given to every frame (the candump format needs one; BLF, ASC and TRC
    number channels from it). ``candump``: a file written in candump -L format whatever its
    suffix (``--candump``).
    """

    def __init__(self, paths: Iterable[str | Path], channel: str = "can0",
                 candump: str | Path | None = None) -> None:
        self.paths = [check_log_path(p) for p in paths]
        self.channel = channel
        self.writers: list[can.Listener] = []
        try:
            if candump is not None:
                candump = Path(candump)
                candump.parent.mkdir(parents=True, exist_ok=True)
                self.writers.append(can.CanutilsLogWriter(str(candump), channel=channel))
                self.paths.insert(0, candump)
            for path in self.paths[1 if candump is not None else 0:]:
                self.writers.append(open_writer(path))
        except Exception:
            self.close()
            raise
        self.count = 0
        self._held: list[tuple[float, can.Message]] | None = None

    def __bool__(self) -> bool:
        return bool(self.writers)

    def write(self, msg: can.Message) -> None:
        self.count += 1
        if self._held is not None:
            # the time now: one message object may be sent twice (a duplicate fault)
            self._held.append((msg.timestamp, msg))
            return
        msg.channel = self.channel
        for writer in self.writers:
            writer.on_message_received(msg)

    def defer(self) -> None:
        """Keep frames in memory until :meth:`flush` or :meth:`close` (real time)."""
        if self._held is None:
            self._held = []

    def flush(self) -> None:
        held, self._held = self._held, None
        for timestamp, msg in held or ():
            msg.timestamp = timestamp
            msg.channel = self.channel
            for writer in self.writers:
                writer.on_message_received(msg)

    def close(self) -> None:
        try:
            self.flush()
        finally:
            for writer in self.writers:
                try:
                    writer.stop()
                except Exception:  # noqa: BLE001 - close every file even if one fails
                    log.warning("could not close a bus log", exc_info=True)
            self.writers = []
