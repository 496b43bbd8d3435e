"""The receding-horizon motion planner (docs/controller.md; the paper's Section 3).

The particle model (8) in road-aligned coordinates with distance s as the independent variable,
state x = [e, sigma, w] (w = v^2), input u = [av, a_perp]; the NLP (12) with forward Euler over
N = 50 intervals of a 30 m horizon, multiple shooting, margin penalties (10) and the friction
slack mu (11). ``cmu (mu - mu_hat)^2`` is counted once, outside the sum over i (the paper's
(12a) allows either reading; the other only scales the weight by N + 1).

The solver is built once (``MotionPlanner.__init__``) as a parametric CasADi ``nlpsol``:
parameters are the start state x_s and curvature/emin/emax at the N + 1 nodes; e's drivable
bounds, the fixed start state and the simple bounds (av <= 0, w >= w_min, sigma limits) go in
lbx/ubx, which change per call without rebuilding anything.

Pure maths: no clock is read except to *measure* the solve time, which is reported, never used
to decide anything here (the node loop decides what a late plan means).
"""

from __future__ import annotations

import bisect
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field, replace
from functools import cached_property

import casadi as ca
import numpy as np

from bus_tools.host.blas import single_threaded_casadi_blas
from bus_tools.host.compiler import (JIT_FLAGS, NO_COMPILE_ENV, in_place_evaluator, jit_compiler,
                                     jit_directory)

log = logging.getLogger(__name__)

N_X = 3  # e, sigma, w
N_U = 2  # av, a_perp


@dataclass(frozen=True)
class PlannerParams:
    """Motion planner parameters (the paper's Table 3)."""

    mu_hat: float = 1.07
    """Nominal friction coefficient of the plan (90 % of the lumped longitudinal friction)."""
    k: float = 1.25
    """Friction-ellipse ratio between longitudinal and lateral friction."""
    kd_per_m: float = 1.71e-4
    """Drag per unit mass KD / m."""
    horizon_m: float = 30.0
    """Planning horizon sf - ss."""
    e_margin_m: float = 0.5
    """Margin of the soft constraints (10)."""
    road_margin_m: float | None = None
    """Beyond the paper (``robust``): the margin of (10a) from emax, the road's left edge (the
    obstacle bounds e only from below, ``constraints.drivable_bounds``), when it differs from
    ``e_margin_m``. None: ``e_margin_m``, the paper's one margin for road and obstacle."""
    w_min_m2ps2: float = 1.0
    """Lower bound of w = v^2."""
    sigma_min_rad: float = -math.pi / 2 + 0.1
    """Lower bound of the velocity angle sigma to the path."""
    sigma_max_rad: float = math.pi / 2 - 0.1
    """Upper bound of sigma."""
    heading_limit_rad: float | None = None
    """Beyond the paper (``robust``): |sigma| <= this at every node, on top of (12g), widened
    to the start's |sigma| when the car is already beyond it (so that a start never makes (12)
    infeasible). The particle (8) turns its velocity by a_perp alone; the car must yaw first,
    and cannot take back in time a steep heading that a late swerve at low speed plans
    (docs/controller.md, the controller variants). None: (12g) alone, as the paper."""
    c_e: float = 1e4
    """Weight of the margin penalties."""
    c_mu: float = 1e10
    """Weight of the friction slack (mu - mu_hat)^2."""
    n_intervals: int = 50
    """Number of forward-Euler intervals N."""
    gravity_mps2: float = 9.81
    """g."""
    replan_distance_m: float = 2.0
    """A new plan every this many metres (Section 7; ``robust``: 1 m,
    ``ecu.variants.ROBUST_REPLAN_DISTANCE_M``); also the lead distance of the start-state
    prediction, and the distance whose driving time is a plan's budget."""
    c_bound: float = 1e6
    """Weight of the exact (L1) penalty on violations of (12c) in the best-effort problem
    (beyond the paper; docs/controller.md): per metre and node. Far above what the
    objective (sum of w, the margin penalties (10)) pays for keeping a bound at mu ~ mu_hat,
    far below what c_mu (11) charges for a friction the car does not have: a best-effort plan
    brakes and steers back at mu ~ mu_hat and leaves (12c) violated only where it must."""

    @property
    def ds_m(self) -> float:
        return self.horizon_m / self.n_intervals


BACKENDS = ("ipopt", "ipopt-tuned", "fatrop")
RESCUE_BACKENDS = ("fatrop", "ipopt")
"""``SolverSettings.rescue_backend``."""
POLISH_IPOPT_OPTIONS = {"mu_init": 1e-6, "bound_push": 1e-8, "bound_frac": 1e-8}
"""``rescue_backend = "ipopt"``: IPOPT's options beside its defaults, so that it starts at
fatrop's last iterate (pushed at most 1e-8 into the bounds) with a barrier already small,
instead of moving away from it under IPOPT's default mu_init 0.1."""
RESCUE_REBALANCE_RATIO = 10.0
"""``SolverSettings.rescue_balance``: a rescued plan is solved once more at its own objective
balance when that is more than this many times the one it was rescued at."""
START_OUTSIDE_MODEL = "Start_Outside_Model"
"""The status of a plan whose start lies outside the particle model (8) (not solved)."""
# fatrop stalls at its iteration limit on the raw objective (w ~ 1e3 per node, c_mu 1e10):
# scaled by 1e-4 it converges (the reported objective is unscaled)
FATROP_OBJECTIVE_SCALE = 1e-4


def fatrop_objective_factor(start_w_m2ps2: float, reference_w_m2ps2: float) -> float:
    """fatrop: the factor on ``FATROP_OBJECTIVE_SCALE`` for a plan from ``start_w_m2ps2``:
    reference / w below the reference, else 1 (``SolverSettings.fatrop_reference_w``)."""
    if reference_w_m2ps2 <= 0.0 or start_w_m2ps2 >= reference_w_m2ps2:
        return 1.0
    return reference_w_m2ps2 / start_w_m2ps2


