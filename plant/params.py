"""Vehicle parameters of the evaluation model (docs/model.md; the paper's Table 2)."""

from __future__ import annotations

from dataclasses import dataclass, field

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class TyreParams:
    """Magic Formula coefficients of one axle (the paper's (44)-(49), docs/model.md)."""

    mux: float
    """Peak longitudinal friction coefficient."""
    bx: float
    """Longitudinal stiffness factor."""
    cx: float
    """Longitudinal shape factor."""
    ex: float
    """Longitudinal curvature factor."""
    muy: float
    """Peak lateral friction coefficient."""
    by: float
    """Lateral stiffness factor."""
    cy: float
    """Lateral shape factor."""
    ey: float
    """Lateral curvature factor."""
    cxa: float = 1.092
    """Shape factor of the combined-slip weight Gx."""
    bx1: float = 12.35
    """First stiffness factor of Gx."""
    bx2: float = -10.77
    """Second stiffness factor of Gx."""
    cyk: float = 1.081
    """Shape factor of the combined-slip weight Gy."""
    by1: float = 6.461
    """First stiffness factor of Gy."""
    by2: float = 4.196
    """Second stiffness factor of Gy."""


FRONT_TYRE = TyreParams(mux=1.1959, bx=11.6848, cx=1.685, ex=0.37729,
                        muy=0.93476, by=8.8626, cy=1.193, ey=-1.2076)
REAR_TYRE = TyreParams(mux=1.2027, bx=11.1217, cx=1.685, ex=0.36192,
                       muy=0.96146, by=9.3016, cy=1.193, ey=-1.1087)


@dataclass(frozen=True)
class VehicleParams:
    """Chassis parameters. Wheels: 1 front-left, 2 front-right, 3 rear-left, 4 rear-right."""

    mass_kg: float = 2100.0
    """Vehicle mass m."""
    yaw_inertia_kgm2: float = 3900.0
    """Yaw moment of inertia Izz."""
    cog_height_m: float = 0.5
    """Height h of the centre of mass."""
    wheel_radius_m: float = 0.3
    """Effective wheel radius Re."""
    wheel_inertia_kgm2: float = 2.0
    """Wheel spin inertia I_w."""
    relaxation_length_m: float = 0.3
    """Tyre relaxation length sigma_r of the slip-angle dynamics (42)."""
    drag_coefficient_kg_per_m: float = 0.36
    """Aerodynamic drag KD: drag force KD v^2 (counted once: docs/model.md, (52)-(53))."""
    half_track_m: float = 0.8
    """Half track width w (also the ly of each wheel)."""
    lx_m: tuple[float, float, float, float] = (1.3, 1.3, -1.5, -1.5)
    """Longitudinal wheel positions from the centre of mass."""
    ly_m: tuple[float, float, float, float] = (0.8, -0.8, 0.8, -0.8)
    """Lateral wheel positions from the centre of mass (positive left)."""
    tyres: tuple[TyreParams, TyreParams, TyreParams, TyreParams] = field(
        default=(FRONT_TYRE, FRONT_TYRE, REAR_TYRE, REAR_TYRE))
    """Tyre of each wheel."""
    gravity_mps2: float = GRAVITY_MPS2
    """Gravitational acceleration g."""

    @property
    def lr_m(self) -> float:
        """Distance from the centre of mass to the rear axle."""
        return -self.lx_m[2]

    @property
    def wheelbase_m(self) -> float:
        return self.lx_m[0] - self.lx_m[2]
