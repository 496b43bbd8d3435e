"""Scenarios (docs/model.md; the paper's Section 5, (39)): the road, the obstacle and how the
run ends.

A scenario is a built-in name (``straight``, ``left``, ``right``, ``moving``) or a TOML file:

    name = "my-case"
    initial_speed_kmh = 90.0
    road_half_width_m = 2.5        # emax = +w; emin = -w outside the obstacle
    end_s_m = 45.0                 # the run ends here (or when the car is nearly stopped)
    [[curvature]]                  # piecewise-constant, sorted by from_s_m
    from_s_m = 0.0
    kappa_per_m = 0.0
    [obstacle]                     # blocks e < edge over the span
    from_s_m = 20.0
    to_s_m = 22.0
    edge_m = 1.3                   # at t = 0
    speed_mps = 1.0                # the edge moves toward negative e (the moose walks away)

and optionally ``friction = 0.7`` (default 1.0): scales the peak friction of every tyre of the
plant (a wet road). On a road already curved at s = 0 the car starts in steady cornering.

Every bad key or value of a file is reported by name, all at once, in one ``ScenarioError``.
"""

from __future__ import annotations

import bisect
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path


class ScenarioError(ValueError):
    """A scenario name or file is not valid; the message names every bad key or value."""


@dataclass(frozen=True)
class CurvatureSegment:
    from_s_m: float
    """Where this segment starts along the road."""
    kappa_per_m: float
    """Curvature from here on (positive: left turn)."""


@dataclass(frozen=True)
class Obstacle:
    from_s_m: float
    """Start of the blocked span along the road."""
    to_s_m: float
    """End of the blocked span along the road."""
    edge_m: float
    """At t = 0 the obstacle blocks e < edge_m over the span."""
    speed_mps: float = 0.0
    """Lateral speed of the edge toward negative e (the moose walking off the road)."""

    def edge_at(self, time_s: float) -> float:
        """Edge position at time ``time_s`` after detection (39a)."""
        return self.edge_m - self.speed_mps * time_s


@dataclass(frozen=True)
class Scenario:
    name: str
    """Scenario name, as reported in the summary."""
    initial_speed_kmh: float = 90.0
    """Speed at detection (t = 0, s = 0)."""
    road_half_width_m: float = 2.5
    """Drivable half width for the centre of mass: emax = +w, emin = -w outside the obstacle."""
    end_s_m: float = 50.0
    """The run ends when the centre of mass reaches this distance along the road."""
    curvature: tuple[CurvatureSegment, ...] = (CurvatureSegment(0.0, 0.0),)
    """Piecewise-constant road curvature, sorted by ``from_s_m``; the first starts at or before 0."""
    obstacle: Obstacle | None = None
    """The moose, or None for an empty road."""
    stop_speed_mps: float = 1.0
    """The run also ends once the car is slower than this (nearly stopped)."""
    friction: float = 1.0
    """Scale of every tyre's peak friction mux, muy in the plant (1.0: Table 2's dry road)."""
    _starts: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_starts", tuple(c.from_s_m for c in self.curvature))

    @property
    def initial_speed_mps(self) -> float:
        return self.initial_speed_kmh / 3.6

    def kappa_at(self, s_m: float) -> float:
        """Road curvature at distance ``s_m`` (the segment whose start is the last <= s)."""
        index = bisect.bisect_right(self._starts, s_m) - 1
        return self.curvature[max(index, 0)].kappa_per_m

    def emax_at(self, s_m: float) -> float:
        """Left edge of the drivable area (39b)."""
        return self.road_half_width_m

    def emin_at(self, s_m: float, time_s: float) -> float:
        """Right edge of the drivable area at time ``time_s`` (39a)."""
        obstacle = self.obstacle
        if obstacle is not None and obstacle.from_s_m <= s_m <= obstacle.to_s_m:
            return max(obstacle.edge_at(time_s), -self.road_half_width_m)
        return -self.road_half_width_m


_LEFT_CURVE = (CurvatureSegment(0.0, 0.0), CurvatureSegment(10.0, 0.01))
_RIGHT_CURVE = (CurvatureSegment(0.0, 0.0), CurvatureSegment(10.0, -0.01))
_MOOSE = Obstacle(from_s_m=20.0, to_s_m=22.0, edge_m=1.3, speed_mps=0.0)

