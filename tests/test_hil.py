"""The HIL: ECU and plant as bus nodes. The same checks on python-can's in-process virtual bus
(threads) and, between two processes, on udp_multicast inside a private network namespace."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bus_tools.can.bus import resolve_bus_config
from bus_tools.host.netns import can_unshare, private_netns_command
from ecu.node import EcuSettings, run_ecu
from plant.node import PlantSettings, run_plant
from plant.scenario import BUILTIN_SCENARIOS, scenario_to_toml

MOOSE = str(Path(sys.executable).with_name("moose-hil"))
needs_netns = pytest.mark.skipif(not can_unshare(),
                                 reason="no private network namespace (needs root and unshare -n)")


pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def in_process(paper_runs):
    return {name: run.summary for name, run in paper_runs.items()}


def run_on_virtual_bus(name: str, channel: str) -> dict:
    config = resolve_bus_config("virtual", channel)
    ecu_result = {}
    thread = threading.Thread(target=lambda: ecu_result.setdefault("r", run_ecu(config)),
                              daemon=True)
    thread.start()
    result = run_plant(config, BUILTIN_SCENARIOS[name], PlantSettings(mode="lockstep"))
    thread.join(20)
    assert not thread.is_alive()
    return result.summary


def run_cross_process(tmp_path: Path, name: str, mode: str = "lockstep", *extra: str) -> dict:
    tmp_path.mkdir(parents=True, exist_ok=True)
    summary = tmp_path / f"{name}-{mode}.json"
    cmd = private_netns_command([MOOSE, "run", "--interface", "udp_multicast", "--scenario",
                                 name, "--mode", mode, "--summary", str(summary), *extra])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return json.loads(summary.read_text())


def check_agrees(bus_summary: dict, reference: dict) -> None:
    # encoding on the bus must not change the manoeuvre (docs/bus.md: within 0.5 km/h)
    assert bus_summary["v_at_obstacle_kmh"] == pytest.approx(reference["v_at_obstacle_kmh"],
                                                             abs=0.5)
    assert bus_summary["min_obstacle_clearance_m"] == pytest.approx(
        reference["min_obstacle_clearance_m"], abs=0.05)
    assert not bus_summary["collision"] and not bus_summary["off_road"]
    assert bus_summary["bus"]["rejected"] == 0
    assert bus_summary["bus"]["command_timeouts"] == 0
    assert not bus_summary["fallback_engaged"]
    # the run ends near standstill, where the planner's hand-over to braking is sensitive:
    # quantisation may move that end by a replanning step or two
    assert abs(bus_summary["plans"]["count"] - reference["plans"]["count"]) <= 2


class TestVirtualBus:
    def test_straight_lockstep_agrees_with_in_process(self, in_process):
        summary = run_on_virtual_bus("straight", "hil-straight")
        check_agrees(summary, in_process["straight"])
        assert summary["interface"] == "virtual"


@needs_netns
class TestUdpMulticastTwoProcesses:
    @pytest.mark.parametrize("name", list(BUILTIN_SCENARIOS))
    def test_lockstep_agrees_with_in_process(self, tmp_path, in_process, name):
        summary = run_cross_process(tmp_path, name)
        check_agrees(summary, in_process[name])
        assert summary["interface"] == "udp_multicast"
        assert summary["ecu"]["planner_backend"] == "ipopt"  # auto: the paper's, in lockstep
        assert summary["processes"] == {"plant_exit": 0, "ecu_exit": 0}
        # the ECU's safety net reports as in process: it never acts in the paper's runs
        assert summary["safety"] == in_process[name]["safety"]
        assert summary["safety"]["fallback_engaged"] is False
        # the summary's contract (the README)
        for key in ("scenario", "mode", "interface", "channel", "v_at_obstacle_kmh",
                    "min_obstacle_clearance_m", "max_abs_e_m", "collision", "off_road",
                    "final_speed_kmh", "max_body_slip_deg", "sim_time_s", "wall_time_s"):
            assert key in summary
        for key in ("count", "solve_ms_median", "solve_ms_max", "missed"):
            assert key in summary["plans"]
        for key in ("frames_sent", "frames_received", "rejected", "command_timeouts",
                    "latency_us_p50", "latency_us_p99"):
            assert key in summary["bus"]

    def test_the_wheel_slip_limit_reaches_the_ecu_over_the_bus(self, tmp_path, wet_left_curve):
        """``moose-hil run --wheel-slip-limit``: the ECU process releases the locked wheels
        (docs/controller.md, the wheel-slip limit). A wet left curve the ECU believes dry
        (tests/test_wheel_slip.py runs it in process): without the limit the car slides 4 m
        past the outer edge, with it the car keeps the road within centimetres."""
        runs = {}
        for name, extra in (("locked", ()), ("limited", ("--wheel-slip-limit",))):
            scenario = tmp_path / name / "wet.toml"
            scenario.parent.mkdir()
            scenario.write_text(scenario_to_toml(wet_left_curve(90.0)))
            runs[name] = run_cross_process(tmp_path / name, str(scenario), "lockstep", *extra)
        assert runs["locked"]["ecu"]["wheel_slip_limit"] is False
        assert runs["limited"]["ecu"]["wheel_slip_limit"] is True
        assert runs["locked"]["max_past_edge_m"] > 2.0
        assert runs["limited"]["max_past_edge_m"] < 0.5

    def test_the_friction_estimate_reaches_the_ecu_over_the_bus(self, tmp_path, wet_left_curve):
        """``moose-hil run --friction-estimate``: the ECU process reads the wet road's friction
        from the wheel speeds, loads and slip angles of PLANT_STATE within the first metres,
        and the summary says so (tests/test_friction_estimate.py runs it in process)."""
        scenario = tmp_path / "wet.toml"
        scenario.write_text(scenario_to_toml(wet_left_curve(90.0)))
        summary = run_cross_process(tmp_path, str(scenario), "lockstep", "--friction-estimate")
        report = summary["friction_estimate"]
        assert summary["ecu"]["wheel_slip_limit"] is True  # the estimate brings the limit
        assert report["in_use"] and report["mu_hat_initial"] == 1.07
        assert report["friction_share"] == pytest.approx(0.5, abs=0.02)
        assert report["changes"][0]["s_m"] < 3.0
        assert report["mu_hat_final"] == pytest.approx(0.5)

    def test_the_friction_estimate_in_real_time_has_its_planners_before_the_run(
            self, tmp_path, wet_left_curve):
        """Real time: the planner process builds every planner the estimate can ask for at its
        start; one built at the change (a compiled one took 50-90 s) left the ECU waiting for
        its planner process at the end, and the ECU failed. Only the estimate is checked
        here, not the timing (the machine is shared)."""
        scenario = tmp_path / "wet.toml"
        scenario.write_text(scenario_to_toml(wet_left_curve(90.0)))
        summary = run_cross_process(tmp_path, str(scenario), "realtime", "--friction-estimate")
        report = summary["friction_estimate"]
        assert summary["processes"] == {"plant_exit": 0, "ecu_exit": 0}
        assert report["in_use"] and report["mu_hat_final"] == pytest.approx(0.5)
        assert summary["plans"]["count"] > 10

    def test_busy_polling_changes_the_speed_of_lockstep_not_its_run(self, tmp_path):
        blocking = run_cross_process(tmp_path / "blocking", "straight")
        polling = run_cross_process(tmp_path / "polling", "straight", "lockstep",
                                    "--busy-poll-us", "2000")
        # lockstep replays to the bit: the same run, whatever the waiting
        for key in ("v_at_obstacle_kmh", "min_obstacle_clearance_m", "max_abs_e_m",
                    "final_speed_kmh", "sim_time_s", "end_reason", "safety"):
            assert polling[key] == blocking[key], key
        assert polling["plans"]["count"] == blocking["plans"]["count"]
        assert polling["bus"]["command_timeouts"] == 0 and polling["bus"]["rejected"] == 0

    def test_moving_realtime_is_safe(self, tmp_path):
        summary = run_cross_process(tmp_path, "moving", "realtime")
        assert summary["mode"] == "realtime"
        # --planner-backend auto: fatrop in real time (plain IPOPT misses its budgets here)
        assert summary["ecu"]["planner_backend"] == "fatrop"
        assert not summary["collision"] and not summary["off_road"]
        assert summary["min_obstacle_clearance_m"] >= 0.0
        assert summary["plans"]["count"] >= 10
        assert summary["bus"]["latency_samples"] > 0.9 * summary["ticks"]

    def test_candump_log_decodes_with_cantools(self, tmp_path):
        log = tmp_path / "run.log"
        summary = run_cross_process(tmp_path, "straight", "lockstep", "--until-s", "6",
                                    "--candump", str(log))
        proc = subprocess.run([sys.executable, "-m", "cantools", "decode",
                               str(Path(__file__).resolve().parents[1] / "dbc" / "moose_hil.dbc")],
                              stdin=log.open(), capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0
        lines = log.read_text().splitlines()
        decoded = [l for l in proc.stdout.splitlines() if l.endswith("::")]
        assert len(decoded) == len(lines) > 2 * summary["ticks"]
        assert "Unknown frame id" not in proc.stdout
        assert proc.stdout.count("PLANT_STATE(") == summary["ticks"]


@needs_netns
def test_ctrl_c_stops_both_nodes_and_still_writes_a_marked_summary(tmp_path):
    import os
    import signal
    import time
    summary, candump = tmp_path / "summary.json", tmp_path / "frames.log"
    proc = subprocess.Popen(
        private_netns_command([MOOSE, "run", "--interface", "udp_multicast", "--scenario",
                               "moving", "--summary", str(summary), "--candump", str(candump)]),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # Ctrl-C once the frames show the run under way (a fixed sleep races a faster lockstep)
    deadline = time.monotonic() + 60
    while (not candump.exists() or candump.stat().st_size < 100_000) and \
            proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole group
    started = time.monotonic()
    out, _ = proc.communicate(timeout=60)
    assert time.monotonic() - started < 15, out
    assert proc.returncode == 130, out
    data = json.loads(summary.read_text())
    assert data["interrupted"] is True and data["status"] == "aborted"


@needs_netns
def test_the_main_job_writes_one_recording_of_both_nodes_and_the_figures(tmp_path):
    from bus_tools.record.recording import verify_rrd
    rrd, figures = tmp_path / "run.rrd", tmp_path / "fig"
    summary = run_cross_process(tmp_path, "moving", "lockstep", "--rrd", str(rrd),
                                "--figures", str(figures))
    saved = verify_rrd(rrd)
    assert {"sim_time", "tick"} <= set(saved["timelines"])
    entities = set(saved["entities"])
    for entity in ("/vehicle/speed_kmh", "/command/T_1_Nm", "/actuator/T_1_Nm",   # plant part
                   "/follower/lambda", "/reference/theta_s_deg", "/planner/solve_ms",  # ECU part
                   "/scene/moose", "/scene/car/footprint", "/scene/plan/latest",
                   "/bus/latency_us", "/bus/rate/ECU_COMMAND_hz", "/bus/tick_jitter_us"):
        assert entity in entities, entity
    speed = saved["scalar_at"]("vehicle/speed_kmh", "s_mm", 20_000)
    assert speed == pytest.approx(summary["v_at_obstacle_kmh"], abs=0.5)
    assert len(saved["recordings"]) == 1
    assert sorted(p.name for p in figures.glob("*.png")) == [
        "angles.png", "path.png", "planner.png", "velocity.png", "yaw.png"]
