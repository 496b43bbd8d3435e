"""Bring your own ECU: examples/brake_ecu.py (python-can, cantools and the standard library
only) drives `moose-hil plant` to a clean stop over udp_multicast in a private network
namespace, with nothing rejected on either side."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bus_tools.host import netns
from bus_tools.can.framelog import read_log

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "brake_ecu.py"
MOOSE = str(Path(sys.executable).with_name("moose-hil"))

DRIVER = """
import json, subprocess, sys
moose, example, out = sys.argv[1:4]
ecu = subprocess.Popen([sys.executable, example, "--interface", "udp_multicast"],
                       stderr=subprocess.PIPE, text=True)
plant = subprocess.run([moose, "plant", "--interface", "udp_multicast", "--scenario",
                        "straight", "--summary", out + "/summary.json", "--log",
                        out + "/plant.trc", "--wait-for-ecu-s", "60"],
                       capture_output=True, text=True, timeout=240)
_, ecu_err = ecu.communicate(timeout=60)
print(json.dumps({"plant": plant.returncode, "plant_err": plant.stderr, "ecu": ecu.returncode,
                  "ecu_err": ecu_err}))
"""


def test_the_example_imports_nothing_of_the_project():
    tree = ast.parse(EXAMPLE.read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree)
                if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module}
    allowed = {"can", "cantools", *sys.stdlib_module_names}
    assert imported <= allowed, imported - allowed
    assert not imported & {"bus_tools", "ecu", "plant"}
    assert len(EXAMPLE.read_text().splitlines()) < 200  # one short file


@pytest.mark.slow
@pytest.mark.skipif(not netns.can_unshare(),
                    reason="no private network namespace (needs root and unshare -n)")
def test_the_example_ecu_brakes_the_plant_to_a_clean_stop(tmp_path):
    key = os.urandom(32).hex()  # both nodes get the same (random) SecOC key
    env = {**os.environ, "MOOSE_HIL_SECOC_KEY": key}
    proc = subprocess.run(
        netns.private_netns_command([sys.executable, "-c", DRIVER, MOOSE, str(EXAMPLE),
                                     str(tmp_path)]),
        capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["plant"] == 0 and result["ecu"] == 0, result
    assert "0 frames rejected" in result["ecu_err"], result["ecu_err"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "finished"
    assert summary["end_reason"].startswith("nearly stopped")
    assert summary["final_speed_kmh"] < 3.6
    assert summary["bus"]["rejected"] == 0, summary["bus"]["rejected_by_reason"]
    assert summary["bus"]["secoc"] == "environment"  # the MAC was checked with the key
    assert summary["bus"]["command_timeouts"] == 0 and not summary["fallback_engaged"]
    assert summary["bus"]["latency_samples"] == summary["ticks"]  # every tick answered
    assert not summary["off_road"] and summary["max_abs_e_m"] < 0.01  # straight braking
    # the plant's own log (--log, TRC) has every state it sent and every command it got
    names = [m.arbitration_id for m in read_log(tmp_path / "plant.trc")]
    assert names.count(0x110) == summary["ticks"] and names.count(0x100) == summary["ticks"]
    replay = subprocess.run([MOOSE, "replay", str(tmp_path / "plant.trc"), "--scenario",
                             "straight"], capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stdout + replay.stderr
    assert "identical to the bit" in replay.stdout
