"""Shared fixtures and the fast loop.

- ``paper_runs``: the paper's four scenarios, in process with the default controller, computed
  once per session and shared by every test that only reads them (the regression suite, the
  HIL comparisons, the figures). A test that needs other settings runs its own.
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


def pytest_collection_modifyitems(config, items):
    # a test that reads the shared closed-loop runs is a closed-loop test
    for item in items:
        if "paper_runs" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
