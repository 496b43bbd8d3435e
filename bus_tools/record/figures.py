"""The paper's figures for one run, as PNG (matplotlib, Agg canvas; no pyplot state).

``write_figures(outdir, columns, plans, records, scenario, first_plan)`` writes

- ``path.png``: the path in world XY (equal scale: the physical road edges, the moose at several
  times, shaded, the car's footprint at those times) above the same in road-aligned (s, e)
  coordinates with a stretched e axis (the drivable area of the centre of mass, as the planner
  sees it); the car trail, the first and the latest plan (the paper's Fig. 4, 8, 11);
- ``velocity.png``: v, theta_s, av, a_perp against s: the vehicle solid, the references the
  follower got in grey, every fourth plan dashed (Fig. 5, 9, 12);
- ``yaw.png``: body slip, yaw moment (desired and estimate), lambda against s (Fig. 6);
- ``angles.png``: steering angle, slip angles (with the desired ones), brake torques (Fig. 7);
- ``planner.png``: planner time per plan against the plan's start s with the budget (the time
  to drive 2 m) and missed plans marked; iterations below.

``columns`` is any subset of the trace's columns (``bus_tools.core.trace``); a panel whose
columns are missing is drawn as a note saying what it needs. Everything comes from the data
passed in (this run); nothing is read from disk.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from .recording import CAR_WIDTH_M, MOOSE_DEPTH_M, RoadGeometry, plan_nodes_until_stop

log = logging.getLogger(__name__)

DPI = 130
DEG = 180.0 / math.pi
K_ELLIPSE = 1.25
WHEEL_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")
WHEEL_NAMES = ("1 front left", "2 front right", "3 rear left", "4 rear right")
VEHICLE = "#1f4e9c"
REFERENCE = "#9a9a9a"
PLAN_FIRST = "#8e44ad"
PLAN_LATEST = "#e67e22"
PLAN_DASHED = "#c0392b"
PLAN_AT_OBSTACLE = "#16a085"
MOOSE = "#8b4513"
OBSTACLE_BAND = "#f3d9d0"


def _columns(columns: Mapping[str, Any]) -> dict[str, np.ndarray]:
    out = {}
    for name, values in (columns or {}).items():
        try:
            out[name] = np.asarray(values, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            continue
    return out


def _has(cols: Mapping[str, np.ndarray], *names: str) -> bool:
    return all(n in cols and len(cols[n]) > 0 for n in names)


def _note(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=10,
            color="#a04040", wrap=True,
            bbox=dict(boxstyle="round", facecolor="#fff4f4", edgecolor="#e0b0b0"))
    ax.set_yticks([])


def _panel(ax, needs: Sequence[str], cols, draw: Callable[[], None], what: str) -> bool:
    missing = [n for n in needs if not _has(cols, n)]
    if missing:
        _note(ax, f"{what}: no data in this run (needs {', '.join(missing)})")
        log.info("figure panel %r skipped: missing %s", what, missing)
        return False
    draw()
    return True


def _obstacle_band(ax, scenario) -> None:
    obstacle = getattr(scenario, "obstacle", None)
    if obstacle is not None:
        ax.axvspan(obstacle.from_s_m, obstacle.to_s_m, color=OBSTACLE_BAND, zorder=0, lw=0)


def _finish_s_axes(axes, scenario, s_max: float | None) -> None:
    for ax in axes:
        _obstacle_band(ax, scenario)
        ax.grid(True, alpha=0.3)
        if s_max is not None:
            ax.set_xlim(0.0, s_max)
    axes[-1].set_xlabel("distance along the road s (m)")


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    log.info("figure written: %s", path)
    return path


def _title(scenario, extra: str = "") -> str:
    name = getattr(scenario, "name", "run")
    return f"{name}{': ' + extra if extra else ''}"


def _s_max(cols, plans) -> float | None:
    if _has(cols, "s"):
        return float(np.nanmax(cols["s"])) + 2.0
    return None


def _until_stop(plan) -> int:
    """Nodes of ``plan`` to draw: up to its planned stop (w = v^2 at w_min, 1 m^2/s^2); past it
    the particle model creeps at 1 m/s and turns at will."""
    return plan_nodes_until_stop(plan)


def _every_fourth(plans: Sequence) -> list:
    return list(plans[::4])


def _plan_speed(plan) -> tuple[np.ndarray, np.ndarray]:
    n = _until_stop(plan)
    return (np.asarray(plan.s_nodes)[:n],
            np.sqrt(np.maximum(np.asarray(plan.w, float)[:n], 0.0)))


def _plan_path(plan) -> tuple[np.ndarray, np.ndarray]:
    n = _until_stop(plan)
    return np.asarray(plan.s_nodes, float)[:n], np.asarray(plan.e, float)[:n]


def _plan_steps(plan, values) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-constant inputs over the intervals, as a step line (x: nodes, y: repeated)."""
    n = _until_stop(plan)
    full = n == len(plan.s_nodes)
    # the inputs of the intervals before the planned stop (the last one, which lands on w_min,
    # has whatever input makes w hit its bound: not part of the plan's braking)
    v = np.asarray(values, float)[:max(n - 1 if full else n - 2, 1)]
    s = np.asarray(plan.s_nodes, float)[:len(v) + 1]
    return s, np.append(v, v[-1])


