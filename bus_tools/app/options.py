"""What the ``moose-hil`` commands share: their common options (bus, recording, frame logs,
SecOC, controller), the bus configuration and the files a node writes (JSON, npz).

``CliError``: a problem the user can fix, printed as ``error: ...``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import uuid
from pathlib import Path


log = logging.getLogger("moose_hil")


class CliError(Exception):
    """A problem the user can fix: printed as ``error: ...``."""


def add_bus_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bus (python-can configuration: arguments, then CAN_* "
                                      "environment, then config files)")
    group.add_argument("--interface", "-i", help="python-can interface (default: socketcan)")
    group.add_argument("--channel", "-c", help="channel (default: vcan0 for socketcan)")
    group.add_argument("--can-config", metavar="PATH",
                       help="a python-can config file (instead of ~/.canrc etc.)")
    group.add_argument("--can-context", metavar="SECTION", help="section of the config file")


def add_recording_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("recording")
    out = group.add_mutually_exclusive_group()
    out.add_argument("--rrd", metavar="PATH", help="save the Rerun recording to PATH")
    out.add_argument("--spawn", action="store_true", help="open a Rerun viewer and stream to it")
    out.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer")


def add_log_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log", metavar="PATH", action="append",
                        help="log every frame to PATH, the format by its suffix (python-can's "
                             "writers): .blf .asc .log (candump) .csv .trc .mf4 (with asammdf); "
                             "repeatable")


BUSY_POLL_MAX_US = 100_000.0


def add_busy_poll_option(parser: argparse.ArgumentParser, who: str) -> None:
    """``--busy-poll-us``; ``who`` polls for what (the sentence's subject and verb)."""
    parser.add_argument("--busy-poll-us", type=float, default=0.0, metavar="US",
                        help=f"lockstep: {who} for up to US microseconds before blocking (0, "
                             "the default: block at once). Faster lockstep on some VMs "
                             "(docs/performance.md); takes a core while polling: only "
                             "when each node has a core of its own")


def busy_poll_us(args) -> float:
    """``--busy-poll-us``, checked."""
    value = args.busy_poll_us
    if not 0.0 <= value <= BUSY_POLL_MAX_US:
        raise CliError(f"--busy-poll-us {value:g}: expected 0 to {BUSY_POLL_MAX_US:g} "
                       "microseconds")
    return value


def add_secoc_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("command authentication (AUTOSAR SecOC style)")
    group.add_argument("--secoc-key-file", metavar="PATH",
                       help="key for the MAC of ECU_COMMAND (hex or >= 16 raw bytes); else "
                            "$MOOSE_HIL_SECOC_KEY, else the development key")
    group.add_argument("--no-secoc", action="store_true",
                       help="switch the authentication of commands off (both nodes must agree)")


def secoc_config(args):
    from bus_tools.can.secoc import SecocConfig
    cfg = SecocConfig.from_sources(key_file=args.secoc_key_file, enabled=not args.no_secoc)
    if cfg.enabled and cfg.is_development_key:
        log.warning("SecOC uses the built-in development key: anyone with this source can forge "
                    "commands; give --secoc-key-file or MOOSE_HIL_SECOC_KEY for a real bench")
    return cfg


def add_controller_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner-backend", default="auto",
                        choices=("auto", "ipopt", "ipopt-tuned", "fatrop"),
                        help="NLP back end (ipopt: the paper's plain IPOPT; auto, the default: "
                             "ipopt in lockstep, fatrop in real time, where plain IPOPT misses "
                             "its 2 m budgets on small machines)")
    parser.add_argument("--planner-rescue", default="fatrop", choices=("fatrop", "ipopt"),
                        help="fatrop: who solves a plan again where fatrop's first attempt did "
                             "not converge (fatrop, the default: fatrop from the same start; "
                             "ipopt: plain IPOPT from fatrop's last iterate, as safe as plain "
                             "IPOPT in lockstep, but slower in real time; docs/controller.md)")
    parser.add_argument("--predictive-obstacle", action="store_true",
                        help="plan with the obstacle edge where it will be (default: observed)")
    parser.add_argument("--wheel-slip-limit", action="store_true",
                        help="release a wheel's brake torque as its slip passes the tyre's peak, "
                             "as anti-lock braking does (default: the follower's torques as "
                             "they are, as in the paper; docs/controller.md)")
    parser.add_argument("--friction-estimate", action="store_true",
                        help="lower mu_hat during the run where the braked wheels show the road "
                             "has less friction; turns on --wheel-slip-limit too (default: the "
                             "paper's fixed mu_hat; docs/controller.md)")
    parser.add_argument("--controller", default="paper", choices=controller_kinds(),
                        help="paper: the paper's planner and follower (default); aeb: "
                             "straight-line braking at the friction limit, never steering")
    parser.add_argument("--mu-hat", type=float, metavar="MU",
                        help="the ECU's friction estimate (default: the paper's 1.07); the "
                             "planner plans with it and the follower scales its tyre friction "
                             "by MU / 1.07")
    parser.add_argument("--friction-excess", metavar="F|off",
                        help="paper and robust: refuse a plan that needs more than (1 + F) "
                             "mu_hat while the plan in use still clears the moose (default "
                             "0.01; off: use every solved plan, as the paper; "
                             "docs/controller.md, the safety net)")


