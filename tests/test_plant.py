"""The physics of the double-track plant: tests that fail when the model is wrong."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.model import IDX, OUT, PlantModel, initial_state
from plant.params import VehicleParams
from plant.world import World
from plant.scenario import BUILTIN_SCENARIOS

P = VehicleParams()
MG = P.mass_kg * P.gravity_mps2
DT = 1e-3


@pytest.fixture(scope="module")
def model() -> PlantModel:
    return PlantModel()


def run(model, x, ticks, control, kappa=0.0):
    """Integrate ``ticks`` ticks; ``control(x, y) -> u`` chooses the input each tick."""
    y = model.outputs(x, np.zeros(5), kappa)
    xs, ys = [x], [y]
    for _ in range(ticks):
        u = control(x, y)
        x, y = model.tick(x, u, kappa, DT)
        xs.append(x)
        ys.append(y)
    return np.array(xs), np.array(ys)


def test_braking_near_friction_limit_decelerates_at_mu_g_and_moves_load_forward(model):
    # brake each wheel with 90 % of its peak longitudinal force, from its current load
    share = 0.9
    mux = np.array([t.mux for t in P.tyres])

    def control(x, y):
        return np.concatenate([[0.0], -share * mux * y[0:4] * P.wheel_radius_m])

    xs, ys = run(model, initial_state(25.0), 600, control)
    vx_dot = ys[200:, OUT["vx_dot"]]
    speed = xs[200:, IDX["vx"]]
    drag = P.drag_coefficient_kg_per_m * speed**2 / P.mass_kg
    # the brakes decelerate the car and the spinning wheels: (m + 4 I_w / Re^2) a = sum T / Re,
    # plus drag; the commanded force is 0.9 mu_x Fz per wheel
    mu_eff = share * (ys[200:, 0:4] @ mux) / MG
    equivalent_mass = P.mass_kg + 4 * P.wheel_inertia_kgm2 / P.wheel_radius_m**2
    np.testing.assert_allclose(-vx_dot, mu_eff * MG / equivalent_mass + drag, rtol=0.01)
    assert np.all(-vx_dot > 0.85 * 1.19 * P.gravity_mps2)  # about mu g: near the limit
    # load transfer to the front: m a h / wheelbase, from the static front load
    static_front = MG * P.lr_m / P.wheelbase_m
    front = ys[200:, 0] + ys[200:, 1]
    chassis_fx = ys[200:, OUT["Fx"]]
    np.testing.assert_allclose(front - static_front, -chassis_fx * P.cog_height_m / P.wheelbase_m,
                               rtol=1e-9, atol=1e-6)
    expected_shift = P.mass_kg * (-vx_dot) * P.cog_height_m / P.wheelbase_m
    np.testing.assert_allclose(front - static_front, expected_shift, rtol=0.02)
    assert np.all(front - static_front > 3500.0)  # 2100 kg * 10 m/s^2 * 0.5 m / 2.8 m


def test_loads_always_sum_to_mg_and_balance_moments(model):
    rng = np.random.default_rng(7)
    for _ in range(50):
        x = initial_state(rng.uniform(3, 30))
        x[IDX["vy"]] = rng.uniform(-2, 2)
        x[IDX["r"]] = rng.uniform(-0.8, 0.8)
        x[IDX["delta"]] = rng.uniform(-0.2, 0.2)
        x[7:11] *= rng.uniform(0.7, 1.05, 4)
        x[11:15] = rng.uniform(-0.15, 0.15, 4)
        y = model.outputs(x, np.zeros(5), 0.0)
        fz = y[0:4]
        assert fz.sum() == pytest.approx(MG, rel=1e-12)
        # (56)-(58) hold with the forces that the loads produce (the loop is closed exactly)
        h = P.cog_height_m
        assert np.dot(P.lx_m, fz) + h * y[OUT["Fx"]] == pytest.approx(0.0, abs=1e-6)
        assert P.ly_m[0] * fz[0] + P.ly_m[1] * fz[1] + h * y[OUT["Fy"]] / 2 == pytest.approx(0, abs=1e-6)
        assert P.ly_m[2] * fz[2] + P.ly_m[3] * fz[3] + h * y[OUT["Fy"]] / 2 == pytest.approx(0, abs=1e-6)


def test_free_rolling_loses_speed_only_to_drag(model):
    xs, ys = run(model, initial_state(25.0), 1000, lambda x, y: np.zeros(5))
    v0, v1 = xs[0, IDX["vx"]], xs[-1, IDX["vx"]]
    # dv/dt = -KD v^2 / m  ->  1/v1 - 1/v0 = KD t / m
    expected_v1 = 1.0 / (1.0 / v0 + P.drag_coefficient_kg_per_m * 1.0 / P.mass_kg)
    assert v1 == pytest.approx(expected_v1, rel=2e-4)
    assert np.max(np.abs(xs[:, IDX["e"]])) < 1e-9
    assert np.max(np.abs(xs[:, IDX["vy"]])) < 1e-9


def test_mirrored_input_gives_mirrored_trajectory(model):
    def steering(sign):
        calls = [0]

        def control(x, y):
            k = calls[0]
            calls[0] += 1
            rate = sign * (0.3 if k < 200 else (-0.3 if k < 400 else 0.0))
            left = (-800.0, -400.0)   # uneven brakes: the mirror swaps left and right wheels
            right = (-900.0, -300.0)
            if sign < 0:
                left, right = right, left
            return np.array([rate, left[0], right[0], left[1], right[1]])
        return control

    xa, _ = run(model, initial_state(25.0), 800, steering(1))
    xb, _ = run(model, initial_state(25.0), 800, steering(-1))
    mirror = np.array([1, -1, -1, 1, -1, -1, -1, 1, 1, 1, 1, -1, -1, -1, -1], dtype=float)
    swap = [0, 1, 2, 3, 4, 5, 6, 8, 7, 10, 9, 12, 11, 14, 13]
    assert np.max(np.abs(xa[:, IDX["e"]])) > 0.3  # the manoeuvre does something
    np.testing.assert_allclose(xb, (xa * mirror)[:, swap], atol=1e-9)


def test_steady_steering_settles_to_constant_yaw_rate(model):
    # steer to 1.5 degrees in 0.1 s, then hold it; the speed changes only by drag
    target = math.radians(1.5)

    def control(x, y):
        return np.array([np.clip((target - x[IDX["delta"]]) / DT, -0.3, 0.3), 0, 0, 0, 0])

    xs, _ = run(model, initial_state(20.0), 4000, control)
    r = xs[:, IDX["r"]]
    late = r[3000:]
    assert late.mean() > 0.05  # positive steering turns left
    assert np.ptp(late) < 0.01 * late.mean()
    # steady state: r close to vx / (L + K v^2) with a small understeer term; at least kinematic order
    kinematic = xs[-1, IDX["vx"]] * target / P.wheelbase_m
    assert 0.5 * kinematic < late[-1] < 1.5 * kinematic


def test_no_nan_and_no_negative_wheel_speed_down_to_1_mps(model):
    # hard, uneven braking with steering: wheels lock and unlock
    def control(x, y):
        return np.array([0.2 * math.sin(x[IDX["s"]]), -3000.0, -1500.0, -2500.0, -600.0])

    x = initial_state(25.0)
    y = model.outputs(x, np.zeros(5), 0.0)
    for _ in range(8000):
        x, y = model.tick(x, control(x, y), 0.0, DT)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
        assert np.all(x[7:11] >= 0.0)
        if math.hypot(x[IDX["vx"]], x[IDX["vy"]]) < 1.0:
            break
    assert math.hypot(x[IDX["vx"]], x[IDX["vy"]]) < 1.0


def test_a_wheel_locked_by_the_brake_stays_at_zero(model):
    x = initial_state(20.0)
    locked_since = None
    for k in range(1500):
        x, y = model.tick(x, np.array([0.0, -5000.0, 0.0, 0.0, 0.0]), 0.0, DT)
        if locked_since is None and x[7] == 0.0:
            locked_since = k
        if locked_since is not None:
            assert x[7] == 0.0, f"wheel 1 spun up again at tick {k} under a locking brake"
    assert locked_since is not None and locked_since < 300
    assert x[8] > 0.0  # the unbraked wheel keeps rolling


def test_adaptive_substeps_match_a_fine_reference(model):
    fine = PlantModel(fixed_substeps=32)

    def control(x, y):
        return np.array([0.25 * math.sin(3 * x[IDX["s"]] / 10), -2000.0, -2200.0, -900.0, -800.0])

    xa, _ = run(model, initial_state(25.0), 2900, control)
    xb, _ = run(fine, initial_state(25.0), 2900, control)
    assert xa[-1, IDX["vx"]] < 5.0  # the run went down to low speed
    np.testing.assert_allclose(xa[:, :7], xb[:, :7], atol=2e-4)


def test_world_ends_at_end_s_and_judges(model):
    world = World(BUILTIN_SCENARIOS["straight"], model)
    while not world.finished() and world.tick < 5000:
        world.apply(0.0, (0, 0, 0, 0))
        world.advance()
    result = world.judge.result()
    assert world.end_reason.startswith("end_s")
    # driving straight through the moose: a collision, with the clearance e - emin = 0 - 1.3
    assert result["collision"] is True
    assert result["min_obstacle_clearance_m"] == pytest.approx(-1.3, abs=1e-6)
    assert result["v_at_obstacle_kmh"] == pytest.approx(90.0, abs=0.5)


def test_judge_reports_null_speed_at_an_obstacle_never_reached():
    from plant.judge import Judge
    judge = Judge(BUILTIN_SCENARIOS["straight"])
    # braking to a stop at s = 15 m, short of the obstacle at 20 m
    for k in range(16):
        judge.observe(k * 0.1, float(k), 0.0, max(0.0, 15.0 - k), 0.0)
    result = judge.result()
    assert result["reached_obstacle"] is False
    assert result["v_at_obstacle_kmh"] is None
    # the same run going on through s = 20 m at 5 m/s: interpolated speed, reached
    for k in range(16, 22):
        judge.observe(k * 0.1, float(k), 0.0, 5.0, 0.0)
    result = judge.result()
    assert result["reached_obstacle"] is True
    assert result["v_at_obstacle_kmh"] == pytest.approx(18.0)


def test_the_wheels_stop_at_the_rack_end_and_turn_back_from_it():
    """A steering rate held at its maximum turns the wheels to the end stop and no further
    (the state frame's delta stays inside the DBC's [-1, 1] rad); the other way they turn."""
    from plant.world import MAX_STEER_ANGLE_RAD, MAX_STEER_RATE_RADPS
    world = World(BUILTIN_SCENARIOS["straight"])
    for _ in range(200):  # 0.2 s at 10 rad/s would be 2 rad
        world.apply(MAX_STEER_RATE_RADPS, (0.0, 0.0, 0.0, 0.0))
        world.advance()
    delta = world.sample().delta
    assert MAX_STEER_ANGLE_RAD <= delta <= MAX_STEER_ANGLE_RAD + 0.011
    world.apply(-MAX_STEER_RATE_RADPS, (0.0, 0.0, 0.0, 0.0))
    world.advance()
    assert world.sample().delta < delta - 0.009
