"""The ECU without valid state frames: it stops commanding and says so (safe state)."""

from __future__ import annotations

import threading
import time

import can
import pytest

from bus_tools.can.bus import open_bus, resolve_bus_config
from bus_tools.can.codec import Parser, load_database
from bus_tools.can.node_bus import NodeBus
from ecu.node import EcuNode, EcuSettings
from plant.node import PlantNode, PlantSettings
from plant.scenario import BUILTIN_SCENARIOS

pytestmark = pytest.mark.slow  # closed loops or processes (conftest.py)


def test_stale_state_stream_stops_the_commands_and_reports_safe_state():
    config = resolve_bus_config("virtual", "safe-state")
    ecu = EcuNode(NodeBus(open_bus(config), "ECU"),
                  EcuSettings(state_timeout_ms=100.0, plant_gone_s=1.0))
    # a plant that sends its frames for 60 ticks in real time and then goes silent
    plant = PlantNode(NodeBus(open_bus(config), "PLANT"), BUILTIN_SCENARIOS["straight"],
                      PlantSettings(mode="realtime", realtime_priority=0), config)
    listener = can.Bus(**config)
    monitor = Parser(load_database(), None)
    seen: list[tuple[float, str, dict]] = []
    done = threading.Event()

    def listen():
        while not done.is_set():
            msg = listener.recv(0.05)
            if msg is not None:
                decoded = monitor.parse(msg, time.monotonic_ns())
                if decoded is not None:
                    seen.append((time.monotonic(), decoded.name, decoded.signals))

    threads = [threading.Thread(target=ecu.run, daemon=True),
               threading.Thread(target=listen, daemon=True)]
    for t in threads:
        t.start()
    plant._wait_for_ecu()
    for _ in range(60):
        plant._send_state()
        plant.world.advance()
        time.sleep(0.001)
    silent_from = time.monotonic()
    threads[0].join(10)
    done.set()
    threads[1].join(5)
    assert not threads[0].is_alive(), "the ECU kept waiting for a plant that is gone"
    commands = [t for t, name, _ in seen if name == "ECU_COMMAND"]
    assert len(commands) >= 50
    # no command once the state stream is stale (allow the answer to the last state in flight)
    assert all(t < silent_from + 0.05 for t in commands)
    safe = [(t, s) for t, name, s in seen if name == "ECU_STATUS" and s["state"] == "safe_state"]
    assert safe, "the ECU did not report its safe state"
    detect_s = safe[0][0] - silent_from
    assert 0.08 < detect_s < 0.5, detect_s
    assert ecu.result.safe_state and ecu.result.end_reason == "plant silent"
    listener.shutdown()
    plant.nb.close()
    ecu.nb.close()


def test_the_ecu_says_booting_until_its_controller_exists_then_ready():
    """The plant starts its clock on ``ready``: an ECU that built its controller only then would
    answer the first ticks late. It says ``booting`` until a PLANT_STATUS has told the mode."""
    from bus_tools.can.node_bus import NodeBus as _NodeBus
    config = resolve_bus_config("virtual", "booting")
    ecu = EcuNode(NodeBus(open_bus(config), "ECU"),
                  EcuSettings(announce_period_ms=10.0, wait_for_plant_s=10.0))
    plant_side = _NodeBus(open_bus(config), "PLANT")
    thread = threading.Thread(target=ecu.run, daemon=True)
    thread.start()

    def states_until(deadline_s):
        seen = []
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            decoded = plant_side.recv(0.05)
            if decoded is not None and decoded.name == "ECU_STATUS":
                seen.append(decoded.signals["state"])
        return seen

    before = states_until(0.3)
    assert before and set(before) == {"booting"}, before
    assert ecu.controller is None
    plant_side.send("PLANT_STATUS", {"run_state": "waiting_for_ecu", "fallback": 0,
                                     "mode": "lockstep", "tick": 0})
    after = states_until(0.5)
    assert ecu.controller is not None
    assert "ready" in after and after[-1] == "ready", after
    plant_side.send("PLANT_STATUS", {"run_state": "finished", "fallback": 0,
                                     "mode": "lockstep", "tick": 0})
    thread.join(10)
    assert not thread.is_alive()
    assert ecu.result.end_reason == "plant finished"
    plant_side.close()
