"""The ECU's controller: the replanning schedule around the motion planner, and the follower.

Pure with respect to time: every call gets the simulation time (integer nanoseconds) and the
vehicle sample; the only clock read is the planner's measurement of its own solve time.

Three parts, each readable and testable alone, joined here:
- the schedule (``ecu/schedule.py``; docs/controller.md, the replanning schedule; the paper's
  Section 3.2): the 2 m of straight-line braking from detection, a plan triggered 2 m before
  its start ss and active from ss, missed and late plans, the hand-over to braking near
  standstill;
- the execution (``ecu/execution.py``): how a solve runs, ``inline`` at the trigger,
  ``overlapped`` on a worker and waited for at ss, or against the ``deadline`` (real time: a
  plan not ready at ss is missed, the previous one stays in use, as in the paper);
- here: the problem of each plan (start state predicted with (8), bounds (12c)), which plans
  become active (a failed plan leaves the previous one in use; past the end of every plan,
  braking), the safety net (``ecu/safety.py``) and the follower (docs/controller.md, the
  acceleration follower; the paper's Section 4).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .constraints import ObstacleKnowledge, RoadKnowledge, drivable_bounds
from .execution import ExecutionSettings, Solve, SolveExecution, other_planner
from .friction_estimate import FrictionEstimateParams, FrictionEstimator
from .follower import (FollowerOutput, FollowerParams, FollowerState, Measurement, follower_step,
                       path_feedback)
from .planner import (MotionPlanner, Plan, PlannerParams, SolverSettings, braking_plan,
                      predict_start_state)
from .safety import (FallbackParams, PlanMonitorParams, fallback_reference, plan_departure,
                     reference_blocked, velocity_angle, violation_beyond_start)
from .schedule import Outcome, PlanSlot, ReplanSchedule
from .wheel_slip import WheelSlipParams, limit_wheel_slip

log = logging.getLogger(__name__)

# IPOPT statuses accepted when the final iterate is also feasible to this tolerance: with the
# objective's scale (w ~ 1e3 per node, c_mu 1e10) IPOPT's default tol 1e-8 sometimes ends on
# "search direction becomes too small" at an iterate that is converged for every practical use.
_NEAR_CONVERGED = {"Search_Direction_Becomes_Too_Small", "Solved_To_Acceptable_Level"}
_FEASIBILITY_TOL = 1e-6


@dataclass(frozen=True)
class ControllerSettings:
    """How the ECU plans and follows."""

    planner: PlannerParams = PlannerParams()
    """Table 3."""
    follower: FollowerParams = FollowerParams()
    """Table 4."""
    solver: SolverSettings = SolverSettings()
    """NLP back end."""
    execution: ExecutionSettings = ExecutionSettings()
    """How the solves run (``ecu/execution.py``): ``inline`` at the trigger (deterministic),
    ``overlapped`` on a worker and waited for at the plan's start (the same plans at the same
    samples), or ``deadline`` (real time: a plan not ready at its start is missed); on a thread
    or a process; and whether a trigger waits for the step's output (``defer_trigger``)."""
    predictive_obstacle: bool = False
    """Move the observed obstacle edge to where it will be when the car gets there (off: the
    paper uses the observed position at planning time)."""
    handover_speed_mps: float = 3.0
    """Below this predicted start speed, stop planning and brake straight (near standstill)."""
    handover_hold_steering: bool = False
    """Beyond the paper (``robust``): from the hand-over to straight-line braking on, hold the
    steering wheel where it is (steering rate 0, brakes only, as ``aeb``). Near standstill the
    follower's slip-angle steering (36) winds the wheels up (the left turn: sigma -61 deg at
    3 m/s) and the car crawls off the road in its last metre; from 3 m/s it stops within
    about 0.5 m. False: the paper's follower steers to the end."""
    kind: str = "paper"
    """Which controller: ``paper`` (the planner and follower of docs/controller.md);
    ``aeb``: the baseline every new car has, straight-line braking at the friction limit from
    detection through the same follower (av = -mu_hat g, a_perp = 0: theta_s = 180 deg, step
    10's brake torques), never planning and never steering (steering rate 0); ``robust``: the
    paper's planner and follower with two changes (docs/controller.md): where braking alone stops
    the car short of the obstacle (after ``robust_brake_delay_s``, at the follower's own
    deceleration at the limit) it does what ``aeb`` does, never worse than that; otherwise, when
    plan timing is simulated (not ``ExecutionSettings.deadline``), the first plan starts at
    detection from the measured state instead of after 2 m of straight braking. Its planner
    and follower parameters differ too (``ecu.variants.controller_settings``: a wider margin
    from the road's far edge, a higher yaw-moment saturation, the steering held from the
    hand-over on, the feedback of the car's distance from its plan's path, the friction
    refusal judged from where the car is)."""
    robust_brake_delay_s: float = 0.05
    """``robust``: the time braking takes to build up (the follower's filters, the tyres'
    slip), driven at the detection speed before the deceleration the follower commands at the
    limit, gamma_T mux g (38d), counts (measured: the straight-line braking from 70 km/h stops
    0.76 m, 39 ms, later than that deceleration alone says)."""
    friction_excess: float | None = 0.01
    """With ``safety_net``, beyond the paper (``paper`` and ``robust``): a new plan whose
    friction mu (11) exceeds mu_hat by more than this fraction of it (0.01: 1 %) asks for
    friction the ECU does not believe the car has (the paper: mu tells whether a plan is
    feasible for the vehicle). It is refused, a ``friction_refused`` event, as long as the
    reference in use still clears the road and the obstacle as known now
    (``safety.reference_blocked``); the previous plan stays in use, as for a failed plan. When
    that reference is blocked (the straight braking of detection that cannot stop short of
    the obstacle, a plan made for where a walking moose was), the plan is taken: asking too
    much friction beats driving into the moose. None: every solved plan is used, as in the
    paper. The paper's four runs need at most 1.000004 mu_hat: unchanged. Measured on the
    goals grid (docs/controller.md, the safety net): runs more than 2 m past an edge 34 -> 2
    for ``paper``."""
    refusal_from_car: bool = False
    """Beyond the paper (``robust``), with ``friction_excess``: when the reference in use itself
    needs more friction than mu_hat allows (a first plan, or one taken because the one before
    was blocked), and the car is not yet past the obstacle, whether the reference still clears
    the road and the obstacle is judged on its path shifted by the car's present lateral
    distance from it, with no tolerance (``safety.reference_blocked``, ``from_car``). The car
    lags such a plan; once it would pass inside the obstacle's edge at that distance, the new
    plan, which starts from where the car is, is taken instead of the car following the old
    one into the moose (traced: 1 cm short of it on a left curve). A new plan is taken that
    way only if it needs no more than mu = k max(muy), where its lateral acceleration alone
    (12f) reaches the tyres' lateral peak: beyond that no car follows it, and taken, such
    plans turned the car 2.5 m past the far edge. False: the path as planned, within
    ``PlanMonitorParams.bound_tolerance_m``."""
    safety_net: bool = True
    """``paper`` and ``robust``, beyond the paper (``ecu/safety.py``): a solved plan is used
    only while the car is on it (``monitor``: e, sigma, speed, and the schedule (7), checked
    every step and when the plan becomes active) and only if it needs no more friction than
    the car has (``friction_excess``); without one (dropped, or past the end of the last
    plan) the follower gets the fallback's reference, which brakes at the friction limit and
    steers to hold the road until a new plan that the car is on becomes active, or the car
    stops. The paper's four runs never leave their plans: unchanged. False: the paper's
    schedule alone (a failed plan leaves the previous one in use; past its end, braking along
    the path)."""
    monitor: PlanMonitorParams = PlanMonitorParams()
    """With ``safety_net``: when the car has left its plan."""
    wheel_slip: WheelSlipParams | None = None
    """Beyond the paper (``--wheel-slip-limit``, every controller): release a wheel's brake
    torque as its measured slip ratio passes the tyre's peak (``ecu/wheel_slip.py``), as
    anti-lock braking does. The follower's torques (38) aim at the friction the ECU believes
    in; on a road with less they lock the wheels, and a locked car slides off the road
    (docs/controller.md, the wheel-slip limit). None: the torques as the follower gives them,
    as in the paper."""
    friction_estimate: FrictionEstimateParams | None = None
    """Beyond the paper (``--friction-estimate``, every controller; with ``wheel_slip``): lower
    mu_hat during the run to what the braked wheels that slip past their tyre's peak show the
    road gives (``ecu/friction_estimate.py``). The later plans, the braking plans, the
    follower's lateral tyre friction and ``robust``'s choice of braking alone then use it
    (``Controller._use_mu_hat``; docs/controller.md, the friction estimate from the wheels).
    None: the paper's fixed mu_hat."""
    best_effort_plans: str = "start_only"
    """Which best-effort plans (the start already outside (12c), ``Plan.best_effort``) become
    active: ``start_only``: those inside (12c) from node 2 on, where the start forces nothing
    (a start in the obstacle's span that the plan leaves at once); ``all``; ``none`` (the
    previous plan stays, as for a failed plan). Off the road the fallback (which never brakes
    less than ``FallbackParams.min_braking_share``) returns sooner than best-effort plans at
    mu_hat, which the car, lagging their lateral acceleration, follows further out: on the
    144-cell grid (examples/sweeps/grid144.toml) ``start_only`` and ``none`` end 12 runs more
    than 2 m past an edge (at most 5.3 m, each after hitting the moose), ``all`` 11 but up to
    8.8 m."""
    fallback: FallbackParams = FallbackParams()
    """With ``safety_net``: the road-holding braking reference without a plan."""
    path_feedback_radps: float | None = None
    """Beyond the paper (``robust``): the natural frequency w of a critically damped feedback
    of the car's lateral offset and velocity angle to those of the solved plan in use, at the
    car's s, added to the plan's a_perp before the follower (``follower.path_feedback``:
    a_perp + w^2 (e_plan - e) + 2 w v (sigma_plan - sigma), within the plans' own bound
    (12f), mu_hat g / k). Between two plans the car drifts from the path where it lags the
    plan's reversal of the lateral acceleration (traced: 0.1 m below the plan at the moose).
    Not for braking plans or the fallback; ``last_reference`` holds the a_perp with the
    feedback. None or 0: the paper's follower, which tracks the plan's accelerations alone."""


