"""The judge: the world's part of the run summary (docs/model.md, "The judge"), from the
plant's own states."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from bus_tools.core.summary import Outcome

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
    _half_width_m: float = field(init=False, repr=False, compare=False)
    _span: tuple[float, float, float, float] | None = field(init=False, repr=False,
                                                            compare=False)

    def __post_init__(self) -> None:
        # what observe reads every tick, taken from the (frozen) scenario once: the same
        # values as Scenario.emin_at / emax_at give, without their calls (docs/model.md)
        obstacle = self.scenario.obstacle
        self._half_width_m = self.scenario.road_half_width_m
        self._span = None if obstacle is None else (
            obstacle.from_s_m, obstacle.to_s_m, obstacle.edge_m, obstacle.speed_mps)

    def observe(self, time_s: float, s_m: float, e_m: float, vx_mps: float, vy_mps: float) -> None:
        """Judge one tick's state. ``min``, ``max`` and ``Scenario.emin_at`` are written out as
        comparisons with their own semantics (the first of equal values is kept): the same
        state after every tick (tests/test_tick_lookups.py) in half the time (1.7 instead of
        3.4 us a tick)."""
        speed = math.hypot(vx_mps, vy_mps)
        half_width = self._half_width_m
        right_edge = -half_width
        emin = right_edge
        in_span = False
        span = self._span
        if span is not None:
            from_s, to_s, edge_m, edge_speed = span
            if s_m >= from_s:
                if self.v_at_obstacle_kmh is None:
                    previous = self._previous
                    if previous is not None and s_m > previous[0]:
                        s0, v0 = previous
                        frac = (from_s - s0) / (s_m - s0)
                        self.v_at_obstacle_kmh = 3.6 * (v0 + frac * (speed - v0))
                    else:
                        self.v_at_obstacle_kmh = 3.6 * speed
                if s_m <= to_s:  # the edge at time_s (39a), and max(edge, -w)
                    in_span = True
                    edge = edge_m - edge_speed * time_s
                    emin = right_edge if right_edge > edge else edge
        above_emin = e_m - emin
        if in_span:
            if above_emin < self.min_obstacle_clearance_m:
                self.min_obstacle_clearance_m = above_emin
            if e_m < emin:
                self.collision = True
        elif e_m < right_edge:
            self.off_road = True
        if e_m > half_width:  # emax (39b)
            self.off_road = True
        road_clearance = self.min_road_clearance_m
        if above_emin < road_clearance:
            road_clearance = above_emin
        below_emax = half_width - e_m
        if below_emax < road_clearance:
            road_clearance = below_emax
        self.min_road_clearance_m = road_clearance
        abs_e = abs(e_m)
        if abs_e > self.max_abs_e_m:
            self.max_abs_e_m = abs_e
        past_edge = abs_e - half_width
        if past_edge > 0.0:
            if past_edge > self.max_past_edge_m:
                self.max_past_edge_m = past_edge
            if self._previous_time_s is not None:
                dt = time_s - self._previous_time_s
                self.off_road_time_s += dt
                self.off_road_distance_m += dt * 0.5 * (speed + self._previous[1])
        self._previous_time_s = time_s
        if speed > self.body_slip_min_speed_mps:
            slip = abs(math.degrees(math.atan2(vy_mps, vx_mps)))
            if slip > self.max_body_slip_deg:
                self.max_body_slip_deg = slip
        self.final_speed_kmh = 3.6 * speed
        self._previous = (s_m, speed)
        self.samples += 1

    def outcome(self) -> Outcome:
        clearance = self.min_obstacle_clearance_m
        if self.scenario.obstacle is None or math.isinf(clearance):
            road = self.min_road_clearance_m
            clearance = road if not math.isinf(road) else 0.0
        return Outcome(
            v_at_obstacle_kmh=(None if self.v_at_obstacle_kmh is None
                               else float(self.v_at_obstacle_kmh)),
            reached_obstacle=self.v_at_obstacle_kmh is not None,
            min_obstacle_clearance_m=float(clearance),
            max_abs_e_m=float(self.max_abs_e_m),
            collision=bool(self.collision),
            off_road=bool(self.off_road),
            final_speed_kmh=float(self.final_speed_kmh),
            max_body_slip_deg=float(self.max_body_slip_deg),
            off_road_distance_m=float(self.off_road_distance_m),
            off_road_time_s=float(self.off_road_time_s),
            max_past_edge_m=float(self.max_past_edge_m),
        )

    def result(self) -> dict:
        """The outcome's fields as the summary's keys."""
        return asdict(self.outcome())
