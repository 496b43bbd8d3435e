"""The in-process closed loop: plant <-> controller at 1 kHz, no bus (docs/controller.md).

The ECU side gets only what the bus would give it: the vehicle sample each tick, the road once
and the obstacle observation every ``PERCEPTION_PERIOD_TICKS`` (as the plant's perception frames
do in the HIL). Lockstep semantics: the command computed from the sample of tick k is applied
for the integration of tick k -> k + 1.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from ecu.constraints import ObstacleKnowledge, RoadKnowledge
from ecu.controller import Controller, ControllerSettings
from plant.model import PlantModel
from plant.scenario import Scenario
from plant.world import World

from ..core.summary import PlansSummary, RunSummary
from ..core.tick import PERCEPTION_PERIOD_TICKS
from ..core.trace import IN_PROCESS_FIELDS, Trace, controller_values, vehicle_values

log = logging.getLogger(__name__)


def road_knowledge(scenario: Scenario) -> RoadKnowledge:
    """What the road frames tell the ECU about a scenario's road."""
    return RoadKnowledge(tuple(c.from_s_m for c in scenario.curvature),
                         tuple(c.kappa_per_m for c in scenario.curvature),
                         scenario.road_half_width_m, -scenario.road_half_width_m)


@dataclass
class RunResult:
    run_summary: RunSummary
    trace: Trace
    controller: Controller
    world: World

    @property
    def summary(self) -> dict:
        """The run summary's JSON object (``bus_tools.core.summary``)."""
        return self.run_summary.to_dict()


def plans_summary(records) -> PlansSummary:
    """The planner's record from the controller's plan records."""
    return PlansSummary.of((r.solve_ms for r in records), count=len(records),
                           missed=sum(1 for r in records if r.missed),
                           failed=sum(1 for r in records if not r.success and r.plan_id >= 0),
                           iterations=[r.iterations for r in records])


def run_closed_loop(scenario: Scenario, settings: ControllerSettings = ControllerSettings(),
                    until_s_m: float | None = None, max_ticks: int = 20_000,
                    controller: Controller | None = None, keep_trace: bool = True,
                    model: PlantModel | None = None) -> RunResult:
    """Run ``scenario`` to its end with the controller in this process (``model``: a plant
    model to reuse; building one compiles or loads its tick functions, ~0.1 s)."""
    wall_start = time.perf_counter()
    world = World(scenario, model)
    controller = controller or Controller(settings)
    controller.set_road(road_knowledge(scenario))
    trace = Trace(IN_PROCESS_FIELDS)
    dt_s = world.dt_s
    edge = float("nan")
    while not world.finished(until_s_m) and world.tick < max_ticks:
        sample = world.sample()
        if world.tick % PERCEPTION_PERIOD_TICKS == 0:
            obs = world.observe_obstacle()
            if obs is not None:
                edge = obs.edge_m
                controller.set_obstacle(ObstacleKnowledge(obs.from_s_m, obs.to_s_m, obs.edge_m,
                                                          obs.speed_mps,
                                                          obs.measured_tick * dt_s))
        # the sample has every field of ecu.follower.Measurement: one object a tick, not two
        out = controller.step(world.tick * world.tick_ns, sample.s, sample.e, sample, dt_s)
        world.apply(out.steer_rate_radps, out.brake_torque_nm)
        controller.after_output()  # a deferred trigger (ExecutionSettings.defer_trigger)
        if keep_trace:
            plan_id = controller.active.plan_id if controller.active is not None else -1
            trace.append((sample.tick, sample.tick * dt_s, *vehicle_values(sample),
                          out.steer_rate_radps, *out.brake_torque_nm,
                          *controller_values(controller.last_reference, out, plan_id), edge))
        world.advance()
    controller.close()
    summary = RunSummary(
        scenario=scenario.name, mode="in-process", interface="none", channel="none",
        outcome=world.judge.outcome(), plans=plans_summary(controller.records),
        safety=controller.safety_summary(), sim_time_s=world.time_s,
        friction_estimate=(controller.friction_report() if controller.friction is not None
                           else None),
        wall_time_s=time.perf_counter() - wall_start,
        end_reason=world.end_reason or "max_ticks")
    return RunResult(summary, trace, controller, world)
