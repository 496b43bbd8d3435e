"""Shared fixtures and the fast loop.

- ``paper_runs``: the paper's four scenarios, in process with the default controller, computed
  once per session and shared by every test that only reads them (the regression suite, the
  HIL comparisons, the figures). A test that needs other settings runs its own.
- ``wet_left_curve``: the wet road the ECU believes dry, at a given speed (the wheel-slip
  limit's tests, in process and over the bus).
- Marks: ``slow`` is every closed-loop or cross-process test (seconds each). ``scripts/test
  --fast`` deselects them for the inner loop; CI runs everything.
"""

from __future__ import annotations

import pytest

from plant.scenario import BUILTIN_SCENARIOS


@pytest.fixture(scope="session")
def paper_runs():
    """``{name: RunResult}`` of the four paper scenarios (``run_closed_loop`` defaults)."""
    from bus_tools.app.closed_loop import run_closed_loop
    return {name: run_closed_loop(BUILTIN_SCENARIOS[name]) for name in BUILTIN_SCENARIOS}


@pytest.fixture(scope="session")
def wet_left_curve():
    """``speed_kmh -> Scenario``: the moose 26 m ahead at edge 1.0 m on a left curve (0.006
    1/m, half width 2.5 m) with half the tyres' friction, to s = 80 m. The ECU plans for the dry
    road (mu_hat 1.07): no controller stops or swerves in time; what is asked is that it keeps
    the road (docs/controller.md, the wheel-slip limit)."""
    from plant.scenario import scenario_from_dict

    def scenario(speed_kmh: float):
        return scenario_from_dict({
            "name": "wet-left", "initial_speed_kmh": speed_kmh, "road_half_width_m": 2.5,
            "end_s_m": 80.0, "friction": 0.5,
            "curvature": [{"from_s_m": 0.0, "kappa_per_m": 0.006}],
            "obstacle": {"from_s_m": 26.0, "to_s_m": 28.0, "edge_m": 1.0}})
    return scenario


def pytest_collection_modifyitems(config, items):
    # a test that reads the shared closed-loop runs is a closed-loop test
    for item in items:
        if "paper_runs" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
