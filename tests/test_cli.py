"""The command line: help, the simple subcommands, and bad input as `error: ...` with exit 1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # closed loops or processes (conftest.py)

MOOSE = str(Path(sys.executable).with_name("moose-hil"))
SUBCOMMANDS = ("run", "plant", "ecu", "scenarios", "vcan", "busload", "bench", "reach",
               "record", "replay")


def moose(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([MOOSE, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def test_help_lists_every_subcommand():
    proc = moose("--help")
    assert proc.returncode == 0
    for name in SUBCOMMANDS:
        assert name in proc.stdout


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_each_subcommand_has_help(name):
    proc = moose(name, "--help")
    assert proc.returncode == 0
    assert f"moose-hil {name}" in proc.stdout


def test_run_help_has_the_contract_options():
    out = moose("run", "--help").stdout
    for option in ("--scenario", "--mode", "--interface", "--channel", "--rrd", "--spawn",
                   "--connect", "--figures", "--summary", "--candump", "--until-s", "--faults",
                   "--log", "--rt-priority"):
        assert option in out


@pytest.mark.parametrize("command", ["run", "ecu"])
def test_a_rescue_without_fatrop_is_refused_by_name(command):
    proc = moose(command, "--planner-backend", "ipopt", "--planner-rescue", "ipopt")
    assert proc.returncode == 1
    assert "error: --planner-rescue ipopt: only with --planner-backend fatrop or auto" in \
        proc.stderr
    assert "it is ipopt" in proc.stderr


def test_scenarios_lists_the_builtins():
    out = moose("scenarios").stdout
    for name in ("straight", "left", "right", "moving"):
        assert name in out


def test_busload_is_under_70_percent_at_the_readme_bitrates():
    proc = moose("busload", "--bitrate", "500000", "--data-bitrate", "2000000")
    assert proc.returncode == 0
    total = [line for line in proc.stdout.splitlines() if "total" in line.lower()]
    assert total, proc.stdout
    percent = float(total[-1].split("%")[0].split()[-1])
    assert 30.0 < percent < 70.0
    for name in ("PLANT_STATE", "ECU_COMMAND", "ENV_OBSTACLE"):
        assert name in proc.stdout


def test_busload_grows_when_the_data_phase_slows_down():
    def total(data_bitrate):
        out = moose("busload", "--data-bitrate", str(data_bitrate)).stdout
        line = [l for l in out.splitlines() if "total" in l.lower()][-1]
        return float(line.split("%")[0].split()[-1])
    assert total(1_000_000) > total(2_000_000) > total(5_000_000)


def check_error(proc, *needles):
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert proc.stderr.startswith("error: ") or "\nerror: " in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in proc.stderr, proc.stderr


def test_unknown_scenario_is_an_error_naming_it(tmp_path):
    summary = tmp_path / "s.json"
    check_error(moose("plant", "--scenario", "moose", "--summary", str(summary)),
                "unknown scenario 'moose'", "straight")
    assert not summary.exists()


def test_bad_scenario_file_names_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\ninitial_speed_kmh = "fast"\nroad_halfwidth_m = 2\n')
    check_error(moose("plant", "--scenario", str(bad)), "initial_speed_kmh",
                "unknown key 'road_halfwidth_m'")


def test_unknown_interface_is_an_error():
    check_error(moose("plant", "--scenario", "straight", "--interface", "carrier-pigeon"),
                "unknown CAN interface 'carrier-pigeon'")


def test_a_channel_that_does_not_exist_is_named():
    check_error(moose("ecu", "--interface", "socketcan", "--channel", "vcan9",
                      "--wait-for-plant-s", "1"), "vcan9")


def test_missing_dbc_is_named(tmp_path):
    missing = tmp_path / "nope.dbc"
    check_error(moose("busload", env={"MOOSE_HIL_DBC": str(missing)}), str(missing))


def test_bad_fault_spec_is_named():
    check_error(moose("plant", "--scenario", "straight", "--faults", "drop=2"), "drop")
    check_error(moose("plant", "--scenario", "straight", "--faults", "explode=1"),
                "unknown key 'explode'")


@pytest.mark.parametrize("command", [("plant", "--scenario", "straight"), ("ecu",), ("run",)])
def test_a_bad_busy_poll_time_is_named_before_anything_runs(command):
    check_error(moose(*command, "--busy-poll-us", "-5"), "--busy-poll-us -5",
                "expected 0 to 100000 microseconds")


@pytest.mark.parametrize("command", [("ecu",), ("run",)])
def test_the_friction_refusal_is_for_the_planning_controllers_only(command):
    check_error(moose(*command, "--controller", "aeb", "--friction-excess", "0.01"),
                "--friction-excess: only with --controller paper or robust")
    check_error(moose(*command, "--friction-excess", "0"),
                "--friction-excess 0: expected off or a fraction of mu_hat")
    check_error(moose(*command, "--controller", "robust", "--friction-excess", "some"),
                "--friction-excess some: expected off or a fraction of mu_hat")


def test_debug_shows_the_traceback():
    proc = moose("--debug", "plant", "--scenario", "moose")
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr


def test_vcan_status_reports_the_channel():
    proc = moose("vcan", "status")
    assert proc.returncode == 0
    assert proc.stdout.startswith("vcan0:")


def test_udp_multicast_outside_a_private_namespace_is_refused():
    proc = moose("plant", "--scenario", "straight", "--interface", "udp_multicast",
                 env={"MOOSE_HIL_NETNS": ""})
    check_error(proc, "private network namespace")
