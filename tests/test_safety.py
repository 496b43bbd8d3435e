"""The safety net around the paper's controller: a plan is used only while the car is on it,
the fallback brakes and holds the road without one, and the judge counts the time and distance
off the road. Pure functions first, then closed-loop runs of the cases that ran away."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_tools.app.closed_loop import run_closed_loop
from ecu.controller import Controller, ControllerSettings
from ecu.planner import MotionPlanner, Plan, PlannerParams, SolverSettings, braking_plan
from ecu.safety import (FallbackParams, PlanMonitorParams, fallback_reference, fallback_target,
                        plan_departure, reference_blocked, velocity_angle)
from plant.judge import Judge
from plant.scenario import (BUILTIN_SCENARIOS, CurvatureSegment, Obstacle, Scenario,
                            scenario_from_dict)

P = PlannerParams()
MONITOR = PlanMonitorParams()
FALLBACK = FallbackParams()
MU_G = P.mu_hat * P.gravity_mps2


def straight_plan(v0: float = 20.0, e0: float = 0.0, start_s: float = 10.0) -> Plan:
    """A solved-looking plan: straight along e = e0, braking at mu_hat g, inside +-2.5 m."""
    n = P.n_intervals
    s = start_s + P.ds_m * np.arange(n + 1)
    w = np.maximum(v0**2 - 2 * MU_G * (s - start_s), P.w_min_m2ps2)
    return Plan(plan_id=3, start_s_m=start_s, s_nodes=s, e=np.full(n + 1, e0),
                sigma=np.zeros(n + 1), w=w, av=np.full(n, -MU_G), a_perp=np.zeros(n),
                mu=P.mu_hat, objective=0.0, status="Solve_Succeeded", success=True,
                iterations=10, solve_s=0.01, emin=np.full(n + 1, -2.5),
                emax=np.full(n + 1, 2.5), kappa=np.zeros(n + 1))


def case(speed_kmh, obstacle_from_m, edge_m, kappa, half_width_m, moose_speed_mps=0.0
         ) -> Scenario:
    """A cell of the grid144 or goals sweep: constant curvature, an obstacle 2 m long."""
    return Scenario(f"v{speed_kmh:g}-d{obstacle_from_m:g}-e{edge_m:g}-k{kappa:g}-w{half_width_m:g}",
                    initial_speed_kmh=speed_kmh, road_half_width_m=half_width_m,
                    curvature=(CurvatureSegment(0.0, kappa),),
                    obstacle=Obstacle(obstacle_from_m, obstacle_from_m + 2.0, edge_m,
                                      moose_speed_mps))


# -- the monitor ---------------------------------------------------------------------------------
def test_a_plan_clear_of_the_obstacle_as_known_now_is_not_blocked():
    plan = straight_plan(e0=2.0)  # at e = 2 m, from s = 10 m
    emin, emax = np.full(len(plan.s_nodes), -2.5), np.full(len(plan.s_nodes), 2.5)
    in_span = (plan.s_nodes >= 20.0) & (plan.s_nodes <= 22.0)
    assert not reference_blocked(plan, np.where(in_span, 1.6, emin), emax, 12.0, 2.0, 0.05)
    # the edge has moved to 2.3 m since the plan was made: the plan now runs into it
    assert reference_blocked(plan, np.where(in_span, 2.3, emin), emax, 12.0, 2.0, 0.05)
    # behind the car the obstacle blocks nothing
    assert not reference_blocked(plan, np.where(in_span, 2.3, emin), emax, 23.0, 2.0, 0.05)


def test_from_the_car_a_plan_is_blocked_where_the_car_would_pass_at_its_distance_from_it():
    plan = straight_plan(e0=1.62)  # at e = 1.62 m, 2 cm clear of an edge at 1.6 m
    emin, emax = np.full(len(plan.s_nodes), -2.5), np.full(len(plan.s_nodes), 2.5)
    in_span = (plan.s_nodes >= 20.0) & (plan.s_nodes <= 22.0)
    edge = np.where(in_span, 1.6, emin)
    # the car 3 cm below the plan: as planned it clears, from the car it does not
    assert not reference_blocked(plan, edge, emax, 12.0, 1.59, 0.0)
    assert reference_blocked(plan, edge, emax, 12.0, 1.59, 0.0, from_car=True)
    # 1 cm below it still clears; 3 cm above it, the far edge is still 0.85 m away
    assert not reference_blocked(plan, edge, emax, 12.0, 1.61, 0.0, from_car=True)
    assert not reference_blocked(plan, edge, emax, 12.0, 1.65, 0.0, from_car=True)
    # plan 0 runs at the car's e anyway
    braking = braking_plan(10.0, 20.0, P)
    emin0 = np.full(len(braking.s_nodes), -2.5)
    edge0 = np.where((braking.s_nodes >= 20.0) & (braking.s_nodes <= 22.0), 1.6, emin0)
    emax0 = np.full(len(braking.s_nodes), 2.5)
    for from_car in (False, True):
        assert not reference_blocked(braking, edge0, emax0, 10.0, 1.7, 0.0, from_car)


def test_straight_braking_is_blocked_only_if_it_reaches_the_obstacle_in_the_car_s_lane():
    braking = braking_plan(10.0, 20.0, P)  # 20 m/s: stops after 19 m, at s = 29 m
    assert braking.plan_id == 0
    emin, emax = np.full(len(braking.s_nodes), -2.5), np.full(len(braking.s_nodes), 2.5)
    def edge_from(from_s):
        in_span = (braking.s_nodes >= from_s) & (braking.s_nodes <= from_s + 2.0)
        return np.where(in_span, 1.6, emin)
    # plan 0 runs along the path at the car's e, not at its own e = 0
    assert reference_blocked(braking, edge_from(20.0), emax, 10.0, 0.0, 0.05)
    assert not reference_blocked(braking, edge_from(20.0), emax, 10.0, 1.7, 0.05)
    assert not reference_blocked(braking, edge_from(32.0), emax, 10.0, 0.0, 0.05)  # stopped



def test_a_car_on_its_plan_is_on_it():
    plan = straight_plan()
    s = 12.0
    v = math.sqrt(plan.state_at(s)[2])
    elapsed = plan.elapsed_s_at(s)
    assert plan_departure(MONITOR, plan, s, 0.2, 0.05, v + 1.0, elapsed) is None


@pytest.mark.parametrize("deviation, words", [
    (dict(e=0.6), "the plan's 0.00 m"),
    (dict(sigma=0.7), "sigma 40 deg"),
    (dict(speed=+6.5), "speed"),
    (dict(sigma=1.5), "outside the planner's bounds"),
])
def test_the_monitor_names_how_the_car_left_its_plan(deviation, words):
    plan = straight_plan()
    s = 12.0
    v = math.sqrt(plan.state_at(s)[2])
    state = dict(e=0.0, sigma=0.0, speed=v)
    for key, value in deviation.items():
        state[key] = state[key] + value
    reason = plan_departure(MONITOR, plan, s, state["e"], state["sigma"], state["speed"],
                            plan.elapsed_s_at(s))
    assert reason is not None and words in reason


def test_a_car_outside_the_drivable_area_has_left_a_plan_inside_it():
    plan = straight_plan(e0=2.3)  # the plan 0.2 m inside the left edge
    s = 12.0
    v = math.sqrt(plan.state_at(s)[2])
    assert plan_departure(MONITOR, plan, s, 2.52, 0.0, v, plan.elapsed_s_at(s)) is None
    reason = plan_departure(MONITOR, plan, s, 2.6, 0.0, v, plan.elapsed_s_at(s))
    assert reason is not None and "outside the drivable area" in reason


def test_a_car_that_stops_advancing_in_s_falls_behind_the_schedule_and_leaves_the_plan():
    """Turned across the road, s barely grows: the elapsed time outgrows the plan's (7)."""
    plan = straight_plan()
    s = 11.0
    v = math.sqrt(plan.state_at(s)[2])
    planned = plan.elapsed_s_at(s)
    assert planned == pytest.approx(1.0 / 19.7, rel=0.05)  # 1 m at about 20 m/s
    assert plan_departure(MONITOR, plan, s, 0.0, 0.0, v, planned + 0.2) is None
    reason = plan_departure(MONITOR, plan, s, 0.0, 0.0, v, planned + 0.3)
    assert reason is not None and "behind the plan's schedule" in reason


