"""The friction estimate (``ecu/friction_estimate.py``, ``ControllerSettings.friction_estimate``,
``--friction-estimate``; docs/controller.md, the friction estimate)."""

from __future__ import annotations

import itertools
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from bus_tools.app.closed_loop import run_closed_loop
from ecu.controller import Controller, ControllerSettings
from ecu.follower import FollowerParams
from ecu.friction_estimate import (FRONT_TYRE_SHAPE, REAR_TYRE_SHAPE, FrictionEstimateParams,
                                   FrictionEstimator)
from ecu.variants import controller_settings
from ecu.wheel_slip import WheelSlipParams
from plant.model import _magic_formula
from plant.params import VehicleParams
from plant.scenario import BUILTIN_SCENARIOS

GEOMETRY = FollowerParams()
RADIUS = GEOMETRY.wheel_radius_m
FZ_N = (5200.0, 5100.0, 4300.0, 4200.0)


def test_the_ecus_tyre_shape_is_the_plants_magic_formula():
    """The estimate divides by the dry road's force of ``TyreShape``; it must be the plant's
    (44), (46), (48) at friction 1, or every estimate is off by the difference."""
    vehicle = VehicleParams()
    for wheel, shape in ((0, FRONT_TYRE_SHAPE), (2, REAR_TYRE_SHAPE)):
        for kappa, alpha in itertools.product((-0.4, -0.2, -0.12, -0.05, 0.0),
                                              (-0.2, -0.05, 0.0, 0.03, 0.15)):
            fx, _ = _magic_formula(vehicle, wheel, kappa, alpha)
            assert shape.force_per_load(kappa, alpha) == pytest.approx(float(ca.evalf(fx)),
                                                                       abs=1e-12)


def _estimator(mu_hat=1.07, **overrides):
    return FrictionEstimator(FrictionEstimateParams(**overrides), mu_hat)


def _feed(estimator, friction, slips, alpha=0.04, steps=40, vx=25.0, start_ns=0):
    """``steps`` samples 1 ms apart of a car rolling straight at ``vx`` with the wheels held at
    ``slips`` (constant wheel speeds: omega_dot = 0, so the brake torque balances the tyre's
    force, T = R F_x, F_x the plant's Magic Formula scaled by ``friction``). Returns every
    change of mu_hat."""
    vehicle = VehicleParams()
    omega = tuple(vx * (1.0 + s) / RADIUS for s in slips)
    torque = []
    for i, s in enumerate(slips):
        fx, _ = _magic_formula(vehicle, i, s, alpha, friction)
        torque.append(RADIUS * float(ca.evalf(fx)) * FZ_N[i])
    changes = []
    for k in range(steps):
        changed = estimator.update(start_ns + k * 1_000_000, vx, 0.0, 0.0, 0.0, omega,
                                   (alpha,) * 4, FZ_N, tuple(torque), RADIUS, GEOMETRY.lx_m,
                                   GEOMETRY.ly_m)
        if changed is not None:
            changes.append((k, changed))
    return changes


@pytest.mark.parametrize("inertia_kgm2, exact", [(2.0, True), (0.0, False)])
def test_the_wheels_own_spin_inertia_is_taken_out_of_the_brake_torque(inertia_kgm2, exact):
    """A car slowing at 8 m/s^2, each wheel at constant slip: I_w omega_dot (about 45 N m) of
    the torque decelerates the wheel, the rest is the road's force (59)."""
    vehicle = VehicleParams()
    estimator = _estimator(wheel_inertia_kgm2=inertia_kgm2)
    slips, alpha, friction, decel = (-0.15, -0.18, -0.13, -0.2), 0.04, 0.6, 8.0
    for k in range(40):
        vx = 25.0 - decel * k * 1e-3
        omega = tuple(vx * (1.0 + s) / RADIUS for s in slips)
        torque = []
        for i, s in enumerate(slips):
            fx, _ = _magic_formula(vehicle, i, s, alpha, friction)
            omega_dot = -decel * (1.0 + s) / RADIUS
            torque.append(RADIUS * float(ca.evalf(fx)) * FZ_N[i] + 2.0 * omega_dot)
        estimator.update(k * 1_000_000, vx, 0.0, 0.0, 0.0, omega, (alpha,) * 4, FZ_N,
                         tuple(torque), RADIUS, GEOMETRY.lx_m, GEOMETRY.ly_m)
    if exact:
        assert estimator.friction_share == pytest.approx(friction, abs=1e-6)
    else:  # the whole torque counted as the road's force: an overestimate
        assert estimator.friction_share > friction * 1.01


