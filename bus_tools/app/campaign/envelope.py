"""The envelope picture of a sweep (docs/campaign.md).

A grid sweep: the first two swept axes (speed and obstacle distance first where swept) are the
panel's x and y; every combination of the other swept axes is a column of panels, every
controller a row; each cell is safe, collision, off road or error. Where x is the speed and y
the obstacle distance, the physical limits are drawn over it: braking alone stops in
v^2 / (2 mu g), a point mass swerves past when 0.5 mu g (d / v)^2 >= edge (mu = 1.19 times the
friction).

A search: the critical value against the first swept axis, one line per controller, beside the
physical limits when the search is over the speed and x is the obstacle distance; one panel per
combination of the other axes.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

from .runner import braking_limit_kmh, swerve_limit_kmh
from .spec import AXES, SweepSpec

OUTCOMES = ("safe", "off road", "collision", "error")
COLOURS = {"safe": "#4caf50", "off road": "#ff9800", "collision": "#d32f2f", "error": "#9e9e9e"}
LABELS = {"initial_speed_kmh": "speed at detection [km/h]",
          "obstacle.from_s_m": "obstacle distance [m]", "obstacle.edge_m": "obstacle edge [m]",
          "obstacle.speed_mps": "obstacle speed [m/s]", "curvature_per_m": "curvature [1/m]",
          "road_half_width_m": "road half width [m]", "friction": "friction",
          "ecu.mu_hat_ratio": "mu_hat / friction", "end_s_m": "end [m]"}
_PREFERRED = ("initial_speed_kmh", "obstacle.from_s_m")
_MAX_COLUMNS = 6


def outcome_of(row: dict) -> str:
    if row["error"] is not None:
        return "error"
    if row["collision"]:
        return "collision"
    if row["off_road"]:
        return "off road"
    return "safe"


def _plot_axes(names: list[str]) -> list[str]:
    preferred = [n for n in _PREFERRED if n in names]
    return preferred + [n for n in names if n not in preferred]


SHORT = {"initial_speed_kmh": "v0", "obstacle.from_s_m": "d", "obstacle.edge_m": "edge",
         "obstacle.speed_mps": "v_obs", "curvature_per_m": "kappa",
         "road_half_width_m": "w", "friction": "mu x", "ecu.mu_hat_ratio": "mu_hat/mu",
         "end_s_m": "end"}
"""Panel titles: short names (the axis labels carry the long ones)."""


def _title(combo: dict) -> str:
    return ", ".join(f"{SHORT.get(k, k)} {v:g}" for k, v in combo.items())


def write_envelope(path: Path, spec: SweepSpec, rows: list[dict], boundaries: list[dict]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    if spec.search is not None:
        fig = _search_figure(plt, spec, boundaries, rows)
    else:
        fig = _grid_figure(plt, Patch, spec, rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def _limits(ax, spec: SweepSpec, combo: dict, x_axis: str, y_axis: str | None,
            xs, ys) -> None:
    """The physical limits over a speed (x) by distance (y) panel."""
    import numpy as np
    if x_axis != "initial_speed_kmh" or y_axis != "obstacle.from_s_m":
        return
    friction = combo.get("friction", spec.base_scenario.friction)
    edge = combo.get("obstacle.edge_m", spec.base_scenario.obstacle.edge_m)
    d = np.linspace(min(ys), max(ys), 100)
    ax.plot([braking_limit_kmh(v, friction) for v in d], d, "k--", lw=1.2,
            label="braking alone")
    ax.plot([swerve_limit_kmh(v, edge, friction) for v in d], d, "k:", lw=1.5,
            label="point mass swerving")


def _step(values) -> float:
    values = sorted(set(values))
    return min((b - a for a, b in zip(values, values[1:])), default=1.0)


def _cell_edges(values) -> dict[float, tuple[float, float]]:
    """Each grid value's cell: from half-way to its lower neighbour to half-way to the upper."""
    ordered = sorted(set(values))
    step = _step(ordered)
    edges = {}
    for i, v in enumerate(ordered):
        low = (ordered[i - 1] + v) / 2 if i > 0 else v - step / 2
        high = (ordered[i + 1] + v) / 2 if i + 1 < len(ordered) else v + step / 2
        edges[v] = (low, high)
    return edges