@dataclass
class PlanRecord:
    """What is reported of every plan."""

    plan_id: int
    start_s_m: float
    triggered_s_m: float
    triggered_time_s: float
    solve_ms: float
    iterations: int
    status: str
    success: bool
    mu: float
    objective: float
    budget_ms: float
    missed: bool
    used: bool = False


@dataclass
class SafetyEvent:
    """The safety net acted: a plan dropped or refused, or the fallback engaged."""

    time_s: float
    s_m: float
    kind: str
    """``plan_left`` (the car left the active plan), ``not_on_new_plan`` (a new plan refused
    at its start), ``friction_refused`` (a new plan refused for the friction it needs,
    ``friction_excess``), ``past_last_plan`` (past the end of the last plan),
    ``off_road`` (off the road while braking along the path), ``plan_resumed``."""
    plan_id: int
    reason: str


def plan_is_usable(plan: Plan) -> bool:
    """A converged plan, or one whose solver stalled at an iterate feasible to 1e-6."""
    if plan.success:
        return True
    return plan.status in _NEAR_CONVERGED and plan.max_violation <= _FEASIBILITY_TOL


class Controller:
    """Planner schedule plus follower. ``step`` is called on every state sample."""

    def __init__(self, settings: ControllerSettings = ControllerSettings(),
                 planner: MotionPlanner | None = None,
                 planner_for: Callable[[PlannerParams], MotionPlanner] | None = None) -> None:
        """``planner_for``: the planner for other planner parameters (a lowered mu_hat,
        ``ControllerSettings.friction_estimate``); by default one is built for each
        (``execution.other_planner``, about 1 s) and kept for the run. In real time
        (``ExecutionSettings.deadline``) every one the estimate can ask for is built here,
        before the loop's clock starts (or in the planner process, at its start)."""
        if settings.friction_estimate is not None and settings.wheel_slip is None:
            raise ValueError("friction estimate: expected the wheel-slip limit with it "
                             "(ControllerSettings.wheel_slip): it reads wheels held near their "
                             "peak, and locked wheels say nothing")
        self.settings = settings
        self.planner = planner or MotionPlanner(settings.planner, settings.solver)
        self._initial_planner = self.planner
        self._planner_for = planner_for or self._build_planner
        self._planners_built: dict = {}
        self._initial_settings = settings
        self.friction = (None if settings.friction_estimate is None else
                         FrictionEstimator(settings.friction_estimate, settings.planner.mu_hat))
        """The running friction estimate (None: mu_hat stays the settings')."""
        self._friction_s_m: list[float] = []  # where each of its changes came
        self.follower_state = FollowerState()
        self.road: RoadKnowledge | None = None
        self.obstacle: ObstacleKnowledge | None = None
        self.active: Plan | None = None
        self.first_plan: Plan | None = None
        self.plans: list[Plan] = []
        self.records: list[PlanRecord] = []
        self.schedule = ReplanSchedule(settings.planner.replan_distance_m,
                                       settings.handover_speed_mps,
                                       deadline=settings.execution.deadline)
        """When plans are triggered and become active (``ecu/schedule.py``)."""
        estimate = settings.friction_estimate
        other_params = () if estimate is None or not settings.execution.deadline else tuple(
            replace(settings.planner, mu_hat=value)
            for value in estimate.values_below(settings.planner.mu_hat))
        if not settings.execution.in_planner_process:
            for params in other_params:
                self._planner_for(params)
        self.solves = SolveExecution(settings.execution, self.planner, settings.planner,
                                     settings.solver,
                                     other_params if settings.execution.in_planner_process
                                     else ())
        """How they are solved (``ecu/execution.py``)."""
        self._solve: Solve | None = None  # the pending plan's solve
        self._last_solved: Plan | None = None
        self._braking_alone = False  # robust: braking alone stops the car short of the obstacle
        self._deferred_trigger: tuple | None = None
        self._trigger_waits_a_step = False
        self.last_output: FollowerOutput | None = None
        self.last_reference: tuple[float, float, float] = (0.0, 0.0, 0.0)
        # the safety net (ControllerSettings.safety_net)
        self.safety_events: list[SafetyEvent] = []
        self._fallback_reason: str | None = None
        self._active_since_s = 0.0
        self._now = (0.0, 0.0, 0.0, 0.0, 0.0)  # time, s, e, sigma, speed of this step

    def close(self) -> None:
        self.solves.close()

    def _build_planner(self, params: PlannerParams) -> MotionPlanner:
        planner = self._planners_built.get(params)
        if planner is None:
            planner = self._planners_built[params] = other_planner(params, self.settings.solver)
        return planner

    def _use_mu_hat(self, mu_hat: float, s: float, speed: float) -> None:
        """Plan and follow with ``mu_hat`` from now on (``ControllerSettings.
        friction_estimate``): the planner's (12d)-(12f) and its braking plans, the follower's
        lateral tyre friction muy (the slip angles (35), (36) it aims at) scaled by mu_hat over
        the ECU's own, and ``robust``'s choice of braking alone taken again. The follower's
        mux stays: with the wheel-slip limit each braked wheel is held at its road's peak,
        which gamma_T of a lowered mux would not reach (on the wet grid that lost more cells
        than it won: docs/controller.md, the friction estimate from the wheels). The plan in
        use stays until the next; the next is solved cold (the last plan's friction slack is an
        offset from the old mu_hat)."""
        initial = self._initial_settings
        scale = mu_hat / initial.planner.mu_hat
        follower = replace(initial.follower, muy=tuple(m * scale for m in initial.follower.muy))
        planner_params = replace(self.settings.planner, mu_hat=mu_hat)
        self.settings = replace(self.settings, planner=planner_params, follower=follower)
        if self.settings.execution.in_planner_process:
            # the planner process builds its own; this one only places the nodes (the same)
            self.solves.use_planner_params(planner_params, None)
        else:
            self.planner = (self._initial_planner if planner_params == initial.planner
                            else self._planner_for(planner_params))
            self.solves.use_planner_params(planner_params, self.planner)
        self._last_solved = None
        if self._braking_alone and \
                s + self._braking_alone_stops_in(speed) > self.obstacle.from_s_m:
            # robust chose braking alone for the friction it believed in: plan again
            log.info("robust: with mu_hat %.2f braking alone no longer stops short of the "
                     "obstacle: planning from s=%.2f m", mu_hat, s)
            self._braking_alone = False
            self.schedule.handed_over = False

    # -- knowledge -----------------------------------------------------------------------------
    def set_road(self, road: RoadKnowledge) -> None:
        self.road = road

    def set_obstacle(self, obstacle: ObstacleKnowledge | None) -> None:
        self.obstacle = obstacle

    @property
    def handed_over(self) -> bool:
        return self.schedule.handed_over

    # -- planning ------------------------------------------------------------------------------
    def _problem(self, start_s: float, start_state: np.ndarray, time_s: float,
                 road: RoadKnowledge | None = None, obstacle: ObstacleKnowledge | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """kappa, emin, emax at the nodes, from what is known now, or from ``road`` and
        ``obstacle`` as known at a trigger (in the caller's thread: a worker must not see road
        or obstacle updates that arrive while it solves)."""
        road = self.road if road is None else road
        obstacle = self.obstacle if obstacle is None else obstacle
        nodes = self.planner.node_positions(start_s)
        node_times = None
        if self.settings.predictive_obstacle:
            speed = math.sqrt(max(start_state[2], 1.0))
            node_times = (time_s + (nodes - nodes[0]) / speed
                          + self.settings.planner.replan_distance_m / speed)
        return drivable_bounds(road, obstacle, nodes, time_s, node_times,
                               self.settings.predictive_obstacle)

    def _trigger(self, s: float, state_now: np.ndarray, time_ns: int, speed: float,
                 active: Plan | None, road: RoadKnowledge, obstacle: ObstacleKnowledge | None
                 ) -> None:
        """Start the plan triggered by the sample at s, from what was known at that sample (a
        deferred trigger runs after it: ``ExecutionSettings.defer_trigger``)."""
        p = self.settings.planner
        time_s = time_ns * 1e-9
        start = self.schedule.next_start(s)
        for skipped in start.skipped_s_m:
            self.records.append(PlanRecord(-1, skipped, s, time_s, math.nan, -1,
                                           "skipped_solver_busy", False, math.nan, math.nan,
                                           math.nan, True, False))
        start_s = start.start_s_m
        reference_plan = active if active is not None else braking_plan(s, speed, p)
        start_state = predict_start_state(p, reference_plan, road.kappa_at, s, state_now,
                                          start_s)
        start_speed = math.sqrt(max(start_state[2], 0.0))
        if self.schedule.hand_over(start_speed):
            log.info("predicted start speed %.2f m/s < %.2f m/s at s=%.1f: handing over to "
                     "straight-line braking", start_speed, self.settings.handover_speed_mps,
                     start_s)
            self.active = braking_plan(s, speed, p, status="handover_braking")
            return
        previous = self._last_solved
        kappa, emin, emax = self._problem(start_s, start_state, time_s, road, obstacle)
        self._solve = self.solves.solve(start_s, start_state, kappa, emin, emax, previous)
        self.schedule.schedule(start_s, s, time_ns, speed)

    def _record(self, slot: PlanSlot, plan: Plan | None, missed: bool, used: bool) -> None:
        budget_ms = slot.budget_s * 1e3
        if plan is None:
            self.records.append(PlanRecord(-1, slot.start_s_m, slot.triggered_s_m,
                                           slot.triggered_time_s, math.nan, -1, "late",
                                           False, math.nan, math.nan, budget_ms, True, False))
            return
        self.records.append(PlanRecord(
            plan.plan_id, plan.start_s_m, slot.triggered_s_m, slot.triggered_time_s,
            plan.solve_s * 1e3, plan.iterations, plan.status, plan_is_usable(plan),
            plan.mu, plan.objective, budget_ms, missed, used))

    def _activate(self, s: float) -> bool:
        """Decide the fate of the pending plan once the car is at its start: whether it did."""
        if not self.schedule.due(s):
            return False
        activation = self.schedule.activation(s, ready=self._solve.ready())
        if activation is None or activation.outcome is Outcome.WAIT:
            return False  # not ready at its start: the previous plan stays in use (the paper)
        solve, self._solve = self._solve, None
        wait_s = self.settings.execution.overlapped_wait_s
        if activation.outcome is Outcome.MISSED or not solve.wait(wait_s):
            # with a deadline: still not ready at the next start; overlapped: a solve that
            # does not return (ExecutionSettings.overlapped_wait_s). Given up, the previous
            # plan stays in use; a plan that comes in later still warm-starts the next
            if activation.outcome is not Outcome.MISSED:
                log.warning("the plan from s=%.1f m is not solved after %.0f s: given up",
                            activation.slot.start_s_m, wait_s)
            solve.when_done(self._late_done)
            self._record(activation.slot, None, missed=True, used=False)
            return True
        plan = solve.result()  # overlapped: waited for, as if solved at the trigger
        usable = plan_is_usable(plan)
        missed = activation.slot.missed(plan.solve_s, late=activation.outcome is Outcome.LATE)
        self._last_solved = plan if usable else self._last_solved
        if usable and plan.best_effort:
            usable = self._best_effort_acceptable(plan)
        if usable and self.settings.safety_net:
            usable = self._friction_available(plan) and self._car_on_new_plan(plan)
        if usable:
            self.active = plan
            # when the car would have been at the plan's start on the plan's schedule (7):
            # a plan taken late, past its start, is timed from there
            self._active_since_s = self._now[0] - plan.elapsed_s_at(self._now[1])
            if self.first_plan is None:
                self.first_plan = plan
            self.plans.append(plan)
        self._record(activation.slot, plan, missed=missed, used=usable)
        return True

    def _late_done(self, plan: Plan) -> None:
        if plan_is_usable(plan):
            self._last_solved = plan

    # -- the safety net (ControllerSettings.safety_net) ---------------------------------------
    @property
    def in_fallback(self) -> bool:
        """The fallback steers and brakes: no plan the car is on."""
        return self._fallback_reason is not None

    def _safety_event(self, kind: str, plan_id: int, reason: str) -> None:
        time_s, s = self._now[0], self._now[1]
        self.safety_events.append(SafetyEvent(time_s, s, kind, plan_id, reason))
        log.info("safety net at s=%.2f m, t=%.3f s: %s (plan %d): %s", s, time_s, kind, plan_id,
                 reason)

    def _departure(self, plan: Plan, elapsed_s: float) -> str | None:
        _, s, e, sigma, speed = self._now
        return plan_departure(self.settings.monitor, plan, s, e, sigma, speed, elapsed_s)

    def _best_effort_acceptable(self, plan: Plan) -> bool:
        policy = self.settings.best_effort_plans
        if policy not in ("start_only", "all", "none"):
            raise ValueError(f"best_effort_plans {policy!r}: expected 'start_only', 'all' or "
                             "'none'")
        if policy == "start_only":
            beyond = violation_beyond_start(plan)
            if beyond > self.settings.monitor.bound_tolerance_m:
                log.info("best-effort plan %d at s=%.1f not used: (12c) violated by %.2f m "
                         "beyond what its start forces", plan.plan_id, plan.start_s_m, beyond)
                return False
        return policy != "none"

    def _friction_available(self, plan: Plan) -> bool:
        """``friction_excess``: a plan that needs more friction than mu_hat allows is refused
        (a ``friction_refused`` safety event) while the reference in use still clears the
        road and the obstacle as known now."""
        excess = self.settings.friction_excess
        mu_hat = self.settings.planner.mu_hat
        if excess is None or plan.mu <= mu_hat * (1.0 + excess):
            return True
        reference = self.active
        if reference is not None and self.road is not None:
            time_s, s, e = self._now[:3]
            _, emin, emax = drivable_bounds(self.road, self.obstacle, reference.s_nodes, time_s)
            # refusal_from_car: a reference that itself needs more than mu_hat is one the
            # car lags; whether it still clears is judged from where the car is, exactly
            from_car = self.settings.refusal_from_car and reference.plan_id > 0 and \
                reference.mu > mu_hat * (1.0 + excess) and self.obstacle is not None and \
                s < self.obstacle.to_s_m and plan.mu <= self._tyre_lateral_peak_mu()
            tolerance = 0.0 if from_car else self.settings.monitor.bound_tolerance_m
            if reference_blocked(reference, emin, emax, s, e, tolerance, from_car):
                log.info("plan %d needs mu %.3f > mu_hat %.3f, taken: the reference in use "
                         "(plan %d) is blocked", plan.plan_id, plan.mu, mu_hat,
                         reference.plan_id)
                return True
        self._safety_event("friction_refused", plan.plan_id,
                           f"the plan needs mu {plan.mu:.3f} > mu_hat {mu_hat:.3f} "
                           f"(+{100 * excess:g} %)")
        return False

    def _tyre_lateral_peak_mu(self) -> float:
        """The plan friction mu (11) at which a plan's lateral acceleration alone reaches the
        tyres' lateral peak: (12f) a_perp = mu g / k = muy g, so mu = k max(muy) (Table 2's
        muy as the follower assumes them; 1.54 for ``robust``)."""
        return self.settings.planner.k * max(self.settings.follower.muy)

    def _car_on_new_plan(self, plan: Plan) -> bool:
        """A new plan becomes active only if the car is on it at its start."""
        reason = self._departure(plan, 0.0)
        if reason is None:
            if self._fallback_reason is not None:
                self._safety_event("plan_resumed", plan.plan_id, "the car is on the new plan")
                self._fallback_reason = None
            return True
        self._safety_event("not_on_new_plan", plan.plan_id, reason)
        return False

    def _without_plan(self) -> bool:
        """Drop the active solved plan once the car has left it or passed its end, and the
        straight braking of detection once no plan has become active where a late first plan
        would still have been taken (two replanning distances); True while there is no plan
        to follow (the fallback's turn)."""
        plan = self.active
        if self._fallback_reason is None and plan is not None:
            time_s, s = self._now[0], self._now[1]
            kind = reason = None
            if plan.plan_id > 0 and s > plan.end_s_m:
                kind, reason = "past_last_plan", f"past the plan's end at {plan.end_s_m:.1f} m"
            elif plan.plan_id > 0:
                kind, reason = "plan_left", self._departure(plan, time_s - self._active_since_s)
            elif plan.status == "braking" and \
                    s > plan.start_s_m + 2 * self.settings.planner.replan_distance_m:
                kind, reason = "past_last_plan", f"no plan since the braking from " \
                    f"{plan.start_s_m:.1f} m"
            elif self.road is not None:  # braking along the path (detection, hand-over)
                kind, reason = "off_road", self._braking_leaves_road()
            if reason is not None:
                self._safety_event(kind, plan.plan_id, reason)
                self._fallback_reason = reason
                self.active = None
        return self._fallback_reason is not None

    def _braking_leaves_road(self) -> str | None:
        """Braking along the path (theta_s = 180 deg) slows the car along the road only: its
        lateral speed v sin(sigma) stays until it stops, after v^2 sin(sigma) cos(sigma) /
        (mu_hat g) more of e. Why the car would leave the road that way (None: it stays on)."""
        _, _, e, sigma, speed = self._now
        p = self.settings.planner
        drift = speed**2 * math.sin(sigma) * math.cos(sigma) / (p.mu_hat * p.gravity_mps2)
        ahead = e + drift
        tol = self.settings.monitor.bound_tolerance_m
        if max(self.road.emin_m - e, e - self.road.emax_m) > tol:
            return f"e {e:.2f} m off the road while braking along the path"
        if max(self.road.emin_m - ahead, ahead - self.road.emax_m) > tol:
            return (f"braking along the path would stop at e {ahead:.2f} m, off the road "
                    f"(sigma {math.degrees(sigma):.0f} deg at {speed:.1f} m/s)")
        return None

    def _fallback_reference(self, time_s: float) -> tuple[float, float, float]:
        """The fallback's (av, a_perp, sigma) from the road and obstacle as known now: the
        lateral target lies inside the drivable area over the next ``lookahead_s`` of travel
        (the road's own width where the obstacle leaves no room)."""
        _, s, e, sigma, speed = self._now
        fb, road = self.settings.fallback, self.road
        if road is None:
            return fallback_reference(fb, self.settings.planner, e, sigma, speed, 0.0,
                                      -math.inf, math.inf)
        ahead = s + np.linspace(0.0, max(1.0, speed * fb.lookahead_s), 6)
        _, emin, emax = drivable_bounds(road, self.obstacle, ahead, time_s)
        low, high = float(np.max(emin)), float(np.min(emax))
        if low >= high:
            low, high = road.emin_m, road.emax_m
        # past an edge with the velocity's angle to the path pointing further out
        moving_off_road = (e > road.emax_m and sigma > 0.0) or (e < road.emin_m and sigma < 0.0)
        return fallback_reference(fb, self.settings.planner, e, sigma, speed,
                                  road.kappa_at(s), low, high, moving_off_road)

    def friction_report(self) -> dict:
        """The friction estimate's part of a run summary (``ControllerSettings.
        friction_estimate``)."""
        estimator = self.friction
        return {"mu_hat_initial": estimator.initial_mu_hat, "mu_hat_final": estimator.mu_hat,
                "friction_share": estimator.friction_share, "in_use": estimator.in_use,
                "changes": [{"time_s": ev.time_s, "s_m": s_m, "friction_share":
                             ev.friction_share, "mu_hat": ev.mu_hat}
                            for ev, s_m in zip(estimator.events, self._friction_s_m)]}

    def safety_summary(self) -> dict:
        """The safety net's part of a run summary."""
        events = self.safety_events
        first = next((ev for ev in events
                      if ev.kind in ("plan_left", "past_last_plan", "off_road")), None)
        return {
            "plans_left": sum(1 for ev in events if ev.kind == "plan_left"),
            "plans_refused": sum(1 for ev in events
                                 if ev.kind in ("not_on_new_plan", "friction_refused")),
            "fallback_engaged": first is not None,
            "fallback_first": None if first is None else
            {"time_s": first.time_s, "s_m": first.s_m, "kind": first.kind,
             "plan_id": first.plan_id, "reason": first.reason},
            "in_fallback_at_end": self.in_fallback,
        }

    # -- the 1 kHz step ------------------------------------------------------------------------
    def step(self, time_ns: int, s: float, e: float, meas: Measurement, dt_s: float
             ) -> FollowerOutput:
        time_s = time_ns * 1e-9
        speed = math.hypot(meas.vx, meas.vy)
        if self.friction is not None and meas.omega is not None:
            fo = self.settings.follower
            torque = None if self.last_output is None else self.last_output.brake_torque_nm
            estimate = self.friction.update(time_ns, meas.vx, meas.vy, meas.r, meas.delta,
                                            meas.omega, meas.alpha, meas.fz, torque,
                                            fo.wheel_radius_m, fo.lx_m, fo.ly_m)
            if estimate is not None:
                event = self.friction.events[-1]
                log.info("friction estimate at s=%.2f m, t=%.3f s: the road has %.3f of the dry "
                         "road's friction (%d wheel samples); mu_hat %.3f -> %.3f", s, time_s,
                         event.friction_share, event.samples, event.mu_hat_before, estimate)
                self._friction_s_m.append(s)
                self._use_mu_hat(estimate, s, speed)
        p = self.settings.planner
        self._now = (time_s, s, e, velocity_angle(meas.dpsi, meas.vx, meas.vy), speed)
        aeb = self.settings.kind == "aeb"
        if aeb and self.obstacle is not None and self.active is None:
            self.active = braking_plan(s, speed, p, plan_id=0, status="aeb_braking")
        if self.road is not None and self.obstacle is not None and \
                not self.schedule.handed_over and not aeb:
            detected = self.schedule.detect(s)
            if detected:  # the first 2 m are straight-line braking
                self.active = braking_plan(s, speed, p, plan_id=0)
                if self.settings.kind == "robust":
                    self._robust_detection(s, e, self._now[3], time_ns, speed)
            activated = self._activate(s)
            execution = self.settings.execution
            if self._deferred_trigger is None and \
                    self.schedule.trigger_due(s, solver_busy=self.solves.busy()):
                trigger = (s, np.array([e, self._now[3], speed**2]), time_ns, speed,
                           self.active, self.road, self.obstacle)
                if execution.defer_trigger:
                    self._deferred_trigger = trigger
                    # real time: not on the step that took a plan, nor on the detection's
                    # (ExecutionSettings)
                    self._trigger_waits_a_step = (activated or detected) and \
                        execution.deadline and execution.trigger_after_activation_step
                else:
                    self._trigger(*trigger)
        # robust braking alone follows its straight-line braking as aeb does (no fallback)
        if self.settings.safety_net and not aeb and not self._braking_alone and \
                self._without_plan():
            av, a_perp, sigma_ref = self._fallback_reference(time_s)
        else:
            plan = self.active
            if plan is None or s > plan.end_s_m:
                plan = braking_plan(s, speed, p, status="braking")
                if self.active is not None:
                    self.active = plan
            av, a_perp, sigma_ref = plan.reference_at(s)
            omega = self.settings.path_feedback_radps
            if omega and plan.plan_id > 0:  # a solved plan: it has a path
                e_plan, sigma_plan, _ = plan.state_at(s)
                a_perp = path_feedback(a_perp, e_plan - e, sigma_plan - self._now[3], speed,
                                       omega, p.mu_hat * p.gravity_mps2 / p.k)
        self.last_reference = (av, a_perp, sigma_ref)
        out = follower_step(self.settings.follower, self.follower_state, meas, av, a_perp,
                            sigma_ref, dt_s)
        hold = self.settings.handover_hold_steering and self.schedule.handed_over
        if aeb or self._braking_alone or hold:
            out.steer_rate_radps = 0.0  # brakes only: the steering wheel stays where it is
        slip = self.settings.wheel_slip
        if slip is not None and meas.omega is not None:
            fo = self.settings.follower
            out.brake_torque_nm = limit_wheel_slip(
                slip, out.brake_torque_nm, meas.omega, meas.vx, meas.vy, meas.r, meas.delta,
                fo.wheel_radius_m, fo.lx_m, fo.ly_m)
            # the yaw-moment estimate (25b) of the next step takes the torques commanded
            self.follower_state.brake_torque_nm = list(out.brake_torque_nm)
        self.last_output = out
        return out

    def _braking_alone_stops_in(self, speed: float) -> float:
        """``robust``: the distance braking alone takes to stop from ``speed``, at the
        follower's own deceleration (gamma_T of its tyres' mean mux) after
        ``robust_brake_delay_s``."""
        st, initial = self.settings, self._initial_settings
        fo = initial.follower
        deceleration = fo.gamma_t * (sum(fo.mux) / len(fo.mux)) * fo.gravity_mps2
        if st.planner.mu_hat != initial.planner.mu_hat:  # lowered by the friction estimate
            deceleration *= st.planner.mu_hat / initial.planner.mu_hat
        return speed * st.robust_brake_delay_s + speed**2 / (2 * deceleration)

    def _robust_detection(self, s: float, e: float, sigma: float, time_ns: int,
                          speed: float) -> None:
        """``robust`` at detection: brake as ``aeb`` does when that alone stops the car short of
        the obstacle (never worse than braking); else solve the first plan from here and now,
        so that the swerve starts at once (the 2 m of straight braking cost 0.1-0.26 m of
        lateral offset at the moose: README, why the car lags its plans)."""
        st = self.settings
        stopping_m = self._braking_alone_stops_in(speed)
        if s + stopping_m <= self.obstacle.from_s_m:
            log.info("robust: braking alone stops in %.1f m, %.1f m short of the obstacle",
                     stopping_m, self.obstacle.from_s_m - s - stopping_m)
            self._braking_alone = True
            self.schedule.hand_over_now()  # no planning
            return
        if st.execution.deadline:
            return  # in real time a plan needs its solve time: the paper's schedule
        start_state = np.array([e, sigma, speed**2])
        kappa, emin, emax = self._problem(s, start_state, time_ns * 1e-9)
        self._solve = self.solves.solve_inline(s, start_state, kappa, emin, emax, previous=None)
        # activated at once by _activate, recorded like any plan
        self.schedule.schedule_at_detection(s, time_ns, speed)

    def after_output(self) -> None:
        """With ``ExecutionSettings.defer_trigger``: start the plan that this step's sample
        triggered; in real time, when this step took a plan or detected the obstacle, after
        the next step's output instead (``ExecutionSettings.trigger_after_activation_step``)."""
        if self._trigger_waits_a_step:
            self._trigger_waits_a_step = False
            return
        trigger, self._deferred_trigger = self._deferred_trigger, None
        if trigger is not None:
            self._trigger(*trigger)
