"""One node's view of the bus: python-can bus + the DBC packer and parser + counters.

The small public surface both nodes use: ``send(name, signals)``, ``recv(timeout_s)`` (a checked,
decoded frame or None), ``stats()``. Time for the parser's freshness is the monotonic clock read
here, in the node loop's layer; the maths never sees it.
"""

from __future__ import annotations

import logging
import time

import can

from .codec import Decoded, Packer, Parser, load_database
from bus_tools.errors import BusUnavailableError

log = logging.getLogger(__name__)


class NodeBus:
    """A DBC node (``ECU`` or ``PLANT``) on an open python-can bus."""

    def __init__(self, bus: can.BusABC, node: str, db=None, max_delta_counter: int = 1,
                 faults=None, secoc=None, frame_log=None) -> None:
        self.bus = bus
        self.node = node
        self.db = db or load_database()
        # secoc: a bus_tools.can.secoc.SecocConfig (None: the development key, False: off)
        self.packer = Packer(self.db, node, secoc=secoc)
        self.parser = Parser(self.db, node, max_delta_counter=max_delta_counter, secoc=secoc)
        self.secoc = self.packer.secoc
        self.frames_sent = 0
        self.send_errors = 0
        self.last_rx_timestamp = 0.0
        self.faults = faults  # a bus_tools.can.faults.FaultInjector for this node's frames, or None
        # a bus_tools.can.framelog.FrameLog: every frame this node puts on the bus and every frame
        # it receives from others (udp_multicast hands a node its own frames back: not twice)
        self.frame_log = frame_log or None
        self.busy_poll_ns = 0
        """Before ``recv`` blocks, poll the bus without waiting for up to this long (0: block at
        once). Lockstep sets it (``--busy-poll-us``): each node waits for the other's answer on
        every tick, and on a VM the sleep and wake-up of a blocking receive cost more than the
        exchange itself (docs/bus.md, lockstep)."""
        self._echoes_own = type(bus).__name__ == "UdpMulticastBus"
        self._closed = False
        self._own_ids = {(m.frame_id, bool(m.is_extended_frame)) for m in self.db.messages
                         if node in m.senders}

    def send(self, message_name: str, signals: dict) -> can.Message:
        msg = self.packer.pack(message_name, signals)
        self.send_message(msg)
        return msg

    def send_message(self, msg: can.Message) -> None:
        if self.faults is None:
            self._send_now(msg)
            return
        self.frames_sent += 1  # counted as the node sent it, whatever the faults do to it
        for out in self.faults.submit(msg, time.monotonic_ns()):
            self._send_now(out, count=False)

    def _send_now(self, msg: can.Message, count: bool = True) -> None:
        if self.frame_log is not None:
            msg.timestamp = time.time()
        try:
            self.bus.send(msg)
        except can.CanOperationError as exc:
            self.send_errors += 1
            raise BusUnavailableError(
                f"the CAN bus {self.bus.channel_info} went away mid-run: sending "
                f"{msg.arbitration_id:#x} failed ({exc}); expected an interface that stays "
                "up") from exc
        if count:
            self.frames_sent += 1
        if self.frame_log is not None:
            self.frame_log.write(msg)

    def defer_log(self) -> None:
        """Keep the frame log in memory until the bus is closed (real time: no file writes
        inside the 1 ms loop)."""
        if self.frame_log is not None:
            self.frame_log.defer()

    def _release_delayed(self) -> float | None:
        """Send delayed frames that are due; seconds until the next one (None: none waiting)."""
        if self.faults is None:
            return None
        now = time.monotonic_ns()
        for out in self.faults.release(now):
            self._send_now(out, count=False)
        due = self.faults.next_due_ns()
        return None if due is None else max((due - now) * 1e-9, 0.0)

    def recv(self, timeout_s: float | None) -> Decoded | None:
        """Next frame for this node that passes every check, or None (timeout, rejected, own)."""
        next_due = self._release_delayed()
        if next_due is not None:
            timeout_s = next_due if timeout_s is None else min(timeout_s, next_due)
        try:
            msg = self._poll(timeout_s) if self.busy_poll_ns and timeout_s else None
            if msg is None:
                msg = self.bus.recv(self._after_poll(timeout_s))
        except can.CanOperationError as exc:
            raise BusUnavailableError(f"the CAN bus {self.bus.channel_info} went away mid-run: "
                                      f"receiving failed ({exc})") from exc
        if msg is None:
            return None
        self.last_rx_timestamp = msg.timestamp  # the interface's receive time (time.time base)
        if self.frame_log is not None and not (
                self._echoes_own and (msg.arbitration_id, bool(msg.is_extended_id))
                in self._own_ids):
            self.frame_log.write(msg)
        return self.parser.parse(msg, time.monotonic_ns())

    def _poll(self, timeout_s: float) -> can.Message | None:
        """A frame that arrives within ``busy_poll_ns`` (and ``timeout_s``), polled without
        waiting; None when none did."""
        end = time.monotonic_ns() + min(self.busy_poll_ns, int(timeout_s * 1e9))
        while True:
            msg = self.bus.recv(0.0)
            if msg is not None or time.monotonic_ns() >= end:
                return msg

    def _after_poll(self, timeout_s: float | None) -> float | None:
        """What is left of ``timeout_s`` for the blocking receive once the poll has run."""
        if not self.busy_poll_ns or not timeout_s:
            return timeout_s
        return max(timeout_s - self.busy_poll_ns * 1e-9, 0.0)

    def recv_until(self, deadline_ns: int):
        """Yield accepted frames until the monotonic deadline."""
        while True:
            remaining = (deadline_ns - time.monotonic_ns()) * 1e-9
            if remaining <= 0:
                return
            decoded = self.recv(remaining)
            if decoded is not None:
                yield decoded

    @property
    def frames_received(self) -> int:
        return sum(self.parser.accepted.values()) + self.parser.rejected

    def stats(self) -> dict:
        out = {"frames_sent": self.frames_sent, "frames_received": self.frames_received,
                "rejected": self.parser.rejected,
                "rejected_by_reason": {k: v for k, v in self.parser.rejected_by_reason.items()
                                       if v},
                "own_frames_ignored": self.parser.own_frames,
                "secoc": self.secoc.summary if self.secoc is not None else "off"}
        if self.faults is not None:
            out["faults_applied"] = dict(self.faults.counts)
        return out

    def __enter__(self) -> "NodeBus":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def close(self) -> None:
        """Send what a delay fault still holds, shut the bus down, close the frame log (once:
        a second call does nothing)."""
        if self._closed:
            return
        self._closed = True
        if self.faults is not None:  # frames still held by a delay fault leave now
            try:
                for out in self.faults.release(2**63 - 1):
                    self._send_now(out, count=False)
            except Exception:  # noqa: BLE001 - best effort on the way out
                log.debug("could not send the delayed frames", exc_info=True)
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001 - shutting down a broken bus must not mask the cause
            log.debug("bus shutdown failed", exc_info=True)
        if self.frame_log is not None:
            self.frame_log.close()
