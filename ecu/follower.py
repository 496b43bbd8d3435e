"""The acceleration follower (docs/controller.md; the paper's Section 4), all ten steps.

Runs on every state sample (1 kHz). Pure code: the step takes the sample, the plan's reference at
the car's s, the time step, and its small explicit state (lambda, three filter states, the last
brake torques); it returns the command and its internals. No clock is read.

Plain ``math`` on Python floats: about 200 scalar operations, cheaper than any array call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

WHEELS = range(4)
# module-level aliases: the step runs at 1 kHz and attribute look-ups are a fair share of it
_cos, _sin, _atan, _atan2, _tanh, _exp, _sqrt = (math.cos, math.sin, math.atan, math.atan2,
                                                 math.tanh, math.exp, math.sqrt)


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
    """Step size S of the lambda update (24)."""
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

    @property
    def lr_m(self) -> float:
        return -self.lx_m[2]

    @property
    def mz_limit_nm(self) -> float:
        """Saturation of the desired yaw moment: m g w / 2."""
        return self.mass_kg * self.gravity_mps2 * self.half_track_m / 2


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


def inverse_tyre(fy_desired: float, fz: float, muy: float, b_star: float, c_star: float) -> float:
    """Slip angle that gives ``fy_desired`` with the friction-limit model (32), i.e. (33)."""
    ratio = fy_desired / (fz * muy) if fz > 1.0 else 0.0
    ratio = max(-1.0, min(1.0, ratio))
    return math.tan(math.asin(ratio) / c_star) / b_star


def friction_limit_tyre(alpha: float, fz: float, muy: float, b_star: float, c_star: float) -> float:
    """The friction-limit lateral tyre model (32): Fy = Fz muy sin(C* atan(B* alpha))."""
    return fz * muy * math.sin(c_star * math.atan(b_star * alpha))


def select_steer_rate(rate_1: float, rate_2: float, alpha_1: float, alpha_2: float) -> float:
    """(37): the rate that reduces the front slip angles most (lower along sign(alpha_1+alpha_2))."""
    alpha_sign = math.copysign(1.0, alpha_1 + alpha_2) if alpha_1 + alpha_2 != 0 else 0.0
    return rate_1 if rate_1 * alpha_sign < rate_2 * alpha_sign else rate_2


def brake_force(fx_desired: float, fz: float, mux: float, alpha: float) -> float:
    """(38b)-(38c): clamp between a locked wheel, -mux Fz cos(alpha), and zero."""
    fx_min = -mux * fz * math.cos(alpha)
    return min(max(fx_desired, fx_min), 0.0)


def follower_step(params: FollowerParams, state: FollowerState, meas: Measurement,
                  av: float, a_perp: float, sigma: float, dt_s: float) -> FollowerOutput:
    """One sample of the follower; updates ``state`` in place and returns the command."""
    p = params
    mux, muy, by, cy, lx, ly = p.mux, p.muy, p.by, p.cy, p.lx_m, p.ly_m
    vx = max(meas.vx, p.min_speed_mps)
    deltas = (meas.delta, meas.delta, 0.0, 0.0)

    # Step 1: centre-of-mass reference (20)-(23)
    theta_s = _atan2(p.k_ellipse**2 * a_perp, av) + sigma
    theta_v = theta_s - meas.dpsi
    cos_v, sin_v = _cos(theta_v), _sin(theta_v)

    # Step 2: per-wheel directions (27)
    px = [_cos(theta_v - deltas[i]) for i in WHEELS]
    py = [_sin(theta_v - deltas[i]) for i in WHEELS]

    # Step 3: desired lumped rear slip angle (30), (33)
    fz_rear = meas.fz[2] + meas.fz[3]
    mux_r, muy_r = mux[2], muy[2]
    fy_star_rear = fz_rear * muy_r * _sin(_atan2(muy_r * py[2], mux_r * px[2]))
    alpha_star_rear = inverse_tyre(fy_star_rear, fz_rear, muy_r, p.b_star_rear, p.c_star_rear)

    if not state.initialised:
        state.alpha_des_rear = alpha_star_rear
        state.initialised = True

    # Step 4: desired yaw moment (34), filter integrated exactly over the step
    alpha_des_rate = (alpha_star_rear - state.alpha_des_rear) / p.tau_rear_s
    state.alpha_des_rear += (alpha_star_rear - state.alpha_des_rear) * (
        1.0 - _exp(-dt_s / p.tau_rear_s))
    rear_lateral = meas.vy - p.lr_m * meas.r
    beta_e = -state.alpha_des_rear - rear_lateral / vx
    beta_e_dot = -alpha_des_rate - meas.vy_dot / vx + rear_lateral * meas.vx_dot / vx**2
    mz_des = p.yaw_inertia_kgm2 * (-2 * p.omega * beta_e_dot - p.omega**2 * beta_e)
    mz_des = max(-p.mz_limit_nm, min(p.mz_limit_nm, mz_des))

    # Step 5: yaw-moment estimate with the friction-ellipse tyre model (25)-(26)
    fy0 = [0.0] * 4
    mz_est = 0.0
    for i in WHEELS:
        fz_i = meas.fz[i]
        fy0[i] = muy[i] * fz_i * _sin(cy[i] * _atan(by[i] * meas.alpha[i]))
        fx_i = state.brake_torque_nm[i] / p.wheel_radius_m                          # (25b) T/Re
        usage = fx_i / (mux[i] * fz_i) if fz_i > 1.0 else 0.0
        fy_i = fy0[i] * _sqrt(max(1.0 - usage * usage, 0.0))                    # (25c)
        cd, sd = _cos(deltas[i]), _sin(deltas[i])
        fvx = fx_i * cd - fy_i * sd
        fvy = fx_i * sd + fy_i * cd
        mz_est += lx[i] * fvy - ly[i] * fvx

    # Step 6: lambda update (24) with saturation
    lam = state.lambda_ + p.step_s * _tanh(p.eps * (mz_des - mz_est))
    lam = max(-p.lambda_max, min(p.lambda_max, lam))
    state.lambda_ = lam

    # Step 7: modified directions including the yaw moment (28)
    ptx, pty = [0.0] * 4, [0.0] * 4
    for i in WHEELS:
        theta_i = _atan2(sin_v + lam * lx[i], cos_v - lam * ly[i])
        ptx[i] = _cos(theta_i - deltas[i])
        pty[i] = _sin(theta_i - deltas[i])

    # Steps 8-9: desired front slip angles (31), (33); steering rate (35)-(37)
    alpha_star_front = [0.0, 0.0]
    rates = [0.0, 0.0]
    for i in (0, 1):
        if abs(pty[i]) < abs(py[i]):                                                 # (31a)
            phx, phy = ptx[i], pty[i]
        else:
            phx, phy = px[i], py[i]
        fz_i = meas.fz[i]
        fy_star = fz_i * muy[i] * _sin(_atan2(muy[i] * phy, mux[i] * phx))
        alpha_star_front[i] = inverse_tyre(fy_star, fz_i, muy[i], p.b_star_front,
                                           p.c_star_front)
        state.alpha_des_front[i] += (alpha_star_front[i] - state.alpha_des_front[i]) * (
            1.0 - _exp(-dt_s / p.tau_front_s))
        wheel_vx = vx - ly[i] * meas.r
        wheel_vx = wheel_vx if abs(wheel_vx) > p.min_speed_mps else p.min_speed_mps
        rates[i] = (p.k_steer * (state.alpha_des_front[i] - meas.alpha[i])
                    + meas.vy_dot / wheel_vx
                    - meas.vx_dot * (meas.vy + lx[i] * meas.r) / wheel_vx**2)     # (36)
    steer_rate = select_steer_rate(rates[0], rates[1], meas.alpha[0], meas.alpha[1])  # (37)

    # Step 10: brake torques (38), only braking, scaled by gamma_T
    torques = [0.0] * 4
    for i in WHEELS:
        fz_i = meas.fz[i]
        if fz_i <= 1.0:
            continue
        fx_star = mux[i] * fz_i * _cos(_atan2((fy0[i] / fz_i) * pty[i],
                                                        mux[i] * ptx[i]))          # (38a)
        torques[i] = p.gamma_t * p.wheel_radius_m * brake_force(fx_star, fz_i, mux[i],
                                                                meas.alpha[i])      # (38d)
    state.brake_torque_nm = torques

    return FollowerOutput(
        steer_rate_radps=steer_rate, brake_torque_nm=tuple(torques), theta_s=theta_s,
        theta_v=theta_v, mz_des=mz_des, mz_est=mz_est, lambda_=lam,
        alpha_star_rear=alpha_star_rear, alpha_des_rear=state.alpha_des_rear,
        alpha_star_front=tuple(alpha_star_front), alpha_des_front=tuple(state.alpha_des_front))
