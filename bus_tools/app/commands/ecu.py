"""``moose-hil ecu``: the controller node."""

from __future__ import annotations

import sys

from ..options import (CliError, add_bus_options, add_busy_poll_option, add_controller_options,
                       add_log_option, busy_poll_us, friction_excess, planner_rescue,
                       add_recording_options, add_secoc_options, bus_config, open_frame_log,
                       recorder_for, save_npz, secoc_config, write_json)


def cmd_ecu(args) -> int:
    from dataclasses import replace
    from ecu.controller import ControllerSettings
    from ecu.node import EcuNode, EcuSettings
    from ecu.planner import MotionPlanner, SolverSettings
    from bus_tools.can.bus import open_bus
    from bus_tools.can.node_bus import NodeBus
    from bus_tools.can.faults import FaultInjector, parse_faults
    faults = parse_faults(args.faults)
    config = bus_config(args)
    frame_log = open_frame_log(args, config)  # a bad --log is named before the planner is built
    auto = args.planner_backend == "auto"
    backend = "ipopt" if auto else args.planner_backend
    from ecu.variants import VariantError, controller_settings, wheel_options
    try:
        controller = controller_settings(
            args.controller, args.mu_hat,
            replace(ControllerSettings(),
                    solver=SolverSettings(backend=backend, rescue_backend=planner_rescue(args)),
                    predictive_obstacle=args.predictive_obstacle,
                    **wheel_options(args.wheel_slip_limit, args.friction_estimate)))
    except VariantError as exc:
        raise CliError(str(exc)) from exc
    excess_given, excess = friction_excess(args)
    if excess_given:
        controller = replace(controller, friction_excess=excess)
    settings = EcuSettings(controller=controller, wait_for_plant_s=args.wait_for_plant_s,
                           stop_at_s_m=faults.stop_at_s_m if faults.stop_node == "ecu" else None,
                           realtime_backend="fatrop" if auto else None,
                           realtime_priority=args.rt_priority,
                           lockstep_busy_poll_us=busy_poll_us(args))
    planner = MotionPlanner(controller.planner, controller.solver)
    injector = FaultInjector(faults, salt=2) if faults.any_frame_faults else None
    node_bus = NodeBus(open_bus(config), "ECU", faults=injector, secoc=secoc_config(args),
                       frame_log=frame_log)
    recorder = recorder_for(args, "ecu")
    node = EcuNode(node_bus, settings, planner=planner, recorder=recorder)
    print(f"ecu: on {config['interface']}:{config['channel']}, planner {args.planner_backend}; "
          "announcing ...", file=sys.stderr)
    try:
        result = node.run()
    finally:
        node_bus.close()
        result = node.result
        if args.trace:
            save_npz(args.trace, result.columns())
        if args.plans:
            from bus_tools.record.plans_io import save_plans
            save_plans(args.plans, result)
        if args.report:
            write_json(args.report, {"end_reason": result.end_reason,
                                      "safe_state": result.safe_state,
                                      "controller": controller.kind,
                                      "mu_hat": controller.planner.mu_hat,
                                      "friction_excess": controller.friction_excess,
                                      "wheel_slip_limit": controller.wheel_slip is not None,
                                      "friction_estimate": (
                                          node.controller.friction_report()
                                          if node.controller is not None and
                                          node.controller.friction is not None else None),
                                      "planner_backend": node.planner_backend,
                                      "timing": node.timing(),
                                      "safety": (node.controller.safety_summary()
                                                 if node.controller is not None else None),
                                      **result.bus})
        if recorder is not None:
            recorder.finish(node)
            recorder.close()
    print(f"ecu: {result.end_reason}; {len(result.records)} plans; safe state "
          f"{result.safe_state}", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    """``moose-hil ecu`` and its options."""
    ecu = sub.add_parser("ecu", help="the controller node")
    add_bus_options(ecu)
    add_recording_options(ecu)
    ecu.add_argument("--recording-id", help="Rerun recording id shared with the plant")
    ecu.add_argument("--trace", metavar="PATH", help="save the per-tick trace (npz)")
    ecu.add_argument("--plans", metavar="PATH", help="save every plan (json)")
    add_log_option(ecu)
    add_secoc_options(ecu)
    ecu.add_argument("--wait-for-plant-s", type=float, default=120.0)
    ecu.add_argument("--faults", metavar="SPEC", help="fault injection on the ECU's frames")
    ecu.add_argument("--report", metavar="PATH", help="save the ECU's own report (json)")
    ecu.add_argument("--rt-priority", type=int, default=10, metavar="N",
                     help="real time: the 1 kHz loop tries SCHED_FIFO with priority N, else "
                          "nice -5 (0: do not, normal priority)")
    add_controller_options(ecu)
    add_busy_poll_option(ecu, "the ECU polls the bus for the next state")
    ecu.set_defaults(func=cmd_ecu)
