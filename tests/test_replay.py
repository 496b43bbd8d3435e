"""A lockstep run logged in every format python-can writes, each log equal to the candump
capture, and ``moose-hil replay`` of it: to the bit, and diverging exactly where it must."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from bus_tools.host import netns
from bus_tools.can.codec import DEFAULT_DBC_PATH, profile5_crc
from bus_tools.can.framelog import mf4_available, read_log

MOOSE = str(Path(sys.executable).with_name("moose-hil"))
FORMATS = [".blf", ".asc", ".trc", ".csv"] + ([".mf4"] if mf4_available() else [])
CARRY_FD_FLAGS = {".blf", ".asc", ".trc", ".mf4"}

needs_netns = pytest.mark.skipif(not netns.can_unshare(),
                                 reason="no private network namespace (needs root and unshare -n)")


def user_netns(argv: list[str]) -> list[str]:
    """A namespace as a user makes it by hand (no MOOSE_HIL_NETNS marker): lo, routed."""
    ip = netns._which("ip")
    return [netns._which("unshare"), "-n", "--", "/bin/sh", "-c",
            f'{ip} link set lo up && {ip} route add 224.0.0.0/4 dev lo && exec "$@"', "sh",
            *argv]


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("logged-run")
    logs = [out / f"run{suffix}" for suffix in FORMATS]
    env = {k: v for k, v in os.environ.items()
           if k not in (netns.NETNS_ENV, "CAN_INTERFACE", "CAN_CHANNEL")}
    # no --interface: on this kernel (no SocketCAN) run must see that the namespace is private
    proc = subprocess.run(
        user_netns([MOOSE, "run", "--scenario", "moving", "--summary", str(out / "s.json"),
                    "--candump", str(out / "candump.log"),
                    *(arg for path in logs for arg in ("--log", str(path)))]),
        capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return {"dir": out, "logs": logs, "candump": out / "candump.log",
            "summary": json.loads((out / "s.json").read_text()), "stderr": proc.stderr}


@needs_netns
@pytest.mark.slow
def test_run_in_a_user_made_namespace_uses_udp_multicast_there(lockstep_run):
    summary = lockstep_run["summary"]
    assert summary["interface"] == "udp_multicast"
    assert "namespace is private (lo only)" in lockstep_run["stderr"]
    assert summary["logs"] == [str(p) for p in lockstep_run["logs"]]
    assert summary["bus"]["rejected"] == 0 and summary["status"] == "finished"
    assert summary["timing"]["valid"] is True and summary["timing"]["simulated"] is True


@needs_netns
@pytest.mark.slow
@pytest.mark.parametrize("suffix", FORMATS)
def test_every_log_reads_back_equal_to_the_candump_capture_and_decodes(lockstep_run, suffix):
    reference = list(read_log(lockstep_run["candump"]))
    got = list(read_log(lockstep_run["dir"] / f"run{suffix}"))
    ticks = lockstep_run["summary"]["ticks"]
    assert len(got) == len(reference) > 2 * ticks
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH))
    names = []
    for ref, msg in zip(reference, got):
        assert (msg.arbitration_id, bytes(msg.data)) == (ref.arbitration_id, bytes(ref.data))
        if suffix in CARRY_FD_FLAGS:
            assert (msg.is_fd, msg.bitrate_switch) == (ref.is_fd, ref.bitrate_switch) == \
                (True, True)
        assert (msg.timestamp - got[0].timestamp) == pytest.approx(
            ref.timestamp - reference[0].timestamp, abs=2e-6)
        message = db.get_message_by_frame_id(msg.arbitration_id)
        message.decode(bytes(msg.data))  # every frame decodes with cantools
        names.append(message.name)
    assert names.count("PLANT_STATE") == ticks
    assert names.count("ECU_COMMAND") == ticks


def replay(log: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    report = log.with_name(log.name + ".replay.json")
    proc = subprocess.run([MOOSE, "replay", str(log), *args, "--json", str(report)],
                          capture_output=True, text=True, timeout=300)
    return proc, (json.loads(report.read_text()) if report.exists() else {})


@needs_netns
@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".log", *FORMATS])
def test_a_lockstep_log_replays_to_the_bit(lockstep_run, suffix):
    log = lockstep_run["candump"] if suffix == ".log" else lockstep_run["dir"] / f"run{suffix}"
    proc, report = replay(log, "--scenario", "moving")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "identical to the bit" in proc.stdout
    summary = lockstep_run["summary"]
    assert report["identical"] is True and report["mode"] == "lockstep"
    assert report["ticks_compared"] == report["ticks_identical"] == summary["ticks"]
    assert report["first_diverging_tick"] is None and report["max_abs_diff"] == {}
    assert report["fallback_tick"] is None
    for key in ("v_at_obstacle_kmh", "min_obstacle_clearance_m", "collision", "final_speed_kmh"):
        assert report["judged"][key] == summary[key]


@needs_netns
@pytest.mark.slow
def test_a_changed_command_makes_the_states_diverge_from_the_next_tick(lockstep_run, tmp_path):
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH))
    command = db.get_message_by_name("ECU_COMMAND")
    frames = list(read_log(lockstep_run["candump"]))
    changed_tick = 1500
    for msg in frames:
        if msg.arbitration_id != command.frame_id:
            continue
        signals = command.decode(bytes(msg.data), decode_choices=False)
        if signals["tick_answered"] != changed_tick:
            continue
        signals["brake_torque_1"] -= 200.0  # 200 N m more on the front left wheel, one tick
        data = bytearray(command.encode(signals, strict=False))
        data[20:] = msg.data[20:]  # the SecOC trailer as it was (not checked without a key)
        crc = profile5_crc(bytes(data), command.frame_id)
        data[0:2] = bytes((crc & 0xFF, crc >> 8))
        msg.data = bytearray(data)
        break
    else:
        pytest.fail(f"no ECU_COMMAND answering tick {changed_tick}")
    log = tmp_path / "changed.blf"
    with can.Logger(str(log)) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    proc, report = replay(log, "--scenario", "moving")
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "MISMATCH" in proc.stdout and f"first diverging tick {changed_tick + 1}" in proc.stdout
    assert report["identical"] is False
    assert report["first_diverging_tick"] == changed_tick + 1
    assert report["ticks_identical"] == changed_tick + 1  # every tick before it: to the bit
    assert "omega_1" in report["first_diverging_signals"]
    assert report["max_abs_diff"]["omega_1"] > 0


@needs_netns
@pytest.mark.slow
def test_another_plant_start_diverges_at_tick_zero_and_names_the_signal(lockstep_run, tmp_path):
    scenario = tmp_path / "slower.toml"
    scenario.write_text('name = "slower"\ninitial_speed_kmh = 89.0\nroad_half_width_m = 2.5\n'
                        'end_s_m = 45.0\n[[curvature]]\nfrom_s_m = 0.0\nkappa_per_m = 0.0\n')
    proc, report = replay(lockstep_run["candump"], "--scenario", str(scenario))
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert report["first_diverging_tick"] == 0
    assert "vx" in report["first_diverging_signals"]
    assert report["max_abs_diff"]["vx"] == pytest.approx(1.0 / 3.6, abs=0.05)
    assert "max |replayed - recorded|: " in proc.stdout and " m/s" in proc.stdout


@pytest.mark.slow
def test_replay_refuses_a_log_without_frames_of_this_bus(tmp_path):
    log = tmp_path / "other.blf"
    with can.Logger(str(log)) as writer:
        writer.on_message_received(can.Message(arbitration_id=0x7FF, data=b"\x01\x02"))
    proc, _ = replay(log, "--scenario", "moving")
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"error: log file {str(log)!r} has no valid ECU_COMMAND")
