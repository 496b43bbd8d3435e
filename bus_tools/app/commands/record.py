"""``moose-hil record``: the bus recorder, every frame to log files."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path

from ..options import CliError, add_bus_options, add_log_option, bus_config, log_channel, log_paths

log = logging.getLogger("moose_hil")


RECORDER_RECEIVE_BUFFER = 4 << 20
"""Bytes of socket receive buffer for the recorder (udp_multicast): when it is not scheduled
for 100 ms the frames wait in the kernel instead of being dropped (the default holds ~200)."""


def _enlarge_receive_buffer(bus) -> None:
    import socket
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        return
    if not isinstance(fd, int) or fd < 0 or _not_a_socket(fd):
        return
    try:
        with socket.socket(fileno=os.dup(fd)) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECORDER_RECEIVE_BUFFER)
            log.debug("recorder receive buffer: %d bytes",
                      sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError as exc:
        log.debug("could not enlarge the recorder's receive buffer: %s", exc)


def _not_a_socket(fd: int) -> bool:
    import stat
    try:
        return not stat.S_ISSOCK(os.fstat(fd).st_mode)
    except OSError:
        return True


def cmd_record(args) -> int:
    """The bus recorder: every frame on the bus, to each log (python-can's writers by suffix:
    candump -L for ``--candump``)."""
    from bus_tools.can.bus import open_bus
    from bus_tools.can.framelog import FrameLog
    paths = log_paths(args)
    if not paths and not args.candump:
        raise CliError("nothing to record to: expected --candump PATH or --log PATH")
    config = bus_config(args)
    frame_log = FrameLog(paths, channel=log_channel(config), candump=args.candump)
    bus = open_bus(config)
    _enlarge_receive_buffer(bus)
    stop = {"flag": False}

    def _stop(signum, frame):
        stop["flag"] = True
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    ready = Path(args.ready_file) if args.ready_file else None
    if ready:
        ready.write_text("ready\n")
    try:
        while not stop["flag"]:
            msg = bus.recv(0.1)
            if msg is not None:
                frame_log.write(msg)
    finally:
        frame_log.close()
        bus.shutdown()
    print(f"record: {frame_log.count} frames to "
          f"{', '.join(str(p) for p in frame_log.paths)}", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    """``moose-hil record`` and its options."""
    record = sub.add_parser("record", help="log every frame on the bus (candump -L, BLF, ASC, "
                                           "TRC, CSV, MF4)")
    add_bus_options(record)
    record.add_argument("--candump", metavar="PATH", help="candump -L format")
    add_log_option(record)
    record.add_argument("--ready-file", help=argparse.SUPPRESS)
    record.set_defaults(func=cmd_record)
