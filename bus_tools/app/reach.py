"""``moose-hil reach``: could the car itself have been safe? (docs/campaign.md, "Could the car
have done it")

For one scenario, or for every unsafe run of a sweep, the search of ``plant.reachability``
looks for the input history that keeps the largest margin from the moose and the road's edges,
starting from the closed-loop run of a controller, and flies the inputs it finds through the
plant's own ticks to check them. The answer separates the runs a controller lost although the
car could pass (its fault) from those where no trajectory was found (the physics, or a search
that did not find it: the problem is not convex).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from bus_tools.errors import MooseHilError

from .options import write_json

# the plant's search and the closed loop import casadi: loaded when used, so that the CLI's
# parser (which reads GUESS_CHOICES) starts without them
log = logging.getLogger(__name__)

REACH_RESULTS = "reach.parquet"
REACH_SUMMARY = "reach.json"
GUESS_CHOICES = ("robust", "paper", "aeb", "braking")
DEFAULT_STARTS = ("robust", "paper", "braking")
"""The starts tried in turn: where one finds nothing, another often does."""
_COMMAND_FIELDS = ("steer_rate", "T_1", "T_2", "T_3", "T_4")
# the margin the flown inputs must keep for the car to be called able: the replay is the
# evidence (the search's own margin is the collocated trajectory's, which the open-loop replay
# leaves by millimetres, and an iterate at IPOPT's limit may be infeasible)
CLAIMED_MARGIN_M = 0.01


class ReachError(MooseHilError):
    """A sweep directory that cannot be searched."""


@dataclass
class ReachReport:
    """One scenario's answer (the row of ``reach.parquet``)."""

    scenario: str
    guess: str
    """Where the search started: a controller's closed-loop run, or straight braking."""
    guess_safe: bool | None
    """The judge's verdict on that run (None for straight braking: not run)."""
    guess_clearance_m: float | None
    margin_m: float
    """The search's own margin, the collocated trajectory's: >= 0 clears moose and edges by
    it, < 0 fails by it (an iterate at IPOPT's limit may say less than its inputs fly)."""
    car_could: bool
    """The search's inputs, flown through the plant (``replay_inputs``), are safe with at
    least ``CLAIMED_MARGIN_M`` (``replay_margin_m``): a trajectory that exists, found by the
    search whether or not IPOPT converged."""
    converged: bool
    status: str
    iterations: int
    search_s: float
    """Wall time of the searches, all starts together."""
    v_at_obstacle_kmh: float
    replay_safe: bool
    replay_clearance_m: float
    replay_past_edge_m: float
    replay_margin_m: float
    """The flown run's own margin m: its least distance from the moose over the span and from
    both road edges (``plant.reachability.replay_inputs``). ``car_could`` is this >= 1 cm."""
    starts: str = ""
    """Each start tried and its best margin, in order (``robust -0.229; paper -0.143``)."""

    def as_dict(self) -> dict:
        return asdict(self)


REPORT_FIELDS = tuple(f.name for f in fields(ReachReport))


def guess_from_trace(trace):
    """A closed-loop run's trace as the search's start (``plant.reachability.Guess``)."""
    from plant.model import STATE_NAMES
    from plant.reachability import Guess
    columns = trace.columns()
    return Guess(columns["time_s"], np.column_stack([columns[n] for n in STATE_NAMES]),
                 np.column_stack([columns[n] for n in _COMMAND_FIELDS]))


