"""What the car could do: the search over the plant's own inputs (plant/reachability.py) and
``moose-hil reach`` (docs/campaign.md, "Could the car have done it")."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from bus_tools.app.closed_loop import run_closed_loop
from ecu.variants import controller_settings
from plant.params import VehicleParams
from plant.reachability import (ReachSettings, ReachabilityError, _radau_coefficients,
                                best_margin, replay_inputs, straight_braking_guess)
from plant.scenario import Obstacle, Scenario, load_scenario

COARSE = ReachSettings(intervals_before=16, intervals_span=4, intervals_after=12)


def _collocation_step(z: float) -> float:
    """x(h) / x(0) of the collocation on x' = lambda x, z = lambda h."""
    c_mat, d_vec, _ = _radau_coefficients(3)
    states = np.linalg.solve(c_mat[1:, 1:] - z * np.eye(3), -c_mat[1:, 0])
    return d_vec[0] + d_vec[1:] @ states


def test_the_collocation_is_radau_iia_of_order_five():
    # Radau IIA with three stages: its stability function is the (2, 3) Pade approximant of
    # exp(z), so the error is O(z^6), and it damps a stiff mode (the wheel spin) at any step
    for z in (-0.2, -0.05, 0.1):
        pade = (1 + 2 * z / 5 + z * z / 20) / (1 - 3 * z / 5 + 3 * z * z / 20 - z ** 3 / 60)
        assert _collocation_step(z) == pytest.approx(pade, rel=1e-12)
        assert abs(_collocation_step(z) - math.exp(z)) < abs(z) ** 6
    assert abs(_collocation_step(-1e4)) < 1e-3


def test_a_scenario_without_an_obstacle_is_refused():
    with pytest.raises(ReachabilityError, match="needs an obstacle"):
        best_margin(Scenario(name="empty road"))


@pytest.mark.slow
def test_the_paper_straight_road_passes_by_what_the_gap_allows():
    # the paper's straight road, searched from braking straight into the moose: the search
    # has to find the swerve itself. The margin is the least clearance to the moose and to
    # both edges, so it can never exceed half the gap between the moose's edge and the far edge
    scenario = Scenario(name="straight", initial_speed_kmh=90.0, road_half_width_m=2.5,
                        obstacle=Obstacle(from_s_m=20.0, to_s_m=22.0, edge_m=1.3))
    guess = straight_braking_guess(scenario)
    assert guess.states[-1, 1] == 0.0  # the guess drives straight through the moose
    result = best_margin(scenario, guess, COARSE)
    gap_half = (scenario.road_half_width_m - 1.3) / 2
    assert result.converged, result.status
    assert 0.3 < result.margin_m <= gap_half + 1e-6
    # the phases meet the obstacle's span, and the run ends nearly stopped
    start, end, stop = result.phase_end_nodes
    assert result.states[start, 0] == pytest.approx(20.0, abs=1e-6)
    assert result.states[end, 0] == pytest.approx(22.0, abs=1e-6)
    assert math.hypot(result.states[stop, 3], result.states[stop, 4]) <= 1.0 + 1e-6
    # the inputs, flown open loop through the plant's 1 ms ticks, give the same run
    judged = replay_inputs(scenario, result)
    assert not judged["collision"] and not judged["off_road"]
    assert judged["min_obstacle_clearance_m"] == pytest.approx(result.margin_m, abs=0.03)
    # the flown run's own margin: the least of the moose's clearance and both edges'. With
    # 32 intervals the open loop drifts from the collocated path by a few cm (0.49 against
    # 0.53 m when written)
    assert judged["margin_m"] == pytest.approx(result.margin_m, abs=0.06)
    assert judged["margin_m"] <= judged["min_obstacle_clearance_m"]
    assert judged["margin_m"] <= scenario.road_half_width_m - judged["max_abs_e_m"] + 1e-12


@pytest.mark.slow
def test_no_trajectory_beats_the_friction_of_a_point_mass():
    # 100 km/h with the moose 8 m ahead, edge 1.8 m: even a point mass at the highest peak
    # friction of the tyres gets only 0.5 mu g t^2 sideways before the moose, so every
    # trajectory hits it by at least the rest of the edge
    scenario = Scenario(name="too close", initial_speed_kmh=100.0, road_half_width_m=2.5,
                        obstacle=Obstacle(from_s_m=8.0, to_s_m=10.0, edge_m=1.8))
    params = VehicleParams()
    mu_peak = max(max(t.mux, t.muy) for t in params.tyres)
    time_to_moose = 8.0 / scenario.initial_speed_mps  # an upper bound: the car slows down
    point_mass = 0.5 * mu_peak * params.gravity_mps2 * time_to_moose ** 2
    result = best_margin(scenario, straight_braking_guess(scenario), COARSE)
    assert result.margin_m <= point_mass - 1.8 + 0.01
    assert result.margin_m > -2.5  # it still swerves: the best is not straight braking
    judged = replay_inputs(scenario, result)
    assert judged["collision"]