# -- the fallback's reference ----------------------------------------------------------------------
def test_on_the_road_and_along_it_the_fallback_brakes_straight_at_the_friction_limit():
    av, a_perp, sigma = fallback_reference(FALLBACK, P, 0.3, 0.0, 20.0, 0.0, -2.5, 2.5)
    assert av == pytest.approx(-MU_G) and a_perp == pytest.approx(0.0, abs=1e-12)
    assert sigma == 0.0


def test_on_a_curve_the_fallback_follows_the_road():
    kappa, v = -0.01, 20.0  # a right turn
    av, a_perp, _ = fallback_reference(FALLBACK, P, 0.0, 0.0, v, kappa, -2.5, 2.5)
    assert a_perp == pytest.approx(kappa * v**2)  # the centripetal acceleration of the road
    assert av == pytest.approx(-math.sqrt(MU_G**2 - (P.k * a_perp) ** 2))


def test_heading_off_the_road_the_fallback_turns_back_and_still_brakes():
    # 0.5 m past the left edge, the velocity 0.3 rad further to the left
    av, a_perp, sigma = fallback_reference(FALLBACK, P, 3.0, 0.3, 15.0, 0.0, -2.5, 2.5, True)
    assert a_perp < 0 and sigma == 0.3
    theta = math.atan2(P.k**2 * a_perp, av)
    assert -math.pi < theta < -math.pi / 2  # braking and turning right
    # outside the road: the recovery share's floor (the ellipse's 0.6 on the road)
    assert av <= -FALLBACK.recovery_braking_share * MU_G + 1e-12
    assert av**2 + (P.k * a_perp) ** 2 == pytest.approx(MU_G**2)  # on the friction ellipse
    assert fallback_target(FALLBACK, 3.0, -2.5, 2.5) == 2.0


