"""What the car itself could do: the best avoidance any controller could fly in a scenario
(docs/campaign.md, "Could the car have done it").

The campaign's goals use a point mass at the tyres' friction to say where a swerve is
possible. The double-track car (Section 6) is not a point mass: it needs time to build up its
lateral force. This module asks the car model itself. It searches, over every input history
the plant accepts (steering rate and four brake torques within the actuators' ranges, the
rack's end stop), for the one that keeps the largest clearance margin ``m``:

    e >= edge(t) + m   while s is within the obstacle's span,
    -w + m <= e <= w - m  everywhere else,

from the scenario's start at detection until the car is nearly stopped (the run's own end),
with the plant's equations (40)-(65) exactly. ``m > 0``: such a trajectory exists; the judge
would call it safe. ``m < 0``: the best one found still touches the moose or leaves the road
by ``-m``.

It is a direct collocation (Radau IIA, degree 3, so the stiff wheel-spin mode needs no small
steps) in three phases of free duration: start to the obstacle's start, across its span, and
from there to the stop. IPOPT solves it from a guess, best a closed-loop run's trace. The
problem is not convex: a local optimum with ``m < 0`` says that none was found near the guess,
not that none exists. A trajectory with ``m > 0`` is a proof to the accuracy of the
integration; ``replay_inputs`` flies its inputs through the plant's own 1 ms ticks to check.

Pure maths: time is a decision variable here; no clock is read.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from bus_tools.host.blas import single_threaded_casadi_blas

from .model import IDX, N_INPUTS, N_STATES, PlantModel, initial_state
from .scenario import Scenario, ScenarioError
from .world import MAX_BRAKE_TORQUE_NM, MAX_STEER_ANGLE_RAD, MAX_STEER_RATE_RADPS, World

log = logging.getLogger(__name__)

_S, _E, _VX, _VY, _DELTA = IDX["s"], IDX["e"], IDX["vx"], IDX["vy"], IDX["delta"]
_OMEGA = slice(IDX["omega_1"], IDX["omega_4"] + 1)
# Brake torques are decision variables in kN m, so that every variable is of order 1-100.
_TORQUE_SCALE_NM = 1000.0
# The slip expressions (43) divide by the wheel's speed: the search keeps the car above this
# until its last node, where it must be below the scenario's stop speed (the run's end).
_MIN_SPEED_MPS = 0.5


class ReachabilityError(ScenarioError):
    """The scenario cannot be searched (no obstacle)."""


@dataclass(frozen=True)
class ReachSettings:
    """How finely the search discretises the three phases, and its solver's limits."""

    intervals_before: int = 36
    """Collocation intervals from detection to the obstacle's start."""
    intervals_span: int = 8
    """Intervals while the car is beside the obstacle."""
    intervals_after: int = 30
    """Intervals from the obstacle's end to the stop."""
    input_weight: float = 1e-4
    """Weight of the inputs' squares (steering rate in rad/s, torques in kN m) beside -m: it
    only picks one of the many input histories that reach the same margin."""
    max_iterations: int = 1000
    """IPOPT's iteration limit."""


@dataclass
class ReachResult:
    """The best trajectory found: the margin and the solver's verdict, the phases' node
    times and the states at the interval ends (``states``: intervals + 1 rows of
    ``plant.model.STATE_NAMES``), the inputs held over each interval."""

    margin_m: float
    """The clearance margin m reached (negative: by how much the best one fails)."""
    converged: bool
    """IPOPT's own verdict (Solve_Succeeded or Solved_To_Acceptable_Level)."""
    status: str
    """IPOPT's return status."""
    iterations: int
    time_s: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    phase_durations_s: tuple[float, float, float]
    phase_end_nodes: tuple[int, int, int]
    """The node index where each phase ends (the obstacle's start, its end, the stop)."""

    @property
    def speed_at_obstacle_kmh(self) -> float:
        """Speed when the centre of mass reaches the obstacle's start (end of phase 1)."""
        row = self.states[self.phase_end_nodes[0]]
        return 3.6 * math.hypot(row[_VX], row[_VY])


