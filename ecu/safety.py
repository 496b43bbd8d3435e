"""The ECU's safety net around the paper's controller (beyond the paper; docs/controller.md,
the safety net): is the car still on its plan, and what it does without one.

Pure functions of the measured state, the plan and the road; time is an argument.

- ``plan_departure``: a plan is used only while the car is on it. The measured e, sigma (the
  angle of the velocity to the path, as in (8)), speed and the time since the plan became
  active are compared with the plan at the car's s; a car that stops advancing in s falls
  behind the plan's schedule (7) and so leaves it too.
- ``reference_blocked``: whether the reference in use still clears the road and the
  obstacle as known now (``ControllerSettings.friction_excess`` refuses a plan that needs more
  friction than mu_hat only while it does).
- ``fallback_reference``: without a valid plan the follower gets a reference that
  brakes at the friction limit while steering to hold the road: the direction of the
  acceleration is chosen like (20)-(21), with a lateral part from a law on sigma and e that
  the particle model (8) inverts, and a braking part that never falls below
  ``min_braking_share`` of the friction ellipse, so the car always ends in a stop
  (``recovery_braking_share`` while it moves further off the road).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .planner import Plan, PlannerParams


@dataclass(frozen=True)
class PlanMonitorParams:
    """When the car has left its plan. The tolerances are about twice the largest deviations
    of the paper's four runs (in process: |e - e_plan| 0.21 m, |sigma - sigma_plan| 0.09 rad
    above 5 m/s and 0.32 rad below, v - v_plan +3.2 m/s, elapsed - planned time 0.01 s)."""

    lateral_tolerance_m: float = 0.5
    """Largest |e - e_plan(s)|: the plan keeps emargin (10) = 0.5 m from the bounds, so a car
    further off its plan may be outside the drivable area."""
    heading_tolerance_rad: float = 0.6
    """Largest |sigma - sigma_plan(s)| (about 34 deg)."""
    speed_tolerance_mps: float = 6.0
    """Largest |v - sqrt(w_plan(s))|."""
    bound_tolerance_m: float = 0.05
    """Largest distance by which the car may be further outside the drivable area (12c) than
    its plan is at the same s (a plan of the paper's problem is inside it: any car outside)."""
    time_tolerance_s: float = 0.25
    """Largest lag of the car behind the plan's schedule: time since the plan became active
    minus the planned time (7) from its start to the car's s."""
    max_abs_sigma_rad: float = math.pi / 2 - 0.1
    """A car whose velocity is further than this from the path's direction is off any plan
    (the planner's own sigma bounds (12g): the particle model (8) is undefined at pi/2)."""


def velocity_angle(dpsi: float, vx: float, vy: float, min_speed_mps: float = 0.1) -> float:
    """sigma: the angle of the velocity vector to the road's path, dpsi plus the body slip."""
    return dpsi + math.atan2(vy, max(vx, min_speed_mps))


def plan_bounds_at(plan: Plan, s: float) -> tuple[float, float] | None:
    """The drivable area (12c) the plan was solved for, at ``s``: between two nodes the wider
    of theirs (the bounds hold at the nodes only)."""
    bounds = plan.bounds_lists()
    if bounds is None:
        return None
    emin, emax = bounds
    i, _ = plan._between(s)
    return min(emin[i], emin[i + 1]), max(emax[i], emax[i + 1])


def violation_beyond_start(plan: Plan) -> float:
    """How far a plan's e leaves (12c) from node 2 on (nodes 0 and 1 follow from its start)."""
    if plan.emin is None or plan.emax is None:
        return 0.0
    outside = np.maximum(plan.emin - plan.e, plan.e - plan.emax)[2:]
    return float(max(np.max(outside, initial=0.0), 0.0))


def reference_blocked(plan: Plan, emin_now: np.ndarray, emax_now: np.ndarray, s: float,
                      e: float, tolerance_m: float, from_car: bool = False) -> bool:
    """Whether the reference in use, ``plan``, leaves the drivable area (12c) as known now
    (``emin_now``, ``emax_now`` at its nodes) ahead of the car at ``s`` while the car still
    moves on it: a plan made for an obstacle edge that has since moved, or the straight
    braking of detection (plan 0: along the path at the car's ``e``) that does not stop short
    of the obstacle. ``from_car`` (a solved plan): its path shifted by the car's lateral
    distance from it at ``s``, e - e_plan(s), where the car would pass if it kept that
    distance (``ControllerSettings.refusal_from_car``)."""
    path = np.full(len(plan.s_nodes), e) if plan.plan_id <= 0 else plan.e
    if from_car and plan.plan_id > 0:
        path = path + (e - plan.state_at(s)[0])
    outside = np.maximum(emin_now - path, path - emax_now) > tolerance_m
    return bool(np.any(outside & (plan.s_nodes >= s) & (plan.w > 0.0)))


def plan_departure(params: PlanMonitorParams, plan: Plan, s: float, e: float, sigma: float,
                   speed: float, elapsed_s: float) -> str | None:
    """Why the car is no longer on ``plan`` at ``s`` (None: it is). ``elapsed_s``: time since
    the plan became active at its start.

    Runs every 1 ms step: the plan's e, sigma, w and time (7) at ``s`` are interpolated
    between the same two nodes as ``Plan.state_at`` and ``Plan.elapsed_s_at`` do, found once."""
    if abs(sigma) > params.max_abs_sigma_rad:
        return f"sigma {math.degrees(sigma):.0f} deg outside the planner's bounds"
    e_nodes, sigma_nodes, w_nodes, times = plan._node_values
    i, a = plan._between(s)
    e_plan = e_nodes[i] + a * (e_nodes[i + 1] - e_nodes[i])
    if abs(e - e_plan) > params.lateral_tolerance_m:
        return f"e {e:.2f} m, the plan's {e_plan:.2f} m"
    bounds = plan._bounds_values
    if bounds is not None:  # plan_bounds_at
        emin_nodes, emax_nodes = bounds
        emin = min(emin_nodes[i], emin_nodes[i + 1])
        emax = max(emax_nodes[i], emax_nodes[i + 1])
        outside = max(emin - e, e - emax)
        if outside > max(emin - e_plan, e_plan - emax, 0.0) + params.bound_tolerance_m:
            return f"e {e:.2f} m outside the drivable area [{emin:.2f}, {emax:.2f}] m"
    sigma_plan = sigma_nodes[i] + a * (sigma_nodes[i + 1] - sigma_nodes[i])
    if abs(sigma - sigma_plan) > params.heading_tolerance_rad:
        return (f"sigma {math.degrees(sigma):.0f} deg, the plan's "
                f"{math.degrees(sigma_plan):.0f} deg")
    w_plan = w_nodes[i] + a * (w_nodes[i + 1] - w_nodes[i])
    v_plan = math.sqrt(max(w_plan, 0.0))
    if abs(speed - v_plan) > params.speed_tolerance_mps:
        return f"speed {speed:.1f} m/s, the plan's {v_plan:.1f} m/s"
    s_on_plan = min(max(s, plan.start_s_m), plan.end_s_m)
    if s_on_plan != s:
        i, a = plan._between(s_on_plan)
    lag = elapsed_s - (times[i] + a * (times[i + 1] - times[i]))
    if lag > params.time_tolerance_s:
        return f"{lag:.2f} s behind the plan's schedule"
    return None


@dataclass(frozen=True)
class FallbackParams:
    """The fallback's road-holding law (the reference it gives the follower)."""

    edge_margin_m: float = 0.5
    """The lateral target keeps this far inside the drivable area (emargin of (10))."""
    lateral_gain_per_m: float = 0.3
    """Desired sigma per metre of lateral error: sigma* = -atan(gain (e - e_target))."""
    max_target_sigma_rad: float = 0.35
    """|sigma*| at most this (20 deg): back onto the road, never across it."""
    heading_rate_per_s: float = 2.0
    """sigma approaches sigma* at this rate: d(sigma)/dt = rate (sigma* - sigma)."""
    min_braking_share: float = 0.6
    """av <= -share mu_hat g: the lateral part never takes more than sqrt(1 - share^2) of the
    friction ellipse (4), so the car always brakes and ends in a stop."""
    recovery_braking_share: float | None = 0.15
    """The braking floor instead of ``min_braking_share`` while the car is off the road and
    moving further off it (outside an edge, its velocity pointing out; the obstacle does not
    count: there braking and swerving stay as they are). The lateral part may then take
    sqrt(1 - 0.15^2) = 0.99 of the ellipse instead of 0.8: a car sliding off the road at speed
    turns back sooner (docs/controller.md, the safety net: the goals grid's runaways). None:
    ``min_braking_share`` always."""
    lookahead_s: float = 1.0
    """The drivable area is taken over the distance the car covers in this time (at least
    the next metre): the lateral target is inside it everywhere there."""


def fallback_target(params: FallbackParams, e: float, emin: float, emax: float) -> float:
    """The lateral position to hold: e itself when inside [emin, emax] by the margin, else the
    nearest position that is (the middle when the area is narrower than twice the margin)."""
    low, high = emin + params.edge_margin_m, emax - params.edge_margin_m
    if low > high:
        return 0.5 * (emin + emax)
    return min(max(e, low), high)


def fallback_reference(params: FallbackParams, planner: PlannerParams, e: float, sigma: float,
                       speed: float, kappa: float, emin: float, emax: float,
                       moving_off_road: bool = False) -> tuple[float, float, float]:
    """(av, a_perp, sigma_ref) for the follower: brake at the friction limit while steering
    toward the lateral target in [emin, emax] (the drivable area ahead); ``moving_off_road``:
    the car is outside an edge of the road and moving further out (``recovery_braking_share``).

    With sigma_ref the car's own sigma, theta_s (21) is the direction of the acceleration
    relative to the path; a_perp follows from (8) in time, d(sigma)/dt = a_perp / v -
    kappa s_dot with s_dot = v cos(sigma) / (1 - kappa e):
    a_perp = v (rate (sigma* - sigma)) + kappa v^2 cos(sigma) / (1 - kappa e)."""
    mu_g = planner.mu_hat * planner.gravity_mps2
    target = fallback_target(params, e, emin, emax)
    sigma_star = -math.atan(params.lateral_gain_per_m * (e - target))
    sigma_star = max(-params.max_target_sigma_rad, min(params.max_target_sigma_rad, sigma_star))
    error = math.atan2(math.sin(sigma_star - sigma), math.cos(sigma_star - sigma))
    f = max(1.0 - kappa * e, 0.1)
    a_perp = speed * params.heading_rate_per_s * error \
        + kappa * speed**2 * math.cos(sigma) / f
    share = params.min_braking_share
    if moving_off_road and params.recovery_braking_share is not None:
        share = params.recovery_braking_share  # turn back onto the road with more of it
    lateral_limit = mu_g * math.sqrt(max(1.0 - share**2, 0.0))
    k_a_perp = max(-lateral_limit, min(lateral_limit, planner.k * a_perp))
    av = -math.sqrt(max(mu_g**2 - k_a_perp**2, 0.0))
    return av, k_a_perp / planner.k, sigma
