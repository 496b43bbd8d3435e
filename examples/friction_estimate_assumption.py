#!/usr/bin/env python3
"""How far the friction estimate's assumption carries (docs/controller.md, the friction
estimate from the wheels): the ECU knows its tyres' shape exactly and reads noise-free wheel
speeds. This gives it a wrong shape (the plant's unchanged), or noisy wheel speeds, and prints
what the estimate read and how each run ended. In process, with the wheel-slip limit; under 3
minutes for everything on one AMD EPYC vCPU.

    python examples/friction_estimate_assumption.py                  # shapes and noise
    python examples/friction_estimate_assumption.py --shapes exact "bx x0.8" --noise 0.5
    python examples/friction_estimate_assumption.py --cases "dry straight" --noise

The cases: the paper's straight and left runs (dry), and the tests' wet left curve at 90 km/h
(the moose 26 m ahead at edge 1.0 m, curvature 0.006 1/m, half width 2.5 m) with the tyres at
0.7 and 0.5 of the dry road's friction; the ECU's mu_hat is the dry road's 1.07.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

from bus_tools.app.closed_loop import run_closed_loop
from ecu.controller import Controller, ControllerSettings
from ecu.friction_estimate import FRONT_TYRE_SHAPE, REAR_TYRE_SHAPE, FrictionEstimateParams
from ecu.variants import controller_settings
from ecu.wheel_slip import WheelSlipParams
from plant.scenario import BUILTIN_SCENARIOS, scenario_from_dict

SHAPES = {
    # the ECU's tyre shape: each axle's coefficient times a factor, or set to a value
    "exact": {},
    "bx x0.8": {"bx": ("x", 0.8)}, "bx x1.25": {"bx": ("x", 1.25)},
    "cx x0.9": {"cx": ("x", 0.9)}, "cx x1.1": {"cx": ("x", 1.1)},
    "ex=0": {"ex": ("=", 0.0)}, "ex=0.7": {"ex": ("=", 0.7)},
}
NOISE_SEEDS = (1, 2)


def wet_left_curve(friction: float):
    return scenario_from_dict({
        "name": f"wet{friction}-left", "initial_speed_kmh": 90.0, "road_half_width_m": 2.5,
        "end_s_m": 80.0, "friction": friction,
        "curvature": [{"from_s_m": 0.0, "kappa_per_m": 0.006}],
        "obstacle": {"from_s_m": 26.0, "to_s_m": 28.0, "edge_m": 1.0}})


CASES = {
    "dry straight": ("paper", lambda: BUILTIN_SCENARIOS["straight"]),
    "dry left": ("paper", lambda: BUILTIN_SCENARIOS["left"]),
    "wet 0.7": ("paper", lambda: wet_left_curve(0.7)),
    "wet 0.7 robust": ("robust", lambda: wet_left_curve(0.7)),
    "wet 0.5": ("paper", lambda: wet_left_curve(0.5)),
}


class NoisyWheelSpeeds(Controller):
    """The controller, its wheel speeds with Gaussian noise of ``sigma_radps`` on every sample
    of every wheel."""

    def __init__(self, settings: ControllerSettings, sigma_radps: float, seed: int) -> None:
        super().__init__(settings)
        self._rng, self._sigma = np.random.default_rng(seed), sigma_radps

    def step(self, time_ns, s, e, meas, dt_s):
        noisy = tuple(w + self._rng.normal(0.0, self._sigma) for w in meas.omega)
        return super().step(time_ns, s, e, replace(meas, omega=noisy), dt_s)


def shape(name: str):
    """The front and rear ``TyreShape`` of ``SHAPES[name]``."""
    tyres = []
    for tyre in (FRONT_TYRE_SHAPE, REAR_TYRE_SHAPE):
        changed = {key: getattr(tyre, key) * value if how == "x" else value
                   for key, (how, value) in SHAPES[name].items()}
        tyres.append(replace(tyre, **changed))
    return tuple(tyres)


def run(case: str, tyres=None, sigma_radps: float = 0.0, seed: int = 0) -> dict:
    kind, scenario = CASES[case]
    estimate = FrictionEstimateParams() if tyres is None else FrictionEstimateParams(tyres=tyres)
    settings = controller_settings(kind, None, replace(
        ControllerSettings(), wheel_slip=WheelSlipParams(), friction_estimate=estimate))
    controller = (NoisyWheelSpeeds(settings, sigma_radps, seed) if sigma_radps > 0
                  else Controller(settings))
    summary = run_closed_loop(scenario(), controller=controller, keep_trace=False).summary
    report = summary["friction_estimate"]
    return {"share": report["friction_share"], "mu_hat": report["mu_hat_final"],
            "changes": len(report["changes"]),
            "last_change_s": max((c["s_m"] for c in report["changes"]), default=None),
            "collision": summary["collision"], "clearance_m": summary["min_obstacle_clearance_m"],
            "past_edge_m": summary["max_past_edge_m"]}


def row(label: str, case: str, result: dict) -> str:
    share = "none" if result["share"] is None else f"{result['share']:.3f}"
    last = "" if result["last_change_s"] is None else f"{result['last_change_s']:.2f}"
    return (f"{label:<14} {case:<15} {share:>6} {result['mu_hat']:>6.2f} {result['changes']:>7}"
            f" {last:>7} {str(result['collision']):>9} {result['clearance_m']:>9.3f}"
            f" {result['past_edge_m']:>9.2f}")


HEADER = (f"{'':<14} {'case':<15} {'share':>6} {'mu_hat':>6} {'changes':>7} {'last s':>7}"
          f" {'collision':>9} {'clear m':>9} {'past edge':>9}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shapes", nargs="*", default=list(SHAPES), metavar="SHAPE",
                        help=f"the ECU's tyre shapes, of: {', '.join(SHAPES)} (none: skip)")
    parser.add_argument("--noise", nargs="*", type=float, default=[0.1, 0.5, 2.0],
                        metavar="RAD_PER_S", help="wheel-speed noise levels, seeds "
                        f"{NOISE_SEEDS} each (none: skip)")
    parser.add_argument("--cases", nargs="+", default=list(CASES), metavar="CASE",
                        help=f"of: {', '.join(CASES)}")
    args = parser.parse_args(argv)
    for name in args.shapes:
        if name not in SHAPES:
            parser.error(f"--shapes: {name!r}: expected one of {', '.join(SHAPES)}")
    for case in args.cases:
        if case not in CASES:
            parser.error(f"--cases: {case!r}: expected one of {', '.join(CASES)}")
    if any(sigma <= 0 for sigma in args.noise):
        parser.error("--noise: expected levels > 0 rad/s")
    print(HEADER, flush=True)
    for name in args.shapes:
        for case in args.cases:
            print(row(f"shape {name}", case, run(case, tyres=shape(name))), flush=True)
    for sigma in args.noise:
        for seed in NOISE_SEEDS:
            for case in args.cases:
                print(row(f"noise {sigma:g} s{seed}", case, run(case, None, sigma, seed)),
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
