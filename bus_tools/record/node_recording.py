"""Each node's part of the run's Rerun recording.

Both nodes open a recording stream with the same recording id (the launcher gives it), so the
viewer, or ``rerun rrd merge`` of the two part files, shows one recording.

When it logs, so that logging never disturbs the 1 kHz loop:
- lockstep: a chunk of columns every ``chunk_ticks`` ticks, from the loop itself (nothing runs
  on the wall clock there), so a node killed mid-run leaves everything up to its last chunk;
- realtime: the rows are kept and logged when the run ends (a 100 ms chunk costs 4-8 ms of
  Python, which the 1 ms deadlines cannot absorb); every exit path but SIGKILL still logs them.
"""

from __future__ import annotations

import bisect
import logging
import math
from dataclasses import dataclass

import numpy as np

from . import recording

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Segment:
    from_s_m: float
    kappa_per_m: float


@dataclass(frozen=True)
class RoadView:
    """The road and obstacle as the ECU learnt them from the bus, in the shape the recording's
    scene code reads (the ECU never sees the scenario)."""

    curvature: tuple
    road_half_width_m: float
    end_s_m: float
    obstacle: object
    """An ``ecu.constraints.ObstacleKnowledge`` (span, edge, speed, ``edge_at(t)``) or None."""
    name: str = "from the bus"

    def kappa_at(self, s_m: float) -> float:
        starts = [c.from_s_m for c in self.curvature]
        i = bisect.bisect_right(starts, s_m) - 1
        return self.curvature[max(i, 0)].kappa_per_m


def road_view(road, obstacle, end_s_m: float) -> RoadView:
    segments = tuple(_Segment(s, k) for s, k in zip(road.segment_starts_m,
                                                    road.segment_kappa_per_m))
    return RoadView(segments, road.emax_m, end_s_m, obstacle)


class NodeRecorder:
    """Hooks the node loops call; everything is best effort and never raises into the loop."""

    def __init__(self, part: str, recording_id: str, rrd_path=None, spawn: bool = False,
                 connect_url: str | None = None, chunk_ticks: int = 100) -> None:
        self.part = part
        self.chunk_ticks = chunk_ticks
        self.rec = recording.open_recording(recording_id, rrd_path=rrd_path, spawn=spawn,
                                            connect_url=connect_url, part=part,
                                            blueprint=(part == "plant"))
        self.scenario = None
        self._logged_rows = 0
        self._plans_logged = 0
        self._realtime = False
        self.failed = False

    # -- plant -----------------------------------------------------------------------------------
    def start_plant(self, scenario) -> None:
        self.scenario = scenario
        self._guard(recording.send_default_blueprint, self.rec, scenario)
        self._guard(recording.log_scene_static, self.rec, scenario)

    def on_plant_tick(self, node) -> None:
        self._realtime = node.settings.mode == "realtime"
        if not self._realtime and len(node.trace) - self._logged_rows >= self.chunk_ticks:
            self._flush_plant(node)

    def _flush_plant(self, node, final: bool = False) -> None:
        if len(node.trace) <= self._logged_rows:
            return
        cols = node.trace.columns(start=self._logged_rows)
        self._logged_rows = len(node.trace)
        self._add_rates(cols)
        self._guard(recording.log_columns, self.rec, cols, applied_inputs=True)
        self._guard(recording.log_scene_columns, self.rec, cols, self.scenario, final=final)

    def _add_rates(self, cols: dict) -> None:
        """Frames per second of each message the plant receives, one value per chunk."""
        t_now = float(cols["time_s"][-1])
        previous = getattr(self, "_rate_base", None)
        for name in [c for c in cols if c.startswith("rx_")]:
            count = float(cols[name][-1])
            if previous is not None and t_now > previous[0]:
                rate = (count - previous[1].get(name, 0.0)) / (t_now - previous[0])
            else:
                rate = math.nan
            cols[f"rate_{name[3:]}_hz"] = np.full(len(cols["time_s"]), rate)
        self._rate_base = (t_now, {c: float(cols[c][-1]) for c in cols if c.startswith("rx_")})
        for name in [c for c in cols if c.startswith("rx_")]:
            del cols[name]

    # -- ECU -------------------------------------------------------------------------------------
    def on_ecu_step(self, node) -> None:
        self._realtime = node.result.mode == "realtime"
        if self._realtime:
            return
        if len(node.result.trace) - self._logged_rows >= self.chunk_ticks:
            self._flush_ecu(node)

    def _flush_ecu(self, node, final: bool = False) -> None:
        trace = node.result.trace
        if len(trace) > self._logged_rows:
            cols = trace.columns(start=self._logged_rows)
            self._logged_rows = len(trace)
            self._guard(recording.log_columns, self.rec, cols)
        controller = node.controller
        if controller is None or node._road is None:
            return
        view = road_view(node._road, node._obstacle, 50.0)
        records = controller.records[self._plans_logged:]
        plans = {p.plan_id: p for p in controller.plans}
        s_m, times_s = trace.column("s"), trace.column("time_s")
        for record in records:
            # the plan becomes active when the car reaches its start
            i = int(np.searchsorted(s_m, record.start_s_m)) if len(s_m) else 0
            time_s = float(times_s[min(i, len(times_s) - 1)]) if len(times_s) else 0.0
            plan = plans.get(record.plan_id)
            if plan is not None and record.used:
                self._guard(recording.log_plan, self.rec, plan, time_s, view,
                            first=plan is controller.first_plan, record=record)
            else:
                self._guard(recording.log_plan_record, self.rec, record, time_s)
        self._plans_logged = len(controller.records)

    # -- end -------------------------------------------------------------------------------------
    def finish(self, node) -> None:
        if hasattr(node, "world"):  # the plant node; the ECU node has none
            self._flush_plant(node, final=True)
        else:
            self._flush_ecu(node, final=True)

    def close(self) -> None:
        recording.close_recording(self.rec)

    def _guard(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Exception:  # noqa: BLE001 - a recording problem must never stop a node
            if not self.failed:
                log.exception("recording %s failed; the run goes on without it", self.part)
            self.failed = True
            return None
