"""``moose-hil plant``: the vehicle node."""

from __future__ import annotations

import sys

from ..options import (CliError, add_bus_options, add_busy_poll_option, add_log_option,
                       add_recording_options, busy_poll_us,
                       add_secoc_options, bus_config, kmh_at_obstacle, open_frame_log, recorder_for,
                       save_npz, secoc_config, write_json)


def cmd_plant(args) -> int:
    from plant.node import PlantNode, PlantSettings
    from plant.scenario import ScenarioError, load_scenario
    from bus_tools.can.bus import open_bus
    from bus_tools.can.node_bus import NodeBus
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise CliError(str(exc)) from exc
    from bus_tools.can.faults import FaultInjector, parse_faults
    faults = parse_faults(args.faults)
    config = bus_config(args)
    settings = PlantSettings(
        mode=args.mode, until_s_m=args.until_s, wait_for_ecu_s=args.wait_for_ecu_s,
        realtime_priority=args.rt_priority, lockstep_busy_poll_us=busy_poll_us(args),
        lockstep_resend_ms=50.0 if (faults.drop or faults.corrupt) else 0.0,
        stop_at_s_m=faults.stop_at_s_m if faults.stop_node == "plant" else None)
    injector = FaultInjector(faults, salt=1) if faults.any_frame_faults else None
    frame_log = open_frame_log(args, config)
    node_bus = NodeBus(open_bus(config), "PLANT", faults=injector, secoc=secoc_config(args),
                       frame_log=frame_log)
    recorder = recorder_for(args, "plant")
    node = PlantNode(node_bus, scenario, settings, config, recorder=recorder)
    if recorder is not None:
        recorder.start_plant(scenario)
    print(f"plant: scenario {scenario.name}, {args.mode}, on {config['interface']}:"
          f"{config['channel']}; waiting for the ECU ...", file=sys.stderr)
    try:
        result = node.run()
    finally:
        node_bus.close()
        result = getattr(node, "result", None)
        if result is not None:
            if faults.text:
                result.run_summary.faults = {**faults.as_dict(),
                                             "plant": node_bus.stats().get("faults_applied", {})}
            if args.summary:
                write_json(args.summary, result.summary)
            if args.trace:
                save_npz(args.trace, result.columns())
            if args.plan_diagnostics:
                write_json(args.plan_diagnostics, {"plans": result.plan_diagnostics})
        if recorder is not None:
            recorder.finish(node)
            recorder.close()
    s = result.summary
    print(f"plant: {s['end_reason']}; v at obstacle {kmh_at_obstacle(s)}, "
          f"clearance {s['min_obstacle_clearance_m']:.2f} m, collision {s['collision']}, "
          f"off road {s['off_road']}, {s['plans']['count']} plans", file=sys.stderr)
    timing = s.get("timing") or {}
    if not timing.get("valid", True):
        print("plant: real-time timing NOT VALID (the host fell behind): "
              + "; ".join(timing.get("reasons", [])), file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    """``moose-hil plant`` and its options."""
    plant = sub.add_parser("plant", help="the vehicle node")
    plant.add_argument("--scenario", default="moving", help="built-in name or TOML file")
    plant.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    add_bus_options(plant)
    add_recording_options(plant)
    plant.add_argument("--recording-id", help="Rerun recording id shared with the ECU")
    plant.add_argument("--summary", metavar="PATH", help="write the run summary JSON")
    plant.add_argument("--trace", metavar="PATH", help="save the per-tick trace (npz)")
    plant.add_argument("--plan-diagnostics", metavar="PATH", help="save ECU_PLAN_DIAG (json)")
    add_log_option(plant)
    add_secoc_options(plant)
    plant.add_argument("--until-s", type=float, metavar="METRES", help="end the run at this s")
    plant.add_argument("--faults", metavar="SPEC", help="fault injection, e.g. drop=0.05")
    plant.add_argument("--wait-for-ecu-s", type=float, default=120.0)
    plant.add_argument("--rt-priority", type=int, default=10,
                       help="real time: try SCHED_FIFO with this priority (0: do not)")
    add_busy_poll_option(plant, "the plant polls the bus for the ECU's command")
    plant.set_defaults(func=cmd_plant)
