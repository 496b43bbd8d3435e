"""The sweep's outputs (docs/campaign.md): ``results.parquet`` (one row per run), written in
batches under ``parts/`` while the sweep runs and joined at the end, every file atomically;
``summary.json``; ``failures/`` (the scenario and the replay command of every unsafe or
errored run).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shlex
import uuid
from collections import Counter
from importlib import metadata
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .spec import AXES, Case, SweepSpec

log = logging.getLogger(__name__)

OUTCOME_FIELDS: dict[str, pa.DataType] = {
    "v_at_obstacle_kmh": pa.float64(),
    "reached_obstacle": pa.bool_(),
    "min_obstacle_clearance_m": pa.float64(),
    "max_abs_e_m": pa.float64(),
    "collision": pa.bool_(),
    "off_road": pa.bool_(),
    "final_speed_kmh": pa.float64(),
    "max_past_road_edge_m": pa.float64(),
    "off_road_distance_m": pa.float64(),
    "off_road_time_s": pa.float64(),
    "end_reason": pa.string(),
    "plans_count": pa.int64(),
    "plans_failed": pa.int64(),
    "mu_hat_final": pa.float64(),
    "mu_hat_changes": pa.int64(),
    "runaway": pa.bool_(),
    "sim_time_s": pa.float64(),
    "safe": pa.bool_(),
    "error": pa.string(),
}
"""What a run gives; the same bit for bit on 1 worker, N workers or a cluster."""
TIMING_FIELDS: dict[str, pa.DataType] = {
    "plans_missed": pa.int64(),
    "wall_time_s": pa.float64(),
}
"""Measured, so machine-dependent: ``plans_missed`` counts plans whose solve took longer than
the time to drive 2 m (in-process and lockstep runs use them anyway: the outcome does not
depend on it)."""
CASE_FIELDS: dict[str, pa.DataType] = {
    **{axis: pa.float64() for axis in AXES},
    "controller": pa.string(),
    "seed": pa.int64(),
    "mode": pa.string(),
    "base": pa.string(),
    "mu_hat": pa.float64(),
    "run_index": pa.int64(),
    "run_key": pa.string(),
    "search_cell": pa.int64(),
    "search_step": pa.int64(),
    "braking_suffices": pa.bool_(),
    "swerve_margin": pa.float64(),
    "swerve_margin_on_curve": pa.float64(),
}
SCHEMA = pa.schema([(name, kind) for name, kind in
                    {**CASE_FIELDS, **OUTCOME_FIELDS, **TIMING_FIELDS}.items()])
PARTS = "parts"
RESULTS = "results.parquet"


def _atomic_table(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _atomic_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def table_of(rows: list[dict]) -> pa.Table:
    return pa.Table.from_pylist([{name: row.get(name) for name in SCHEMA.names}
                                 for row in rows], schema=SCHEMA)


class ResultStore:
    """The rows of one sweep directory: what earlier (interrupted) runs left, and new batches."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.rows: dict[str, dict] = {}
        self._pending: list[dict] = []
        self._part = 0

    def has_results(self) -> bool:
        return (self.out_dir / RESULTS).exists() or any((self.out_dir / PARTS).glob("*.parquet"))

    def load(self) -> int:
        """Read the rows already in the directory (``--resume``); returns how many."""
        files = sorted((self.out_dir / PARTS).glob("part-*.parquet"))
        if (self.out_dir / RESULTS).exists():
            files.insert(0, self.out_dir / RESULTS)
        for path in files:
            try:
                table = pq.read_table(path)
            except (OSError, pa.ArrowInvalid) as exc:  # a file cut short: its runs run again
                log.warning("skipping unreadable %s: %s", path, exc)
                continue
            for row in table.to_pylist():
                self.rows[row["run_key"]] = row
            if path.name.startswith("part-"):
                self._part = max(self._part, int(path.stem.split("-")[1]))
        return len(self.rows)

    @property
    def unflushed(self) -> int:
        """Rows added since the last flush."""
        return len(self._pending)

    def add(self, row: dict) -> None:
        self.rows[row["run_key"]] = row
        self._pending.append(row)

    def flush(self) -> None:
        """Write the rows added since the last flush as one part (atomically)."""
        if not self._pending:
            return
        self._part += 1
        _atomic_table(table_of(self._pending), self.out_dir / PARTS / f"part-{self._part:05d}"
                      ".parquet")
        self._pending = []

    def finish(self, keys: list[str]) -> pa.Table:
        """``results.parquet`` with the rows of ``keys`` in the sweep's order (``run_index``),
        then the parts go (each of their rows is in it)."""
        self.flush()
        rows = sorted((self.rows[k] for k in keys if k in self.rows),
                      key=lambda row: row["run_index"])
        table = table_of(rows)
        _atomic_table(table, self.out_dir / RESULTS)
        for part in (self.out_dir / PARTS).glob("part-*.parquet"):
            part.unlink()
        # a batch half-written when an earlier sweep was killed: never read, its runs ran again
        for partial in (self.out_dir / PARTS).glob(".part-*.partial"):
            partial.unlink()
        if (self.out_dir / PARTS).is_dir() and not any((self.out_dir / PARTS).iterdir()):
            (self.out_dir / PARTS).rmdir()
        return table


def versions() -> dict[str, str]:
    names = ("moose-hil", "casadi", "numpy", "cantools", "python-can", "dask", "distributed",
             "pyarrow")
    out = {"python": platform.python_version(), "machine": platform.machine(),
           "system": f"{platform.system()} {platform.release()}"}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


