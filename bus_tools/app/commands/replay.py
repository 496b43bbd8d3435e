"""``moose-hil replay``: drive the plant with a log's ECU_COMMAND frames and compare
its states with the recorded ones.
"""

from __future__ import annotations

import os

from ..options import CliError, kmh_at_obstacle, write_json


REPLAY_MISMATCH_EXIT = 3
"""``moose-hil replay``: the replayed states differ from the recorded ones (bad input: 1)."""


def cmd_replay(args) -> int:
    from plant.scenario import load_scenario
    from bus_tools.can.codec import load_database
    from ..replay import replay
    scenario = load_scenario(args.scenario)
    secoc = False  # the run's key is usually gone: check the MACs only with a key given
    if args.secoc_key_file or os.environ.get("MOOSE_HIL_SECOC_KEY"):
        from bus_tools.can.secoc import SecocConfig
        secoc = SecocConfig.from_sources(key_file=args.secoc_key_file)
    report = replay(args.log, scenario, mode=args.mode, secoc=secoc)
    if not report.commands and not report.recorded_states:
        raise CliError(f"log file {args.log!r} has no valid ECU_COMMAND and no PLANT_STATE "
                       f"frame ({report.frames} frames): expected a bus log of a moose-hil run "
                       "or of an ECU's commands on dbc/moose_hil.dbc")
    if args.json:
        write_json(args.json, report.as_dict())
    units = {sig.name: sig.unit or "" for sig in
             load_database().get_message_by_name("PLANT_STATE").signals}
    print(f"replay {args.log} on {report.scenario} ({report.mode}): {report.frames} frames, "
          f"{report.commands} commands, {report.recorded_states} recorded states")
    print(f"  {report.ticks_replayed} ticks replayed, commands applied "
          f"{report.commands_applied}, refused {report.commands_refused}, ticks holding the "
          f"previous command {report.ticks_without_new_command}"
          + (f", fallback from tick {report.fallback_tick}" if report.fallback_tick is not None
             else ""))
    if report.ambiguous_ticks_resolved:
        print(f"  {report.ambiguous_ticks_resolved} ticks whose command the log's timestamps "
              "left open (within 250 us of the cut-off): taken as the next state shows")
    if report.log_rejected:
        print(f"  frames of the log the plant's checks reject: {report.log_rejected}")
    j = report.judged
    print(f"  replayed run: v at obstacle {kmh_at_obstacle(j)}, clearance "
          f"{j['min_obstacle_clearance_m']:.2f} m, collision {j['collision']}, off road "
          f"{j['off_road']}, final speed {j['final_speed_kmh']:.1f} km/h; {report.ended}")
    if not report.recorded_states:
        print("  no PLANT_STATE in the log: nothing to compare")
        return 0
    if report.identical:
        print(f"  identical to the bit: {report.ticks_identical} of {report.ticks_compared} "
              "states")
        return 0
    print(f"  MISMATCH: {report.ticks_identical} of {report.recorded_states} recorded states "
          f"identical; first diverging tick {report.first_diverging_tick} "
          f"({', '.join(report.first_diverging_signals) or '-'})")
    if report.max_abs_diff:
        print("  max |replayed - recorded|: " + ", ".join(
            f"{name} {diff:.3g} {units.get(name, '')}".rstrip()
            for name, diff in report.max_abs_diff.items()))
    return REPLAY_MISMATCH_EXIT


def add_parser(sub) -> None:
    """``moose-hil replay`` and its options."""
    rep = sub.add_parser("replay", help="drive the plant with a log's ECU_COMMAND frames and "
                                        "compare its states with the recorded ones")
    rep.add_argument("log", metavar="LOG", help="a bus log: .log (candump) .blf .asc .trc .csv "
                                                ".mf4")
    rep.add_argument("--scenario", required=True, help="the scenario of the recorded run "
                                                       "(built-in name or TOML file)")
    rep.add_argument("--mode", choices=("lockstep", "realtime"),
                     help="the recorded run's timing (default: what its PLANT_STATUS says)")
    rep.add_argument("--secoc-key-file", metavar="PATH",
                     help="check the commands' MACs with this key (default: not checked, the "
                          "run's key is usually gone)")
    rep.add_argument("--json", metavar="PATH", help="write the comparison (JSON)")
    rep.set_defaults(func=cmd_replay)