@functools.lru_cache(maxsize=None)
def _radau_coefficients(degree: int) -> tuple[np.ndarray, np.ndarray, tuple[float, ...]]:
    """Collocation matrices for Radau IIA: C[j][r] the derivative of the r-th Lagrange
    polynomial at point j, D[r] its value at 1 (the interval's end), and the points tau
    (0 first). Computed once per degree (the interval function and the guess both need it)."""
    tau = [0.0] + ca.collocation_points(degree, "radau")
    c_mat = np.zeros((degree + 1, degree + 1))
    d_vec = np.zeros(degree + 1)
    for r in range(degree + 1):
        coeffs = np.poly1d([1.0])
        for k in range(degree + 1):
            if k != r:
                coeffs *= np.poly1d([1.0, -tau[k]]) / (tau[r] - tau[k])
        d_vec[r] = coeffs(1.0)
        derivative = np.polyder(coeffs)
        for j in range(degree + 1):
            c_mat[j, r] = derivative(tau[j])
    c_mat.setflags(write=False)  # shared by every caller (the cache)
    d_vec.setflags(write=False)
    return c_mat, d_vec, tuple(tau)


def _kappa_expression(scenario: Scenario, s):
    """The road's piecewise-constant curvature at the symbolic s."""
    starts = [c.from_s_m for c in scenario.curvature]
    values = [c.kappa_per_m for c in scenario.curvature]
    if len(values) == 1:
        return values[0]
    return ca.pw_const(s, ca.DM(starts[1:]), ca.DM(values))


def _interval_function(model: PlantModel, scenario: Scenario, degree: int) -> ca.Function:
    """(x_start, X_collocation (n x degree), u, h, friction) -> (collocation residuals, x_end)."""
    c_mat, d_vec, _ = _radau_coefficients(degree)
    rhs = model.rhs_function
    x0 = ca.SX.sym("x0", N_STATES)
    xc = ca.SX.sym("xc", N_STATES, degree)
    u = ca.SX.sym("u", N_INPUTS)
    h = ca.SX.sym("h")
    friction = ca.SX.sym("friction")
    points = [x0] + [xc[:, j] for j in range(degree)]
    residuals = []
    for j in range(1, degree + 1):
        slope = sum(c_mat[j, r] * points[r] for r in range(degree + 1))
        xdot = rhs(points[j], u, _kappa_expression(scenario, points[j][_S]), friction)[0]
        residuals.append(h * xdot - slope)
    x_end = sum(d_vec[r] * points[r] for r in range(degree + 1))
    return ca.Function("collocation_interval", [x0, xc, u, h, friction],
                       [ca.vertcat(*residuals), x_end])