TIME_LIMIT_NAME = "run.time_limit_s"
"""Named in the error of every run stopped at its time limit, by the engine or by the bus run
itself: what ``timed_out`` looks for."""


def timed_out(row: dict) -> bool:
    """Whether ``row`` is a run stopped at its time limit (the engine's or the bus run's own):
    ``--resume`` runs it again, perhaps under a longer limit."""
    error = row.get("error") or ""
    return error.startswith("TimeoutError:") and TIME_LIMIT_NAME in error


def counts_by_controller(rows: list[dict]) -> dict[str, dict[str, int]]:
    out: dict[str, Counter] = {}
    for row in rows:
        c = out.setdefault(row["controller"], Counter())
        c["runs"] += 1
        if row["error"] is not None:
            c["errors"] += 1
            c["timed_out"] += timed_out(row)
            continue
        c["safe" if row["safe"] else "unsafe"] += 1
        c["collision"] += bool(row["collision"])
        c["off_road"] += bool(row["off_road"])
        c["runaway"] += bool(row["runaway"])
    keys = ("runs", "safe", "unsafe", "errors", "timed_out", "collision", "off_road",
            "runaway")
    return {name: {k: int(c.get(k, 0)) for k in keys} for name, c in out.items()}


TWICE_THE_ROOM = 2.0
"""A case has twice the room when a point mass swerves twice the needed offset aside before
the obstacle (``swerve_margin`` >= 2): where a controller should pass whatever its lags."""


def _cell(row: dict) -> tuple:
    """What makes two rows the same case for different controllers."""
    return tuple(row[axis] for axis in AXES)


GOALS = {
    "twice_the_room": lambda row: (row["swerve_margin"] or 0.0) >= TWICE_THE_ROOM,
    "twice_the_room_on_curve": lambda row: (row["swerve_margin_on_curve"] or 0.0)
    >= TWICE_THE_ROOM,
    "braking_suffices": lambda row: bool(row["braking_suffices"]),
}
"""The cases where physics says a controller should be safe, by name (the goals of
docs/campaign.md): each a test of a results row."""


def goals_by_controller(rows: list[dict]) -> dict[str, dict[str, int | None]]:
    """Per controller, its unsafe runs among the cases where physics says it should be safe
    (docs/campaign.md, summary.json): with twice the room (``swerve_margin`` >= 2), the same
    with the road's curvature (``swerve_margin_on_curve``), where braking alone stops a point
    mass (``braking_suffices``), and where ``aeb`` is safe in the same case (None without
    ``aeb`` in the sweep). Errored runs count in none of them."""
    aeb_safe = {_cell(row): bool(row["safe"]) for row in rows
                if row["controller"] == "aeb" and row["error"] is None}
    with_aeb = any(row["controller"] == "aeb" for row in rows)
    out: dict[str, Counter] = {}
    for row in rows:
        c = out.setdefault(row["controller"], Counter())
        if row["error"] is not None:
            continue
        unsafe = not row["safe"]
        for name, holds in GOALS.items():
            if holds(row):
                c[f"cases_{name}"] += 1
                c[f"unsafe_{name}"] += unsafe
        if unsafe and aeb_safe.get(_cell(row), False):
            c["unsafe_where_aeb_safe"] += 1
    keys = [f"{kind}_{name}" for name in GOALS for kind in ("cases", "unsafe")]
    return {name: {**{k: int(c.get(k, 0)) for k in keys},
                   "unsafe_where_aeb_safe": int(c.get("unsafe_where_aeb_safe", 0))
                   if with_aeb else None}
            for name, c in out.items()}


def write_summary(out_dir: Path, spec: SweepSpec, rows: list[dict], extra: dict) -> dict:
    summary = {"name": spec.name, "base": spec.base, "mode": spec.mode,
               "controllers": list(spec.controllers),
               "counts": counts_by_controller(rows), "goals": goals_by_controller(rows),
               **extra,
               "spec": spec.source, "versions": versions()}
    _atomic_text(out_dir / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
    return summary


def replay_command(case: Case, scenario_path: Path, rrd_path: Path) -> list[str]:
    """The ``moose-hil run`` command line that replays ``case`` with a Rerun recording."""
    return ["moose-hil", "run", "--scenario", str(scenario_path), *case.run_options(),
            "--rrd", str(rrd_path)]


def write_failures(out_dir: Path, cases: dict[str, Case], rows: list[dict]) -> int:
    """For every unsafe or errored run: its scenario file and its replay command."""
    folder = out_dir / "failures"
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["#!/bin/sh",
             "# Every unsafe or errored run of this sweep, replayed as two processes over the bus",
             "# with a Rerun recording (open one with: rerun failures/<run>.rrd)."]
    count = 0
    for row in rows:
        if row["safe"] and row["error"] is None:
            continue
        case = cases.get(row["run_key"])
        if case is None:
            continue
        stem = f"run-{case.index:05d}-{case.controller}"
        scenario_path = folder / f"{stem}.toml"
        command = shlex.join(replay_command(case, scenario_path, folder / f"{stem}.rrd"))
        what = row["error"] or ", ".join(k for k in ("collision", "off_road", "runaway")
                                         if row[k])
        _atomic_text(scenario_path, f"# {what}\n# replay: {command}\n" + case.scenario_toml)
        lines += [f"# run {case.index}: {what}", command]
        count += 1
    _atomic_text(folder / "replay.sh", "\n".join(lines) + "\n")
    return count
