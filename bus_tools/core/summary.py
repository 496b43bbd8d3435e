"""The run summary: one typed object for every way of running, serialised to the JSON contract.

The in-process loop, the plant node (lockstep or real time) and the launcher (``moose-hil
run``, which adds what only it knows: both processes, the ECU's view, the outputs written)
all build a ``RunSummary``; ``to_dict`` gives the JSON object that ``--summary PATH`` writes
and that the campaign, the bench and the tests read (docs/bus.md, "The tick, the trace and the run summary"). The
contract's keys are at the top level: the scenario and the bus, the judge's outcome
(``Outcome``), ``plans`` (``PlansSummary``), the times and why the run ended. Everything else a
run knows is optional and appears only when that run knows it.
"""

from __future__ import annotations

import statistics
from collections.abc import Iterable
from dataclasses import MISSING, dataclass, field, fields
from typing import Any


@dataclass
class Outcome:
    """The judge's verdict on a run (docs/model.md, "The judge")."""

    v_at_obstacle_kmh: float | None
    """Speed when the centre of mass first reaches the obstacle's start; None when never."""
    reached_obstacle: bool
    """Whether the car reached the obstacle's start at all."""
    min_obstacle_clearance_m: float
    """Minimum over the obstacle's span of the distance to the blocked edge (negative: a
    collision); without an obstacle, the minimum clearance to the road edges."""
    max_abs_e_m: float
    """Largest lateral offset from the centre line."""
    collision: bool
    """The centre of mass entered the blocked part of the road."""
    off_road: bool
    """The centre of mass left the drivable road (|e| beyond the half width)."""
    final_speed_kmh: float
    """Speed at the end of the run."""
    max_body_slip_deg: float
    """Largest body slip angle atan(vy / vx)."""
    off_road_distance_m: float
    """Distance driven with the centre of mass off the road."""
    off_road_time_s: float
    """Time spent with the centre of mass off the road."""
    max_past_edge_m: float
    """How far the centre of mass went beyond a road edge at most (0: never)."""


@dataclass
class PlansSummary:
    """What the planner did during a run (docs/controller.md, "Solving and replanning")."""

    count: int
    """Plans triggered (solved, failed or late)."""
    solve_ms_median: float
    """Median solve time of the plans that were solved or failed."""
    solve_ms_max: float
    """Longest solve time."""
    missed: int
    """Plans not ready at their start (real time), or slower than their budget (lockstep)."""
    failed: int
    """Plans whose solver ended without a usable solution."""
    iterations_median: float | None = None
    """Median solver iterations (known in process; the bus does not carry them)."""

    @classmethod
    def of(cls, solve_ms: Iterable[float], count: int, missed: int, failed: int,
           iterations: Iterable[int] | None = None) -> PlansSummary:
        times = [t for t in solve_ms if t == t]  # NaN: a plan that never ran
        iteration_list = list(iterations) if iterations is not None else None
        return cls(count=count,
                   solve_ms_median=float(statistics.median(times)) if times else 0.0,
                   solve_ms_max=float(max(times)) if times else 0.0,
                   missed=missed, failed=failed,
                   iterations_median=(None if iteration_list is None else
                                      float(statistics.median(iteration_list))
                                      if iteration_list else 0.0))


@dataclass
class RunSummary:
    """One run, whichever way it ran. ``to_dict`` is the JSON contract (the ``--summary`` contract)."""

    scenario: str
    """The scenario's name."""
    mode: str
    """``in-process``, ``lockstep`` or ``realtime``."""
    interface: str
    """The python-can interface of the bus (``none`` in process)."""
    channel: str
    """The bus channel (``none`` in process)."""
    outcome: Outcome
    """The judge's verdict; its fields are top-level keys of the JSON object."""
    plans: PlansSummary
    """The planner's record."""
    sim_time_s: float
    """Simulated time at the end."""
    wall_time_s: float
    """Wall time of the run (the launcher: both processes, start to end)."""
    end_reason: str
    """Why the run ended (the end of the road, stopped, the tick limit, an error)."""
    # --- known to some runs only (absent from the JSON object when None) -------------------
    safety: dict | None = None
    """The ECU's safety net: plans left or refused, the fallback (``Controller.safety_summary``;
    in process, and from the ECU's report in ``moose-hil run``)."""
    friction_estimate: dict | None = None
    """With ``--friction-estimate``: mu_hat at the start and the end, the measured share of the
    dry road's friction, and each change (``Controller.friction_report``)."""
    bus: dict | None = None
    """On a bus: frames sent, received and rejected, timeouts, latencies."""
    timing: dict | None = None
    """On a bus: whether the run's timing can be trusted (``timing.verdict``)."""
    ticks: int | None = None
    """On a bus: ticks integrated."""
    realtime_factor: float | None = None
    """On a bus: simulated over wall time of the scenario clock."""
    fallback_engaged: bool | None = None
    """On a bus: whether the plant's own emergency braking took over."""
    fallback: dict | None = None
    """On a bus: when and why the plant's fallback engaged (written as null when it never
    did, on every run that has ``fallback_engaged``)."""
    status: str | None = None
    """On a bus: how the plant node ended (``finished``, ``error``, ...)."""
    ecu_state: str | None = None
    """On a bus: the ECU's last reported state."""
    scheduling: str | None = None
    """On a bus: how the plant's loop was scheduled (``SCHED_FIFO``, ``nice``, ``normal``)."""
    error: str | None = None
    """Why the run failed, when it did."""
    processes: dict | None = None
    """The launcher: both processes' exit codes."""
    interrupted: bool | None = None
    """The launcher: the run was interrupted (Ctrl-C) and wound down."""
    ecu: dict | None = None
    """The launcher: the ECU node's own account (end reason, safe state, loop timing)."""
    faults: dict | None = None
    """Fault injection: what was asked and what each node applied."""
    recording: str | None = None
    """The launcher: the Rerun recording written."""
    figures: list | None = None
    """The launcher: the figures written."""
    candump: str | None = None
    """The launcher: the candump capture written."""
    logs: list | None = None
    """The launcher: the frame logs written."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys of a summary read back that this version does not know (kept, written again)."""

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {"scenario": self.scenario, "mode": self.mode,
                                "interface": self.interface, "channel": self.channel}
        data.update({f.name: getattr(self.outcome, f.name) for f in fields(Outcome)})
        plans = {f.name: getattr(self.plans, f.name) for f in fields(PlansSummary)}
        if plans["iterations_median"] is None:
            del plans["iterations_median"]
        data["plans"] = plans
        data.update(sim_time_s=self.sim_time_s, wall_time_s=self.wall_time_s,
                    end_reason=self.end_reason)
        for f in fields(self):
            if f.default is MISSING:  # written above (the contract's keys), or ``extra``
                continue
            value = getattr(self, f.name)
            if value is not None or (f.name == "fallback" and self.fallback_engaged is not None):
                data[f.name] = value
        data.update(self.extra)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSummary:
        """A summary read back from its JSON object (unknown keys kept in ``extra``)."""
        rest = dict(data)
        outcome = Outcome(**{f.name: rest.pop(f.name) for f in fields(Outcome)})
        plans = rest.pop("plans")
        known = {f.name for f in fields(cls)} - {"outcome", "plans", "extra"}
        kwargs = {name: rest.pop(name) for name in list(rest) if name in known}
        return cls(outcome=outcome, plans=PlansSummary(**plans), extra=rest, **kwargs)