def test_off_the_road_the_fallback_turns_back_with_more_of_the_ellipse():
    # 0.5 m past the left edge at 22 m/s, the velocity 0.2 rad further out: the braking floor
    # drops from 0.6 of the ellipse to the recovery share; on the road the two are the same
    recovering = FallbackParams(recovery_braking_share=0.15)
    fixed = FallbackParams(recovery_braking_share=None)
    av, a_perp, _ = fallback_reference(recovering, P, 3.0, 0.2, 22.0, 0.0, -2.5, 2.5, True)
    av_fixed, a_perp_fixed, _ = fallback_reference(fixed, P, 3.0, 0.2, 22.0, 0.0, -2.5, 2.5,
                                                   True)
    assert av == pytest.approx(-0.15 * MU_G) and av_fixed == pytest.approx(-0.6 * MU_G)
    assert P.k * a_perp == pytest.approx(-math.sqrt(1 - 0.15**2) * MU_G)
    assert a_perp < a_perp_fixed < 0
    assert av**2 + (P.k * a_perp) ** 2 == pytest.approx(MU_G**2)  # on the friction ellipse
    assert fallback_reference(recovering, P, 3.0, 0.2, 22.0, 0.0, -2.5, 2.5, False) == \
        (av_fixed, a_perp_fixed, 0.2)


