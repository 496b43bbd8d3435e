"""The run's data contracts (bus_tools.core): the tick against the DBC, the trace, the summary."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bus_tools.can.codec import load_database
from bus_tools.core import tick
from bus_tools.core.summary import Outcome, PlansSummary, RunSummary
from bus_tools.core.trace import (CONTROLLER, ECU_FIELDS, IN_PROCESS_FIELDS, PLANT_FIELDS, Trace,
                                  VEHICLE)


def test_the_tick_and_the_periods_are_the_dbc_cycle_times():
    db = load_database()
    cycle_ms = {m.name: m.cycle_time for m in db.messages}
    assert tick.TICK_NS == cycle_ms["PLANT_STATE"] * 1_000_000 == cycle_ms["ECU_COMMAND"] * 1_000_000
    assert tick.TICK_S == 1e-3 and tick.TICK_US == 1000.0
    period_ms = tick.TICK_NS / 1e6
    assert tick.PERCEPTION_PERIOD_TICKS * period_ms == cycle_ms["ENV_OBSTACLE"]
    assert tick.REFERENCE_PERIOD_TICKS * period_ms == cycle_ms["ECU_REFERENCE"]
    assert tick.STATUS_PERIOD_TICKS * period_ms == cycle_ms["ECU_STATUS"] == cycle_ms["PLANT_STATUS"]


def test_the_three_schemas_share_their_names_and_join_on_the_tick():
    assert set(ECU_FIELDS) <= set(IN_PROCESS_FIELDS)
    assert set(VEHICLE) <= set(PLANT_FIELDS) and set(CONTROLLER) <= set(ECU_FIELDS)
    for fields in (IN_PROCESS_FIELDS, PLANT_FIELDS, ECU_FIELDS):
        assert fields[:2] == ("tick", "time_s") and len(set(fields)) == len(fields)


def test_trace_grows_past_its_capacity_and_keeps_every_row():
    trace = Trace(("tick", "time_s", "s"), capacity=3)
    for k in range(10):
        trace.append((k, k * 1e-3, 0.5 * k))
    columns = trace.columns()
    assert len(trace) == 10 and list(columns) == ["tick", "time_s", "s"]
    np.testing.assert_array_equal(columns["tick"], np.arange(10))
    np.testing.assert_array_equal(trace.columns(start=7)["s"], [3.5, 4.0, 4.5])
    assert Trace(("a", "b")).columns()["a"].shape == (0,)
    with pytest.raises(ValueError, match="repeat"):
        Trace(("a", "a"))
    with pytest.raises(ValueError):
        trace.append((1.0, 2.0))  # a row of the wrong width changes nothing
    assert len(trace) == 10


def _summary(**optional) -> RunSummary:
    outcome = Outcome(v_at_obstacle_kmh=None, reached_obstacle=False,
                      min_obstacle_clearance_m=0.4, max_abs_e_m=1.2, collision=False,
                      off_road=False, final_speed_kmh=0.0, max_body_slip_deg=3.0,
                      off_road_distance_m=0.0, off_road_time_s=0.0, max_past_edge_m=0.0)
    plans = PlansSummary.of([5.0, float("nan"), 9.0, 7.0], count=4, missed=1, failed=1)
    return RunSummary(scenario="straight", mode="lockstep", interface="udp_multicast",
                      channel="239.0.0.1", outcome=outcome, plans=plans, sim_time_s=3.5,
                      wall_time_s=1.0, end_reason="stopped", **optional)


def test_summary_is_the_json_contract_and_reads_back():
    data = _summary(bus={"frames_sent": 3}, fallback_engaged=False).to_dict()
    for key in ("scenario", "mode", "interface", "channel", "v_at_obstacle_kmh",
                "min_obstacle_clearance_m", "max_abs_e_m", "collision", "off_road",
                "final_speed_kmh", "max_body_slip_deg", "plans", "bus", "sim_time_s",
                "wall_time_s"):
        assert key in data, key
    assert data["v_at_obstacle_kmh"] is None and data["fallback"] is None
    assert data["plans"] == {"count": 4, "solve_ms_median": 7.0, "solve_ms_max": 9.0,
                             "missed": 1, "failed": 1}
    assert "safety" not in data and "error" not in data  # unknown to this run: absent
    text = json.dumps(dict(data, from_a_newer_version=1))
    again = RunSummary.from_dict(json.loads(text))
    assert again.extra == {"from_a_newer_version": 1}
    assert again.to_dict() == dict(data, from_a_newer_version=1)


def test_in_process_summary_has_no_bus_fields():
    data = _summary(safety={"fallback_engaged": False}).to_dict()
    assert "fallback" not in data and "bus" not in data and data["safety"]
