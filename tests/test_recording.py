"""The Rerun recording of a run, read back with rerun's own reader (bus_tools.record.recording)."""

from __future__ import annotations

import os

os.environ["RERUN_ANALYTICS"] = "0"  # before rerun is imported: nothing here phones home

import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import numpy as np
import pytest

from bus_tools.record import recording as R
from bus_tools.app.closed_loop import run_closed_loop
from plant.scenario import BUILTIN_SCENARIOS

pytestmark = pytest.mark.slow  # closed loops or processes (conftest.py)

PLANT_COLUMNS = ("tick", "time_s", "s", "e", "dpsi", "vx", "vy", "r", "delta",
                 *(f"{k}_{i}" for k in ("omega", "alpha", "Fz") for i in range(1, 5)),
                 "vx_dot", "vy_dot", "steer_rate", "T_1", "T_2", "T_3", "T_4", "obstacle_edge")
ECU_COLUMNS = ("tick", "time_s", "s", "av_ref", "a_perp_ref", "sigma_ref", "theta_s", "lambda",
               "mz_des", "mz_est", "alpha_star_r", "alpha_des_r", "alpha_des_1", "alpha_des_2",
               "plan_id", "steer_rate", "T_1", "T_2", "T_3", "T_4")


@pytest.fixture(scope="module")
def run():
    return run_closed_loop(BUILTIN_SCENARIOS["moving"], until_s_m=30.0)


