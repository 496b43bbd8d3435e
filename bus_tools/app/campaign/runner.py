"""One case, one run, one result row (docs/campaign.md). A run that raises is a row with its
error, never an exception: a sweep never loses a run and never stops on one.

In-process runs reuse one planner per worker process and planner setting (building the NLP
costs a few hundred milliseconds; a solve keeps no state between plans other than what the
controller passes in, so a reused planner gives the same plans bit for bit).
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import OrderedDict
from pathlib import Path

from bus_tools.host.allocator import relax_trim_threshold
from plant.params import GRAVITY_MPS2

from .results import TIME_LIMIT_NAME
from .spec import LUMPED_FRICTION, Case

log = logging.getLogger(__name__)

BUS_RUN_KILL_GRACE_S = 5.0
"""A bus run past its time limit gets SIGTERM, then after this SIGKILL (its process group)."""
RUNAWAY_PAST_EDGE_M = 2.0
"""A run that goes further than this past the road edge has run away."""

_UNDER_WAY: dict[str, float] = {}
"""This process's runs under way: run key -> ``time.monotonic()`` at their start."""

_PLANNERS: OrderedDict = OrderedDict()
_PLANNER_CACHE_SIZE = 4


def _planner(settings):
    """This process's planner for ``settings`` (built once, kept for the next runs)."""
    from ecu.planner import MotionPlanner
    key = (settings.planner, settings.solver)
    planner = _PLANNERS.get(key)
    if planner is None:
        planner = MotionPlanner(settings.planner, settings.solver)
        _PLANNERS[key] = planner
        while len(_PLANNERS) > _PLANNER_CACHE_SIZE:
            _PLANNERS.popitem(last=False)
    else:
        _PLANNERS.move_to_end(key)
    return planner


_MODEL = None


def _plant_model():
    """This process's plant model (its tick functions compiled or loaded once)."""
    global _MODEL
    if _MODEL is None:
        from plant.model import PlantModel
        _MODEL = PlantModel()
    return _MODEL


def dask_setup(worker=None) -> None:
    """Dask's preload hook (``LocalCluster(preload=[this module])``, ``dask worker --preload
    bus_tools.app.campaign.runner``): a new worker imports the models and builds the plant model,
    the paper's planner and its follower before it takes its first run, so that runs measure
    runs."""
    from ecu.controller import ControllerSettings
    from ecu.follower import prepare
    _plant_model().prepare()
    _planner(ControllerSettings())
    prepare(ControllerSettings().follower)


def _settings(case: Case):
    from dataclasses import replace
    from ecu.controller import ControllerSettings
    from ecu.planner import SolverSettings
    from ecu.variants import controller_settings, wheel_options
    base = replace(ControllerSettings(),
                   solver=SolverSettings(backend=case.planner_backend,
                                         rescue_backend=case.planner_rescue),
                   predictive_obstacle=case.predictive_obstacle,
                   **wheel_options(case.wheel_slip_limit, case.friction_estimate))
    settings = controller_settings(case.controller, case.mu_hat, base)
    if case.friction_excess is not None:  # "off": every solved plan, as the paper
        settings = replace(settings, friction_excess=None if case.friction_excess == "off"
                           else float(case.friction_excess))
    return settings


def scenario_of(case: Case):
    from plant.scenario import scenario_from_dict
    return scenario_from_dict(tomllib.loads(case.scenario_toml), source=f"case {case.index}")


def braking_limit_kmh(distance_m: float, friction: float) -> float:
    """The highest speed from which braking alone stops a point mass within ``distance_m``
    (v^2 / (2 mu g) <= d, mu = 1.19 times the friction)."""
    return 3.6 * math.sqrt(2 * LUMPED_FRICTION * friction * GRAVITY_MPS2 * distance_m)


def swerve_limit_kmh(distance_m: float, edge_m: float, friction: float) -> float:
    """The highest speed at which a point mass still swerves ``edge_m`` aside within
    ``distance_m`` (0.5 mu g (d / v)^2 >= edge)."""
    if edge_m <= 0:
        return math.inf
    return 3.6 * distance_m * math.sqrt(LUMPED_FRICTION * friction * GRAVITY_MPS2 / (2 * edge_m))


