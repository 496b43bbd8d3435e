"""The campaign: moose-hil sweep (docs/campaign.md)."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bus_tools.app.campaign.engine import _Bisection
from bus_tools.app.campaign.results import OUTCOME_FIELDS, SCHEMA
from bus_tools.app.campaign.spec import (AXES, PAPER_MU_HAT_RATIO, LUMPED_FRICTION, SweepSpecError,
                                         grid_cases, parse_spec)
from plant.scenario import BUILTIN_SCENARIOS, ScenarioError, load_scenario, scenario_from_dict

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
DASK = str(Path(sys.executable).with_name("dask"))


def _cli(*args, timeout=600, check=True, **kwargs):
    proc = subprocess.run([PYTHON, "-m", "bus_tools.app.cli", *args], capture_output=True,
                          text=True, timeout=timeout, **kwargs)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}: {proc.stderr[-3000:]}")
    return proc


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _outcomes(out_dir: Path) -> list[dict]:
    rows = pq.read_table(out_dir / "results.parquet").to_pylist()
    return [{k: r[k] for k in ("run_key", "controller", *AXES, *OUTCOME_FIELDS)} for r in rows]


# -- the spec ---------------------------------------------------------------------------------
def test_spec_names_every_bad_key_and_value_at_once():
    with pytest.raises(SweepSpecError) as info:
        parse_spec({"nme": "x", "base": "straight",
                    "axes": {"speed": [1.0], "initial_speed_kmh": {"from": 50, "to": 40,
                                                                     "step": 10},
                             "friction": ["wet"]},
                    "search": {"axis": "friction", "low": 1.0, "high": 0.5,
                               "resolution": -0.1},
                    "run": {"controller": ["paper", "mpc"], "mode": "remote", "speed": 1}},
                   source="s.toml")
    text = str(info.value)
    for fragment in ("unknown key 'nme'", "unknown axis 'speed'", "initial_speed_kmh.to",
                     "axes.friction: expected numbers", "search.high: expected > low",
                     "search.resolution: expected > 0",
                     "unknown ['mpc']", "run.mode", "run: unknown key 'speed'"):
        assert fragment in text, fragment
    for axis in AXES:  # the allowed axes are listed
        assert axis in text


def test_a_searched_axis_is_not_also_swept():
    spec = parse_spec({"axes": {"initial_speed_kmh": [50.0, 60.0], "obstacle.edge_m": [1.3]},
                       "search": {"axis": "initial_speed_kmh", "low": 30.0, "high": 90.0,
                                  "resolution": 5.0}})
    assert list(spec.axes) == ["obstacle.edge_m"] and spec.cells() == [{"obstacle.edge_m": 1.3}]


def test_an_axis_range_is_inclusive_and_exact():
    spec = parse_spec({"axes": {"initial_speed_kmh": {"from": 50.0, "to": 130.0, "step": 10.0},
                                "obstacle.edge_m": {"from": 1.0, "to": 1.3, "step": 0.1}}})
    assert spec.axes["initial_speed_kmh"] == tuple(float(v) for v in range(50, 131, 10))
    assert spec.axes["obstacle.edge_m"] == (1.0, 1.1, 1.2, 1.3)
    assert len(grid_cases(spec)) == 9 * 4


def test_cases_apply_the_axes_to_the_base():
    spec = parse_spec({"base": "left", "axes": {"obstacle.from_s_m": [15.0],
                                                "curvature_per_m": [-0.005],
                                                "friction": [0.7]},
                       "run": {"controller": ["paper", "aeb"]}})
    cases = grid_cases(spec)
    assert [c.controller for c in cases] == ["paper", "aeb"]
    scenario = scenario_from_dict(tomllib.loads(cases[0].scenario_toml))
    assert scenario.obstacle.from_s_m == 15.0 and scenario.obstacle.to_s_m == 17.0  # 2 m span
    assert scenario.obstacle.edge_m == 1.3 and scenario.initial_speed_kmh == 90.0
    assert [(c.from_s_m, c.kappa_per_m) for c in scenario.curvature] == [(0.0, -0.005)]
    assert scenario.friction == 0.7
    assert cases[0].values["road_half_width_m"] == 2.5  # not swept: the base's
    # the ECU estimates the friction as the paper does on the dry road: 90 % of it
    assert cases[0].mu_hat == pytest.approx(1.07 * 0.7, rel=1e-12)
    assert cases[0].values["ecu.mu_hat_ratio"] == PAPER_MU_HAT_RATIO


def test_mu_hat_is_the_paper_on_the_dry_road_and_follows_the_ratio():
    dry = grid_cases(parse_spec({}))[0]
    assert dry.mu_hat == 1.07  # exactly: the paper's controller unchanged
    ratio = grid_cases(parse_spec({"axes": {"ecu.mu_hat_ratio": [0.8], "friction": [0.5]}}))[0]
    assert ratio.mu_hat == pytest.approx(0.8 * LUMPED_FRICTION * 0.5)
    assert LUMPED_FRICTION == pytest.approx(1.07 / 0.9)  # about 1.19


def test_a_run_key_does_not_depend_on_the_other_values():
    small = grid_cases(parse_spec({"axes": {"initial_speed_kmh": [60.0, 80.0]}}))
    large = grid_cases(parse_spec({"axes": {"initial_speed_kmh": [50.0, 60.0, 70.0, 80.0]}}))
    assert {c.run_key for c in small} <= {c.run_key for c in large}
    assert len({c.run_key for c in large}) == 4


def test_invalid_combinations_are_named(tmp_path):
    with pytest.raises(SweepSpecError, match=r"'obstacle.edge_m': 2.6.*edge_m"):
        parse_spec({"axes": {"obstacle.edge_m": [1.3, 2.6]}})
    empty_road = _write(tmp_path / "empty.toml", 'name = "empty"\n')
    with pytest.raises(SweepSpecError, match="has no obstacle"):
        parse_spec({"base": str(empty_road), "axes": {"obstacle.edge_m": [1.0]}})


def test_the_scenario_friction_key_is_validated():
    with pytest.raises(ScenarioError, match="friction: expected >= 0.05, got 0.0"):
        scenario_from_dict({"friction": 0.0})
    with pytest.raises(ScenarioError, match="friction: expected a finite number"):
        scenario_from_dict({"friction": "wet"})
    assert scenario_from_dict({"friction": 0.4}).friction == 0.4


# -- the search -------------------------------------------------------------------------------
def _bisect(safe, low=30.0, high=160.0, resolution=1.0):
    b = _Bisection(0, {}, "paper", low, high, resolution)
    queue = b.first_probes()
    while queue:
        value = queue.pop(0)
        queue += b.record(value, safe(value))
    return b


def test_the_bisection_finds_the_highest_safe_value_to_resolution():
    b = _bisect(lambda v: v <= 73.4)
    assert b.critical == 73.0
    assert all(v == 73.0 or v >= 74.0 or v <= 73.0 for v in b.probed)
    assert 74.0 in b.probed and not b.probed[74.0]
    assert len(b.probed) <= 2 + math.ceil(math.log2(130))
    assert _bisect(lambda v: False).critical is None  # unsafe even at low
    assert _bisect(lambda v: True).critical == 160.0  # safe at high


# -- the baseline and the plant's friction ----------------------------------------------------
@pytest.mark.slow
def test_aeb_brakes_straight_and_never_steers():
    from bus_tools.app.closed_loop import run_closed_loop
    from ecu.variants import controller_settings
    slow = run_closed_loop(replace(BUILTIN_SCENARIOS["straight"], initial_speed_kmh=60.0),
                           controller_settings("aeb"))
    columns = slow.trace.columns()
    assert np.all(columns["steer_rate"] == 0.0) and np.max(np.abs(columns["e"])) < 1e-6
    assert not slow.summary["reached_obstacle"] and not slow.summary["collision"]
    assert slow.summary["plans"]["count"] == 0
    assert np.all(columns["T_1"][5:] < -500.0)  # braking from detection
    fast = run_closed_loop(BUILTIN_SCENARIOS["straight"], controller_settings("aeb"))
    assert fast.summary["collision"] and fast.summary["v_at_obstacle_kmh"] > 40.0


@pytest.mark.slow
def test_a_lower_friction_brakes_less():
    from plant.world import World
    stops = {}
    for friction in (1.0, 0.5):
        world = World(replace(BUILTIN_SCENARIOS["straight"], obstacle=None, friction=friction))
        for _ in range(1000):  # 1 s of a braking that locks no wheel on either road
            world.apply(0.0, [-700.0 * friction] * 4)
            world.advance()
        stops[friction] = 25.0 - world.sample().vx
    assert stops[0.5] == pytest.approx(stops[1.0] / 2, rel=0.1)
    world = World(replace(BUILTIN_SCENARIOS["straight"], obstacle=None, friction=0.3))
    for _ in range(1000):  # a torque the dry road takes locks the wheels on ice
        world.apply(0.0, [-2000.0] * 4)
        world.advance()
    assert max(world.sample().omega) == 0.0


@pytest.mark.slow
def test_on_a_curve_from_the_start_the_car_starts_in_steady_cornering():
    from plant.world import World
    curve = scenario_from_dict({"curvature": [{"from_s_m": 0.0, "kappa_per_m": 0.005}]})
    world = World(curve)
    start = world.sample()
    assert start.r == pytest.approx(0.005 * 25.0, rel=1e-3) and start.delta > 0
    for _ in range(1000):  # 1 s, no command: the car follows the curve by itself
        world.advance()
    assert abs(world.sample().e) < 0.05
    straight = World(BUILTIN_SCENARIOS["straight"]).sample()
    assert straight.r == 0.0 and straight.delta == 0.0 and straight.vy == 0.0
    with pytest.raises(ScenarioError, match="too sharp"):
        World(scenario_from_dict({"curvature": [{"from_s_m": 0.0, "kappa_per_m": 0.15}]}))


# -- what physics allows, and the goals counted against it -------------------------------------
def _point_mass_offset(speed_mps: float, distance_m: float, kappa_per_m: float,
                       lateral_mps2: float) -> float:
    """e where a point mass reaches s = distance_m: on the road's path at s = 0 (e = 0, sigma
    = 0), constant speed, a constant lateral acceleration toward positive e; the Frenet
    particle model (8) integrated by RK4 in time."""
    def rhs(state):
        s, e, sigma = state
        along = speed_mps * math.cos(sigma) / (1.0 - kappa_per_m * e)
        return np.array([along, speed_mps * math.sin(sigma),
                         lateral_mps2 / speed_mps - kappa_per_m * along])
    state, dt = np.zeros(3), 1e-4
    while state[0] < distance_m:
        k1 = rhs(state)
        k2 = rhs(state + 0.5 * dt * k1)
        k3 = rhs(state + 0.5 * dt * k2)
        k4 = rhs(state + dt * k3)
        state = state + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return float(state[1])


@pytest.mark.parametrize("kappa", [-0.006, 0.0, 0.006])
def test_the_swerve_margin_on_a_curve_is_what_a_point_mass_reaches(kappa):
    from bus_tools.app.campaign.runner import swerve_limit_kmh, swerve_margin_on_curve
    from plant.params import GRAVITY_MPS2
    speed_kmh, distance, edge = 100.0, 18.0, 1.8  # margins 0.8-1.9: where the goals count
    margin = swerve_margin_on_curve(speed_kmh, distance, edge, 1.0, kappa)
    reached = _point_mass_offset(speed_kmh / 3.6, distance, kappa, LUMPED_FRICTION * GRAVITY_MPS2)
    # the small-angle parabola: never more than the point mass reaches, and within 5 %
    assert 0.95 * reached <= margin * edge <= reached
    straight = (swerve_limit_kmh(distance, edge, 1.0) / speed_kmh) ** 2
    if kappa == 0.0:
        assert margin == pytest.approx(straight, rel=1e-12)
    elif kappa > 0:  # the swerve toward the curve's inside: the curve takes v^2 kappa
        assert margin < 0.7 * straight
    else:
        assert margin > 1.3 * straight
    # a curve that takes all the friction leaves nothing to swerve with
    assert swerve_margin_on_curve(speed_kmh, distance, edge, 1.0, 0.05) == 0.0


def _row(controller, speed, safe, *, margin=3.0, on_curve=3.0, braking=False, error=None):
    row = {axis: None for axis in AXES}
    row.update({"initial_speed_kmh": speed, "controller": controller, "safe": safe,
                "swerve_margin": margin, "swerve_margin_on_curve": on_curve,
                "braking_suffices": braking, "error": error})
    return row


def test_the_summary_counts_the_unsafe_runs_where_physics_says_safe():
    from bus_tools.app.campaign.results import goals_by_controller
    rows = [
        _row("robust", 60.0, False, braking=True),          # every goal missed, aeb safe
        _row("aeb", 60.0, True, braking=True),
        _row("robust", 70.0, False, margin=2.5, on_curve=1.5),  # only the straight criterion
        _row("aeb", 70.0, False, margin=2.5, on_curve=1.5),
        _row("robust", 80.0, True, margin=1.0, on_curve=None),
        _row("aeb", 80.0, True, margin=1.0, on_curve=None),
        _row("robust", 90.0, False, error="boom"),          # counted nowhere
        _row("aeb", 90.0, True),
    ]
    goals = goals_by_controller(rows)
    assert goals["robust"] == {
        "cases_twice_the_room": 2, "unsafe_twice_the_room": 2,
        "cases_twice_the_room_on_curve": 1, "unsafe_twice_the_room_on_curve": 1,
        "cases_braking_suffices": 1, "unsafe_braking_suffices": 1,
        "unsafe_where_aeb_safe": 1}
    assert goals["aeb"]["unsafe_where_aeb_safe"] == 0
    assert goals["aeb"]["cases_twice_the_room"] == 3
    assert goals["aeb"]["unsafe_twice_the_room"] == 1
    # without aeb in the sweep there is nothing to compare with
    alone = goals_by_controller([r for r in rows if r["controller"] == "robust"])
    assert alone["robust"]["unsafe_where_aeb_safe"] is None


# -- the command, end to end ------------------------------------------------------------------
GRID = """
name = "t"
base = "straight"
seed = 3
[axes]
initial_speed_kmh = [60.0, 90.0]
"obstacle.edge_m" = [1.6]
[run]
controller = ["paper", "aeb"]
"""


@pytest.fixture(scope="module")
def grid_two_workers(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    spec = _write(root / "grid.toml", GRID)
    proc = _cli("sweep", str(spec), "--out", str(root / "two"), "--workers", "2", cwd=root)
    return root, spec, proc


@pytest.mark.slow
def test_a_sweep_writes_the_contract(grid_two_workers):
    root, spec, proc = grid_two_workers
    out = root / "two"
    table = pq.read_table(out / "results.parquet")
    assert table.schema.names == SCHEMA.names
    rows = table.to_pylist()
    assert len(rows) == 4 and [r["run_index"] for r in rows] == [0, 1, 2, 3]
    assert {(r["initial_speed_kmh"], r["controller"]) for r in rows} == \
        {(60.0, "paper"), (60.0, "aeb"), (90.0, "paper"), (90.0, "aeb")}
    for r in rows:
        assert r["obstacle.edge_m"] == 1.6 and r["obstacle.from_s_m"] == 20.0
        assert r["road_half_width_m"] == 2.5 and r["seed"] == 3 and r["error"] is None
        assert r["safe"] == (not r["collision"] and not r["off_road"])
        assert (r["v_at_obstacle_kmh"] is None) == (not r["reached_obstacle"])
    aeb90 = next(r for r in rows if r["controller"] == "aeb" and r["initial_speed_kmh"] == 90)
    assert aeb90["collision"] and aeb90["plans_count"] == 0
    aeb60 = next(r for r in rows if r["controller"] == "aeb" and r["initial_speed_kmh"] == 60)
    assert aeb60["safe"] and not aeb60["reached_obstacle"]
    summary = json.loads((out / "summary.json").read_text())
    for controller in ("paper", "aeb"):
        mine = [r for r in rows if r["controller"] == controller]
        counts = summary["counts"][controller]
        assert counts["runs"] == 2 and counts["safe"] == sum(r["safe"] for r in mine)
        assert counts["unsafe"] == sum(not r["safe"] for r in mine)
    assert summary["spec"]["axes"]["initial_speed_kmh"] == [60.0, 90.0]
    for controller in ("paper", "aeb"):
        mine = [r for r in rows if r["controller"] == controller]
        goals = summary["goals"][controller]
        room = [r for r in mine if r["swerve_margin"] >= 2.0]
        assert goals["cases_twice_the_room"] == len(room)
        assert goals["unsafe_twice_the_room"] == sum(not r["safe"] for r in room)
        # the straight base: the margin on its (zero) curvature is the straight one
        assert all(r["swerve_margin_on_curve"] == pytest.approx(r["swerve_margin"])
                   for r in mine)
    assert summary["goals"]["paper"]["unsafe_where_aeb_safe"] == sum(
        1 for r in rows if r["controller"] == "paper" and not r["safe"]
        and next(a for a in rows if a["controller"] == "aeb"
                 and a["initial_speed_kmh"] == r["initial_speed_kmh"])["safe"])
    assert "unsafe with twice the room" in proc.stdout
    assert "distributed" in summary["versions"]
    assert (out / "envelope.png").stat().st_size > 10_000
    unsafe = [r for r in rows if not r["safe"]]
    failures = sorted((out / "failures").glob("*.toml"))
    assert len(failures) == len(unsafe) >= 1
    replay = (out / "failures" / "replay.sh").read_text()
    for path in failures:
        scenario = load_scenario(path)  # every failure is a valid scenario file
        assert scenario.obstacle.edge_m == 1.6
        assert f"--scenario {path}" in replay
    assert "--rrd" in replay and "--controller aeb" in replay
    assert "safe" in proc.stdout and "envelope.png" in proc.stdout


@pytest.mark.slow
def test_one_worker_gives_the_same_outcomes_bit_for_bit(grid_two_workers):
    root, spec, _ = grid_two_workers
    _cli("sweep", str(spec), "--out", str(root / "one"), "--workers", "1", "-q", cwd=root)
    assert _outcomes(root / "one") == _outcomes(root / "two")


@pytest.mark.slow
def test_an_existing_output_is_not_overwritten(grid_two_workers):
    root, spec, _ = grid_two_workers
    proc = _cli("sweep", str(spec), "--out", str(root / "two"), check=False, cwd=root)
    assert proc.returncode == 1 and "already holds sweep results" in proc.stderr
    assert "--resume" in proc.stderr


@pytest.mark.slow
def test_a_failing_run_is_a_row_not_the_end_of_the_sweep(tmp_path):
    spec = _write(tmp_path / "s.toml", """
