"""The ECU's controller: the replanning schedule around the motion planner, and the follower.

Pure with respect to time: every call gets the simulation time (integer nanoseconds) and the
vehicle sample; the only clock read is the planner's measurement of its own solve time.

Schedule (docs/controller.md, the replanning schedule; the paper's Section 3.2):
- the obstacle is detected at the first sample with an obstacle known (the paper: s = 0, t = 0);
- for the first 2 m: straight-line maximum braking; the first plan, for start s0 + 2, is solved
  from a start state predicted with maximum straight-line braking;
- while the car drives the 2 m before a plan's start ss, that plan is solved from a start state
  predicted with (8) and the active plan's inputs; it becomes active when the car reaches ss;
- ``synchronous`` (lockstep and the in-process runner): the solve happens at the trigger and the
  plan is used at ss whatever its measured time; a solve longer than the budget (the time to
  drive 2 m) is reported as missed. Otherwise (real time) the solve runs on a worker (a thread
  or a planner process, ``planner_worker``) and a plan not ready at ss is missed: the previous plan
  stays in use, as in the paper, until the late plan is ready (taken if the car has not yet
  reached the next start, still counted as missed);
- a plan that fails leaves the previous one in use; past the end of every plan, braking;
- near standstill (predicted start speed below ``handover_speed_mps``) the problem cannot be
  solved meaningfully: hand over to straight-line braking for good.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import os
from dataclasses import dataclass, field

import numpy as np

from .constraints import ObstacleKnowledge, RoadKnowledge, drivable_bounds
from .follower import FollowerOutput, FollowerParams, FollowerState, Measurement, follower_step
from .planner import (MotionPlanner, Plan, PlannerParams, SolverSettings, braking_plan,
                      predict_start_state)
from .safety import (FallbackParams, PlanMonitorParams, fallback_reference, plan_departure,
                     velocity_angle, violation_beyond_start)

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
    synchronous: bool = True
    """Solve at the trigger in the caller's thread (deterministic); False: worker thread."""
    overlap_solve: bool = False
    """Synchronous only: solve on a worker thread while the steps go on, and wait for the plan
    at its start ss. The same plans become active at the same samples as when solving at the
    trigger (the problem is fixed at the trigger), but the solve hides behind the 2 m of steps
    before ss instead of stopping them (lockstep over a bus runs that much faster)."""
    predictive_obstacle: bool = False
    """Move the observed obstacle edge to where it will be when the car gets there (off: the
    paper uses the observed position at planning time)."""
    planner_worker: str = "thread"
    """Where a worker solves (real time, or ``overlap_solve``): ``thread`` in this process, or
    ``process``: a separate process with its own planner, built from ``planner`` and
    ``solver`` (the ``planner`` given to the Controller then only places the nodes). A thread shares the GIL, and the
    planner's Python and argument conversion around each solve (about 1 ms in pieces of
    0.2-0.4 ms) then delays the 1 kHz loop; a process costs one start (about 1 s) and the
    pickling of each problem and plan (tens of microseconds)."""
    defer_trigger: bool = True
    """Start a plan (predict its start state, bound the problem, hand it to the worker) only in
    ``after_output``, which the caller makes once the command is out (the ECU: on the bus):
    a trigger then does not delay that tick's command. The same plans either way (a plan
    starts 2 m later); only the hand-over to braking near standstill, decided at a trigger,
    takes effect one step later. False: the trigger runs inside ``step``."""
    planner_thread_nice: int = 0
    """Real time: nice value of the planner's worker thread (the loop itself runs SCHED_FIFO or
    at a negative nice where permitted; a positive value here starves the planner whenever
    another process wants the CPU)."""
    handover_speed_mps: float = 3.0
    """Below this predicted start speed, stop planning and brake straight (near standstill)."""
    kind: str = "paper"
    """Which controller: ``paper`` (the planner and follower of docs/controller.md);
    ``aeb``: the baseline every new car has, straight-line braking at the friction limit from
    detection through the same follower (av = -mu_hat g, a_perp = 0: theta_s = 180 deg, step
    10's brake torques), never planning and never steering (steering rate 0); ``robust``: the
    paper's planner and follower with two changes (docs/controller.md): where braking alone stops
    the car short of the obstacle (after ``robust_brake_delay_s``, at the follower's own
    deceleration at the limit) it does what ``aeb`` does, never worse than that; otherwise, when
    solving at the
    trigger (``synchronous``), the first plan starts at detection from the measured state
    instead of after 2 m of straight braking."""
    robust_brake_delay_s: float = 0.05
    """``robust``: the time braking takes to build up (the follower's filters, the tyres'
    slip), driven at the detection speed before the deceleration the follower commands at the
    limit, gamma_T mux g (38d), counts (measured: the straight-line braking from 70 km/h stops
    0.76 m, 39 ms, later than that deceleration alone says)."""
    safety_net: bool = True
    """``paper`` only, beyond the paper (``ecu/safety.py``): a solved plan is used only while
    the car is on it (``monitor``: e, sigma, speed, and the schedule (7), checked every step
    and when the plan becomes active); without one (dropped, or past the end of the last
    plan) the follower gets the fallback's reference, which brakes at the friction limit and
    steers to hold the road until a new plan that the car is on becomes active, or the car
    stops. The paper's four runs never leave their plans: unchanged. False: the paper's
    schedule alone (a failed plan leaves the previous one in use; past its end, braking along
    the path)."""
    monitor: PlanMonitorParams = PlanMonitorParams()
    """With ``safety_net``: when the car has left its plan."""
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
    at its start), ``past_last_plan`` (past the end of the last plan), ``off_road`` (off the
    road while braking along the path), ``plan_resumed``."""
    plan_id: int
    reason: str


@dataclass
class _Pending:
    start_s_m: float
    triggered_s_m: float
    triggered_time_s: float
    budget_s: float
    plan: Plan | None = None
    future: concurrent.futures.Future | None = None


def plan_is_usable(plan: Plan) -> bool:
    """A converged plan, or one whose solver stalled at an iterate feasible to 1e-6."""
    if plan.success:
        return True
    return plan.status in _NEAR_CONVERGED and plan.max_violation <= _FEASIBILITY_TOL


def _planner_thread_init(nice: int) -> None:
    """The planner's worker thread: normal scheduling (it inherits the loop's real-time policy
    otherwise), so the 1 kHz loop always preempts a solve; a late plan is covered by the
    previous one, a late command by nothing."""
    from bus_tools.host.realtime import normal_priority
    normal_priority(nice)


_WORKER_PLANNER: MotionPlanner | None = None


def _planner_process_init(nice: int, params: PlannerParams, solver: SolverSettings) -> None:
    """A planner process: normal scheduling, its own planner, built and warmed up once. It
    dies with the ECU (which may be killed, or stop dead by fault injection) and leaves Ctrl-C
    to the ECU, which shuts it down."""
    global _WORKER_PLANNER
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the pool's own EOF handling remains
        log.debug("no PR_SET_PDEATHSIG for the planner process", exc_info=True)
    if os.getppid() == 1:  # the ECU died before prctl took effect
        os._exit(1)
    _planner_thread_init(nice)
    _WORKER_PLANNER = MotionPlanner(params, solver)
    _WORKER_PLANNER.warm_up()


def _solve_in_process(start_s, start_state, kappa, emin, emax, previous):
    return _WORKER_PLANNER.solve(start_s, start_state, kappa, emin, emax, previous=previous)


def _ready_in_process() -> bool:
    return _WORKER_PLANNER is not None


class Controller:
    """Planner schedule plus follower. ``step`` is called on every state sample."""

    def __init__(self, settings: ControllerSettings = ControllerSettings(),
                 planner: MotionPlanner | None = None) -> None:
        self.settings = settings
        self.planner = planner or MotionPlanner(settings.planner, settings.solver)
        self.follower_state = FollowerState()
        self.road: RoadKnowledge | None = None
        self.obstacle: ObstacleKnowledge | None = None
        self.active: Plan | None = None
        self.first_plan: Plan | None = None
        self.plans: list[Plan] = []
        self.records: list[PlanRecord] = []
        self._pending: _Pending | None = None
        self._next_trigger_s: float | None = None
        self._last_solved: Plan | None = None
        self._handed_over = False
        self._braking_alone = False  # robust: braking alone stops the car short of the obstacle
        self._worker_future: concurrent.futures.Future | None = None
        self._deferred_trigger: tuple | None = None
        threaded = not settings.synchronous or settings.overlap_solve
        self._executor: concurrent.futures.Executor | None = None
        self._solve_fn = self.planner.solve
        if threaded and settings.planner_worker == "process":
            import multiprocessing
            # spawn, not fork: the node may run threads (the recorder's) that fork would copy
            # in whatever state they are
            self._executor = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=multiprocessing.get_context("spawn"),
                initializer=_planner_process_init,
                initargs=(settings.planner_thread_nice, settings.planner, settings.solver))
            self._solve_fn = _solve_in_process
            # start it and wait for its planner now, not at the first trigger
            if not self._executor.submit(_ready_in_process).result(timeout=300):
                raise RuntimeError("the planner process did not build its planner")
        elif threaded:
            if settings.planner_worker != "thread":
                raise ValueError(f"planner_worker {settings.planner_worker!r}: expected "
                                 "'thread' or 'process'")
            self._executor = concurrent.futures.ThreadPoolExecutor(
                1, thread_name_prefix="planner", initializer=_planner_thread_init,
                initargs=(settings.planner_thread_nice,))
            self._executor.submit(lambda: None).result()  # the thread exists before the clock
        self.last_output: FollowerOutput | None = None
        self.last_reference: tuple[float, float, float] = (0.0, 0.0, 0.0)
        # the safety net (ControllerSettings.safety_net)
        self.safety_events: list[SafetyEvent] = []
        self._fallback_reason: str | None = None
        self._active_since_s = 0.0
        self._now = (0.0, 0.0, 0.0, 0.0, 0.0)  # time, s, e, sigma, speed of this step

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    # -- knowledge -----------------------------------------------------------------------------
    def set_road(self, road: RoadKnowledge) -> None:
        self.road = road

    def set_obstacle(self, obstacle: ObstacleKnowledge | None) -> None:
        self.obstacle = obstacle

    @property
    def handed_over(self) -> bool:
        return self._handed_over

    # -- planning ------------------------------------------------------------------------------
    def _problem(self, start_s: float, start_state: np.ndarray, time_s: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """kappa, emin, emax at the nodes, from what is known now (in the caller's thread: a
        worker must not see road or obstacle updates that arrive while it solves)."""
        nodes = self.planner.node_positions(start_s)
        node_times = None
        if self.settings.predictive_obstacle:
            speed = math.sqrt(max(start_state[2], 1.0))
            node_times = (time_s + (nodes - nodes[0]) / speed
                          + self.settings.planner.replan_distance_m / speed)
        return drivable_bounds(self.road, self.obstacle, nodes, time_s, node_times,
                               self.settings.predictive_obstacle)

    def _trigger(self, s: float, state_now: np.ndarray, time_s: float, speed: float) -> None:
        p = self.settings.planner
        # the next start on the 2 m grid that the car has not reached yet: after a late plan the
        # trigger may come later than its grid point, and a start already passed is skipped
        steps = math.floor((s - self._next_trigger_s) / p.replan_distance_m + 1e-9)
        if steps > 0:
            for k in range(steps):
                skipped = self._next_trigger_s + (k + 1) * p.replan_distance_m
                self.records.append(PlanRecord(-1, skipped, s, time_s, math.nan, -1,
                                               "skipped_solver_busy", False, math.nan, math.nan,
                                               math.nan, True, False))
            self._next_trigger_s += steps * p.replan_distance_m
        start_s = self._next_trigger_s + p.replan_distance_m
        reference_plan = self.active if self.active is not None else braking_plan(s, speed, p)
        start_state = predict_start_state(p, reference_plan, self.road.kappa_at, s, state_now,
                                          start_s)
        start_speed = math.sqrt(max(start_state[2], 0.0))
        if start_speed < self.settings.handover_speed_mps:
            log.info("predicted start speed %.2f m/s < %.2f m/s at s=%.1f: handing over to "
                     "straight-line braking", start_speed, self.settings.handover_speed_mps,
                     start_s)
            self._handed_over = True
            self.active = braking_plan(s, speed, p, status="handover_braking")
            return
        budget = p.replan_distance_m / max(speed, 0.1)
        pending = _Pending(start_s, s, time_s, budget)
        previous = self._last_solved
        kappa, emin, emax = self._problem(start_s, start_state, time_s)
        if self._executor is None:
            pending.plan = self.planner.solve(start_s, start_state, kappa, emin, emax,
                                              previous=previous)
        else:
            pending.future = self._executor.submit(self._solve_fn, start_s, start_state,
                                                   kappa, emin, emax, previous)
            self._worker_future = pending.future
        self._pending = pending
        self._next_trigger_s = start_s

    def _record(self, pending: _Pending, plan: Plan | None, missed: bool, used: bool) -> None:
        budget_ms = pending.budget_s * 1e3
        if plan is None:
            self.records.append(PlanRecord(-1, pending.start_s_m, pending.triggered_s_m,
                                           pending.triggered_time_s, math.nan, -1, "late",
                                           False, math.nan, math.nan, budget_ms, True, False))
            return
        self.records.append(PlanRecord(
            plan.plan_id, plan.start_s_m, pending.triggered_s_m, pending.triggered_time_s,
            plan.solve_s * 1e3, plan.iterations, plan.status, plan_is_usable(plan),
            plan.mu, plan.objective, budget_ms, missed, used))

    def _activate(self, s: float) -> None:
        pending = self._pending
        if pending is None or s < pending.start_s_m:
            return
        plan = pending.plan
        late = False
        if plan is None and pending.future is not None and self.settings.synchronous:
            plan = pending.future.result()  # overlap_solve: wait, as if solved at the trigger
        elif plan is None and pending.future is not None:
            if not pending.future.done():
                # not ready at its start: the previous plan stays in use (the paper). The late
                # plan is still taken once it is ready, as long as the car has not reached the
                # next start; it counts as missed either way.
                if s < pending.start_s_m + self.settings.planner.replan_distance_m:
                    return
                self._pending = None
                pending.future.add_done_callback(self._late_done)
                self._record(pending, None, missed=True, used=False)
                return
            plan = pending.future.result()
            late = s > pending.start_s_m + 0.05  # it became ready after the car passed ss
        self._pending = None
        usable = plan_is_usable(plan)
        missed = late or plan.solve_s > pending.budget_s
        self._last_solved = plan if usable else self._last_solved
        if usable and plan.best_effort:
            usable = self._best_effort_acceptable(plan)
        if usable and self.settings.safety_net:
            usable = self._car_on_new_plan(plan)
        if usable:
            self.active = plan
            # when the car would have been at the plan's start on the plan's schedule (7):
            # a plan taken late, past its start, is timed from there
            self._active_since_s = self._now[0] - plan.elapsed_s_at(self._now[1])
            if self.first_plan is None:
                self.first_plan = plan
            self.plans.append(plan)
        self._record(pending, plan, missed=missed, used=usable)

    def _late_done(self, future: concurrent.futures.Future) -> None:
        try:
            plan = future.result()
        except Exception:  # noqa: BLE001 - a failed late plan is only logged
            log.exception("late plan failed")
            return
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
        fb = self.settings.fallback
        if self.road is None:
            return fallback_reference(fb, self.settings.planner, e, sigma, speed, 0.0,
                                      -math.inf, math.inf)
        ahead = s + np.linspace(0.0, max(1.0, speed * fb.lookahead_s), 6)
        _, emin, emax = drivable_bounds(self.road, self.obstacle, ahead, time_s)
        low, high = float(np.max(emin)), float(np.min(emax))
        if low >= high:
            low, high = self.road.emin_m, self.road.emax_m
        return fallback_reference(fb, self.settings.planner, e, sigma, speed,
                                  self.road.kappa_at(s), low, high)

    def safety_summary(self) -> dict:
        """The safety net's part of a run summary."""
        events = self.safety_events
        first = next((ev for ev in events
                      if ev.kind in ("plan_left", "past_last_plan", "off_road")), None)
        return {
            "plans_left": sum(1 for ev in events if ev.kind == "plan_left"),
            "plans_refused": sum(1 for ev in events if ev.kind == "not_on_new_plan"),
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
        p = self.settings.planner
        self._now = (time_s, s, e, velocity_angle(meas.dpsi, meas.vx, meas.vy), speed)
        aeb = self.settings.kind == "aeb"
        if aeb and self.obstacle is not None and self.active is None:
            self.active = braking_plan(s, speed, p, plan_id=0, status="aeb_braking")
        if self.road is not None and self.obstacle is not None and not self._handed_over \
                and not aeb:
            if self._next_trigger_s is None:
                self._next_trigger_s = s  # detection: the first 2 m are straight-line braking
                self.active = braking_plan(s, speed, p, plan_id=0)
                if self.settings.kind == "robust":
                    self._robust_detection(s, e, self._now[3], time_s, speed)
            self._activate(s)
            worker_busy = self._worker_future is not None and not self._worker_future.done()
            if self._pending is None and s >= self._next_trigger_s and not self._handed_over \
                    and not worker_busy:
                trigger = (s, np.array([e, self._now[3], speed**2]), time_s, speed)
                if self.settings.defer_trigger:
                    self._deferred_trigger = trigger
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
        self.last_reference = (av, a_perp, sigma_ref)
        out = follower_step(self.settings.follower, self.follower_state, meas, av, a_perp,
                            sigma_ref, dt_s)
        if aeb or self._braking_alone:
            out.steer_rate_radps = 0.0  # brakes only: the steering wheel stays where it is
        self.last_output = out
        return out

    def _robust_detection(self, s: float, e: float, sigma: float, time_s: float,
                          speed: float) -> None:
        """``robust`` at detection: brake as ``aeb`` does when that alone stops the car short of
        the obstacle (never worse than braking); else solve the first plan from here and now,
        so that the swerve starts at once (the 2 m of straight braking cost 0.1-0.26 m of
        lateral offset at the moose: README, why the car lags its plans)."""
        st = self.settings
        p = st.planner
        fo = st.follower
        deceleration = fo.gamma_t * (sum(fo.mux) / len(fo.mux)) * fo.gravity_mps2
        stopping_m = speed * st.robust_brake_delay_s + speed**2 / (2 * deceleration)
        if s + stopping_m <= self.obstacle.from_s_m:
            log.info("robust: braking alone stops in %.1f m, %.1f m short of the obstacle",
                     stopping_m, self.obstacle.from_s_m - s - stopping_m)
            self._braking_alone = True
            self._handed_over = True  # no planning
            return
        if not st.synchronous:
            return  # in real time a plan needs its solve time: the paper's schedule
        start_state = np.array([e, sigma, speed**2])
        pending = _Pending(s, s, time_s, p.replan_distance_m / max(speed, 0.1))
        kappa, emin, emax = self._problem(s, start_state, time_s)
        pending.plan = self.planner.solve(s, start_state, kappa, emin, emax, previous=None)
        self._pending = pending  # activated at once by _activate, recorded like any plan

    def after_output(self) -> None:
        """With ``defer_trigger``: start the plan that this step's sample triggered."""
        trigger, self._deferred_trigger = self._deferred_trigger, None
        if trigger is not None:
            self._trigger(*trigger)