@pytest.mark.slow
def test_reach_reports_a_run_robust_lost_that_the_car_could_pass(tmp_path):
    # a goals cell (70 km/h, the moose 14 m ahead at edge 1.4 m, left curve, half width 2.5):
    # robust hits the moose by 6 mm, where the car could have kept 0.19 m from everything.
    # The search starts from robust's run, then from paper's, and reports the better
    scenario_file = tmp_path / "cell.toml"
    scenario_file.write_text(
        'name = "cell"\ninitial_speed_kmh = 70.0\nroad_half_width_m = 2.5\n'
        '[[curvature]]\nfrom_s_m = 0.0\nkappa_per_m = 0.006\n'
        '[obstacle]\nfrom_s_m = 14.0\nto_s_m = 16.0\nedge_m = 1.4\n')
    answer = tmp_path / "reach.json"
    done = subprocess.run([sys.executable, "-m", "bus_tools.app.cli", "reach",
                           str(scenario_file), "--intervals", "32", "--json", str(answer)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    report = json.loads(answer.read_text())
    assert report["starts"].startswith("robust +")  # robust's run was searched from first
    assert report["guess"] in ("robust", "paper") and report["guess_safe"] is False
    assert report["car_could"] and report["replay_safe"]
    assert 0.1 < report["margin_m"] <= (2.5 - 1.4) / 2 + 1e-6
    assert "the car can keep" in done.stdout and \
        f"searched from {report['guess']}'s run (unsafe" in done.stdout
    robust = run_closed_loop(load_scenario(scenario_file), controller_settings("robust"),
                             keep_trace=False)
    assert robust.summary["collision"]  # the run robust lost


def test_reach_without_a_scenario_is_an_error(tmp_path):
    done = subprocess.run([sys.executable, "-m", "bus_tools.app.cli", "reach"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert "error: expected a scenario" in done.stderr
    done = subprocess.run([sys.executable, "-m", "bus_tools.app.cli", "reach", "--sweep",
                           str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert "expected a sweep's results" in done.stderr


@pytest.mark.slow
def test_reach_over_a_sweep_searches_each_unsafe_run_and_keeps_them_when_killed(tmp_path):
    import signal

    import pyarrow.parquet as pq
    # four goals cells for robust at 70 km/h with the moose 14 m ahead, half width 2.5 m: on
    # the left curve it hits the moose (unsafe: by 6 mm at edge 1.4 m, where the car could
    # pass, and by 0.37 m at edge 1.8 m), on the right curve it passes (safe: nothing to
    # search)
    spec = tmp_path / "four.toml"
    spec.write_text('name = "four"\nbase = "straight"\n[axes]\n'
                    'initial_speed_kmh = [70.0]\n"obstacle.from_s_m" = [14.0]\n'
                    '"obstacle.edge_m" = [1.4, 1.8]\ncurvature_per_m = [-0.006, 0.006]\n'
                    'road_half_width_m = [2.5]\n[run]\ncontroller = "robust"\n')
    out = tmp_path / "out"
    cli = [sys.executable, "-m", "bus_tools.app.cli"]
    done = subprocess.run([*cli, "sweep", str(spec), "--out", str(out), "--workers", "1", "-q"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rows = pq.read_table(out / "results.parquet").to_pylist()
    unsafe = sorted(r["run_index"] for r in rows if not r["safe"])
    assert len(unsafe) == 2 and len(rows) == 4
    # killed after its first run: that run is on disk, the counts say one of two
    proc = subprocess.Popen([*cli, "reach", "--sweep", str(out), "--workers", "1",
                             "--intervals", "32"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if line.strip().startswith("[1/2]"):
                break
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    searched = pq.read_table(out / "reach.parquet").to_pylist()
    assert len(searched) == 1 and searched[0]["run_index"] in unsafe
    assert searched[0]["error"] is None and searched[0]["guess_safe"] is False
    assert searched[0]["guess"] == "robust" and searched[0]["car_could"]
    counts = json.loads((out / "reach.json").read_text())
    assert (counts["runs"], counts["searched"], counts["car_could"]) == (2, 1, 1)
    # to the end (the first unsafe run only)
    done = subprocess.run([*cli, "reach", "--sweep", str(out), "--workers", "1",
                           "--intervals", "32", "--limit", "1"], capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    searched = pq.read_table(out / "reach.parquet").to_pylist()
    assert [r["run_index"] for r in searched] == unsafe[:1]
    counts = json.loads((out / "reach.json").read_text())
    assert counts["runs"] == counts["searched"] == 1
    assert counts["car_could"] == int(searched[0]["car_could"])
    assert (f"the car could be safe in {counts['car_could']}, none found in "
            f"{counts['none_found']}") in done.stdout
    # a controller the sweep did not run is named in the error
    done = subprocess.run([*cli, "reach", "--sweep", str(out), "--controller", "paper"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "expected one of the sweep's robust" in done.stderr


def test_reach_over_a_sweep_can_search_one_goals_cases_only(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from bus_tools.app.campaign.spec import grid_cases, parse_spec
    from bus_tools.app.reach import ReachError, unsafe_cases
    spec = parse_spec({"name": "goals", "base": "straight",
                       "axes": {"initial_speed_kmh": [60.0, 70.0, 80.0, 90.0]},
                       "run": {"controller": ["robust", "aeb"]}})
    # per speed: robust's verdict, its swerve margins (straight, on the curve), braking alone
    made = {60.0: (False, 3.0, 1.5, True), 70.0: (False, 2.5, 2.5, False),
            80.0: (False, 1.0, 1.0, False), 90.0: (True, 3.0, 3.0, False)}
    rows = []
    for case in grid_cases(spec):
        speed = case.values["initial_speed_kmh"]
        unsafe_robust, margin, on_curve, braking = made[speed]
        rows.append({"initial_speed_kmh": speed, "controller": case.controller,
                     "run_index": case.index, "run_key": case.run_key,
                     "search_cell": -1, "search_step": -1, "error": None,
                     "safe": case.controller == "aeb" or unsafe_robust,
                     "swerve_margin": margin, "swerve_margin_on_curve": on_curve,
                     "braking_suffices": braking})
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "results.parquet")
    (tmp_path / "summary.json").write_text(json.dumps({"spec": spec.source}))

    def speeds(goal):
        return [case.values["initial_speed_kmh"]
                for case in unsafe_cases(tmp_path, "robust", goal)]
    assert speeds(None) == [60.0, 70.0, 80.0]
    assert speeds("twice_the_room") == [60.0, 70.0]
    assert speeds("twice_the_room_on_curve") == [70.0]
    assert speeds("braking_suffices") == [60.0]
    assert speeds(None) and not unsafe_cases(tmp_path, "aeb", None)
    with pytest.raises(ReachError, match="goal 'twice': expected one of twice_the_room"):
        unsafe_cases(tmp_path, "robust", "twice")
    done = subprocess.run([sys.executable, "-m", "bus_tools.app.cli", "reach", "straight",
                           "--goal", "braking_suffices"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1
    assert "error: --goal braking_suffices: expected --sweep DIR with it" in done.stderr


class _FakeSearch:
    """What ``best_margin`` returns, as far as ``reach_from`` reads it."""

    def __init__(self, margin_m: float, converged: bool):
        self.margin_m, self.converged = margin_m, converged
        self.status = "Solve_Succeeded" if converged else "Maximum_Iterations_Exceeded"
        self.iterations = 40 if converged else 1000
        self.speed_at_obstacle_kmh = 81.0


@pytest.mark.parametrize("search_margin, converged, flown, could", [
    # an iterate at IPOPT's limit, its margin variable far off, whose inputs flown through
    # the plant pass with 8 cm: the car could (traced on a goals cell, 100 km/h, 0.7 m gap)
    (-3.145, False, {"collision": False, "off_road": False, "margin_m": 0.08}, True),
    # a converged search whose replay keeps less than the claimed 1 cm: not claimed
    (0.02, True, {"collision": False, "off_road": False, "margin_m": 0.004}, False),
    # a converged search with room whose replay hits the moose: not claimed
    (0.20, True, {"collision": True, "off_road": False, "margin_m": -0.03}, False),
    # the replay off the road: not claimed
    (0.20, True, {"collision": False, "off_road": True, "margin_m": -0.01}, False),
    (0.15, True, {"collision": False, "off_road": False, "margin_m": 0.15}, True),
])
def test_the_car_could_when_the_flown_inputs_are_safe(monkeypatch, search_margin, converged,
                                                       flown, could):
    import plant.reachability as search_module
    from bus_tools.app.reach import reach_from
    judged = {"min_obstacle_clearance_m": flown["margin_m"], "max_past_edge_m": 0.0, **flown}
    monkeypatch.setattr(search_module, "straight_braking_guess", lambda scenario, model: None)
    monkeypatch.setattr(search_module, "best_margin",
                        lambda scenario, start, settings, model: _FakeSearch(search_margin,
                                                                             converged))
    monkeypatch.setattr(search_module, "replay_inputs", lambda scenario, result, model: judged)
    report = reach_from(Scenario(name="cell"), "braking")
    assert report.car_could is could
    assert report.margin_m == search_margin and report.replay_margin_m == flown["margin_m"]
    assert report.replay_safe is not (flown["collision"] or flown["off_road"])


def test_reach_tries_the_starts_in_turn_and_keeps_the_best(monkeypatch):
    from dataclasses import replace as copy_with

    import bus_tools.app.reach as reach_module
    base = reach_module.ReachReport(
        scenario="s", guess="", guess_safe=False, guess_clearance_m=-0.1, margin_m=0.0,
        car_could=False, converged=True, status="Solve_Succeeded", iterations=10,
        search_s=1.0, v_at_obstacle_kmh=50.0, replay_safe=False, replay_clearance_m=0.0,
        replay_past_edge_m=0.0, replay_margin_m=0.0)
    margins = {"robust": (-0.3, False), "paper": (-0.1, False), "braking": (0.2, True),
               "aeb": (0.5, True)}
    calls = []

    def fake_reach_from(scenario, guess, settings_, settings, model):
        calls.append(guess)
        margin, could = margins[guess]
        return copy_with(base, guess=guess, margin_m=margin, car_could=could,
                         replay_safe=could, starts=f"{guess} {margin:+.3f}")

    monkeypatch.setattr(reach_module, "reach_from", fake_reach_from)
    # none confirmed until braking: every start tried, the confirmed one reported
    report = reach_module.reach(None, guesses=("robust", "paper", "braking", "aeb"))
    assert calls == ["robust", "paper", "braking"]  # stops at the first confirmed one
    assert report.guess == "braking" and report.car_could
    assert report.search_s == 3.0
    assert report.starts == "robust -0.300; paper -0.100; braking +0.200"
    # none confirmed at all: the largest margin; a start named twice is searched once
    calls.clear()
    report = reach_module.reach(None, guesses=("robust", "paper", "robust"))
    assert calls == ["robust", "paper"] and report.guess == "paper"
    assert report.margin_m == -0.1 and not report.car_could
    with pytest.raises(reach_module.ReachError, match="at least one start"):
        reach_module.reach(None, guesses=())


def test_the_answer_says_which_of_the_three_it_is():
    from dataclasses import replace as copy_with

    from bus_tools.app.commands.reach import _describe
    from bus_tools.app.reach import ReachReport
    report = ReachReport(
        scenario="cell", guess="robust", guess_safe=False, guess_clearance_m=-0.11,
        margin_m=0.35, car_could=True, converged=True, status="Solve_Succeeded",
        iterations=133, search_s=38.0, v_at_obstacle_kmh=30.9, replay_safe=True,
        replay_clearance_m=0.355, replay_past_edge_m=0.0, replay_margin_m=0.34,
        starts="robust +0.350")
    lines = _describe(report)
    # the margin said is the flown run's, not the search's own (0.35)
    assert lines[0] == "reach cell: the car can keep 0.34 m from the moose and the road's edges"
    assert "robust's run (unsafe, clearance -0.11 m)" in lines[1]
    assert ("its inputs flown through the plant: safe, margin 0.34 m, clearance 0.35 m"
            in lines[2])
    unconverged = copy_with(report, margin_m=-3.145, converged=False, replay_margin_m=0.08,
                            status="Maximum_Iterations_Exceeded")
    assert _describe(unconverged)[0] == ("reach cell: the car can keep 0.08 m from the moose "
                                         "and the road's edges")
    unconfirmed = copy_with(report, car_could=False, replay_safe=False, margin_m=0.02)
    assert "which its replay does not confirm" in _describe(unconfirmed)[0]
    none = copy_with(report, car_could=False, replay_safe=False, margin_m=-0.184,
                     guess="braking", guess_safe=None, guess_clearance_m=None)
    assert _describe(none)[0] == ("reach cell: no safe trajectory found: the best one fails "
                                  "by 0.18 m")
    assert "searched from straight braking" in _describe(none)[1]


def test_reach_words_every_goal_the_sweep_counts():
    # `moose-hil reach --goal` takes the names of campaign.results.GOALS; its summary line
    # words each one (bus_tools/app/commands/reach.py), so a new goal must get words too
    from bus_tools.app.campaign.results import GOALS
    from bus_tools.app.commands.reach import _GOAL_WORDS
    assert set(_GOAL_WORDS) == set(GOALS)
    assert all(words.startswith(("with ", "where ")) for words in _GOAL_WORDS.values())