def _plan_theta_s(plan) -> np.ndarray:
    sigma = np.asarray(plan.sigma, float)[:-1]
    theta = np.arctan2(K_ELLIPSE ** 2 * np.asarray(plan.a_perp, float),
                       np.asarray(plan.av, float)) + sigma
    return np.mod(theta * DEG, 360.0)


def _speed_at(cols, s_at: float) -> float | None:
    if not _has(cols, "s", "vx", "vy"):
        return None
    s = cols["s"]
    if s.max() < s_at:
        return None
    return float(np.interp(s_at, s, np.hypot(cols["vx"], cols["vy"]) * 3.6))


# ---------------------------------------------------------------------------------------------
# (a) the path


def _moose_times(cols, scenario) -> list[tuple[float, str]]:
    """(time, why) at which the moose is drawn: detection, the car at 10 m, the car at the
    obstacle's start and end, the end of the run (those the columns reach)."""
    obstacle = scenario.obstacle
    if obstacle is None:
        return []
    if not _has(cols, "time_s"):
        return [(0.0, "detection")]
    t = cols["time_s"]
    out = [(0.0, "detection")]
    if _has(cols, "s"):
        s = cols["s"]
        for s_at, why in ((obstacle.from_s_m / 2, f"car at {obstacle.from_s_m / 2:.0f} m"),
                          (obstacle.from_s_m, "car at the obstacle"),
                          (obstacle.to_s_m, "car past it")):
            hit = np.nonzero(s >= s_at)[0]
            if len(hit) and t[hit[0]] > out[-1][0]:
                out.append((float(t[hit[0]]), why))
    if t[-1] > out[-1][0]:
        out.append((float(t[-1]), "end of the run"))
    return out


def _car_index_at(cols, t: float) -> int | None:
    if not _has(cols, "time_s"):
        return None
    return int(np.clip(np.searchsorted(cols["time_s"], t), 0, len(cols["time_s"]) - 1))


