"""The double-track evaluation model of the paper (docs/model.md; the paper's Section 6), built
with CasADi.

The 19 variables of Table 1: 15 differential states

    s, e, dpsi, vx, vy, r, delta, omega_1..4, alpha_1..4        (index order of ``STATE_NAMES``)

and the four wheel loads Fz_1..4 as algebraic variables. The loads enter the tyre forces and the
tyre forces enter the load-transfer equations (55)-(58): the Magic Formula forces are linear in
Fz_i (Fz only scales them), so the algebraic loop is a 4x4 linear system that is solved exactly at
every evaluation of the right-hand side rather than by fixed-point iterations.

Inputs: steering rate delta_dot [rad/s] and brake torques T_1..T_4 [N m] (<= 0; positive values
are treated as 0: the plant has no drive torque). The curvature at the car's s is an input of
each tick (piecewise constant along the road; within one 1 ms tick the car covers < 3 cm).

Integration: RK4 with internal sub-steps chosen from the speed. The stiffest mode is the wheel
spin near free rolling, with eigenvalue about -Re^2 C_kappa / (I_w vx) ~ -7400/vx 1/s: one 1 ms
step at 25 m/s (lambda*h ~ 0.3), eight near 1 m/s. After every sub-step wheel speeds are
clamped at 0: a brake can lock a wheel but never spin it backwards.

Pure maths: time (the step) is an argument; no clock is read here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from bus_tools.host.compiler import compiled_function, in_place_evaluator

from .params import VehicleParams

log = logging.getLogger(__name__)

STATE_NAMES = (
    "s", "e", "dpsi", "vx", "vy", "r", "delta",
    "omega_1", "omega_2", "omega_3", "omega_4",
    "alpha_1", "alpha_2", "alpha_3", "alpha_4",
)
INPUT_NAMES = ("delta_dot", "T_1", "T_2", "T_3", "T_4")
OUTPUT_NAMES = (
    "Fz_1", "Fz_2", "Fz_3", "Fz_4",
    "Fx_1", "Fx_2", "Fx_3", "Fx_4",          # tyre-frame longitudinal forces
    "Fy_1", "Fy_2", "Fy_3", "Fy_4",          # tyre-frame lateral forces
    "slip_1", "slip_2", "slip_3", "slip_4",  # longitudinal slip kappa_i (43)
    "vx_dot", "vy_dot", "r_dot",
    "Fx", "Fy", "Mz",                        # chassis forces and yaw moment
)
IDX = {name: i for i, name in enumerate(STATE_NAMES)}
OUT = {name: i for i, name in enumerate(OUTPUT_NAMES)}
N_STATES = len(STATE_NAMES)
N_INPUTS = len(INPUT_NAMES)
N_OUTPUTS = len(OUTPUT_NAMES)
_VX = IDX["vx"]

# Denominator guard for slips at very low wheel speed: the run ends near standstill (about
# 1 m/s), this only keeps the expressions finite should a wheel's own speed approach zero.
_MIN_SLIP_SPEED_MPS = 0.1


def _magic_formula(params: VehicleParams, wheel: int, slip_ratio, slip_angle, friction=1.0):
    """Tyre forces per unit load (44)-(49): returns (Fx_i/Fz_i, Fy_i/Fz_i).

    ``friction`` scales the peak friction coefficients mux and muy of every tyre (a wet or icy
    road; 1.0: Table 2's dry road, where mux * 1.0 is exactly mux and nothing changes)."""
    t = params.tyres[wheel]
    bk = t.bx * slip_ratio
    fx0 = (t.mux * friction) * ca.sin(t.cx * ca.atan(bk - t.ex * (bk - ca.atan(bk))))
    ba = t.by * slip_angle
    fy0 = (t.muy * friction) * ca.sin(t.cy * ca.atan(ba - t.ey * (ba - ca.atan(ba))))
    gx = ca.cos(t.cxa * ca.atan(t.bx1 * ca.cos(ca.atan(t.bx2 * slip_ratio)) * slip_angle))
    gy = ca.cos(t.cyk * ca.atan(t.by1 * ca.cos(ca.atan(t.by2 * slip_angle)) * slip_ratio))
    return gx * fx0, gy * fy0


def _rhs(params: VehicleParams, x, u, kappa_road, friction=1.0):
    """Right-hand side and outputs of the semi-explicit DAE, with Fz solved exactly."""
    p = params
    s, e, dpsi, vx, vy, r, delta = (x[i] for i in range(7))
    omega = [x[7 + i] for i in range(4)]
    alpha = [x[11 + i] for i in range(4)]
    delta_dot = u[0]
    brake = [ca.fmin(u[1 + i], 0.0) for i in range(4)]
    wheel_delta = [delta, delta, 0.0, 0.0]

    fxu, fyu, fvxu, fvyu, slip, alpha_dot = [], [], [], [], [], []
    for i in range(4):
        lx, ly = p.lx_m[i], p.ly_m[i]
        # wheel velocities (40)-(41); (41) with (vx - r ly_i), a misprint: docs/model.md
        vxi = (vx - r * ly) * ca.cos(wheel_delta[i]) + (vy + r * lx) * ca.sin(wheel_delta[i])
        vyi = (vy + r * lx) * ca.cos(wheel_delta[i]) - (vx - r * ly) * ca.sin(wheel_delta[i])
        vxi_safe = ca.fmax(vxi, _MIN_SLIP_SPEED_MPS)
        alpha_dot.append(vxi / p.relaxation_length_m * (-ca.atan(vyi / vxi_safe) - alpha[i]))  # (42)
        kappa_i = (p.wheel_radius_m * omega[i] - vxi) / vxi_safe                                # (43)
        slip.append(kappa_i)
        fx_unit, fy_unit = _magic_formula(p, i, kappa_i, alpha[i], friction)
        fxu.append(fx_unit)
        fyu.append(fy_unit)
        # chassis-frame force per unit load (26a)-(26b)
        fvxu.append(fx_unit * ca.cos(wheel_delta[i]) - fy_unit * ca.sin(wheel_delta[i]))
        fvyu.append(fx_unit * ca.sin(wheel_delta[i]) + fy_unit * ca.cos(wheel_delta[i]))

    speed = ca.sqrt(vx**2 + vy**2)
    drag_x = p.drag_coefficient_kg_per_m * vx * speed
    drag_y = p.drag_coefficient_kg_per_m * vy * speed
    h = p.cog_height_m
    # load transfer (55)-(58) with Fx = sum Fvx_i - drag_x and Fy = sum Fvy_i - drag_y,
    # linear in Fz: A Fz = b
    rows = [
        [1.0, 1.0, 1.0, 1.0],
        [p.lx_m[i] + h * fvxu[i] for i in range(4)],
        [(p.ly_m[i] if i < 2 else 0.0) + h * fvyu[i] / 2 for i in range(4)],
        [(p.ly_m[i] if i >= 2 else 0.0) + h * fvyu[i] / 2 for i in range(4)],
    ]
    a_mat = ca.vertcat(*[ca.horzcat(*row) for row in rows])
    b_vec = ca.vertcat(p.mass_kg * p.gravity_mps2, h * drag_x, h * drag_y / 2, h * drag_y / 2)
    fz = ca.solve(a_mat, b_vec)

    fx_w = [fxu[i] * fz[i] for i in range(4)]
    fy_w = [fyu[i] * fz[i] for i in range(4)]
    fvx = [fvxu[i] * fz[i] for i in range(4)]
    fvy = [fvyu[i] * fz[i] for i in range(4)]
    chassis_fx = sum(fvx) - drag_x                                                  # (52)
    chassis_fy = sum(fvy) - drag_y                                                  # (53)
    chassis_mz = sum(p.lx_m[i] * fvy[i] - p.ly_m[i] * fvx[i] for i in range(4))     # (54)

    vx_dot = chassis_fx / p.mass_kg + r * vy                                        # (61)
    vy_dot = chassis_fy / p.mass_kg - r * vx                                        # (60)
    r_dot = chassis_mz / p.yaw_inertia_kgm2                                         # (62)

    omega_dot = []
    for i in range(4):
        net_torque = brake[i] - fx_w[i] * p.wheel_radius_m                         # (59)
        # a locked wheel stays locked while the brake holds more than the road gives back
        omega_dot.append(ca.if_else(ca.logic_and(omega[i] <= 0, net_torque < 0), 0.0,
                                    net_torque / p.wheel_inertia_kgm2))

    s_dot = (vx * ca.cos(dpsi) - vy * ca.sin(dpsi)) / (1 - kappa_road * e)          # (63)
    e_dot = vx * ca.sin(dpsi) + vy * ca.cos(dpsi)                                   # (64)
    dpsi_dot = r - kappa_road * s_dot                                               # (65)

    xdot = ca.vertcat(s_dot, e_dot, dpsi_dot, vx_dot, vy_dot, r_dot, delta_dot,
                      *omega_dot, *alpha_dot)
    outputs = ca.vertcat(fz, *fx_w, *fy_w, *slip, vx_dot, vy_dot, r_dot,
                         chassis_fx, chassis_fy, chassis_mz)
    return xdot, outputs


# Wheel-spin stiffness estimate: lambda ~ Re^2 C_kappa / (I_w vx) with C_kappa = Bx Cx mux Fz at
# the heaviest braked front load (~7 kN): about 7400/vx 1/s for Table 2's parameters.
_WHEEL_STIFFNESS_TIMES_SPEED = 7400.0
# RK4 sub-step sizes are chosen so that lambda * h stays below this (RK4's stability limit on the
# real axis is 2.78; 1.0 keeps the wheel mode accurate: the adaptive run agrees with a
# 32-sub-step reference within 2e-4 in s, e, dpsi, vx, vy, r, delta down to 5 m/s, a test).
_MAX_LAMBDA_H = 1.0
SUBSTEP_CHOICES = (1, 2, 4, 8, 16, 32)
# |vx| / dt above which one sub-step keeps lambda h <= _MAX_LAMBDA_H, 1e-9 above the exact
# threshold so that the shortcut in PlantModel.tick never disagrees with substeps_for
_ONE_SUBSTEP_SPEED_PER_S = _WHEEL_STIFFNESS_TIMES_SPEED / _MAX_LAMBDA_H * (1.0 + 1e-9)
# Variants compiled to C (CasADi code generation + gcc, cached on disk): 5x faster than CasADi's
# SX virtual machine. 32 sub-steps are only needed below about 0.5 m/s, after every run ends.
COMPILED_SUBSTEPS = (1, 2, 4, 8, 16)


@dataclass
class PlantModel:
    """CasADi functions of the double-track model.

    ``tick(x, u, kappa, dt)`` integrates one tick of length ``dt`` seconds with RK4 and returns
    ``(x_next, y_next)`` with the outputs of ``OUTPUT_NAMES`` at the new state. The number of
    RK4 sub-steps follows the speed: the wheel-spin mode stiffens as 1/vx, so one sub-step per
    1 ms tick is accurate at 90 km/h and 8 are needed near 1 m/s.
    """

    params: VehicleParams = VehicleParams()
    """Vehicle parameters (Table 2)."""
    fixed_substeps: int | None = None
    """Force this many RK4 sub-steps per tick (None: chosen from the speed, see ``substeps_for``)."""
    compiled: bool = True
    """Evaluate the tick as compiled C where a compiler exists (identical results, 5x faster)."""

    @cached_property
    def rhs_function(self) -> ca.Function:
        """(x, u, kappa, friction) -> (xdot, y); ``friction`` scales every tyre's mux and muy."""
        x = ca.SX.sym("x", N_STATES)
        u = ca.SX.sym("u", N_INPUTS)
        kappa = ca.SX.sym("kappa")
        friction = ca.SX.sym("friction")
        xdot, y = _rhs(self.params, x, u, kappa, friction)
        return ca.Function("double_track_rhs", [x, u, kappa, friction], [xdot, y],
                           ["x", "u", "kappa", "friction"], ["xdot", "y"])

    def _build_tick(self, substeps: int) -> ca.Function:
        x0 = ca.SX.sym("x", N_STATES)
        u = ca.SX.sym("u", N_INPUTS)
        kappa = ca.SX.sym("kappa")
        dt = ca.SX.sym("dt")
        friction = ca.SX.sym("friction")
        f = self.rhs_function
        h = dt / substeps
        x = x0
        for _ in range(substeps):
            k1 = f(x, u, kappa, friction)[0]
            k2 = f(x + h / 2 * k1, u, kappa, friction)[0]
            k3 = f(x + h / 2 * k2, u, kappa, friction)[0]
            k4 = f(x + h * k3, u, kappa, friction)[0]
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            # a brake can stop a wheel, never spin it backwards
            x = ca.vertcat(x[:7], ca.fmax(x[7:11], 0.0), x[11:])
        y = f(x, u, kappa, friction)[1]
        return ca.Function(f"double_track_tick_{substeps}", [x0, u, kappa, dt, friction],
                           [x, y], ["x", "u", "kappa", "dt", "friction"],
                           ["x_next", "y"]).expand()

    @cached_property
    def _tick_functions(self) -> dict[int, ca.Function]:
        return {}

    def tick_function(self, substeps: int) -> ca.Function:
        fns = self._tick_functions
        if substeps not in fns:
            fns[substeps] = self._build_tick(substeps)
        return fns[substeps]

    def substeps_for(self, vx_mps: float, dt_s: float) -> int:
        """Sub-steps that keep the wheel-spin mode's lambda*h under ``_MAX_LAMBDA_H``."""
        if self.fixed_substeps is not None:
            return self.fixed_substeps
        stiffness = _WHEEL_STIFFNESS_TIMES_SPEED / max(abs(vx_mps), 0.25)
        for n in SUBSTEP_CHOICES:
            if stiffness * dt_s / n <= _MAX_LAMBDA_H:
                return n
        return SUBSTEP_CHOICES[-1]

    @cached_property
    def _io(self) -> dict[str, np.ndarray]:
        return {"x": np.zeros(N_STATES), "u": np.zeros(N_INPUTS), "kappa": np.zeros(1),
                "dt": np.zeros(1), "friction": np.ones(1), "x_next": np.zeros(N_STATES),
                "y": np.zeros(N_OUTPUTS)}

    @cached_property
    def _io_arrays(self) -> tuple[np.ndarray, ...]:
        io = self._io
        return tuple(io[name] for name in ("x", "u", "kappa", "dt", "friction", "x_next", "y"))

    @cached_property
    def _evaluators(self) -> dict[int, object]:
        return {}

    @cached_property
    def _evaluate_by_substeps(self) -> dict[int, object]:
        """The evaluate callables of ``_evaluators`` alone (one look-up a tick)."""
        return {}

    def _evaluator(self, substeps: int):
        # casadi's FunctionBuffer evaluates on numpy memory in place: ~0.5 us of call overhead
        # instead of ~50-90 us for converting arguments to DM and back
        evs = self._evaluators
        if substeps not in evs:
            fn = self.tick_function(substeps)
            if self.compiled and substeps in COMPILED_SUBSTEPS:
                fn = compiled_function(fn) or fn
            io = self._io
            evs[substeps] = in_place_evaluator(  # (evaluate, its buffer, kept alive here)
                fn, [io[name] for name in ("x", "u", "kappa", "dt", "friction")],
                [io["x_next"], io["y"]])
            self._evaluate_by_substeps[substeps] = evs[substeps][0]
        return evs[substeps][0]

    def prepare(self) -> None:
        """Build every sub-step variant now: building one takes tens of milliseconds, which a
        real-time loop must not spend when the speed first crosses a threshold."""
        for n in ([self.fixed_substeps] if self.fixed_substeps else SUBSTEP_CHOICES):
            self._evaluator(n)  # compiles (or loads from the disk cache) where it can

    def tick(self, x: np.ndarray, u: np.ndarray, kappa: float, dt_s: float,
             friction: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """One tick of ``dt_s`` seconds under the held input ``u``; returns new arrays.
        ``friction`` scales every tyre's peak friction (1.0: Table 2)."""
        x_in, u_in, kappa_in, dt_in, friction_in, x_next, y = self._io_arrays
        x_in[:] = x
        u_in[:] = u
        kappa_in[0] = kappa
        dt_in[0] = dt_s
        friction_in[0] = friction
        vx = x_in.item(_VX)
        # one sub-step at speed, decided without the call: above this |vx| substeps_for gives
        # 1 whatever the rounding (the bound is 1e-9 relative above the exact threshold)
        if self.fixed_substeps is None and (vx if vx > 0.0 else -vx) > \
                dt_s * _ONE_SUBSTEP_SPEED_PER_S:
            substeps = 1
        else:
            substeps = self.substeps_for(vx, dt_s)
        evaluate = self._evaluate_by_substeps.get(substeps) or self._evaluator(substeps)
        evaluate()
        return x_next.copy(), y.copy()

    def outputs(self, x: np.ndarray, u: np.ndarray, kappa: float, friction: float = 1.0
                ) -> np.ndarray:
        return np.asarray(self.rhs_function(x, u, kappa, friction)[1]).ravel()


def initial_state(speed_mps: float, params: VehicleParams = VehicleParams(),
                  kappa_per_m: float = 0.0, friction: float = 1.0) -> np.ndarray:
    """On the centre line, heading along the road, wheels rolling freely at ``speed_mps``
    (docs/model.md, the initial state; the paper's Section 7).

    On a road that is already curved at s = 0 (``kappa_per_m`` != 0) the car is in steady
    cornering there, as a car that has been following that road is: yaw rate r = kappa v, the
    lateral force and yaw moment balanced (``vy_dot = r_dot = 0``), slip angles relaxed (42),
    wheels rolling freely, and its velocity along the road (e_dot = 0, so dpsi = -body slip).
    On a straight start (the paper's four scenarios) this is the plain state above, unchanged.
    Raises ``ValueError`` when no steady state exists (the curve is too sharp for that speed
    and friction)."""
    x = np.zeros(N_STATES)
    x[IDX["vx"]] = speed_mps
    x[7:11] = speed_mps / params.wheel_radius_m
    if kappa_per_m == 0.0:
        return x
    return _steady_cornering(speed_mps, params, kappa_per_m, friction)


def _steady_cornering(speed_mps: float, params: VehicleParams, kappa_per_m: float,
                      friction: float) -> np.ndarray:
    """Newton's method on (body slip, r, delta, alpha_1..4) for the balance of (42), (60)-(62)
    and (65) with dpsi_dot = 0."""
    unknowns = ca.SX.sym("z", 7)
    beta, r, delta = unknowns[0], unknowns[1], unknowns[2]
    alpha = [unknowns[3 + i] for i in range(4)]
    vx, vy = speed_mps * ca.cos(beta), speed_mps * ca.sin(beta)
    wheel_delta = [delta, delta, 0.0, 0.0]
    omega = []
    for i in range(4):
        lx, ly = params.lx_m[i], params.ly_m[i]
        vxi = (vx - r * ly) * ca.cos(wheel_delta[i]) + (vy + r * lx) * ca.sin(wheel_delta[i])
        omega.append(vxi / params.wheel_radius_m)  # free rolling: slip ratio 0
    x = ca.vertcat(0.0, 0.0, -beta, vx, vy, r, delta, *omega, *alpha)
    xdot, _ = _rhs(params, x, ca.DM.zeros(N_INPUTS), kappa_per_m, friction)
    residual = ca.vertcat(xdot[IDX["vy"]], xdot[IDX["r"]], xdot[IDX["dpsi"]],
                          *[xdot[IDX[f"alpha_{i + 1}"]] for i in range(4)])
    solver = ca.rootfinder("steady_cornering", "newton",
                           ca.Function("residual", [unknowns], [residual]),
                           {"error_on_fail": False, "max_iter": 100, "abstol": 1e-12})
    guess = np.array([0.0, kappa_per_m * speed_mps, kappa_per_m * params.wheelbase_m,
                      0.0, 0.0, 0.0, 0.0])
    solution = np.asarray(solver(guess)).ravel()
    state_fn = ca.Function("state", [unknowns], [x])
    state = np.asarray(state_fn(solution)).ravel()
    check = np.asarray(ca.Function("r", [unknowns], [residual])(solution)).ravel()
    if not (np.all(np.isfinite(state)) and np.max(np.abs(check)) < 1e-6
            and abs(solution[0]) < 0.3 and max(abs(a) for a in solution[3:]) < 0.3):
        raise ValueError(f"no steady cornering at {speed_mps:.2f} m/s on curvature "
                         f"{kappa_per_m:g} 1/m with friction {friction:g}: the curve is too "
                         "sharp for that speed")
    return state
