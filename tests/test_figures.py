"""The paper's figures of a run as PNG (bus_tools.record.figures)."""

from __future__ import annotations

import os

os.environ["RERUN_ANALYTICS"] = "0"

import struct
from pathlib import Path

import pytest

from bus_tools.app.closed_loop import run_closed_loop
from bus_tools.record.figures import FIGURE_NAMES, write_figures
from plant.scenario import BUILTIN_SCENARIOS

pytestmark = pytest.mark.slow  # closed loops or processes (conftest.py)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def _write(name: str, outdir: Path) -> list[Path]:
    run = run_closed_loop(BUILTIN_SCENARIOS[name], until_s_m=30.0)
    ctrl = run.controller
    return write_figures(outdir, run.trace.columns(), ctrl.plans, ctrl.records,
                         run.world.scenario, ctrl.first_plan)


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    base = tmp_path_factory.mktemp("figures")
    return {name: _write(name, base / name) for name in ("moving", "right")}


def test_every_figure_is_written(figures):
    assert [p.stem for p in figures["moving"]] == list(FIGURE_NAMES)
    for path in figures["moving"]:
        assert path.exists()


@pytest.mark.parametrize("index", range(len(FIGURE_NAMES)))
def test_each_figure_is_a_png_of_sane_size(figures, index):
    path = figures["moving"][index]
    width, height = _png_size(path)
    assert width >= 800 and height >= 500
    assert path.stat().st_size > 20_000


@pytest.mark.parametrize("index", range(len(FIGURE_NAMES)))
def test_figures_come_from_this_runs_data(figures, index):
    moving, right = figures["moving"][index], figures["right"][index]
    assert moving.read_bytes() != right.read_bytes()


def test_missing_columns_leave_a_note_not_an_error(tmp_path):
    run = run_closed_loop(BUILTIN_SCENARIOS["straight"], until_s_m=8.0)
    cols = run.trace.columns()
    plant_only = {k: cols[k] for k in ("tick", "time_s", "s", "e", "dpsi", "vx", "vy")}
    paths = write_figures(tmp_path / "partial", plant_only, [], [], run.world.scenario)
    assert [p.stem for p in paths] == list(FIGURE_NAMES)
    for path in paths:
        width, _ = _png_size(path)
        assert width >= 800
    empty = write_figures(tmp_path / "empty", {}, [], [], run.world.scenario)
    assert all(p.exists() for p in empty)
