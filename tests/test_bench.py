"""The benchmark runs and writes its contract (speeds are reported, never asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # closed loops or processes (conftest.py)

MOOSE = str(Path(sys.executable).with_name("moose-hil"))

CONTRACT = {
    "planner": ("baseline", "backend", "plans", "solve_ms_median", "solve_ms_p99", "solve_ms_max",
                "baseline_solve_ms_median", "speedup_vs_baseline", "missed",
                "iterations_median", "ms_per_iteration_median"),
    "follower": ("step_us_median", "step_us_p99"),
    "plant": ("tick_us_median", "tick_us_p99"),
    "loop": ("realtime_factor_lockstep", "realtime_factor_lockstep_worst",
             "realtime_factor_lockstep_busy_poll", "realtime_factor_lockstep_busy_poll_worst",
             "realtime_factor_lockstep_no_solves", "realtime_factor_lockstep_no_solves_worst",
             "latency_us_p50",
             "latency_us_p99", "latency_us_p99_worst", "late_commands", "late_fraction",
             "late_fraction_worst", "ticks", "realtime_factor_in_process",
             "realtime_factor_in_process_worst"),
    "in_process": ("backend", "realtime_factor", "realtime_factor_worst", "baseline_backend",
                   "baseline_realtime_factor", "ratio_vs_baseline", "tick_us_without_solves",
                   "solve_share", "solve_share_worst", "realtime_factor_by_scenario",
                   "realtime_factor_worst_by_scenario", "solves_allow_by_scenario"),
    "sweep": ("runs", "workers", "runs_per_s_sequential", "runs_per_s_sequential_worst",
              "runs_per_s_cluster", "runs_per_s_cluster_after_start",
              "speedup_vs_sequential", "speedup_vs_sequential_worst",
              "realtime_factor_in_process"),
}


def test_bench_quick_writes_the_contract(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([MOOSE, "bench", "--quick", "--json", str(out)], capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())
    assert isinstance(data["machine"], str) and "cores" in data["machine"]
    for section, keys in CONTRACT.items():
        for key in keys:
            assert key in data[section], (section, key)
    planner = data["planner"]
    assert planner["plans"] >= 60  # every plan of the four scenarios
    assert planner["speedup_vs_baseline"] == planner["baseline_solve_ms_median"] / \
        planner["solve_ms_median"]
    assert planner["objective_rel_diff_median"] < 1e-4   # the same plans, not just fast ones
    assert data["follower"]["step_us_median"] > 0 and data["plant"]["tick_us_median"] > 0
    assert "speed-up vs baseline" in proc.stdout
    sweep = data["sweep"]
    assert sweep["runs"] >= 2 and sweep["speedup_vs_sequential"] == \
        sweep["runs_per_s_cluster_after_start"] / sweep["runs_per_s_sequential"]
    assert sweep["runs_per_s_cluster"] <= sweep["runs_per_s_cluster_after_start"]
    assert "sweep, local cluster" in proc.stdout
    # the two-process runs ran (a run that fails is the loop's error, shown in the output)
    assert "error" not in data["loop"], data["loop"]["error"]
    in_process = data["in_process"]
    assert in_process["baseline_backend"] == "ipopt" and in_process["scenarios"] == \
        ["straight", "left", "right", "moving"]
    assert 0 < in_process["realtime_factor_worst"] <= in_process["realtime_factor"]
    # every scenario plans, and the ticks take time too
    assert 0 < in_process["solve_share"] <= in_process["solve_share_worst"] < 1
    assert in_process["ratio_vs_baseline"] == \
        in_process["realtime_factor"] / in_process["baseline_realtime_factor"]
    assert data["loop"]["realtime_factor_in_process"] == in_process["realtime_factor"]
    # per scenario: the solves alone allow more than the loop makes (its ticks cost time too),
    # and the worst run of the four is the worst scenario's
    by_scenario = in_process["realtime_factor_by_scenario"]
    assert list(by_scenario) == in_process["scenarios"]
    for name, factor in by_scenario.items():
        assert 0 < in_process["realtime_factor_worst_by_scenario"][name] <= factor
        assert in_process["solves_allow_by_scenario"][name] > factor
    assert min(in_process["realtime_factor_worst_by_scenario"].values()) == \
        in_process["realtime_factor_worst"]
    assert "the solves alone allow" in proc.stdout
    assert planner["ms_per_iteration_median"] > 0
    assert data["loop"]["realtime_factor_lockstep_no_solves"] > 0
    assert "the same, aeb (nothing solved)" in proc.stdout
    assert "in-process loop, paper scenarios" in proc.stdout
    assert "share of the wall time in solves" in proc.stdout


def test_the_planner_replay_warm_starts_and_compares_as_the_controller_uses_plans():
    # a plan "feasible to 1e-6" at Infeasible_Problem_Detected (plain IPOPT on two of the
    # right turn's plans, its objective far from the optimum) is not usable for the
    # controller, so the replay neither compares it nor warm-starts from it
    from types import SimpleNamespace

    from bus_tools.app.bench import replay_planner
    statuses = iter(["Solve_Succeeded", "Infeasible_Problem_Detected",
                     "Search_Direction_Becomes_Too_Small", "Solve_Succeeded"])
    seen = []

    class Planner:
        def solve(self, start_s, state, kappa, emin, emax, previous=None):
            seen.append(previous)
            status = next(statuses)
            return SimpleNamespace(status=status, success=status == "Solve_Succeeded",
                                   max_violation=1e-9, solve_s=0.001, iterations=10,
                                   objective=start_s, attempts=1)
    problems = [{"scenario": "x", "start_s": float(i), "state": None, "kappa": None,
                 "emin": None, "emax": None} for i in range(4)]
    rows = replay_planner(problems, Planner())
    assert [r["usable"] for r in rows] == [True, False, True, True]
    assert seen[0] is None
    assert seen[1].objective == 0.0 and seen[2].objective == 0.0  # not from the rejected one
    assert seen[3].objective == 2.0
