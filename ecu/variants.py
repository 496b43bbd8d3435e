"""The controllers the ECU can run, and the ECU's friction estimate.

- ``paper``: the planner (12) and follower of docs/controller.md, Tables 3 and 4 as
  printed. The default.
- ``aeb``: the baseline every new car has: straight-line braking at the friction limit from
  detection, never steering (``ControllerSettings.kind``).
- ``robust``: the paper's, but braking alone where it stops the car short of the obstacle, and
  the first plan from detection instead of after 2 m of straight braking (in lockstep and in
  process; docs/controller.md, the controller variants).

The friction estimate ``mu_hat`` is the planner's nominal friction (Table 3: 1.07, 90 % of the
lumped longitudinal friction of Table 2's tyres). An ECU that estimates a wetter road
(``mu_hat`` below 1.07) plans with it and scales the tyre friction its follower assumes
(mux_i, muy_i of steps 3, 5, 8 and 10) by the same factor ``mu_hat / 1.07``, so that brake
torques (38) aim at the friction it believes in instead of locking the wheels. At 1.07 nothing
changes: the paper's controller exactly.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI reads CONTROLLER_KINDS without loading casadi
    from .controller import ControllerSettings

CONTROLLER_KINDS = ("paper", "aeb", "robust")
"""Every value of ``--controller`` and of the sweep's ``[run] controller``."""
FRICTION_EXCESS_MAX = 10.0
"""The largest ``ControllerSettings.friction_excess`` a command line or sweep accepts (a
fraction of mu_hat; above 0)."""


class VariantError(ValueError):
    """An unknown controller kind or a friction estimate out of range."""


def controller_settings(kind: str = "paper", mu_hat: float | None = None,
                        base: ControllerSettings | None = None) -> ControllerSettings:
    """``base`` (default: ``ControllerSettings()``) with the controller ``kind`` and the
    friction estimate ``mu_hat`` (None: the paper's 1.07, ``base`` unchanged)."""
    from .controller import ControllerSettings
    base = base if base is not None else ControllerSettings()
    if kind not in CONTROLLER_KINDS:
        raise VariantError(f"controller {kind!r}: expected one of {', '.join(CONTROLLER_KINDS)}")
    settings = replace(base, kind=kind)
    if mu_hat is None or mu_hat == base.planner.mu_hat:
        return settings
    if not 0.05 <= mu_hat <= 2.5:
        raise VariantError(f"mu_hat {mu_hat!r}: expected a friction estimate in [0.05, 2.5]")
    scale = mu_hat / base.planner.mu_hat
    follower = replace(base.follower, mux=tuple(m * scale for m in base.follower.mux),
                       muy=tuple(m * scale for m in base.follower.muy))
    return replace(settings, planner=replace(base.planner, mu_hat=mu_hat), follower=follower)