def reach_from(scenario, guess: str = "robust", controller_settings_=None, settings=None,
               model=None) -> ReachReport:
    """Search ``scenario`` (a ``plant.scenario.Scenario``) from one start: the run of
    controller ``guess`` (its settings: ``controller_settings_``, default the controller's
    own) or straight braking; ``settings``: ``plant.reachability.ReachSettings``."""
    from plant.reachability import (ReachSettings, best_margin, replay_inputs,
                                    straight_braking_guess)

    from .closed_loop import run_closed_loop
    settings = settings or ReachSettings()
    if guess not in GUESS_CHOICES:
        raise ReachError(f"guess {guess!r}: expected one of {', '.join(GUESS_CHOICES)}")
    guess_safe = guess_clearance = None
    if guess == "braking":
        start = straight_braking_guess(scenario, model)
    else:
        from ecu.variants import controller_settings
        run = run_closed_loop(scenario, controller_settings_ or controller_settings(guess),
                              model=model)
        outcome = run.run_summary.outcome
        guess_safe = not (outcome.collision or outcome.off_road)
        guess_clearance = float(outcome.min_obstacle_clearance_m)
        start = guess_from_trace(run.trace)
    started = time.perf_counter()
    result = best_margin(scenario, start, settings, model)
    search_s = time.perf_counter() - started
    judged = replay_inputs(scenario, result, model)
    replay_safe = not (judged["collision"] or judged["off_road"])
    replay_margin = float(judged["margin_m"])
    return ReachReport(
        scenario=scenario.name, guess=guess, guess_safe=guess_safe,
        guess_clearance_m=guess_clearance, margin_m=result.margin_m,
        # the inputs flown through the plant decide, whatever the search's own verdict
        car_could=bool(replay_safe and replay_margin >= CLAIMED_MARGIN_M),
        converged=result.converged, status=result.status, iterations=result.iterations,
        search_s=search_s, v_at_obstacle_kmh=result.speed_at_obstacle_kmh,
        replay_safe=replay_safe,
        replay_clearance_m=float(judged["min_obstacle_clearance_m"]),
        replay_past_edge_m=float(judged["max_past_edge_m"]),
        replay_margin_m=replay_margin,
        starts=f"{guess} {result.margin_m:+.3f}")


def reach(scenario, guesses=DEFAULT_STARTS, controller_settings_=None, settings=None,
          model=None) -> ReachReport:
    """Search ``scenario`` from each start of ``guesses`` in turn until one finds a
    trajectory the replay confirms (the problem is not convex: another start can find what
    the first did not); the report of the best start (confirmed first, then the largest
    margin), with every start's margin in ``starts`` and the time of all in ``search_s``.
    ``controller_settings_``: a start's controller settings by its name (default: the
    controller's own)."""
    if isinstance(guesses, str):
        guesses = (guesses,)
    if not guesses:
        raise ReachError("guesses: expected at least one start")
    by_kind = controller_settings_ or {}
    best: ReachReport | None = None
    tried, total_s = [], 0.0
    for guess in dict.fromkeys(guesses):
        report = reach_from(scenario, guess, by_kind.get(guess), settings, model)
        tried.append(report.starts)
        total_s += report.search_s
        if best is None or (report.car_could, report.margin_m) > (best.car_could,
                                                                   best.margin_m):
            best = report
        if best.car_could:
            break
    return replace(best, search_s=total_s, starts="; ".join(tried))


# -- over a sweep's unsafe runs ---------------------------------------------------------------
def _reach_case(case, settings) -> dict:
    """A Dask task: one unsafe run of a sweep, searched from its own controller's run first."""
    from .campaign.runner import _plant_model, _settings, scenario_of
    from ecu.variants import controller_settings
    row = {"run_index": case.index, "controller": case.controller, **case.values,
           **{name: None for name in REPORT_FIELDS}, "error": None}
    try:
        # the run's own controller first, as the sweep ran it; the others as they are
        by_kind = {kind: controller_settings(kind, case.mu_hat) for kind in DEFAULT_STARTS
                   if kind != "braking"}
        by_kind[case.controller] = _settings(case)
        report = reach(scenario_of(case), guesses=(case.controller, *DEFAULT_STARTS),
                       controller_settings_=by_kind, settings=settings,
                       model=_plant_model())
        row.update(report.as_dict())
    except Exception as exc:  # noqa: BLE001 - a row with its error, never a lost run
        log.exception("reach run %d", case.index)
        row["error"] = f"{type(exc).__name__}: {exc}"
    return row


