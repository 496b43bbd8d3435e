"""The replanning schedule: when a plan is triggered, for which start, and when it becomes active.

Pure: driven by the distance along the road s and the simulation time in integer nanoseconds;
no threads, no clock, no planner. How a solve runs (at the trigger, on a worker, against a
deadline) is ``ecu/execution.py``; the controller (``ecu/controller.py``) joins the two.

docs/controller.md, the replanning schedule (the paper's Section 3.2), and docs/bus.md, the two
timing modes:

- the obstacle is detected at the first sample with an obstacle known (the paper: s = 0,
  t = 0); for the first ``replan_distance_m`` (2 m) the car brakes straight, and the first plan
  is for the start ss = s0 + 2;
- a plan for the start ss is triggered while the car drives the 2 m before ss (at ss - 2), and
  becomes active when the car reaches ss; the next one is triggered there, for ss + 2;
- its budget is the time to drive those 2 m at the speed of the trigger; a solve longer than
  that is reported as missed;
- with ``deadline`` (real time) a plan not ready when the car reaches ss is missed: the
  previous plan stays in use, as in the paper, and the late plan is still taken once ready if
  the car has not reached the next start (ss + 2), counted as missed either way; without it
  (lockstep, in process) the plan is waited for at ss: plan timing is simulated;
- a trigger that comes late (the previous late plan held the solver) skips the starts the car
  has already passed: they are reported as skipped;
- near standstill (a predicted start speed below ``handover_speed_mps``) the problem cannot be
  solved meaningfully: the schedule hands over to straight-line braking for good.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

LATE_TOLERANCE_M = 0.05
"""With a deadline: a plan taken more than this past its start ss became ready after the car
passed ss (late, counted as missed)."""

MIN_BUDGET_SPEED_MPS = 0.1
"""The budget (the time to drive the replanning distance) is computed at no less than this
speed."""


@dataclass(frozen=True)
class PlanSlot:
    """One plan's place in the schedule: where it starts, when it was triggered, its budget."""

    start_s_m: float
    """ss: where the plan becomes active (and its first node)."""
    triggered_s_m: float
    """s at the trigger (ss - 2 on time; later after a late plan)."""
    triggered_time_ns: int
    """Simulation time of the trigger."""
    budget_s: float
    """The time to drive the replanning distance at the speed of the trigger."""

    @property
    def triggered_time_s(self) -> float:
        return self.triggered_time_ns * 1e-9

    def missed(self, solve_s: float, late: bool) -> bool:
        """A plan that became ready after the car passed its start, or whose solve took longer
        than its budget."""
        return late or solve_s > self.budget_s


class Outcome(enum.Enum):
    """What becomes of the pending plan at a sample past its start."""

    WAIT = "wait"
    """Deadline, not ready, the car before the next start: the previous plan stays in use."""
    MISSED = "missed"
    """Deadline, not ready when the car reached the next start: given up (counted as missed;
    the previous plan stays in use)."""
    ON_TIME = "on_time"
    """Taken: ready at its start (or waited for, without a deadline)."""
    LATE = "late"
    """Deadline: taken, but it became ready after the car passed its start (counted as
    missed)."""


@dataclass(frozen=True)
class Activation:
    """The pending plan's slot and what becomes of it now."""

    slot: PlanSlot
    outcome: Outcome

    @property
    def taken(self) -> bool:
        return self.outcome in (Outcome.ON_TIME, Outcome.LATE)


@dataclass(frozen=True)
class PlanStart:
    """A trigger's start ss, and the grid starts it skipped because the car had passed them."""

    start_s_m: float
    skipped_s_m: tuple[float, ...] = ()