@dataclass(frozen=True)
class Guess:
    """A trajectory to start the search from: times, states (rows of ``STATE_NAMES``) and the
    inputs held from each time on. Typically a closed-loop run's trace."""

    time_s: np.ndarray
    states: np.ndarray
    inputs: np.ndarray

    def at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States interpolated and inputs held at ``times`` (the last row beyond the end)."""
        times = np.clip(times, self.time_s[0], self.time_s[-1])
        states = np.column_stack([np.interp(times, self.time_s, self.states[:, i])
                                  for i in range(N_STATES)])
        index = np.clip(np.searchsorted(self.time_s, times, side="right") - 1, 0,
                        len(self.time_s) - 1)
        return states, self.inputs[index]

    def crossing_time(self, s_m: float) -> float | None:
        above = np.nonzero(self.states[:, _S] >= s_m)[0]
        return None if len(above) == 0 else float(self.time_s[above[0]])


def straight_braking_guess(scenario: Scenario, model: PlantModel | None = None,
                           dt_s: float = 0.01) -> Guess:
    """Braking straight along the road at about the friction limit (a guess that hits the
    moose: the search has to find the swerve itself)."""
    model = model or PlantModel()
    x = initial_state(scenario.initial_speed_mps, model.params, scenario.kappa_at(0.0),
                      scenario.friction)
    deceleration = 0.9 * model.params.gravity_mps2 * scenario.friction
    times = [0.0]
    states = [x]
    speed = scenario.initial_speed_mps
    while speed > scenario.stop_speed_mps:
        row = states[-1].copy()
        row[_S] += speed * dt_s
        speed = max(speed - deceleration * dt_s, scenario.stop_speed_mps * 0.9)
        row[_VX] = speed
        row[_OMEGA] = speed / model.params.wheel_radius_m
        times.append(times[-1] + dt_s)
        states.append(row)
    torque = -0.25 * model.params.mass_kg * deceleration * model.params.wheel_radius_m
    inputs = np.tile([0.0, torque, torque, torque, torque], (len(times), 1))
    return Guess(np.asarray(times), np.asarray(states), inputs)


def best_margin(scenario: Scenario, guess: Guess | None = None,
                settings: ReachSettings = ReachSettings(),
                model: PlantModel | None = None) -> ReachResult:
    """The largest clearance margin the car model can keep in ``scenario`` (module docstring),
    searched from ``guess`` (default: straight braking)."""
    obstacle = scenario.obstacle
    if obstacle is None:
        raise ReachabilityError(f"scenario {scenario.name!r}: the search needs an obstacle")
    model = model or PlantModel()
    guess = guess or straight_braking_guess(scenario, model)
    friction = scenario.friction
    degree = 3
    interval = _interval_function(model, scenario, degree)
    counts = (settings.intervals_before, settings.intervals_span, settings.intervals_after)
    width = scenario.road_half_width_m

    # phase durations from the guess
    t_from = guess.crossing_time(obstacle.from_s_m)
    t_to = guess.crossing_time(obstacle.to_s_m)
    t_end = float(guess.time_s[-1])
    v0 = scenario.initial_speed_mps
    if t_from is None:
        t_from = obstacle.from_s_m / v0
    if t_to is None or t_to <= t_from:
        t_to = t_from + (obstacle.to_s_m - obstacle.from_s_m) / max(v0 * 0.5, 1.0)
    if t_end <= t_to + 0.2:  # a guess that ends early: about the time to stop from there
        t_end = t_to + max(v0 * 0.7, 1.0) / (0.9 * model.params.gravity_mps2)
    durations_guess = (t_from, t_to - t_from, t_end - t_to)

    opti = ca.Opti()
    margin = opti.variable()
    durations = opti.variable(3)
    x_start = initial_state(v0, model.params, scenario.kappa_at(0.0), friction)
    tau = _radau_coefficients(degree)[2]
    xs, us, xcs, cost_inputs = [], [], [], 0
    x_node = opti.variable(N_STATES)
    opti.subject_to(x_node == x_start)
    xs.append(x_node)
    phase_start_time = [0.0, durations[0], durations[0] + durations[1]]
    for phase, count in enumerate(counts):
        h = durations[phase] / count
        for k in range(count):
            u_scaled = opti.variable(N_INPUTS)
            u = ca.vertcat(u_scaled[0], _TORQUE_SCALE_NM * u_scaled[1:])
            opti.subject_to(opti.bounded(-MAX_STEER_RATE_RADPS, u_scaled[0],
                                         MAX_STEER_RATE_RADPS))
            opti.subject_to(opti.bounded(-MAX_BRAKE_TORQUE_NM / _TORQUE_SCALE_NM,
                                         u_scaled[1:], 0.0))
            cost_inputs += ca.sumsqr(u_scaled) * h
            xc = opti.variable(N_STATES, degree)
            xcs.append(xc)
            residual, x_end = interval(x_node, xc, u, h, friction)
            opti.subject_to(residual == 0)
            x_node = opti.variable(N_STATES)
            opti.subject_to(x_node == x_end)
            xs.append(x_node)
            us.append(u_scaled)
            # the judge's bounds at the collocation points (the last one is the next node)
            for j in range(degree):
                _path(opti, xc[:, j], phase, margin, width, obstacle,
                      phase_start_time[phase] + durations[phase] * (k + tau[j + 1]) / count)
    ends = np.cumsum(counts)
    opti.subject_to(xs[ends[0]][_S] == obstacle.from_s_m)
    opti.subject_to(xs[ends[1]][_S] == obstacle.to_s_m)
    final = xs[-1]
    opti.subject_to(final[_VX] ** 2 + final[_VY] ** 2 <= scenario.stop_speed_mps ** 2)
    opti.subject_to(durations >= 0.02)
    # no trajectory may be excluded by the bound: a margin of -2 w still admits every e
    opti.subject_to(opti.bounded(-2.0 * width, margin, width))
    opti.minimize(-margin + settings.input_weight * cost_inputs)

    # the guess
    node_times = _node_times(durations_guess, counts)
    states_guess, inputs_guess = guess.at(node_times)
    for x_var, row in zip(xs, states_guess):
        opti.set_initial(x_var, row)
    for u_var, row in zip(us, inputs_guess[:-1]):
        opti.set_initial(u_var, np.concatenate([[row[0]], row[1:] / _TORQUE_SCALE_NM]))
    opti.set_initial(durations, durations_guess)
    opti.set_initial(margin, 0.0)
    collocation_times = _collocation_times(durations_guess, counts, tau[1:])
    for xc_var, times in zip(xcs, collocation_times):
        opti.set_initial(xc_var, guess.at(times)[0].T)
    # converged means converged: IPOPT's acceptable stop (overall error 1e-4, the size of the
    # input weight) left the after-phase's inputs unresolved, and on the paper's straight road
    # those flown open loop spun the car off the road (docs/campaign.md)
    opti.solver("ipopt", {"print_time": False, "expand": True},
                {"max_iter": settings.max_iterations, "print_level": 0, "sb": "yes",
                 "tol": 1e-6, "acceptable_iter": 0})
    # the same bits whatever the machine's cores (bus_tools.host.blas)
    single_threaded_casadi_blas()
    try:
        solution = opti.solve()
        values = solution.value
        status = solution.stats()["return_status"]
        iterations = solution.stats()["iter_count"]
    except RuntimeError:
        values = opti.debug.value
        status = opti.stats()["return_status"]
        iterations = opti.stats()["iter_count"]
    converged = status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    phase_durations = tuple(float(v) for v in np.ravel(values(durations)))
    states = np.array([np.ravel(values(x)) for x in xs])
    inputs = np.array([np.ravel(values(u)) for u in us])
    inputs[:, 1:] *= _TORQUE_SCALE_NM
    result = ReachResult(margin_m=float(values(margin)), converged=converged, status=status,
                         iterations=int(iterations),
                         time_s=_node_times(phase_durations, counts), states=states,
                         inputs=inputs, phase_durations_s=phase_durations,
                         phase_end_nodes=(int(ends[0]), int(ends[1]), int(ends[2])))
    log.info("reachability %s: margin %.3f m (%s, %d iterations)", scenario.name,
             result.margin_m, status, iterations)
    return result


def _path(opti, point, phase, margin, width, obstacle, time_s) -> None:
    """The judge's bounds (plant/judge.py) at one collocation point, with the margin."""
    e = point[_E]
    opti.subject_to(e <= width - margin)
    if phase == 1:
        edge = ca.fmax(obstacle.edge_m - obstacle.speed_mps * time_s, -width)
        opti.subject_to(e >= edge + margin)
    else:
        opti.subject_to(e >= -width + margin)
    opti.subject_to(opti.bounded(-MAX_STEER_ANGLE_RAD, point[_DELTA], MAX_STEER_ANGLE_RAD))
    opti.subject_to(point[_OMEGA] >= 0)
    opti.subject_to(point[_VX] >= _MIN_SPEED_MPS)


