"""The 1 ms step's look-ups and the start-state prediction, rewritten on Python floats for
speed, against what they replace (numpy's interp, the min/max forms, array arithmetic): the same
bits."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu.constraints import RoadKnowledge
from ecu.follower import Measurement
from ecu.planner import (Plan, PlannerParams, braking_plan, interpolate, particle_rhs,
                         predict_start_state)
from ecu.safety import PlanMonitorParams, plan_bounds_at, plan_departure
from plant.model import _ONE_SUBSTEP_SPEED_PER_S, PlantModel
from plant.scenario import BUILTIN_SCENARIOS
from plant.world import MAX_BRAKE_TORQUE_NM, MAX_STEER_RATE_RADPS, World

finite = st.floats(-1e3, 1e3, allow_nan=False)


def random_plan(seed: int, start_s_m: float) -> Plan:
    """A plan on the planner's node grid with random states, inputs and bounds."""
    rng = np.random.default_rng(seed)
    params = PlannerParams()
    plan = braking_plan(start_s_m, 20.0, params, plan_id=3, status="Solve_Succeeded")
    n = params.n_intervals
    plan.e = rng.normal(0.0, 1.0, n + 1)
    plan.sigma = rng.normal(0.0, 0.2, n + 1)
    plan.w = rng.uniform(1.0, 600.0, n + 1)
    plan.av = rng.uniform(-10.0, 0.0, n)
    plan.a_perp = rng.normal(0.0, 5.0, n)
    plan.kappa = np.full(n + 1, rng.choice([0.0, 0.01, -0.01]))
    plan.emin = rng.uniform(-2.5, -1.0, n + 1)
    plan.emax = rng.uniform(1.0, 2.5, n + 1)
    return plan


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), start=st.floats(0.0, 300.0),
       offsets=st.lists(st.floats(-3.0, 33.0), min_size=1, max_size=20),
       node_hits=st.lists(st.integers(0, 50), max_size=5))
def test_interpolate_is_np_interp_to_the_bit(seed, start, offsets, node_hits):
    rng = np.random.default_rng(seed)
    xp = start + 0.6 * np.arange(51)
    fp = rng.normal(0.0, 1.0, 51)
    for x in [start + o for o in offsets] + [float(xp[j]) for j in node_hits]:
        assert interpolate(x, xp.tolist(), fp.tolist()).hex() == float(np.interp(x, xp, fp)).hex()
    assert math.isnan(interpolate(math.nan, xp.tolist(), fp.tolist()))


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), start=st.floats(0.0, 300.0),
       offsets=st.lists(st.floats(-3.0, 33.0), min_size=1, max_size=20))