@pytest.mark.parametrize("friction, mu_hat", [(0.5, 0.50), (0.7, 0.70), (0.3, 0.30)])
def test_wheels_past_their_peak_give_the_roads_share_of_the_dry_friction(friction, mu_hat):
    estimator = _estimator()
    changes = _feed(estimator, friction, (-0.15, -0.18, -0.13, -0.2))
    assert estimator.friction_share == pytest.approx(friction, abs=1e-9)
    # 1.07 x friction, rounded down to 0.05 (the offset in floor keeps 0.7 x 1.07 = 0.749 at 0.70)
    assert changes and changes[-1][1] == pytest.approx(mu_hat)
    assert estimator.mu_hat == pytest.approx(mu_hat) and estimator.in_use
    # after hold_s (20 ms) past the peak and min_samples (20: five steps of four wheels)
    assert changes[0][0] == 25


def test_the_dry_road_changes_nothing():
    estimator = _estimator()
    assert _feed(estimator, 1.0, (-0.15, -0.18, -0.13, -0.2)) == []
    assert estimator.friction_share == pytest.approx(1.0, abs=1e-9)
    assert estimator.mu_hat == 1.07 and not estimator.in_use


def test_a_road_a_little_wetter_than_lower_below_says_is_not_taken():
    estimator = _estimator(lower_below=0.9)
    assert _feed(estimator, 0.92, (-0.15,) * 4) == []  # 1.07 x 0.92 = 0.98 > 0.9 x 1.07
    # 0.91 < 0.963: taken once the mean of both stretches is below it
    assert _feed(estimator, 0.85, (-0.15,) * 4, steps=400, start_ns=10**9)


@pytest.mark.parametrize("slips", [(-0.05, -0.08, -0.02, -0.09),  # below the peak
                                   (-0.9, -1.0, -0.7, -0.6)])       # locked
def test_wheels_below_their_peak_or_locked_say_nothing(slips):
    estimator = _estimator()
    assert _feed(estimator, 0.5, slips) == []
    assert estimator.friction_share is None and estimator.mu_hat == 1.07


def test_the_estimate_never_rises_above_the_ecus_mu_hat_and_follows_the_mean():
    estimator = _estimator(mu_hat=0.8)
    _feed(estimator, 0.5, (-0.15,) * 4)
    assert estimator.mu_hat == pytest.approx(0.5)
    _feed(estimator, 1.0, (-0.15,) * 4, steps=400, start_ns=10**9)  # a dry stretch after
    assert estimator.mu_hat == 0.8  # capped at the ECU's own


@pytest.mark.parametrize("rise_hysteresis, after_the_wetter, after_the_drier", [
    (0.025, 0.70, 0.75), (0.0, 0.75, 0.80)])
def test_once_in_use_the_estimate_rises_a_step_only_clear_of_it(rise_hysteresis,
                                                                after_the_wetter,
                                                                after_the_drier):
    """A road whose estimate sits on a step must not switch planners back and forth
    (``rise_hysteresis``): up only once clear of the step by it, down at once."""
    estimator = _estimator(rise_hysteresis=rise_hysteresis)
    _feed(estimator, 0.695, (-0.15,) * 4)  # 1.07 x 0.695 = 0.744: 0.70
    assert estimator.mu_hat == pytest.approx(0.70)
    # the mean share goes to 0.709: 1.07 x 0.709 = 0.759, a step up, but within 0.025 of it
    _feed(estimator, 0.71, (-0.15,) * 4, steps=400, start_ns=10**9)
    assert estimator.friction_share == pytest.approx(0.7093, abs=1e-4)
    assert estimator.mu_hat == pytest.approx(after_the_wetter)
    # mean 0.753: 0.806, clear of 0.75 by more than 0.025, not of 0.80
    _feed(estimator, 0.80, (-0.15,) * 4, steps=400, start_ns=2 * 10**9)
    assert estimator.mu_hat == pytest.approx(after_the_drier)
    # and down at once: mean 0.695 (0.744)
    _feed(estimator, 0.6, (-0.15,) * 4, steps=500, start_ns=3 * 10**9)
    assert estimator.friction_share < 0.7 and estimator.mu_hat == pytest.approx(0.70)