def _node_times(durations, counts) -> np.ndarray:
    """The times of the nodes: 0, then each interval's end (its point at tau = 1)."""
    return np.concatenate([[0.0], *_collocation_times(durations, counts, (1.0,))])


def _collocation_times(durations, counts, tau) -> list[np.ndarray]:
    """The times of each interval's collocation points, interval by interval."""
    times = []
    start = 0.0
    for duration, count in zip(durations, counts):
        h = duration / count
        times.extend(start + h * (k + np.asarray(tau)) for k in range(count))
        start += duration
    return times


def replay_inputs(scenario: Scenario, result: ReachResult,
                  model: PlantModel | None = None) -> dict:
    """Fly the search's inputs open loop through the plant's 1 ms ticks (each interval's input
    held from the tick at or after its start) and judge the run: the judge's outcome as a
    dict (``plant.judge.Judge.result``), with ``margin_m``, the margin m of the flown run
    itself: the least distance from the moose over its span and from both road edges
    (``Judge.min_road_clearance_m``), what the search maximises (module docstring)."""
    world = World(scenario, model)
    edges = result.time_s[1:]
    last = len(result.inputs) - 1
    while not world.finished() and world.tick < 20_000:
        index = int(np.searchsorted(edges, world.time_s, side="right"))
        command = result.inputs[min(index, last)]
        # past the search's end (the car at its stop speed, or a little above after the
        # open loop's drift): the wheel held, the last brake torques kept, until stopped
        world.apply(float(command[0]) if index <= last else 0.0, command[1:])
        world.advance()
    return {**world.judge.result(), "margin_m": float(world.judge.min_road_clearance_m)}