base = "straight"
[axes]
initial_speed_kmh = [50.0]
curvature_per_m = [0.0, 0.15]
[run]
controller = ["aeb"]
""")
    _cli("sweep", str(spec), "--out", str(tmp_path / "o"), "--workers", "1", "-q")
    rows = pq.read_table(tmp_path / "o" / "results.parquet").to_pylist()
    good, bad = rows
    assert good["error"] is None and bad["error"].startswith("ScenarioError") and \
        "too sharp" in bad["error"]
    assert good["safe"] and not bad["safe"]
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["counts"]["aeb"]["errors"] == 1
    assert len(list((tmp_path / "o" / "failures").glob("*.toml"))) == 1


AEB_GRID = """
name = "aeb"
base = "straight"
[axes]
initial_speed_kmh = {from = 50.0, to = 85.0, step = 5.0}
"obstacle.from_s_m" = [18.0, 22.0]
[run]
controller = ["aeb"]
"""


@pytest.fixture(scope="module")
def aeb_reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("aeb")
    spec = _write(root / "aeb.toml", AEB_GRID)
    _cli("sweep", str(spec), "--out", str(root / "reference"), "--workers", "2", "-q")
    return root, spec


@pytest.mark.slow
def test_resume_after_a_kill_gives_the_uninterrupted_results(aeb_reference):
    root, spec = aeb_reference
    out = root / "killed"
    proc = subprocess.Popen([PYTHON, "-m", "bus_tools.app.cli", "sweep", str(spec), "--out",
                             str(out), "--workers", "1", "--batch-size", "1", "-q"],
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while len(list((out / "parts").glob("part-*.parquet"))) < 3:
        assert proc.poll() is None and time.monotonic() < deadline, "no batches written"
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "results.parquet").exists()
    done = sum(pq.read_table(p).num_rows for p in (out / "parts").glob("part-*.parquet"))
    assert 3 <= done < 16
    _cli("sweep", str(spec), "--out", str(out), "--workers", "2", "--resume", "-q")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reused_from_earlier"] == done
    assert _outcomes(out) == _outcomes(root / "reference")
    assert not (out / "parts").exists()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def dask_cluster(tmp_path):
    """A real Dask cluster from Dask's own commands, on 127.0.0.1 only: a scheduler and two
    single-threaded workers without nannies (a killed one stays dead)."""
    if not Path(DASK).exists():
        pytest.skip(f"Dask's command line {DASK} is not installed")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen(
                [DASK, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                 "--host", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                env=env, cwd=REPO))
        from distributed import Client
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address, procs
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.mark.slow
def test_a_dask_cluster_gives_the_same_results_even_when_a_worker_dies(aeb_reference,
                                                                        dask_cluster):
    root, spec = aeb_reference
    address, procs = dask_cluster
    out = root / "cluster"
    sweep = subprocess.Popen([PYTHON, "-m", "bus_tools.app.cli", "sweep", str(spec), "--out",
                              str(out), "--scheduler", address, "--batch-size", "1", "-q"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not list((out / "parts").glob("part-*.parquet")):
        assert sweep.poll() is None and time.monotonic() < deadline, sweep.stderr.read()
        time.sleep(0.05)
    procs[1].kill()  # a worker dies mid-sweep: its runs go to the other
    stdout, stderr = sweep.communicate(timeout=300)
    assert sweep.returncode == 0, stderr
    assert procs[1].poll() is not None
    assert _outcomes(out) == _outcomes(root / "reference")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scheduler"] == address and summary["counts"]["aeb"]["errors"] == 0


@pytest.mark.slow
def test_the_local_clusters_workers_start_without_the_trim_threshold_and_profiler():
    from bus_tools.app.campaign.engine import dask_client
    from bus_tools.host.allocator import TRIM_THRESHOLD_ENV
    client, cluster = dask_client(None, 1)
    try:
        import dask
        seen = client.run(lambda: (os.environ.get(TRIM_THRESHOLD_ENV),
                                   os.environ.get("OMP_NUM_THREADS"),
                                   dask.config.get("distributed.worker.profile.enabled")))
    finally:
        client.close()
        cluster.close()
    assert list(seen.values()) == [(None, "1", False)]
    # the main process's own configuration is left as it was
    assert dask.config.get("distributed.worker.profile.enabled") is True


def test_dasks_info_lines_stay_quiet_whenever_dask_is_first_imported():
    # in a fresh process: importing distributed sets its loggers to INFO, after ours or not
    code = ("import logging; from bus_tools.app.options import quiet_dask_logging; "
            "quiet_dask_logging(); import distributed.batched; "
            "print(logging.getLogger('distributed.batched').getEffectiveLevel())")
    proc = subprocess.run([PYTHON, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout) == logging.WARNING


@pytest.mark.slow
def test_an_unreachable_scheduler_fails_fast_naming_it(tmp_path):
    spec = _write(tmp_path / "s.toml", 'base = "straight"\n')
    address = f"tcp://127.0.0.1:{_free_port()}"
    started = time.monotonic()
    proc = _cli("sweep", str(spec), "--out", str(tmp_path / "o"), "--scheduler", address,
                check=False, timeout=60)
    assert time.monotonic() - started < 20  # 10 s to connect, plus Python's start
    assert proc.returncode == 1 and address in proc.stderr and "error:" in proc.stderr


@pytest.mark.slow
def test_the_search_finds_the_boundary_of_braking_alone(tmp_path):
    spec = _write(tmp_path / "s.toml", """