@pytest.mark.parametrize("overrides, named", [
    ({"slip_saturated": 0.6}, "slip_saturated"), ({"lower_below": 1.5}, "lower_below"),
    ({"step": 0.0}, "step"), ({"hold_s": -1.0}, "hold_s"), ({"min_samples": 0}, "min_samples"),
    ({"rise_hysteresis": 0.05}, "rise_hysteresis")])
def test_bad_parameters_are_named(overrides, named):
    with pytest.raises(ValueError, match=named):
        FrictionEstimateParams(**overrides)


def test_the_estimate_without_the_wheel_slip_limit_is_refused():
    settings = replace(ControllerSettings(), friction_estimate=FrictionEstimateParams())
    with pytest.raises(ValueError, match="expected the wheel-slip limit"):
        Controller(settings)


def _settings(kind="paper", estimate=True):
    return controller_settings(kind, None, replace(
        ControllerSettings(), wheel_slip=WheelSlipParams(),
        friction_estimate=FrictionEstimateParams() if estimate else None))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["straight", "left"])
def test_the_papers_dry_runs_are_unchanged_with_the_estimate(name):
    """With the wheel-slip limit on in both: the estimate reads the dry road's friction within
    1 % and never comes into use, so the run is the same to the bit."""
    scenario = BUILTIN_SCENARIOS[name]
    without = run_closed_loop(scenario, _settings(estimate=False), keep_trace=False).summary
    with_estimate = run_closed_loop(scenario, _settings(), keep_trace=False).summary
    report = with_estimate["friction_estimate"]
    assert report["friction_share"] == pytest.approx(1.0, abs=0.01)
    assert not report["in_use"] and report["changes"] == []
    assert report["mu_hat_final"] == 1.07
    assert "friction_estimate" not in without
    for key in ("v_at_obstacle_kmh", "min_obstacle_clearance_m", "max_abs_e_m",
                "final_speed_kmh", "max_past_edge_m", "sim_time_s", "safety"):
        assert with_estimate[key] == without[key], key
    assert with_estimate["plans"]["count"] == without["plans"]["count"]


@pytest.mark.slow
@pytest.mark.parametrize("friction", [0.5, 0.7])
def test_on_a_wet_road_the_ecu_finds_the_friction_within_the_first_metres(wet_left_curve,
                                                                          friction):
    scenario = replace(wet_left_curve(90.0), friction=friction)
    controller = Controller(_settings())
    summary = run_closed_loop(scenario, controller=controller, keep_trace=False).summary
    report = summary["friction_estimate"]
    assert report["in_use"]
    assert report["friction_share"] == pytest.approx(friction, abs=0.02)
    first = report["changes"][0]
    assert first["s_m"] < 3.0  # within the 2 m of braking from detection and the next metre
    assert report["mu_hat_final"] <= 1.07 * friction + 1e-9
    assert report["mu_hat_final"] >= 1.07 * friction - 0.05 - 0.02
    # the planner and the follower now work with it
    assert controller.settings.planner.mu_hat == report["mu_hat_final"]
    assert controller.planner.params.mu_hat == report["mu_hat_final"]
    scale = report["mu_hat_final"] / 1.07
    assert controller.settings.follower.muy == pytest.approx(
        tuple(m * scale for m in FollowerParams().muy))
    # the wheel-slip limit holds the braked wheels at the road's peak: mux stays
    assert controller.settings.follower.mux == FollowerParams().mux


class _NoisyWheelSpeeds(Controller):
    """A controller whose wheel speeds carry Gaussian noise of ``sigma_radps`` on every sample
    (the estimate's assumption is noise-free wheel speeds: docs/controller.md)."""

    def __init__(self, settings, sigma_radps, seed):
        super().__init__(settings)
        self._rng, self._sigma = np.random.default_rng(seed), sigma_radps

    def step(self, time_ns, s, e, meas, dt_s):
        noisy = tuple(w + self._rng.normal(0.0, self._sigma) for w in meas.omega)
        return super().step(time_ns, s, e, replace(meas, omega=noisy), dt_s)