@pytest.fixture(scope="module")
def saved(run, tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    rec = R.open_recording(f"test-{uuid.uuid4()}", rrd_path=path, part="inproc",
                           blueprint=R.default_blueprint(run.world.scenario))
    try:
        R.log_run(rec, run)
    finally:
        R.close_recording(rec)
    return R.verify_rrd(path)


def test_one_recording_of_the_app_and_verified_by_rerun(saved):
    assert len(saved["recordings"]) == 1
    assert saved["recordings"][0][0] == R.RECORDING_APP_ID
    assert saved["has_footer"]
    assert saved["cli_verified"] is True


def test_timelines(saved):
    for timeline in (R.SIM_TIME, R.TICK, R.S_MM):
        assert timeline in saved["timelines"]


@pytest.mark.parametrize("entity", [
    "/vehicle/speed_kmh", "/vehicle/vx_mps", "/vehicle/body_slip_deg", "/vehicle/omega_1_radps",
    "/vehicle/alpha_4_deg", "/vehicle/Fz_2_N",
    "/command/steer_rate_radps", "/command/T_1_Nm", "/command/T_4_Nm",
    "/reference/theta_s_deg", "/reference/av_mps2", "/reference/a_perp_mps2",
    "/follower/lambda", "/follower/mz_des_Nm", "/follower/mz_est_Nm", "/follower/alpha_des_1_deg",
    "/planner/solve_ms", "/planner/budget_ms", "/planner/iterations", "/planner/mu",
    "/planner/status",
    "/scene/car/footprint", "/scene/car/trail", "/scene/moose", "/scene/road/edges",
    "/scene/drivable/left", "/scene/drivable/right", "/scene/plan/first", "/scene/plan/latest",
])
def test_key_entities_exist(saved, entity):
    assert entity in saved["entities"]


def test_speed_at_the_obstacle_matches_the_summary(saved, run):
    at_mm = BUILTIN_SCENARIOS["moving"].obstacle.from_s_m * 1e3
    logged = saved["scalar_at"]("vehicle/speed_kmh", R.S_MM, at_mm)
    assert logged == pytest.approx(run.summary["v_at_obstacle_kmh"], abs=0.5)
    # the same through the tick timeline: the tick where s first reaches 20 m
    ticks, s = saved["series"]("vehicle/s_m", R.TICK)
    tick = ticks[np.nonzero(s >= 20.0)[0][0]]
    t_speed, speed = saved["series"]("vehicle/speed_kmh", R.TICK)
    assert speed[np.searchsorted(t_speed, tick)] == pytest.approx(
        run.summary["v_at_obstacle_kmh"], abs=0.5)


def test_the_moose_moves(saved):
    times, strips = saved["component"]("scene/moose", "LineStrips2D:strips", R.SIM_TIME)
    assert len(times) >= 10
    assert np.all(np.diff(times) > 0)
    first = np.asarray(strips[0][0], dtype=float)
    last = np.asarray(strips[-1][0], dtype=float)
    # the moose walks toward negative e: in the view's y-down frame its box moves to larger y
    assert last[:, 1].mean() - first[:, 1].mean() > 0.5


def test_the_car_and_plans_are_in_the_timeline(saved, run):
    times, feet = saved["component"]("scene/car/footprint", "LineStrips2D:strips", R.TICK)
    assert len(times) >= 0.8 * (run.summary["sim_time_s"] / R.SCENE_DECIMATION_S)
    assert len(feet[0][0]) == 5  # a closed box
    plan_times, _ = saved["component"]("scene/plan/latest", "LineStrips2D:strips", R.SIM_TIME)
    assert len(plan_times) == len(run.controller.plans)
    first_times, _ = saved["component"]("scene/plan/first", "LineStrips2D:strips", R.SIM_TIME)
    assert len(first_times) == 1
    solve_t, solve = saved["series"]("planner/solve_ms", R.SIM_TIME)
    assert len(solve) == len(run.controller.plans)
    assert np.all(solve > 0)


def test_the_blueprint_is_sent(saved):
    assert saved["blueprints"] >= 1


def test_theta_s_does_not_jump_at_180_degrees(saved):
    _, theta = saved["series"]("reference/theta_s_deg", R.TICK)
    assert np.all((theta >= 0) & (theta < 360))


def _columns(run, names):
    cols = run.trace.columns()
    return {k: cols[k] for k in names}


def test_two_parts_merge_into_one_recording(run, tmp_path):
    """Like the plant and the ECU processes: two streams, one recording id, two files."""
    rid = f"merge-{uuid.uuid4()}"
    plant_path, ecu_path = R.part_path(tmp_path / "run.rrd", "plant"), R.part_path(
        tmp_path / "run.rrd", "ecu")
    plant = R.open_recording(rid, rrd_path=plant_path, part="plant", close_at_exit=False)
    ecu = R.open_recording(rid, rrd_path=ecu_path, part="ecu", blueprint=False,
                           close_at_exit=False)
    try:
        pcols = _columns(run, PLANT_COLUMNS)
        n = len(pcols["tick"])
        pcols |= {"latency_us": np.full(n, 150.0), "rejected": np.zeros(n),
                  "frames_received": np.arange(n) * 3.0, "command_timeouts": np.zeros(n)}
        ecols = _columns(run, ECU_COLUMNS)
        R.log_scene_static(plant, run.world.scenario)
        for lo in range(0, n, 100):  # chunks of 100 ms, as the nodes send them
            R.log_columns(plant, {k: v[lo:lo + 100] for k, v in pcols.items()},
                          applied_inputs=True)
            R.log_scene_columns(plant, {k: v[lo:lo + 100] for k, v in pcols.items()},
                                run.world.scenario)
            R.log_columns(ecu, {k: v[lo:lo + 100] for k, v in ecols.items()})
        R.log_planning(ecu, run.controller.plans, run.controller.records, run.world.scenario,
                       ecols, run.controller.first_plan)
    finally:
        R.close_recording(plant)
        R.close_recording(ecu)
    merged = R.merge_rrd_parts([plant_path, ecu_path], tmp_path / "run.rrd")
    info = R.verify_rrd(merged)
    assert info["recordings"] == [(R.RECORDING_APP_ID, rid)]
    entities = set(info["entities"])
    assert {"/actuator/T_1_Nm", "/bus/latency_us", "/bus/frames_per_s", "/vehicle/speed_kmh",
            "/scene/moose", "/__properties/part_plant"} <= entities  # from the plant part
    assert {"/command/T_1_Nm", "/follower/lambda", "/reference/theta_s_deg", "/planner/solve_ms",
            "/scene/plan/latest", "/__properties/part_ecu"} <= entities  # from the ECU part
    assert info["blueprints"] == 1
    _, fps = info["series"]("bus/frames_per_s", R.SIM_TIME)
    assert np.nanmedian(fps) == pytest.approx(3000.0, rel=1e-6)


_KILLED_NODE = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from bus_tools.record import recording as R
    rec = R.open_recording(sys.argv[1], rrd_path=sys.argv[2], part="plant")
    t = np.arange(500) * 1e-3
    R.log_columns(rec, {"tick": np.arange(500), "time_s": t, "s": 25.0 * t,
                        "vx": np.full(500, 25.0), "vy": np.zeros(500)})
    R.flush_recording(rec)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_killed_node_still_leaves_a_recording_that_verifies(tmp_path):
    rid = f"killed-{uuid.uuid4()}"
    part = tmp_path / "run.plant.rrd"
    env = {**os.environ, "RERUN_ANALYTICS": "0",
           "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.run([sys.executable, "-c", _KILLED_NODE, rid, str(part)], env=env,
                          capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    raw = R.verify_rrd(part)
    assert not raw["has_footer"]
    assert raw["cli_verified"] is True  # footers not checked: the node could not write one
    assert "/vehicle/speed_kmh" in raw["entities"]
    merged = R.verify_rrd(R.merge_rrd_parts([part, tmp_path / "run.ecu.rrd"], tmp_path / "run.rrd"))
    assert merged["has_footer"] and merged["cli_verified"] is True
    t, v = merged["series"]("vehicle/speed_kmh", R.TICK)
    assert len(t) == 500 and v[0] == pytest.approx(90.0)


def test_log_columns_takes_any_subset_and_is_idempotent_to_close(tmp_path):
    rec = R.open_recording(f"subset-{uuid.uuid4()}", rrd_path=tmp_path / "s.rrd", part="x",
                           blueprint=False, close_at_exit=False)
    logged = R.log_columns(rec, {"tick": [0, 1, 2], "latency_us": [100, 120, 90],
                                 "my_new_counter": [1, 2, 3]})
    assert logged == ["bus/latency_us", "extra/my_new_counter"]
    assert R.log_columns(rec, {"tick": []}) == []
    with pytest.raises(ValueError):
        R.log_columns(rec, {"latency_us": [1.0]})  # no timeline
    assert R.log_scene_columns(rec, {"tick": [0, 1]}, BUILTIN_SCENARIOS["moving"]) == 0
    assert R.close_recording(rec) and R.close_recording(rec)
    assert R.flush_recording(rec)
    info = R.verify_rrd(tmp_path / "s.rrd")
    assert "/extra/my_new_counter" in info["entities"]
    assert info["timelines"] == sorted([R.SIM_TIME, R.TICK])  # no s column: no s_mm


def test_road_geometry_follows_the_curvature():
    geo = R.RoadGeometry(BUILTIN_SCENARIOS["left"])
    x, y = geo.to_world([10.0, 60.0], [0.0, 0.0])
    assert (x[0], y[0]) == pytest.approx((10.0, 0.0), abs=1e-6)
    # 50 m of a 100 m radius left arc from (10, 0): angle 0.5 rad
    assert x[1] == pytest.approx(10.0 + 100.0 * np.sin(0.5), abs=1e-3)
    assert y[1] == pytest.approx(100.0 * (1 - np.cos(0.5)), abs=1e-3)
    assert geo.heading(60.0) == pytest.approx(0.5, abs=1e-6)
    xl, yl = geo.to_world([0.0], [1.0])  # e > 0 is to the left
    assert (xl[0], yl[0]) == pytest.approx((0.0, 1.0))


def test_analytics_are_off_for_what_is_spawned():
    assert R.disable_analytics()
    assert os.environ["RERUN_ANALYTICS"] == "0"
    out = subprocess.run([R.rerun_executable(), "analytics", "config"], capture_output=True,
                         text=True, timeout=60)
    assert '"analytics_enabled": false' in out.stdout