def test_the_plans_reference_and_monitor_are_the_numpy_forms(seed, start, offsets):
    """reference_at as it was (numpy's floor division and interp), state_at, elapsed_s_at and
    plan_bounds_at from min/max, and the monitor composed of them: the same bits."""
    plan = random_plan(seed, start)
    monitor = PlanMonitorParams()
    ds = plan.s_nodes[1] - plan.s_nodes[0]
    n = len(plan.s_nodes)
    for s in [start + o for o in offsets] + plan.s_nodes.tolist():
        i = int(min(max((s - plan.start_s_m) // ds, 0), len(plan.av) - 1))
        expected = (float(plan.av[i]), float(plan.a_perp[i]),
                    float(np.interp(s, plan.s_nodes, plan.sigma)))
        assert [v.hex() for v in plan.reference_at(s)] == [v.hex() for v in expected]
        x = min(max((s - plan.start_s_m) / float(ds), 0.0), n - 1.0)
        j = min(int(x), n - 2)
        assert plan._between(s) == (j, x - j)
        e, sigma, w = plan.state_at(s)
        emin, emax = plan_bounds_at(plan, s)
        assert (emin, emax) == (min(plan.emin[j], plan.emin[j + 1]),
                                max(plan.emax[j], plan.emax[j + 1]))
        for de, dsigma, dv, elapsed in [(0.0, 0.0, 0.0, 0.0), (0.3, -0.2, 2.0, 0.1),
                                        (-0.6, 0.0, 0.0, 0.0), (0.0, 0.7, 0.0, 0.0),
                                        (0.0, 0.0, 7.0, 0.0), (0.0, 0.0, 0.0, 9.0),
                                        (0.0, 1.6, 0.0, 0.0), (-1.9, 0.0, 0.0, 0.0)]:
            speed = math.sqrt(max(w, 0.0)) + dv
            args = (s, e + de, sigma + dsigma, speed, elapsed)
            assert plan_departure(monitor, plan, *args) == _departure_as_it_was(monitor, plan,
                                                                               *args)


def _departure_as_it_was(params, plan, s, e, sigma, speed, elapsed_s):
    """ecu.safety.plan_departure before it found the node interval once."""
    if abs(sigma) > params.max_abs_sigma_rad:
        return f"sigma {math.degrees(sigma):.0f} deg outside the planner's bounds"
    e_plan, sigma_plan, w_plan = plan.state_at(s)
    if abs(e - e_plan) > params.lateral_tolerance_m:
        return f"e {e:.2f} m, the plan's {e_plan:.2f} m"
    bounds = plan_bounds_at(plan, s)
    if bounds is not None:
        emin, emax = bounds
        outside = max(emin - e, e - emax)
        if outside > max(emin - e_plan, e_plan - emax, 0.0) + params.bound_tolerance_m:
            return f"e {e:.2f} m outside the drivable area [{emin:.2f}, {emax:.2f}] m"
    if abs(sigma - sigma_plan) > params.heading_tolerance_rad:
        return (f"sigma {math.degrees(sigma):.0f} deg, the plan's "
                f"{math.degrees(sigma_plan):.0f} deg")
    v_plan = math.sqrt(max(w_plan, 0.0))
    if abs(speed - v_plan) > params.speed_tolerance_mps:
        return f"speed {speed:.1f} m/s, the plan's {v_plan:.1f} m/s"
    lag = elapsed_s - plan.elapsed_s_at(min(max(s, plan.start_s_m), plan.end_s_m))
    if lag > params.time_tolerance_s:
        return f"{lag:.2f} s behind the plan's schedule"
    return None


EDGES = [-1e9, -MAX_BRAKE_TORQUE_NM - 1e-9, -MAX_BRAKE_TORQUE_NM, -5999.9, -1.0, -0.0, 0.0,
         1e-300, 5.0, MAX_STEER_RATE_RADPS - 1e-9, MAX_STEER_RATE_RADPS, 10.5,
         -MAX_STEER_RATE_RADPS, -10.5, math.nan, math.inf, -math.inf, np.float64(-3.0)]


def test_the_actuator_clamps_are_max_min_to_the_bit():
    world = World(BUILTIN_SCENARIOS["straight"])
    for steer in EDGES:
        for torque in EDGES:
            torques = (torque, 0.0, -torque, np.float64(torque))
            expected = [max(-MAX_STEER_RATE_RADPS, min(MAX_STEER_RATE_RADPS, steer))] + [
                max(-MAX_BRAKE_TORQUE_NM, min(0.0, float(t))) for t in torques]
            # the follower's tuple of four, and any other sequence (its first four)
            for given_torques in (torques, list(torques), np.array(torques),
                                  (*torques, -1.0)):
                world.apply(steer, given_torques)
                assert [v.hex() for v in world.u.tolist()] == [float(v).hex() for v in expected]


@given(x=st.lists(finite, min_size=15, max_size=15))
def test_the_sample_is_the_dataclass_built_as_usual(x):
    world = World(BUILTIN_SCENARIOS["straight"])
    world.x = np.array(x)
    world._sample = None
    sample = world.sample()
    rebuilt = type(sample)(**{name: getattr(sample, name) for name in sample.__dict__})
    assert sample == rebuilt and hash(sample) == hash(rebuilt)
    assert sample.s == x[0] and sample.alpha == tuple(x[11:15])


@settings(max_examples=300, deadline=None)
@given(dt_s=st.floats(1e-5, 0.05), above=st.floats(0.0, 1e3), ulps=st.integers(1, 4))
def test_the_ticks_one_substep_shortcut_is_substeps_for(dt_s, above, ulps):
    """PlantModel.tick takes one sub-step without asking ``substeps_for`` above
    |vx| = dt _ONE_SUBSTEP_SPEED_PER_S: there ``substeps_for`` says 1 too, at the threshold's
    next floats included."""
    model = PlantModel()
    threshold = dt_s * _ONE_SUBSTEP_SPEED_PER_S
    vx = threshold
    for _ in range(ulps):
        vx = math.nextafter(vx, math.inf)
    for speed in (vx, vx + above):
        assert model.substeps_for(speed, dt_s) == 1
        assert model.substeps_for(-speed, dt_s) == 1
    # and it is tight: just under it (where the stiffness estimate's 0.25 m/s floor is not
    # what binds), more than one
    if threshold * (1 - 1e-6) > 0.25:
        assert model.substeps_for(threshold * (1 - 1e-6), dt_s) > 1


def test_the_plants_sample_carries_every_field_of_the_ecus_measurement():
    """The in-process loop hands the plant's sample to the controller as its measurement."""
    world = World(BUILTIN_SCENARIOS["straight"])
    sample = world.sample()
    for field in fields(Measurement):
        assert hasattr(sample, field.name), field.name


def test_the_start_state_prediction_on_floats_is_the_numpy_forms_bits():
    """predict_start_state steps (8) on Python floats; the numpy form it replaces (an array
    x + ds dx per step) gives the same bits, on a straight and a curved road, from starts with
    and without a lateral offset, heading and speed."""

    def numpy_form(plan, kappa_of_s, s_now, state_now, s_target, step_m=0.1):
        x = np.array(state_now, dtype=float)
        s = s_now
        while s < s_target - 1e-9:
            ds = min(step_m, s_target - s)
            av, a_perp, _ = plan.reference_at(s)
            de, dsig, dw = particle_rhs(params, (float(x[0]), float(x[1]), float(max(x[2], 1e-3))),
                                        (av, a_perp), kappa_of_s(s))
            step = x + ds * np.array([de, dsig, dw])
            if step[2] <= 0.0:  # stops within the step: the state at its start, at w = 0
                return np.array([x[0], x[1], 0.0])
            x = step
            s += ds
        return x

    params = PlannerParams()
    rng = np.random.default_rng(3)
    straight = RoadKnowledge((0.0,), (0.0,), 2.5, -2.5)
    curved = RoadKnowledge((0.0, 30.0), (0.0, -0.006), 2.5, -2.5)
    for seed in range(40):
        start = float(rng.uniform(0.0, 60.0))
        plan = random_plan(seed, start)
        state = np.array([rng.normal(0.0, 1.0), rng.normal(0.0, 0.2), rng.uniform(0.5, 900.0)])
        for road in (straight, curved):
            for target in (start + 2.0, start + 1.0, start + 0.05):
                got = predict_start_state(params, plan, road.kappa_at, start, state, target)
                assert got.tobytes() == numpy_form(plan, road.kappa_at, start, state,
                                                   target).tobytes()


def _judge_as_written_before(judge, time_s, s_m, e_m, vx_mps, vy_mps):
    """Judge.observe as it was before its comparisons were written out: the scenario's
    emin_at / emax_at and min / max."""
    scenario = judge.scenario
    speed = math.hypot(vx_mps, vy_mps)
    obstacle = scenario.obstacle
    if obstacle is not None and judge.v_at_obstacle_kmh is None and s_m >= obstacle.from_s_m:
        if judge._previous is not None and s_m > judge._previous[0]:
            s0, v0 = judge._previous
            frac = (obstacle.from_s_m - s0) / (s_m - s0)
            judge.v_at_obstacle_kmh = 3.6 * (v0 + frac * (speed - v0))
        else:
            judge.v_at_obstacle_kmh = 3.6 * speed
    emin = scenario.emin_at(s_m, time_s)
    emax = scenario.emax_at(s_m)
    in_span = obstacle is not None and obstacle.from_s_m <= s_m <= obstacle.to_s_m
    if in_span:
        judge.min_obstacle_clearance_m = min(judge.min_obstacle_clearance_m, e_m - emin)
        if e_m < emin:
            judge.collision = True
    elif e_m < -scenario.road_half_width_m:
        judge.off_road = True
    if e_m > emax:
        judge.off_road = True
    judge.min_road_clearance_m = min(judge.min_road_clearance_m, e_m - emin, emax - e_m)
    judge.max_abs_e_m = max(judge.max_abs_e_m, abs(e_m))
    past_edge = abs(e_m) - scenario.road_half_width_m
    if past_edge > 0.0:
        judge.max_past_edge_m = max(judge.max_past_edge_m, past_edge)
        if judge._previous_time_s is not None:
            dt = time_s - judge._previous_time_s
            judge.off_road_time_s += dt
            judge.off_road_distance_m += dt * 0.5 * (speed + judge._previous[1])
    judge._previous_time_s = time_s
    if speed > judge.body_slip_min_speed_mps:
        judge.max_body_slip_deg = max(judge.max_body_slip_deg,
                                      abs(math.degrees(math.atan2(vy_mps, vx_mps))))
    judge.final_speed_kmh = 3.6 * speed
    judge._previous = (s_m, speed)
    judge.samples += 1


_JUDGE_FIELDS = ("v_at_obstacle_kmh", "min_obstacle_clearance_m", "min_road_clearance_m",
                 "max_abs_e_m", "max_body_slip_deg", "final_speed_kmh", "collision", "off_road",
                 "samples", "off_road_distance_m", "off_road_time_s", "max_past_edge_m",
                 "_previous", "_previous_time_s")


def _judge_state(judge):
    return [repr(getattr(judge, name)) for name in _JUDGE_FIELDS]  # repr: -0.0 and nan too


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), which=st.sampled_from(
    ["straight", "moving", "empty", "wide", "edge_beyond_road"]))
def test_the_judge_is_its_min_max_form_to_the_bit(seed, which):
    """Judge.observe writes Scenario.emin_at / emax_at, min and max out as comparisons: the
    same state after every tick as the form it replaces, on runs that cross the obstacle's
    span (standing, walking, and an edge outside the road), leave the road on both sides,
    repeat s, go backwards, and hit the bounds' values exactly."""
    from dataclasses import replace

    from plant.judge import Judge
    from plant.scenario import Obstacle
    base = BUILTIN_SCENARIOS["straight"]
    scenario = {"straight": base, "moving": BUILTIN_SCENARIOS["moving"],
                "empty": replace(base, obstacle=None),
                "wide": replace(base, road_half_width_m=3.5),
                "edge_beyond_road": replace(base, obstacle=Obstacle(20.0, 22.0, -3.0, 1.0))}[which]
    rng = np.random.default_rng(seed)
    fast, slow = Judge(scenario), Judge(scenario)
    w = scenario.road_half_width_m
    s, time_s = float(rng.uniform(0.0, 19.0)), 0.0
    specials = [0.0, -0.0, w, -w, 1.3, 1.3 - 1e-16, 20.0, 22.0]
    for _ in range(int(rng.integers(1, 400))):
        time_s += float(rng.choice([1e-3, 0.0, 0.5]))
        s += float(rng.choice([0.0, 0.02, 0.3, -0.1, 1.0]))
        if rng.random() < 0.05:
            s = float(rng.choice([20.0, 22.0, math.nextafter(20.0, 0.0)]))
        e = float(rng.choice(specials)) if rng.random() < 0.2 else float(rng.normal(0.0, 2.0))
        vx = float(rng.choice([0.0, 5.0])) if rng.random() < 0.1 else float(rng.uniform(-1, 30))
        vy = float(rng.normal(0.0, 2.0))
        fast.observe(time_s, s, e, vx, vy)
        _judge_as_written_before(slow, time_s, s, e, vx, vy)
        assert _judge_state(fast) == _judge_state(slow)
    assert fast.outcome() == slow.outcome()
