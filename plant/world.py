"""The plant's world: the vehicle model, the scenario and the judge, advanced one tick at a time.

Used by the in-process closed loop and by the plant node. Time is the tick index (1 ms a tick
by default); nothing here reads a clock.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from bus_tools.core.tick import TICK_NS

from .judge import Judge
from .model import IDX, N_INPUTS, OUT, PlantModel, initial_state
from .scenario import Scenario, ScenarioError

log = logging.getLogger(__name__)

MAX_BRAKE_TORQUE_NM = 6000.0
"""Brake torques are clipped to [-MAX_BRAKE_TORQUE_NM, 0] (the actuator's range)."""
MAX_STEER_RATE_RADPS = 10.0
"""Steering rate is clipped to +-MAX_STEER_RATE_RADPS (the actuator's range)."""
MAX_STEER_ANGLE_RAD = 0.9
"""The rack's end stop (beyond the paper, which has none): a steering rate that would turn the
wheels further than +-MAX_STEER_ANGLE_RAD is held at 0. One tick at the highest rate
overshoots by at most 0.01 rad, inside the DBC's [-1, 1] rad of PLANT_STATE.delta. Below
about 3 m/s, at the end of the braking, the follower's steering law (36) winds the wheels up
(the paper's four runs in process reach 0.30-0.84 rad under 2.2 m/s, never the stop); a real
time right turn, a few ticks later to stop, reached 1.01 rad, which no state frame can carry,
and the plant aborted."""


@dataclass(frozen=True)
class VehicleSample:
    """What the plant sends each tick (the vehicle variables of Table 1 plus accelerations)."""

    tick: int
    s: float
    e: float
    dpsi: float
    vx: float
    vy: float
    r: float
    delta: float
    vx_dot: float
    vy_dot: float
    omega: tuple[float, float, float, float]
    alpha: tuple[float, float, float, float]
    fz: tuple[float, float, float, float]


@dataclass(frozen=True)
class ObstacleObservation:
    """What the plant's perception reports of the obstacle at one tick."""

    measured_tick: int
    from_s_m: float
    to_s_m: float
    edge_m: float
    speed_mps: float


_VX_DOT, _VY_DOT = OUT["vx_dot"], OUT["vy_dot"]
_S, _E, _VX, _VY = IDX["s"], IDX["e"], IDX["vx"], IDX["vy"]
_DELTA = IDX["delta"]
_new_sample = object.__new__


class World:
    """The vehicle in its scenario. ``advance(command)`` integrates one tick."""

    def __init__(self, scenario: Scenario, model: PlantModel | None = None,
                 tick_ns: int = TICK_NS) -> None:
        self.scenario = scenario
        self.model = model or PlantModel()
        self.tick_ns = tick_ns
        self.dt_s = tick_ns * 1e-9
        self.tick = 0
        self.friction = scenario.friction
        try:
            self.x = initial_state(scenario.initial_speed_mps, self.model.params,
                                   scenario.kappa_at(0.0), self.friction)
        except ValueError as exc:
            raise ScenarioError(f"scenario {scenario.name!r}: {exc}") from exc
        self._kappa = scenario.curvature[0].kappa_per_m if len(scenario.curvature) == 1 \
            else None
        self.u = np.zeros(N_INPUTS)
        self.y = self.model.outputs(self.x, self.u, scenario.kappa_at(0.0), self.friction)
        self.judge = Judge(scenario)
        self.judge.observe(0.0, self.x[IDX["s"]], self.x[IDX["e"]], self.x[IDX["vx"]],
                           self.x[IDX["vy"]])
        self.end_reason: str | None = None
        self._sample: VehicleSample | None = None

    @property
    def time_s(self) -> float:
        return self.tick * self.dt_s

    @property
    def speed_mps(self) -> float:
        return math.hypot(self.x.item(_VX), self.x.item(_VY))

    def sample(self) -> VehicleSample:
        """The vehicle variables at the current tick (built once per tick: the node sends,
        records and checks the same sample)."""
        if self._sample is not None and self._sample.tick == self.tick:
            return self._sample
        x, y = self.x.tolist(), self.y.tolist()  # Python floats in one call each
        # the frozen dataclass's __init__ sets each of its 13 fields through
        # object.__setattr__ (2 us a tick): the same sample, its __dict__ filled at once
        sample = _new_sample(VehicleSample)
        sample.__dict__.update(
            tick=self.tick, s=x[0], e=x[1], dpsi=x[2], vx=x[3], vy=x[4], r=x[5], delta=x[6],
            vx_dot=y[_VX_DOT], vy_dot=y[_VY_DOT], omega=tuple(x[7:11]), alpha=tuple(x[11:15]),
            fz=tuple(y[0:4]))
        self._sample = sample
        return sample

    def observe_obstacle(self) -> ObstacleObservation | None:
        obstacle = self.scenario.obstacle
        if obstacle is None:
            return None
        return ObstacleObservation(self.tick, obstacle.from_s_m, obstacle.to_s_m,
                                   obstacle.edge_at(self.time_s), obstacle.speed_mps)

    def apply(self, steer_rate_radps: float, brake_torque_nm) -> None:
        """Set the held actuator command (zero-order hold until the next one)."""
        # max(low, min(high, v)) as conditional expressions (the same for every v, NaN and
        # -0.0 included: min(high, v) is v only if v < high), a tenth of the calls' cost
        steer = steer_rate_radps if steer_rate_radps < MAX_STEER_RATE_RADPS \
            else MAX_STEER_RATE_RADPS
        if type(brake_torque_nm) is tuple and len(brake_torque_nm) == 4:
            t_1, t_2, t_3, t_4 = brake_torque_nm  # the follower's floats, as they are
        else:
            t_1, t_2, t_3, t_4 = (float(t) for t in brake_torque_nm[:4])
        t_1, t_2, t_3, t_4 = (t_1 if t_1 < 0.0 else 0.0, t_2 if t_2 < 0.0 else 0.0,
                              t_3 if t_3 < 0.0 else 0.0, t_4 if t_4 < 0.0 else 0.0)
        low = -MAX_BRAKE_TORQUE_NM
        steer = steer if steer > -MAX_STEER_RATE_RADPS else -MAX_STEER_RATE_RADPS
        delta = self.x[_DELTA]
        if (delta >= MAX_STEER_ANGLE_RAD and steer > 0.0) or \
                (delta <= -MAX_STEER_ANGLE_RAD and steer < 0.0):
            steer = 0.0  # at the end stop: the wheels turn no further that way
        self.u[:] = (steer,
                     t_1 if t_1 > low else low, t_2 if t_2 > low else low,
                     t_3 if t_3 > low else low, t_4 if t_4 > low else low)

    def advance(self) -> None:
        """Integrate one tick under the held command and judge the new state."""
        kappa = self._kappa  # a road of one curvature: no look-up
        if kappa is None:
            kappa = self.scenario.kappa_at(self.x.item(_S))
        self.x, self.y = self.model.tick(self.x, self.u, kappa, self.dt_s, self.friction)
        self.tick += 1
        self._sample = None
        x = self.x.tolist()  # Python floats: the judge's arithmetic is cheaper on them
        if not math.isfinite(sum(x)):  # NaN and inf propagate through the sum
            raise FloatingPointError(f"plant state became non-finite at tick {self.tick}: {x}")
        self.judge.observe(self.time_s, x[_S], x[_E], x[_VX], x[_VY])

    def finished(self, until_s_m: float | None = None) -> bool:
        s = self.x.item(_S)
        if until_s_m is not None and s >= until_s_m:
            self.end_reason = f"until_s {until_s_m} m reached"
        elif s >= self.scenario.end_s_m:
            self.end_reason = f"end_s {self.scenario.end_s_m} m reached"
        elif self.speed_mps < self.scenario.stop_speed_mps:
            self.end_reason = f"nearly stopped (< {self.scenario.stop_speed_mps} m/s)"
        else:
            return False
        return True