@dataclass(frozen=True)
class SolverSettings:
    """Which NLP back end solves (12), and how."""

    backend: str = "ipopt"
    """``ipopt``: plain IPOPT with its defaults (the paper's baseline, MUMPS instead of MA57);
    ``ipopt-tuned``: IPOPT with tol 1e-6, adaptive barrier strategy and warm-start multipliers;
    ``fatrop``: CasADi's structure-exploiting interior-point solver on the stage-wise layout."""
    tol: float | None = None
    """Convergence tolerance (None: the back end's choice, 1e-8 for fatrop)."""
    max_iter: int = 300
    """Iteration limit."""
    warm_start: bool = True
    """Start from the previous plan's primal solution (and its multipliers where the back end
    uses them) instead of the initialisation (13)."""
    rescue: bool = True
    """fatrop only: when the first attempt has not converged within ``first_max_iter``
    iterations, solve again from the same start with a larger initial barrier parameter
    (``rescue_mu_init``). A few plans (the right turn at s = 28 m) stall fatrop's default
    barrier at its iteration limit, and even plain IPOPT fails there from the initialisation."""
    first_max_iter: int = 100
    """fatrop with ``rescue``: the first attempt's iteration limit (converged plans of the four
    scenarios take at most about 80 from a warm start)."""
    rescue_mu_init: float = 0.1
    """fatrop with ``rescue`` by fatrop: the second attempt's initial barrier parameter."""
    rescue_backend: str = "fatrop"
    """fatrop with ``rescue``: who makes the second attempt. ``fatrop``: fatrop again from the
    same start, with ``rescue_mu_init`` and ``rescue_balance``. ``ipopt``: plain IPOPT (its
    defaults, as the ``ipopt`` back end) from the first attempt's last iterate, with a small
    initial barrier (``POLISH_IPOPT_OPTIONS``), so that it finishes from that point instead of
    starting over, within ``first_max_iter`` iterations: fatrop's plans then fail where plain
    IPOPT's do (in process), but a rescue takes longer in real time, where the paper's right
    turn then misses its plan at s = 28 m. fatrop stalls on plans that need mu > mu_hat with
    a feasible iterate and duals it does not converge; IPOPT finishes from there in 18-35
    iterations (docs/controller.md, solver back ends)."""
    rescue_balance: bool = True
    """fatrop with ``rescue``, the paper's problem (not the best-effort one): where the first
    attempt stopped with the friction slack's term c_mu (mu - mu_hat)^2 above the sum of w
    (a plan that needs mu > mu_hat: the term is 1e10 dmu^2, 1.2e7 at mu = 1.105 against a sum
    of w of about 2e4), the rescue's objective is scaled down by the ratio of the two
    (``objective_balance``), so that its scaled objective is about as large as a plan's at
    mu_hat. A plan so rescued whose own ratio is more than 10x nearer 1 than the one used is
    solved once more from its own point at its own scale (a third attempt): a small scale
    leaves the sum of w resolved to only about 1e-2 relative. The same NLP, only its scale;
    False: the rescue at the first attempt's scale (docs/controller.md, solver back ends)."""
    best_effort: bool = True
    """Build (12) a second time with soft drivable-area bounds (12c) (an L1 slack per node and
    side, weight ``PlannerParams.c_bound``) and solve that one, instead of the paper's, when the
    start state already violates (12c): at node 0, or at node 1, which forward Euler fixes
    from the start. (12) is then infeasible whatever mu; every other plan is the paper's."""
    friction_offset: bool = True
    """Solve for the friction slack as its offset from mu_hat, mu = mu_hat + dmu (the same NLP
    (12), another variable): c_mu (mu - mu_hat)^2 with c_mu = 1e10 has a gradient of
    2 c_mu ulp(mu) = 4.4e-6 per unit in the last place of mu near 1.07, more than IPOPT's
    tolerance allows, while dmu ~ 1e-7 carries its own 16 digits. False: mu itself."""
    fatrop_reference_w: float = 250.0
    """fatrop only, m^2/s^2: a plan that starts below this w has its scaled objective
    multiplied by reference / w (``fatrop_objective_factor``), so that it stays as large as
    at 57 km/h. An interior point stops off its active bounds by about mu / lambda, and the
    objective's error that leaves is about the same in absolute terms on every plan: relative
    to the objective, which is about the sum of w over the nodes, it grows as 1 / w, to 8e-6
    at w = 10 with the scale alone (docs/controller.md, solver back ends). Plans from w at or
    above the reference, and best-effort plans, are the same bits as without it; 0 turns it
    off."""
    jit: bool | None = None
    """Compile the NLP's functions (objective, constraints, their derivatives) to C with -O3.
    None: for fatrop, when ccache and a C compiler are found (the first build compiles for
    about 30 s, later builds take the objects from ccache in under a second; without ccache
    every ECU start would compile). IPOPT spends about 10 % of its time in these functions,
    fatrop about 40 %."""


def interpolate(x: float, xp: list[float], fp: list[float]) -> float:
    """``np.interp(x, xp, fp)`` for one Python float ``x`` on increasing ``xp`` (lists of two
    or more floats), with numpy's own arithmetic (numpy/_core/src/multiarray/compiled_base.c):
    the same bits, without numpy's call overhead (~2 us)."""
    if x != x:  # NaN
        return x
    if x > xp[-1]:
        return fp[-1]
    if x < xp[0]:
        return fp[0]
    j = bisect.bisect_right(xp, x) - 1  # xp[j] <= x < xp[j + 1]
    if j == len(xp) - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    value = slope * (x - xp[j]) + fp[j]
    if value != value:  # nan in one direction: try the other
        value = slope * (x - xp[j + 1]) + fp[j + 1]
        if value != value and fp[j] == fp[j + 1]:
            value = fp[j]
    return value


def particle_rhs(params: PlannerParams, x, u, kappa):
    """d[e, sigma, w]/ds and dt/ds of the particle model (7)-(8); works on casadi and floats."""
    e, sigma, w = x[0], x[1], x[2]
    av, a_perp = u[0], u[1]
    cos_s = ca.cos(sigma) if not isinstance(sigma, float) else math.cos(sigma)
    tan_s = ca.tan(sigma) if not isinstance(sigma, float) else math.tan(sigma)
    f = 1 - kappa * e
    de = f * tan_s
    dsigma = f * a_perp / (w * cos_s) - kappa
    dw = 2 * f * (av - params.kd_per_m * w) / cos_s
    return de, dsigma, dw


