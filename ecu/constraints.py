"""The constraint provider: emin(s, t) / emax(s) and curvature over the horizon, from what the
ECU knows of the road and the obstacle (in the HIL: what the bus told it). Pure functions."""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RoadKnowledge:
    """The road as the ECU knows it."""

    segment_starts_m: tuple[float, ...]
    """Start of each piecewise-constant curvature segment, sorted."""
    segment_kappa_per_m: tuple[float, ...]
    """Curvature of each segment (positive: left)."""
    emax_m: float
    """Left edge of the drivable area for the centre of mass."""
    emin_m: float
    """Right edge of the drivable area outside the obstacle (negative)."""

    def kappa_at(self, s_m: float) -> float:
        i = bisect.bisect_right(self.segment_starts_m, s_m) - 1
        return self.segment_kappa_per_m[max(i, 0)]

    def kappa_at_nodes(self, s_nodes: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(np.asarray(self.segment_starts_m), s_nodes, side="right") - 1
        return np.asarray(self.segment_kappa_per_m)[np.maximum(idx, 0)]


@dataclass(frozen=True)
class ObstacleKnowledge:
    """The last observation of the obstacle."""

    from_s_m: float
    to_s_m: float
    edge_m: float
    """Blocks e < edge_m over [from_s_m, to_s_m] at the time of the observation."""
    speed_mps: float
    """Observed lateral speed of the edge toward negative e."""
    observed_time_s: float
    """Simulation time of the observation."""

    def edge_at(self, time_s: float) -> float:
        return self.edge_m - self.speed_mps * (time_s - self.observed_time_s)


def drivable_bounds(road: RoadKnowledge, obstacle: ObstacleKnowledge | None,
                    s_nodes: np.ndarray, planning_time_s: float,
                    node_times_s: np.ndarray | None = None, predictive: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kappa, emin, emax) at ``s_nodes``.

    Default (the paper): the obstacle where it was last observed, moved to ``planning_time_s``
    by nothing: the observed edge. With ``predictive`` and ``node_times_s`` (absolute times at
    which the car is expected at each node), the edge is moved to where it will be then.
    """
    kappa = road.kappa_at_nodes(s_nodes)
    emax = np.full(len(s_nodes), road.emax_m)
    emin = np.full(len(s_nodes), road.emin_m)
    if obstacle is not None:
        in_span = (s_nodes >= obstacle.from_s_m) & (s_nodes <= obstacle.to_s_m)
        if predictive and node_times_s is not None:
            edge = np.array([obstacle.edge_at(t) for t in node_times_s])
        else:
            edge = np.full(len(s_nodes), obstacle.edge_m)
        emin = np.where(in_span, np.maximum(edge, road.emin_m), emin)
    return kappa, emin, emax
