#!/usr/bin/env python3
"""Bring your own ECU: a minimal controller for `moose-hil plant`, from dbc/moose_hil.dbc alone.

It uses python-can, cantools and the standard library, nothing of this project's code, and does
what the DBC's comments ask of an ECU:

- E2E (every frame): byte 2 an alive counter, +1 per frame of a message; bytes 0-1 (little-
  endian) CRC-16/CCITT-FALSE over bytes 2..end, then the data id's low and high byte (the DBC
  attribute E2EDataID). Received frames with a bad CRC or a counter that did not move are
  dropped.
- SecOC (ECU_COMMAND, 12 bytes at the end, attribute SecOCReservedBytes): bytes 20..23 the low
  32 bits of a 64-bit freshness counter (1 for the first frame), bytes 24..31 the first 8 bytes
  of HMAC-SHA256 over data id (2 bytes LE) || frame bytes 2..19 || freshness (8 bytes LE); the
  CRC is computed last, over the whole frame.
- The exchange: announce ECU_STATUS "ready" every 100 ms until the plant runs; answer every
  PLANT_STATE with an ECU_COMMAND echoing its tick; stop when PLANT_STATUS says finished.

The control law brakes straight: no steering, each wheel braked with 0.25 m x its load Fz
(below the tyres' locking limit mux Fz Re = 0.36 m x Fz), about 0.8 g.

    python examples/brake_ecu.py --interface socketcan --channel vcan0
    python examples/brake_ecu.py --interface udp_multicast        # in a private netns

The SecOC key is the plant's: MOOSE_HIL_SECOC_KEY (hex) or --key-file (hex); without either,
the project's public development key (what `moose-hil plant` uses without a key).
"""

import argparse
import binascii
import hashlib
import hmac
import os
import sys
import time
from pathlib import Path

import can
import cantools

DBC = Path(__file__).resolve().parents[1] / "dbc" / "moose_hil.dbc"
DEVELOPMENT_KEY = b"moose-hil SecOC development key, EMULATION ONLY, NOT SECRET"  # public
BRAKE_M = 0.25  # brake torque per newton of wheel load


class Ecu:
    def __init__(self, bus: can.BusABC, db, key: bytes) -> None:
        self.bus, self.db, self.key = bus, db, key
        self.sent_counter: dict[int, int] = {}
        self.seen_counter: dict[int, int] = {}
        self.freshness = 0
        self.own_ids = {m.frame_id for m in db.messages if "ECU" in m.senders}
        self.rejected = 0

    @staticmethod
    def data_id(message) -> int:
        return int(message.dbc.attributes["E2EDataID"].value)

    @staticmethod
    def crc(frame: bytes, data_id: int) -> int:
        return binascii.crc_hqx(frame[2:] + data_id.to_bytes(2, "little"), 0xFFFF)

    def send(self, name: str, signals: dict) -> None:
        message = self.db.get_message_by_name(name)
        counter = self.sent_counter.get(message.frame_id, 0)
        self.sent_counter[message.frame_id] = (counter + 1) % 256
        frame = bytearray(message.encode({"e2e_crc": 0, "e2e_counter": counter, **signals}))
        data_id = self.data_id(message)
        reserved = int(message.dbc.attributes["SecOCReservedBytes"].value) \
            if "SecOCReservedBytes" in message.dbc.attributes else 0
        if reserved:
            self.freshness += 1
            end = len(frame) - reserved
            frame[end:end + 4] = (self.freshness & 0xFFFFFFFF).to_bytes(4, "little")
            mac = hmac.new(self.key, data_id.to_bytes(2, "little") + bytes(frame[2:end])
                           + self.freshness.to_bytes(8, "little"), hashlib.sha256).digest()
            frame[end + 4:] = mac[:8]
        crc = self.crc(bytes(frame), data_id)
        frame[0:2] = crc.to_bytes(2, "little")
        self.bus.send(can.Message(arbitration_id=message.frame_id, is_extended_id=False,
                                  is_fd=True, bitrate_switch=True, data=frame))

    def receive(self, timeout: float):
        """(message name, signals) of the next valid frame from the plant, or None."""
        msg = self.bus.recv(timeout)
        if msg is None or msg.arbitration_id in self.own_ids:
            return None  # nothing, or our own frame handed back (udp_multicast)
        try:
            message = self.db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            return None
        data = bytes(msg.data)
        counter = data[2]
        if len(data) != message.length or \
                self.crc(data, self.data_id(message)) != int.from_bytes(data[0:2], "little") or \
                self.seen_counter.get(msg.arbitration_id) == counter:
            self.rejected += 1
            return None
        self.seen_counter[msg.arbitration_id] = counter
        return message.name, message.decode(data)

    def run(self, wait_s: float) -> int:
        running, answered = False, 0
        next_announce = time.monotonic()
        last_frame = time.monotonic()
        while True:
            now = time.monotonic()
            if not running and now >= next_announce:
                self.send("ECU_STATUS", {"state": "ready", "plans_done": 0,
                                         "last_error_code": "none"})
                next_announce = now + 0.1
            if now - last_frame > wait_s:
                print(f"brake_ecu: nothing from the plant for {wait_s:g} s", file=sys.stderr)
                return 1
            frame = self.receive(0.05 if not running else wait_s)
            if frame is None:
                continue
            last_frame = time.monotonic()
            name, sig = frame
            if name == "PLANT_STATE":
                running = True
                self.send("ECU_COMMAND", {
                    "tick_answered": sig["tick"], "steer_rate": 0.0,
                    **{f"brake_torque_{i}": -BRAKE_M * sig[f"Fz_{i}"] for i in range(1, 5)}})
                answered += 1
                if answered % 100 == 0:
                    self.send("ECU_STATUS", {"state": "running", "plans_done": 0,
                                             "last_error_code": "none"})
            elif name == "PLANT_STATUS" and str(sig["run_state"]) in ("finished", "aborted"):
                self.send("ECU_STATUS", {"state": "stopped", "plans_done": 0,
                                         "last_error_code": "none"})
                print(f"brake_ecu: plant {sig['run_state']}; {answered} commands, "
                      f"{self.rejected} frames rejected", file=sys.stderr)
                return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--interface", default="socketcan")
    parser.add_argument("--channel", help="default: vcan0 (socketcan), python-can's group "
                                          "(udp_multicast)")
    parser.add_argument("--key-file", help="SecOC key as hex (default: $MOOSE_HIL_SECOC_KEY, "
                                           "else the development key)")
    parser.add_argument("--wait-s", type=float, default=30.0)
    args = parser.parse_args()
    if args.key_file:
        key = bytes.fromhex(Path(args.key_file).read_text().strip())
    elif os.environ.get("MOOSE_HIL_SECOC_KEY"):
        key = bytes.fromhex(os.environ["MOOSE_HIL_SECOC_KEY"])
    else:
        key = DEVELOPMENT_KEY
    channel = args.channel or {"socketcan": "vcan0",
                               "udp_multicast": "239.74.163.2"}.get(args.interface)
    db = cantools.database.load_file(str(DBC))
    with can.Bus(interface=args.interface, channel=channel, fd=True) as bus:
        return Ecu(bus, db, key).run(args.wait_s)


if __name__ == "__main__":
    sys.exit(main())
