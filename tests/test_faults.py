"""Faults on purpose: the injector, and whole runs between two processes with faults applied."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bus_tools.can.faults import FaultInjector, FaultSpecError, parse_faults
from bus_tools.host.netns import can_unshare, private_netns_command

MOOSE = str(Path(sys.executable).with_name("moose-hil"))
needs_netns = pytest.mark.skipif(not can_unshare(),
                                 reason="no private network namespace (needs root and unshare -n)")


def frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100, is_fd=True, data=bytes([i % 256]) * 8)


def test_spec_parses_every_key():
    spec = parse_faults("drop=0.05,delay_ms=2,jitter_ms=1,corrupt=0.01,duplicate=0.02,seed=7,"
                        "stop=ecu@25")
    assert (spec.drop, spec.delay_ms, spec.jitter_ms, spec.corrupt, spec.duplicate, spec.seed) \
        == (0.05, 2.0, 1.0, 0.01, 0.02, 7)
    assert spec.stop_node == "ecu" and spec.stop_at_s_m == 25.0
    assert parse_faults(None).any_frame_faults is False


@pytest.mark.parametrize("text,needle", [("drop=1.5", "drop"), ("stop=moose@3", "stop"),
                                         ("jitter_ms=x", "jitter_ms"), ("nonsense", "key=value")])
def test_bad_specs_are_named(text, needle):
    with pytest.raises(FaultSpecError, match=needle):
        parse_faults(text)


def test_drop_is_seeded_and_close_to_its_probability():
    def dropped(seed):
        inj = FaultInjector(parse_faults(f"drop=0.1,seed={seed}"))
        sent = sum(len(inj.submit(frame(i), i * 1_000_000)) for i in range(5000))
        return 5000 - sent, inj.counts["drop"]
    a, counted = dropped(3)
    assert a == counted and 400 < a < 600
    assert dropped(3) == (a, counted)          # repeatable
    assert dropped(4)[0] != a                  # and the seed matters


def test_delay_and_jitter_keep_the_order_of_a_nodes_frames():
    inj = FaultInjector(parse_faults("delay_ms=2,jitter_ms=3"))
    out = []
    for i in range(200):
        out += inj.submit(frame(i), i * 1_000_000)
    out += inj.release(10**12)
    assert [m.data[0] for m in out] == [i % 256 for i in range(200)]
    # nothing leaves before its delay
    inj = FaultInjector(parse_faults("delay_ms=2"))
    assert inj.submit(frame(0), 0) == []
    assert inj.release(1_999_999) == []
    assert len(inj.release(2_000_000)) == 1


def test_corrupt_flips_a_byte_and_duplicate_sends_twice():
    inj = FaultInjector(parse_faults("corrupt=1"))
    original = frame(5)
    (out,) = inj.submit(original, 0)
    assert out.data != original.data and len(out.data) == len(original.data)
    assert sum(a != b for a, b in zip(out.data, original.data)) == 1
    inj = FaultInjector(parse_faults("duplicate=1"))
    assert len(inj.submit(frame(1), 0)) == 2 and inj.counts["duplicate"] == 1


def run(tmp_path: Path, name: str, mode: str, faults: str, *extra: str):
    summary = tmp_path / "summary.json"
    cmd = private_netns_command([MOOSE, "run", "--interface", "udp_multicast", "--scenario", name,
                                 "--mode", mode, "--faults", faults, "--summary", str(summary),
                                 *extra])
    started = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    return proc, (json.loads(summary.read_text()) if summary.exists() else None), \
        time.monotonic() - started


@needs_netns
@pytest.mark.slow
def test_moving_realtime_with_drops_and_jitter_avoids_the_moose(tmp_path):
    proc, summary, _ = run(tmp_path, "moving", "realtime", "drop=0.05,jitter_ms=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not summary["collision"] and not summary["off_road"]
    assert summary["min_obstacle_clearance_m"] >= 0.0
    faults = summary["faults"]
    assert faults["spec"] == "drop=0.05,jitter_ms=1"
    for node in ("plant", "ecu"):
        touched = faults[node]
        assert 0.03 * touched["frames"] < touched["drop"] < 0.07 * touched["frames"]
        assert touched["jitter"] == touched["frames"] - touched["drop"]
    # a frame after a lost one has a skipped counter: rejected and counted, never used
    assert summary["bus"]["rejected"] > 0
    assert summary["bus"]["rejected_by_reason"].get("skipped_counter", 0) > 0


@needs_netns
@pytest.mark.slow
def test_corrupted_frames_are_rejected_and_the_run_goes_on(tmp_path):
    proc, summary, _ = run(tmp_path, "straight", "lockstep", "corrupt=0.02,seed=3",
                           "--until-s", "25")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert summary["bus"]["rejected_by_reason"].get("bad_crc", 0) > 0
    assert summary["faults"]["plant"]["corrupt"] > 0
    assert not summary["collision"]
    assert summary["bus"]["state_resends"] > 0   # lost answers are asked for again


@needs_netns
@pytest.mark.slow
def test_ecu_that_dies_mid_run_leaves_the_plant_in_fallback(tmp_path):
    proc, summary, elapsed = run(tmp_path, "straight", "lockstep", "stop=ecu@12")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert summary["fallback_engaged"] is True
    fallback = summary["fallback"]
    assert fallback["s_m"] >= 12.0 and "ECU_COMMAND" in fallback["reason"]
    assert summary["processes"]["ecu_exit"] == 70
    assert summary["end_reason"].startswith(("nearly stopped", "end_s"))
    assert elapsed < 60


@needs_netns
@pytest.mark.slow
def test_ecu_that_dies_in_real_time_is_detected_within_the_timeout(tmp_path):
    proc, summary, _ = run(tmp_path, "straight", "realtime", "stop=ecu@10")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert summary["fallback_engaged"] is True
    # detection: 50 ms of simulated time without a valid command
    detect_s = summary["fallback"]["time_s"]
    assert summary["fallback"]["s_m"] < 10.0 + 25.0 * 0.1
    assert detect_s > 0


@needs_netns
@pytest.mark.slow
def test_plant_that_dies_never_leaves_the_ecu_hanging(tmp_path):
    proc, summary, elapsed = run(tmp_path, "straight", "lockstep", "stop=plant@8")
    assert proc.returncode == 1
    assert "error: the plant wrote no summary" in proc.stderr
    assert summary is None            # nothing half-written that looks complete
    assert elapsed < 60


@needs_netns
@pytest.mark.slow
def test_a_bus_that_disappears_mid_run_is_an_error_with_a_marked_summary(tmp_path):
    summary = tmp_path / "summary.json"
    script = tmp_path / "gone.sh"
    # the bus goes once the candump log shows the run well under way (a timed sleep would race
    # a lockstep run that gets faster)
    candump = tmp_path / "frames.log"
    script.write_text(
        f"{MOOSE} run --interface udp_multicast --scenario moving --summary {summary} "
        f"--candump {candump} > {tmp_path}/out.log 2>&1 &\npid=$!\n"
        f"while [ \"$(stat -c %s {candump} 2>/dev/null || echo 0)\" -lt 100000 ]; do "
        "kill -0 $pid 2>/dev/null || break; sleep 0.02; done\n"
        "ip link set lo down\nwait $pid\n"
        "exit $?\n")
    proc = subprocess.run(private_netns_command(["sh", str(script)]), capture_output=True,
                          text=True, timeout=120)
    out = (tmp_path / "out.log").read_text()
    assert proc.returncode == 1, out
    assert "error: the CAN bus" in out and "went away mid-run" in out
    assert "Traceback" not in out
    data = json.loads(summary.read_text())
    assert data["status"] == "aborted" and "went away" in data["error"]


@needs_netns
@pytest.mark.parametrize("victim", ["ecu", "plant"])
@pytest.mark.slow
def test_sigkill_of_one_node_never_leaves_the_other_hanging(tmp_path, victim):
    summary = tmp_path / "summary.json"
    script = tmp_path / "kill.sh"
    bus = "--interface udp_multicast"
    script.write_text(f"""
{MOOSE} ecu {bus} --report {tmp_path}/ecu.json > {tmp_path}/ecu.log 2>&1 &
ecu=$!
{MOOSE} --debug plant {bus} --scenario straight --mode realtime --summary {summary} \\
    > {tmp_path}/plant.log 2>&1 &
plant=$!
# kill half a second into the run (the straight run lasts 3.5 s), however long the start takes
for i in $(seq 600); do grep -q "run started" {tmp_path}/plant.log && break; sleep 0.1; done
sleep 0.5
kill -9 ${victim}
start=$(date +%s)
wait $ecu; echo "ecu=$?"
wait $plant; echo "plant=$?"
echo "took=$(( $(date +%s) - start ))"
""")
    proc = subprocess.run(private_netns_command(["sh", str(script)]), capture_output=True,
                          text=True, timeout=120)
    lines = dict(line.split("=") for line in proc.stdout.split() if "=" in line)
    assert int(lines["took"]) <= 8, proc.stdout
    if victim == "ecu":
        assert lines["ecu"] == "137" and lines["plant"] == "0", proc.stdout
        data = json.loads(summary.read_text())
        assert data["fallback_engaged"] and "ECU_COMMAND" in data["fallback"]["reason"]
        assert data["status"] == "finished"
    else:
        assert lines["plant"] == "137" and lines["ecu"] == "0", proc.stdout
        assert not summary.exists()
        report = json.loads((tmp_path / "ecu.json").read_text())
        assert report["safe_state"] is True and report["end_reason"] == "plant silent"
