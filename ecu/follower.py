"""The acceleration follower (docs/controller.md; the paper's Section 4), all ten steps.

Runs on every state sample (1 kHz). Pure code: the step takes the sample, the plan's reference at
the car's s, the time step, and its small explicit state (lambda, three filter states, the last
brake torques); it returns the command and its internals. No clock is read.

The equations (20)-(38) are written once, in ``_follower_equations``, over a math namespace:
``FLOAT_MATH`` evaluates them on Python floats (the ``math`` module), ``_SymbolicMath`` builds
them as one CasADi SX function of the sample, the reference and the state. By default
(``FollowerParams.compiled``) the step evaluates that function compiled to C (cached on disk,
``bus_tools.host.compiler``; CasADi's virtual machine where no compiler works or
$MOOSE_HIL_NO_COMPILE=1) in place on this module's memory: the same results to the bit as the
Python floats (a test), about 3 us a step instead of 18. The function is built once per process
and parameters, by ``prepare`` or, at the first step, on a thread of its own while the steps
run on Python floats: no step waits for it (a real-time loop must not stall 20 ms).
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import casadi as ca

log = logging.getLogger(__name__)

WHEELS = range(4)


@dataclass(frozen=True)
class FollowerParams:
    """Acceleration-follower parameters (the paper's Table 4) and the vehicle data it uses."""

    k_steer: float = 19.0
    """Gain K of the slip-angle tracking by steering (36)."""
    omega: float = 5.0
    """Natural frequency of the yaw-moment law (34a) [rad/s]."""
    lambda_max: float = 2.0
    """Saturation of the Lagrange multiplier lambda (24)."""
    step_s: float = 0.05
    """Step size S of the lambda update (24) (Table 4; ``robust``: 0.005,
    ``ecu.variants.ROBUST_LAMBDA_STEP``)."""
    eps: float = 1.0 / 3900.0
    """Gain epsilon of the lambda update, 1/Izz."""
    b_star_front: float = 3.2931
    """Friction-limit tyre model B*_1 = B*_2 (32)."""
    c_star_front: float = 2.2497
    """Friction-limit tyre model C*_1 = C*_2."""
    b_star_rear: float = 3.9338
    """Friction-limit tyre model B*_r of the lumped rear axle."""
    c_star_rear: float = 1.9536
    """Friction-limit tyre model C*_r."""
    tau_rear_s: float = 0.2
    """Filter time constant tau_r of the desired rear slip angle (34d)."""
    tau_front_s: float = 0.01
    """Filter time constant tau_1 = tau_2 of the desired front slip angles (35b)."""
    gamma_t: float = 0.85
    """Brake-torque scaling against wheel lock (38d)."""
    k_ellipse: float = 1.25
    """Friction-ellipse ratio k of the planner, used in theta (20)."""
    # vehicle data (Table 2)
    mass_kg: float = 2100.0
    yaw_inertia_kgm2: float = 3900.0
    wheel_radius_m: float = 0.3
    half_track_m: float = 0.8
    gravity_mps2: float = 9.81
    lx_m: tuple[float, float, float, float] = (1.3, 1.3, -1.5, -1.5)
    ly_m: tuple[float, float, float, float] = (0.8, -0.8, 0.8, -0.8)
    mux: tuple[float, float, float, float] = (1.1959, 1.1959, 1.2027, 1.2027)
    muy: tuple[float, float, float, float] = (0.93476, 0.93476, 0.96146, 0.96146)
    by: tuple[float, float, float, float] = (8.8626, 8.8626, 9.3016, 9.3016)
    cy: tuple[float, float, float, float] = (1.193, 1.193, 1.193, 1.193)
    min_speed_mps: float = 0.5
    """Guard for divisions by vx near standstill."""
    yaw_moment_limit_scale: float = 1.0
    """Beyond the paper (``robust``): the saturation of the desired yaw moment (34a) is this
    times the paper's m g w / 2. 1.0: the paper."""
    compiled: bool = True
    """Evaluate the step as the equations' CasADi function, compiled to C where a compiler
    works (else CasADi's virtual machine): the same results to the bit as ``False``, the
    equations on Python floats, in a sixth of the time."""

    @property
    def lr_m(self) -> float:
        return -self.lx_m[2]

    @property
    def mz_limit_nm(self) -> float:
        """Saturation of the desired yaw moment: m g w / 2 (the paper), times
        ``yaw_moment_limit_scale``."""
        return (self.yaw_moment_limit_scale * self.mass_kg * self.gravity_mps2
                * self.half_track_m / 2)


@dataclass
class FollowerState:
    """The follower's memory between samples."""

    lambda_: float = 0.0
    """Lagrange multiplier of the yaw-moment condition (24)."""
    alpha_des_rear: float = 0.0
    """Filtered desired rear slip angle (34d)."""
    alpha_des_front: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """Filtered desired front slip angles (35b)."""
    brake_torque_nm: list[float] = field(default_factory=lambda: [0.0] * 4)
    """The last commanded brake torques (used by the yaw-moment estimate (25b))."""
    initialised: bool = False


@dataclass(slots=True)
class Measurement:
    """The vehicle variables the follower uses (from the bus, or the plant in process)."""

    dpsi: float
    vx: float
    vy: float
    r: float
    delta: float
    vx_dot: float
    vy_dot: float
    alpha: tuple[float, float, float, float]
    fz: tuple[float, float, float, float]
    omega: tuple[float, float, float, float] | None = None
    """The wheel speeds [rad/s] (the follower does not use them; the wheel-slip limit does,
    ``ecu/wheel_slip.py``). None: not measured."""


@dataclass(slots=True)
class FollowerOutput:
    steer_rate_radps: float
    brake_torque_nm: tuple[float, float, float, float]
    theta_s: float
    theta_v: float
    mz_des: float
    mz_est: float
    lambda_: float
    alpha_star_rear: float
    alpha_des_rear: float
    alpha_star_front: tuple[float, float]
    alpha_des_front: tuple[float, float]


class _FloatMath:
    """The math of ``_follower_equations`` on Python floats: the ``math`` module, Python's
    ``min``/``max`` and conditional expression (both branches are evaluated: every division
    the condition guards has a safe denominator)."""

    cos, sin, tan = staticmethod(math.cos), staticmethod(math.sin), staticmethod(math.tan)
    atan, atan2, asin = staticmethod(math.atan), staticmethod(math.atan2), staticmethod(math.asin)
    tanh, exp, sqrt = staticmethod(math.tanh), staticmethod(math.exp), staticmethod(math.sqrt)
    fabs, fmin, fmax = staticmethod(abs), staticmethod(min), staticmethod(max)

    @staticmethod
    def square(x: float) -> float:
        return x**2  # libm's pow(x, 2): see _SymbolicMath.square

    @staticmethod
    def sign(x: float) -> float:
        return math.copysign(1.0, x) if x != 0 else 0.0

    @staticmethod
    def if_else(condition, if_true, if_false):
        return if_true if condition else if_false


FLOAT_MATH = _FloatMath()


def _float_or_sx(float_fn, sx_fn):
    def fn(x):
        return float_fn(x) if isinstance(x, float) else sx_fn(x)
    return staticmethod(fn)


class _SymbolicMath:
    """The math of ``_follower_equations`` as CasADi SX expressions (Python floats stay floats,
    computed by ``math`` as ``FLOAT_MATH`` does, so constants fold to the same values)."""

    cos, sin, tan = _float_or_sx(math.cos, ca.cos), _float_or_sx(math.sin, ca.sin), \
        _float_or_sx(math.tan, ca.tan)
    atan, asin = _float_or_sx(math.atan, ca.atan), _float_or_sx(math.asin, ca.asin)
    tanh, exp = _float_or_sx(math.tanh, ca.tanh), _float_or_sx(math.exp, ca.exp)
    sqrt, fabs = _float_or_sx(math.sqrt, ca.sqrt), _float_or_sx(abs, ca.fabs)
    atan2, fmin, fmax = staticmethod(ca.atan2), staticmethod(ca.fmin), staticmethod(ca.fmax)
    sign = staticmethod(ca.sign)

    def __init__(self, two) -> None:
        self._two = two

    def square(self, x):
        """x**2 as libm's pow(x, 2), as Python computes it (about 1 in 1200 results differs
        in the last bit from x*x, measured with glibc 2.36): the exponent is a symbol set to 2
        at run time, so that neither CasADi (which makes a constant power 2 into x*x) nor the
        C compiler (pow(x, 2.0) into x*x) changes the operation."""
        return ca.power(x, self._two)

    @staticmethod
    def if_else(condition, if_true, if_false):
        return ca.if_else(condition, if_true, if_false)


def _inverse_tyre(m, fy_desired, fz, muy: float, b_star: float, c_star: float):
    """(33) over the math namespace ``m``; the ratio is 0 without load (Fz <= 1 N)."""
    ratio = m.if_else(fz > 1.0, fy_desired / (m.fmax(fz, 1.0) * muy), 0.0)
    ratio = m.fmax(-1.0, m.fmin(1.0, ratio))
    return m.tan(m.asin(ratio) / c_star) / b_star


def _select_steer_rate(m, rate_1, rate_2, alpha_1, alpha_2):
    """(37) over the math namespace ``m``."""
    alpha_sign = m.sign(alpha_1 + alpha_2)
    return m.if_else(rate_1 * alpha_sign < rate_2 * alpha_sign, rate_1, rate_2)


def _brake_force(m, fx_desired, fz, mux: float, alpha):
    """(38b)-(38c) over the math namespace ``m``."""
    fx_min = -mux * fz * m.cos(alpha)
    return m.fmin(m.fmax(fx_desired, fx_min), 0.0)


def inverse_tyre(fy_desired: float, fz: float, muy: float, b_star: float, c_star: float) -> float:
    """Slip angle that gives ``fy_desired`` with the friction-limit model (32), i.e. (33)."""
    return _inverse_tyre(FLOAT_MATH, fy_desired, fz, muy, b_star, c_star)


def friction_limit_tyre(alpha: float, fz: float, muy: float, b_star: float, c_star: float) -> float:
    """The friction-limit lateral tyre model (32): Fy = Fz muy sin(C* atan(B* alpha))."""
    return fz * muy * math.sin(c_star * math.atan(b_star * alpha))


def select_steer_rate(rate_1: float, rate_2: float, alpha_1: float, alpha_2: float) -> float:
    """(37): the rate that reduces the front slip angles most (lower along sign(alpha_1+alpha_2))."""
    return _select_steer_rate(FLOAT_MATH, rate_1, rate_2, alpha_1, alpha_2)


def brake_force(fx_desired: float, fz: float, mux: float, alpha: float) -> float:
    """(38b)-(38c): clamp between a locked wheel, -mux Fz cos(alpha), and zero."""
    return _brake_force(FLOAT_MATH, fx_desired, fz, mux, alpha)


OUTPUT_NAMES = (
    "steer_rate", "T_1", "T_2", "T_3", "T_4", "theta_s", "theta_v", "mz_des", "mz_est",
    "lambda", "alpha_star_rear", "alpha_des_rear", "alpha_star_front_1", "alpha_star_front_2",
    "alpha_des_front_1", "alpha_des_front_2",
)
"""The values ``_follower_equations`` returns, in order (also the compiled function's output)."""
INPUT_NAMES = (
    "dpsi", "vx", "vy", "r", "delta", "vx_dot", "vy_dot",
    "alpha_1", "alpha_2", "alpha_3", "alpha_4", "Fz_1", "Fz_2", "Fz_3", "Fz_4",
    "av", "a_perp", "sigma", "dt",
    "lambda", "alpha_des_rear", "alpha_des_front_1", "alpha_des_front_2",
    "T_1", "T_2", "T_3", "T_4", "initialised",
)
"""The compiled function's input, in order: the sample, the reference, the time step, the
state (``initialised`` 0 or 1); then one more, the exponent 2 of ``_SymbolicMath.square``."""


def _follower_equations(m, p: FollowerParams, meas: Measurement, av, a_perp, sigma, dt_s,
                        lambda_prev, alpha_des_rear_prev, alpha_des_front_prev, torque_prev,
                        initialised) -> tuple:
    """Steps 1-10, (20)-(38), over the math namespace ``m`` (``FLOAT_MATH`` or
    ``_SymbolicMath``): the values of ``OUTPUT_NAMES`` from the sample, the reference
    (av, a_perp, sigma), the time step and the state before the step (the last lambda, the
    filter states, the last brake torques, and whether the filters have been initialised)."""
    mux, muy, by, cy, lx, ly = p.mux, p.muy, p.by, p.cy, p.lx_m, p.ly_m
    vx = m.fmax(meas.vx, p.min_speed_mps)
    deltas = (meas.delta, meas.delta, 0.0, 0.0)

    # Step 1: centre-of-mass reference (20)-(23)
    theta_s = m.atan2(p.k_ellipse**2 * a_perp, av) + sigma
    theta_v = theta_s - meas.dpsi
    cos_v, sin_v = m.cos(theta_v), m.sin(theta_v)

    # Step 2: per-wheel directions (27)
    px = [m.cos(theta_v - deltas[i]) for i in WHEELS]
    py = [m.sin(theta_v - deltas[i]) for i in WHEELS]

    # Step 3: desired lumped rear slip angle (30), (33)
    fz_rear = meas.fz[2] + meas.fz[3]
    mux_r, muy_r = mux[2], muy[2]
    fy_star_rear = fz_rear * muy_r * m.sin(m.atan2(muy_r * py[2], mux_r * px[2]))
    alpha_star_rear = _inverse_tyre(m, fy_star_rear, fz_rear, muy_r, p.b_star_rear,
                                    p.c_star_rear)
    # the first step starts the filter at its input
    alpha_des_rear_prev = m.if_else(initialised, alpha_des_rear_prev, alpha_star_rear)

    # Step 4: desired yaw moment (34), filter integrated exactly over the step
    alpha_des_rate = (alpha_star_rear - alpha_des_rear_prev) / p.tau_rear_s
    alpha_des_rear = alpha_des_rear_prev + (alpha_star_rear - alpha_des_rear_prev) * (
        1.0 - m.exp(-dt_s / p.tau_rear_s))
    rear_lateral = meas.vy - p.lr_m * meas.r
    beta_e = -alpha_des_rear - rear_lateral / vx
    beta_e_dot = -alpha_des_rate - meas.vy_dot / vx + rear_lateral * meas.vx_dot / m.square(vx)
    mz_des = p.yaw_inertia_kgm2 * (-2 * p.omega * beta_e_dot - p.omega**2 * beta_e)
    mz_des = m.fmax(-p.mz_limit_nm, m.fmin(p.mz_limit_nm, mz_des))

    # Step 5: yaw-moment estimate with the friction-ellipse tyre model (25)-(26)
    fy0 = []
    mz_est = 0.0
    for i in WHEELS:
        fz_i = meas.fz[i]
        fy0.append(muy[i] * fz_i * m.sin(cy[i] * m.atan(by[i] * meas.alpha[i])))
        fx_i = torque_prev[i] / p.wheel_radius_m                                    # (25b) T/Re
        usage = m.if_else(fz_i > 1.0, fx_i / (mux[i] * m.fmax(fz_i, 1.0)), 0.0)
        fy_i = fy0[i] * m.sqrt(m.fmax(1.0 - usage * usage, 0.0))                    # (25c)
        cd, sd = m.cos(deltas[i]), m.sin(deltas[i])
        fvx = fx_i * cd - fy_i * sd
        fvy = fx_i * sd + fy_i * cd
        mz_est += lx[i] * fvy - ly[i] * fvx

    # Step 6: lambda update (24) with saturation
    lam = lambda_prev + p.step_s * m.tanh(p.eps * (mz_des - mz_est))
    lam = m.fmax(-p.lambda_max, m.fmin(p.lambda_max, lam))

    # Step 7: modified directions including the yaw moment (28)
    ptx, pty = [], []
    for i in WHEELS:
        theta_i = m.atan2(sin_v + lam * lx[i], cos_v - lam * ly[i])
        ptx.append(m.cos(theta_i - deltas[i]))
        pty.append(m.sin(theta_i - deltas[i]))

    # Steps 8-9: desired front slip angles (31), (33); steering rate (35)-(37)
    alpha_star_front, alpha_des_front, rates = [], [], []
    for i in (0, 1):
        modified = m.fabs(pty[i]) < m.fabs(py[i])                                   # (31a)
        phx = m.if_else(modified, ptx[i], px[i])
        phy = m.if_else(modified, pty[i], py[i])
        fz_i = meas.fz[i]
        fy_star = fz_i * muy[i] * m.sin(m.atan2(muy[i] * phy, mux[i] * phx))
        alpha_star_front.append(_inverse_tyre(m, fy_star, fz_i, muy[i], p.b_star_front,
                                              p.c_star_front))
        alpha_des_front.append(alpha_des_front_prev[i] + (
            alpha_star_front[i] - alpha_des_front_prev[i]) * (1.0 - m.exp(-dt_s / p.tau_front_s)))
        wheel_vx = vx - ly[i] * meas.r
        wheel_vx = m.if_else(m.fabs(wheel_vx) > p.min_speed_mps, wheel_vx, p.min_speed_mps)
        rates.append(p.k_steer * (alpha_des_front[i] - meas.alpha[i])
                     + meas.vy_dot / wheel_vx
                     - meas.vx_dot * (meas.vy + lx[i] * meas.r) / m.square(wheel_vx))   # (36)
    steer_rate = _select_steer_rate(m, rates[0], rates[1], meas.alpha[0], meas.alpha[1])  # (37)

    # Step 10: brake torques (38), only braking, scaled by gamma_T; none without load
    torques = []
    for i in WHEELS:
        fz_i = meas.fz[i]
        fx_star = mux[i] * fz_i * m.cos(m.atan2((fy0[i] / m.fmax(fz_i, 1.0)) * pty[i],
                                                mux[i] * ptx[i]))                   # (38a)
        torque = p.gamma_t * p.wheel_radius_m * _brake_force(m, fx_star, fz_i, mux[i],
                                                             meas.alpha[i])         # (38d)
        torques.append(m.if_else(fz_i > 1.0, torque, 0.0))

    return (steer_rate, *torques, theta_s, theta_v, mz_des, mz_est, lam, alpha_star_rear,
            alpha_des_rear, *alpha_star_front, *alpha_des_front)


def follower_function(params: FollowerParams = FollowerParams()):
    """``_follower_equations`` as one CasADi SX function ``follower_step(inputs) -> outputs``
    of the vectors ``INPUT_NAMES`` (plus the exponent 2, see ``_SymbolicMath.square``) and
    ``OUTPUT_NAMES``."""
    inputs = ca.SX.sym("inputs", len(INPUT_NAMES) + 1)
    x = [inputs[i] for i in range(inputs.numel())]
    meas = Measurement(dpsi=x[0], vx=x[1], vy=x[2], r=x[3], delta=x[4], vx_dot=x[5],
                       vy_dot=x[6], alpha=tuple(x[7:11]), fz=tuple(x[11:15]))
    av, a_perp, sigma, dt_s = x[15:19]
    outputs = _follower_equations(_SymbolicMath(x[-1]), params, meas, av, a_perp, sigma, dt_s,
                                  x[19], x[20], x[21:23], x[23:27], x[27])
    return ca.Function("follower_step", [inputs], [ca.vertcat(*outputs)], ["inputs"],
                       ["outputs"])


_PACK_INPUTS = struct.Struct(f"{len(INPUT_NAMES)}d").pack_into
_UNPACK_OUTPUTS = struct.Struct(f"{len(OUTPUT_NAMES)}d").unpack_from


class CompiledFollower:
    """The follower's function for one set of parameters, evaluated in place on this object's
    memory (one per thread: ``_compiled_follower``)."""

    def __init__(self, function) -> None:
        self.inputs = bytearray(8 * (len(INPUT_NAMES) + 1))
        self.outputs = bytearray(8 * len(OUTPUT_NAMES))
        struct.pack_into("d", self.inputs, 8 * len(INPUT_NAMES), 2.0)  # the exponent of square
        from bus_tools.host.compiler import in_place_evaluator
        self.evaluate, self._buffer = in_place_evaluator(
            function, [memoryview(self.inputs).cast("d")], [memoryview(self.outputs).cast("d")])


_FUNCTIONS: OrderedDict = OrderedDict()
"""The follower's functions (compiled, or interpreted without a compiler) by their parameters,
the latest few, as futures: a function is built on a thread of its own."""
_FUNCTIONS_KEPT = 8
_FUNCTIONS_LOCK = threading.Lock()
_THREAD = threading.local()
"""Per thread: the parameters last used and their ``CompiledFollower`` (a buffer is the memory
of one evaluation at a time), and the evaluators built so far."""


def _build_function(params: FollowerParams, future: concurrent.futures.Future,
                    background: bool) -> None:
    if background:  # never at the real-time priority of the loop that started it
        from bus_tools.host.realtime import normal_priority
        normal_priority(0)
    try:
        from bus_tools.host.compiler import compiled_function
        symbolic = follower_function(params)
        future.set_result(compiled_function(symbolic, "ecu") or symbolic)
    except BaseException as exc:  # the step that waits for it raises it
        future.set_exception(exc)


def _function_for(params: FollowerParams, wait: bool):
    """The function for ``params``; without ``wait``, None while it is being built (its build
    starts on a thread of its own at the first request)."""
    with _FUNCTIONS_LOCK:
        future = _FUNCTIONS.get(params)
        start = future is None
        if start:
            future = _FUNCTIONS[params] = concurrent.futures.Future()
            while len(_FUNCTIONS) > _FUNCTIONS_KEPT:
                _FUNCTIONS.popitem(last=False)
        else:
            _FUNCTIONS.move_to_end(params)
    if start and wait:
        _build_function(params, future, background=False)
    elif start:
        log.debug("building the follower's compiled function on a thread; until it is ready "
                 "the steps run on Python floats (the same results)")
        threading.Thread(target=_build_function, args=(params, future, True),
                         name="follower-build", daemon=True).start()
    return future.result() if wait or future.done() else None


def _compiled_follower(params: FollowerParams, wait: bool = False) -> CompiledFollower | None:
    last = getattr(_THREAD, "last", None)
    if last is not None and last[0] is params:
        return last[1]
    evaluators = getattr(_THREAD, "evaluators", None)
    if evaluators is None:
        evaluators = _THREAD.evaluators = OrderedDict()
    follower = evaluators.get(params)
    if follower is None:
        function = _function_for(params, wait)
        if function is None:
            return None
        follower = evaluators[params] = CompiledFollower(function)
        while len(evaluators) > _FUNCTIONS_KEPT:
            evaluators.popitem(last=False)
    _THREAD.last = (params, follower)
    return follower


def prepare(params: FollowerParams = FollowerParams()) -> None:
    """Build (compile, or load from the disk cache) the follower's function for ``params`` now,
    in this thread (about 20 ms from the disk cache, 0.3 s to compile). Without it the first
    step starts the build on a thread of its own, and the steps run on Python floats until the
    function is ready: the same results, no step waits for it."""
    if params.compiled:
        _compiled_follower(params, wait=True)


def path_feedback(a_perp_mps2: float, e_error_m: float, sigma_error_rad: float,
                  speed_mps: float, natural_frequency_radps: float, limit_mps2: float) -> float:
    """The plan's lateral acceleration with a critically damped feedback of the car's distance
    from the plan's path, beyond the paper (``ControllerSettings.path_feedback_radps``,
    docs/controller.md, the controller variants): a_perp + w^2 (e_plan - e) + 2 w v (sigma_plan
    - sigma), both errors taken at the car's s, within +-``limit_mps2`` (the plan's own bound
    (12f), mu_hat g / k: the follower's direction (20) never turns further from braking than a
    plan may). The paper's follower (20)-(38) tracks the plan's accelerations alone and leaves
    the path to the next plan; between two plans the car drifts from it where it lags a
    reversal. On the plan (both errors 0) it is a_perp as it is."""
    omega = natural_frequency_radps
    a_perp = a_perp_mps2 + omega * omega * e_error_m + 2.0 * omega * speed_mps * sigma_error_rad
    return -limit_mps2 if a_perp < -limit_mps2 else (limit_mps2 if a_perp > limit_mps2 else a_perp)


def follower_step(params: FollowerParams, state: FollowerState, meas: Measurement,
                  av: float, a_perp: float, sigma: float, dt_s: float) -> FollowerOutput:
    """One sample of the follower, (20)-(38); updates ``state`` in place and returns the
    command. ``params.compiled``: the equations' compiled function (once it is built, see
    ``prepare``), else Python floats."""
    follower = _compiled_follower(params) if params.compiled else None
    if follower is not None:
        alpha, fz, torque, des_front = meas.alpha, meas.fz, state.brake_torque_nm, \
            state.alpha_des_front
        _PACK_INPUTS(follower.inputs, 0, meas.dpsi, meas.vx, meas.vy, meas.r, meas.delta,
                     meas.vx_dot, meas.vy_dot, alpha[0], alpha[1], alpha[2], alpha[3],
                     fz[0], fz[1], fz[2], fz[3], av, a_perp, sigma, dt_s,
                     state.lambda_, state.alpha_des_rear, des_front[0], des_front[1],
                     torque[0], torque[1], torque[2], torque[3],
                     1.0 if state.initialised else 0.0)
        follower.evaluate()
        values = _UNPACK_OUTPUTS(follower.outputs)
    else:
        values = _follower_equations(FLOAT_MATH, params, meas, av, a_perp, sigma, dt_s,
                                     state.lambda_, state.alpha_des_rear, state.alpha_des_front,
                                     state.brake_torque_nm, state.initialised)
    (steer_rate, t_1, t_2, t_3, t_4, theta_s, theta_v, mz_des, mz_est, lam, alpha_star_rear,
     alpha_des_rear, alpha_star_1, alpha_star_2, alpha_des_1, alpha_des_2) = values
    state.lambda_ = lam
    state.alpha_des_rear = alpha_des_rear
    state.alpha_des_front = [alpha_des_1, alpha_des_2]
    state.brake_torque_nm = [t_1, t_2, t_3, t_4]
    state.initialised = True
    return FollowerOutput(
        steer_rate, (t_1, t_2, t_3, t_4), theta_s, theta_v, mz_des, mz_est, lam,
        alpha_star_rear, alpha_des_rear, (alpha_star_1, alpha_star_2), (alpha_des_1, alpha_des_2))