@pytest.mark.slow
@pytest.mark.parametrize("rise_hysteresis, most_changes", [(0.025, 2), (0.0, None)])
def test_noisy_wheel_speeds_on_a_step_do_not_switch_planners_back_and_forth(
        wet_left_curve, rise_hysteresis, most_changes):
    """At 0.7 of the dry road's friction the estimate sits on a step (1.07 x 0.7 = 0.749):
    with the wheel speeds 0.1 rad/s noisy it switched between 0.70 and 0.75 hundreds of times
    in a run before ``rise_hysteresis``."""
    estimate = FrictionEstimateParams(rise_hysteresis=rise_hysteresis)
    settings = replace(_settings(), friction_estimate=estimate)
    controller = _NoisyWheelSpeeds(settings, sigma_radps=0.1, seed=1)
    summary = run_closed_loop(replace(wet_left_curve(90.0), friction=0.7),
                              controller=controller, keep_trace=False).summary
    report = summary["friction_estimate"]
    assert report["friction_share"] == pytest.approx(0.7, abs=0.01)
    assert {change["mu_hat"] for change in report["changes"]} <= {0.70, 0.75}
    if most_changes is None:
        assert len(report["changes"]) > 10  # without it
    else:
        assert 1 <= len(report["changes"]) <= most_changes
        assert report["mu_hat_final"] == pytest.approx(0.70)


@pytest.mark.slow
def test_robust_plans_again_where_braking_alone_stops_short_only_on_the_dry_road():
    """``robust`` chooses braking alone at detection from the dry road's stopping distance
    (70 km/h, the moose 20 m ahead: 17.5 m). On tyres at 0.7 of that friction braking alone
    hits the moose; once the estimate says so, ``robust`` plans again and swerves past."""
    from plant.scenario import scenario_from_dict
    scenario = scenario_from_dict({
        "name": "wet-straight", "initial_speed_kmh": 70.0, "road_half_width_m": 2.5,
        "end_s_m": 60.0, "friction": 0.7,
        "obstacle": {"from_s_m": 20.0, "to_s_m": 22.0, "edge_m": 1.0}})
    without = run_closed_loop(scenario, _settings("robust", estimate=False),
                              keep_trace=False).summary
    assert without["collision"] and without["plans"]["count"] == 0  # braking alone
    summary = run_closed_loop(scenario, _settings("robust"), keep_trace=False).summary
    assert summary["friction_estimate"]["in_use"]
    assert summary["plans"]["count"] > 0
    assert not summary["collision"] and not summary["off_road"]
    assert summary["min_obstacle_clearance_m"] > 0.2


def test_a_real_time_ecu_has_every_planner_the_estimate_can_ask_for_before_its_run():
    """In real time a planner built during the run would hold the loop (or the planner process)
    for about a second: every value ``values_below`` gives is the only one the estimate takes."""
    params = FrictionEstimateParams()
    values = params.values_below(1.07)
    assert values[0] == 1.05 and values[-1] == params.min_mu_hat and len(values) == 18
    for friction in (0.89, 0.8, 0.61, 0.5, 0.37, 0.25, 0.1):
        estimator = _estimator()
        _feed(estimator, friction, (-0.15,) * 4)
        assert estimator.in_use and estimator.mu_hat in values, friction


ASSUMPTION_EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / \
    "friction_estimate_assumption.py"


@pytest.mark.slow
def test_the_assumption_example_runs_with_a_wrong_tyre_shape_and_names_bad_input():
    """examples/friction_estimate_assumption.py (docs/controller.md): with the ECU's tyre
    stiffness 20 % low the dry road reads a little above its friction, so the estimate stays
    out of use; a case it does not know is named."""
    done = subprocess.run([sys.executable, str(ASSUMPTION_EXAMPLE), "--shapes", "bx x0.8",
                           "--noise", "--cases", "dry straight"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    header, line = done.stdout.strip().splitlines()
    assert header.split()[:3] == ["case", "share", "mu_hat"]
    fields = line.split()
    assert fields[:5] == ["shape", "bx", "x0.8", "dry", "straight"]
    assert 1.0 < float(fields[5]) < 1.06 and fields[6] == "1.07" and fields[7] == "0"
    bad = subprocess.run([sys.executable, str(ASSUMPTION_EXAMPLE), "--cases", "wet 9"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "--cases: 'wet 9': expected one of" in bad.stderr