# -- the judge -----------------------------------------------------------------------------------
def test_the_judge_counts_the_time_and_distance_off_the_road():
    judge = Judge(BUILTIN_SCENARIOS["straight"])
    speed = 10.0
    for k in range(101):  # 1 s at 10 m/s; past the left edge (2.5 m) from 0.4 s to 0.7 s
        t = 0.01 * k
        e = 2.5 + 0.5 * math.sin(math.pi * (t - 0.4) / 0.3) if 0.4 < t < 0.7 else 2.0
        judge.observe(t, 30.0 + speed * t, e, speed, 0.0)
    result = judge.result()
    assert result["off_road"]
    assert result["off_road_time_s"] == pytest.approx(0.28, abs=0.011)
    assert result["off_road_distance_m"] == pytest.approx(2.8, abs=0.11)
    assert result["max_past_edge_m"] == pytest.approx(0.5, abs=0.01)
    on_road = Judge(BUILTIN_SCENARIOS["straight"])
    on_road.observe(0.0, 0.0, 0.0, 10.0, 0.0)
    on_road.observe(0.1, 1.0, 2.4, 10.0, 0.0)
    assert on_road.result()["off_road_distance_m"] == 0.0
    assert on_road.result()["max_past_edge_m"] == 0.0


# -- closed loop ---------------------------------------------------------------------------------
class FailingPlanner(MotionPlanner):
    """Every solve fails, as a diverged IPOPT would."""

    def solve(self, *args, **kwargs):
        plan = super().solve(*args, **kwargs)
        plan.success, plan.status, plan.max_violation = False, "Restoration_Failed", 1.0
        return plan


@pytest.mark.slow
def test_without_any_plan_the_fallback_holds_a_right_curve_and_stops():
    """Every plan fails on the paper's right turn. The paper's schedule brakes along the path
    from detection on and leaves the road by metres; the fallback takes over once no plan has
    come where a late first plan would still be taken (4 m), steers with the curve, never
    leaves the road and stops."""
    scenario = BUILTIN_SCENARIOS["right"]
    paper = run_closed_loop(scenario, controller=Controller(
        ControllerSettings(safety_net=False), planner=FailingPlanner())).summary
    assert paper["max_past_edge_m"] > 5.0 and paper["off_road_distance_m"] > 5.0
    controller = Controller(planner=FailingPlanner())
    result = run_closed_loop(scenario, controller=controller)
    summary = result.summary
    first = controller.safety_events[0]
    assert first.kind == "past_last_plan" and first.s_m == pytest.approx(4.0, abs=0.05)
    assert summary["safety"]["fallback_engaged"]
    assert not summary["off_road"] and summary["max_past_edge_m"] == 0.0
    assert summary["max_abs_e_m"] < scenario.road_half_width_m
    assert summary["off_road_distance_m"] == 0.0 and summary["off_road_time_s"] == 0.0
    assert summary["end_reason"].startswith("nearly stopped")
    c = result.trace.columns()
    on_curve = (c["s"] > 12.0) & (np.hypot(c["vx"], c["vy"]) > 8.0)
    assert on_curve.any() and np.all(c["plan_id"][on_curve] == -1)
    assert np.mean(c["a_perp_ref"][on_curve]) < -0.5  # toward the right turn's centre
    assert np.all(c["av_ref"][on_curve] <= -FALLBACK.min_braking_share * MU_G + 1e-9)


