"""One node's view of the bus (bus_tools/can/node_bus.py): busy polling before a blocking wait."""

from __future__ import annotations

import time

import pytest

from bus_tools.can.bus import open_bus, resolve_bus_config
from bus_tools.can.node_bus import NodeBus

STATUS = {"run_state": "running", "fallback": 0, "mode": "lockstep", "tick": 7}


def _pair(channel: str) -> tuple[NodeBus, NodeBus]:
    config = resolve_bus_config("virtual", channel)
    return NodeBus(open_bus(config), "PLANT"), NodeBus(open_bus(config), "ECU")


def test_a_polling_node_takes_a_waiting_frame_as_a_blocking_one_does():
    plant, ecu = _pair("node-bus-poll")
    with plant, ecu:
        ecu.busy_poll_ns = 2_000_000
        plant.send("PLANT_STATUS", STATUS)
        decoded = ecu.recv(1.0)
        assert decoded is not None and decoded.name == "PLANT_STATUS"
        assert decoded.signals["tick"] == 7
        ecu.busy_poll_ns = 0
        plant.send("PLANT_STATUS", {**STATUS, "tick": 8})
        assert ecu.recv(1.0).signals["tick"] == 8


def test_a_polling_node_still_times_out_and_the_poll_counts_against_the_timeout():
    plant, ecu = _pair("node-bus-timeout")
    with plant, ecu:
        ecu.busy_poll_ns = 5_000_000
        started = time.monotonic()
        assert ecu.recv(0.02) is None
        waited = time.monotonic() - started
        assert 0.02 <= waited < 1.0
        # the blocking wait after a poll gets what is left of the timeout, never less than 0
        assert ecu._after_poll(0.02) == pytest.approx(0.015)
        assert ecu._after_poll(0.001) == 0.0
        assert ecu._after_poll(None) is None
