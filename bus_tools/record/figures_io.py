"""The launcher's figures: the plant's and the ECU's traces joined on the tick, plus the plans."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import write_figures


def joined_columns(plant_trace: Path, ecu_trace: Path | None) -> dict[str, np.ndarray]:
    """Plant columns, with the ECU's columns (references, follower internals) on the same ticks."""
    with np.load(plant_trace) as data:
        cols = {k: data[k] for k in data.files}
    if ecu_trace is None or not Path(ecu_trace).exists():
        return cols
    with np.load(ecu_trace) as data:
        ecu = {k: data[k] for k in data.files}
    if not len(ecu.get("tick", [])) or not len(cols.get("tick", [])):
        return cols
    index = np.searchsorted(ecu["tick"], cols["tick"])
    index = np.clip(index, 0, len(ecu["tick"]) - 1)
    found = ecu["tick"][index] == cols["tick"]
    for name, values in ecu.items():
        if name in ("tick", "time_s", "s") or name in cols and not name.endswith("_ref"):
            continue  # the plant's own values (applied commands, states) win
        cols[name] = np.where(found, values[index], np.nan)
    return cols


def write_run_figures(outdir: Path, plant_trace: Path, ecu_trace: Path, plans, scenario_name: str
                      ) -> list[Path]:
    from plant.scenario import load_scenario
    scenario = load_scenario(scenario_name)
    cols = joined_columns(plant_trace, ecu_trace)
    if plans is None:
        return write_figures(outdir, cols, [], [], scenario)
    return write_figures(outdir, cols, plans.plans, plans.records, scenario,
                         first_plan=plans.first_plan)
