"""The friction estimate (beyond the paper; docs/controller.md, the friction estimate).

The paper's ECU plans with a fixed mu_hat (Table 3: 1.07, 90 % of the lumped friction of
Table 2's tyres). On a road with less friction its plans and its brake torques (38) ask for
forces the tyres do not have. A braked wheel says what the road gives:

- its longitudinal force, from the wheel's own spin balance (the plant's (59), docs/model.md),
  F_x = (T - I_w omega_dot) / R_e, with T the brake torque commanded for the last step and
  omega_dot the change of the measured wheel speed over it;
- the tyre's longitudinal force per unit load on Table 2's dry road at the wheel's measured
  slip ratio and slip angle, f_x(kappa, alpha) = Gx Fx0 of (44), (46), (48) (``TyreShape``);
- their ratio F_x / (F_z f_x) is the road's friction as a share of the dry road's: the plant's
  ``friction`` scales every tyre's mux and muy (docs/model.md).

Only wheels braked past their tyre's peak slip count (``slip_saturated``), as anti-lock braking
finds the road's grip: there the force hardly depends on the slip, so an error in the tyre's
shape hardly moves the estimate, while below the peak it is the slope that decides. A locked
wheel says nothing either (``slip_locked``): its spin balance no longer holds. The estimate is
``dry_mu_hat`` times the mean share of the wheels counted so far, rounded down to a step and
never above the ECU's own mu_hat; it comes into use once it is below ``lower_below`` of that,
and from then on rises a step only once clear of it by ``rise_hysteresis``.

The ECU knows the tyre's shape here exactly as the plant has it (Table 2); only the road's
friction is unknown. That is the estimate's assumption, and its limit (docs/controller.md).

Pure: the measured sample, the torques and the time (integer nanoseconds) in, the estimate out;
no clock is read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .wheel_slip import slip_ratios


@dataclass(frozen=True)
class TyreShape:
    """One axle's longitudinal Magic Formula (44) and its combined-slip weight Gx (46), as
    Table 2 gives them for the dry road (docs/model.md, tyres)."""

    mux: float
    """Peak longitudinal friction coefficient."""
    bx: float
    """Longitudinal stiffness factor."""
    cx: float
    """Longitudinal shape factor."""
    ex: float
    """Longitudinal curvature factor."""
    cxa: float = 1.092
    """Shape factor of Gx."""
    bx1: float = 12.35
    """First stiffness factor of Gx."""
    bx2: float = -10.77
    """Second stiffness factor of Gx."""

    def force_per_load(self, slip_ratio: float, slip_angle_rad: float) -> float:
        """Fx / Fz = Gx Fx0 (48) on the dry road."""
        bk = self.bx * slip_ratio
        fx0 = self.mux * math.sin(self.cx * math.atan(bk - self.ex * (bk - math.atan(bk))))
        gx = math.cos(self.cxa * math.atan(self.bx1 * math.cos(math.atan(self.bx2 * slip_ratio))
                                           * slip_angle_rad))
        return gx * fx0


FRONT_TYRE_SHAPE = TyreShape(mux=1.1959, bx=11.6848, cx=1.685, ex=0.37729)
REAR_TYRE_SHAPE = TyreShape(mux=1.2027, bx=11.1217, cx=1.685, ex=0.36192)


@dataclass(frozen=True)
class FrictionEstimateParams:
    """Which wheels count, and how the estimate follows from them."""

    slip_saturated: float = 0.10
    """A braked wheel counts where its slip ratio is below -this: past its tyre's peak (Table
    2's tyres peak at |kappa| 0.13-0.14; the wheel-slip limit starts releasing here too)."""
    slip_locked: float = 0.5
    """... and above -this: a wheel slipping more is sliding or locked."""
    hold_s: float = 0.02
    """How long a wheel must stay past the peak before it counts (20 steps of 1 ms)."""
    min_samples: int = 20
    """The estimate comes into use only from this many wheel samples on (5 ms of four wheels):
    over the bus in real time the first few, with the torque of a step that the plant may
    have applied a step late, moved the first estimate by a step of 0.05 and back."""
    dry_mu_hat: float = 1.07
    """The mu_hat of Table 2's dry road (Table 3): the estimate is this times the measured
    share of the dry road's friction."""
    lower_below: float = 0.9
    """The estimate comes into use once it is below this fraction of the ECU's own mu_hat."""
    step: float = 0.05
    """mu_hat is rounded down to a multiple of this, so that a run uses a few planners, each
    built once."""
    rise_hysteresis: float = 0.025
    """Once in use, mu_hat goes back up a step only where the estimate is this much above it
    (it goes down as soon as it is below). Without it a road whose estimate sits on a step
    (0.7 of the dry road's friction: 1.07 x 0.7 = 0.749) switches planners every few samples:
    with wheel speeds 0.1 rad/s noisy, 0.70 and 0.75 alternated 318 times in one run
    (docs/controller.md, the friction estimate from the wheels)."""
    min_mu_hat: float = 0.2
    """The estimate never goes below this."""
    min_speed_mps: float = 5.0
    """Below this wheel speed over the ground a wheel is not counted (the slip ratio is
    ill-defined near standstill)."""
    min_force_per_load: float = 0.05
    """Nor where the tyre's dry force per unit load f_x is smaller than this (the ratio would
    divide by nearly nothing)."""
    wheel_inertia_kgm2: float = 2.0
    """The wheel's spin inertia I_w (Table 2)."""
    tyres: tuple[TyreShape, TyreShape] = field(default=(FRONT_TYRE_SHAPE, REAR_TYRE_SHAPE))
    """The front and the rear tyre's shape."""

    def values_below(self, mu_hat: float) -> tuple[float, ...]:
        """Every mu_hat the estimate can give below the ECU's ``mu_hat`` (the planners a real-
        time ECU builds before its run)."""
        top = math.floor(mu_hat / self.step + 1e-9)
        values = {max(self.min_mu_hat, round(k * self.step, 9)) for k in range(top, 0, -1)}
        return tuple(sorted((v for v in values if v < mu_hat), reverse=True))

    def __post_init__(self) -> None:
        if not 0.0 < self.slip_saturated < self.slip_locked <= 1.0:
            raise ValueError(f"friction estimate: expected 0 < slip_saturated < slip_locked "
                             f"<= 1, got {self.slip_saturated!r} and {self.slip_locked!r}")
        if not 0.0 < self.lower_below <= 1.0:
            raise ValueError(f"friction estimate: lower_below {self.lower_below!r}: expected "
                             f"within (0, 1]")
        if not (self.hold_s >= 0.0 and self.step > 0.0 and self.min_mu_hat > 0.0
                and self.dry_mu_hat > 0.0 and self.wheel_inertia_kgm2 >= 0.0
                and self.min_force_per_load > 0.0 and self.min_samples >= 1):
            raise ValueError("friction estimate: expected hold_s >= 0, step, min_mu_hat, "
                             "dry_mu_hat and min_force_per_load > 0, wheel_inertia_kgm2 >= 0, "
                             "min_samples >= 1")
        if not 0.0 <= self.rise_hysteresis < self.step:
            raise ValueError(f"friction estimate: rise_hysteresis {self.rise_hysteresis!r}: "
                             f"expected within [0, step {self.step!r})")