def swerve_margin_on_curve(speed_kmh: float, distance_m: float, edge_m: float,
                           friction: float, kappa_per_m: float) -> float:
    """``swerve_margin`` on a road of constant curvature ``kappa_per_m``: 0.5 a (d / v)^2 /
    edge with a = mu g - v^2 kappa, the lateral acceleration a point mass that follows the
    road has left toward the side the car passes on (positive e, the side a positive kappa
    curves to: e'' = a_lat - v^2 kappa). A left curve takes v^2 kappa of the friction, a right
    curve gives it. 0 when the curve takes all of it. The parabola is the small-angle one: a
    point mass at that acceleration reaches a little more (up to 5 % at 100 km/h and margins
    0.8-1.9, tests/test_sweep.py), so a case counted with room has it."""
    if edge_m <= 0:
        return math.inf
    speed = speed_kmh / 3.6
    lateral = max(LUMPED_FRICTION * friction * GRAVITY_MPS2 - speed**2 * kappa_per_m, 0.0)
    return 0.5 * lateral * (distance_m / speed) ** 2 / edge_m


def physics(case: Case) -> dict:
    """What physics allows in this case, from the two limits above: ``braking_suffices``,
    ``swerve_margin`` = 0.5 mu g (d / v)^2 / edge = (swerve limit / v)^2, and
    ``swerve_margin_on_curve`` (None where the road's curvature is not constant)."""
    values = case.values
    distance = values.get("obstacle.from_s_m")
    edge = values.get("obstacle.edge_m")
    if distance is None or edge is None:
        return {"braking_suffices": None, "swerve_margin": None, "swerve_margin_on_curve": None}
    speed_kmh = values["initial_speed_kmh"]
    friction = values["friction"]
    kappa = values.get("curvature_per_m")
    return {"braking_suffices": bool(speed_kmh <= braking_limit_kmh(distance, friction)),
            "swerve_margin": float((swerve_limit_kmh(distance, edge, friction) / speed_kmh)**2),
            "swerve_margin_on_curve": None if kappa is None else float(
                swerve_margin_on_curve(speed_kmh, distance, edge, friction, kappa))}


def runs_under_way() -> dict[str, float]:
    """This process's runs under way and how long each has been going, s (what the engine's
    time limit asks every worker, ``Client.run``: it answers from the worker's event loop while
    a run holds the task thread, as casadi's solvers release the GIL)."""
    now = time.monotonic()
    return {key: now - start for key, start in list(_UNDER_WAY.items())}


def run_watched(task, case: Case) -> dict:
    """``task(case)`` (``run_case``, or a test's) counted among ``runs_under_way`` while it
    runs: what the engine submits."""
    _UNDER_WAY[case.run_key] = time.monotonic()
    try:
        return task(case)
    finally:
        _UNDER_WAY.pop(case.run_key, None)


def run_case(case: Case) -> dict:
    """Run ``case`` and return its result row (the columns of ``results.SCHEMA``)."""
    relax_trim_threshold()  # a worker of any cluster, preloaded or not (host.allocator)
    started = time.perf_counter()
    try:
        if case.mode == "in-process":
            summary = _run_in_process(case)
        elif case.mode == "bus":
            summary = _run_on_bus(case)
        else:
            raise ValueError(f"mode {case.mode!r}: expected in-process or bus")
        row = outcome(case, summary)
    except Exception as exc:  # noqa: BLE001 - every failure becomes the row's error
        log.warning("run %d (%s) failed: %s", case.index, case.run_key, exc, exc_info=True)
        row = outcome(case, None, error=f"{type(exc).__name__}: {exc}")
    row["wall_time_s"] = time.perf_counter() - started
    return row


def _run_in_process(case: Case) -> dict:
    from dataclasses import replace
    from ecu.controller import Controller
    from bus_tools.app.closed_loop import run_closed_loop
    settings = _settings(case)
    # a lowered mu_hat's planner (--friction-estimate), never compiled: execution.other_planner
    uncompiled = replace(settings, solver=replace(settings.solver, jit=False))
    controller = Controller(settings, planner=_planner(settings),
                            planner_for=lambda params: _planner(replace(uncompiled,
                                                                        planner=params)))
    result = run_closed_loop(scenario_of(case), settings, controller=controller,
                             keep_trace=False, model=_plant_model())
    return result.summary