name = "search"
base = "straight"
[axes]
"obstacle.from_s_m" = [20.0]
[search]
axis = "initial_speed_kmh"
low = 40.0
high = 120.0
resolution = 5.0
[run]
controller = ["aeb"]
""")
    _cli("sweep", str(spec), "--out", str(tmp_path / "o"), "--workers", "2", "-q")
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    (boundary,) = summary["boundaries"]
    critical = boundary["critical"]
    rows = {r["initial_speed_kmh"]: r for r in
            pq.read_table(tmp_path / "o" / "results.parquet").to_pylist()}
    assert rows[critical]["safe"] and not rows[critical + 5.0]["safe"]
    assert all(r["safe"] == (v <= critical) for v, r in rows.items())
    from bus_tools.app.campaign.runner import braking_limit_kmh
    assert 50.0 <= critical <= braking_limit_kmh(20.0, 1.0)  # the brakes are 85 % of it
    assert boundary["probes"] == len(rows) <= 2 + 4
    assert (tmp_path / "o" / "envelope.png").exists()


@pytest.mark.slow
def test_bus_mode_runs_ecu_and_plant_over_a_private_bus_per_run(tmp_path):
    from bus_tools.host.netns import can_unshare
    if not can_unshare():
        pytest.skip("bus mode needs a private network namespace (root and unshare)")
    text = """
