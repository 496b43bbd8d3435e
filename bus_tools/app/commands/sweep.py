"""``moose-hil sweep``: the campaign (docs/campaign.md)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..options import CliError, quiet_dask_logging


def cmd_sweep(args) -> int:
    """The campaign (docs/campaign.md): the spec's runs on Dask, the results in --out."""
    from bus_tools.app.campaign.engine import SweepError, run_sweep
    from bus_tools.app.campaign.spec import SweepSpecError, load_spec
    try:
        spec = load_spec(args.spec)
    except SweepSpecError as exc:
        raise CliError(str(exc)) from exc
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers {args.workers}: expected at least 1")
    if args.workers is not None and args.scheduler:
        raise CliError("--workers and --scheduler: expected one of them (an existing cluster "
                       "has its own workers)")
    if not args.debug:
        quiet_dask_logging()
    shown = {"dashboard": False, "last": 0.0}
    tty = sys.stderr.isatty()

    def on_progress(p) -> None:
        if args.quiet:
            return
        if p.dashboard and not shown["dashboard"]:
            print(f"sweep: dashboard {p.dashboard}", file=sys.stderr)
            shown["dashboard"] = True
        now = time.monotonic()
        if not tty and p.done < p.total and now - shown["last"] < 5.0:
            return
        shown["last"] = now
        width = 30
        filled = int(width * p.done / max(p.total, 1))
        eta = f"ETA {p.eta_s:.0f} s" if p.eta_s is not None else f"{p.elapsed_s:.0f} s"
        line = (f"[{'#' * filled}{'.' * (width - filled)}] {p.done}/{p.total} runs, "
                f"safe {p.safe}, unsafe {p.unsafe}, errors {p.errors}, {eta}")
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr,
              flush=True)

    try:
        outcome = run_sweep(spec, Path(args.out), workers=args.workers,
                            scheduler=args.scheduler, resume=args.resume,
                            on_progress=on_progress, batch_size=args.batch_size)
    except SweepError as exc:
        raise CliError(str(exc)) from exc
    finally:
        if tty and not args.quiet:
            print(file=sys.stderr)
    s = outcome.summary
    if not args.quiet:
        print(f"sweep {spec.name}: {s['runs']} runs ({outcome.reused} from before) in "
              f"{s['wall_time_s']:.1f} s -> {args.out}/results.parquet, summary.json, "
              "envelope.png")
        for controller, c in s["counts"].items():
            print(f"  {controller:8s} safe {c['safe']}, unsafe {c['unsafe']} (collision "
                  f"{c['collision']}, off road {c['off_road']}, runaway {c['runaway']}), "
                  f"errors {c['errors']}"
                  + (f" ({c['timed_out']} past run.time_limit_s)" if c["timed_out"] else ""))
            g = s["goals"][controller]
            aeb = g["unsafe_where_aeb_safe"]
            print(f"  {'':8s} unsafe with twice the room {g['unsafe_twice_the_room']} of "
                  f"{g['cases_twice_the_room']} ({g['unsafe_twice_the_room_on_curve']} of "
                  f"{g['cases_twice_the_room_on_curve']} on the curve), where braking "
                  f"suffices {g['unsafe_braking_suffices']} of {g['cases_braking_suffices']}"
                  + ("" if aeb is None or controller == "aeb" else
                     f", where aeb is safe {aeb}"))
        if s["failures"]:
            print(f"  {s['failures']} failures to replay: {args.out}/failures/replay.sh")
    return 0


def add_parser(sub) -> None:
    """``moose-hil sweep`` and its options."""
    sweep = sub.add_parser("sweep", help="map where the controller is safe: a campaign of "
                                         "runs on Dask (docs/campaign.md)")
    sweep.add_argument("spec", metavar="SPEC.toml", help="the sweep file")
    sweep.add_argument("--out", required=True, metavar="DIR",
                       help="results.parquet, summary.json, envelope.png, failures/")
    sweep.add_argument("--workers", type=int, metavar="N",
                       help="worker processes of the local cluster (default: one per core)")
    sweep.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="an existing Dask cluster (default: $DASK_SCHEDULER_ADDRESS, else "
                            "a local cluster)")
    sweep.add_argument("--resume", action="store_true",
                       help="go on with the results already in DIR (skips the runs done)")
    sweep.add_argument("--batch-size", type=int, default=32, metavar="N",
                       help="write results every N runs (and every 10 s)")
    sweep.add_argument("-q", "--quiet", action="store_true", help="no progress, no report")
    sweep.set_defaults(func=cmd_sweep)
