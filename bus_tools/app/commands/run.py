"""``moose-hil run``: ECU and plant as two processes (plus the bus recorder), one
summary. Without a named interface and without SocketCAN it re-runs itself over
udp_multicast inside a private network namespace (as root).
"""

from __future__ import annotations

import os
import sys

from ..options import (CliError, add_bus_options, add_busy_poll_option, add_controller_options,
                       add_log_option, busy_poll_us, friction_excess, planner_rescue,
                       add_recording_options, add_secoc_options, bus_config, log_paths)
from ..launcher import call_forwarding_interrupt, launch, self_command


def cmd_run(args) -> int:
    from bus_tools.host.netns import can_unshare, in_private_netns, private_netns_command
    from bus_tools.host.vcan import socketcan_available, vcan_ready
    log_paths(args)  # a bad --log is named now, not after the run
    busy_poll_us(args)  # and a bad --busy-poll-us before any node starts
    friction_excess(args)  # and a bad --friction-excess
    planner_rescue(args)  # and a rescue without fatrop
    interface_named = bool(args.interface or os.environ.get("CAN_INTERFACE") or
                           os.environ.get("CAN_CONFIG") or args.can_config)
    config = bus_config(args)
    if config["interface"] == "socketcan" and not interface_named:
        if not socketcan_available():
            print("moose-hil: this kernel has no SocketCAN (CONFIG_CAN not set): vcan0 cannot "
                  "exist here.", file=sys.stderr)
            if in_private_netns():  # whoever made it: lo is the only interface here
                print("moose-hil: this network namespace is private (lo only): running both "
                      "nodes over udp_multicast here.", file=sys.stderr)
                args.interface = "udp_multicast"
                return launch(args, bus_config(args))
            if os.geteuid() == 0 and can_unshare():
                print("moose-hil: running both nodes over udp_multicast inside a private network "
                      "namespace instead (no packet can leave this machine).", file=sys.stderr)
                raw = args.raw_argv
                at = raw.index("run")
                argv = [*self_command(), *raw[:at], "run", *raw[at + 1:],
                        "--interface", "udp_multicast"]
                return call_forwarding_interrupt(private_netns_command(argv))
            raise CliError(
                "no SocketCAN on this kernel and not root: expected one of\n"
                "  sudo moose-hil run ...            (udp_multicast in a private network "
                "namespace)\n"
                "  moose-hil run --interface virtual  (both nodes in one machine, python-can's "
                "in-process bus cannot cross processes: use udp_multicast)\n"
                "  a kernel with vcan: sudo moose-hil vcan up")
        if not vcan_ready(str(config["channel"])):
            raise CliError(f"CAN channel {config['channel']!r} is not up with CAN FD: expected "
                           "`sudo moose-hil vcan up` first (or --interface/--channel)")
    if config["interface"] == "virtual":
        raise CliError("python-can's 'virtual' interface works inside one process only: "
                       "`moose-hil run` starts two processes; expected socketcan, udp_multicast "
                       "or a hardware interface")
    return launch(args, config)


def add_parser(sub) -> None:
    """``moose-hil run`` and its options."""
    run = sub.add_parser("run", help="run ECU and plant as two processes")
    run.add_argument("--scenario", default="moving", help="built-in name or TOML file")
    run.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    add_bus_options(run)
    add_recording_options(run)
    run.add_argument("--figures", metavar="DIR", help="write the paper's figures as PNG")
    run.add_argument("--summary", metavar="PATH", help="write the run summary JSON")
    run.add_argument("--candump", metavar="PATH", help="log every frame in candump -L format")
    add_log_option(run)
    run.add_argument("--until-s", type=float, metavar="METRES", help="end the run at this s")
    run.add_argument("--faults", metavar="SPEC", help="fault injection, e.g. drop=0.05")
    run.add_argument("--rt-priority", type=int, default=10, metavar="N",
                     help="real time: both nodes' 1 kHz loops try SCHED_FIFO with priority N "
                          "(0: do not, normal priority)")
    add_secoc_options(run)
    add_controller_options(run)
    add_busy_poll_option(run, "both nodes poll the bus for the other's answer")
    run.set_defaults(func=cmd_run)