base = "straight"
[axes]
initial_speed_kmh = [60.0, 90.0]
[run]
controller = ["aeb"]
mode = "MODE"
"""
    outcomes = {}
    for mode in ("bus", "in-process"):
        spec = _write(tmp_path / f"{mode}.toml", text.replace("MODE", mode))
        _cli("sweep", str(spec), "--out", str(tmp_path / mode), "--workers", "2", "-q")
        outcomes[mode] = pq.read_table(tmp_path / mode / "results.parquet").to_pylist()
    for bus, local in zip(outcomes["bus"], outcomes["in-process"]):
        assert bus["mode"] == "bus" and bus["error"] is None
        assert (bus["safe"], bus["collision"], bus["reached_obstacle"]) == \
            (local["safe"], local["collision"], local["reached_obstacle"])
        if local["reached_obstacle"]:
            assert bus["v_at_obstacle_kmh"] == pytest.approx(local["v_at_obstacle_kmh"], abs=0.5)


def _indented_block(text: str, after: str) -> str:
    """The first indented block after the line that starts with ``after``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(after))
    block, inside = [], False
    for line in lines[start + 1:]:
        if line.startswith("    "):
            block.append(line[4:])
            inside = True
        elif inside and line.strip():
            break
    return "\n".join(block)


def test_the_documented_spec_and_scenario_files_are_valid():
    spec = parse_spec(tomllib.loads(_indented_block(
        (REPO / "docs" / "campaign.md").read_text(), "## The spec")), source="docs")
    assert spec.search.axis == "initial_speed_kmh"  # searched, so not also swept
    assert set(spec.axes) == set(AXES) - {"initial_speed_kmh"}
    assert spec.controllers == ("paper", "robust", "aeb")
    scenario = scenario_from_dict(tomllib.loads(_indented_block(
        (REPO / "README.md").read_text(), "## Scenario files")), source="README")
    assert scenario.friction == 1.0 and scenario.obstacle.speed_mps == 1.0
    for path in (REPO / "examples" / "sweeps").glob("*.toml"):
        from bus_tools.app.campaign.spec import load_spec
        assert load_spec(path).controllers == ("paper", "robust", "aeb"), path


