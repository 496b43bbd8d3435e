"""The controller against the plant in one process: the paper's four scenarios (regression suite)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_tools.app.closed_loop import run_closed_loop
from plant.scenario import BUILTIN_SCENARIOS, Scenario

PAPER_KMH = {"right": 61.0, "left": 70.0, "moving": 63.0}


pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runs(paper_runs):
    return paper_runs


@pytest.mark.parametrize("name", list(BUILTIN_SCENARIOS))
def test_avoids_the_moose_and_stays_on_the_road(runs, name):
    summary = runs[name].summary
    assert summary["reached_obstacle"]
    assert not summary["collision"]
    assert summary["min_obstacle_clearance_m"] >= 0.0
    assert not summary["off_road"]
    assert summary["max_abs_e_m"] <= BUILTIN_SCENARIOS[name].road_half_width_m
    assert summary["plans"]["count"] >= 15
    assert summary["plans"]["failed"] <= 2
    # the safety net never acts, no plan needed the best-effort problem
    assert runs[name].controller.safety_events == []
    assert not summary["safety"]["fallback_engaged"]
    assert not any(plan.best_effort for plan in runs[name].controller.plans)
    assert summary["off_road_distance_m"] == 0.0 and summary["max_past_edge_m"] == 0.0


@pytest.mark.parametrize("name", list(BUILTIN_SCENARIOS))
def test_the_safety_net_and_the_best_effort_problem_leave_the_papers_runs_unchanged(runs, name):
    """The default controller against the paper's schedule alone (no plan monitor, no
    fallback, no best-effort problem): the same plans, the same run to the bit."""
    from ecu.controller import ControllerSettings
    from ecu.planner import SolverSettings
    paper = run_closed_loop(BUILTIN_SCENARIOS[name], ControllerSettings(
        safety_net=False, solver=SolverSettings(best_effort=False)))
    ours, theirs = runs[name].trace.columns(), paper.trace.columns()
    assert len(ours["tick"]) == len(theirs["tick"])
    for column in ("s", "e", "vx", "vy", "steer_rate", "T_1", "T_4", "av_ref", "a_perp_ref",
                   "plan_id"):
        np.testing.assert_array_equal(ours[column], theirs[column], err_msg=column)
    def plans(result):
        return [(r.plan_id, r.start_s_m, r.status, r.objective) for r in result.controller.records]
    assert plans(runs[name]) == plans(paper)


@pytest.mark.parametrize("name", sorted(PAPER_KMH))
def test_speed_at_the_obstacle_is_the_papers(runs, name):
    assert runs[name].summary["v_at_obstacle_kmh"] == pytest.approx(PAPER_KMH[name], abs=3.0)


README_KMH = {"straight": 63.4, "left": 71.2, "right": 62.1, "moving": 64.3}


@pytest.mark.parametrize("name", list(BUILTIN_SCENARIOS))
def test_speed_at_the_obstacle_is_the_readmes_to_0_1_kmh(runs, name):
    """The reproduction's own numbers (README): unchanged by what came after."""
    assert runs[name].summary["v_at_obstacle_kmh"] == pytest.approx(README_KMH[name], abs=0.1)


def test_the_moving_moose_lets_the_car_brake_harder(runs):
    v = {name: runs[name].summary["v_at_obstacle_kmh"] for name in PAPER_KMH}
    assert v["right"] < v["moving"] < v["left"]


@pytest.mark.parametrize("name", list(BUILTIN_SCENARIOS))
def test_behaviour_the_paper_describes(runs, name):
    c = runs[name].trace.columns()
    speed = np.hypot(c["vx"], c["vy"])
    before = c["s"] < 20.0
    # heavy braking up to the obstacle, at the limit of friction while swerving: mean deceleration
    # above 0.55 g and mean total acceleration of the centre of mass above 0.85 g
    duration = c["time_s"][before][-1] - c["time_s"][0]
    mean_decel = (speed[0] - speed[before][-1]) / duration
    assert mean_decel > 0.55 * 9.81
    ax = c["vx_dot"] - c["r"] * c["vy"]
    ay = c["vy_dot"] + c["r"] * c["vx"]
    assert np.mean(np.hypot(ax, ay)[before]) > 0.85 * 9.81
    # front brake torques well above the rear ones (load transfer)
    front = -(c["T_1"] + c["T_2"]).mean()
    rear = -(c["T_3"] + c["T_4"]).mean()
    assert front > 1.5 * rear > 0
    # modest body slip and steering while the car is fast
    assert runs[name].summary["max_body_slip_deg"] < 12.0
    fast = speed > 5.0
    assert np.degrees(np.max(np.abs(c["delta"][fast]))) < 25.0
    # just after the obstacle the planner trades braking for lateral acceleration
    after = (c["s"] > 22.0) & (c["s"] < 28.0)
    assert np.mean(np.abs(c["a_perp_ref"][after])) > np.mean(np.abs(c["a_perp_ref"][c["s"] < 2.0]))


def test_near_standstill_hands_over_to_straight_line_braking():
    slow = Scenario("slow", initial_speed_kmh=25.0, end_s_m=40.0,
                    obstacle=BUILTIN_SCENARIOS["straight"].obstacle)
    result = run_closed_loop(slow)
    assert result.controller.handed_over
    assert result.summary["end_reason"].startswith("nearly stopped")
    # no plan spent long in the solver
    assert result.summary["plans"]["solve_ms_max"] < 1000.0


