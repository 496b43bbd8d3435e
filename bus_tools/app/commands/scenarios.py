"""``moose-hil scenarios``: the built-in scenarios."""

from __future__ import annotations


def cmd_scenarios(args) -> int:
    from plant.scenario import BUILTIN_SCENARIOS, SCENARIO_DESCRIPTIONS
    for name, scenario in BUILTIN_SCENARIOS.items():
        print(f"{name:10s} {SCENARIO_DESCRIPTIONS[name]}; {scenario.initial_speed_kmh:g} km/h, "
              f"ends at {scenario.end_s_m:g} m")
    print("\nor a TOML file: see the README (name, initial_speed_kmh, road_half_width_m, end_s_m, "
          "[[curvature]], [obstacle])")
    return 0


def add_parser(sub) -> None:
    """``moose-hil scenarios`` and its options."""
    scen = sub.add_parser("scenarios", help="list the built-in scenarios")
    scen.set_defaults(func=cmd_scenarios)
