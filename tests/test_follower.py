"""The acceleration follower, equation by equation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.follower import (FollowerParams, FollowerState, Measurement, brake_force,
                          follower_step, friction_limit_tyre, inverse_tyre, path_feedback,
                          select_steer_rate)

P = FollowerParams()


def straight_measurement(**changes) -> Measurement:
    base = dict(dpsi=0.0, vx=25.0, vy=0.0, r=0.0, delta=0.0, vx_dot=-9.0, vy_dot=0.0,
                alpha=(0.0, 0.0, 0.0, 0.0), fz=(7000.0, 7000.0, 3300.0, 3300.0))
    base.update(changes)
    return Measurement(**base)


@pytest.mark.parametrize("b,c,mu", [(P.b_star_front, P.c_star_front, 0.93476),
                                    (P.b_star_rear, P.c_star_rear, 0.96146)])
def test_inverse_tyre_33_inverts_32(b, c, mu):
    fz = 5000.0
    for alpha in np.linspace(-0.25, 0.25, 41):
        fy = friction_limit_tyre(alpha, fz, mu, b, c)
        assert inverse_tyre(fy, fz, mu, b, c) == pytest.approx(alpha, abs=1e-12)
    # beyond the friction limit the inverse saturates at the peak slip angle instead of failing
    peak = inverse_tyre(fz * mu, fz, mu, b, c)
    assert inverse_tyre(2 * fz * mu, fz, mu, b, c) == pytest.approx(peak)


def test_pure_braking_gives_theta_180_and_brakes_only():
    state = FollowerState()
    out = follower_step(P, state, straight_measurement(), av=-10.5, a_perp=0.0, sigma=0.0,
                        dt_s=1e-3)
    assert math.degrees(out.theta_s) == pytest.approx(180.0)
    assert out.steer_rate_radps == pytest.approx(0.0, abs=1e-9)
    torques = out.brake_torque_nm
    assert all(t < 0 for t in torques)
    # (38): gamma_T Re mux Fz, front well above rear because of the loads
    assert torques[0] == pytest.approx(-P.gamma_t * P.wheel_radius_m * P.mux[0] * 7000.0)
    assert torques[0] < 2 * torques[2]


def test_selection_37_picks_the_rate_that_reduces_the_slip_angles():
    # positive front slip angles: the smaller (more negative) rate reduces them
    assert select_steer_rate(0.2, -0.1, 0.05, 0.04) == -0.1
    assert select_steer_rate(-0.3, 0.1, 0.05, 0.04) == -0.3
    # negative slip angles: the larger rate
    assert select_steer_rate(0.2, -0.1, -0.05, -0.04) == 0.2


def test_brake_force_38_clamps_between_a_locked_wheel_and_zero():
    fz, mux = 6000.0, 1.1959
    alpha = 0.1
    assert brake_force(-1e6, fz, mux, alpha) == pytest.approx(-mux * fz * math.cos(alpha))
    assert brake_force(+500.0, fz, mux, alpha) == 0.0
    assert brake_force(-1000.0, fz, mux, alpha) == -1000.0


def test_lambda_saturates_at_lambda_max():
    state = FollowerState()
    # a desired yaw moment that light wheel loads can never deliver: lambda grows to +lambda_max
    light = (400.0, 400.0, 400.0, 400.0)
    meas = straight_measurement(vy=-1.5, r=0.0, fz=light)
    for _ in range(400):
        out = follower_step(P, state, meas, av=-5.0, a_perp=8.0, sigma=0.0, dt_s=1e-3)
    assert out.mz_des > 0
    assert state.lambda_ == pytest.approx(P.lambda_max)
    state = FollowerState()
    meas = straight_measurement(vy=1.5, r=0.0, fz=light)
    for _ in range(400):
        out = follower_step(P, state, meas, av=-5.0, a_perp=-8.0, sigma=0.0, dt_s=1e-3)
    assert state.lambda_ == pytest.approx(-P.lambda_max)


def test_yaw_moment_law_34_is_saturated_and_has_the_right_sign():
    state = FollowerState()
    # the rear slides out to the right (vy - lr r > 0 gives a rear slip angle more negative than
    # desired): the law asks for a moment that reduces r ... here with r > 0 and vy = 0
    meas = straight_measurement(r=0.6)
    out = follower_step(P, state, meas, av=-10.0, a_perp=0.0, sigma=0.0, dt_s=1e-3)
    assert out.mz_des < 0
    assert abs(out.mz_des) <= P.mz_limit_nm + 1e-9


def test_a_left_reference_steers_left():
    state = FollowerState()
    meas = straight_measurement()
    for _ in range(30):
        out = follower_step(P, state, meas, av=-6.0, a_perp=7.0, sigma=0.0, dt_s=1e-3)
    assert out.steer_rate_radps > 0
    assert out.alpha_des_front[0] > 0 and out.alpha_star_rear > 0


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_the_yaw_moment_limit_scales_the_papers_saturation(scale):
    # a yaw rate the law wants to stop at once: |Mz_des| of (34a) is far above m g w / 2
    params = FollowerParams(yaw_moment_limit_scale=scale, compiled=False)
    assert params.mz_limit_nm == pytest.approx(scale * P.mass_kg * P.gravity_mps2
                                               * P.half_track_m / 2)
    out = follower_step(params, FollowerState(), straight_measurement(r=3.0), av=-10.0,
                        a_perp=0.0, sigma=0.0, dt_s=1e-3)
    assert out.mz_des == -params.mz_limit_nm
    # the compiled function saturates at the same value, to the bit
    compiled = follower_step(FollowerParams(yaw_moment_limit_scale=scale, compiled=True),
                             FollowerState(), straight_measurement(r=3.0), av=-10.0,
                             a_perp=0.0, sigma=0.0, dt_s=1e-3)
    assert compiled.mz_des == out.mz_des


def test_the_path_feedback_corrects_toward_the_plan_within_the_plans_bound():
    # ControllerSettings.path_feedback_radps (robust): a_perp + w^2 de + 2 w v dsigma
    limit = 1.07 * 9.81 / 1.6
    assert path_feedback(-3.25, 0.0, 0.0, 20.0, 6.0, limit) == -3.25  # on the plan: as it is
    # the car 5 cm right of the plan's path: more lateral acceleration to the left
    assert path_feedback(-3.0, 0.05, 0.0, 20.0, 6.0, limit) == pytest.approx(-3.0 + 36 * 0.05)
    # heading 0.01 rad right of the plan's: 2 w v dsigma, the lateral velocity's error
    assert path_feedback(1.0, 0.0, 0.01, 20.0, 6.0, limit) == pytest.approx(1.0 + 2.4)
    assert path_feedback(1.0, 0.0, 0.01, 10.0, 6.0, limit) == pytest.approx(1.0 + 1.2)
    assert path_feedback(1.0, -0.05, 0.0, 20.0, 6.0, limit) < 1.0  # left of it: less
    # never further from braking than a plan may ask, (12f) at mu_hat
    assert path_feedback(5.0, 1.0, 0.1, 30.0, 6.0, limit) == limit
    assert path_feedback(-5.0, -1.0, -0.1, 30.0, 6.0, limit) == -limit
