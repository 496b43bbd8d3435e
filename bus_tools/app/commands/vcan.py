"""``moose-hil vcan``: create, remove or report vcan0."""

from __future__ import annotations

from ..options import CliError


def cmd_vcan(args) -> int:
    from bus_tools.host import vcan
    if args.action == "status":
        print(vcan.vcan_status(args.channel))
        return 0
    try:
        commands = vcan.vcan_up(args.channel) if args.action == "up" else \
            vcan.vcan_down(args.channel)
    except vcan.VcanError as exc:
        raise CliError(str(exc)) from exc
    for command in commands:
        print(command)
    print(vcan.vcan_status(args.channel))
    return 0


def add_parser(sub) -> None:
    """``moose-hil vcan`` and its options."""
    vcan = sub.add_parser("vcan", help="create, remove or report vcan0")
    vcan.add_argument("action", choices=("up", "down", "status"))
    vcan.add_argument("--channel", default="vcan0")
    vcan.set_defaults(func=cmd_vcan)
