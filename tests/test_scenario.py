"""Scenarios: the built-ins of the paper and the TOML file contract, with full validation."""

from __future__ import annotations

import pytest

from plant.scenario import BUILTIN_SCENARIOS, ScenarioError, load_scenario

GOOD = """
name = "my-case"
initial_speed_kmh = 80.0
road_half_width_m = 3.0
end_s_m = 45.0
[[curvature]]
from_s_m = 0.0
kappa_per_m = 0.0
[[curvature]]
from_s_m = 10.0
kappa_per_m = 0.01
[obstacle]
from_s_m = 20.0
to_s_m = 22.0
edge_m = 1.3
speed_mps = 1.0
"""


def test_builtins_are_the_papers_scenarios():
    assert set(BUILTIN_SCENARIOS) == {"straight", "left", "right", "moving"}
    left, right, moving = (BUILTIN_SCENARIOS[n] for n in ("left", "right", "moving"))
    assert left.kappa_at(9.99) == 0.0 and left.kappa_at(10.0) == 0.01
    assert right.kappa_at(30.0) == -0.01
    assert moving.kappa_at(30.0) == 0.01
    # (39a): emin = 1.3 - v_obs t over the span, -2.5 elsewhere
    assert moving.emin_at(21.0, 0.5) == pytest.approx(0.8)
    assert left.emin_at(21.0, 0.5) == pytest.approx(1.3)
    assert moving.emin_at(19.9, 0.5) == -2.5 and moving.emin_at(22.1, 0.0) == -2.5
    assert BUILTIN_SCENARIOS["straight"].initial_speed_mps == pytest.approx(25.0)


def test_a_toml_file_loads(tmp_path):
    path = tmp_path / "case.toml"
    path.write_text(GOOD)
    scenario = load_scenario(path)
    assert scenario.name == "my-case"
    assert scenario.road_half_width_m == 3.0
    assert scenario.end_s_m == 45.0
    assert scenario.kappa_at(15.0) == 0.01
    assert scenario.obstacle.speed_mps == 1.0
    assert scenario.emin_at(21.0, 1.0) == pytest.approx(0.3)
    assert scenario.emin_at(30.0, 1.0) == -3.0


@pytest.mark.parametrize("replace,needle", [
    ('initial_speed_kmh = 80.0', "initial_speed_kmh"),
    ('end_s_m = 45.0', "end_s_m"),
    ('to_s_m = 22.0', "to_s_m"),
    ('kappa_per_m = 0.01', "curvature[1].kappa_per_m"),
])
def test_bad_values_are_named(tmp_path, replace, needle):
    bad = {"initial_speed_kmh = 80.0": "initial_speed_kmh = -5.0",
           "end_s_m = 45.0": 'end_s_m = "far"',
           "to_s_m = 22.0": "to_s_m = 19.0",
           "kappa_per_m = 0.01": "kappa_per_m = 3.0"}[replace]
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace(replace, bad))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert needle in str(info.value)


def test_every_problem_is_reported_at_once(tmp_path):
    text = GOOD.replace("road_half_width_m = 3.0", "road_half_width = 3.0").replace(
        "from_s_m = 10.0", "from_s_m = -1.0").replace("edge_m = 1.3", "edge_m = 5.0")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "unknown key 'road_half_width'" in message
    assert "curvature[1].from_s_m" in message          # not sorted
    assert "obstacle.edge_m" in message                  # no gap left


def test_unknown_name_and_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario 'moose'.*straight, left, right, moving"):
        load_scenario("moose")
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("name = [unclosed")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(broken)


def test_distances_beyond_what_the_bus_carries_are_refused(tmp_path):
    """s, end_s and from_s travel in 25-bit signals of 0..335 m: a longer road is refused when
    the file is read, not half-way through a run."""
    path = tmp_path / "long.toml"
    path.write_text(GOOD.replace("end_s_m = 45.0", "end_s_m = 600.0"))
    with pytest.raises(ScenarioError, match=r"end_s_m.*335"):
        load_scenario(path)
