"""``moose-hil bench``: the benchmarks."""

from __future__ import annotations


def cmd_bench(args) -> int:
    from ..bench import run_bench
    from ..options import quiet_dask_logging
    if not args.debug:  # the sweep section's cluster would print its INFO lines
        quiet_dask_logging()
    return run_bench(args)


def add_parser(sub) -> None:
    """``moose-hil bench`` and its options."""
    bench = sub.add_parser("bench", help="benchmark every real-time budget")
    bench.add_argument("--json", metavar="PATH", help="write the results (contract JSON)")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    bench.add_argument("--backend", default="fatrop", choices=("ipopt", "ipopt-tuned", "fatrop"),
                       help="planner back end measured against the Opti baseline")
    bench.set_defaults(func=cmd_bench)
