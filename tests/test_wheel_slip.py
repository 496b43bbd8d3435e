"""The wheel-slip limit (``ecu/wheel_slip.py``, ``ControllerSettings.wheel_slip``,
``--wheel-slip-limit``; docs/controller.md, the wheel-slip limit)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from bus_tools.app.closed_loop import run_closed_loop
from ecu.follower import FollowerParams
from ecu.variants import controller_settings
from ecu.wheel_slip import WheelSlipParams, limit_wheel_slip, slip_ratios

GEOMETRY = FollowerParams()
RADIUS = GEOMETRY.wheel_radius_m


def _limit(torques, omega, vx=20.0, vy=0.0, r=0.0, delta=0.0, params=WheelSlipParams()):
    return limit_wheel_slip(params, torques, omega, vx, vy, r, delta, RADIUS, GEOMETRY.lx_m,
                            GEOMETRY.ly_m)


def _omega(vx, slip):
    """The wheel speed of a wheel rolling straight at ``vx`` with braking slip ``slip``."""
    return vx * (1.0 + slip) / RADIUS


def test_wheels_below_the_peak_slip_keep_their_torques_to_the_bit():
    torques = (-1234.5678, -1000.0, -800.25, -0.0)
    omega = tuple(_omega(20.0, s) for s in (-0.099, -0.05, 0.0, -0.02))
    out = _limit(torques, omega)
    assert all(a is b for a, b in zip(out, torques))  # the same floats, not recomputed


def test_the_torque_falls_linearly_past_the_peak_and_is_released_beyond():
    params = WheelSlipParams(slip_peak=0.10, slip_released=0.25)
    slips = (-0.10, -0.175, -0.25, -1.0)  # at the peak, half-way, released, locked
    out = _limit((-2000.0,) * 4, tuple(_omega(20.0, s) for s in slips), params=params)
    assert out == pytest.approx((-2000.0, -1000.0, 0.0, 0.0), abs=1e-6)


def test_nothing_is_released_below_the_minimum_speed():
    params = WheelSlipParams(min_speed_mps=3.0)
    locked = (0.0, 0.0, 0.0, 0.0)
    assert _limit((-900.0,) * 4, locked, vx=2.9, params=params) == (-900.0,) * 4
    assert _limit((-900.0,) * 4, locked, vx=3.1, params=params) == (0.0,) * 4


def test_the_slip_is_taken_along_each_wheel():
    """A yawing car: the outer wheels roll faster. Wheels spinning exactly at their own
    velocity along the wheel have no slip; the steered front wheels see (40)'s velocity."""
    vx, vy, r, delta = 20.0, -0.5, 0.6, 0.1
    omega = []
    for i in range(4):
        steer = delta if i < 2 else 0.0
        wheel_vx = ((vx - r * GEOMETRY.ly_m[i]) * math.cos(steer)
                    + (vy + r * GEOMETRY.lx_m[i]) * math.sin(steer))
        omega.append(wheel_vx / RADIUS)
    ratios = slip_ratios(omega, vx, vy, r, delta, RADIUS, GEOMETRY.lx_m, GEOMETRY.ly_m, 3.0)
    assert ratios == pytest.approx([0.0] * 4, abs=1e-12)
    # the same wheel speeds taken as if the car drove straight: the inner (left) wheels of
    # this left turn would seem to brake, the outer ones to spin
    straight = slip_ratios(omega, vx, 0.0, 0.0, 0.0, RADIUS, GEOMETRY.lx_m, GEOMETRY.ly_m, 3.0)
    assert straight[0] < -0.02 and straight[2] < -0.02
    assert straight[1] > 0.02 and straight[3] > 0.02


@pytest.mark.parametrize("peak, released", [(0.0, 0.2), (0.3, 0.2), (0.1, 1.5)])
def test_bad_thresholds_are_named(peak, released):
    with pytest.raises(ValueError, match="slip_peak"):
        WheelSlipParams(slip_peak=peak, slip_released=released)


def _worst_slip(result) -> float:
    """The most negative braking slip ratio of any wheel above 8 m/s over the ground."""
    cols = result.trace.columns()
    worst = 0.0
    for k in range(0, len(cols["vx"]), 10):
        omega = [cols[f"omega_{i}"][k] for i in range(1, 5)]
        ratios = slip_ratios(omega, cols["vx"][k], cols["vy"][k], cols["r"][k], cols["delta"][k],
                             RADIUS, GEOMETRY.lx_m, GEOMETRY.ly_m, 8.0)
        worst = min([worst] + [x for x in ratios if x is not None])
    return worst


@pytest.mark.slow
@pytest.mark.parametrize("speed_kmh", [88.0, 92.0])
def test_on_a_wet_road_the_limit_keeps_the_wheels_turning_and_the_car_on_the_road(
        speed_kmh, wet_left_curve):
    """Without the limit the paper's follower, aiming at the dry road's friction, locks the
    wheels: the car slides on, 2.8-4.0 m past the curve's outer edge and still at 24-40 km/h at
    s = 80 m. With it the wheels keep turning near their peak slip, the same ECU keeps the road
    and brakes harder (docs/controller.md, the wheel-slip limit)."""
    scenario = wet_left_curve(speed_kmh)
    settings = controller_settings("paper")
    locked = run_closed_loop(scenario, settings)
    limited = run_closed_loop(scenario, replace(settings, wheel_slip=WheelSlipParams()))
    assert locked.summary["max_past_edge_m"] > 2.0
    assert _worst_slip(locked) < -0.9  # locked
    assert not limited.summary["off_road"] and limited.summary["max_past_edge_m"] == 0.0
    assert _worst_slip(limited) > -0.5
    assert limited.summary["final_speed_kmh"] < locked.summary["final_speed_kmh"] - 10.0


def test_the_ecu_node_gives_the_controller_the_wheel_speeds_of_the_state_frame():
    """Over the bus the limit works on PLANT_STATE's omega_1..4: the node puts them in the
    sample it steps the controller with."""
    from types import SimpleNamespace

    from bus_tools.can.codec import load_database
    from ecu.node import EcuNode
    from ecu.planner import MotionPlanner

    class Stepped(Exception):
        pass

    def step(time_ns, s, e, meas, dt_s):
        raise Stepped(meas)

    node = EcuNode(SimpleNamespace(db=load_database()), planner=MotionPlanner())
    node.controller = SimpleNamespace(step=step, set_road=lambda road: None)
    names = ("dpsi", "vx", "vy", "r", "delta", "vx_dot", "vy_dot",
             *(f"{n}_{i}" for n in ("alpha", "Fz", "omega") for i in range(1, 5)))
    state = {"tick": 7, "s": 1.0, "e": 0.0, **{name: 0.5 for name in names}}
    state.update({"omega_1": 61.0, "omega_2": 62.0, "omega_3": 63.0, "omega_4": 64.0})
    with pytest.raises(Stepped) as stepped:
        node._on_state(state)
    assert stepped.value.args[0].omega == (61.0, 62.0, 63.0, 64.0)
