"""The in-process closed loop: plant <-> controller at 1 kHz, no bus (issue 3's runner).

The ECU side gets only what the bus would give it: the vehicle sample each tick, the road once
and the obstacle observation every ``perception_period_ticks`` (as the plant's perception frames
do in the HIL). Lockstep semantics: the command computed from the sample of tick k is applied
for the integration of tick k -> k + 1.
"""

from __future__ import annotations

import logging
import statistics
import time
from dataclasses import dataclass, field

import numpy as np

from ecu.constraints import ObstacleKnowledge, RoadKnowledge
from ecu.controller import Controller, ControllerSettings
from ecu.follower import Measurement
from plant.model import PlantModel
from plant.scenario import Scenario
from plant.world import World

log = logging.getLogger(__name__)

PERCEPTION_PERIOD_TICKS = 20
"""The obstacle is observed every 20 ms (the ENV_OBSTACLE frame's cycle in the HIL)."""

TRACE_FIELDS = (
    "tick", "time_s", "s", "e", "dpsi", "vx", "vy", "r", "delta",
    "omega_1", "omega_2", "omega_3", "omega_4", "alpha_1", "alpha_2", "alpha_3", "alpha_4",
    "Fz_1", "Fz_2", "Fz_3", "Fz_4", "vx_dot", "vy_dot",
    "steer_rate", "T_1", "T_2", "T_3", "T_4",
    "av_ref", "a_perp_ref", "sigma_ref", "theta_s", "lambda", "mz_des", "mz_est",
    "alpha_star_r", "alpha_des_r", "alpha_des_1", "alpha_des_2", "plan_id", "obstacle_edge",
)


def road_knowledge(scenario: Scenario) -> RoadKnowledge:
    """What the road frames tell the ECU about a scenario's road."""
    return RoadKnowledge(tuple(c.from_s_m for c in scenario.curvature),
                         tuple(c.kappa_per_m for c in scenario.curvature),
                         scenario.road_half_width_m, -scenario.road_half_width_m)


def measurement_of(sample) -> Measurement:
    return Measurement(dpsi=sample.dpsi, vx=sample.vx, vy=sample.vy, r=sample.r,
                       delta=sample.delta, vx_dot=sample.vx_dot, vy_dot=sample.vy_dot,
                       alpha=sample.alpha, fz=sample.fz)


@dataclass
class Trace:
    """Per-tick columns of a run (for figures, the recording and tests)."""

    rows: list[tuple] = field(default_factory=list)

    def append(self, row: tuple) -> None:
        self.rows.append(row)

    def columns(self) -> dict[str, np.ndarray]:
        if not self.rows:
            return {name: np.zeros(0) for name in TRACE_FIELDS}
        array = np.asarray(self.rows, dtype=float)
        return {name: array[:, i] for i, name in enumerate(TRACE_FIELDS)}


@dataclass
class RunResult:
    summary: dict
    trace: Trace
    controller: Controller
    world: World


def plans_summary(records) -> dict:
    solve = [r.solve_ms for r in records if r.solve_ms == r.solve_ms]  # not NaN
    return {
        "count": len(records),
        "solve_ms_median": float(statistics.median(solve)) if solve else 0.0,
        "solve_ms_max": float(max(solve)) if solve else 0.0,
        "missed": int(sum(1 for r in records if r.missed)),
        "failed": int(sum(1 for r in records if not r.success and r.plan_id >= 0)),
        "iterations_median": float(statistics.median([r.iterations for r in records]))
        if records else 0.0,
    }


def trace_row(sample, out, reference, plan_id: int, edge: float) -> tuple:
    return (sample.tick, sample.tick * 1e-3, sample.s, sample.e, sample.dpsi, sample.vx,
            sample.vy, sample.r, sample.delta, *sample.omega, *sample.alpha, *sample.fz,
            sample.vx_dot, sample.vy_dot, out.steer_rate_radps, *out.brake_torque_nm,
            reference[0], reference[1], reference[2], out.theta_s, out.lambda_, out.mz_des,
            out.mz_est, out.alpha_star_rear, out.alpha_des_rear, *out.alpha_des_front,
            plan_id, edge)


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
    trace = Trace()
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
        out = controller.step(world.tick * world.tick_ns, sample.s, sample.e,
                              measurement_of(sample), dt_s)
        world.apply(out.steer_rate_radps, out.brake_torque_nm)
        controller.after_output()  # a deferred trigger (ControllerSettings.defer_trigger)
        if keep_trace:
            plan_id = controller.active.plan_id if controller.active is not None else -1
            trace.append(trace_row(sample, out, controller.last_reference, plan_id, edge))
        world.advance()
    controller.close()
    summary = {
        "scenario": scenario.name, "mode": "in-process", "interface": "none", "channel": "none",
        **world.judge.result(),
        "plans": plans_summary(controller.records),
        "safety": controller.safety_summary(),
        "sim_time_s": world.time_s, "wall_time_s": time.perf_counter() - wall_start,
        "end_reason": world.end_reason or "max_ticks",
    }
    return RunResult(summary, trace, controller, world)
