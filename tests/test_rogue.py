"""A rogue node on the bus that replays and forges ECU commands must not move the actuators."""

from __future__ import annotations

import threading

import can
import pytest

from bus_tools.can.bus import open_bus, resolve_bus_config
from bus_tools.can.codec import Packer, load_database
from bus_tools.can.node_bus import NodeBus
from bus_tools.can.secoc import SecocConfig
from ecu.node import EcuNode
from plant.node import PlantNode, PlantSettings
from plant.scenario import BUILTIN_SCENARIOS

pytestmark = pytest.mark.slow  # closed loops or processes (conftest.py)

KEY = SecocConfig.from_hex("00112233445566778899aabbccddeeff")
ROGUE_KEY = SecocConfig.from_hex("ffeeddccbbaa99887766554433221100")


def run(channel: str, rogue: bool) -> tuple[dict, dict]:
    config = resolve_bus_config("virtual", channel)
    ecu = EcuNode(NodeBus(open_bus(config), "ECU", secoc=KEY))
    plant = PlantNode(NodeBus(open_bus(config), "PLANT", secoc=KEY),
                      BUILTIN_SCENARIOS["straight"], PlantSettings(until_s_m=24.0), config)
    stop = threading.Event()
    sent = {"replayed": 0, "forged": 0}

    def rogue_node():
        db = load_database()
        bus = can.Bus(**config)
        # knows the DBC and the CRC, not the key
        forger = Packer(db, "ECU", secoc=ROGUE_KEY)
        message = db.get_message_by_name("ECU_COMMAND")
        captured = []
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is None or msg.arbitration_id != message.frame_id:
                continue
            captured.append(msg)
            if len(captured) % 5 == 0 and len(captured) > 20:
                bus.send(captured[-20])             # replay an authentic frame, verbatim
                sent["replayed"] += 1
            if len(captured) % 7 == 0:
                values = message.decode(msg.data)
                # a smart forger: the freshness it saw plus one, so only the MAC can stop it
                seen = int.from_bytes(bytes(msg.data[20:24]), "little")
                forger._next_freshness["ECU_COMMAND"] = seen + 1
                bus.send(forger.pack("ECU_COMMAND", {   # a fresh, well-formed, forged command
                    "tick_answered": values["tick_answered"], "steer_rate": 5.0,
                    "brake_torque_1": 0.0, "brake_torque_2": 0.0, "brake_torque_3": 0.0,
                    "brake_torque_4": 0.0}))
                sent["forged"] += 1
        bus.shutdown()

    threads = [threading.Thread(target=ecu.run, daemon=True)]
    if rogue:
        threads.append(threading.Thread(target=rogue_node, daemon=True))
    for t in threads:
        t.start()
    try:
        result = plant.run()
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        plant.nb.close()
        ecu.nb.close()
    return result.summary, sent


def test_replayed_and_forged_commands_are_rejected_and_change_nothing():
    clean, _ = run("rogue-clean", rogue=False)
    attacked, sent = run("rogue-attacked", rogue=True)
    assert sent["replayed"] > 20 and sent["forged"] > 20
    reasons = attacked["bus"]["rejected_by_reason"]
    # the MAC stops the forgeries; one that loses the race against the authentic frame of the
    # same freshness is already stale (12 % of them in one CI run), and a replay may be caught
    # by its E2E counter before its freshness is looked at
    assert reasons.get("bad_mac", 0) >= 0.5 * sent["forged"]
    assert reasons.get("stale_freshness", 0) + reasons.get("repeated_counter", 0) >= \
        sent["replayed"] - 2
    # (a frame or two the rogue sends as the plant stops may arrive after its last receive)
    assert attacked["bus"]["rejected"] >= sent["replayed"] + sent["forged"] - 2
    # the actuators never saw them: the run is the clean run
    assert attacked["v_at_obstacle_kmh"] == pytest.approx(clean["v_at_obstacle_kmh"], abs=1e-6)
    assert attacked["min_obstacle_clearance_m"] == pytest.approx(
        clean["min_obstacle_clearance_m"], abs=1e-9)
    assert not attacked["fallback_engaged"]
    assert clean["bus"]["rejected"] == 0