def _figure_path(cols, plans, scenario, first_plan, latest_plan) -> Figure:
    fig = Figure(figsize=(13, 9))
    gs = fig.add_gridspec(2, 1, height_ratios=[1.3, 1.0], hspace=0.3)
    ax_w, ax_r = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
    w = float(scenario.road_half_width_m)
    body = w + CAR_WIDTH_M / 2
    s_end = float(scenario.end_s_m)
    s_view = max(s_end, _s_max(cols, plans) or 0.0) + 2.0
    geo = RoadGeometry(scenario, s_max=s_view + 40.0)
    obstacle = scenario.obstacle
    moments = _moose_times(cols, scenario)
    times = [t for t, _ in moments]
    shades = np.linspace(0.3, 1.0, len(times)) if times else []
    have_car = _has(cols, "s", "e")
    highlighted = [(first_plan, PLAN_FIRST, "first plan", "--"),
                   (latest_plan, PLAN_LATEST, "latest plan", "-")]
    if obstacle is not None:
        before = [p for p in plans if p.start_s_m <= obstacle.from_s_m + 1e-6]
        at_obstacle = before[-1] if before else None
        if at_obstacle is not None and at_obstacle is not first_plan and at_obstacle is not latest_plan:
            highlighted.insert(1, (at_obstacle, PLAN_AT_OBSTACLE, "plan in use at the obstacle", "-."))

    def clip(s_nodes, e):
        keep = np.asarray(s_nodes) <= s_view
        return np.asarray(s_nodes)[keep], np.asarray(e)[keep]

    # --- world XY (physical: road edges, moose, car body)
    road = np.vstack([geo.line(-2.0, s_view, body, 0.25), geo.line(-2.0, s_view, -body, 0.25)[::-1]])
    ax_w.add_patch(Polygon(road, closed=True, facecolor="#f0f0f0", edgecolor="none", zorder=0))
    for e_line, style in ((body, dict(color="#444444", lw=2.0)),
                          (-body, dict(color="#444444", lw=2.0)),
                          (w, dict(color="#2e8b57", lw=1.0, ls="--")),
                          (-w, dict(color="#2e8b57", lw=1.0, ls="--")),
                          (0.0, dict(color="#bbbbbb", lw=0.8, ls=(0, (6, 6))))):
        pts = geo.line(-2.0, s_view, e_line, 0.25)
        ax_w.plot(pts[:, 0], pts[:, 1], **style, zorder=1)
    for k, (t, a) in enumerate(zip(times, shades), start=1):
        edge = obstacle.edge_at(t)
        box = geo.region(obstacle.from_s_m, obstacle.to_s_m, edge - CAR_WIDTH_M / 2 - MOOSE_DEPTH_M,
                         edge - CAR_WIDTH_M / 2)
        ax_w.add_patch(Polygon(box[:-1], closed=True, facecolor=MOOSE, alpha=0.12 + 0.45 * a,
                               edgecolor=MOOSE, lw=0.8, zorder=3))
        cx, cy = box[:-1].mean(axis=0)
        ax_w.text(cx, cy, str(k), fontsize=8, color="white", ha="center", va="center",
                  weight="bold", zorder=7)
        i = _car_index_at(cols, t)
        if i is not None and _has(cols, "s", "e", "dpsi"):
            foot = geo.footprint(cols["s"][i], cols["e"][i], cols["dpsi"][i])
            ax_w.add_patch(Polygon(foot[:-1], closed=True, facecolor=VEHICLE,
                                   alpha=0.06 + 0.22 * a, edgecolor=VEHICLE, lw=0.8, zorder=4))
            fx, fy = foot[:-1].mean(axis=0)
            ax_w.text(fx, fy, str(k), fontsize=8, color=VEHICLE, ha="center", va="center",
                      weight="bold", zorder=7)
    for plan, color, label, ls in highlighted:
        if plan is None:
            continue
        x, y = geo.to_world(*clip(*_plan_path(plan)))
        ax_w.plot(x, y, color=color, lw=1.8, ls=ls, zorder=5,
                  label=f"{label} (from s = {plan.start_s_m:.0f} m)")
    if have_car:
        x, y = geo.to_world(cols["s"], cols["e"])
        ax_w.plot(x, y, color=VEHICLE, lw=2.0, label="car trail (centre of mass)", zorder=6)
    if times:
        ax_w.plot([], [], "s", color=MOOSE, ms=9, alpha=0.7,
                  label="moose and car at " + ", ".join(f"{k} {t:.2f} s" for k, t in
                                                        enumerate(times, start=1)))
    ax_w.plot([], [], color="#444444", lw=2.0, label="road edge")
    ax_w.plot([], [], color="#2e8b57", lw=1.0, ls="--", label="drivable limit of the centre of mass")
    ax_w.set_aspect("equal", adjustable="datalim")
    xs, ys = road[:, 0], road[:, 1]
    ax_w.set_xlim(xs.min() - 1.0, xs.max() + 1.0)
    ax_w.update_datalim([(xs.min(), ys.min() - 2.0), (xs.max(), ys.max() + 2.0)])
    ax_w.set_xlabel("X (m)")
    ax_w.set_ylabel("Y (m)")
    walking = obstacle is not None and obstacle.speed_mps != 0.0
    what = ("the moose walks off the road at " f"{abs(obstacle.speed_mps):.1f} m/s" if walking
            else "the moose stands" if obstacle is not None else "no obstacle")
    ax_w.set_title(f"world coordinates, to scale: {what}; the car's footprint at the same times",
                   fontsize=10)
    ax_w.grid(True, alpha=0.25)
    ax_w.legend(loc="best", fontsize=8, framealpha=0.92)

    # --- road-aligned (s, e): the drivable area of the centre of mass
    ax_r.axhspan(w, body + 0.5, color="#dddddd", zorder=0)
    ax_r.axhspan(-body - 0.5, -w, color="#dddddd", zorder=0)
    for k, (t, a) in enumerate(zip(times, shades), start=1):
        edge = max(obstacle.edge_at(t), -w)
        ax_r.add_patch(Polygon([(obstacle.from_s_m, -w), (obstacle.to_s_m, -w),
                                (obstacle.to_s_m, edge), (obstacle.from_s_m, edge)],
                               closed=True, facecolor=MOOSE, alpha=0.06 + 0.18 * a,
                               edgecolor=MOOSE, lw=0.8, zorder=1))
        ax_r.text(0.5 * (obstacle.from_s_m + obstacle.to_s_m), edge - 0.04, str(k), fontsize=7,
                  color="#5a2d0c", ha="center", va="top", zorder=3)
    for plan in plans:
        ax_r.plot(*clip(*_plan_path(plan)), color="#c8c8c8", lw=0.7, zorder=2)
    for plan, color, label, ls in highlighted:
        if plan is not None:
            ax_r.plot(*clip(*_plan_path(plan)), color=color, lw=1.8, ls=ls, zorder=4,
                      label=f"{label} (from s = {plan.start_s_m:.0f} m)")
    if plans:
        ax_r.plot([], [], color="#c8c8c8", lw=0.7, label="every plan (up to its planned stop)")
    if moments:
        ax_r.plot([], [], "s", color=MOOSE, ms=9, alpha=0.5, label="blocked by the moose at "
                  + ", ".join(f"{k} ({why})" for k, (_, why) in enumerate(moments, start=1)))
    if have_car:
        ax_r.plot(cols["s"], cols["e"], color=VEHICLE, lw=2.0, label="car (centre of mass)",
                  zorder=5)
    else:
        _note(ax_r, "car trail: no data in this run (needs s, e)")
    ax_r.axhline(w, color="#2e8b57", lw=1.0, ls="--")
    ax_r.axhline(-w, color="#2e8b57", lw=1.0, ls="--")
    ax_r.set_xlim(-1.0, s_view)
    ax_r.set_ylim(-body - 0.5, body + 0.5)
    ax_r.set_xlabel("distance along the road s (m)")
    ax_r.set_ylabel("lateral position e (m)")
    ax_r.set_title("road-aligned, e stretched: the drivable area of the centre of mass (white), "
                   "the part the moose blocks (brown)", fontsize=10)
    ax_r.grid(True, alpha=0.25)
    ax_r.legend(loc="lower right", fontsize=8, framealpha=0.92)
    v_obs = _speed_at(cols, obstacle.from_s_m) if obstacle is not None else None
    fig.suptitle(_title(scenario, "path, first and latest plan"
                        + (f" (v at the obstacle {v_obs:.1f} km/h)" if v_obs else "")))
    fig.subplots_adjust(left=0.06, right=0.98, top=0.93, bottom=0.06)
    return fig


# ---------------------------------------------------------------------------------------------
# (b) velocity and accelerations


def _figure_velocity(cols, plans, scenario) -> Figure:
    fig = Figure(figsize=(11, 10))
    axes = fig.subplots(4, 1, sharex=True)
    dashed = _every_fourth(plans)
    s = cols.get("s")

    def plans_dashed(ax, curve):
        for j, plan in enumerate(dashed):
            x, y = curve(plan)
            ax.plot(x, y, color=PLAN_DASHED, lw=0.9, ls="--", alpha=0.8,
                    label="every fourth plan" if j == 0 else None)

    def velocity():
        ax = axes[0]
        plans_dashed(ax, lambda p: (_plan_speed(p)[0], _plan_speed(p)[1] * 3.6))
        ax.plot(s, np.hypot(cols["vx"], cols["vy"]) * 3.6, color=VEHICLE, lw=1.8, label="vehicle")
        ax.set_ylabel("v (km/h)")
        obstacle = scenario.obstacle
        v_obs = _speed_at(cols, obstacle.from_s_m) if obstacle is not None else None
        if v_obs is not None:
            ax.plot([obstacle.from_s_m], [v_obs], "o", color="k", ms=4)
            ax.annotate(f"{v_obs:.1f} km/h at the obstacle", (obstacle.from_s_m, v_obs),
                        xytext=(8, 8), textcoords="offset points", fontsize=8)
        ax.legend(loc="upper right", fontsize=8)

    def theta():
        ax = axes[1]
        plans_dashed(ax, lambda p: _plan_steps(p, _plan_theta_s(p)))
        if _has(cols, "theta_s"):
            ax.plot(s, np.mod(cols["theta_s"] * DEG, 360.0), color=REFERENCE, lw=1.4,
                    label="reference theta_s (follower)")
        if _has(cols, "vx", "vy", "r", "vx_dot", "vy_dot", "dpsi"):
            av, ap, sigma = _vehicle_accelerations(cols)
            ax.plot(s, np.mod((np.arctan2(K_ELLIPSE ** 2 * ap, av) + sigma) * DEG, 360.0),
                    color=VEHICLE, lw=1.0, alpha=0.8, label="vehicle")
        ax.set_ylabel("theta_s (deg)")
        ax.legend(loc="upper right", fontsize=8)

    def accel(name_ref, index, ylabel):
        def draw():
            ax = axes[index]
            plans_dashed(ax, lambda p: _plan_steps(p, p.av if name_ref == "av_ref" else p.a_perp))
            if _has(cols, name_ref):
                ax.plot(s, cols[name_ref], color=REFERENCE, lw=1.4,
                        label="reference (active plan)")
            if _has(cols, "vx", "vy", "r", "vx_dot", "vy_dot"):
                av, ap, _ = _vehicle_accelerations(cols)
                ax.plot(s, av if name_ref == "av_ref" else ap, color=VEHICLE, lw=1.0,
                        alpha=0.85, label="vehicle")
            ax.set_ylabel(ylabel)
            ax.legend(loc="upper right", fontsize=8)
        return draw

    _panel(axes[0], ["s", "vx", "vy"], cols, velocity, "velocity")
    vehicle = ["vx", "vy", "r", "vx_dot", "vy_dot"]

    def needs(reference: str, extra: Sequence[str] = ()) -> list[str]:
        if _has(cols, reference) or not _has(cols, *vehicle, *extra):
            return ["s", reference]
        return ["s", *vehicle, *extra]

    _panel(axes[1], needs("theta_s", ["dpsi"]), cols, theta, "theta_s")
    _panel(axes[2], needs("av_ref"), cols, accel("av_ref", 2, "av (m/s²)"), "av")
    _panel(axes[3], needs("a_perp_ref"), cols, accel("a_perp_ref", 3, "a_perp (m/s²)"), "a_perp")
    _finish_s_axes(axes, scenario, _s_max(cols, plans))
    fig.suptitle(_title(scenario, "velocity and accelerations (plans dashed, references grey)"))
    fig.subplots_adjust(left=0.09, right=0.97, top=0.94, bottom=0.06, hspace=0.12)
    return fig


def _vehicle_accelerations(cols) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(av, a_perp, sigma) of the centre of mass from the body-frame quantities."""
    vx, vy, r = cols["vx"], cols["vy"], cols["r"]
    ax_ = cols["vx_dot"] - r * vy
    ay_ = cols["vy_dot"] + r * vx
    v = np.hypot(vx, vy)
    v = np.where(v > 1e-3, v, np.nan)
    av = (vx * ax_ + vy * ay_) / v
    ap = (vx * ay_ - vy * ax_) / v
    sigma = cols.get("dpsi", np.zeros_like(vx)) + np.arctan2(vy, vx)
    return av, ap, sigma


# ---------------------------------------------------------------------------------------------
# (c) body slip, yaw moment, lambda


def _figure_yaw(cols, plans, scenario) -> Figure:
    fig = Figure(figsize=(11, 8))
    axes = fig.subplots(3, 1, sharex=True)
    s = cols.get("s")

    def slip():
        axes[0].plot(s, np.arctan2(cols["vy"], cols["vx"]) * DEG, color=VEHICLE, lw=1.6,
                     label="body slip atan2(vy, vx)")
        axes[0].set_ylabel("body slip (deg)")
        axes[0].legend(loc="upper right", fontsize=8)

    def moment():
        if _has(cols, "mz_des"):
            axes[1].plot(s, cols["mz_des"] / 1e3, color=REFERENCE, lw=1.6, label="Mz desired")
        if _has(cols, "mz_est"):
            axes[1].plot(s, cols["mz_est"] / 1e3, color=VEHICLE, lw=1.0, label="Mz estimate")
        axes[1].set_ylabel("yaw moment (kNm)")
        axes[1].legend(loc="upper right", fontsize=8)

    def lam():
        axes[2].plot(s, cols["lambda"], color="#2c7f2c", lw=1.4, label="lambda")
        axes[2].set_ylabel("lambda")
        axes[2].legend(loc="upper right", fontsize=8)

    _panel(axes[0], ["s", "vx", "vy"], cols, slip, "body slip")
    needs_mz = ["s", "mz_des"] if _has(cols, "mz_des") else ["s", "mz_est"]
    _panel(axes[1], needs_mz, cols, moment, "yaw moment")
    _panel(axes[2], ["s", "lambda"], cols, lam, "lambda")
    _finish_s_axes(axes, scenario, _s_max(cols, plans))
    fig.suptitle(_title(scenario, "body slip, yaw moment and lambda"))
    fig.subplots_adjust(left=0.09, right=0.97, top=0.93, bottom=0.07, hspace=0.12)
    return fig


# ---------------------------------------------------------------------------------------------
# (d) steering, slip angles, brake torques


def _figure_angles(cols, plans, scenario) -> Figure:
    fig = Figure(figsize=(11, 10))
    axes = fig.subplots(3, 1, sharex=True, gridspec_kw=dict(height_ratios=[1, 1.3, 1.3]))
    s = cols.get("s")

    def steering():
        axes[0].plot(s, cols["delta"] * DEG, color=VEHICLE, lw=1.6, label="steering angle delta")
        axes[0].set_ylabel("delta (deg)")
        axes[0].legend(loc="upper right", fontsize=8)

    def slips():
        for i in range(1, 5):
            if _has(cols, f"alpha_{i}"):
                axes[1].plot(s, cols[f"alpha_{i}"] * DEG, color=WHEEL_COLORS[i - 1], lw=1.2,
                             label=f"alpha {WHEEL_NAMES[i - 1]}")
        for name, color, label in (("alpha_des_1", WHEEL_COLORS[0], "desired 1"),
                                   ("alpha_des_2", WHEEL_COLORS[1], "desired 2"),
                                   ("alpha_des_r", "#555555", "desired rear (filtered)")):
            if _has(cols, name):
                axes[1].plot(s, cols[name] * DEG, color=color, lw=1.0, ls="--", alpha=0.9,
                             label=label)
        axes[1].set_ylabel("slip angle (deg)")
        axes[1].legend(loc="upper right", fontsize=7, ncol=2)

    def torques():
        for i in range(1, 5):
            if _has(cols, f"T_{i}"):
                axes[2].plot(s, cols[f"T_{i}"] / 1e3, color=WHEEL_COLORS[i - 1], lw=1.2,
                             label=f"T {WHEEL_NAMES[i - 1]}")
        axes[2].set_ylabel("brake torque (kNm)")
        axes[2].legend(loc="lower right", fontsize=7, ncol=2)

    _panel(axes[0], ["s", "delta"], cols, steering, "steering angle")
    _panel(axes[1], ["s", "alpha_1"], cols, slips, "slip angles")
    _panel(axes[2], ["s", "T_1"], cols, torques, "brake torques")
    _finish_s_axes(axes, scenario, _s_max(cols, plans))
    fig.suptitle(_title(scenario, "steering angle, slip angles and brake torques"))
    fig.subplots_adjust(left=0.09, right=0.97, top=0.94, bottom=0.06, hspace=0.12)
    return fig


# ---------------------------------------------------------------------------------------------
# (e) planner time


def _figure_planner(cols, plans, records, scenario) -> Figure:
    fig = Figure(figsize=(11, 7))
    ax, ax_it = fig.subplots(2, 1, sharex=True, gridspec_kw=dict(height_ratios=[2, 1]))
    recs = [r for r in records]
    if not recs and plans:
        s = np.array([p.start_s_m for p in plans])
        solve = np.array([p.solve_s * 1e3 for p in plans])
        it = np.array([p.iterations for p in plans])
        budget = np.full_like(s, np.nan)
        missed = np.zeros(len(s), bool)
        failed = np.array([not p.success for p in plans])
    elif recs:
        s = np.array([r.start_s_m for r in recs], float)
        solve = np.array([r.solve_ms for r in recs], float)
        it = np.array([r.iterations for r in recs], float)
        budget = np.array([r.budget_ms for r in recs], float)
        missed = np.array([bool(r.missed) for r in recs])
        failed = np.array([not r.success for r in recs])
    else:
        _note(ax, "planner time: no plans or plan records in this run")
        _note(ax_it, "iterations: no plans or plan records in this run")
        fig.suptitle(_title(scenario, "planner time"))
        return fig
    order = np.argsort(s)
    s, solve, it, budget, missed, failed = (a[order] for a in (s, solve, it, budget, missed, failed))
    ok = ~missed & ~failed
    ax.bar(s, np.nan_to_num(solve), width=1.2, color=np.where(ok, "#4a7fbf", "#d9534f"),
           alpha=0.85, label="solve time")
    if np.any(np.isfinite(budget)):
        ax.step(s, budget, where="mid", color="#333333", lw=1.5,
                label="budget: time to drive 2 m")
    if np.any(missed):
        top = np.nanmax(np.concatenate([solve[np.isfinite(solve)], budget[np.isfinite(budget)],
                                        [1.0]]))
        ax.plot(s[missed], np.full(missed.sum(), top * 1.05), "x", color="#c0392b", ms=9, mew=2,
                label=f"missed ({missed.sum()}): previous plan kept")
    if np.any(failed & ~missed):
        ax.plot(s[failed & ~missed], np.nan_to_num(solve[failed & ~missed]), "v", color="#c0392b",
                label="not converged")
    ax.set_ylabel("planner time (ms)")
    n_missed = int(missed.sum())
    median = float(np.nanmedian(solve)) if np.any(np.isfinite(solve)) else math.nan
    ax.set_title(f"{len(s)} plans, median {median:.0f} ms, max {np.nanmax(solve):.0f} ms, "
                 f"{n_missed} missed", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(True, alpha=0.3)
    ax_it.bar(s, it, width=1.2, color="#7f7f7f")
    ax_it.set_ylabel("IPOPT iterations")
    ax_it.set_xlabel("plan start s (m): the plan is solved while the car drives the 2 m before it")
    ax_it.grid(True, alpha=0.3)
    _obstacle_band(ax, scenario)
    _obstacle_band(ax_it, scenario)
    ax.set_xlim(0.0, max(float(s.max()) + 2.0, (_s_max(cols, plans) or 0.0)))
    fig.suptitle(_title(scenario, "planner time per plan against its budget"))
    fig.subplots_adjust(left=0.09, right=0.97, top=0.9, bottom=0.09, hspace=0.1)
    return fig


# ---------------------------------------------------------------------------------------------


FIGURE_NAMES = ("path", "velocity", "yaw", "angles", "planner")


def write_figures(outdir: str | Path, columns: Mapping[str, Any], plans: Sequence,
                  records: Sequence, scenario, first_plan=None) -> list[Path]:
    """Write the run's figures as PNG into ``outdir``; returns their paths (``FIGURE_NAMES``).

    ``plans``: the ``ecu.planner.Plan`` objects that were used, in order; ``records``: every
    ``ecu.controller.PlanRecord``; ``first_plan`` defaults to ``plans[0]``, the latest plan is
    ``plans[-1]``.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    cols = _columns(columns)
    plans = list(plans or [])
    records = list(records or [])
    first = first_plan if first_plan is not None else (plans[0] if plans else None)
    latest = plans[-1] if plans else None
    builders = {
        "path": lambda: _figure_path(cols, plans, scenario, first, latest),
        "velocity": lambda: _figure_velocity(cols, plans, scenario),
        "yaw": lambda: _figure_yaw(cols, plans, scenario),
        "angles": lambda: _figure_angles(cols, plans, scenario),
        "planner": lambda: _figure_planner(cols, plans, records, scenario),
    }
    written = []
    for name in FIGURE_NAMES:
        fig = builders[name]()
        written.append(_save(fig, outdir / f"{name}.png"))
    return written


__all__ = ["write_figures", "FIGURE_NAMES"]