def _run_on_bus(case: Case) -> dict:
    """``moose-hil run`` in lockstep, ECU and plant as two processes on a bus of their own: a
    private network namespace per run (udp_multicast on its ``lo``), so parallel runs never
    hear each other."""
    from bus_tools.host.netns import can_unshare, private_netns_command
    if not can_unshare():
        raise RuntimeError("bus mode needs a private network namespace per run (root and "
                           "unshare): run the sweep as root, or use mode = \"in-process\"")
    with tempfile.TemporaryDirectory(prefix="moose-hil-sweep-run-") as tmp:
        scenario_file = Path(tmp) / "scenario.toml"
        scenario_file.write_text(case.scenario_toml)
        summary_file = Path(tmp) / "summary.json"
        argv = [sys.executable, "-m", "bus_tools.app.cli", "run", "--scenario", str(scenario_file),
                "--mode", "lockstep", "--interface", "udp_multicast", *case.run_options(),
                "--summary", str(summary_file)]
        env = dict(os.environ, RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
        proc = _run_with_time_limit(private_netns_command(argv), env, case.time_limit_s)
        if not summary_file.exists():
            raise RuntimeError(f"the bus run wrote no summary (exit {proc.returncode}): "
                               f"{proc.stderr.strip()[-400:]}")
        summary = json.loads(summary_file.read_text())
        if proc.returncode != 0:
            summary["end_reason"] = f"{summary.get('end_reason')} (exit {proc.returncode})"
        return summary


def _run_with_time_limit(argv: list[str], env: dict, time_limit_s: float):
    """``subprocess.run`` in a process group of its own, all of which is stopped at the time
    limit: ``moose-hil run`` starts the ECU and the plant as its children, which a kill of the
    parent alone would leave running."""
    with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          env=env, start_new_session=True) as proc:
        try:
            stdout, stderr = proc.communicate(timeout=time_limit_s)
        except subprocess.TimeoutExpired:
            for sig, wait_s in ((signal.SIGTERM, BUS_RUN_KILL_GRACE_S), (signal.SIGKILL, None)):
                try:
                    os.killpg(proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    proc.communicate(timeout=wait_s)
                    break
                except subprocess.TimeoutExpired:
                    continue
            raise TimeoutError(f"the bus run took more than {TIME_LIMIT_NAME} = "
                               f"{time_limit_s:g} s and was stopped") from None
    return subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr)


def outcome(case: Case, summary: dict | None, error: str | None = None) -> dict:
    """The row of ``case`` from a run summary (or from its error)."""
    row = {key: case.values.get(key) for key in case.values}
    row.update({"controller": case.controller, "seed": case.seed, "mode": case.mode,
                "run_index": case.index, "run_key": case.run_key, "base": case.base,
                "mu_hat": case.mu_hat, "search_cell": case.search_cell,
                "search_step": case.search_step, **physics(case)})
    if summary is None:
        row.update({"v_at_obstacle_kmh": None, "reached_obstacle": None,
                    "min_obstacle_clearance_m": None, "max_abs_e_m": None, "collision": None,
                    "off_road": None, "final_speed_kmh": None, "max_past_road_edge_m": None,
                    "off_road_distance_m": None, "off_road_time_s": None,
                    "end_reason": None, "plans_count": None, "plans_failed": None,
                    "mu_hat_final": None, "mu_hat_changes": None, "plans_missed": None,
                    "runaway": None, "sim_time_s": None, "safe": False, "error": error})
        return row
    plans = summary.get("plans", {})
    estimate = summary.get("friction_estimate") or {}
    reached = summary.get("reached_obstacle")
    if reached is None:  # an older summary: the speed alone tells
        reached = summary.get("v_at_obstacle_kmh") is not None
    # the judge's own measure where the summary has it (a summary of an older plant: |e| past
    # the half width)
    past_edge = float(summary.get("max_past_edge_m",
                                  max(0.0, float(summary["max_abs_e_m"])
                                      - case.values["road_half_width_m"])))
    end_reason = str(summary.get("end_reason", ""))
    stopped_or_ended = ("stopped" in end_reason or "end_s" in end_reason
                        or "until_s" in end_reason)
    row.update({
        "v_at_obstacle_kmh": summary.get("v_at_obstacle_kmh") if reached else None,
        "reached_obstacle": bool(reached),
        "min_obstacle_clearance_m": float(summary["min_obstacle_clearance_m"]),
        "max_abs_e_m": float(summary["max_abs_e_m"]),
        "collision": bool(summary["collision"]),
        "off_road": bool(summary["off_road"]),
        "final_speed_kmh": float(summary["final_speed_kmh"]),
        "max_past_road_edge_m": past_edge,
        "off_road_distance_m": summary.get("off_road_distance_m"),
        "off_road_time_s": summary.get("off_road_time_s"),
        "end_reason": end_reason,
        "plans_count": int(plans.get("count", 0)),
        "plans_failed": int(plans.get("failed", 0)),
        # the friction estimate's last mu_hat and how often it changed (--friction-estimate;
        # null without it): a campaign shows an estimate that switches planners back and forth
        "mu_hat_final": estimate.get("mu_hat_final"),
        "mu_hat_changes": None if not estimate else len(estimate.get("changes", ())),
        "plans_missed": int(plans.get("missed", 0)),
        "runaway": bool(past_edge > RUNAWAY_PAST_EDGE_M or not stopped_or_ended),
        "sim_time_s": float(summary["sim_time_s"]),
        "safe": not summary["collision"] and not summary["off_road"],
        "error": error,
    })
    return row
