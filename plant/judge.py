"""The judge: the world's part of the run summary (docs/model.md, "The judge"), from the
plant's own states."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .scenario import Scenario


@dataclass
class Judge:
    """Fed every plant tick; ``result()`` gives the summary fields that belong to the world.

    - ``v_at_obstacle_kmh``: speed when the centre of mass first reaches the obstacle's start
      (linear interpolation between the two ticks around it); ``None`` (JSON null) when it never
      got there (``reached_obstacle`` false), so a stop short of the obstacle never reads as
      "reached at standstill".
    - ``min_obstacle_clearance_m``: min of e - emin(s, t) over the obstacle span (negative: a
      collision). Without an obstacle: min of e - emin over the whole run (the right road edge).
    - ``max_abs_e_m``, ``off_road`` (e outside [-w, w] anywhere outside the span), ``collision``,
      ``final_speed_kmh``, ``max_body_slip_deg`` (body slip atan2(vy, vx), counted while the
      car is faster than ``body_slip_min_speed_mps``: near standstill the angle of a tiny velocity
      vector says nothing about stability).
    - ``off_road_distance_m``, ``off_road_time_s``: the distance driven (speed integrated over
      the ticks) and the time spent with the centre of mass outside the road's edges [-w, w];
      ``max_past_edge_m``: how far past an edge it got (0 on the road).
    """

    scenario: Scenario
    """The scenario whose world is judged."""
    v_at_obstacle_kmh: float | None = None
    min_obstacle_clearance_m: float = math.inf
    min_road_clearance_m: float = math.inf
    max_abs_e_m: float = 0.0
    max_body_slip_deg: float = 0.0
    final_speed_kmh: float = 0.0
    collision: bool = False
    off_road: bool = False
    samples: int = 0
    body_slip_min_speed_mps: float = 5.0
    off_road_distance_m: float = 0.0
    off_road_time_s: float = 0.0
    max_past_edge_m: float = 0.0
    _previous: tuple[float, float] | None = None  # (s, speed) of the previous tick
    _previous_time_s: float | None = None

    def observe(self, time_s: float, s_m: float, e_m: float, vx_mps: float, vy_mps: float) -> None:
        scenario = self.scenario
        speed = math.hypot(vx_mps, vy_mps)
        obstacle = scenario.obstacle
        if obstacle is not None and self.v_at_obstacle_kmh is None and s_m >= obstacle.from_s_m:
            if self._previous is not None and s_m > self._previous[0]:
                s0, v0 = self._previous
                frac = (obstacle.from_s_m - s0) / (s_m - s0)
                self.v_at_obstacle_kmh = 3.6 * (v0 + frac * (speed - v0))
            else:
                self.v_at_obstacle_kmh = 3.6 * speed
        emin = scenario.emin_at(s_m, time_s)
        emax = scenario.emax_at(s_m)
        in_span = obstacle is not None and obstacle.from_s_m <= s_m <= obstacle.to_s_m
        if in_span:
            self.min_obstacle_clearance_m = min(self.min_obstacle_clearance_m, e_m - emin)
            if e_m < emin:
                self.collision = True
        elif e_m < -scenario.road_half_width_m:
            self.off_road = True
        if e_m > emax:
            self.off_road = True
        self.min_road_clearance_m = min(self.min_road_clearance_m, e_m - emin, emax - e_m)
        self.max_abs_e_m = max(self.max_abs_e_m, abs(e_m))
        past_edge = abs(e_m) - scenario.road_half_width_m
        if past_edge > 0.0:
            self.max_past_edge_m = max(self.max_past_edge_m, past_edge)
            if self._previous_time_s is not None:
                dt = time_s - self._previous_time_s
                self.off_road_time_s += dt
                self.off_road_distance_m += dt * 0.5 * (speed + self._previous[1])
        self._previous_time_s = time_s
        if speed > self.body_slip_min_speed_mps:
            self.max_body_slip_deg = max(self.max_body_slip_deg,
                                         abs(math.degrees(math.atan2(vy_mps, vx_mps))))
        self.final_speed_kmh = 3.6 * speed
        self._previous = (s_m, speed)
        self.samples += 1

    def result(self) -> dict:
        clearance = self.min_obstacle_clearance_m
        if self.scenario.obstacle is None or math.isinf(clearance):
            clearance = self.min_road_clearance_m if not math.isinf(self.min_road_clearance_m) else 0.0
        return {
            "v_at_obstacle_kmh": (None if self.v_at_obstacle_kmh is None
                                  else float(self.v_at_obstacle_kmh)),
            "reached_obstacle": self.v_at_obstacle_kmh is not None,
            "min_obstacle_clearance_m": float(clearance),
            "max_abs_e_m": float(self.max_abs_e_m),
            "collision": bool(self.collision),
            "off_road": bool(self.off_road),
            "final_speed_kmh": float(self.final_speed_kmh),
            "max_body_slip_deg": float(self.max_body_slip_deg),
            "off_road_distance_m": float(self.off_road_distance_m),
            "off_road_time_s": float(self.off_road_time_s),
            "max_past_edge_m": float(self.max_past_edge_m),
        }
