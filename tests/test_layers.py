"""The import rule (README, "Layout"; pyproject.toml [tool.importlinter]): bus_tools' layers
import only the layers below them, ecu and plant never each other and only bus_tools' low layers,
no cycle between sibling modules, imports inside functions included. scripts/test runs
lint-imports first; this runs it under pytest alone too."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _lint_imports() -> str:
    beside = Path(sys.executable).with_name("lint-imports")
    found = str(beside) if beside.exists() else shutil.which("lint-imports")
    assert found, "lint-imports missing: expected the test extras (pip install -e '.[test]')"
    return found


def test_imports_keep_the_layers():
    # the checkout's modules, whatever else is installed
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p))
    proc = subprocess.run([_lint_imports(), "--no-cache", "--no-logo"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout, proc.stdout[-2000:]


def test_one_compile_driver_for_the_planner_and_the_plant(monkeypatch):
    """ecu.planner's JIT and plant.model's code generation both go through
    bus_tools.host.compiler, and its one switch keeps both interpreted."""
    import casadi as ca

    from bus_tools.host import compiler
    from ecu import planner
    from plant import model
    assert planner.jit_compiler is compiler.jit_compiler
    assert planner.jit_directory is compiler.jit_directory
    assert model.compiled_function is compiler.compiled_function
    monkeypatch.setenv(compiler.NO_COMPILE_ENV, "1")
    x = ca.SX.sym("x")
    assert compiler.jit_compiler(require_ccache=False) is None
    assert compiler.compiled_function(ca.Function("square", [x], [x * x])) is None
