"""The sweep file (a contract: tests outside the project write such files), its validation and
its expansion into cases (docs/campaign.md).

    name = "envelope"
    base = "straight"                 # built-in name or scenario file; axes override its fields
    seed = 7
    [axes]                            # each axis: a list, or {from, to, step} (inclusive)
    initial_speed_kmh = {from = 50.0, to = 130.0, step = 10.0}
    "obstacle.from_s_m" = [15.0, 20.0, 25.0]   # the span keeps the base's length
    curvature_per_m = [-0.005, 0.0, 0.005]     # a road of constant curvature from s = 0
    friction = [1.0, 0.7]                      # scales every tyre friction of the plant
    "ecu.mu_hat_ratio" = [0.9]                 # the ECU's estimate / the true lumped friction
    [search]                                   # optional: the boundary instead of the whole axis
    axis = "initial_speed_kmh"                 # (then not swept, if also under [axes])
    low = 30.0
    high = 160.0
    resolution = 1.0
    [run]
    controller = ["paper", "aeb"]
    mode = "in-process"                        # or "bus"
    time_limit_s = 600.0                       # a run still going then is stopped: an error row

Every bad key or value is reported by name, all at once, in one ``SweepSpecError``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ecu.planner import PlannerParams
from ecu.variants import CONTROLLER_KINDS, FRICTION_EXCESS_MAX
from plant.scenario import (BUILTIN_SCENARIOS, Scenario, ScenarioError,
                            load_scenario, scenario_from_dict, scenario_to_toml)

from bus_tools.errors import MooseHilError

LUMPED_FRICTION = PlannerParams().mu_hat / 0.9
"""The lumped longitudinal friction of Table 2's tyres, about 1.19: the paper sets mu_hat
(1.07) to 90 % of it (Section 7). ``ecu.mu_hat_ratio`` and the physical limits use it."""
PAPER_MU_HAT_RATIO = PlannerParams().mu_hat / LUMPED_FRICTION
"""The paper's ratio mu_hat / lumped friction (0.9): the ECU's estimate when it is not swept."""

AXES: dict[str, str] = {
    "initial_speed_kmh": "speed at detection, km/h",
    "obstacle.from_s_m": "distance from detection to the obstacle, m (the span keeps its length)",
    "obstacle.edge_m": "the edge of the blocked side at detection, m",
    "obstacle.speed_mps": "lateral speed of the edge toward negative e, m/s",
    "curvature_per_m": "a road of constant curvature from s = 0, 1/m (positive: left)",
    "road_half_width_m": "drivable half width of the road, m",
    "friction": "scale of every tyre friction of the plant",
    "ecu.mu_hat_ratio": "the ECU's friction estimate mu_hat / the true lumped friction",
    "end_s_m": "where the run ends, m",
}
"""Every axis a sweep may name, with its meaning (the spec's keys, as written)."""
MODES = ("in-process", "bus")
SEARCH_KEYS = {"axis", "low", "high", "resolution"}
RUN_KEYS = {"controller", "mode", "planner_backend", "planner_rescue", "faults",
            "friction_excess", "predictive_obstacle", "wheel_slip_limit", "friction_estimate",
            "time_limit_s"}
TOP_KEYS = {"name", "base", "seed", "axes", "search", "run"}
PLANNER_BACKENDS = ("ipopt", "ipopt-tuned", "fatrop")
PLANNER_RESCUES = ("fatrop", "ipopt")
"""``[run] planner_rescue``: ``SolverSettings.rescue_backend`` (fatrop only)."""
MAX_RUNS = 200_000
TIME_LIMIT_S = 600.0
"""A run's wall-time limit when the spec gives none (runs take seconds; a run still going
after ten minutes is stuck, not slow)."""


class SweepSpecError(MooseHilError, ValueError):
    """A sweep file is not valid; the message names every bad key or value."""


@dataclass(frozen=True)
class Search:
    """The boundary search along one axis, per cell of the other axes and per controller."""

    axis: str
    """The axis searched: instead of its values under [axes], if it is listed there too."""
    low: float
    """Lowest value tried; a cell unsafe here has no safe value (critical null)."""
    high: float
    """Highest value tried; a cell safe here reports ``high`` (critical at least high)."""
    resolution: float
    """Bisection stops when the safe and unsafe values are this close."""


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file."""

    name: str
    """The sweep's name (summary.json)."""
    base: str
    """Built-in scenario name or scenario file path the axes start from."""
    base_scenario: Scenario
    """The base, loaded."""
    seed: int
    """Recorded in every row; the seed of the fault injection of bus runs (``faults``)."""
    axes: dict[str, tuple[float, ...]]
    """Swept axes in the order written, each with its values."""
    controllers: tuple[str, ...] = ("paper",)
    """Controllers compared cell by cell."""
    mode: str = "in-process"
    """``in-process`` (plant and controller in one worker process) or ``bus`` (ECU and plant as
    two processes over a private bus of their own per run)."""
    planner_backend: str = "ipopt"
    """The NLP back end (the paper's plain IPOPT by default)."""
    planner_rescue: str = "fatrop"
    """With ``planner_backend = "fatrop"``: who solves a plan again where fatrop's first
    attempt did not converge (``SolverSettings.rescue_backend``)."""
    faults: str | None = None
    """Bus mode only: ``moose-hil run --faults`` for every run (seeded per run)."""
    friction_excess: float | str | None = None
    """The planning runs' (``paper``, ``robust``) ``ControllerSettings.friction_excess``: a
    fraction of mu_hat, or ``"off"`` (None: not given, the controller's default)."""
    predictive_obstacle: bool = False
    """The planning runs (``paper``, ``robust``) plan with the obstacle edge where it will be
    (``ControllerSettings.predictive_obstacle``; the same runs for a standing obstacle)."""
    wheel_slip_limit: bool = False
    """Every run's ECU releases a wheel's brake torque past the tyre's peak slip
    (``ControllerSettings.wheel_slip``, ``--wheel-slip-limit``)."""
    friction_estimate: bool = False
    """Every run's ECU lowers mu_hat where the tyres show less friction
    (``ControllerSettings.friction_estimate``, ``--friction-estimate``)."""
    time_limit_s: float = TIME_LIMIT_S
    """A run still going after this wall time, s, is stopped and kept as a row with its error
    (the engine restarts its worker; a bus run's processes are killed)."""
    search: Search | None = None
    """The boundary search, or None for the whole grid."""
    source: dict = field(default_factory=dict, compare=False)
    """The file as parsed (for summary.json)."""

    def cells(self) -> list[dict[str, float]]:
        """Every combination of the [axes] values, in the order of the file (last fastest)."""
        names = list(self.axes)
        return [dict(zip(names, values))
                for values in itertools.product(*(self.axes[n] for n in names))]


@dataclass(frozen=True)
class Case:
    """One run: the base plus axis values, one controller. Picklable; the unit of work."""

    index: int
    """Position in the sweep (rows are written in this order)."""
    values: dict[str, float]
    """The value of every axis (``AXES``), the base's where not swept."""
    controller: str
    mode: str
    seed: int
    base: str
    scenario_toml: str
    """The scenario of this run as a TOML file (what ``failures/`` keeps)."""
    mu_hat: float
    """The ECU's friction estimate for this run."""
    planner_backend: str = "ipopt"
    planner_rescue: str = "fatrop"
    """fatrop's rescue (``SolverSettings.rescue_backend``)."""
    faults: str | None = None
    friction_excess: float | str | None = None
    """``paper`` and ``robust`` runs: ``--friction-excess`` (a fraction of mu_hat, or ``"off"``;
    None: not given, the controller's default)."""
    predictive_obstacle: bool = False
    """Plan with the obstacle edge where it will be (``--predictive-obstacle``)."""
    wheel_slip_limit: bool = False
    """Release a wheel's brake torque past the tyre's peak slip (``--wheel-slip-limit``)."""
    friction_estimate: bool = False
    """Lower mu_hat where the tyres show less friction (``--friction-estimate``)."""
    time_limit_s: float = TIME_LIMIT_S
    """The spec's ``time_limit_s``: how a run is run, not what it is (not in ``run_key``)."""
    search_cell: int = -1
    """The search cell (-1: a grid run)."""
    search_step: int = -1
    """The probe's order within its cell (-1: a grid run)."""

    def run_options(self) -> list[str]:
        """The ``moose-hil run`` options that give this run's ECU and faults."""
        options = ["--controller", self.controller, "--mu-hat", repr(self.mu_hat),
                   "--planner-backend", self.planner_backend]
        if self.planner_rescue != "fatrop":
            options += ["--planner-rescue", self.planner_rescue]
        if self.faults:
            options += ["--faults", f"{self.faults},seed={self.seed}"]
        if self.friction_excess is not None:
            options += ["--friction-excess", str(self.friction_excess)]
        if self.predictive_obstacle:
            options.append("--predictive-obstacle")
        if self.wheel_slip_limit:
            options.append("--wheel-slip-limit")
        if self.friction_estimate:
            options.append("--friction-estimate")
        return options

    @property
    def run_key(self) -> str:
        """What identifies the run (not its position): what ``--resume`` matches on."""
        identity = {"values": self.values, "controller": self.controller, "mode": self.mode,
                    "seed": self.seed, "scenario": self.scenario_toml, "mu_hat": self.mu_hat,
                    "backend": self.planner_backend, "faults": self.faults}
        # the keys of runs without these stay as they were
        if self.friction_excess is not None:
            identity["friction_excess"] = self.friction_excess
        if self.predictive_obstacle:
            identity["predictive_obstacle"] = True
        if self.wheel_slip_limit:
            identity["wheel_slip_limit"] = True
        if self.friction_estimate:
            identity["friction_estimate"] = True
        if self.planner_rescue != "fatrop":
            identity["planner_rescue"] = self.planner_rescue
        text = json.dumps(identity, sort_keys=True, default=repr)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


# -- parsing ----------------------------------------------------------------------------------
def _is_number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and \
        math.isfinite(value)


def _axis_values(errors: list[str], where: str, raw) -> tuple[float, ...]:
    if isinstance(raw, list):
        if not raw:
            errors.append(f"{where}: expected a non-empty list of numbers")
        bad = [v for v in raw if not _is_number(v)]
        if bad:
            errors.append(f"{where}: expected numbers, got {bad!r}")
            return ()
        if len(set(raw)) != len(raw):
            errors.append(f"{where}: values repeat: {raw!r}")
        return tuple(float(v) for v in raw)
    if isinstance(raw, dict):
        unknown = sorted(set(raw) - {"from", "to", "step"})
        missing = sorted({"from", "to", "step"} - set(raw))
        if unknown:
            errors.append(f"{where}: unknown key(s) {unknown} (expected from, to, step)")
        if missing:
            errors.append(f"{where}: missing {missing} (expected {{from, to, step}})")
        if unknown or missing:
            return ()
        start, stop, step = raw["from"], raw["to"], raw["step"]
        if not all(_is_number(v) for v in (start, stop, step)):
            errors.append(f"{where}: from, to and step must be finite numbers, got {raw!r}")
            return ()
        if step <= 0:
            errors.append(f"{where}.step: expected > 0, got {step}")
            return ()
        if stop < start:
            errors.append(f"{where}.to: expected >= from ({start}), got {stop}")
            return ()
        count = math.floor((stop - start) / step + 1e-9) + 1
        if count > MAX_RUNS:
            errors.append(f"{where}: {count} values, expected at most {MAX_RUNS}")
            return ()
        # rounded to 12 significant digits: 0.1 * 3 is 0.3 here, as the user wrote it
        return tuple(float(f"{start + i * step:.12g}") for i in range(count))
    errors.append(f"{where}: expected a list of numbers or {{from, to, step}}, got {raw!r}")
    return ()


def parse_spec(data: dict, source: str = "sweep", base_dir: Path | None = None) -> SweepSpec:
    """Validate a parsed sweep file fully and build the spec; every problem is reported."""
    errors: list[str] = []
    allowed = ", ".join(AXES)
    for key in sorted(set(data) - TOP_KEYS):
        errors.append(f"{source}: unknown key {key!r} (expected one of {sorted(TOP_KEYS)})")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        errors.append(f"{source}: name: expected a non-empty string, got {name!r}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31:
        errors.append(f"{source}: seed: expected an integer in [0, 2^31), got {seed!r}")
        seed = 0
    base = data.get("base", "straight")
    base_scenario = None
    if not isinstance(base, str) or not base:
        errors.append(f"{source}: base: expected a built-in scenario name "
                      f"({', '.join(BUILTIN_SCENARIOS)}) or a scenario file, got {base!r}")
    else:
        if base not in BUILTIN_SCENARIOS and base_dir is not None and \
                not Path(base).is_absolute() and (base_dir / base).exists():
            base = str(base_dir / base)
        try:
            base_scenario = load_scenario(base)
        except ScenarioError as exc:
            errors.append(f"{source}: base: {exc}")

    axes: dict[str, tuple[float, ...]] = {}
    raw_axes = data.get("axes", {})
    if not isinstance(raw_axes, dict):
        errors.append(f"{source}: axes: expected a table [axes], got {raw_axes!r}")
        raw_axes = {}
    for key, raw in raw_axes.items():
        if key not in AXES:
            errors.append(f"{source}: axes: unknown axis {key!r} (expected one of: {allowed})")
            continue
        values = _axis_values(errors, f"{source}: axes.{key}", raw)
        if values:
            axes[key] = values

    search = None
    raw_search = data.get("search")
    if raw_search is not None:
        where = f"{source}: search"
        if not isinstance(raw_search, dict):
            errors.append(f"{where}: expected a table [search], got {raw_search!r}")
        else:
            for key in sorted(set(raw_search) - SEARCH_KEYS):
                errors.append(f"{where}: unknown key {key!r} (expected one of "
                              f"{sorted(SEARCH_KEYS)})")
            for key in sorted(SEARCH_KEYS - set(raw_search)):
                errors.append(f"{where}.{key}: missing")
            axis = raw_search.get("axis")
            if axis is not None and axis not in AXES:
                errors.append(f"{where}.axis: unknown axis {axis!r} (expected one of: {allowed})")
            numbers = {}
            for key in ("low", "high", "resolution"):
                if key in raw_search and not _is_number(raw_search[key]):
                    errors.append(f"{where}.{key}: expected a finite number, got "
                                  f"{raw_search[key]!r}")
                elif key in raw_search:
                    numbers[key] = float(raw_search[key])
            if len(numbers) == 3:
                if numbers["high"] <= numbers["low"]:
                    errors.append(f"{where}.high: expected > low ({numbers['low']}), got "
                                  f"{numbers['high']}")
                if numbers["resolution"] <= 0:
                    errors.append(f"{where}.resolution: expected > 0, got "
                                  f"{numbers['resolution']}")
            if not errors and axis in AXES and len(numbers) == 3:
                search = Search(axis, numbers["low"], numbers["high"], numbers["resolution"])
                # "the boundary instead of the whole axis": an axis searched is not also swept
                axes.pop(axis, None)

    raw_run = data.get("run", {})
    controllers: tuple[str, ...] = ("paper",)
    mode, backend, faults, friction_excess = "in-process", "ipopt", None, None
    rescue = "fatrop"
    time_limit_s = TIME_LIMIT_S
    if not isinstance(raw_run, dict):
        errors.append(f"{source}: run: expected a table [run], got {raw_run!r}")
        raw_run = {}
    predictive = raw_run.get("predictive_obstacle", False)
    if not isinstance(predictive, bool):
        errors.append(f"{source}: run.predictive_obstacle: expected true or false, got "
                      f"{predictive!r}")
        predictive = False
    wheel_slip_limit = raw_run.get("wheel_slip_limit", False)
    if not isinstance(wheel_slip_limit, bool):
        errors.append(f"{source}: run.wheel_slip_limit: expected true or false, got "
                      f"{wheel_slip_limit!r}")
        wheel_slip_limit = False
    friction_estimate = raw_run.get("friction_estimate", False)
    if not isinstance(friction_estimate, bool):
        errors.append(f"{source}: run.friction_estimate: expected true or false, got "
                      f"{friction_estimate!r}")
        friction_estimate = False
    for key in sorted(set(raw_run) - RUN_KEYS):
        errors.append(f"{source}: run: unknown key {key!r} (expected one of {sorted(RUN_KEYS)})")
    if "controller" in raw_run:
        raw = raw_run["controller"]
        raw = [raw] if isinstance(raw, str) else raw
        if not isinstance(raw, list) or not raw or not all(isinstance(c, str) for c in raw):
            errors.append(f"{source}: run.controller: expected a list of names from "
                          f"{', '.join(CONTROLLER_KINDS)}, got {raw_run['controller']!r}")
        else:
            bad = [c for c in raw if c not in CONTROLLER_KINDS]
            if bad:
                errors.append(f"{source}: run.controller: unknown {bad} (expected names from "
                              f"{', '.join(CONTROLLER_KINDS)})")
            if len(set(raw)) != len(raw):
                errors.append(f"{source}: run.controller: names repeat: {raw!r}")
            controllers = tuple(raw)
    if "mode" in raw_run:
        mode = raw_run["mode"]
        if mode not in MODES:
            errors.append(f"{source}: run.mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if "planner_backend" in raw_run:
        backend = raw_run["planner_backend"]
        if backend not in PLANNER_BACKENDS:
            errors.append(f"{source}: run.planner_backend: expected one of "
                          f"{', '.join(PLANNER_BACKENDS)}, got {backend!r}")
    if "planner_rescue" in raw_run:
        rescue = raw_run["planner_rescue"]
        if rescue not in PLANNER_RESCUES:
            errors.append(f"{source}: run.planner_rescue: expected one of "
                          f"{', '.join(PLANNER_RESCUES)}, got {rescue!r}")
        elif backend != "fatrop":
            errors.append(f"{source}: run.planner_rescue: only with planner_backend = "
                          f"\"fatrop\" (the rescue is fatrop's), and it is {backend!r}")
    if "faults" in raw_run:
        faults = raw_run["faults"]
        if not isinstance(faults, str) or not faults:
            errors.append(f"{source}: run.faults: expected a fault spec string, got {faults!r}")
        elif mode != "bus":
            errors.append(f"{source}: run.faults: only with mode = \"bus\" (in-process runs "
                          "have no frames to disturb)")
        else:
            from bus_tools.can.faults import parse_faults
            try:
                parse_faults(faults)
            except (ValueError, MooseHilError) as exc:
                errors.append(f"{source}: run.faults: {exc}")
            if "seed=" in faults:
                errors.append(f"{source}: run.faults: no seed= here: each run's fault seed "
                              "comes from the sweep's seed")
    if "friction_excess" in raw_run:
        friction_excess = raw_run["friction_excess"]
        if friction_excess != "off" and (not _is_number(friction_excess) or
                                         not 0.0 < friction_excess <= FRICTION_EXCESS_MAX):
            errors.append(f"{source}: run.friction_excess: expected \"off\" or a fraction of "
                          f"mu_hat in (0, {FRICTION_EXCESS_MAX:g}], got {friction_excess!r}")
            friction_excess = None
        elif not {"paper", "robust"} & set(controllers):
            errors.append(f"{source}: run.friction_excess: only for the planning controllers "
                          f"(paper, robust), and run.controller is {list(controllers)}")
        elif friction_excess != "off":
            friction_excess = float(friction_excess)
    if "time_limit_s" in raw_run:
        raw = raw_run["time_limit_s"]
        if not _is_number(raw) or raw <= 0:
            errors.append(f"{source}: run.time_limit_s: expected a wall time in seconds > 0, "
                          f"got {raw!r}")
        else:
            time_limit_s = float(raw)

    if base_scenario is not None and base_scenario.obstacle is None:
        for key in [*axes, *([search.axis] if search else [])]:
            if key.startswith("obstacle."):
                errors.append(f"{source}: axes.{key}: the base {base!r} has no obstacle")
    if errors:
        raise SweepSpecError("invalid sweep:\n  " + "\n  ".join(errors))
    spec = SweepSpec(name=name, base=base, base_scenario=base_scenario, seed=seed, axes=axes,
                     controllers=controllers, mode=mode, planner_backend=backend,
                     planner_rescue=rescue, faults=faults,
                     friction_excess=friction_excess, predictive_obstacle=predictive,
                     wheel_slip_limit=wheel_slip_limit, friction_estimate=friction_estimate,
                     time_limit_s=time_limit_s, search=search, source=data)
    count = len(spec.cells()) * len(controllers)
    if count > MAX_RUNS:
        raise SweepSpecError(f"invalid sweep:\n  {source}: {count} cells x controllers, "
                             f"expected at most {MAX_RUNS}")
    _check_cases(spec, source)
    return spec


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file."""
    path = Path(path)
    if not path.is_file():
        raise SweepSpecError(f"sweep file {str(path)!r} does not exist (expected a TOML file)")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise SweepSpecError(f"sweep file {str(path)!r} is not valid TOML: {exc}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepSpecError(f"sweep file {str(path)!r} cannot be read: {exc}") from exc
    return parse_spec(data, source=str(path), base_dir=path.parent)


# -- cases ------------------------------------------------------------------------------------
def base_values(base: Scenario) -> dict[str, float | None]:
    """Every axis at the base's value (None where the base has none: no obstacle, or a road
    whose curvature is not constant)."""
    obstacle = base.obstacle
    kappas = {c.kappa_per_m for c in base.curvature}
    return {
        "initial_speed_kmh": base.initial_speed_kmh,
        "obstacle.from_s_m": obstacle.from_s_m if obstacle else None,
        "obstacle.edge_m": obstacle.edge_m if obstacle else None,
        "obstacle.speed_mps": obstacle.speed_mps if obstacle else None,
        "curvature_per_m": kappas.pop() if len(kappas) == 1 else None,
        "road_half_width_m": base.road_half_width_m,
        "friction": base.friction,
        "ecu.mu_hat_ratio": PAPER_MU_HAT_RATIO,
        "end_s_m": base.end_s_m,
    }


def scenario_dict(base: Scenario, values: dict[str, float | None], name: str) -> dict:
    """The scenario file (as a dict) of ``base`` with the axis ``values`` applied."""
    data = {"name": name, "initial_speed_kmh": values["initial_speed_kmh"],
            "road_half_width_m": values["road_half_width_m"], "end_s_m": values["end_s_m"],
            "stop_speed_mps": base.stop_speed_mps, "friction": values["friction"]}
    if values["curvature_per_m"] is not None:
        data["curvature"] = [{"from_s_m": 0.0, "kappa_per_m": values["curvature_per_m"]}]
    else:
        data["curvature"] = [{"from_s_m": c.from_s_m, "kappa_per_m": c.kappa_per_m}
                             for c in base.curvature]
    if base.obstacle is not None:
        length = base.obstacle.to_s_m - base.obstacle.from_s_m
        start = values["obstacle.from_s_m"]
        data["obstacle"] = {"from_s_m": start, "to_s_m": float(f"{start + length:.12g}"),
                            "edge_m": values["obstacle.edge_m"],
                            "speed_mps": values["obstacle.speed_mps"]}
    return data


def mu_hat_for(values: dict[str, float | None]) -> float:
    """The ECU's friction estimate: the paper's 1.07 scaled by the friction, or the swept
    ratio times the true lumped friction."""
    friction = values["friction"]
    ratio = values["ecu.mu_hat_ratio"]
    if ratio == PAPER_MU_HAT_RATIO:
        return PlannerParams().mu_hat * friction  # exactly 1.07 on the dry road
    return ratio * LUMPED_FRICTION * friction


def make_case(spec: SweepSpec, index: int, cell: dict[str, float], controller: str,
              search_cell: int = -1, search_step: int = -1) -> Case:
    """The case of ``cell`` (swept axis values, the search axis included when searching)."""
    values = {**base_values(spec.base_scenario), **cell}
    # the scenario file says nothing of the run's position: the run key (what --resume
    # matches) stays the same when the sweep file gains or loses values
    name = f"{spec.name}-{controller}"
    data = scenario_dict(spec.base_scenario, values, name)
    scenario = scenario_from_dict(data, source=name)
    header = (f"sweep {spec.name!r}, controller {controller}: " +
              ", ".join(f"{k} = {v!r}" for k, v in cell.items()))
    return Case(index=index, values=values, controller=controller, mode=spec.mode,
                seed=spec.seed, base=spec.base, scenario_toml=scenario_to_toml(scenario, header),
                mu_hat=mu_hat_for(values), planner_backend=spec.planner_backend,
                planner_rescue=spec.planner_rescue,
                faults=spec.faults, search_cell=search_cell, search_step=search_step,
                friction_excess=spec.friction_excess if controller != "aeb" else None,
                predictive_obstacle=spec.predictive_obstacle and controller != "aeb",
                wheel_slip_limit=spec.wheel_slip_limit,
                friction_estimate=spec.friction_estimate,
                time_limit_s=spec.time_limit_s)


def grid_cases(spec: SweepSpec) -> list[Case]:
    """Every run of a grid sweep (no [search]), cells in file order, controllers innermost."""
    cases = []
    for cell in spec.cells():
        for controller in spec.controllers:
            cases.append(make_case(spec, len(cases), cell, controller))
    return cases


def _check_cases(spec: SweepSpec, source: str) -> None:
    """Every combination must make a valid scenario: name the bad ones (the first few)."""
    errors: list[str] = []
    cells = spec.cells()
    probes = [spec.search.low, spec.search.high] if spec.search else [None]
    for cell in cells:
        for probe in probes:
            full = dict(cell) if probe is None else {**cell, spec.search.axis: probe}
            values = {**base_values(spec.base_scenario), **full}
            try:
                scenario_from_dict(scenario_dict(spec.base_scenario, values, "case"),
                                   source="case")
            except ScenarioError as exc:
                detail = str(exc).replace("invalid scenario:\n  ", "").replace("\n  ", "; ")
                errors.append(f"{source}: the combination {full} is not a valid scenario: "
                              f"{detail}")
            if values["ecu.mu_hat_ratio"] is not None and not 0.05 <= mu_hat_for(values) <= 2.5:
                errors.append(f"{source}: the combination {full} gives mu_hat "
                              f"{mu_hat_for(values):.3g}, expected [0.05, 2.5]")
            if len(errors) >= 10:
                break
        if len(errors) >= 10:
            errors.append("... (more combinations like these)")
            break
    if errors:
        raise SweepSpecError("invalid sweep:\n  " + "\n  ".join(errors))

