"""``moose-hil reach``: could the car itself have been safe? (docs/campaign.md)"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from ..options import CliError, quiet_dask_logging, write_json


_GOAL_WORDS = {"twice_the_room": "with twice the room",
               "twice_the_room_on_curve": "with twice the room on the curve",
               "braking_suffices": "where braking alone suffices"}


def _terminate(signum, frame) -> None:
    raise KeyboardInterrupt


def _describe(report) -> list[str]:
    if report.guess == "braking":
        start = "searched from straight braking"
    else:
        verdict = "safe" if report.guess_safe else "unsafe"
        start = (f"searched from {report.guess}'s run ({verdict}, clearance "
                 f"{report.guess_clearance_m:.2f} m)")
    if report.car_could:  # the flown run is the evidence, whatever the search's margin
        head = (f"the car can keep {report.replay_margin_m:.2f} m from the moose and the "
                "road's edges")
    elif report.margin_m >= 0:
        head = (f"the best trajectory found keeps {report.margin_m:.3f} m, which its replay "
                "does not confirm")
    else:
        head = (f"no safe trajectory found: the best one fails by {-report.margin_m:.2f} m")
    replay = ("safe" if report.replay_safe else "unsafe")
    return [f"reach {report.scenario}: {head}",
            f"  {start}; IPOPT {report.status}, {report.iterations} iterations; "
            f"starts tried (the search's margin): {report.starts}; "
            f"{report.search_s:.0f} s in all",
            f"  at the obstacle {report.v_at_obstacle_kmh:.1f} km/h; its inputs flown through "
            f"the plant: {replay}, margin {report.replay_margin_m:.2f} m, clearance "
            f"{report.replay_clearance_m:.2f} m, {report.replay_past_edge_m:.2f} m past an "
            "edge"]


def cmd_reach(args) -> int:
    from bus_tools.app.reach import (DEFAULT_STARTS, ReachError, reach, reach_sweep,
                                     settings_with)
    from plant.scenario import load_scenario
    if args.intervals is not None and args.intervals < 6:
        raise CliError(f"--intervals {args.intervals}: expected at least 6")
    settings = settings_with(args.intervals)
    try:
        if args.sweep:
            if args.scenario:
                raise CliError("a scenario and --sweep: expected one of them")
            if args.workers is not None and args.workers < 1:
                raise CliError(f"--workers {args.workers}: expected at least 1")
            if not args.debug:
                quiet_dask_logging()

            # a SIGTERM (a batch system, `timeout`) ends it as Ctrl-C does: the rows done
            # are on disk already, the cluster is closed on the way out
            signal.signal(signal.SIGTERM, _terminate)

            def on_row(row, done, total) -> None:
                if args.quiet:
                    return
                what = (row["error"] or
                        (f"car could, margin {row['replay_margin_m']:.2f} m flown"
                         if row["car_could"]
                         else f"none found, best margin {row['margin_m']:.2f} m"))
                print(f"  [{done}/{total}] run {row['run_index']}: {what}", file=sys.stderr,
                      flush=True)

            counts = reach_sweep(Path(args.sweep), args.controller, workers=args.workers,
                                 scheduler=args.scheduler, settings=settings,
                                 limit=args.limit, goal=args.goal, on_row=on_row)
            where = "" if args.goal is None else f" {_GOAL_WORDS[args.goal]}"
            print(f"reach {args.sweep} ({args.controller}): of {counts['runs']} unsafe runs"
                  f"{where} "
                  f"searched {counts['searched']}, the car could be safe in "
                  f"{counts['car_could']}, none found in {counts['none_found']}, errors "
                  f"{counts['errors']}; {counts['wall_time_s']:.0f} s -> {args.sweep}/"
                  "reach.parquet, reach.json")
            if args.json:
                write_json(args.json, counts)
            return 0
        if args.goal is not None:
            raise CliError(f"--goal {args.goal}: expected --sweep DIR with it")
        if not args.scenario:
            raise CliError("expected a scenario (a built-in name or a TOML file) or --sweep DIR")
        guesses = DEFAULT_STARTS if args.guess == "all" else (args.guess,)
        report = reach(load_scenario(args.scenario), guesses=guesses, settings=settings)
    except ReachError as exc:
        raise CliError(str(exc)) from exc
    for line in _describe(report):
        print(line)
    if args.json:
        write_json(args.json, report.as_dict())
    return 0


def add_parser(sub) -> None:
    """``moose-hil reach`` and its options."""
    from bus_tools.app.campaign.results import GOALS
    from bus_tools.app.reach import GUESS_CHOICES
    reach = sub.add_parser(
        "reach", help="could the car have been safe: the best avoidance of the car model "
                      "itself, for a scenario or a sweep's unsafe runs (docs/campaign.md)")
    reach.add_argument("scenario", nargs="?", metavar="SCENARIO",
                       help="a built-in scenario or a TOML file (a sweep's failures/*.toml)")
    reach.add_argument("--guess", choices=("all", *GUESS_CHOICES), default="all",
                       help="start the search from this controller's run, or from straight "
                            "braking (default all: robust, then paper, then braking, until "
                            "one finds a safe trajectory)")
    reach.add_argument("--sweep", metavar="DIR",
                       help="every unsafe run of --controller in this sweep's results")
    reach.add_argument("--controller", default="robust",
                       help="with --sweep: whose unsafe runs (default: robust)")
    reach.add_argument("--limit", type=int, metavar="N", help="with --sweep: the first N only")
    reach.add_argument("--goal", choices=tuple(GOALS),
                       help="with --sweep: only the unsafe runs in this goal's cases (twice "
                            "the room to swerve, the same counted on the curve, or braking "
                            "alone suffices; summary.json's goals)")
    reach.add_argument("--workers", type=int, metavar="N",
                       help="with --sweep: worker processes (default: one per core)")
    reach.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="with --sweep: an existing Dask cluster")
    reach.add_argument("--intervals", type=int, metavar="N",
                       help="collocation intervals in all (default 74; fewer: faster, "
                            "coarser)")
    reach.add_argument("--json", metavar="PATH", help="write the answer as JSON")
    reach.add_argument("-q", "--quiet", action="store_true", help="no progress")
    reach.set_defaults(func=cmd_reach)
