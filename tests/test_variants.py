"""The controller variants' settings (ecu/variants.py, docs/controller.md)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from ecu.controller import ControllerSettings
from ecu.follower import FollowerParams
from ecu.planner import PlannerParams
from ecu.variants import (ROBUST_ELLIPSE_RATIO, ROBUST_HEADING_LIMIT_RAD, ROBUST_LAMBDA_STEP,
                          ROBUST_PATH_FEEDBACK_RADPS, ROBUST_REPLAN_DISTANCE_M,
                          ROBUST_ROAD_MARGIN_M, ROBUST_YAW_MOMENT_LIMIT_SCALE, VariantError,
                          controller_settings)


def test_the_paper_and_aeb_keep_the_papers_planner_and_follower():
    for kind in ("paper", "aeb"):
        settings = controller_settings(kind)
        assert settings.kind == kind
        assert settings.planner == PlannerParams() and settings.follower == FollowerParams()
        assert not settings.handover_hold_steering  # the paper's follower steers to the end
        assert settings.path_feedback_radps is None  # it follows the plan's accelerations
        assert not settings.refusal_from_car  # the refusal judges the plan as planned


def test_robust_gets_its_margin_yaw_limit_replanning_ellipse_and_steering_hold_with_any_friction():
    robust = controller_settings("robust")
    assert robust.planner.road_margin_m == ROBUST_ROAD_MARGIN_M == 0.8
    assert robust.follower.yaw_moment_limit_scale == ROBUST_YAW_MOMENT_LIMIT_SCALE == 1.5
    assert robust.follower.mz_limit_nm == pytest.approx(1.5 * FollowerParams().mz_limit_nm)
    assert robust.planner.replan_distance_m == ROBUST_REPLAN_DISTANCE_M == 1.0
    assert robust.follower.step_s == ROBUST_LAMBDA_STEP == 0.005
    assert robust.planner.heading_limit_rad == ROBUST_HEADING_LIMIT_RAD == 0.3
    assert PlannerParams().replan_distance_m == 2.0 and FollowerParams().step_s == 0.05
    assert PlannerParams().heading_limit_rad is None
    # one ratio k in the planner's ellipse (12d)-(12f) and the follower's direction (20)
    assert robust.planner.k == robust.follower.k_ellipse == ROBUST_ELLIPSE_RATIO == 1.6
    assert PlannerParams().k == FollowerParams().k_ellipse == 1.25
    # the rest is the paper's
    paper_planner = replace(robust.planner, road_margin_m=None, replan_distance_m=2.0,
                            heading_limit_rad=None, k=1.25)
    paper_follower = replace(robust.follower, yaw_moment_limit_scale=1.0, step_s=0.05,
                             k_ellipse=1.25)
    assert paper_planner == PlannerParams() and paper_follower == FollowerParams()
    assert robust.handover_hold_steering and not ControllerSettings().handover_hold_steering
    assert robust.path_feedback_radps == ROBUST_PATH_FEEDBACK_RADPS == 6.0
    assert ControllerSettings().path_feedback_radps is None
    assert robust.refusal_from_car and not ControllerSettings().refusal_from_car
    wet = controller_settings("robust", 0.8)
    assert wet.planner.mu_hat == 0.8 and wet.planner.road_margin_m == ROBUST_ROAD_MARGIN_M
    assert wet.follower.yaw_moment_limit_scale == ROBUST_YAW_MOMENT_LIMIT_SCALE
    assert wet.planner.replan_distance_m == ROBUST_REPLAN_DISTANCE_M
    assert wet.follower.step_s == ROBUST_LAMBDA_STEP
    assert wet.planner.heading_limit_rad == ROBUST_HEADING_LIMIT_RAD
    assert wet.planner.k == wet.follower.k_ellipse == ROBUST_ELLIPSE_RATIO
    assert wet.path_feedback_radps == ROBUST_PATH_FEEDBACK_RADPS and wet.refusal_from_car
    assert wet.follower.mux[0] == pytest.approx(FollowerParams().mux[0] * 0.8 / 1.07)


def test_robust_leaves_values_a_base_has_set():
    base = replace(ControllerSettings(), path_feedback_radps=0.0,
                   planner=PlannerParams(road_margin_m=0.6, replan_distance_m=3.0,
                                         heading_limit_rad=0.5, k=1.4),
                   follower=FollowerParams(yaw_moment_limit_scale=2.0, step_s=0.02,
                                           k_ellipse=1.3))
    robust = controller_settings("robust", None, base)
    assert robust.planner.road_margin_m == 0.6 and robust.follower.yaw_moment_limit_scale == 2.0
    assert robust.planner.replan_distance_m == 3.0 and robust.follower.step_s == 0.02
    assert robust.planner.heading_limit_rad == 0.5
    assert robust.planner.k == 1.4 and robust.follower.k_ellipse == 1.3
    assert robust.path_feedback_radps == 0.0  # switched off


@pytest.mark.parametrize("kind,mu_hat,match", [("fast", None, "controller 'fast'"),
                                               ("robust", 3.0, "mu_hat 3.0")])
def test_bad_variants_are_named(kind, mu_hat, match):
    with pytest.raises(VariantError, match=match):
        controller_settings(kind, mu_hat)