def test_a_batch_half_written_by_a_killed_sweep_is_cleaned_up_at_the_end(tmp_path):
    """A sweep killed while it wrote a batch leaves the batch's temporary file in parts/; the
    resumed sweep never reads it (its runs run again) and removes it with the parts."""
    from bus_tools.app.campaign.results import PARTS, RESULTS, ResultStore
    from bus_tools.app.campaign.runner import outcome
    cases = grid_cases(parse_spec({"name": "t", "base": "straight",
                                   "axes": {"initial_speed_kmh": [60.0, 70.0]}}))
    first = ResultStore(tmp_path)
    first.add(outcome(cases[0], None, error="RuntimeError: stand-in"))
    first.flush()
    stray = tmp_path / PARTS / ".part-00002.parquet.0123abcd.partial"
    stray.write_bytes(b"PAR1 cut short")
    resumed = ResultStore(tmp_path)
    assert resumed.load() == 1
    resumed.add(outcome(cases[1], None, error="RuntimeError: stand-in"))
    table = resumed.finish([case.run_key for case in cases])
    assert table.num_rows == 2 and (tmp_path / RESULTS).exists()
    assert not (tmp_path / PARTS).exists()


@pytest.mark.parametrize("value, settings_value", [(0.05, 0.05), ("off", None)])
def test_the_friction_excess_reaches_the_planning_runs_only(value, settings_value):
    from bus_tools.app.campaign.runner import _settings
    from ecu.controller import ControllerSettings
    axes = {"initial_speed_kmh": [80.0]}
    run = {"controller": ["paper", "robust", "aeb"]}
    plain = grid_cases(parse_spec({"base": "straight", "axes": axes, "run": run}))
    given = grid_cases(parse_spec({"base": "straight", "axes": axes,
                                   "run": {**run, "friction_excess": value}}))
    paper, robust, aeb = given
    assert paper.friction_excess == robust.friction_excess == value
    assert aeb.friction_excess is None
    # the planning runs are other runs (their keys); aeb's is the same run (--resume keeps it)
    assert paper.run_key != plain[0].run_key and robust.run_key != plain[1].run_key
    assert aeb.run_key == plain[2].run_key
    assert robust.run_options()[-2:] == ["--friction-excess", str(value)]
    assert "--friction-excess" not in aeb.run_options()
    assert _settings(paper).friction_excess == _settings(robust).friction_excess == \
        settings_value
    default = ControllerSettings().friction_excess
    assert _settings(plain[0]).friction_excess == _settings(plain[1]).friction_excess == default