BUILTIN_SCENARIOS: dict[str, Scenario] = {
    "straight": Scenario("straight", obstacle=_MOOSE),
    "left": Scenario("left", curvature=_LEFT_CURVE, obstacle=_MOOSE),
    "right": Scenario("right", curvature=_RIGHT_CURVE, obstacle=_MOOSE),
    "moving": Scenario("moving", curvature=_LEFT_CURVE,
                       obstacle=Obstacle(20.0, 22.0, 1.3, speed_mps=1.0)),
}
SCENARIO_DESCRIPTIONS = {
    "straight": "straight road, standing moose at 20-22 m (paper section 7.1)",
    "left": "left curve (kappa 0.01 1/m from 10 m), standing moose (paper 7.2)",
    "right": "right curve (kappa -0.01 1/m from 10 m), standing moose (paper 7.2)",
    "moving": "left curve, moose walking off the road at 1 m/s (paper 7.3)",
}

MAX_DISTANCE_M = 335.0
_TOP_KEYS = {"name", "initial_speed_kmh", "road_half_width_m", "end_s_m", "curvature", "obstacle",
             "stop_speed_mps", "friction"}
MIN_FRICTION, MAX_FRICTION = 0.05, 2.0
"""The range of ``friction``: from ice to a racing tyre on dry asphalt."""
_CURVATURE_KEYS = {"from_s_m", "kappa_per_m"}
_OBSTACLE_KEYS = {"from_s_m", "to_s_m", "edge_m", "speed_mps"}


