"""Every plan of a run, saved by the ECU node and read back by the launcher (figures, recording)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from ecu.controller import PlanRecord
from ecu.planner import Plan

_PLAN_ARRAYS = ("s_nodes", "e", "sigma", "w", "av", "a_perp", "emin", "emax")
_PLAN_SCALARS = ("plan_id", "start_s_m", "mu", "objective", "status", "success", "iterations",
                 "solve_s", "max_violation")


def _plan_to_dict(plan: Plan) -> dict:
    out = {k: getattr(plan, k) for k in _PLAN_SCALARS}
    for k in _PLAN_ARRAYS:
        value = getattr(plan, k)
        out[k] = None if value is None else np.asarray(value, dtype=float).tolist()
    return out


def _plan_from_dict(data: dict) -> Plan:
    kwargs = {k: data[k] for k in _PLAN_SCALARS}
    for k in _PLAN_ARRAYS:
        kwargs[k] = None if data[k] is None else np.asarray(data[k], dtype=float)
    return Plan(**kwargs)


def save_plans(path: str | Path, result) -> None:
    """``result``: an ``ecu.node.EcuResult`` (records, plans, first_plan)."""
    path = Path(path)
    data = {
        "records": [dataclasses.asdict(r) for r in result.records],
        "plans": [_plan_to_dict(p) for p in result.plans],
        "first_plan_id": result.first_plan.plan_id if result.first_plan is not None else None,
    }
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, default=float))
    os.replace(tmp, path)


@dataclasses.dataclass
class SavedPlans:
    records: list[PlanRecord]
    plans: list[Plan]
    first_plan: Plan | None


def load_plans(path: str | Path) -> SavedPlans:
    data = json.loads(Path(path).read_text())
    plans = [_plan_from_dict(p) for p in data["plans"]]
    first = next((p for p in plans if p.plan_id == data.get("first_plan_id")), None)
    return SavedPlans([PlanRecord(**r) for r in data["records"]], plans, first)