def unsafe_cases(out_dir: Path, controller: str, goal: str | None = None) -> list:
    """The sweep's unsafe runs of ``controller``, rebuilt as the cases that ran them; with
    ``goal`` (a name of ``campaign.results.GOALS``) only those in that goal's cases."""
    import pyarrow.parquet as pq

    from .campaign.results import GOALS
    from .campaign.spec import SweepSpecError, make_case, parse_spec
    if goal is not None and goal not in GOALS:
        raise ReachError(f"goal {goal!r}: expected one of {', '.join(GOALS)}")
    results = out_dir / "results.parquet"
    summary_path = out_dir / "summary.json"
    if not results.exists() or not summary_path.exists():
        raise ReachError(f"{str(out_dir)!r}: expected a sweep's results (results.parquet and "
                         "summary.json, as moose-hil sweep --out writes them)")
    summary = json.loads(summary_path.read_text())
    try:
        spec = parse_spec(summary["spec"], source=f"{summary_path}: spec", base_dir=Path.cwd())
    except SweepSpecError as exc:
        raise ReachError(f"{summary_path}: the sweep's spec no longer loads: {exc}") from exc
    if controller not in spec.controllers:
        raise ReachError(f"controller {controller!r}: expected one of the sweep's "
                         f"{', '.join(spec.controllers)}")
    names = list(spec.axes) + ([spec.search.axis] if spec.search else [])
    cases = []
    for row in pq.read_table(results).to_pylist():
        if row["controller"] != controller or row["safe"] or row["error"] is not None:
            continue
        if goal is not None and not GOALS[goal](row):
            continue
        cell = {name: row[name] for name in dict.fromkeys(names)}
        case = make_case(spec, row["run_index"], cell, controller, row["search_cell"],
                         row["search_step"])
        if case.run_key != row["run_key"]:
            log.warning("run %d: its case no longer rebuilds the same (run key %s, was %s): "
                        "left out", row["run_index"], case.run_key, row["run_key"])
            continue
        cases.append(case)
    return cases


def reach_sweep(out_dir: Path, controller: str = "robust", *, workers: int | None = None,
                scheduler: str | None = None, settings=None, limit: int | None = None,
                goal: str | None = None, on_row=None) -> dict:
    """Search every unsafe run of ``controller`` in the sweep at ``out_dir`` on Dask; writes
    ``reach.parquet`` (a row per run) and ``reach.json`` (the counts) after every run, so
    that an interrupted or killed command keeps what it did. Returns the counts."""
    from plant.reachability import ReachSettings

    from .campaign.engine import dask_client
    settings = settings or ReachSettings()
    out_dir = Path(out_dir)
    cases = unsafe_cases(out_dir, controller, goal)
    if limit is not None:
        cases = cases[:limit]
    rows: list[dict] = []
    started = time.perf_counter()

    def flush() -> dict:
        # after every row: a search takes a minute, so a killed command loses at most the
        # rows still running
        rows.sort(key=lambda r: r["run_index"])
        if rows:
            import pyarrow as pa
            import pyarrow.parquet as pq
            partial = out_dir / (REACH_RESULTS + ".partial")
            pq.write_table(pa.Table.from_pylist(rows), partial)
            os.replace(partial, out_dir / REACH_RESULTS)  # never a half-written table
        counts = reach_counts(rows, len(cases))
        counts.update(wall_time_s=time.perf_counter() - started, controller=controller,
                      goal=goal, settings=asdict(settings))
        write_json(out_dir / REACH_SUMMARY, counts)
        return counts

    client, cluster = dask_client(scheduler, workers)
    try:
        from distributed import as_completed
        futures = [client.submit(_reach_case, case, settings, pure=False) for case in cases]
        for future in as_completed(futures):
            row = future.result()
            rows.append(row)
            flush()
            if on_row is not None:
                on_row(row, len(rows), len(cases))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        counts = flush()
    return counts


def reach_counts(rows: list[dict], total: int) -> dict:
    """How many of the searched runs the car could have passed safely."""
    done = [r for r in rows if r["error"] is None]
    could = [r for r in done if r["car_could"]]
    return {"runs": total, "searched": len(done), "errors": len(rows) - len(done),
            "car_could": len(could), "none_found": len(done) - len(could),
            "margin_m_median": (float(np.median([r["replay_margin_m"] for r in could]))
                                if could else None)}


def settings_with(intervals: int | None):
    """The default ``ReachSettings``, or every phase's intervals scaled to ``intervals`` in
    all."""
    from plant.reachability import ReachSettings
    settings = ReachSettings()
    if intervals is None:
        return settings
    total = settings.intervals_before + settings.intervals_span + settings.intervals_after
    scale = intervals / total
    return replace(settings,
                   intervals_before=max(2, round(settings.intervals_before * scale)),
                   intervals_span=max(2, round(settings.intervals_span * scale)),
                   intervals_after=max(2, round(settings.intervals_after * scale)))
