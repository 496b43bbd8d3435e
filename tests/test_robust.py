"""The ``robust`` controller variant (ControllerSettings.kind, docs/campaign.md) against the
paper's default."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bus_tools.app.closed_loop import run_closed_loop
from ecu.follower import FollowerParams
from ecu.planner import PlannerParams
from ecu.variants import controller_settings
from plant.scenario import BUILTIN_SCENARIOS, scenario_from_dict

pytestmark = pytest.mark.slow


def _before_changes_6_to_10(settings):
    """``settings`` with the paper's plan every 2 m, its step S (24), its heading bound (12g)
    alone, its ellipse ratio k and its follower without the path feedback: ``robust`` as it
    was before changes 6 to 10 (docs/controller.md, the controller variants)."""
    return replace(settings, path_feedback_radps=0.0,
                   planner=replace(settings.planner,
                                   replan_distance_m=PlannerParams().replan_distance_m,
                                   heading_limit_rad=None, k=PlannerParams().k),
                   follower=replace(settings.follower, step_s=FollowerParams().step_s,
                                    k_ellipse=FollowerParams().k_ellipse))


def _cell(speed_kmh, obstacle_from_s_m, edge_m, half_width_m, kappa_per_m=None, **extra):
    """A cell of the sweeps' grids as the tests below run it: a standing moose 2 m long, the
    run to s = 50 m, a constant curvature from s = 0 (None: the straight road)."""
    cell = {"name": "cell", "initial_speed_kmh": speed_kmh, "road_half_width_m": half_width_m,
            "end_s_m": 50.0, **extra,
            "obstacle": {"from_s_m": obstacle_from_s_m, "to_s_m": obstacle_from_s_m + 2.0,
                         "edge_m": edge_m}}
    if kappa_per_m is not None:
        cell["curvature"] = [{"from_s_m": 0.0, "kappa_per_m": kappa_per_m}]
    return scenario_from_dict(cell)


def test_where_braking_alone_stops_short_robust_only_brakes():
    scenario = replace(BUILTIN_SCENARIOS["straight"], initial_speed_kmh=50.0)
    result = run_closed_loop(scenario, controller_settings("robust"))
    columns = result.trace.columns()
    assert result.summary["plans"]["count"] == 0  # nothing planned: no swerve
    assert not result.summary["reached_obstacle"] and not result.summary["collision"]
    assert np.max(np.abs(columns["e"])) < 0.05  # it keeps its lane while it brakes
    assert np.all(columns["T_1"][5:] < -500.0)


def test_elsewhere_robust_plans_from_detection_and_the_paper_after_2_m():
    scenario = BUILTIN_SCENARIOS["straight"]
    paper = run_closed_loop(scenario, controller_settings("paper"))
    robust = run_closed_loop(scenario, controller_settings("robust"))
    assert paper.controller.first_plan.start_s_m == pytest.approx(2.0, abs=0.05)
    assert robust.controller.first_plan.start_s_m == pytest.approx(0.0, abs=1e-9)
    assert not robust.summary["collision"] and not robust.summary["off_road"]
    assert robust.summary["min_obstacle_clearance_m"] > 0.1


def test_robust_passes_a_close_moose_the_paper_hits():
    close = scenario_from_dict({"name": "close", "initial_speed_kmh": 80.0,
                                "road_half_width_m": 3.0,
                                "obstacle": {"from_s_m": 16.0, "to_s_m": 18.0, "edge_m": 1.6}})
    paper = run_closed_loop(close, controller_settings("paper"))
    robust = run_closed_loop(close, controller_settings("robust"))
    assert paper.summary["collision"]
    assert not robust.summary["collision"] and not robust.summary["off_road"]
    assert robust.summary["min_obstacle_clearance_m"] > 0.0


def test_where_straight_braking_stops_short_robust_is_as_safe_as_aeb_on_a_curve():
    # 70 km/h, the moose 20 m ahead on a left curve: braking alone stops 0.3 m short of it
    curve = scenario_from_dict({"name": "curve", "initial_speed_kmh": 70.0,
                                "curvature": [{"from_s_m": 0.0, "kappa_per_m": 0.005}],
                                "obstacle": {"from_s_m": 20.0, "to_s_m": 22.0, "edge_m": 1.6}})
    aeb = run_closed_loop(curve, controller_settings("aeb"))
    robust = run_closed_loop(curve, controller_settings("robust"))
    assert not aeb.summary["collision"] and not aeb.summary["off_road"]
    assert not robust.summary["collision"] and not robust.summary["off_road"]
    assert not robust.summary["reached_obstacle"] and robust.summary["plans"]["count"] == 0


def test_the_friction_refusal_keeps_robust_near_the_road_where_it_ran_away():
    # 100 km/h, the moose 16 m ahead on a right curve (a cell of examples/sweeps/grid144.toml):
    # plain IPOPT solves plans that need far more friction than mu_hat, and a car that follows
    # them turns across the road
    cell = _cell(100.0, 16.0, 1.6, 3.0, kappa_per_m=-0.005)
    robust_settings = controller_settings("robust")
    assert robust_settings.friction_excess == 0.01  # on by default
    without_settings = replace(robust_settings, friction_excess=None)
    mu_limit = robust_settings.planner.mu_hat * 1.01
    paper = run_closed_loop(cell, replace(controller_settings("paper"), friction_excess=None))
    robust = run_closed_loop(cell, robust_settings)
    without = run_closed_loop(cell, without_settings)
    # the paper's planner and follower fly such plans, and so does robust without the refusal
    assert any(plan.mu > mu_limit for plan in paper.controller.plans)
    assert any(plan.mu > mu_limit for plan in without.controller.plans)
    assert paper.summary["max_past_edge_m"] > 2.0 and without.summary["max_past_edge_m"] > 2.0
    # with it, robust refuses them and stays within 2 m of the road. Judging its plans as
    # planned, it flies none but its first, from detection, which the refusal takes because
    # the straight braking it replaces would hit the moose (the reference in use is blocked;
    # with robust's k 1.6 that plan needs mu 1.11). Judged from the car (refusal_from_car),
    # it takes later ones the car lags too, but none beyond k max(muy)
    refused = [ev for ev in robust.controller.safety_events if ev.kind == "friction_refused"]
    assert refused and robust.summary["safety"]["plans_refused"] >= len(refused)
    as_planned = run_closed_loop(cell, replace(robust_settings, refusal_from_car=False),
                                 keep_trace=False)
    assert [plan.plan_id for plan in as_planned.controller.plans
            if plan.mu > mu_limit] in ([], [1])
    peak = robust_settings.planner.k * max(robust_settings.follower.muy)
    assert max(plan.mu for plan in robust.controller.plans) <= peak
    for run in (robust, as_planned):
        assert run.summary["max_past_edge_m"] <= 2.0
        assert "stopped" in run.summary["end_reason"] or "end_s" in run.summary["end_reason"]


def test_the_predictive_obstacle_changes_nothing_for_a_standing_moose():
    # the edge moves by speed_mps times the time ahead: 0 for a standing moose, the same run
    settings = controller_settings("robust")
    standing = scenario_from_dict({"name": "standing", "initial_speed_kmh": 90.0,
                                   "obstacle": {"from_s_m": 18.0, "to_s_m": 20.0,
                                                "edge_m": 1.4}})
    observed = run_closed_loop(standing, settings)
    predicted = run_closed_loop(standing, replace(settings, predictive_obstacle=True))
    for name in ("s", "e", "vx", "delta", "T_1"):
        assert np.array_equal(observed.trace.column(name), predicted.trace.column(name)), name
    assert observed.summary["v_at_obstacle_kmh"] == predicted.summary["v_at_obstacle_kmh"]


def test_robust_stays_within_2_m_of_the_road_where_its_earlier_version_ran_away():
    # 100 km/h, the moose 18 m ahead leaving 1.1 m of a 2.5 m half width (a goals-grid cell,
    # examples/sweeps/goals.toml): no controller misses it, but the swerve's overshoot past
    # the far edge is robust's wider road margin (10a) and quicker reversal to hold
    cell = _cell(100.0, 18.0, 1.4, 2.5, stop_speed_mps=1.0)
    robust_settings = controller_settings("robust")
    first_five = _before_changes_6_to_10(robust_settings)
    earlier = replace(first_five, planner=replace(first_five.planner, road_margin_m=None),
                      follower=replace(first_five.follower, yaw_moment_limit_scale=1.0),
                      fallback=replace(first_five.fallback, recovery_braking_share=None))
    robust = run_closed_loop(cell, robust_settings, keep_trace=False)
    before = run_closed_loop(cell, earlier, keep_trace=False)
    assert before.summary["max_past_edge_m"] > 2.2
    assert robust.summary["max_past_edge_m"] < 1.8
    for result in (robust, before):
        assert "stopped" in result.summary["end_reason"] or "end_s" in result.summary["end_reason"]


def test_robust_holds_the_steering_from_the_hand_over_where_steering_on_crawls_off_the_road():
    # 70 km/h, the moose 18 m ahead leaving 1.1 m of a 2.5 m half width (a goals-grid cell,
    # examples/sweeps/goals.toml): past the moose, below 3 m/s, the follower's steering (36)
    # winds the wheels up and the car crawls off the road in its last metre; robust holds the
    # wheel from the hand-over to straight-line braking on and stops on the road. Measured with
    # plans every 2 m, the paper's step S, heading bound and k, as when the hold was chosen:
    # with robust's plans every 1 m this car stops on the road either way
    cell = _cell(70.0, 18.0, 1.4, 2.5, stop_speed_mps=1.0)
    robust_settings = _before_changes_6_to_10(controller_settings("robust"))
    steering = replace(robust_settings, handover_hold_steering=False)
    robust = run_closed_loop(cell, robust_settings)
    before = run_closed_loop(cell, steering)
    assert robust.controller.handed_over and before.controller.handed_over
    assert before.summary["off_road"] and before.summary["max_past_edge_m"] > 0.3
    assert not robust.summary["off_road"] and not robust.summary["collision"]
    # the same run up to the hand-over (plan 0, the straight-line braking, from then on)
    columns, earlier = robust.trace.columns(), before.trace.columns()
    planned = np.flatnonzero(columns["plan_id"] > 0)
    handover = planned[-1] + 1
    assert np.array_equal(columns["delta"][:handover], earlier["delta"][:handover])
    assert np.all(columns["plan_id"][handover:] == 0)
    assert np.all(columns["steer_rate"][handover + 1:] == 0.0)
    assert np.ptp(columns["delta"][handover + 1:]) < 1e-9
    assert np.ptp(earlier["delta"][handover + 1:]) > 0.1


def test_robust_replanning_every_metre_with_a_smaller_yaw_step_passes_where_it_hit_the_moose():
    # 90 km/h, the moose 14 m ahead at edge 1.0 m on a right curve, half width 2.5 m (a goals
    # cell, examples/sweeps/goals.toml): with plans every 2 m and the paper's step S, robust
    # hit the moose by 6 cm; every 1 m with S = 0.005 it passes (docs/controller.md, the
    # controller variants)
    cell = _cell(90.0, 14.0, 1.0, 2.5, kappa_per_m=-0.006)
    robust_settings = controller_settings("robust")
    earlier = _before_changes_6_to_10(robust_settings)
    robust = run_closed_loop(cell, robust_settings, keep_trace=False)
    before = run_closed_loop(cell, earlier, keep_trace=False)
    assert before.summary["collision"]
    assert not robust.summary["collision"] and not robust.summary["off_road"]
    starts = [plan.start_s_m for plan in robust.controller.plans]
    assert starts[0] == pytest.approx(0.0, abs=1e-9)  # from detection
    assert np.allclose(np.diff(starts), 1.0)  # then every metre
    assert np.allclose(np.diff([p.start_s_m for p in before.controller.plans]), 2.0)


def test_robust_bounds_its_plans_heading_where_a_late_swerve_left_the_road():
    # 60 km/h, the moose 14 m ahead at edge 1.0 m on a right curve, half width 2.5 m (a goals
    # cell, examples/sweeps/goals.toml): the paper's bound (12g) lets the plans brake first and
    # swerve late at up to 0.5 rad, and the car overshoots past the far edge; within 0.3 rad
    # the plans swerve sooner and the car stays on the road (docs/controller.md)
    cell = _cell(60.0, 14.0, 1.0, 2.5, kappa_per_m=-0.006)
    robust_settings = controller_settings("robust")
    limit = robust_settings.planner.heading_limit_rad
    unbounded_settings = replace(robust_settings, path_feedback_radps=0.0,  # before 8 and 10
                                 planner=replace(robust_settings.planner,
                                                 heading_limit_rad=None))
    robust = run_closed_loop(cell, robust_settings, keep_trace=False)
    unbounded = run_closed_loop(cell, unbounded_settings, keep_trace=False)
    assert unbounded.summary["off_road"] and not unbounded.summary["collision"]
    assert max(np.max(np.abs(plan.sigma)) for plan in unbounded.controller.plans) > limit + 0.1
    assert not robust.summary["off_road"] and not robust.summary["collision"]
    for plan in robust.controller.plans:
        assert np.max(np.abs(plan.sigma)) <= max(limit, abs(plan.sigma[0])) + 1e-6


def test_robust_plans_with_a_lateral_reserve_where_its_reversal_overshot_the_far_edge():
    # 100 km/h, the moose 22 m ahead at edge 1.8 m on a right curve, half width 2.5 m (a goals
    # cell, examples/sweeps/goals.toml): with the paper's k = 1.25 the plans ask the car for
    # 8.2 m/s^2 back from its swerve, which it reaches only 0.3 s late, and it ends past the
    # far edge; with k = 1.6 the plans keep a reserve of the tyres' lateral force, and the car
    # passes on the road (docs/controller.md, the controller variants)
    cell = _cell(100.0, 22.0, 1.8, 2.5, kappa_per_m=-0.006)
    robust_settings = controller_settings("robust")
    k, gravity = robust_settings.planner.k, robust_settings.planner.gravity_mps2
    paper_k = replace(robust_settings, path_feedback_radps=0.0,  # before changes 9 and 10
                      planner=replace(robust_settings.planner, k=PlannerParams().k),
                      follower=replace(robust_settings.follower,
                                       k_ellipse=FollowerParams().k_ellipse))
    robust = run_closed_loop(cell, robust_settings, keep_trace=False)
    before = run_closed_loop(cell, paper_k, keep_trace=False)
    assert before.summary["off_road"] and before.summary["max_past_edge_m"] > 0.1
    assert not robust.summary["off_road"] and not robust.summary["collision"]
    assert robust.summary["min_obstacle_clearance_m"] > 0.05  # 0.09 m (0.20 before change 10)
    # every plan within its ellipse (12d)-(12f) with robust's k: |a_perp| <= mu g / k
    for plan in robust.controller.plans:
        assert np.max(np.abs(plan.a_perp)) <= plan.mu * gravity / k + 1e-6
    assert max(np.max(np.abs(p.a_perp)) for p in before.controller.plans) > \
        robust_settings.planner.mu_hat * gravity / k + 1.0


def test_robust_feeds_back_its_distance_from_the_plan_where_the_car_fell_below_it_at_the_moose():
    # 80 km/h, the moose 22 m ahead at edge 1.8 m on a right curve, half width 2.5 m (a goals
    # cell, examples/sweeps/goals.toml: 0.7 m between the moose and the road's edge).
    # Following the plans' accelerations alone, the car falls up to 6 cm below each plan in
    # use before the moose, and the next plan starts lower: it hits the moose by 8 cm. With
    # the feedback of its distance from the plan's path it stays closer to the plans and
    # passes (docs/controller.md, the controller variants)
    cell = _cell(80.0, 22.0, 1.8, 2.5, kappa_per_m=-0.006)
    robust_settings = controller_settings("robust")
    planner = robust_settings.planner
    runs = {name: run_closed_loop(cell, settings)
            for name, settings in (("with", robust_settings),
                                   ("without", replace(robust_settings, path_feedback_radps=0.0)))}
    assert runs["without"].summary["collision"]
    assert not runs["with"].summary["collision"] and not runs["with"].summary["off_road"]

    def below_plans(run):  # the car's largest drop below its plan, from 6 m before the moose
        columns = run.trace.columns()
        plans = {plan.plan_id: plan for plan in run.controller.plans}
        return max(plans[int(plan_id)].state_at(s)[0] - e
                   for s, e, plan_id in zip(columns["s"], columns["e"], columns["plan_id"])
                   if 16.0 <= s <= 24.0 and int(plan_id) in plans)

    assert below_plans(runs["with"]) < below_plans(runs["without"]) - 0.01
    # the follower's a_perp stays within the plans' own bound (12f) at mu_hat
    columns = runs["with"].trace.columns()
    on_plan = columns["plan_id"] > 0
    limit = planner.mu_hat * planner.gravity_mps2 / planner.k
    assert np.max(np.abs(columns["a_perp_ref"][on_plan])) <= limit + 1e-9


def test_robust_judges_a_plan_it_lags_from_where_the_car_is_where_it_followed_it_into_moose():
    # 100 km/h, the moose 22 m ahead at edge 1.0 m on a left curve, half width 2.5 m (a goals
    # cell): the swerve goes to the inside of the curve, and the first plan already needs
    # mu 1.24 > mu_hat. The car lags it; every later plan, from where the car is, needs more
    # and is refused while the first one still clears the moose as planned: the car follows
    # it into the moose by 1 cm. Judged from where the car is, the first plan is blocked
    # once the car's distance below it would take it inside the edge, and the later plans
    # are taken (docs/controller.md, the controller variants)
    cell = _cell(100.0, 22.0, 1.0, 2.5, kappa_per_m=0.006)
    robust_settings = controller_settings("robust")
    mu_hat = robust_settings.planner.mu_hat
    runs = {name: run_closed_loop(cell, settings, keep_trace=False)
            for name, settings in (("from the car", robust_settings),
                                   ("as planned", replace(robust_settings,
                                                          refusal_from_car=False)))}
    assert runs["as planned"].summary["collision"]
    assert not runs["from the car"].summary["collision"]
    assert not runs["from the car"].summary["off_road"]

    def over_friction_plans_used(run):
        excess = run.controller.settings.friction_excess
        return [record.plan_id for record in run.controller.records
                if record.used and record.mu > mu_hat * (1.0 + excess)]

    assert over_friction_plans_used(runs["as planned"]) == [1]
    assert over_friction_plans_used(runs["from the car"])[:2] == [1, 2]


def test_judged_from_the_car_robust_takes_no_plan_beyond_the_tyres_lateral_peak(monkeypatch):
    # 100 km/h, the moose 16 m ahead at edge 1.6 m on a right curve, half width 2.5 m (a cell
    # of examples/sweeps/grid144.toml, beyond the car: it hits the moose either way). Judged
    # from the car, the plan in use is blocked, and the new plans ask for more lateral
    # acceleration than any tyre gives; taken, they turn the car 2.5 m past the far edge.
    # A plan is taken that way only within mu <= k max(muy), the tyres' lateral peak in the
    # plans' ellipse (12f) (docs/controller.md, the controller variants)
    from ecu.controller import Controller
    cell = _cell(100.0, 16.0, 1.6, 2.5, kappa_per_m=-0.005)
    robust_settings = controller_settings("robust")
    peak = robust_settings.planner.k * max(robust_settings.follower.muy)
    assert peak == pytest.approx(1.538, abs=1e-3)
    capped = run_closed_loop(cell, robust_settings, keep_trace=False).summary
    monkeypatch.setattr(Controller, "_tyre_lateral_peak_mu", lambda self: float("inf"))
    uncapped = run_closed_loop(cell, robust_settings, keep_trace=False).summary
    assert uncapped["max_past_edge_m"] > 2.0
    assert capped["max_past_edge_m"] < 2.0
    assert capped["end_reason"].startswith(("nearly stopped", "end_s"))


def test_robust_planned_by_fatrop_passes_where_ipopt_finishes_the_plans_fatrop_stalls_on():
    """70 km/h, a moose walking off the road at 1 m/s 14 m ahead at edge 1.8 m, a straight
    road of half width 2.5 m (a goals-grid cell; docs/controller.md, solver back ends). The
    first plans need mu 1.10-1.24: fatrop stalls on them in both its attempts, and the car,
    braking straight without a plan, hits the moose. With IPOPT finishing each stalled plan
    from fatrop's last iterate (``SolverSettings.rescue_backend = "ipopt"``) it passes as
    with plain IPOPT."""
    from ecu.planner import SolverSettings
    cell = _cell(70.0, 14.0, 1.8, 2.5)
    scenario = replace(cell, obstacle=replace(cell.obstacle, speed_mps=1.0))
    robust = controller_settings("robust")

    def run(**solver):
        return run_closed_loop(scenario, replace(robust, solver=SolverSettings(**solver)),
                               keep_trace=False)

    ipopt = run(backend="ipopt").summary
    stalled = run(backend="fatrop", rescue_backend="fatrop")
    finished = run(backend="fatrop", rescue_backend="ipopt")
    assert not ipopt["collision"] and not ipopt["off_road"]
    assert stalled.summary["collision"]
    assert not stalled.controller.records[0].success
    assert not finished.summary["collision"] and not finished.summary["off_road"]
    first = finished.controller.records[0]
    assert first.success and first.iterations > SolverSettings().first_max_iter
    assert finished.summary["min_obstacle_clearance_m"] == pytest.approx(
        ipopt["min_obstacle_clearance_m"], abs=0.01)