def test_a_bad_friction_excess_is_named():
    for bad in (-1.0, 0.0, "on", True):
        with pytest.raises(SweepSpecError,
                           match=r"run.friction_excess: expected \"off\" or a fraction"):
            parse_spec({"base": "straight", "run": {"controller": ["robust"],
                                                    "friction_excess": bad}})
    with pytest.raises(SweepSpecError, match=r"only for the planning controllers"):
        parse_spec({"base": "straight", "run": {"controller": ["aeb"],
                                                "friction_excess": 0.01}})


def test_the_predictive_obstacle_reaches_the_planning_runs_only():
    from bus_tools.app.campaign.runner import _settings
    axes = {"initial_speed_kmh": [80.0]}
    run = {"controller": ["paper", "robust", "aeb"]}
    plain = grid_cases(parse_spec({"base": "moving", "axes": axes, "run": run}))
    predicting = grid_cases(parse_spec({"base": "moving", "axes": axes,
                                        "run": {**run, "predictive_obstacle": True}}))
    assert [c.predictive_obstacle for c in predicting] == [True, True, False]
    assert [c.run_key == p.run_key for c, p in zip(predicting, plain)] == [False, False, True]
    assert "--predictive-obstacle" in predicting[0].run_options()
    assert "--predictive-obstacle" not in plain[0].run_options()
    assert _settings(predicting[1]).predictive_obstacle and \
        not _settings(plain[1]).predictive_obstacle
    with pytest.raises(SweepSpecError, match=r"run.predictive_obstacle: expected true or false"):
        parse_spec({"base": "moving", "run": {"predictive_obstacle": "yes"}})


def test_the_wheel_slip_limit_reaches_every_run_and_is_validated():
    from bus_tools.app.campaign.runner import _settings
    axes = {"initial_speed_kmh": [80.0]}
    run = {"controller": ["paper", "robust", "aeb"]}
    plain = grid_cases(parse_spec({"base": "straight", "axes": axes, "run": run}))
    limited = grid_cases(parse_spec({"base": "straight", "axes": axes,
                                     "run": {**run, "wheel_slip_limit": True}}))
    assert [c.wheel_slip_limit for c in limited] == [True, True, True]
    assert all(c.run_key != p.run_key for c, p in zip(limited, plain))
    assert all("--wheel-slip-limit" in c.run_options() for c in limited)
    assert not any("--wheel-slip-limit" in c.run_options() for c in plain)
    assert all(_settings(c).wheel_slip is not None for c in limited)
    assert all(_settings(c).wheel_slip is None for c in plain)
    with pytest.raises(SweepSpecError, match=r"run.wheel_slip_limit: expected true or false"):
        parse_spec({"base": "straight", "run": {"wheel_slip_limit": 1}})


def test_the_friction_estimate_reaches_every_run_with_the_wheel_slip_limit():
    from bus_tools.app.campaign.runner import _settings
    axes = {"initial_speed_kmh": [80.0]}
    run = {"controller": ["paper", "robust", "aeb"]}
    plain = grid_cases(parse_spec({"base": "straight", "axes": axes, "run": run}))
    estimating = grid_cases(parse_spec({"base": "straight", "axes": axes,
                                        "run": {**run, "friction_estimate": True}}))
    assert [c.friction_estimate for c in estimating] == [True, True, True]
    assert all(c.run_key != p.run_key for c, p in zip(estimating, plain))
    assert all("--friction-estimate" in c.run_options() for c in estimating)
    assert not any("--friction-estimate" in c.run_options() for c in plain)
    # the estimate reads wheels held near their peak: the limit comes with it
    assert all(_settings(c).friction_estimate is not None and _settings(c).wheel_slip is not None
               for c in estimating)
    assert all(_settings(c).friction_estimate is None for c in plain)
    from bus_tools.app.campaign.runner import outcome
    summary = {"min_obstacle_clearance_m": 0.3, "max_abs_e_m": 1.5, "collision": False,
               "off_road": False, "final_speed_kmh": 3.0, "sim_time_s": 2.0,
               "end_reason": "stopped", "plans": {"count": 9},
               "friction_estimate": {"mu_hat_final": 0.55, "changes": [
                   {"time_s": 0.05, "s_m": 1.2, "friction_share": 0.52, "mu_hat": 0.55}] * 3}}
    row = outcome(estimating[0], summary)
    assert row["mu_hat_final"] == 0.55 and row["mu_hat_changes"] == 3
    del summary["friction_estimate"]
    row = outcome(plain[0], summary)
    assert row["mu_hat_final"] is None and row["mu_hat_changes"] is None
    with pytest.raises(SweepSpecError, match=r"run.friction_estimate: expected true or false"):
        parse_spec({"base": "straight", "run": {"friction_estimate": "on"}})