class ReplanSchedule:
    """Which plan is triggered when, and when it becomes active (module docstring)."""

    def __init__(self, replan_distance_m: float, handover_speed_mps: float,
                 deadline: bool = False) -> None:
        self.replan_distance_m = replan_distance_m
        """The paper's 2 m between plan starts (``PlannerParams.replan_distance_m``)."""
        self.handover_speed_mps = handover_speed_mps
        """Below this predicted start speed, no more plans: braking (near standstill)."""
        self.deadline = deadline
        """A plan not ready at its start is missed (real time); False: it is waited for."""
        self.next_trigger_s: float | None = None
        """Where the next plan is triggered (None: no obstacle detected yet)."""
        self.pending: PlanSlot | None = None
        """The plan triggered and not yet active, missed or given up."""
        self.handed_over = False
        """No more plans: straight-line braking to standstill."""

    @property
    def detected(self) -> bool:
        return self.next_trigger_s is not None

    def detect(self, s: float) -> bool:
        """The first sample with an obstacle known: True once, at detection, where the 2 m of
        straight-line braking begin and the first plan is triggered."""
        if self.next_trigger_s is not None:
            return False
        self.next_trigger_s = s
        return True

    def budget_s(self, speed_mps: float) -> float:
        """The time to drive the replanning distance at ``speed_mps``."""
        return self.replan_distance_m / max(speed_mps, MIN_BUDGET_SPEED_MPS)

    def trigger_due(self, s: float, solver_busy: bool = False) -> bool:
        """A plan is to be triggered at s: no plan pending, the trigger point reached, not
        handed over, and the solver free (a late plan may still hold it)."""
        return (self.pending is None and self.next_trigger_s is not None
                and s >= self.next_trigger_s and not self.handed_over and not solver_busy)

    def next_start(self, s: float) -> PlanStart:
        """The start ss of the plan triggered at s: the next start on the 2 m grid that the car
        has not reached yet (after a late plan the trigger may come later than its grid point,
        and a start already passed is skipped)."""
        d = self.replan_distance_m
        steps = math.floor((s - self.next_trigger_s) / d + 1e-9)
        skipped: tuple[float, ...] = ()
        if steps > 0:
            skipped = tuple(self.next_trigger_s + (k + 1) * d for k in range(steps))
            self.next_trigger_s += steps * d
        return PlanStart(self.next_trigger_s + d, skipped)

    def hand_over(self, start_speed_mps: float) -> bool:
        """Near standstill: True (and no more plans) when the predicted start speed is below
        ``handover_speed_mps``."""
        if start_speed_mps < self.handover_speed_mps:
            self.handed_over = True
        return self.handed_over

    def hand_over_now(self) -> None:
        """No plans at all from here (``robust``: braking alone stops the car in time)."""
        self.handed_over = True

    def schedule(self, start_s_m: float, s: float, time_ns: int, speed_mps: float) -> PlanSlot:
        """The plan for ``start_s_m``, triggered at s, is pending; the next one is triggered
        when the car reaches ``start_s_m``."""
        slot = PlanSlot(start_s_m, s, time_ns, self.budget_s(speed_mps))
        self.pending = slot
        self.next_trigger_s = start_s_m
        return slot

    def schedule_at_detection(self, s: float, time_ns: int, speed_mps: float) -> PlanSlot:
        """``robust``: a plan that starts here and now, active at once; the grid of triggers
        stays where detection put it."""
        slot = PlanSlot(s, s, time_ns, self.budget_s(speed_mps))
        self.pending = slot
        return slot

    def due(self, s: float) -> bool:
        """The car has reached the start of the pending plan: ``activation`` decides its fate."""
        return self.pending is not None and s >= self.pending.start_s_m

    def activation(self, s: float, ready: bool) -> Activation | None:
        """What becomes of the pending plan at s (None: none pending, or the car before its
        start). ``ready``: its solve is done (ignored without a deadline, where the plan is
        waited for). Every outcome but ``WAIT`` ends the pending plan."""
        slot = self.pending
        if slot is None or s < slot.start_s_m:
            return None
        if not self.deadline:
            outcome = Outcome.ON_TIME
        elif not ready:
            if s < slot.start_s_m + self.replan_distance_m:
                return Activation(slot, Outcome.WAIT)
            outcome = Outcome.MISSED
        else:
            late = s > slot.start_s_m + LATE_TOLERANCE_M
            outcome = Outcome.LATE if late else Outcome.ON_TIME
        self.pending = None
        return Activation(slot, outcome)
