"""``moose-hil busload``: the bus load computed from the DBC."""

from __future__ import annotations


def cmd_busload(args) -> int:
    from bus_tools.can.busload import compute_load, format_report
    from bus_tools.can.codec import load_database
    report = compute_load(load_database(args.dbc), bitrate=args.bitrate,
                          data_bitrate=args.data_bitrate)
    print(format_report(report))
    return 0


def add_parser(sub) -> None:
    """``moose-hil busload`` and its options."""
    busload = sub.add_parser("busload", help="bus load computed from the DBC and cycle times")
    busload.add_argument("--bitrate", type=int, default=500_000, help="nominal bit rate")
    busload.add_argument("--data-bitrate", type=int, default=2_000_000,
                         help="CAN FD data-phase bit rate")
    busload.add_argument("--dbc", help="DBC file (default: dbc/moose_hil.dbc)")
    busload.set_defaults(func=cmd_busload)