@dataclass
class Plan:
    """One solved plan over [start_s, start_s + horizon]."""

    plan_id: int
    start_s_m: float
    s_nodes: np.ndarray
    """Distances of the N + 1 nodes."""
    e: np.ndarray
    sigma: np.ndarray
    w: np.ndarray
    av: np.ndarray
    """Longitudinal acceleration per interval (N values, piecewise constant)."""
    a_perp: np.ndarray
    """Lateral acceleration per interval (N values)."""
    mu: float
    objective: float
    status: str
    success: bool
    iterations: int
    solve_s: float
    """Measured wall time of the solve (reported, never used to decide inside the maths)."""
    max_violation: float = 0.0
    """Largest violation of any constraint or bound at the returned iterate."""
    attempts: int = 1
    """Solver runs it took (2: fatrop's rescue attempt, 3: and its solve at its own scale,
    ``SolverSettings.rescue_balance``; iterations and solve_s count them all; 0: not solved,
    its start outside the particle model)."""
    start_state: np.ndarray = field(default_factory=lambda: np.zeros(N_X))
    emin: np.ndarray | None = None
    emax: np.ndarray | None = None
    kappa: np.ndarray | None = None
    """Road curvature at the nodes (None: a straight braking plan's 0)."""
    best_effort: bool = False
    """Solved as the best-effort problem (soft (12c)) because the start violated (12c)."""
    bound_violation_m: float = 0.0
    """Largest violation of (12c) by e over nodes 1..N (0 for a plan of the hard problem)."""
    # kept for warm starts
    primal: np.ndarray | None = None
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None

    # A plan is not changed once made: what the 1 ms steps read of it (the reference, the
    # monitor's lists) is made into Python floats once, on first use (functools.cached_property
    # keeps it in the instance).
    @cached_property
    def end_s_m(self) -> float:
        return float(self.s_nodes[-1])

    @cached_property
    def _reference_lists(self) -> tuple[list, list, list, list, float, float, int]:
        """s at the nodes, sigma at the nodes, av and a_perp per interval, the node spacing,
        the start and the last interval's index, as Python floats."""
        s_nodes = np.asarray(self.s_nodes, dtype=float).tolist()
        return (s_nodes, np.asarray(self.sigma, dtype=float).tolist(),
                np.asarray(self.av, dtype=float).tolist(),
                np.asarray(self.a_perp, dtype=float).tolist(), s_nodes[1] - s_nodes[0],
                float(self.start_s_m), len(self.av) - 1)

    def prepare_lookups(self) -> "Plan":
        """Make the lists cached from the plan's fields now. They are otherwise made on first
        use, in the 1 ms step that takes the plan (about 0.1 ms of numpy there): a planner
        worker makes them before it hands the plan over (``ecu.execution``), and a plan sent
        from a planner process brings them along in its pickle. The same values either way."""
        for name in _PLAN_CACHES:
            getattr(self, name)
        return self

    def interval_index(self, s_m: float) -> int:
        _, _, _, _, ds, start, last = self._reference_lists
        return int(min(max((s_m - start) // ds, 0), last))

    def reference_at(self, s_m: float) -> tuple[float, float, float]:
        """(av, a_perp, sigma) at ``s_m``: inputs piecewise constant, sigma interpolated (as
        ``np.interp`` does it, to the bit, on Python floats)."""
        s_nodes, sigma, av, a_perp, ds, start, last = self._reference_lists
        i = int(min(max((s_m - start) // ds, 0), last))
        return av[i], a_perp[i], interpolate(s_m, s_nodes, sigma)

    @cached_property
    def _node_values(self) -> tuple[list, list, list, list]:
        """e, sigma, w and the elapsed time (7) at the nodes as Python lists, made once: the
        plan monitor reads them every 1 ms step. The time is dt/ds of (7) integrated like
        (12b), forward Euler over the nodes."""
        kappa = np.zeros(len(self.s_nodes)) if self.kappa is None else self.kappa
        f = 1.0 - kappa * self.e
        v = np.sqrt(np.maximum(self.w, 1e-6))
        dt = np.diff(self.s_nodes) * f[:-1] / (v[:-1] * np.cos(self.sigma[:-1]))
        times = np.concatenate(([0.0], np.cumsum(dt)))
        return self.e.tolist(), self.sigma.tolist(), self.w.tolist(), times.tolist()

    def _node_lists(self) -> tuple[list, list, list, list]:
        return self._node_values

    @cached_property
    def _grid(self) -> tuple[float, float, float, int]:
        """The start, the node spacing, the last node's index (as a float) and the last
        interval's index."""
        n = len(self.s_nodes)
        return float(self.start_s_m), float(self.s_nodes[1] - self.s_nodes[0]), n - 1.0, n - 2

    def _between(self, s_m: float) -> tuple[int, float]:
        """The node interval holding ``s_m`` (clamped to the plan) and the fraction into it:
        x = min(max((s - start) / ds, 0), N), written as conditional expressions (the same
        values, -0.0 and NaN included, without two calls)."""
        start, ds, last_node, last_interval = self._grid
        x = (s_m - start) / ds
        x = 0.0 if x < 0.0 else x
        x = last_node if last_node < x else x
        i = int(x)
        i = last_interval if last_interval < i else i
        return i, x - i

    @cached_property
    def _bounds_values(self) -> tuple[list, list] | None:
        if self.emin is None or self.emax is None:
            return None
        return (np.asarray(self.emin, dtype=float).tolist(),
                np.asarray(self.emax, dtype=float).tolist())

    def bounds_lists(self) -> tuple[list, list] | None:
        """emin and emax at the nodes as Python lists (None: a braking plan has none)."""
        return self._bounds_values

    def state_at(self, s_m: float) -> tuple[float, float, float]:
        """(e, sigma, w) of the plan at ``s_m``, interpolated between the nodes."""
        e, sigma, w, _ = self._node_lists()
        i, a = self._between(s_m)
        return (e[i] + a * (e[i + 1] - e[i]), sigma[i] + a * (sigma[i + 1] - sigma[i]),
                w[i] + a * (w[i + 1] - w[i]))

    def elapsed_s_at(self, s_m: float) -> float:
        """Time the planned particle takes from the start to ``s_m`` ((7), see
        ``_node_lists``), interpolated between the nodes."""
        times = self._node_lists()[3]
        i, a = self._between(s_m)
        return times[i] + a * (times[i + 1] - times[i])


def braking_plan(start_s_m: float, speed_mps: float, params: PlannerParams, plan_id: int = 0,
                 status: str = "braking") -> Plan:
    """Straight-line maximum braking along the path: av = -mu_hat g, a_perp = 0, sigma = 0."""
    n = params.n_intervals
    s_nodes = start_s_m + params.ds_m * np.arange(n + 1)
    decel = params.mu_hat * params.gravity_mps2
    w = np.maximum(speed_mps**2 - 2 * decel * (s_nodes - start_s_m), 0.0)
    return Plan(plan_id=plan_id, start_s_m=start_s_m, s_nodes=s_nodes, e=np.zeros(n + 1),
                sigma=np.zeros(n + 1), w=w, av=np.full(n, -decel), a_perp=np.zeros(n),
                mu=params.mu_hat, objective=float("nan"), status=status, success=True,
                iterations=0, solve_s=0.0)


def outside_particle_model(state: np.ndarray) -> bool:
    """Whether [e, sigma, w] is outside the particle model (8): |sigma| >= pi/2, where tan
    sigma and 1 / cos sigma are undefined, or a value that is not finite."""
    return not np.all(np.isfinite(state)) or abs(float(state[1])) >= math.pi / 2


_PLAN_CACHES = tuple(name for name, value in vars(Plan).items()
                     if isinstance(value, cached_property))
"""The names of what a plan caches from its own fields (``Plan.prepare_lookups``)."""


def predict_start_state(params: PlannerParams, plan: Plan, kappa_of_s, s_now: float,
                        state_now: np.ndarray, s_target: float, step_m: float = 0.1
                        ) -> np.ndarray:
    """Integrate (8) from the current [e, sigma, w] at ``s_now`` to ``s_target`` with the
    inputs of ``plan`` (forward Euler in small steps). On Python floats: the same operations
    as numpy's element-wise x + ds dx, a sixth of the time (a test compares the bits).

    A car that stops on the way (w would reach 0 within a step) never reaches ``s_target``:
    its state at the start of that step is returned with w = 0, so that the schedule hands
    over to straight braking. (8) has a_perp / w in dsigma / ds: stepping on at w ~ 0 turned
    sigma by hundreds of radians (docs/controller.md, the replanning schedule)."""
    e, sigma, w = (float(v) for v in np.asarray(state_now, dtype=float).ravel())
    s = s_now
    while s < s_target - 1e-9:
        ds = min(step_m, s_target - s)
        av, a_perp, _ = plan.reference_at(s)
        de, dsig, dw = particle_rhs(params, (e, sigma, max(w, 1e-3)), (av, a_perp),
                                    kappa_of_s(s))
        w_next = w + ds * dw
        if w_next <= 0.0:  # it stops within this step: e, sigma barely move there
            return np.array([e, sigma, 0.0])
        e, sigma, w = e + ds * de, sigma + ds * dsig, w_next
        s += ds
    return np.array([e, sigma, w])


class SolverCall:
    """One nlpsol evaluated in place (``bus_tools.host.compiler.in_place_evaluator``): the
    arguments copied into arrays made once, the results read from arrays made once. The dict
    call ``solver(**args)`` converts its eight arguments to DM and its six results back, about
    0.45 ms a plan beside fatrop's 10 (docs/controller.md, the back ends); the same inputs
    give the same bits either way (a test). An argument left out takes the solver's default,
    as in the dict call. Not for two threads at once: the buffer has one memory object
    (``MotionPlanner`` keeps one per thread)."""

    def __init__(self, solver: ca.Function) -> None:
        self.solver = solver
        self.names_in = solver.name_in()
        self.names_out = solver.name_out()
        self._defaults = [solver.default_in(i) for i in range(solver.n_in())]
        self._in = [np.zeros(solver.nnz_in(i)) for i in range(solver.n_in())]
        self._out = [np.zeros(solver.nnz_out(i)) for i in range(solver.n_out())]
        self._evaluate, self._buffer = in_place_evaluator(solver, self._in, self._out)

    def __call__(self, **args) -> dict[str, np.ndarray]:
        """The results by name (new arrays), as ``solver(**args)`` gives them as DM."""
        unknown = set(args) - set(self.names_in)
        if unknown:
            raise ValueError(f"solver arguments {sorted(unknown)}: expected some of "
                             f"{self.names_in}")
        for name, memory, default in zip(self.names_in, self._in, self._defaults):
            value = args.get(name)
            if value is None:
                memory.fill(default)
            else:
                memory[:] = np.ravel(value)
        self._evaluate()
        return {name: memory.copy() for name, memory in zip(self.names_out, self._out)}

    def stats(self) -> dict:
        """The solver's statistics of the last call (the buffer has its own memory object:
        ``solver.stats()`` would not see this call)."""
        return self._buffer.stats()


@dataclass
class _Nlp:
    """One build of (12): the paper's problem or its best-effort variant, with its layout."""

    soft: bool
    solver: ca.Function
    rescue_solver: ca.Function | None
    nz: int
    lbg: np.ndarray
    ubg: np.ndarray
    g_per_stage: int
    ix_all: np.ndarray
    """Indices of [e, sigma, w] (and fatrop's per-stage mu) at the N + 1 nodes."""
    ix: np.ndarray
    iu: np.ndarray
    imu: np.ndarray
    islack: np.ndarray | None
    """Soft: indices of (sl_i, sh_i) at the N + 1 nodes."""
    iu_slack: np.ndarray | None
    """Soft with fatrop: the controls that carry the next node's slacks."""
    objective_scale: float
    objective_function: ca.Function


class MotionPlanner:
    """The NLP (12), built once; ``solve`` returns a ``Plan``."""

    def __init__(self, params: PlannerParams = PlannerParams(),
                 settings: SolverSettings = SolverSettings(), *,
                 ipopt_options: dict | None = None) -> None:
        """``ipopt_options``: IPOPT options beside the back end's own (the rescue's polisher,
        ``SolverSettings.rescue_backend``)."""
        self.params = params
        self.settings = settings
        self._ipopt_options = dict(ipopt_options or {})
        self._build()
        self._next_id = 1

    # -- construction -------------------------------------------------------------------------
    def _build(self) -> None:
        backend = self.settings.backend
        if backend not in BACKENDS:
            raise ValueError(f"unknown planner backend {backend!r}: expected one of "
                             f"{', '.join(BACKENDS)}")
        # the same plans to the bit in a shell, a sweep's worker and any cluster
        # (bus_tools.host.blas)
        single_threaded_casadi_blas()
        # fatrop needs the stage-wise layout [x0, u0, ..., xN] with every variable in a stage:
        # mu becomes a 4th state with mu_{i+1} = mu_i (the same NLP, written stage by stage)
        self._mu_per_stage = backend == "fatrop"
        self._mu_offset = self.params.mu_hat if self.settings.friction_offset else 0.0
        compiler = self._jit_compiler()
        self.jit = compiler is not None
        self._rescue_attempt = self._mu_per_stage and self.settings.rescue
        if self.settings.rescue_backend not in RESCUE_BACKENDS:
            raise ValueError(f"rescue backend {self.settings.rescue_backend!r}: expected one "
                             f"of {', '.join(RESCUE_BACKENDS)}")
        # rescue_backend "ipopt": plain IPOPT's own planner, which finishes from fatrop's point
        # within as many iterations as fatrop's first attempt had (a bounded rescue)
        self._polisher = (MotionPlanner(self.params, replace(
                              self.settings, backend="ipopt", jit=False,
                              max_iter=self.settings.first_max_iter),
                              ipopt_options=POLISH_IPOPT_OPTIONS)
                          if self._rescue_attempt and self.settings.rescue_backend == "ipopt"
                          else None)
        self._first_max_iter = (self.settings.first_max_iter if self._rescue_attempt
                                else self.settings.max_iter)
        hard = self._build_nlp(False, compiler)
        self._hard = hard
        self._soft = self._build_nlp(True, compiler) if self.settings.best_effort else None
        # the paper's problem, by the names the rest of the planner uses
        self.solver, self._rescue_solver = hard.solver, hard.rescue_solver
        self.objective_function = hard.objective_function
        self._nz, self._lbg, self._ubg = hard.nz, hard.lbg, hard.ubg
        self._g_per_stage = hard.g_per_stage
        self._objective_scale = hard.objective_scale
        self._ix_all, self._ix, self._iu, self._imu = hard.ix_all, hard.ix, hard.iu, hard.imu
        # a SolverCall has one memory object: one per thread and solver, made at first use (a
        # Dask worker with several threads shares this planner between its runs)
        self._thread_calls = threading.local()

    def _build_nlp(self, soft: bool, compiler: str | None) -> "_Nlp":
        """(12) as a parametric nlpsol. ``soft``: the best-effort variant, where (12c) becomes
        e_i + sl_i >= emin_i, e_i - sh_i <= emax_i with sl, sh >= 0 and c_bound (sl + sh) in
        the objective (an exact penalty: with c_bound above the bounds' multipliers, a problem
        that has a solution within (12c) gets that one, with zero slack)."""
        p = self.params
        n = p.n_intervals
        ds = p.ds_m
        g = p.gravity_mps2
        per_stage = self._mu_per_stage
        # fatrop: the slacks of node i are states of stage i (sl_{i+1} = vl_i, vl_i a control),
        # so that every constraint stays within one stage; IPOPT: two vectors after mu
        soft_states = 2 if soft and per_stage else 0
        nxs = (N_X + 1 if per_stage else N_X) + soft_states
        nus = N_U + soft_states
        xs = [ca.SX.sym(f"x{i}", nxs) for i in range(n + 1)]
        us = [ca.SX.sym(f"u{i}", nus) for i in range(n)]
        mu_single = None if per_stage else ca.SX.sym("mu")
        par_x0 = ca.SX.sym("x_start", N_X)  # only used by the (redundant) bounds, kept for clarity
        par_kappa = ca.SX.sym("kappa", n + 1)
        par_emin = ca.SX.sym("emin", n + 1)
        par_emax = ca.SX.sym("emax", n + 1)
        if soft and not per_stage:
            sl_vec, sh_vec = ca.SX.sym("sl", n + 1), ca.SX.sym("sh", n + 1)
            slacks = [(sl_vec[i], sh_vec[i]) for i in range(n + 1)]
        elif soft:
            slacks = [(xs[i][N_X + 1], xs[i][N_X + 2]) for i in range(n + 1)]

        def slack_of(i):  # the decision variable: mu, or dmu = mu - mu_hat
            return xs[i][N_X] if per_stage else mu_single

        def mu_of(i):
            return slack_of(i) + p.mu_hat if self.settings.friction_offset else slack_of(i)

        objective = 0
        left_margin = p.e_margin_m if p.road_margin_m is None else p.road_margin_m
        for i in range(n + 1):
            e_i, w_i = xs[i][0], xs[i][2]
            p_left = ca.fmax(e_i - par_emax[i] + left_margin, 0)               # (10a)
            p_right = ca.fmax(par_emin[i] - e_i + p.e_margin_m, 0)             # (10b)
            objective += w_i + p.c_e * p_left**2 + p.c_e * p_right**2
        friction_excess = slack_of(0) if self.settings.friction_offset else mu_of(0) - p.mu_hat
        objective += p.c_mu * friction_excess ** 2  # (11), once, not inside the sum
        if soft:
            objective += p.c_bound * sum(lo + hi for lo, hi in slacks)

        def soft_bounds(i):  # (12c) with slacks: e_i + sl_i >= emin_i, e_i - sh_i <= emax_i
            lo, hi = slacks[i]
            return ca.vertcat(xs[i][0] + lo - par_emin[i], xs[i][0] - hi - par_emax[i])

        constraints, lbg, ubg, equality = [], [], [], []
        for i in range(n):
            de, dsig, dw = particle_rhs(p, xs[i][:N_X], us[i], par_kappa[i])
            gap = xs[i + 1][:N_X] - xs[i][:N_X] - ds * ca.vertcat(de, dsig, dw)      # (12b)
            if per_stage:
                gap = ca.vertcat(gap, xs[i + 1][N_X] - xs[i][N_X])
            if soft_states:
                gap = ca.vertcat(gap, xs[i + 1][N_X + 1:] - us[i][N_U:])
            constraints.append(gap)
            lbg += [0.0] * nxs
            ubg += [0.0] * nxs
            equality += [True] * nxs
            av, a_perp, mu = us[i][0], us[i][1], mu_of(i)
            root = ca.sqrt(ca.fmax((mu * g) ** 2 - (p.k * a_perp) ** 2, 1e-9))
            constraints.append(ca.vertcat(
                av - root,                 # (12d) <= 0
                av + root,                 # (12e) >= 0
                av + mu * g,               # (12f) >= 0
                p.k * a_perp - mu * g,     # (12f) <= 0
                p.k * a_perp + mu * g,     # (12f) >= 0
            ))
            lbg += [-ca.inf, 0.0, 0.0, -ca.inf, 0.0]
            ubg += [0.0, ca.inf, ca.inf, 0.0, ca.inf]
            equality += [False] * 5
            if soft:
                constraints.append(soft_bounds(i))
                lbg += [0.0, -ca.inf]
                ubg += [ca.inf, 0.0]
                equality += [False] * 2
        if soft:
            constraints.append(soft_bounds(n))
            lbg += [0.0, -ca.inf]
            ubg += [ca.inf, 0.0]
            equality += [False] * 2

        blocks = []
        for i in range(n):
            blocks += [xs[i], us[i]]
        blocks += [xs[n]] if per_stage else [xs[n], mu_single]
        if soft and not per_stage:
            blocks += [sl_vec, sh_vec]
        z = ca.vertcat(*blocks)
        objective_scale = FATROP_OBJECTIVE_SCALE if per_stage else 1.0
        if per_stage:
            # a factor of its own after the constant scale: at 1 the same bits as without it
            par_factor = ca.SX.sym("objective_factor")
            params_vec = ca.vertcat(par_x0, par_kappa, par_emin, par_emax, par_factor)
            scaled_objective = objective * objective_scale * par_factor
        else:
            params_vec = ca.vertcat(par_x0, par_kappa, par_emin, par_emax)
            scaled_objective = objective * objective_scale
        nlp = {"x": z, "f": scaled_objective, "g": ca.vertcat(*constraints), "p": params_vec}
        plugin = "fatrop" if per_stage else "ipopt"
        options = self._solver_options(equality)
        if per_stage:
            options["fatrop"]["max_iter"] = self._first_max_iter
        if soft and per_stage:
            # the slacks' multipliers (c_bound, scaled: 100) hold fatrop's scaled dual
            # infeasibility near 5e-5 once a best-effort plan has converged (a start 0.2 m
            # off the road: 402 iterations unconverged, at 1e-4: 51, the same plan as IPOPT's)
            options["fatrop"]["tol_acceptable"] = 1e-4
        if soft and not per_stage:
            # IPOPT scales an objective whose gradient exceeds 100 at the start (c_bound's is
            # 1e6) by 100 / 1e6, and then stops where the paper's objective has converged to
            # only ~1e-5; (12) itself is not scaled: neither is its best-effort form
            options["ipopt"]["nlp_scaling_method"] = "none"
        name = "motion_planner_soft" if soft else "motion_planner"
        solver = self._nlpsol(plugin, nlp, options, compiler, name)
        rescue_solver = None
        if self._rescue_attempt and self._polisher is None:
            rescue = self._solver_options(equality)
            rescue["fatrop"]["mu_init"] = self.settings.rescue_mu_init
            rescue["fatrop"]["tol_acceptable"] = options["fatrop"]["tol_acceptable"]
            rescue_solver = self._nlpsol(plugin, nlp, rescue, compiler, name)
        # indices into z
        nz = z.numel()
        stride = nxs + nus
        ix_all = np.array([[i * stride + j for j in range(nxs)] for i in range(n + 1)])
        iu = np.array([[i * stride + nxs + j for j in range(nus)] for i in range(n)])
        if per_stage:
            imu = ix_all[:, N_X]
            isl = ix_all[:, N_X + 1:N_X + 3] if soft else None
        else:
            imu = np.array([n * stride + nxs])
            isl = (imu[0] + 1 + np.array([[i, n + 1 + i] for i in range(n + 1)])
                   if soft else None)
        return _Nlp(soft=soft, solver=solver, rescue_solver=rescue_solver, nz=nz,
                    lbg=np.array(lbg), ubg=np.array(ubg),
                    g_per_stage=nxs + 5 + (2 if soft else 0),
                    ix_all=ix_all[:, :nxs - soft_states], ix=ix_all[:, :N_X],
                    iu=iu[:, :N_U], imu=imu, islack=isl, iu_slack=iu[:, N_U:] if soft_states
                    else None, objective_scale=objective_scale,
                    objective_function=ca.Function("objective", [z, params_vec], [objective]))

    @staticmethod
    def _nlpsol(plugin: str, nlp: dict, options: dict, compiler: str | None,
                name: str = "motion_planner") -> ca.Function:
        if compiler is None:
            return ca.nlpsol(name, plugin, nlp, options)
        with jit_directory() as directory:
            # the directory goes with its files right after loading (cleanup off: casadi
            # would try again at exit); the loaded library stays mapped
            options = {**options, "jit": True, "compiler": "shell",
                       "jit_name": name.replace("motion", "moose"), "jit_temp_suffix": False,
                       "jit_cleanup": False,
                       "jit_options": {"compiler": compiler, "flags": list(JIT_FLAGS),
                                       "directory": directory + os.sep, "cleanup": False,
                                       "verbose": False}}
            started = time.perf_counter()
            solver = ca.nlpsol(name, plugin, nlp, options)
            log.info("planner (%s) compiled with %s in %.1f s", plugin, compiler,
                     time.perf_counter() - started)
            return solver

    def _jit_compiler(self) -> str | None:
        jit = self.settings.jit
        if jit is False or (jit is None and self.settings.backend != "fatrop"):
            return None
        compiler = jit_compiler(require_ccache=jit is None)
        if compiler is None and jit:
            raise ValueError("planner jit requested but no C compiler found (gcc, $CC or cc), "
                             f"or ${NO_COMPILE_ENV} is set")
        return compiler

    def _solver_options(self, equality: list[bool]) -> dict:
        st = self.settings
        if st.backend == "fatrop":
            return {"structure_detection": "auto", "equality": equality, "expand": True,
                    "print_time": False, "error_on_fail": False,
                    # the dual infeasibility of the scaled problem stalls near 1e-7 (the c_mu
                    # curvature) once the objective has converged: accept after 3 iterations at
                    # 1e-6 instead of fatrop's default 15 (the same objectives, 50 -> 40
                    # iterations median over the bench's plans)
                    "fatrop": {"print_level": 0, "tol": st.tol if st.tol else 1e-8,
                               "mu_init": 1e-3, "max_iter": st.max_iter,
                               "acceptable_iter": 3, "tol_acceptable": 1e-6}}
        ipopt = {"print_level": 0, "max_iter": st.max_iter, "sb": "yes",
                 "linear_solver": "mumps"}
        if st.backend == "ipopt-tuned":
            ipopt.update({"tol": st.tol if st.tol else 1e-6, "mu_strategy": "adaptive"})
            if st.warm_start:
                ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
                              "warm_start_mult_bound_push": 1e-6, "mu_init": 1e-3})
        ipopt.update(self._ipopt_options)
        return {"ipopt": ipopt, "print_time": False, "error_on_fail": False}

    def warm_up(self) -> None:
        """Solve one throw-away problem: the first call of a solver pays one-off set-up costs
        that a real-time first plan must not."""
        n = self.params.n_intervals
        self.solve(0.0, np.array([0.0, 0.0, 400.0]), np.zeros(n + 1), np.full(n + 1, -2.5),
                   np.full(n + 1, 2.5))
        self._next_id = 1
        if self._polisher is not None:  # fatrop converged there: IPOPT's first call apart
            self._polisher.warm_up()

    # -- one plan ------------------------------------------------------------------------------
    def node_positions(self, start_s_m: float) -> np.ndarray:
        return start_s_m + self.params.ds_m * np.arange(self.params.n_intervals + 1)

    def initial_guess(self, start_state: np.ndarray, emin: np.ndarray, emax: np.ndarray,
                      nlp: _Nlp | None = None) -> np.ndarray:
        """Initialisation (13): w_i = v_s^2, e_i mid-way between the bounds, the rest 0."""
        nlp = nlp or self._hard
        z = np.zeros(nlp.nz)
        z[nlp.ix[:, 0]] = 0.5 * (emin + emax)
        z[nlp.ix[:, 2]] = max(start_state[2], self.params.w_min_m2ps2)
        z[nlp.ix[0]] = start_state
        z[nlp.imu] = self.params.mu_hat - self._mu_offset
        return z

    def _shifted(self, previous: Plan, start_s_m: float, vector: np.ndarray,
                 nlp: _Nlp | None = None) -> np.ndarray:
        """A previous solution (primal or multipliers of z) moved onto the new node grid."""
        nlp = nlp or self._hard
        old_s = previous.s_nodes
        new_s = self.node_positions(start_s_m)
        out = np.array(vector, dtype=float)
        for j in range(nlp.ix_all.shape[1]):
            out[nlp.ix_all[:, j]] = np.interp(new_s, old_s, vector[nlp.ix_all[:, j]])
        mid_old = old_s[:-1]
        mid_new = new_s[:-1]
        for j in range(N_U):
            out[nlp.iu[:, j]] = np.interp(mid_new, mid_old, vector[nlp.iu[:, j]])
        if nlp.islack is not None:
            for j in range(2):
                out[nlp.islack[:, j]] = np.interp(new_s, old_s, vector[nlp.islack[:, j]])
        return out

    def _shifted_g(self, previous: Plan, start_s_m: float) -> np.ndarray:
        n = self.params.n_intervals
        per = self._g_per_stage
        lam = previous.lam_g.reshape(n, per)
        old_mid = previous.s_nodes[:-1]
        new_mid = self.node_positions(start_s_m)[:-1]
        out = np.empty_like(lam)
        for j in range(per):
            out[:, j] = np.interp(new_mid, old_mid, lam[:, j])
        return out.ravel()

    def _primal_from_plan(self, nlp: _Nlp, previous: Plan, start_s_m: float) -> np.ndarray:
        """A previous plan of the other layout (paper <-> best effort) as a primal guess."""
        new_s = self.node_positions(start_s_m)
        z = np.zeros(nlp.nz)
        for j, values in enumerate((previous.e, previous.sigma, previous.w)):
            z[nlp.ix[:, j]] = np.interp(new_s, previous.s_nodes, values)
        for j, values in enumerate((previous.av, previous.a_perp)):
            z[nlp.iu[:, j]] = np.interp(new_s[:-1], previous.s_nodes[:-1], values)
        z[nlp.imu] = previous.mu - self._mu_offset
        return z

    def start_violation_m(self, start_state: np.ndarray, kappa: np.ndarray, emin: np.ndarray,
                          emax: np.ndarray) -> float:
        """How far the start puts e outside (12c): at node 0, or at node 1, which forward Euler
        (12b) fixes from the start alone, e_1 = e_0 + ds (1 - kappa_0 e_0) tan(sigma_0). A
        positive value: (12) has no solution, whatever mu. inf: a start outside the particle
        model (``outside_particle_model``)."""
        if outside_particle_model(start_state):
            return math.inf
        e0, sigma0 = float(start_state[0]), float(start_state[1])
        e1 = e0 + self.params.ds_m * (1.0 - float(kappa[0]) * e0) * math.tan(sigma0)
        return max(0.0, float(emin[0]) - e0, e0 - float(emax[0]), float(emin[1]) - e1,
                   e1 - float(emax[1]))

    def solve(self, start_s_m: float, start_state: np.ndarray, kappa: np.ndarray,
              emin: np.ndarray, emax: np.ndarray, previous: Plan | None = None,
              best_effort: bool | None = None, guess: Plan | None = None) -> Plan:
        """Solve (12) from ``start_state`` = [e, sigma, w] at ``start_s_m``; ``kappa``, ``emin``,
        ``emax`` at the N + 1 nodes. Warm-started from ``previous`` when given and allowed.
        With ``SolverSettings.best_effort`` and a start that already violates (12c)
        (``start_violation_m``), the best-effort problem is solved instead (``Plan.best_effort``);
        ``best_effort`` True/False chooses the problem regardless of the start. ``guess``: a
        plan from this start, of either layout, whose primal is the start point instead
        (the rescue's polisher)."""
        p = self.params
        start_state = np.asarray(start_state, dtype=float).copy()
        if outside_particle_model(start_state):
            return self._outside_model(start_s_m, start_state, kappa, emin, emax)
        start_state[2] = max(start_state[2], p.w_min_m2ps2)
        if best_effort is None:
            soft = self._soft is not None and \
                self.start_violation_m(start_state, kappa, emin, emax) > 0.0
        elif best_effort and self._soft is None:
            raise ValueError("best_effort=True needs SolverSettings(best_effort=True)")
        else:
            soft = best_effort
        nlp = self._soft if soft else self._hard
        lbx = np.full(nlp.nz, -np.inf)
        ubx = np.full(nlp.nz, np.inf)
        if not soft:
            lbx[nlp.ix[:, 0]] = emin                                            # (12c)
            ubx[nlp.ix[:, 0]] = emax
        sigma_low, sigma_high = p.sigma_min_rad, p.sigma_max_rad                # (12g)
        if p.heading_limit_rad is not None:
            limit = max(p.heading_limit_rad, abs(float(start_state[1])))
            sigma_low, sigma_high = max(sigma_low, -limit), min(sigma_high, limit)
        lbx[nlp.ix[:, 1]] = sigma_low
        ubx[nlp.ix[:, 1]] = sigma_high
        lbx[nlp.ix[:, 2]] = p.w_min_m2ps2
        ubx[nlp.iu[:, 0]] = 0.0                                                 # (12f) av <= 0
        lbx[nlp.imu] = -self._mu_offset                                         # mu >= 0
        if soft:
            lbx[nlp.islack] = 0.0                                               # sl, sh >= 0
            if nlp.iu_slack is not None:
                lbx[nlp.iu_slack] = 0.0
        lbx[nlp.ix[0]] = start_state                                            # (12b) x_0 = x_s
        ubx[nlp.ix[0]] = start_state
        # the start node is fixed: its e may lie outside [emin, emax] only if the car already is
        lbx[nlp.ix[0, 0]] = ubx[nlp.ix[0, 0]] = start_state[0]

        parameters = [start_state, kappa, emin, emax]
        objective_factor = 1.0
        if self._mu_per_stage:
            # not on the best-effort problem: its slacks' weight c_bound sets its scale there
            if not soft:
                objective_factor = fatrop_objective_factor(float(start_state[2]),
                                                           self.settings.fatrop_reference_w)
            parameters.append([objective_factor])
        args = {"lbx": lbx, "ubx": ubx, "lbg": nlp.lbg, "ubg": nlp.ubg,
                "p": np.concatenate(parameters)}
        warm = previous is not None and previous.primal is not None and self.settings.warm_start
        if guess is not None:
            x0 = self._primal_from_plan(nlp, guess, start_s_m)
            x0[nlp.ix[0]] = start_state
            args["x0"] = np.clip(x0, lbx, ubx)
        elif warm and previous.best_effort == soft:
            x0 = self._shifted(previous, start_s_m, previous.primal, nlp)
            x0[nlp.ix[0]] = start_state
            args["x0"] = np.clip(x0, lbx, ubx)
            if previous.lam_x is not None and not self._mu_per_stage and not soft:
                args["lam_x0"] = self._shifted(previous, start_s_m, previous.lam_x)
                args["lam_g0"] = self._shifted_g(previous, start_s_m)
        elif warm:
            x0 = self._primal_from_plan(nlp, previous, start_s_m)
            x0[nlp.ix[0]] = start_state
            args["x0"] = np.clip(x0, lbx, ubx)
        else:
            args["x0"] = self.initial_guess(start_state, emin, emax, nlp)
        if soft:  # slacks consistent with the guess
            x0 = args["x0"]
            e_guess = x0[nlp.ix[:, 0]]
            x0[nlp.islack[:, 0]] = np.maximum(emin - e_guess, 0.0)
            x0[nlp.islack[:, 1]] = np.maximum(e_guess - emax, 0.0)
            if nlp.iu_slack is not None:
                x0[nlp.iu_slack] = x0[nlp.islack[1:]]
            args["x0"] = np.clip(x0, lbx, ubx)

        sol, z, status, success, violation, iterations, solve_s = self._attempt(
            nlp.solver, args, lbx, ubx, self._first_max_iter, nlp)
        attempts = 1
        if not success and self._polisher is not None:
            return self._polished(start_s_m, start_state, kappa, emin, emax, soft, nlp, z,
                                  status, iterations, solve_s)
        if not success and nlp.rescue_solver is not None:
            balance = (self.objective_balance(z, nlp)
                       if self.settings.rescue_balance and not soft else 1.0)
            log.info("plan at s=%.2f: fatrop stopped after %d iterations (%s); rescue with "
                     "mu_init %g, objective x %.3g", start_s_m, iterations, status,
                     self.settings.rescue_mu_init, balance)
            total_iterations, total_s = iterations, solve_s
            sol, z, status, success, violation, iterations, solve_s = self._attempt(
                nlp.rescue_solver, self._with_factor(args, objective_factor * balance), lbx,
                ubx, self.settings.max_iter, nlp)
            total_iterations, total_s = total_iterations + iterations, total_s + solve_s
            attempts = 2
            own = self.objective_balance(z, nlp) if success and balance < 1.0 else balance
            if own > RESCUE_REBALANCE_RATIO * balance:
                # resolved at the small scale only to ~1e-2 in the sum of w: once more at its own
                third = self._with_factor(args, objective_factor * own)
                third["x0"] = np.clip(z, lbx, ubx)
                (third_sol, third_z, third_status, third_success, third_violation,
                 third_iterations, third_s) = self._attempt(
                    nlp.solver, third, lbx, ubx, self._first_max_iter, nlp)
                total_iterations, total_s = total_iterations + third_iterations, total_s + third_s
                attempts = 3
                if third_success:
                    sol, z, status, success, violation = (
                        third_sol, third_z, third_status, third_success, third_violation)
                    balance = own
            objective_factor *= balance
            iterations, solve_s = total_iterations, total_s
        e = z[nlp.ix[:, 0]]
        bound_violation = float(np.max(np.maximum(np.maximum(emin - e, e - emax), 0.0)[1:],
                                       initial=0.0)) if soft else 0.0
        plan = Plan(
            plan_id=self._next_id, start_s_m=start_s_m, s_nodes=self.node_positions(start_s_m),
            e=e, sigma=z[nlp.ix[:, 1]], w=z[nlp.ix[:, 2]],
            av=z[nlp.iu[:, 0]], a_perp=z[nlp.iu[:, 1]],
            mu=float(z[nlp.imu[0]]) + self._mu_offset,
            objective=float(sol["f"][0]) / nlp.objective_scale / objective_factor,
            status=status, success=success,
            iterations=iterations, solve_s=solve_s, max_violation=violation,
            attempts=attempts,
            start_state=start_state, emin=np.asarray(emin), emax=np.asarray(emax),
            kappa=np.asarray(kappa), best_effort=soft, bound_violation_m=bound_violation,
            primal=z, lam_x=sol["lam_x"], lam_g=sol["lam_g"])
        self._next_id += 1
        log.debug("plan %d at s=%.2f: %s in %.1f ms, %d it, mu=%.4f%s", plan.plan_id, start_s_m,
                  status, solve_s * 1e3, plan.iterations, plan.mu,
                  f", best effort: (12c) violated by {bound_violation:.3f} m" if soft else "")
        return plan

    def _polished(self, start_s_m: float, start_state: np.ndarray, kappa: np.ndarray,
                  emin: np.ndarray, emax: np.ndarray, soft: bool, nlp: "_Nlp", z: np.ndarray,
                  status: str, iterations: int, solve_s: float) -> Plan:
        """``rescue_backend = "ipopt"``: plain IPOPT finishes the plan from fatrop's last
        iterate ``z``. The plan is IPOPT's, with fatrop's layout kept for the next warm start
        and the iterations and time of both attempts."""
        first = Plan(plan_id=0, start_s_m=start_s_m, s_nodes=self.node_positions(start_s_m),
                     e=z[nlp.ix[:, 0]], sigma=z[nlp.ix[:, 1]], w=z[nlp.ix[:, 2]],
                     av=z[nlp.iu[:, 0]], a_perp=z[nlp.iu[:, 1]],
                     mu=float(z[nlp.imu[0]]) + self._mu_offset, objective=math.nan,
                     status=status, success=False, iterations=iterations, solve_s=solve_s)
        log.info("plan at s=%.2f: fatrop stopped after %d iterations (%s); IPOPT finishes it",
                 start_s_m, iterations, status)
        polished = self._polisher.solve(start_s_m, start_state, kappa, emin, emax,
                                        best_effort=soft, guess=first)
        primal = self._primal_from_plan(nlp, polished, start_s_m)
        primal[nlp.ix[0]] = polished.start_state
        plan = replace(polished, plan_id=self._next_id, iterations=iterations
                       + polished.iterations, solve_s=solve_s + polished.solve_s, attempts=2,
                       primal=primal, lam_x=None, lam_g=None)
        self._next_id += 1
        return plan

    def objective_balance(self, z: np.ndarray, nlp: "_Nlp | None" = None) -> float:
        """min(1, sum of w / c_mu (mu - mu_hat)^2) at the primal ``z`` (``rescue_balance``):
        1 where the sum of w outweighs the friction slack's term (11)."""
        nlp = nlp or self._hard
        excess = float(z[nlp.imu[0]]) + self._mu_offset - self.params.mu_hat
        friction_term = self.params.c_mu * excess ** 2
        w_sum = float(np.sum(z[nlp.ix[:, 2]]))
        if not (math.isfinite(friction_term) and math.isfinite(w_sum)) or friction_term <= w_sum:
            return 1.0  # a diverged attempt (not finite) leaves the scale as it was
        return w_sum / friction_term

    @staticmethod
    def _with_factor(args: dict, objective_factor: float) -> dict:
        """``args`` with the objective factor (fatrop's last parameter) set: a new dict."""
        if objective_factor == args["p"][-1]:
            return args
        parameters = np.array(args["p"], dtype=float)
        parameters[-1] = objective_factor
        return {**args, "p": parameters}

    def _outside_model(self, start_s_m: float, start_state: np.ndarray, kappa: np.ndarray,
                       emin: np.ndarray, emax: np.ndarray) -> Plan:
        """A plan not solved because its start lies outside the particle model (8): |sigma|
        >= pi/2 (a velocity across the road or backwards, where tan sigma and 1 / cos sigma
        are undefined) or a value that is not finite. No solver is called: fatrop 1.1.8 never
        returned from such a start (its restoration phase failed, then it looped)."""
        n = self.params.n_intervals
        nan_nodes, nan_intervals = np.full(n + 1, math.nan), np.full(n, math.nan)
        plan = Plan(
            plan_id=self._next_id, start_s_m=start_s_m, s_nodes=self.node_positions(start_s_m),
            e=nan_nodes, sigma=nan_nodes.copy(), w=nan_nodes.copy(), av=nan_intervals,
            a_perp=nan_intervals.copy(), mu=math.nan, objective=math.nan,
            status=START_OUTSIDE_MODEL, success=False, iterations=0, solve_s=0.0,
            max_violation=math.inf, attempts=0, start_state=start_state,
            emin=np.asarray(emin), emax=np.asarray(emax), kappa=np.asarray(kappa))
        self._next_id += 1
        log.info("plan %d at s=%.2f not solved: its start [e, sigma, w] = %s lies outside the "
                 "particle model (|sigma| < pi/2, finite)", plan.plan_id, start_s_m,
                 np.array2string(start_state, precision=3))
        return plan

    def _attempt(self, solver: ca.Function, args: dict, lbx: np.ndarray, ubx: np.ndarray,
                 max_iter: int, nlp: _Nlp | None = None):
        nlp = nlp or self._hard
        calls = getattr(self._thread_calls, "calls", None)
        if calls is None:
            calls = self._thread_calls.calls = {}
        call = calls.get(id(solver))
        if call is None:
            call = calls[id(solver)] = SolverCall(solver)
        t0 = time.perf_counter()
        sol = call(**args)
        solve_s = time.perf_counter() - t0
        stats = call.stats()
        z = sol["x"]
        status = str(stats.get("return_status", "unknown"))
        g = sol["g"]
        violation = max(float(np.max(np.maximum(nlp.lbg - g, 0.0), initial=0.0)),
                        float(np.max(np.maximum(g - nlp.ubg, 0.0), initial=0.0)),
                        float(np.max(np.maximum(lbx - z, 0.0), initial=0.0)),
                        float(np.max(np.maximum(z - ubx, 0.0), initial=0.0)))
        success = bool(stats.get("success", False))
        iterations = int(stats.get("iter_count", -1))
        if self._mu_per_stage:
            # fatrop's CasADi interface reports success False with an integer status even on
            # converged runs: judge by feasibility and the iteration limit instead
            success = violation <= 1e-6 and iterations < max_iter
            status = "Solve_Succeeded" if success else f"fatrop_status_{status}"
        return sol, z, status, success, violation, iterations, solve_s