def test_predictive_obstacle_option_exploits_the_walking_moose_and_stays_safe(runs):
    from ecu.controller import ControllerSettings
    predictive = run_closed_loop(BUILTIN_SCENARIOS["moving"],
                                 ControllerSettings(predictive_obstacle=True)).summary
    observed = runs["moving"].summary
    assert predictive["v_at_obstacle_kmh"] < observed["v_at_obstacle_kmh"] - 1.0
    assert predictive["min_obstacle_clearance_m"] >= 0.0 and not predictive["collision"]
    assert not predictive["off_road"]


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_overlapped_solve_gives_the_same_run_as_solving_at_the_trigger(runs, worker):
    """The overlapped execution (lockstep over a bus) solves on a worker (a thread, or a process
    with its own planner) and waits at ss: every plan is the same problem, active from the same
    tick, so the run is the same to the bit."""
    from ecu.controller import Controller, ControllerSettings
    from ecu.execution import ExecutionMode, ExecutionSettings
    controller = Controller(ControllerSettings(
        execution=ExecutionSettings(ExecutionMode.OVERLAPPED, worker=worker)))
    try:
        overlapped = run_closed_loop(BUILTIN_SCENARIOS["moving"], controller=controller)
    finally:
        controller.close()
    reference = runs["moving"]
    assert controller.solves.has_worker  # really on a worker
    ours, theirs = overlapped.trace.columns(), reference.trace.columns()
    assert len(ours["tick"]) == len(theirs["tick"])
    for column in ("s", "e", "vx", "vy", "steer_rate", "T_1", "T_4", "plan_id"):
        np.testing.assert_array_equal(ours[column], theirs[column], err_msg=column)
    assert [(r.plan_id, r.start_s_m, r.objective) for r in overlapped.controller.records] == \
        [(r.plan_id, r.start_s_m, r.objective) for r in reference.controller.records]


@pytest.mark.parametrize("after_activation_step", [True, False])
def test_in_real_time_a_trigger_on_the_step_that_took_a_plan_waits_a_step(runs,
                                                                          after_activation_step):
    """Real time (a deadline, a worker): the trigger due on the step that took a plan starts
    its plan after the next step's command (``trigger_after_activation_step``), from what was
    known at its own sample: the same problems and plans as solving at the trigger. Every
    solve is waited for at once here, so that none misses its deadline."""
    from ecu.controller import Controller, ControllerSettings
    from ecu.execution import ExecutionMode, ExecutionSettings

    class WaitingController(Controller):
        def __init__(self, settings):
            super().__init__(settings)
            self.steps, self.solve_steps, self.activation_steps = 0, [], []
            solve = self.solves.solve

            def counted(*args):
                self.solve_steps.append(self.steps)
                return solve(*args)
            self.solves.solve = counted

        def step(self, *args):
            self.steps += 1
            records = len(self.records)
            out = super().step(*args)
            if len(self.records) > records:
                self.activation_steps.append(self.steps)
            return out

        def after_output(self):
            super().after_output()
            if self._solve is not None:
                assert self._solve.wait(120)

    controller = WaitingController(ControllerSettings(execution=ExecutionSettings(
        ExecutionMode.DEADLINE, worker="thread",
        trigger_after_activation_step=after_activation_step)))
    try:
        run = run_closed_loop(BUILTIN_SCENARIOS["moving"], controller=controller)
    finally:
        controller.close()
    reference = runs["moving"]
    # (not the records' ``missed``: with a deadline that compares a solve's wall time with
    # its budget, and a busy host may take longer than the time to drive 2 m)
    assert [(r.plan_id, r.start_s_m, r.objective, r.used) for r in run.controller.records] \
        == [(r.plan_id, r.start_s_m, r.objective, r.used) for r in reference.controller.records]
    assert run.summary["v_at_obstacle_kmh"] == reference.summary["v_at_obstacle_kmh"]
    # the first plan is triggered at detection, each later one where the one before it starts
    activations = controller.activation_steps[:len(controller.solve_steps) - 1]
    delay = 1 if after_activation_step else 0
    assert len(activations) >= 15
    assert controller.solve_steps[0] == 1 + delay  # the obstacle is seen at the first step
    assert controller.solve_steps[1:len(activations) + 1] == [k + delay for k in activations]


def test_a_deferred_trigger_makes_the_same_plans(runs):
    """defer_trigger (the default) starts a plan after the step's output: the same problems
    and plans as a trigger inside the step, the same run until the hand-over near standstill."""
    from ecu.controller import ControllerSettings
    from ecu.execution import ExecutionSettings
    inline = run_closed_loop(BUILTIN_SCENARIOS["left"], ControllerSettings(
        execution=ExecutionSettings(defer_trigger=False)))
    deferred = runs["left"]
    assert [(r.plan_id, r.start_s_m, r.objective) for r in inline.controller.records] == \
        [(r.plan_id, r.start_s_m, r.objective) for r in deferred.controller.records]
    assert inline.summary["v_at_obstacle_kmh"] == deferred.summary["v_at_obstacle_kmh"]
    a, b = inline.trace.columns(), deferred.trace.columns()
    # the hand-over: braking (plan id 0, as at detection) after the first solved plan
    planned = np.cumsum(a["plan_id"] > 0) > 0
    handed_over = np.flatnonzero(planned & (a["plan_id"] <= 0))
    upto = int(handed_over[0]) if handed_over.size else len(a["s"])
    assert upto > 1000
    np.testing.assert_array_equal(a["s"][:upto], b["s"][:upto])