@pytest.mark.slow
def test_heading_out_of_the_road_the_fallback_turns_back_within_2_m_where_paper_ran_away():
    """100 km/h, the moose 22 m ahead leaving 0.7 m of a 2.5 m half width (a goals-grid cell,
    examples/sweeps/goals.toml, one of paper's two runaways): past the moose the car slides
    out of its plan and the drivable area. With the braking floor at 0.6 of the ellipse the
    fallback leaves only 0.8 of it to turn back, and the car ends 2.4 m past the edge; with the
    recovery share it turns back with more and stays within 2 m. The two runs are the same
    until the fallback engages."""
    cell = scenario_from_dict({"name": "cell", "initial_speed_kmh": 100.0,
                               "road_half_width_m": 2.5, "end_s_m": 50.0, "stop_speed_mps": 1.0,
                               "obstacle": {"from_s_m": 22.0, "to_s_m": 24.0, "edge_m": 1.8}})
    recovering = run_closed_loop(cell)
    fixed = run_closed_loop(cell, ControllerSettings(
        fallback=FallbackParams(recovery_braking_share=None)))
    first = recovering.summary["safety"]["fallback_first"]
    assert first == fixed.summary["safety"]["fallback_first"] and first["kind"] == "plan_left"
    assert fixed.summary["max_past_edge_m"] > 2.2
    assert recovering.summary["max_past_edge_m"] < 2.0
    assert not recovering.summary["collision"] and not fixed.summary["collision"]
    columns, other = recovering.trace.columns(), fixed.trace.columns()
    engaged = int(np.searchsorted(columns["time_s"], first["time_s"]))
    assert np.array_equal(columns["e"][:engaged], other["e"][:engaged])
    # the braking floor: 0.6 of the ellipse without the recovery share, 0.15 with it, but only
    # while the car is past the (left) edge and moving further out; heading back, 0.6 again
    assert np.max(other["av_ref"][engaged:]) <= -FALLBACK.min_braking_share * MU_G + 1e-9
    assert np.max(columns["av_ref"][engaged:]) == pytest.approx(
        -FALLBACK.recovery_braking_share * MU_G)
    sigma = np.array([velocity_angle(*sample) for sample in
                      zip(columns["dpsi"], columns["vx"], columns["vy"])])
    after = np.arange(len(sigma)) >= engaged
    moving_out = after & (columns["e"] > cell.road_half_width_m) & (sigma > 0.0)
    back = after & (columns["plan_id"] == -1) & ~moving_out
    assert moving_out.any() and back.any()
    assert np.all(columns["av_ref"][back] <= -FALLBACK.min_braking_share * MU_G + 1e-9)


@pytest.mark.slow
def test_80kmh_the_car_that_left_its_plan_brakes_and_returns_instead_of_running_away():
    """80 km/h, half width 3 m, the moose at 16-18 m blocking e < 1.6 m (the grid's runaway:
    followed a plan that needs mu 2.4 at 22 m, drove 186 m off the road on its tick limit).
    With every solved plan taken (``friction_excess`` off), the plan is dropped when the car
    leaves the road, the fallback brakes at the friction limit and turns back, and the run
    ends stopped, less than 2 m past the edge. By default the plans that need more than mu_hat
    are refused and the car keeps the road."""
    cell = case(80.0, 16.0, 1.6, 0.0, 3.0)
    result = run_closed_loop(cell, ControllerSettings(friction_excess=None))
    summary = result.summary
    events = result.controller.safety_events
    assert any(ev.kind == "plan_left" and "outside the drivable area" in ev.reason
               for ev in events)
    assert summary["end_reason"].startswith("nearly stopped")
    assert summary["sim_time_s"] < 8.0
    assert 0.0 < summary["max_past_edge_m"] < 2.0
    assert summary["off_road_distance_m"] < 25.0
    default = run_closed_loop(cell, keep_trace=False).summary
    assert default["safety"]["plans_refused"] > 0
    assert not default["off_road"] and default["end_reason"].startswith("nearly stopped")


@pytest.mark.slow
def test_70kmh_the_first_plans_converge_and_the_car_stops_short_of_the_moose():
    """70 km/h, the moose 20 m ahead: the first two plans used to end at IPOPT's iteration
    limit (the friction slack's gradient, see test_planner) and the car hit the moose at
    13 km/h. Solved for dmu = mu - mu_hat they converge; the plans brake to a stop before
    the obstacle, and so does the car."""
    scenario = case(70.0, 20.0, 1.3, 0.0, 2.5)
    stalled = run_closed_loop(scenario, ControllerSettings(
        solver=SolverSettings(friction_offset=False)))
    assert [r.status for r in stalled.controller.records[:2]] == \
        ["Maximum_Iterations_Exceeded"] * 2
    result = run_closed_loop(scenario)
    records = result.controller.records
    assert all(r.status == "Solve_Succeeded" for r in records[:6])
    summary = result.summary
    assert not summary["collision"] and not summary["reached_obstacle"]
    assert summary["end_reason"].startswith("nearly stopped")
    assert result.trace.columns()["s"][-1] < 20.0