def _number(errors: list[str], where: str, value, *, low=None, high=None, low_open=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        errors.append(f"{where}: expected a finite number, got {value!r}")
        return None
    value = float(value)
    if low is not None and (value <= low if low_open else value < low):
        errors.append(f"{where}: expected {'>' if low_open else '>='} {low}, got {value}")
    if high is not None and value > high:
        errors.append(f"{where}: expected <= {high}, got {value}")
    return value


def scenario_from_dict(data: dict, source: str = "scenario") -> Scenario:
    """Validate a parsed TOML table fully and build the scenario; every problem is reported."""
    errors: list[str] = []
    for key in sorted(set(data) - _TOP_KEYS):
        errors.append(f"{source}: unknown key {key!r} (expected one of {sorted(_TOP_KEYS)})")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        errors.append(f"{source}: name: expected a non-empty string, got {name!r}")
    speed = _number(errors, f"{source}: initial_speed_kmh", data.get("initial_speed_kmh", 90.0),
                    low=0.0, high=250.0, low_open=True)
    half_width = _number(errors, f"{source}: road_half_width_m", data.get("road_half_width_m", 2.5),
                         low=0.0, high=20.0, low_open=True)
    # 335 m: the longest distance the bus carries (the DBC's range of s, end_s and from_s)
    end_s = _number(errors, f"{source}: end_s_m", data.get("end_s_m", 50.0), low=0.0,
                    high=MAX_DISTANCE_M, low_open=True)
    stop_speed = _number(errors, f"{source}: stop_speed_mps", data.get("stop_speed_mps", 1.0),
                         low=0.0, high=20.0, low_open=True)
    friction = _number(errors, f"{source}: friction", data.get("friction", 1.0),
                       low=MIN_FRICTION, high=MAX_FRICTION)

    segments: list[CurvatureSegment] = []
    raw_curvature = data.get("curvature", [{"from_s_m": 0.0, "kappa_per_m": 0.0}])
    if not isinstance(raw_curvature, list) or not raw_curvature:
        errors.append(f"{source}: curvature: expected a non-empty array of tables [[curvature]]")
        raw_curvature = []
    for i, seg in enumerate(raw_curvature):
        where = f"{source}: curvature[{i}]"
        if not isinstance(seg, dict):
            errors.append(f"{where}: expected a table with from_s_m and kappa_per_m, got {seg!r}")
            continue
        for key in sorted(set(seg) - _CURVATURE_KEYS):
            errors.append(f"{where}: unknown key {key!r} (expected from_s_m, kappa_per_m)")
        for key in sorted(_CURVATURE_KEYS - set(seg)):
            errors.append(f"{where}.{key}: missing")
        start = _number(errors, f"{where}.from_s_m", seg.get("from_s_m", 0.0), low=-1000.0,
                        high=MAX_DISTANCE_M)
        kappa = _number(errors, f"{where}.kappa_per_m", seg.get("kappa_per_m", 0.0), low=-0.2,
                        high=0.2)
        if start is not None and kappa is not None:
            segments.append(CurvatureSegment(start, kappa))
    for i in range(1, len(segments)):
        if segments[i].from_s_m <= segments[i - 1].from_s_m:
            errors.append(f"{source}: curvature[{i}].from_s_m: expected > {segments[i - 1].from_s_m}"
                          f" (segments sorted by from_s_m), got {segments[i].from_s_m}")
    if segments and segments[0].from_s_m > 0.0:
        errors.append(f"{source}: curvature[0].from_s_m: expected <= 0 (the road starts at s = 0),"
                      f" got {segments[0].from_s_m}")

    obstacle = None
    raw_obstacle = data.get("obstacle")
    if raw_obstacle is not None:
        where = f"{source}: obstacle"
        if not isinstance(raw_obstacle, dict):
            errors.append(f"{where}: expected a table [obstacle], got {raw_obstacle!r}")
        else:
            for key in sorted(set(raw_obstacle) - _OBSTACLE_KEYS):
                errors.append(f"{where}: unknown key {key!r} (expected one of {sorted(_OBSTACLE_KEYS)})")
            for key in sorted({"from_s_m", "to_s_m", "edge_m"} - set(raw_obstacle)):
                errors.append(f"{where}.{key}: missing")
            lo = _number(errors, f"{where}.from_s_m", raw_obstacle.get("from_s_m", 20.0), low=0.0,
                         high=MAX_DISTANCE_M)
            hi = _number(errors, f"{where}.to_s_m", raw_obstacle.get("to_s_m", 22.0), low=0.0,
                         high=MAX_DISTANCE_M)
            edge = _number(errors, f"{where}.edge_m", raw_obstacle.get("edge_m", 0.0), low=-20.0,
                           high=20.0)
            obs_speed = _number(errors, f"{where}.speed_mps", raw_obstacle.get("speed_mps", 0.0),
                                low=-10.0, high=10.0)
            if lo is not None and hi is not None and hi <= lo:
                errors.append(f"{where}.to_s_m: expected > from_s_m ({lo}), got {hi}")
            if edge is not None and half_width is not None and edge >= half_width:
                errors.append(f"{where}.edge_m: expected < road_half_width_m ({half_width}) so a gap"
                              f" is left, got {edge}")
            if None not in (lo, hi, edge, obs_speed):
                obstacle = Obstacle(lo, hi, edge, obs_speed)
    if errors:
        raise ScenarioError("invalid scenario:\n  " + "\n  ".join(errors))
    return Scenario(name=name, initial_speed_kmh=speed, road_half_width_m=half_width,
                    end_s_m=end_s, curvature=tuple(segments), obstacle=obstacle,
                    stop_speed_mps=stop_speed, friction=friction)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a TOML file by path."""
    key = str(name_or_path)
    if key in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[key]
    path = Path(key)
    if not path.suffix and not path.exists():
        raise ScenarioError(f"unknown scenario {key!r}: expected one of "
                            f"{', '.join(BUILTIN_SCENARIOS)} or a path to a .toml file")
    if not path.is_file():
        raise ScenarioError(f"scenario file {key!r} does not exist (expected a built-in name: "
                            f"{', '.join(BUILTIN_SCENARIOS)}, or a .toml file)")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario file {key!r} is not valid TOML: {exc}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"scenario file {key!r} cannot be read: {exc}") from exc
    return scenario_from_dict(data, source=key)


def scenario_to_toml(scenario: Scenario, header: str = "") -> str:
    """The scenario as a TOML file that ``load_scenario`` reads back to an equal ``Scenario``
    (floats written with ``repr``: they round-trip exactly). ``header`` lines become comments."""
    def number(value: float) -> str:
        return repr(float(value))
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [f"name = {_toml_string(scenario.name)}",
              f"initial_speed_kmh = {number(scenario.initial_speed_kmh)}",
              f"road_half_width_m = {number(scenario.road_half_width_m)}",
              f"end_s_m = {number(scenario.end_s_m)}",
              f"stop_speed_mps = {number(scenario.stop_speed_mps)}",
              f"friction = {number(scenario.friction)}"]
    for segment in scenario.curvature:
        lines += ["", "[[curvature]]", f"from_s_m = {number(segment.from_s_m)}",
                  f"kappa_per_m = {number(segment.kappa_per_m)}"]
    if scenario.obstacle is not None:
        o = scenario.obstacle
        lines += ["", "[obstacle]", f"from_s_m = {number(o.from_s_m)}",
                  f"to_s_m = {number(o.to_s_m)}", f"edge_m = {number(o.edge_m)}",
                  f"speed_mps = {number(o.speed_mps)}"]
    return "\n".join(lines) + "\n"


def _toml_string(text: str) -> str:
    escaped = text.replace("\\", "\\\\").replace('"', '\\"')
    return f'"{escaped}"'
