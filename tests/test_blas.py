"""casadi's OpenBLAS on one thread: the same plans in any process (bus_tools/host/blas.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bus_tools.host.blas import casadi_openblas

REPO = Path(__file__).resolve().parents[1]


def _python(code: str, threads: int) -> str:
    env = dict(os.environ, OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600, cwd=REPO, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout.strip().splitlines()[-1]


def test_a_planner_sets_casadis_openblas_to_one_thread():
    if casadi_openblas() is None:
        pytest.skip("this casadi has no OpenBLAS of its own (libcasadi-tp-openblas)")
    out = _python("from bus_tools.host.blas import casadi_openblas\n"
                  "from ecu.planner import MotionPlanner\n"
                  "blas = casadi_openblas()\n"
                  "before = blas.openblas_get_num_threads()\n"
                  "MotionPlanner()\n"
                  "print(before, blas.openblas_get_num_threads())\n", threads=2)
    assert out == "2 1"


# robust on the goals grid (examples/sweeps/goals.toml): with OpenBLAS on two threads this run
# failed 4 plans instead of 2 and ended 1.2e-14 km/h faster than in a sweep's worker
CELL = {"base": "straight", "axes": {
    "initial_speed_kmh": [80.0], "obstacle.from_s_m": [14.0], "obstacle.edge_m": [1.4],
    "obstacle.speed_mps": [1.0], "curvature_per_m": [0.006], "road_half_width_m": [2.5]},
    "run": {"controller": ["robust"]}}


@pytest.mark.slow
def test_a_closed_loop_gives_the_same_bits_whatever_the_blas_threads():
    code = ("import json\n"
            "from bus_tools.app.campaign.spec import grid_cases, parse_spec\n"
            "from bus_tools.app.campaign.runner import run_case\n"
            f"row = run_case(grid_cases(parse_spec({CELL!r}))[0])\n"
            "keep = ('plans_count', 'plans_failed', 'final_speed_kmh', 'max_abs_e_m',\n"
            "        'min_obstacle_clearance_m', 'safe', 'error')\n"
            "print(json.dumps({k: repr(row[k]) for k in keep}))\n")
    one, two = (json.loads(_python(code, threads)) for threads in (1, 2))
    assert one["error"] == "None"
    assert one == two


@pytest.mark.slow
def test_a_reach_search_gives_the_same_bits_whatever_the_blas_threads():
    # the paper's straight road from straight braking: on one thread IPOPT's acceptable stop
    # once left inputs that, flown open loop, spun the car off the road after the moose
    code = ("import json\n"
            "from plant.reachability import (ReachSettings, best_margin, replay_inputs,\n"
            "                                straight_braking_guess)\n"
            "from plant.scenario import Obstacle, Scenario\n"
            "scenario = Scenario(name='straight', initial_speed_kmh=90.0,\n"
            "                    road_half_width_m=2.5,\n"
            "                    obstacle=Obstacle(from_s_m=20.0, to_s_m=22.0, edge_m=1.3))\n"
            "coarse = ReachSettings(intervals_before=16, intervals_span=4, intervals_after=12)\n"
            "result = best_margin(scenario, straight_braking_guess(scenario), coarse)\n"
            "judged = replay_inputs(scenario, result)\n"
            "print(json.dumps({'status': result.status, 'margin': repr(result.margin_m),\n"
            "                  'safe': not (judged['collision'] or judged['off_road'])}))\n")
    one, two = (json.loads(_python(code, threads)) for threads in (1, 2))
    assert one["status"] == "Solve_Succeeded" and one["safe"]
    assert one == two