def test_the_planner_rescue_reaches_the_solver_and_is_validated():
    from bus_tools.app.campaign.runner import _settings
    axes = {"initial_speed_kmh": [80.0]}
    run = {"controller": ["robust"], "planner_backend": "fatrop"}
    plain = grid_cases(parse_spec({"base": "straight", "axes": axes, "run": run}))[0]
    rescued = grid_cases(parse_spec({"base": "straight", "axes": axes,
                                     "run": {**run, "planner_rescue": "ipopt"}}))[0]
    same = grid_cases(parse_spec({"base": "straight", "axes": axes,
                                  "run": {**run, "planner_rescue": "fatrop"}}))[0]
    assert _settings(rescued).solver.rescue_backend == "ipopt"
    assert _settings(plain).solver.rescue_backend == "fatrop"
    # another run (its key); the default keeps the keys of earlier sweeps
    assert rescued.run_key != plain.run_key and same.run_key == plain.run_key
    assert rescued.run_options()[-2:] == ["--planner-rescue", "ipopt"]
    assert "--planner-rescue" not in plain.run_options()
    with pytest.raises(SweepSpecError, match=r"run.planner_rescue: expected one of fatrop, "
                                             r"ipopt, got 'snopt'"):
        parse_spec({"base": "straight", "run": {**run, "planner_rescue": "snopt"}})
    with pytest.raises(SweepSpecError, match=r"run.planner_rescue: only with planner_backend = "
                                             r"\"fatrop\""):
        parse_spec({"base": "straight", "run": {"planner_rescue": "ipopt"}})


@pytest.mark.slow
def test_a_sweep_planned_by_fatrop_with_ipopts_rescue_passes_where_fatrops_collides():
    """The goals cell where fatrop stalls on `robust`'s first plans (docs/controller.md, the
    rescue by IPOPT): 70 km/h, a walking moose 14 m ahead at edge 1.8 m, straight, 2.5 m."""
    from bus_tools.app.campaign.runner import run_case
    axes = {"initial_speed_kmh": [70.0], "obstacle.from_s_m": [14.0], "obstacle.edge_m": [1.8],
            "obstacle.speed_mps": [1.0], "road_half_width_m": [2.5]}
    run = {"controller": ["robust"], "planner_backend": "fatrop"}
    rows = {rescue: run_case(grid_cases(parse_spec(
                {"base": "straight", "axes": axes,
                 "run": {**run, "planner_rescue": rescue}}))[0])
            for rescue in ("fatrop", "ipopt")}
    assert rows["fatrop"]["collision"] and not rows["fatrop"]["safe"]
    assert rows["ipopt"]["safe"], rows["ipopt"]
    assert rows["ipopt"]["plans_failed"] < rows["fatrop"]["plans_failed"]


# -- the time limit ---------------------------------------------------------------------------
def test_the_time_limit_is_validated_and_is_not_part_of_a_run():
    axes = {"initial_speed_kmh": [80.0]}
    plain = grid_cases(parse_spec({"base": "straight", "axes": axes}))
    limited = grid_cases(parse_spec({"base": "straight", "axes": axes,
                                     "run": {"time_limit_s": 30}}))
    assert plain[0].time_limit_s == 600.0 and limited[0].time_limit_s == 30.0
    # how long a run may take is not what it is: --resume keeps the rows of either
    assert limited[0].run_key == plain[0].run_key
    for bad in (0, -5.0, "10 s", True, float("inf")):
        with pytest.raises(SweepSpecError, match=r"run.time_limit_s: expected a wall time in "
                                                 r"seconds > 0, got"):
            parse_spec({"base": "straight", "run": {"time_limit_s": bad}})


