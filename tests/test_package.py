"""The package installs: a wheel built from pyproject.toml, in a fresh virtual environment, works
outside the checkout (the DBC is its package data)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(argv, **kwargs):
    proc = subprocess.run(argv, capture_output=True, text=True, **kwargs)
    assert proc.returncode == 0, f"{argv[:3]}: exit {proc.returncode}\n{proc.stderr[-3000:]}"
    return proc


@pytest.mark.slow
def test_the_wheel_works_outside_the_checkout(tmp_path):
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
          "-w", str(wheels), str(REPO)], timeout=600)
    (wheel,) = wheels.glob("moose_hil-*.whl")
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], timeout=300)
    python = venv / "bin" / "python"
    # nothing of the checkout on the path: with PYTHONPATH at the checkout, pip would take the
    # moose_hil.egg-info that building the wheel leaves there for an installed moose-hil
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MOOSE_HIL_DBC")}
    env["RERUN_ANALYTICS"] = "0"
    # the dependencies come from pip's cache (or the index) like any user's install
    _run([str(python), "-m", "pip", "install", "-q", str(wheel)], env=env, timeout=1200)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    moose = str(venv / "bin" / "moose-hil")
    where = _run([str(python), "-c", "import bus_tools.can.codec as c; print(c.DEFAULT_DBC_PATH)"],
                 cwd=elsewhere, env=env, timeout=120).stdout.strip()
    assert where.startswith(str(venv)) and where.endswith("bus_tools/dbc/moose_hil.dbc")
    load = _run([moose, "busload"], cwd=elsewhere, env=env, timeout=120)
    assert "%" in load.stdout and "PLANT_STATE" in load.stdout
    # every module of the checkout is in the wheel
    modules = _run([str(python), "-c", (
        "import importlib, pkgutil\n"
        "for top in ('ecu', 'plant', 'bus_tools'):\n"
        "    package = importlib.import_module(top)\n"
        "    for info in pkgutil.walk_packages(package.__path__, top + '.'):\n"
        "        print(info.name)\n")], cwd=elsewhere, env=env, timeout=120).stdout.split()
    mine = {".".join(p.relative_to(REPO).with_suffix("").parts)
            for top in ("ecu", "plant", "bus_tools") for p in (REPO / top).rglob("*.py")
            if p.name != "__init__.py"}
    assert mine <= set(modules), sorted(mine - set(modules))
    from bus_tools.host.netns import can_unshare
    if not can_unshare():
        pytest.skip("a short run needs a private network namespace (root and unshare)")
    run = _run([moose, "run", "--scenario", "straight", "--until-s", "4", "--summary",
                "s.json"], cwd=elsewhere, env=env, timeout=600)
    assert (elsewhere / "s.json").exists() and "scenario straight" in run.stdout


@pytest.mark.slow
def test_the_launcher_leaves_no_temporary_directory(tmp_path):
    from bus_tools.host.netns import can_unshare
    if not can_unshare():
        pytest.skip("moose-hil run here needs a private network namespace (root and unshare)")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp), RERUN_ANALYTICS="0")
    _run([sys.executable, "-m", "bus_tools.app.cli", "run", "--scenario", "straight", "--until-s",
          "3", "--summary", str(tmp_path / "s.json")], env=env, timeout=600)
    assert (tmp_path / "s.json").exists()
    assert not [p.name for p in tmp.iterdir() if p.name.startswith("moose-hil-run-")]
