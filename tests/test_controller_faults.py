"""The ECU's controller when its planner fails: previous plan, then straight-line braking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_tools.app.closed_loop import run_closed_loop
from ecu.controller import Controller, ControllerSettings
from ecu.planner import MotionPlanner
from plant.scenario import BUILTIN_SCENARIOS

pytestmark = pytest.mark.slow  # closed loops or processes (conftest.py)


class FailingAfter(MotionPlanner):
    """A planner whose solves fail (as a diverged IPOPT would) from plan ``n`` on."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.fail_from = n
        self.calls = 0

    def solve(self, *args, **kwargs):
        plan = super().solve(*args, **kwargs)
        self.calls += 1
        if self.calls >= self.fail_from:
            plan.success = False
            plan.status = "Restoration_Failed"
            plan.max_violation = 1.0
        return plan


def test_failed_plans_keep_the_previous_plan_then_the_car_brakes_straight():
    """The paper's schedule (the safety net off: with it, past the last plan's end the
    fallback brakes and holds the road, tests/test_safety.py)."""
    planner = FailingAfter(4)
    controller = Controller(ControllerSettings(safety_net=False), planner=planner)
    result = run_closed_loop(BUILTIN_SCENARIOS["straight"], controller=controller)
    records = controller.records
    used = [r for r in records if r.used]
    failed = [r for r in records if not r.success]
    assert len(used) == 3 and len(failed) >= 3
    last_good = controller.plans[-1]
    cols = result.trace.columns()
    # while inside the last good plan's horizon, the follower tracks that plan ...
    inside = (cols["s"] > failed[0].start_s_m) & (cols["s"] < last_good.end_s_m - 0.1)
    assert np.all(cols["plan_id"][inside] == last_good.plan_id)
    # ... and past its end, straight-line maximum braking along the path
    after = cols["s"] > last_good.end_s_m + 0.1
    assert after.any()
    assert np.allclose(cols["av_ref"][after], -1.07 * 9.81)
    assert np.allclose(cols["a_perp_ref"][after], 0.0)
    assert np.allclose(np.degrees(cols["theta_s"][after]) % 360.0, 180.0, atol=1e-6)
    assert not math.isnan(result.summary["v_at_obstacle_kmh"])
