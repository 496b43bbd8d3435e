"""moose-hil: one command line entry point with subcommands (a contract: the README).

    moose-hil run        ECU and plant as two processes (plus the bus recorder), one summary
    moose-hil plant      the vehicle node            moose-hil ecu    the controller node
    moose-hil scenarios  the built-in scenarios       moose-hil vcan   up | down | status
    moose-hil busload    bus load from the DBC        moose-hil bench  the benchmarks
    moose-hil record     the bus to log files         moose-hil replay a log against the plant
    moose-hil sweep      the campaign                 moose-hil reach  could the car have passed

Errors print ``error: ...`` and exit 1; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

from .commands import (bench as bench_command, busload as busload_command, ecu as ecu_command,
                       plant as plant_command, reach as reach_command, record as record_command,
                       replay as replay_command, run as run_command,
                       scenarios as scenarios_command, sweep as sweep_command,
                       vcan as vcan_command)
from .options import CliError

COMMANDS = (run_command, plant_command, ecu_command, record_command, replay_command,
            scenarios_command, vcan_command, busload_command, sweep_command, reach_command,
            bench_command)
"""The subcommands, in the order ``moose-hil --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="moose-hil",
        description="HIL-style emulation of the moose-avoidance manoeuvre: ECU and plant as CAN "
                    "nodes exchanging DBC-encoded frames.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.raw_argv = argv  # what `run` re-executes inside a private network namespace
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING,
                        format="%(name)s: %(levelname)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return 1
    from plant.scenario import ScenarioError
    from bus_tools.errors import MooseHilError
    try:
        return args.func(args)
    except (CliError, MooseHilError, ScenarioError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