def planner_rescue(args) -> str:
    """``--planner-rescue``, checked against the back end: the rescue is fatrop's."""
    if args.planner_rescue != "fatrop" and args.planner_backend not in ("auto", "fatrop"):
        raise CliError(f"--planner-rescue {args.planner_rescue}: only with --planner-backend "
                       f"fatrop or auto (the rescue is fatrop's), and it is "
                       f"{args.planner_backend}")
    return args.planner_rescue


def friction_excess(args) -> tuple[bool, float | None]:
    """``--friction-excess``, checked: (given, the value; None: off)."""
    from ecu.variants import FRICTION_EXCESS_MAX
    text = args.friction_excess
    if text is None:
        return False, None
    if args.controller == "aeb":
        raise CliError("--friction-excess: only with --controller paper or robust (aeb never "
                       "plans)")
    if text == "off":
        return True, None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 < value <= FRICTION_EXCESS_MAX:
        raise CliError(f"--friction-excess {text}: expected off or a fraction of mu_hat in "
                       f"(0, {FRICTION_EXCESS_MAX:g}]")
    return True, value


def controller_kinds() -> tuple[str, ...]:
    from ecu.variants import CONTROLLER_KINDS
    return CONTROLLER_KINDS


def bus_config(args) -> dict:
    from bus_tools.can.bus import resolve_bus_config
    return resolve_bus_config(args.interface, args.channel, config_file=args.can_config,
                              context=args.can_context)


def write_json(path: str | Path, data: dict) -> None:
    """Write atomically: a half-written summary must never look complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(value):
    import numpy as np
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def save_npz(path: str | Path, columns: dict) -> None:
    import numpy as np
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, **columns)
    os.replace(tmp, path)


def recorder_for(args, part: str):
    """A node-side Rerun recorder, or None when no recording was asked for."""
    if not (getattr(args, "rrd", None) or getattr(args, "spawn", False) or
            getattr(args, "connect", None)):
        return None
    from bus_tools.record.node_recording import NodeRecorder
    return NodeRecorder(part=part, recording_id=args.recording_id or str(uuid.uuid4()),
                        rrd_path=args.rrd, spawn=args.spawn, connect_url=args.connect)


def log_channel(config: dict) -> str:
    """The channel name frames are logged under: the SocketCAN interface, else can0."""
    return str(config.get("channel")) if config.get("interface") == "socketcan" else "can0"


def log_paths(args) -> list[Path]:
    """Every ``--log``, each checked (suffix, writer installed), no repeats (``--candump``
    included)."""
    from bus_tools.can.framelog import check_log_path
    paths = [check_log_path(path) for path in getattr(args, "log", None) or ()]
    seen: set[Path] = set()
    for path in [*paths, *([Path(args.candump)] if getattr(args, "candump", None) else [])]:
        if path.resolve() in seen:
            raise CliError(f"log file {str(path)!r} given twice: expected each --log / "
                           "--candump path once")
        seen.add(path.resolve())
    return paths


def open_frame_log(args, config: dict):
    """The node's own bus log (``--log``), or None."""
    paths = log_paths(args)
    if not paths:
        return None
    from bus_tools.can.framelog import FrameLog
    return FrameLog(paths, channel=log_channel(config))


def kmh_at_obstacle(s: dict) -> str:
    v = s.get("v_at_obstacle_kmh")
    return "- (never reached)" if v is None else f"{v:.1f} km/h"


DASK_LOGGERS = ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.core",
                "distributed.http.proxy", "distributed.worker")


def quiet_dask_logging() -> None:
    """Dask's loggers at WARNING: its INFO lines (a closed comm at the cluster's shutdown, say)
    would bury the progress bar and break ``-q``."""
    import distributed  # noqa: F401 - its import sets the levels of its loggers: ours come after
    for name in DASK_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)
