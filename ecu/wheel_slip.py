"""The wheel-slip limit (beyond the paper; docs/controller.md, the wheel-slip limit).

The follower's brake torques (38) aim at gamma_T of the friction the ECU believes in. When the
road has less, they lock the wheels: a locked tyre has no lateral force left (the combined
slip of (46)-(49)), the car can neither swerve nor hold the road, and it slides on in the
direction it points. What every car's anti-lock braking does is done here on the measured
wheel speeds: a wheel's torque is released as its slip ratio passes the tyre's peak, all of it
beyond ``WheelSlipParams.slip_released``. Where no wheel slips past the peak the torques are
returned as they are, to the bit.

Pure: the measured sample in, the torques out; no clock is read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class WheelSlipParams:
    """The wheel-slip limit's thresholds."""

    slip_peak: float = 0.10
    """Braking slip ratio |kappa| from which a wheel's torque is cut back. Table 2's tyres
    (the Magic Formula of docs/model.md) give their largest longitudinal force at |kappa| =
    0.13-0.14; this starts a little before it. A wheel braked well past its road's limit
    settles between the two thresholds (at 0.16 in the runs of docs/controller.md)."""
    slip_released: float = 0.25
    """|kappa| at which the whole torque is released; between the two the torque falls
    linearly."""
    min_speed_mps: float = 3.0
    """Below this wheel speed over the ground nothing is released: the slip ratio is ill-defined
    near standstill, and the ECU's 1 ms step is no longer short against the wheel's own
    dynamics there. The runs end at 1 m/s."""

    def __post_init__(self) -> None:
        if not 0.0 < self.slip_peak < self.slip_released <= 1.0:
            raise ValueError(f"wheel slip: expected 0 < slip_peak < slip_released <= 1, got "
                             f"{self.slip_peak!r} and {self.slip_released!r}")


def slip_ratios(omega_radps, vx_mps: float, vy_mps: float, yaw_rate_radps: float,
                steer_rad: float, wheel_radius_m: float, lx_m, ly_m,
                min_speed_mps: float) -> list[float | None]:
    """Each wheel's longitudinal slip ratio (Re omega - v_x,i) / v_x,i, with v_x,i its
    velocity along the wheel (the plant's (40) and (43), docs/model.md); None where v_x,i is
    under ``min_speed_mps``."""
    out = []
    for i in range(4):
        steer = steer_rad if i < 2 else 0.0
        wheel_vx = ((vx_mps - yaw_rate_radps * ly_m[i]) * math.cos(steer)
                    + (vy_mps + yaw_rate_radps * lx_m[i]) * math.sin(steer))
        out.append((wheel_radius_m * omega_radps[i] - wheel_vx) / wheel_vx
                   if wheel_vx >= min_speed_mps else None)
    return out


def limit_wheel_slip(params: WheelSlipParams, torques_nm, omega_radps, vx_mps: float,
                     vy_mps: float, yaw_rate_radps: float, steer_rad: float,
                     wheel_radius_m: float, lx_m, ly_m) -> tuple[float, float, float, float]:
    """The brake torques (<= 0) with each wheel's scaled by
    clip((slip_released - |kappa|) / (slip_released - slip_peak), 0, 1) where it brakes past
    ``slip_peak``; unchanged (the same floats) where it does not or rolls slower than
    ``min_speed_mps``."""
    ratios = slip_ratios(omega_radps, vx_mps, vy_mps, yaw_rate_radps, steer_rad,
                         wheel_radius_m, lx_m, ly_m, params.min_speed_mps)
    out = []
    for torque, kappa in zip(torques_nm, ratios):
        if kappa is None or kappa >= -params.slip_peak or torque >= 0.0:
            out.append(torque)
        else:  # kappa < -slip_peak: braking past the peak
            share = (params.slip_released + kappa) / (params.slip_released - params.slip_peak)
            out.append(torque * max(0.0, share))
    return tuple(out)
