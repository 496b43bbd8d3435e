"""The per-tick trace: one named schema for every process, kept in preallocated arrays.

The in-process loop, the plant node and the ECU node each record one row per tick. Their
columns are made of the same groups (docs/bus.md, "The tick, the trace and the run summary"), so that the recording, the
figures and the tests read every trace by the same names, and the launcher joins the two
nodes' traces on ``tick``:

- ``TIME``: the tick and its time;
- ``VEHICLE``: the plant's state and outputs (the sample the plant sends in ``PLANT_STATE``);
- ``COMMAND``: the steering rate and the four brake torques (``ECU_COMMAND``);
- ``CONTROLLER``: the planner's reference at the car's s and the follower's internals
  (the paper's (20)-(38));
- ``PERCEPTION``: the obstacle edge the ECU was told (``ENV_OBSTACLE``);
- ``PLANT_BUS``: the plant node's view of the exchange (latency, age, jitter, frame counts).

The row builders below are the one place where a row is made from the objects that hold its
values; they read attributes by name (a ``plant.world.VehicleSample``, an
``ecu.follower.FollowerOutput``) so that this layer imports neither.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

TIME = ("tick", "time_s")
VEHICLE = (
    "s", "e", "dpsi", "vx", "vy", "r", "delta",
    "omega_1", "omega_2", "omega_3", "omega_4", "alpha_1", "alpha_2", "alpha_3", "alpha_4",
    "Fz_1", "Fz_2", "Fz_3", "Fz_4", "vx_dot", "vy_dot",
)
COMMAND = ("steer_rate", "T_1", "T_2", "T_3", "T_4")
CONTROLLER = (
    "av_ref", "a_perp_ref", "sigma_ref", "theta_s", "lambda", "mz_des", "mz_est",
    "alpha_star_r", "alpha_des_r", "alpha_des_1", "alpha_des_2", "plan_id",
)
PERCEPTION = ("obstacle_edge",)
RX_MESSAGES = ("ECU_COMMAND", "ECU_REFERENCE", "ECU_PLAN_DIAG", "ECU_STATUS")
"""The messages whose accepted frames the plant counts, one ``rx_<name>`` column each."""
PLANT_BUS = ("latency_us", "command_age_ticks", "tick_jitter_us", "frames_received", "rejected",
             *(f"rx_{name}" for name in RX_MESSAGES))

IN_PROCESS_FIELDS = (*TIME, *VEHICLE, *COMMAND, *CONTROLLER, *PERCEPTION)
"""The in-process loop: everything both sides know, on the same tick."""
PLANT_FIELDS = (*TIME, *VEHICLE, *COMMAND, *PERCEPTION, *PLANT_BUS)
"""The plant node: its state, the command it applied, what it told the ECU, the exchange."""
ECU_FIELDS = (*TIME, "s", *COMMAND, *CONTROLLER)
"""The ECU node: the s it was told, the command it sent, its reference and internals."""


def vehicle_values(sample) -> tuple:
    """``VEHICLE`` from a vehicle sample (``plant.world.VehicleSample``)."""
    return (sample.s, sample.e, sample.dpsi, sample.vx, sample.vy, sample.r, sample.delta,
            *sample.omega, *sample.alpha, *sample.fz, sample.vx_dot, sample.vy_dot)


def controller_values(reference: Sequence[float], out, plan_id: int) -> tuple:
    """``CONTROLLER`` from the reference (av, a_perp, sigma) and a follower output
    (``ecu.follower.FollowerOutput``)."""
    return (reference[0], reference[1], reference[2], out.theta_s, out.lambda_, out.mz_des,
            out.mz_est, out.alpha_star_rear, out.alpha_des_rear, *out.alpha_des_front, plan_id)


class Trace:
    """Rows of one schema in a preallocated float array that doubles when full.

    ``append`` takes a row in the schema's order; ``columns`` gives every field by name, as
    views of the rows recorded so far (``start``: from that row on, for a recorder that logs in
    chunks). Integers (ticks, counters, plan ids) are exact in float64.
    """

    def __init__(self, fields: Sequence[str], capacity: int = 4096) -> None:
        if len(set(fields)) != len(fields):
            raise ValueError(f"trace fields repeat a name: {list(fields)}")
        self.fields = tuple(fields)
        self._index = {name: i for i, name in enumerate(self.fields)}
        self._rows = np.empty((max(capacity, 1), len(self.fields)))
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def append(self, row: Iterable[float]) -> None:
        if self._count == len(self._rows):
            grown = np.empty((2 * len(self._rows), len(self.fields)))
            grown[:self._count] = self._rows
            self._rows = grown
        self._rows[self._count] = row
        self._count += 1

    def column(self, name: str, start: int = 0) -> np.ndarray:
        return self._rows[start:self._count, self._index[name]]

    def columns(self, start: int = 0) -> dict[str, np.ndarray]:
        rows = self._rows[start:self._count]
        return {name: rows[:, i] for i, name in enumerate(self.fields)}