def _grid_figure(plt, Patch, spec: SweepSpec, rows: list[dict]):
    from matplotlib.patches import Rectangle
    swept = _plot_axes(list(spec.axes))
    x_axis = swept[0] if swept else None
    y_axis = swept[1] if len(swept) > 1 else None
    others = swept[2:]
    combos = [dict(zip(others, v)) for v in itertools.product(*(spec.axes[o] for o in others))]
    controllers = list(spec.controllers)
    columns = min(len(combos), _MAX_COLUMNS)
    blocks = math.ceil(len(combos) / columns)
    fig, axes = plt.subplots(len(controllers) * blocks, columns, squeeze=False,
                             figsize=(max(3.4 * columns + 1.0, 7.5),
                                      2.9 * len(controllers) * blocks + 1.6),
                             sharex=True, sharey=True)
    for c_index, controller in enumerate(controllers):
        for k, combo in enumerate(combos):
            ax = axes[c_index * blocks + k // columns][k % columns]
            chosen = [r for r in rows if r["controller"] == controller and
                      all(r[name] == value for name, value in combo.items())]
            xs = [r[x_axis] if x_axis else 0.0 for r in chosen]
            ys = [r[y_axis] if y_axis else 0.0 for r in chosen]
            x_edges = _cell_edges(spec.axes.get(x_axis, (0.0,)) if x_axis else (0.0,))
            y_edges = _cell_edges(spec.axes.get(y_axis, (0.0,)) if y_axis else (0.0,))
            for x, y, r in zip(xs, ys, chosen):
                x0, x1 = x_edges[x]
                y0, y1 = y_edges[y]
                ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0,
                                       facecolor=COLOURS[outcome_of(r)], edgecolor="white",
                                       linewidth=0.8))
            ax.set_xlim(min(e[0] for e in x_edges.values()), max(e[1] for e in x_edges.values()))
            ax.set_ylim(min(e[0] for e in y_edges.values()), max(e[1] for e in y_edges.values()))
            runaway = [(x, y) for x, y, r in zip(xs, ys, chosen) if r.get("runaway")]
            if runaway:
                ax.scatter([p[0] for p in runaway], [p[1] for p in runaway], marker="x",
                           color="black", s=18, linewidths=1.0)
            if chosen and x_axis and y_axis:
                _limits(ax, spec, combo, x_axis, y_axis, xs, ys)
            title = f"{controller}" + (f": {_title(combo)}" if combo else "")
            ax.set_title(title, fontsize=8.5)
            if k // columns == blocks - 1 or c_index == len(controllers) - 1:
                ax.set_xlabel(LABELS.get(x_axis, x_axis or ""), fontsize=8)
            if k % columns == 0:
                ax.set_ylabel(LABELS.get(y_axis, y_axis or ""), fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.2)
    for extra in range(len(combos), blocks * columns):
        for c_index in range(len(controllers)):
            axes[c_index * blocks + extra // columns][extra % columns].set_visible(False)
    handles = [Patch(color=COLOURS[o], label=o) for o in OUTCOMES]
    import matplotlib.lines as mlines
    handles += [mlines.Line2D([], [], color="black", marker="x", ls="", label="runaway (> 2 m "
                              "past the edge, or not stopped)")]
    if x_axis == "initial_speed_kmh" and y_axis == "obstacle.from_s_m":
        handles += [mlines.Line2D([], [], color="k", ls="--", label="braking alone stops"),
                    mlines.Line2D([], [], color="k", ls=":", label="point mass swerves past")]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(f"sweep {spec.name!r} on {spec.base}: "
                 f"{len(rows)} runs ({', '.join(controllers)})", fontsize=10)
    fig.tight_layout(rect=(0, 1.1 / fig.get_figheight(), 1, 0.96))
    return fig


def _search_figure(plt, spec: SweepSpec, boundaries: list[dict], rows: list[dict]):
    swept = _plot_axes(list(spec.axes))
    preferred_x = "obstacle.from_s_m" if "obstacle.from_s_m" in swept else None
    x_axis = preferred_x or (swept[0] if swept else None)
    others = [a for a in swept if a != x_axis]
    combos = [dict(zip(others, v)) for v in itertools.product(*(spec.axes[o] for o in others))]
    columns = min(len(combos), _MAX_COLUMNS)
    rows_of_panels = math.ceil(len(combos) / columns)
    fig, axes = plt.subplots(rows_of_panels, columns, squeeze=False,
                             figsize=(max(4.2 * columns + 0.8, 7.5), 3.6 * rows_of_panels + 1.4),
                             sharex=True, sharey=True)
    search_axis = spec.search.axis
    markers = itertools.cycle("osD^v")
    marker_of = {c: next(markers) for c in spec.controllers}
    for k, combo in enumerate(combos):
        ax = axes[k // columns][k % columns]
        xs_all = spec.axes.get(x_axis, (0.0,)) if x_axis else (0.0,)
        for controller in spec.controllers:
            pts = sorted((b[x_axis] if x_axis else 0.0, b["critical"]) for b in boundaries
                         if b["controller"] == controller and
                         all(b[n] == v for n, v in combo.items()))
            line, = ax.plot([p[0] for p in pts], [p[1] if p[1] is not None else float("nan")
                                                  for p in pts],
                            marker=marker_of[controller], label=f"{controller}: highest safe")
            # every probe, so that a boundary that is not one (safe again above an unsafe
            # value) shows: small dots safe, crosses unsafe, beside the controller's line
            offset = (list(spec.controllers).index(controller) - 0.5) * 0.12 * _step(xs_all)
            probes = [r for r in rows if r["controller"] == controller and
                      all(r[n] == v for n, v in combo.items())]
            for safe, marker in ((True, "."), (False, "x")):
                chosen = [r for r in probes if bool(r["safe"]) == safe]
                ax.scatter([(r[x_axis] if x_axis else 0.0) + offset for r in chosen],
                           [r[search_axis] for r in chosen], marker=marker, s=16,
                           color=line.get_color(), alpha=0.6, linewidths=0.8)
        if search_axis == "initial_speed_kmh" and x_axis == "obstacle.from_s_m":
            import numpy as np
            friction = combo.get("friction", spec.base_scenario.friction)
            edge = combo.get("obstacle.edge_m", spec.base_scenario.obstacle.edge_m)
            d = np.linspace(min(xs_all), max(xs_all), 100)
            ax.plot(d, [braking_limit_kmh(v, friction) for v in d], "k--", lw=1.2,
                    label="braking alone")
            ax.plot(d, [swerve_limit_kmh(v, edge, friction) for v in d], "k:", lw=1.5,
                    label="point mass swerving")
        ax.set_title(_title(combo) if combo else spec.name, fontsize=9)
        ax.set_xlabel(LABELS.get(x_axis, x_axis or ""), fontsize=8)
        if k % columns == 0:
            ax.set_ylabel(f"highest safe {LABELS.get(search_axis, search_axis)}", fontsize=8)
        margin = 0.03 * (spec.search.high - spec.search.low)
        ax.set_ylim(spec.search.low - margin, spec.search.high + margin)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        if k == 0:
            ax.scatter([], [], marker=".", color="grey", label="a probe: safe")
            ax.scatter([], [], marker="x", color="grey", label="a probe: unsafe")
            ax.legend(fontsize=7)
    for extra in range(len(combos), rows_of_panels * columns):
        axes[extra // columns][extra % columns].set_visible(False)
    fig.suptitle(f"sweep {spec.name!r} on {spec.base}: the critical "
                 f"{AXES[search_axis].split(',')[0]} per cell", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig
