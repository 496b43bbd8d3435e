"""The controllers the ECU can run, and the ECU's friction estimate.

- ``paper``: the planner (12) and follower of docs/controller.md, Tables 3 and 4 as
  printed. The default.
- ``aeb``: the baseline every new car has: straight-line braking at the friction limit from
  detection, never steering (``ControllerSettings.kind``).
- ``robust``: the paper's, but braking alone where it stops the car short of the obstacle, the
  first plan from detection instead of after 2 m of straight braking (in lockstep and in
  process), a wider margin (10a) from the road's far edge (``ROBUST_ROAD_MARGIN_M``), a
  higher saturation of the follower's yaw moment (34a) (``ROBUST_YAW_MOMENT_LIMIT_SCALE``),
  the steering wheel held from the hand-over to straight-line braking on
  (``ControllerSettings.handover_hold_steering``), a plan every 1 m instead of every 2 m
  (``ROBUST_REPLAN_DISTANCE_M``), a smaller step S of the yaw-moment multiplier (24)
  (``ROBUST_LAMBDA_STEP``), the plans' heading to the road bounded
  (``ROBUST_HEADING_LIMIT_RAD``), a larger friction-ellipse ratio k in the planner and the
  follower (``ROBUST_ELLIPSE_RATIO``), a feedback of the car's distance from its plan's
  path (``ROBUST_PATH_FEEDBACK_RADPS``) and the friction refusal judged from where the car is
  (``ControllerSettings.refusal_from_car``) (docs/controller.md, the controller variants).

The friction estimate ``mu_hat`` is the planner's nominal friction (Table 3: 1.07, 90 % of the
lumped longitudinal friction of Table 2's tyres). An ECU that estimates a wetter road
(``mu_hat`` below 1.07) plans with it and scales the tyre friction its follower assumes
(mux_i, muy_i of steps 3, 5, 8 and 10) by the same factor ``mu_hat / 1.07``, so that brake
torques (38) aim at the friction it believes in instead of locking the wheels. At 1.07 nothing
changes: the paper's controller exactly.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI reads CONTROLLER_KINDS without loading casadi
    from .controller import ControllerSettings

CONTROLLER_KINDS = ("paper", "aeb", "robust")
"""Every value of ``--controller`` and of the sweep's ``[run] controller``."""
FRICTION_EXCESS_MAX = 10.0
"""The largest ``ControllerSettings.friction_excess`` a command line or sweep accepts (a
fraction of mu_hat; above 0)."""

ROBUST_ROAD_MARGIN_M = 0.8
"""``robust``'s margin (10a) from the road's left edge (``PlannerParams.road_margin_m``; the
paper's e_margin_m is 0.5): the car overshoots its plan's swerve toward that edge, lagging the
plan's reversal of the lateral acceleration. Chosen on the goals grid among 0.8 and 1.1 m
(docs/controller.md, the controller variants)."""
ROBUST_YAW_MOMENT_LIMIT_SCALE = 1.5
"""``robust``'s saturation of the desired yaw moment (34a), in units of the paper's m g w / 2
(``FollowerParams.yaw_moment_limit_scale``): a reversal of the lateral acceleration waits for
the car to turn, with Mz_des at that limit. Chosen on the goals grid among 1.5 and 2."""


ROBUST_REPLAN_DISTANCE_M = 1.0
"""``robust``'s distance between plan starts (``PlannerParams.replan_distance_m``; the paper
replans every 2 m, Section 7): each plan starts from the measured state, so the car's lag
behind the last plan is taken in twice as often. Chosen on the goals grid together with
``ROBUST_LAMBDA_STEP``: either alone trades cells both ways."""
ROBUST_LAMBDA_STEP = 0.005
"""``robust``'s step S of the yaw-moment multiplier (24) (``FollowerParams.step_s``; Table 4:
0.05). With it the car reverses its lateral acceleration faster (the time to 90 % of a reversal
110 ms shorter, the README's lag analysis). Chosen on the goals grid among 0.005 and 0.02."""
ROBUST_HEADING_LIMIT_RAD = 0.3
"""``robust``'s bound on the plan's velocity angle to the road, |sigma| (``PlannerParams.
heading_limit_rad``; the paper's (12g) allows pi / 2 - 0.1): braking first and swerving late at
low speed, the plans turned the car to 0.5 rad, which it could not take back before the far
edge. Chosen on the goals grid among 0.2 and 0.3 (docs/controller.md, the controller
variants)."""


ROBUST_ELLIPSE_RATIO = 1.6
"""``robust``'s ratio k of the friction ellipse (4), (12d)-(12f) in the planner
(``PlannerParams.k``) and (20) in the follower (``FollowerParams.k_ellipse``); Table 3: 1.25.
The plans' lateral acceleration is then at most mu_hat g / k = 6.6 m/s^2 instead of 8.4, where
the tyres give about 9: the car needs its yaw rate before its lateral acceleration follows a
reversal, and with that reserve it catches up with the plan instead of overshooting it.
Chosen on the goals grid among 1.4, 1.6 and 1.8 (docs/controller.md, the controller
variants)."""


ROBUST_PATH_FEEDBACK_RADPS = 6.0
"""``robust``'s feedback of the car's distance from its plan's path
(``ControllerSettings.path_feedback_radps``; the paper's follower has none): a critically damped
correction of the plan's a_perp with natural frequency 6 rad/s. Between two plans the car
drifts from the path where it lags a reversal, and near the moose a new plan cannot take the
drift back. Chosen on the goals grid among 4, 6 and 8 rad/s (3 and 10 screened; without the
bound it ran away: docs/controller.md, the controller variants)."""


class VariantError(ValueError):
    """An unknown controller kind or a friction estimate out of range."""


def wheel_options(wheel_slip_limit: bool, friction_estimate: bool) -> dict:
    """``ControllerSettings``' ``wheel_slip`` and ``friction_estimate`` for
    ``--wheel-slip-limit`` and ``--friction-estimate`` (the sweep's ``[run]`` keys of the same
    names): the estimate reads wheels held near their peak, so it brings the limit with it
    (docs/controller.md, the friction estimate from the wheels)."""
    from .friction_estimate import FrictionEstimateParams
    from .wheel_slip import WheelSlipParams
    return {"wheel_slip": WheelSlipParams() if wheel_slip_limit or friction_estimate else None,
            "friction_estimate": FrictionEstimateParams() if friction_estimate else None}


def controller_settings(kind: str = "paper", mu_hat: float | None = None,
                        base: ControllerSettings | None = None) -> ControllerSettings:
    """``base`` (default: ``ControllerSettings()``) with the controller ``kind`` and the
    friction estimate ``mu_hat`` (None: the paper's 1.07, ``base`` unchanged); ``robust``
    also gets ``ROBUST_ROAD_MARGIN_M``, ``ROBUST_YAW_MOMENT_LIMIT_SCALE``,
    ``ROBUST_REPLAN_DISTANCE_M``, ``ROBUST_LAMBDA_STEP``, ``ROBUST_HEADING_LIMIT_RAD``,
    ``ROBUST_ELLIPSE_RATIO`` and ``ROBUST_PATH_FEEDBACK_RADPS`` where ``base`` leaves the
    paper's values, and ``handover_hold_steering`` and ``refusal_from_car``."""
    from .controller import ControllerSettings
    from .follower import FollowerParams
    from .planner import PlannerParams
    base = base if base is not None else ControllerSettings()
    if kind not in CONTROLLER_KINDS:
        raise VariantError(f"controller {kind!r}: expected one of {', '.join(CONTROLLER_KINDS)}")
    settings = replace(base, kind=kind)
    if mu_hat is not None and mu_hat != base.planner.mu_hat:
        if not 0.05 <= mu_hat <= 2.5:
            raise VariantError(f"mu_hat {mu_hat!r}: expected a friction estimate in [0.05, 2.5]")
        scale = mu_hat / base.planner.mu_hat
        follower = replace(base.follower, mux=tuple(m * scale for m in base.follower.mux),
                           muy=tuple(m * scale for m in base.follower.muy))
        settings = replace(settings, planner=replace(base.planner, mu_hat=mu_hat),
                           follower=follower)
    if kind == "robust":  # where base keeps the paper's values
        planner, follower = settings.planner, settings.follower
        if planner.road_margin_m is None:
            planner = replace(planner, road_margin_m=ROBUST_ROAD_MARGIN_M)
        if follower.yaw_moment_limit_scale == 1.0:
            follower = replace(follower, yaw_moment_limit_scale=ROBUST_YAW_MOMENT_LIMIT_SCALE)
        if planner.replan_distance_m == PlannerParams().replan_distance_m:
            planner = replace(planner, replan_distance_m=ROBUST_REPLAN_DISTANCE_M)
        if follower.step_s == FollowerParams().step_s:
            follower = replace(follower, step_s=ROBUST_LAMBDA_STEP)
        if planner.heading_limit_rad is None:
            planner = replace(planner, heading_limit_rad=ROBUST_HEADING_LIMIT_RAD)
        if planner.k == PlannerParams().k:
            planner = replace(planner, k=ROBUST_ELLIPSE_RATIO)
        if follower.k_ellipse == FollowerParams().k_ellipse:
            follower = replace(follower, k_ellipse=ROBUST_ELLIPSE_RATIO)
        feedback = settings.path_feedback_radps
        settings = replace(settings, planner=planner, follower=follower,
                           handover_hold_steering=True, refusal_from_car=True,
                           path_feedback_radps=(ROBUST_PATH_FEEDBACK_RADPS if feedback is None
                                                else feedback))
    return settings