@pytest.mark.parametrize("cell, past_edge_m, stops", [
    ((80.0, 16.0, 1.6, 0.0, 3.0), 2.0, True),     # the grid's runaway: 186 m off the road
    ((70.0, 16.0, 1.6, 0.005, 2.5), 2.0, True),   # the grid's curve: left the road by 5 m
    ((80.0, 24.0, 1.3, -0.005, 3.0), 0.0, True),  # the hand-over's braking along the path: 3.7 m
    ((90.0, 16.0, 1.6, -0.005, 3.0), 2.0, False),  # hits the moose: was 21 m off, then 3.9 m
])
@pytest.mark.slow
def test_no_run_ends_on_its_tick_limit_or_far_off_the_road(cell, past_edge_m, stops):
    """The grid's worst cells end stopped or at their end distance (50 m), never on the tick
    limit, less than 2 m past the edge. The last hits the moose (no controller avoids that
    one; before the friction refusal it ended 3.9 m past): sliding off the road after it, the
    fallback turns back with the recovery share and reaches 50 m at 18 km/h, 1.34 m past the
    edge, where braking at 0.6 of the ellipse stopped the car 1.76 m past."""
    summary = run_closed_loop(case(*cell), max_ticks=20_000).summary
    assert summary["end_reason"].startswith(("nearly stopped",) if stops else
                                            ("nearly stopped", "end_s"))
    assert summary["max_past_edge_m"] <= past_edge_m


@pytest.mark.slow
def test_the_paper_refuses_plans_that_need_far_more_friction_and_keeps_near_the_road():
    """110 km/h, the moose 18 m ahead blocking e < 1.8 m, a right curve, half width 3.5 m (a
    cell of examples/sweeps/goals.toml, no controller passes it): plain IPOPT solves plans
    that need mu 1.4-6.1, and a car that follows them ends 7.6 m past the edge. Refused
    (``friction_excess``, the default), the car keeps the plans it can fly and the fallback,
    and stays near the road."""
    cell = case(110.0, 18.0, 1.8, -0.006, 3.5)
    mu_limit = P.mu_hat * (1.0 + ControllerSettings().friction_excess)
    refusing = run_closed_loop(cell, keep_trace=False)
    flying = run_closed_loop(cell, ControllerSettings(friction_excess=None), keep_trace=False)
    assert any(plan.mu > mu_limit for plan in flying.controller.plans)
    assert flying.summary["max_past_edge_m"] > 2.0
    refused = [ev for ev in refusing.controller.safety_events if ev.kind == "friction_refused"]
    assert refused and refusing.summary["safety"]["plans_refused"] >= len(refused)
    assert all(plan.mu <= mu_limit for plan in refusing.controller.plans)
    assert refusing.summary["max_past_edge_m"] < 1.0


@pytest.mark.slow
def test_a_plan_that_needs_more_friction_is_taken_where_the_braking_in_use_hits_the_moose():
    """90 km/h, a moose 18 m ahead walking off the road, a left curve: the first plan needs mu
    1.13 (more than mu_hat, less than the car's 1.19). Refused, the straight braking of
    detection would stay in use and hit the moose, and every later plan would need more:
    taken, the car passes the moose and the later plans need mu_hat."""
    result = run_closed_loop(case(90.0, 18.0, 1.0, 0.006, 2.5, moose_speed_mps=1.0),
                             keep_trace=False)
    mu_limit = P.mu_hat * (1.0 + ControllerSettings().friction_excess)
    first = result.controller.first_plan
    assert first.plan_id == 1 and first.mu > mu_limit
    assert not any(ev.kind == "friction_refused" and ev.plan_id == 1
                   for ev in result.controller.safety_events)
    assert not result.summary["collision"] and not result.summary["off_road"]
