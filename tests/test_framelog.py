"""Bus logs by suffix through python-can's writers and readers (``--log PATH``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import can
import pytest

from bus_tools.host import netns
from bus_tools.can.codec import Packer, Parser, load_database
from bus_tools.can.framelog import FrameLog, LogFormatError, check_log_path, mf4_available, read_log

MOOSE = str(Path(sys.executable).with_name("moose-hil"))
WRITABLE = [".blf", ".asc", ".log", ".csv", ".trc"] + ([".mf4"] if mf4_available() else [])
CARRY_FD_FLAGS = {".blf", ".asc", ".log", ".trc", ".mf4"}  # python-can's CSV has no FD column


def _frames() -> list[can.Message]:
    """Real frames of this bus: PLANT_STATE (64 bytes), ECU_COMMAND with SecOC, ECU_STATUS."""
    db = load_database()
    plant, ecu = Packer(db, "PLANT"), Packer(db, "ECU")
    out = []
    for k in range(30):
        out.append(plant.pack("PLANT_STATE", {
            "tick": k, "s": 0.025 * k, "e": 0.001 * k, "dpsi": 0.0, "vx": 25.0 - 0.01 * k,
            "vy": 0.0, "r": 0.0, "delta": 0.0, "vx_dot": -9.0, "vy_dot": 0.0,
            **{f"omega_{i}": 80.0 for i in range(1, 5)}, **{f"alpha_{i}": 0.0 for i in range(1, 5)},
            **{f"Fz_{i}": 4000.0 + i for i in range(1, 5)}}))
        out.append(ecu.pack("ECU_COMMAND", {"tick_answered": k, "steer_rate": 0.1,
                                            **{f"brake_torque_{i}": -1000.0 - k for i in
                                               range(1, 5)}}))
        if k % 10 == 0:
            out.append(ecu.pack("ECU_STATUS", {"state": "running", "plans_done": 0,
                                               "last_error_code": "none"}))
    for i, msg in enumerate(out):
        msg.timestamp = 1_700_000_000.0 + i * 0.000437
    return out


@pytest.mark.parametrize("suffix", WRITABLE)
def test_every_format_reads_back_the_frames_it_was_given(tmp_path, suffix):
    frames = _frames()
    path = tmp_path / f"bus{suffix}"
    log = FrameLog([path])
    for msg in frames:
        log.write(msg)
    log.close()
    back = list(read_log(path))
    assert len(back) == len(frames)
    parser = Parser(load_database(), None)
    for sent, got in zip(frames, back):
        assert got.arbitration_id == sent.arbitration_id
        assert bytes(got.data) == bytes(sent.data)
        assert got.dlc == len(sent.data)
        if suffix in CARRY_FD_FLAGS:
            assert got.is_fd and got.bitrate_switch
        # relative time to the microsecond (ASC and TRC keep the offset from the start)
        assert (got.timestamp - back[0].timestamp) == pytest.approx(
            sent.timestamp - frames[0].timestamp, abs=2e-6)
    # every frame still passes the receiver's checks (CRC, counters), FD flag restored for CSV
    for got in back:
        got.is_fd = True
        assert parser.parse(got, 0) is not None
    assert parser.rejected == 0


def test_a_deferred_log_is_written_at_close_with_the_send_times(tmp_path):
    frames = _frames()[:5]
    log = FrameLog([tmp_path / "bus.log"])
    log.defer()
    for msg in frames:
        log.write(msg)
    log.writers[0].file.flush()
    assert (tmp_path / "bus.log").read_text() == ""  # nothing written while deferred
    frames[0].timestamp += 99.0  # a message object reused after it was logged
    log.close()
    back = list(read_log(tmp_path / "bus.log"))
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in frames]
    assert back[0].timestamp == pytest.approx(1_700_000_000.0, abs=1e-5)


@pytest.mark.parametrize("name", ["bus.txt", "bus", "bus.json", "bus.db"])
def test_an_unknown_suffix_is_refused_naming_every_format(name):
    with pytest.raises(LogFormatError) as err:
        check_log_path(name)
    for suffix in (".blf", ".asc", ".log", ".csv", ".trc", ".mf4"):
        assert suffix in str(err.value)
    assert repr(name) in str(err.value)


@pytest.mark.skipif(mf4_available(), reason="asammdf is installed: .mf4 works here")
def test_mf4_without_asammdf_says_what_is_missing():
    with pytest.raises(LogFormatError, match=r"asammdf.*\.blf, \.asc, \.log, \.csv, \.trc"):
        check_log_path("bus.mf4")


@pytest.mark.parametrize("command", ["run", "plant", "ecu", "record"])
@pytest.mark.slow
def test_cli_refuses_a_bad_log_suffix_before_it_starts(tmp_path, command):
    proc = subprocess.run([MOOSE, command, "--log", str(tmp_path / "bus.txt"),
                           "--interface", "virtual"],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "MOOSE_HIL_NO_COMPILE": "1"})
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.startswith("error: log file ") and "'.txt'" in proc.stderr
    assert ".blf" in proc.stderr and ".trc" in proc.stderr
    assert "Traceback" not in proc.stderr


NODES_DRIVER = """
import json, subprocess, sys
moose, out = sys.argv[1:3]
ecu = subprocess.Popen([moose, "ecu", "--interface", "udp_multicast", "--log", out + "/ecu.asc"],
                       stderr=subprocess.PIPE, text=True)
plant = subprocess.run([moose, "plant", "--interface", "udp_multicast", "--scenario", "moving",
                        "--until-s", "4", "--summary", out + "/s.json", "--log",
                        out + "/plant.blf"], capture_output=True, text=True, timeout=240)
_, ecu_err = ecu.communicate(timeout=60)
print(json.dumps({"plant": plant.returncode, "ecu": ecu.returncode,
                  "err": plant.stderr[-2000:] + ecu_err[-2000:]}))
"""


@pytest.mark.slow
@pytest.mark.skipif(not netns.can_unshare(),
                    reason="no private network namespace (needs root and unshare -n)")
def test_each_node_logs_what_it_sent_and_received_once(tmp_path):
    key = os.urandom(32).hex()
    proc = subprocess.run(netns.private_netns_command([sys.executable, "-c", NODES_DRIVER, MOOSE,
                                                       str(tmp_path)]),
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MOOSE_HIL_SECOC_KEY": key})
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["plant"] == 0 and result["ecu"] == 0, result["err"]
    ticks = json.loads((tmp_path / "s.json").read_text())["ticks"]

    def exchange(path):  # the 1 kHz exchange as a node logged it
        return [(m.arbitration_id, bytes(m.data)) for m in read_log(path)
                if m.arbitration_id in (0x100, 0x110)]

    plant, ecu = exchange(tmp_path / "plant.blf"), exchange(tmp_path / "ecu.asc")
    assert plant == ecu  # the same frames, in the same order, each once
    assert [i for i, _ in plant].count(0x110) == ticks
    assert [i for i, _ in plant].count(0x100) == ticks