@pytest.mark.slow
def test_a_run_past_its_time_limit_is_a_row_and_the_sweep_goes_on(tmp_path):
    """A run that never returns (as fatrop's restoration phase once did) is stopped at the
    spec's time limit by restarting its worker; the other runs finish as without it."""
    import threading
    from bus_tools.app.campaign.engine import run_sweep
    from bus_tools.app.campaign.runner import run_case
    spec = parse_spec({"base": "straight", "axes": {"initial_speed_kmh": [50.0, 55.0, 60.0,
                                                                          65.0, 70.0]},
                       "run": {"controller": ["aeb"], "time_limit_s": 4.0}}, source="t")

    def never_ends_at_55(case):  # nested: pickled by value to the workers
        if case.values["initial_speed_kmh"] == 55.0:
            time.sleep(3600)
        return run_case(case)

    done = {}
    sweep = threading.Thread(target=lambda: done.update(outcome=run_sweep(
        spec, tmp_path / "o", workers=2, task=never_ends_at_55)), daemon=True)
    sweep.start()
    sweep.join(timeout=300)
    assert not sweep.is_alive(), "the sweep did not end: the time limit stopped nothing"
    rows = {r["initial_speed_kmh"]: r for r in done["outcome"].rows}
    assert list(rows) == [50.0, 55.0, 60.0, 65.0, 70.0]  # every run, in the spec's order
    stopped = rows.pop(55.0)
    assert stopped["error"].startswith("TimeoutError: the run took more than "
                                       "run.time_limit_s = 4 s") and not stopped["safe"]
    assert stopped["wall_time_s"] > 4.0
    for speed, row in rows.items():
        assert row["error"] is None and row == {**run_case(grid_cases(spec)[
            [50.0, 55.0, 60.0, 65.0, 70.0].index(speed)]), "wall_time_s": row["wall_time_s"]}
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["counts"]["aeb"]["errors"] == summary["counts"]["aeb"]["timed_out"] == 1
    assert summary["counts"]["aeb"]["safe"] == 4
    # resumed (with a longer limit), the timed-out run runs again; the other rows are kept
    resumed = run_sweep(replace(spec, time_limit_s=60.0), tmp_path / "o", workers=1,
                        resume=True)
    assert resumed.reused == 4
    assert [r["error"] for r in resumed.rows] == [None] * 5
    assert resumed.rows[1] == {**run_case(grid_cases(spec)[1]),
                               "wall_time_s": resumed.rows[1]["wall_time_s"]}


@pytest.mark.slow
def test_on_a_cluster_without_nannies_a_run_past_its_limit_ends_its_worker(tmp_path,
                                                                           dask_cluster):
    """``dask worker --no-nanny`` cannot be restarted: the worker whose run is past its limit
    ends instead, and the other worker finishes the sweep."""
    from bus_tools.app.campaign.engine import run_sweep
    from bus_tools.app.campaign.runner import run_case
    address, procs = dask_cluster
    spec = parse_spec({"base": "straight", "axes": {"initial_speed_kmh": [50.0, 55.0, 60.0]},
                       "run": {"controller": ["aeb"], "time_limit_s": 4.0}}, source="t")

    def never_ends_at_55(case):  # nested: pickled by value to the workers
        if case.values["initial_speed_kmh"] == 55.0:
            time.sleep(3600)
        return run_case(case)

    rows = run_sweep(spec, tmp_path / "o", scheduler=address, task=never_ends_at_55).rows
    assert [r["error"] is None for r in rows] == [True, False, True]
    assert rows[1]["error"].endswith("was stopped by ending its worker (it had no nanny to "
                                     "restart it)")
    deadline = time.monotonic() + 30
    while all(proc.poll() is None for proc in procs[1:]):
        assert time.monotonic() < deadline, "no worker ended"
        time.sleep(0.1)
    assert sum(proc.poll() is None for proc in procs[1:]) == 1


def test_a_bus_run_past_its_time_limit_is_stopped_with_its_children(tmp_path):
    """``moose-hil run`` starts the ECU and the plant as its children: the time limit stops
    the whole process group, not the parent alone."""
    from bus_tools.app.campaign.runner import _run_with_time_limit
    child_pid = tmp_path / "child.pid"
    argv = ["/bin/sh", "-c", f"sleep 600 & echo $! > {child_pid}; wait"]
    with pytest.raises(TimeoutError, match=r"run.time_limit_s = 1 s"):
        _run_with_time_limit(argv, dict(os.environ), 1.0)
    pid = int(child_pid.read_text())
    deadline = time.monotonic() + 10
    while Path(f"/proc/{pid}").exists() and \
            Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z":
        assert time.monotonic() < deadline, "the run's child still runs"
        time.sleep(0.05)
    done = _run_with_time_limit(["/bin/sh", "-c", "echo out; echo err >&2; exit 3"],
                                dict(os.environ), 10.0)
    assert (done.returncode, done.stdout, done.stderr) == (3, "out\n", "err\n")


def test_a_start_without_steady_cornering_is_an_error_row_and_the_grid_goes_on():
    """docs/campaign.md, the spec: the one invalid combination found only when a run builds its
    plant. 110 km/h on a 0.006 1/m curve with half the tyres' friction has no steady cornering;
    the spec is accepted, that run is a row that names why, and its neighbour starts."""
    from bus_tools.app.campaign.runner import run_case
    spec = parse_spec({"base": "straight",
                       "axes": {"initial_speed_kmh": [110.0], "curvature_per_m": [0.006],
                                "friction": [0.5, 1.0], "end_s_m": [3.0]},
                       "run": {"controller": ["aeb"]}})
    wet, dry = (run_case(case) for case in grid_cases(spec))
    assert "no steady cornering" in wet["error"] and not wet["safe"]
    assert dry["error"] is None and dry["sim_time_s"] > 0.0


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[1] / "examples" /
                                         "sweeps").glob("*.toml")), ids=lambda p: p.stem)
def test_every_example_sweep_is_valid(path):
    from bus_tools.app.campaign.spec import load_spec
    spec = load_spec(path)
    assert spec.cells() and spec.controllers


def test_the_wet_examples_plan_for_the_dry_road_on_a_wet_one():
    """examples/sweeps/wet07.toml and wet05.toml (docs/controller.md, the wheel-slip limit):
    the tyres at 0.7 and 0.5 of their friction, the ECU's mu_hat the dry road's 1.07."""
    from bus_tools.app.campaign.spec import load_spec
    examples = Path(__file__).resolve().parents[1] / "examples" / "sweeps"
    for name, friction in (("wet07", 0.7), ("wet05", 0.5)):
        cases = grid_cases(load_spec(examples / f"{name}.toml"))
        assert len(cases) == 216 * 3
        assert {case.values["friction"] for case in cases} == {friction}
        assert {round(case.mu_hat, 6) for case in cases} == {1.07}