@dataclass(frozen=True)
class FrictionEvent:
    """One change of mu_hat."""

    time_s: float
    friction_share: float
    """The mean measured share of the dry road's friction, over the wheels counted so far."""
    samples: int
    """How many wheel samples it is the mean of."""
    mu_hat_before: float
    mu_hat: float


class FrictionEstimator:
    """The running estimate of one run (``FrictionEstimateParams``); ``update`` on every
    sample."""

    def __init__(self, params: FrictionEstimateParams, mu_hat: float) -> None:
        self.params = params
        self.initial_mu_hat = mu_hat
        self.mu_hat = mu_hat
        self.in_use = False
        """The estimate has come into use (below ``lower_below`` of the ECU's mu_hat once)."""
        self.events: list[FrictionEvent] = []
        self._share_sum = 0.0
        self._samples = 0
        self._saturated_since_ns: list[int | None] = [None] * 4
        self._last: tuple[int, tuple] | None = None  # time and wheel speeds of the last sample

    def _rounded(self, candidate: float) -> float:
        """``candidate`` rounded down to a step, within [min_mu_hat, the ECU's mu_hat] (the
        small offset keeps an exact multiple where it is; round: 0.7, not 0.7000000000000001,
        the same values as ``values_below``)."""
        p = self.params
        return min(self.initial_mu_hat, max(
            p.min_mu_hat, round(math.floor(candidate / p.step + 1e-9) * p.step, 9)))

    @property
    def friction_share(self) -> float | None:
        """The mean measured share of the dry road's friction so far (None: no wheel yet)."""
        return self._share_sum / self._samples if self._samples else None

    def update(self, time_ns: int, vx_mps: float, vy_mps: float, yaw_rate_radps: float,
               steer_rad: float, omega_radps, alpha_rad, fz_n, torque_nm,
               wheel_radius_m: float, lx_m, ly_m) -> float | None:
        """The new mu_hat where this sample changes it, else None. ``torque_nm``: the brake
        torques (<= 0) commanded for the step that ends at this sample (None: not known)."""
        p = self.params
        last, self._last = self._last, (time_ns, tuple(omega_radps))
        if last is None or torque_nm is None or time_ns <= last[0]:
            return None
        dt_s = (time_ns - last[0]) * 1e-9
        ratios = slip_ratios(omega_radps, vx_mps, vy_mps, yaw_rate_radps, steer_rad,
                             wheel_radius_m, lx_m, ly_m, p.min_speed_mps)
        counted = 0
        for i, kappa in enumerate(ratios):
            if kappa is None or not -p.slip_locked < kappa < -p.slip_saturated or \
                    torque_nm[i] >= 0.0 or fz_n[i] <= 1.0:
                self._saturated_since_ns[i] = None
                continue
            if self._saturated_since_ns[i] is None:
                self._saturated_since_ns[i] = time_ns
            if (time_ns - self._saturated_since_ns[i]) * 1e-9 < p.hold_s:
                continue
            dry = p.tyres[0 if i < 2 else 1].force_per_load(kappa, alpha_rad[i])
            if abs(dry) < p.min_force_per_load:
                continue
            omega_dot = (omega_radps[i] - last[1][i]) / dt_s
            force_n = (torque_nm[i] - p.wheel_inertia_kgm2 * omega_dot) / wheel_radius_m
            self._share_sum += force_n / (fz_n[i] * dry)
            self._samples += 1
            counted += 1
        if not counted or self._samples < p.min_samples:
            return None
        share = self._share_sum / self._samples
        candidate = p.dry_mu_hat * share
        if not self.in_use and candidate >= p.lower_below * self.initial_mu_hat:
            return None
        estimate = self._rounded(candidate)
        if self.in_use and estimate > self.mu_hat:
            # up only once clear of the step by rise_hysteresis (down at once)
            estimate = max(self.mu_hat, self._rounded(candidate - p.rise_hysteresis))
        self.in_use = True
        if estimate == self.mu_hat:
            return None
        self.events.append(FrictionEvent(time_ns * 1e-9, share, self._samples, self.mu_hat,
                                         estimate))
        self.mu_hat = estimate
        return estimate
