"""moose-hil: one command line entry point with subcommands (the DESIGN.md contract).

    moose-hil run        ECU and plant as two processes (plus the bus recorder), one summary
    moose-hil plant      the vehicle node            moose-hil ecu    the controller node
    moose-hil scenarios  the built-in scenarios       moose-hil vcan   up | down | status
    moose-hil busload    bus load from the DBC        moose-hil bench  the benchmarks
    moose-hil record     the bus to log files         moose-hil replay a log against the plant

Errors print ``error: ...`` and exit 1; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

log = logging.getLogger("moose_hil")


class CliError(Exception):
    """A problem the user can fix: printed as ``error: ...``."""


# -- shared options ----------------------------------------------------------------------------
def _add_bus_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bus (python-can configuration: arguments, then CAN_* "
                                      "environment, then config files)")
    group.add_argument("--interface", "-i", help="python-can interface (default: socketcan)")
    group.add_argument("--channel", "-c", help="channel (default: vcan0 for socketcan)")
    group.add_argument("--can-config", metavar="PATH",
                       help="a python-can config file (instead of ~/.canrc etc.)")
    group.add_argument("--can-context", metavar="SECTION", help="section of the config file")


def _add_recording_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("recording")
    out = group.add_mutually_exclusive_group()
    out.add_argument("--rrd", metavar="PATH", help="save the Rerun recording to PATH")
    out.add_argument("--spawn", action="store_true", help="open a Rerun viewer and stream to it")
    out.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer")


def _add_log_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log", metavar="PATH", action="append",
                        help="log every frame to PATH, the format by its suffix (python-can's "
                             "writers): .blf .asc .log (candump) .csv .trc .mf4 (with asammdf); "
                             "repeatable")


def _add_secoc_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("command authentication (AUTOSAR SecOC style)")
    group.add_argument("--secoc-key-file", metavar="PATH",
                       help="key for the MAC of ECU_COMMAND (hex or >= 16 raw bytes); else "
                            "$MOOSE_HIL_SECOC_KEY, else the development key")
    group.add_argument("--no-secoc", action="store_true",
                       help="switch the authentication of commands off (both nodes must agree)")


def _secoc(args):
    from bus_tools.can.secoc import SecocConfig
    cfg = SecocConfig.from_sources(key_file=args.secoc_key_file, enabled=not args.no_secoc)
    if cfg.enabled and cfg.is_development_key:
        log.warning("SecOC uses the built-in development key: anyone with this source can forge "
                    "commands; give --secoc-key-file or MOOSE_HIL_SECOC_KEY for a real bench")
    return cfg


def _add_controller_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner-backend", default="auto",
                        choices=("auto", "ipopt", "ipopt-tuned", "fatrop"),
                        help="NLP back end (ipopt: the paper's plain IPOPT; auto, the default: "
                             "ipopt in lockstep, fatrop in real time, where plain IPOPT misses "
                             "its 2 m budgets on small machines)")
    parser.add_argument("--predictive-obstacle", action="store_true",
                        help="plan with the obstacle edge where it will be (default: observed)")
    parser.add_argument("--controller", default="paper", choices=_controller_kinds(),
                        help="paper: the paper's planner and follower (default); aeb: "
                             "straight-line braking at the friction limit, never steering")
    parser.add_argument("--mu-hat", type=float, metavar="MU",
                        help="the ECU's friction estimate (default: the paper's 1.07); the "
                             "planner plans with it and the follower scales its tyre friction "
                             "by MU / 1.07")


def _controller_kinds() -> tuple[str, ...]:
    from ecu.variants import CONTROLLER_KINDS
    return CONTROLLER_KINDS


def _bus_config(args) -> dict:
    from bus_tools.can.bus import resolve_bus_config
    return resolve_bus_config(args.interface, args.channel, config_file=args.can_config,
                              context=args.can_context)


def _write_json(path: str | Path, data: dict) -> None:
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


def _save_npz(path: str | Path, columns: dict) -> None:
    import numpy as np
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, **columns)
    os.replace(tmp, path)


# -- subcommands -------------------------------------------------------------------------------
def cmd_scenarios(args) -> int:
    from plant.scenario import BUILTIN_SCENARIOS, SCENARIO_DESCRIPTIONS
    for name, scenario in BUILTIN_SCENARIOS.items():
        print(f"{name:10s} {SCENARIO_DESCRIPTIONS[name]}; {scenario.initial_speed_kmh:g} km/h, "
              f"ends at {scenario.end_s_m:g} m")
    print("\nor a TOML file: see the README (name, initial_speed_kmh, road_half_width_m, end_s_m, "
          "[[curvature]], [obstacle])")
    return 0


def cmd_busload(args) -> int:
    from bus_tools.can.busload import compute_load, format_report
    from bus_tools.can.codec import load_database
    report = compute_load(load_database(args.dbc), bitrate=args.bitrate,
                          data_bitrate=args.data_bitrate)
    print(format_report(report))
    return 0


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


def _recorder_for(args, part: str):
    """A node-side Rerun recorder, or None when no recording was asked for."""
    if not (getattr(args, "rrd", None) or getattr(args, "spawn", False) or
            getattr(args, "connect", None)):
        return None
    from bus_tools.record.node_recording import NodeRecorder
    return NodeRecorder(part=part, recording_id=args.recording_id or str(uuid.uuid4()),
                        rrd_path=args.rrd, spawn=args.spawn, connect_url=args.connect)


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
    config = _bus_config(args)
    settings = PlantSettings(
        mode=args.mode, until_s_m=args.until_s, wait_for_ecu_s=args.wait_for_ecu_s,
        realtime_priority=args.rt_priority,
        lockstep_resend_ms=50.0 if (faults.drop or faults.corrupt) else 0.0,
        stop_at_s_m=faults.stop_at_s_m if faults.stop_node == "plant" else None)
    injector = FaultInjector(faults, salt=1) if faults.any_frame_faults else None
    frame_log = _frame_log(args, config)
    node_bus = NodeBus(open_bus(config), "PLANT", faults=injector, secoc=_secoc(args),
                       frame_log=frame_log)
    recorder = _recorder_for(args, "plant")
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
                result.summary["faults"] = {**faults.as_dict(),
                                            "plant": node_bus.stats().get("faults_applied", {})}
                if args.ecu_report and Path(args.ecu_report).exists():
                    result.summary["faults"]["ecu"] = json.loads(
                        Path(args.ecu_report).read_text()).get("faults_applied", {})
            if args.summary:
                _write_json(args.summary, result.summary)
            if args.trace:
                _save_npz(args.trace, result.columns())
            if args.plan_diagnostics:
                _write_json(args.plan_diagnostics, {"plans": result.plan_diagnostics})
        if recorder is not None:
            recorder.finish(node)
            recorder.close()
    s = result.summary
    print(f"plant: {s['end_reason']}; v at obstacle {_kmh_at_obstacle(s)}, "
          f"clearance {s['min_obstacle_clearance_m']:.2f} m, collision {s['collision']}, "
          f"off road {s['off_road']}, {s['plans']['count']} plans", file=sys.stderr)
    timing = s.get("timing") or {}
    if not timing.get("valid", True):
        print("plant: real-time timing NOT VALID (the host fell behind): "
              + "; ".join(timing.get("reasons", [])), file=sys.stderr)
    return 0


def cmd_ecu(args) -> int:
    from dataclasses import replace
    from ecu.controller import ControllerSettings
    from ecu.node import EcuNode, EcuSettings
    from ecu.planner import MotionPlanner, SolverSettings
    from bus_tools.can.bus import open_bus
    from bus_tools.can.node_bus import NodeBus
    from bus_tools.can.faults import FaultInjector, parse_faults
    faults = parse_faults(args.faults)
    config = _bus_config(args)
    frame_log = _frame_log(args, config)  # a bad --log is named before the planner is built
    auto = args.planner_backend == "auto"
    backend = "ipopt" if auto else args.planner_backend
    from ecu.variants import VariantError, controller_settings
    try:
        controller = controller_settings(
            args.controller, args.mu_hat,
            replace(ControllerSettings(), solver=SolverSettings(backend=backend),
                    predictive_obstacle=args.predictive_obstacle))
    except VariantError as exc:
        raise CliError(str(exc)) from exc
    settings = EcuSettings(controller=controller, wait_for_plant_s=args.wait_for_plant_s,
                           stop_at_s_m=faults.stop_at_s_m if faults.stop_node == "ecu" else None,
                           realtime_backend="fatrop" if auto else None,
                           realtime_priority=args.rt_priority)
    planner = MotionPlanner(controller.planner, controller.solver)
    injector = FaultInjector(faults, salt=2) if faults.any_frame_faults else None
    node_bus = NodeBus(open_bus(config), "ECU", faults=injector, secoc=_secoc(args),
                       frame_log=frame_log)
    recorder = _recorder_for(args, "ecu")
    node = EcuNode(node_bus, settings, planner=planner, recorder=recorder)
    print(f"ecu: on {config['interface']}:{config['channel']}, planner {args.planner_backend}; "
          "announcing ...", file=sys.stderr)
    try:
        result = node.run()
    finally:
        node_bus.close()
        result = node.result
        if args.trace:
            _save_npz(args.trace, result.columns())
        if args.plans:
            from bus_tools.record.plans_io import save_plans
            save_plans(args.plans, result)
        if args.report:
            _write_json(args.report, {"end_reason": result.end_reason,
                                      "safe_state": result.safe_state,
                                      "controller": controller.kind,
                                      "mu_hat": controller.planner.mu_hat,
                                      "planner_backend": node.planner_backend,
                                      "timing": node.timing(),
                                      **result.bus})
        if recorder is not None:
            recorder.finish(node)
            recorder.close()
    print(f"ecu: {result.end_reason}; {len(result.records)} plans; safe state "
          f"{result.safe_state}", file=sys.stderr)
    return 0


def _log_channel(config: dict) -> str:
    """The channel name frames are logged under: the SocketCAN interface, else can0."""
    return str(config.get("channel")) if config.get("interface") == "socketcan" else "can0"


def _log_paths(args) -> list[Path]:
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


def _frame_log(args, config: dict):
    """The node's own bus log (``--log``), or None."""
    paths = _log_paths(args)
    if not paths:
        return None
    from bus_tools.can.framelog import FrameLog
    return FrameLog(paths, channel=_log_channel(config))


RECORDER_RECEIVE_BUFFER = 4 << 20
"""Bytes of socket receive buffer for the recorder (udp_multicast): when it is not scheduled
for 100 ms the frames wait in the kernel instead of being dropped (the default holds ~200)."""


def _enlarge_receive_buffer(bus) -> None:
    import socket
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        return
    if not isinstance(fd, int) or fd < 0 or _not_a_socket(fd):
        return
    try:
        with socket.socket(fileno=os.dup(fd)) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECORDER_RECEIVE_BUFFER)
            log.debug("recorder receive buffer: %d bytes",
                      sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError as exc:
        log.debug("could not enlarge the recorder's receive buffer: %s", exc)


def _not_a_socket(fd: int) -> bool:
    import stat
    try:
        return not stat.S_ISSOCK(os.fstat(fd).st_mode)
    except OSError:
        return True


def cmd_record(args) -> int:
    """The bus recorder: every frame on the bus, to each log (python-can's writers by suffix:
    candump -L for ``--candump``)."""
    from bus_tools.can.bus import open_bus
    from bus_tools.can.framelog import FrameLog
    paths = _log_paths(args)
    if not paths and not args.candump:
        raise CliError("nothing to record to: expected --candump PATH or --log PATH")
    config = _bus_config(args)
    frame_log = FrameLog(paths, channel=_log_channel(config), candump=args.candump)
    bus = open_bus(config)
    _enlarge_receive_buffer(bus)
    stop = {"flag": False}

    def _stop(signum, frame):
        stop["flag"] = True
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    ready = Path(args.ready_file) if args.ready_file else None
    if ready:
        ready.write_text("ready\n")
    try:
        while not stop["flag"]:
            msg = bus.recv(0.1)
            if msg is not None:
                frame_log.write(msg)
    finally:
        frame_log.close()
        bus.shutdown()
    print(f"record: {frame_log.count} frames to "
          f"{', '.join(str(p) for p in frame_log.paths)}", file=sys.stderr)
    return 0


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
    if not args.debug:  # Dask's own INFO lines would bury the progress bar
        for name in ("distributed", "distributed.scheduler", "distributed.nanny",
                     "distributed.core", "distributed.http.proxy", "distributed.worker"):
            logging.getLogger(name).setLevel(logging.WARNING)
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
                  f"errors {c['errors']}")
        if s["failures"]:
            print(f"  {s['failures']} failures to replay: {args.out}/failures/replay.sh")
    return 0


REPLAY_MISMATCH_EXIT = 3
"""``moose-hil replay``: the replayed states differ from the recorded ones (bad input: 1)."""


def cmd_replay(args) -> int:
    from plant.scenario import load_scenario
    from bus_tools.can.codec import load_database
    from .replay import replay
    scenario = load_scenario(args.scenario)
    secoc = False  # the run's key is usually gone: check the MACs only with a key given
    if args.secoc_key_file or os.environ.get("MOOSE_HIL_SECOC_KEY"):
        from bus_tools.can.secoc import SecocConfig
        secoc = SecocConfig.from_sources(key_file=args.secoc_key_file)
    report = replay(args.log, scenario, mode=args.mode, secoc=secoc)
    if not report.commands and not report.recorded_states:
        raise CliError(f"log file {args.log!r} has no valid ECU_COMMAND and no PLANT_STATE "
                       f"frame ({report.frames} frames): expected a bus log of a moose-hil run "
                       "or of an ECU's commands on dbc/moose_hil.dbc")
    if args.json:
        _write_json(args.json, report.as_dict())
    units = {sig.name: sig.unit or "" for sig in
             load_database().get_message_by_name("PLANT_STATE").signals}
    print(f"replay {args.log} on {report.scenario} ({report.mode}): {report.frames} frames, "
          f"{report.commands} commands, {report.recorded_states} recorded states")
    print(f"  {report.ticks_replayed} ticks replayed, commands applied "
          f"{report.commands_applied}, refused {report.commands_refused}, ticks holding the "
          f"previous command {report.ticks_without_new_command}"
          + (f", fallback from tick {report.fallback_tick}" if report.fallback_tick is not None
             else ""))
    if report.ambiguous_ticks_resolved:
        print(f"  {report.ambiguous_ticks_resolved} ticks whose command the log's timestamps "
              "left open (within 250 us of the cut-off): taken as the next state shows")
    if report.log_rejected:
        print(f"  frames of the log the plant's checks reject: {report.log_rejected}")
    j = report.judged
    print(f"  replayed run: v at obstacle {_kmh_at_obstacle(j)}, clearance "
          f"{j['min_obstacle_clearance_m']:.2f} m, collision {j['collision']}, off road "
          f"{j['off_road']}, final speed {j['final_speed_kmh']:.1f} km/h; {report.ended}")
    if not report.recorded_states:
        print("  no PLANT_STATE in the log: nothing to compare")
        return 0
    if report.identical:
        print(f"  identical to the bit: {report.ticks_identical} of {report.ticks_compared} "
              "states")
        return 0
    print(f"  MISMATCH: {report.ticks_identical} of {report.recorded_states} recorded states "
          f"identical; first diverging tick {report.first_diverging_tick} "
          f"({', '.join(report.first_diverging_signals) or '-'})")
    if report.max_abs_diff:
        print("  max |replayed - recorded|: " + ", ".join(
            f"{name} {diff:.3g} {units.get(name, '')}".rstrip()
            for name, diff in report.max_abs_diff.items()))
    return REPLAY_MISMATCH_EXIT


def cmd_bench(args) -> int:
    from .bench import run_bench
    return run_bench(args)


# -- the launcher ------------------------------------------------------------------------------
def _self_command() -> list[str]:
    return [sys.executable, "-m", "bus_tools.app.cli"]


def cmd_run(args) -> int:
    from bus_tools.host.netns import can_unshare, in_private_netns, private_netns_command
    from bus_tools.host.vcan import socketcan_available, vcan_ready
    _log_paths(args)  # a bad --log is named now, not after the run
    interface_named = bool(args.interface or os.environ.get("CAN_INTERFACE") or
                           os.environ.get("CAN_CONFIG") or args.can_config)
    config = _bus_config(args)
    if config["interface"] == "socketcan" and not interface_named:
        if not socketcan_available():
            print("moose-hil: this kernel has no SocketCAN (CONFIG_CAN not set): vcan0 cannot "
                  "exist here.", file=sys.stderr)
            if in_private_netns():  # whoever made it: lo is the only interface here
                print("moose-hil: this network namespace is private (lo only): running both "
                      "nodes over udp_multicast here.", file=sys.stderr)
                args.interface = "udp_multicast"
                return _launch(args, _bus_config(args))
            if os.geteuid() == 0 and can_unshare():
                print("moose-hil: running both nodes over udp_multicast inside a private network "
                      "namespace instead (no packet can leave this machine).", file=sys.stderr)
                raw = args.raw_argv
                at = raw.index("run")
                argv = [*_self_command(), *raw[:at], "run", *raw[at + 1:],
                        "--interface", "udp_multicast"]
                return _call_forwarding_interrupt(private_netns_command(argv))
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
    return _launch(args, config)


def _call_forwarding_interrupt(argv: list[str]) -> int:
    """Run ``argv``; on Ctrl-C let it finish its own shutdown (it got the SIGINT too) instead
    of killing it, so that it still writes the summary of the interrupted run."""
    proc = subprocess.Popen(argv)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        try:
            return proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


def _launch(args, config: dict) -> int:
    """Both nodes (and the recorder) as processes; their parts (summary, traces, plans, the
    per-run SecOC key, recording parts) live in a private temporary directory that goes with
    the run, however it ends."""
    with tempfile.TemporaryDirectory(prefix="moose-hil-run-") as workdir:
        return _launch_in(Path(workdir), args, config)


def _launch_in(workdir: Path, args, config: dict) -> int:
    recording_id = str(uuid.uuid4())
    bus_args = ["--interface", str(config["interface"]), "--channel", str(config["channel"])]
    if args.can_config:
        bus_args += ["--can-config", args.can_config]
    if args.can_context:
        bus_args += ["--can-context", args.can_context]
    debug = ["--debug"] if args.debug else []
    secoc_args: list[str] = []
    if args.no_secoc:
        secoc_args = ["--no-secoc"]
    elif args.secoc_key_file:
        secoc_args = ["--secoc-key-file", args.secoc_key_file]
    elif not os.environ.get("MOOSE_HIL_SECOC_KEY"):
        # a fresh random key per run: frames recorded in an earlier run cannot be replayed
        key_file = workdir / "secoc.key"
        key_file.touch(mode=0o600)
        key_file.write_text(os.urandom(32).hex() + "\n")
        secoc_args = ["--secoc-key-file", str(key_file)]
    summary_part = workdir / "summary.json"
    plant_trace, ecu_trace = workdir / "plant.npz", workdir / "ecu.npz"
    plans_file = workdir / "plans.json"
    ecu_report = workdir / "ecu.json"
    rec_args_plant, rec_args_ecu, rrd_parts = [], [], []
    if args.rrd or args.spawn or args.connect:
        common = ["--recording-id", recording_id]
        if args.rrd:
            rrd_parts = [workdir / "plant.rrd", workdir / "ecu.rrd"]
            rec_args_plant = [*common, "--rrd", str(rrd_parts[0])]
            rec_args_ecu = [*common, "--rrd", str(rrd_parts[1])]
        elif args.spawn:
            from bus_tools.record.recording import spawn_viewer
            url = spawn_viewer()
            rec_args_plant = rec_args_ecu = [*common, "--connect", url]
        else:
            rec_args_plant = rec_args_ecu = [*common, "--connect", args.connect]
    env = dict(os.environ, RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
    procs: dict[str, subprocess.Popen] = {}
    started = time.perf_counter()
    interrupted = False
    try:
        if args.candump or args.log:
            ready = workdir / "recorder.ready"
            log_args = [*(["--candump", args.candump] if args.candump else []),
                        *(arg for path in args.log or () for arg in ("--log", path))]
            procs["recorder"] = subprocess.Popen(
                [*_self_command(), *debug, "record", *bus_args, *log_args,
                 "--ready-file", str(ready)], env=env)
            _wait_for_file(ready, procs["recorder"], 30.0)
        rt_args = ["--rt-priority", str(args.rt_priority)]
        ecu_cmd = [*_self_command(), *debug, "ecu", *bus_args, *secoc_args, *rt_args,
                   "--trace", str(ecu_trace),
                   "--plans", str(plans_file), "--planner-backend", args.planner_backend,
                   "--report", str(ecu_report), *rec_args_ecu]
        if args.faults:
            ecu_cmd += ["--faults", args.faults]
        if args.predictive_obstacle:
            ecu_cmd.append("--predictive-obstacle")
        ecu_cmd += ["--controller", args.controller]
        if args.mu_hat is not None:
            ecu_cmd += ["--mu-hat", repr(args.mu_hat)]
        procs["ecu"] = subprocess.Popen(ecu_cmd, env=env)
        plant_cmd = [*_self_command(), *debug, "plant", *bus_args, *secoc_args, *rt_args,
                     "--scenario", args.scenario,
                     "--mode", args.mode, "--summary", str(summary_part),
                     "--trace", str(plant_trace), *rec_args_plant]
        if args.until_s is not None:
            plant_cmd += ["--until-s", str(args.until_s)]
        if args.faults:
            plant_cmd += ["--faults", args.faults]
        procs["plant"] = subprocess.Popen(plant_cmd, env=env)
        plant_rc = procs["plant"].wait()
        try:
            ecu_rc = procs["ecu"].wait(timeout=15)
        except subprocess.TimeoutExpired:
            log.warning("the ECU did not stop after the plant: terminating it")
            procs["ecu"].terminate()
            ecu_rc = procs["ecu"].wait(timeout=10)
    except KeyboardInterrupt:
        print("moose-hil: interrupted, stopping the nodes ...", file=sys.stderr)
        plant_rc, ecu_rc = 130, 130
        interrupted = True
    finally:
        for name in ("plant", "ecu", "recorder"):
            proc = procs.get(name)
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT if name != "recorder" else signal.SIGTERM)
        for name, proc in procs.items():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    wall = time.perf_counter() - started
    if not summary_part.exists():
        raise CliError(f"the plant wrote no summary (exit code {plant_rc}); see its messages "
                       "above")
    summary = json.loads(summary_part.read_text())
    summary["wall_time_s"] = wall
    summary["processes"] = {"plant_exit": plant_rc, "ecu_exit": ecu_rc}
    if interrupted:
        summary["interrupted"] = True
    if ecu_report.exists():
        ecu = json.loads(ecu_report.read_text())
        summary["ecu"] = {"end_reason": ecu.get("end_reason"), "safe_state": ecu.get("safe_state"),
                          "controller": ecu.get("controller"), "mu_hat": ecu.get("mu_hat"),
                          "planner_backend": ecu.get("planner_backend"),
                          "frames_sent": ecu.get("frames_sent"), "rejected": ecu.get("rejected"),
                          "rejected_by_reason": ecu.get("rejected_by_reason")}
        if "faults" in summary and "faults_applied" in ecu:
            summary["faults"]["ecu"] = ecu["faults_applied"]
    from bus_tools.host.timing import verdict
    summary["timing"] = verdict(summary.get("mode", args.mode),
                                summary.get("timing", {}).get("plant"),
                                json.loads(ecu_report.read_text()).get("timing")
                                if ecu_report.exists() else None)
    if plans_file.exists():
        from bus_tools.record.plans_io import load_plans
        plans = load_plans(plans_file)
    else:
        plans = None
    if rrd_parts:
        from bus_tools.record.recording import merge_rrd_parts
        existing = [p for p in rrd_parts if p.exists()]
        if existing:
            merge_rrd_parts(existing, Path(args.rrd))
            summary["recording"] = str(args.rrd)
    if args.figures:
        from bus_tools.record.figures_io import write_run_figures
        paths = write_run_figures(Path(args.figures), plant_trace, ecu_trace, plans,
                                  args.scenario)
        summary["figures"] = [str(p) for p in paths]
    if args.candump:
        summary["candump"] = args.candump
    if args.log:
        summary["logs"] = list(args.log)
    if args.summary:
        _write_json(args.summary, summary)
    _print_summary(summary)
    if summary.get("mode") == "realtime" and summary.get("ecu", {}).get(
            "planner_backend") == "ipopt" and \
            summary.get("plans", {}).get("missed"):
        print("  (plain IPOPT, as in the paper, misses some of its 2 m budgets in real time; "
              "--planner-backend fatrop solves within them)")
    timing = summary["timing"]
    if not timing["valid"]:
        print("warning: the real-time timing of this run cannot be trusted (the host fell "
              "behind, not necessarily the controller):", file=sys.stderr)
        for reason in timing["reasons"]:
            print(f"  - {reason}", file=sys.stderr)
        print("  give the nodes the CPU (a quieter host, --rt-priority N as root), or use "
              "--mode lockstep, where timing is simulated", file=sys.stderr)
    from bus_tools.can.faults import parse_faults
    stopped = parse_faults(args.faults).stop_node
    if interrupted:
        raise KeyboardInterrupt
    if plant_rc != 0:
        raise CliError(f"the plant node failed (exit code {plant_rc}); the summary above is "
                       f"what it judged before it stopped")
    if ecu_rc not in (0, None) and stopped != "ecu":
        raise CliError(f"the ECU node failed (exit code {ecu_rc}); the plant finished the run "
                       f"without it (fallback engaged: {summary.get('fallback_engaged')})")
    return 0


def _wait_for_file(path: Path, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            raise CliError(f"the bus recorder exited (code {proc.returncode}) before it was "
                           "ready")
        if time.monotonic() > deadline:
            raise CliError("the bus recorder did not become ready within "
                           f"{timeout_s:g} s")
        time.sleep(0.05)


def _kmh_at_obstacle(s: dict) -> str:
    v = s.get("v_at_obstacle_kmh")
    return "- (never reached)" if v is None else f"{v:.1f} km/h"


def _print_summary(s: dict) -> None:
    bus = s.get("bus", {})
    plans = s.get("plans", {})
    print(f"scenario {s['scenario']} ({s['mode']}, {s['interface']}:{s['channel']}): "
          f"{s.get('end_reason', '')}")
    print(f"  speed at the obstacle {_kmh_at_obstacle(s)}, clearance "
          f"{s['min_obstacle_clearance_m']:.2f} m, max |e| {s['max_abs_e_m']:.2f} m, "
          f"collision {s['collision']}, off road {s['off_road']}")
    print(f"  final speed {s['final_speed_kmh']:.1f} km/h, max body slip "
          f"{s['max_body_slip_deg']:.1f} deg")
    print(f"  plans {plans.get('count')}: solve median {plans.get('solve_ms_median', 0):.1f} ms, "
          f"max {plans.get('solve_ms_max', 0):.1f} ms, missed {plans.get('missed')}")
    print(f"  bus: sent {bus.get('frames_sent')}, received {bus.get('frames_received')}, "
          f"rejected {bus.get('rejected')}, command timeouts {bus.get('command_timeouts')}, "
          f"latency p50 {bus.get('latency_us_p50', 0):.0f} us p99 "
          f"{bus.get('latency_us_p99', 0):.0f} us")
    print(f"  sim {s['sim_time_s']:.3f} s in {s['wall_time_s']:.1f} s wall")
    t = s.get("timing") or {}
    if t and not t.get("simulated"):
        p, e = t.get("plant") or {}, t.get("ecu") or {}
        print(f"  timing {'valid' if t['valid'] else 'NOT VALID'}: plant overruns "
              f"{p.get('tick_overruns', '-')} (worst {p.get('tick_overrun_us_max', 0):.0f} us), "
              f"late commands {p.get('late_commands', '-')} (at most "
              f"{p.get('late_streak_max', '-')} in a row), ECU overruns "
              f"{e.get('loop_overruns', '-')}, planner waited up to "
              f"{e.get('planner_wait_ms_max', 0):.1f} ms for a CPU, starved plans "
              f"{e.get('planner_starved_plans', '-')}")


# -- parser ------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="moose-hil",
        description="HIL-style emulation of the moose-avoidance manoeuvre: ECU and plant as CAN "
                    "nodes exchanging DBC-encoded frames.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = sub.add_parser("run", help="run ECU and plant as two processes")
    run.add_argument("--scenario", default="moving", help="built-in name or TOML file")
    run.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    _add_bus_options(run)
    _add_recording_options(run)
    run.add_argument("--figures", metavar="DIR", help="write the paper's figures as PNG")
    run.add_argument("--summary", metavar="PATH", help="write the run summary JSON")
    run.add_argument("--candump", metavar="PATH", help="log every frame in candump -L format")
    _add_log_option(run)
    run.add_argument("--until-s", type=float, metavar="METRES", help="end the run at this s")
    run.add_argument("--faults", metavar="SPEC", help="fault injection, e.g. drop=0.05")
    run.add_argument("--rt-priority", type=int, default=10, metavar="N",
                     help="real time: both nodes' 1 kHz loops try SCHED_FIFO with priority N "
                          "(0: do not, normal priority)")
    _add_secoc_options(run)
    _add_controller_options(run)
    run.set_defaults(func=cmd_run)

    plant = sub.add_parser("plant", help="the vehicle node")
    plant.add_argument("--scenario", default="moving", help="built-in name or TOML file")
    plant.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    _add_bus_options(plant)
    _add_recording_options(plant)
    plant.add_argument("--recording-id", help="Rerun recording id shared with the ECU")
    plant.add_argument("--summary", metavar="PATH", help="write the run summary JSON")
    plant.add_argument("--trace", metavar="PATH", help="save the per-tick trace (npz)")
    plant.add_argument("--plan-diagnostics", metavar="PATH", help="save ECU_PLAN_DIAG (json)")
    _add_log_option(plant)
    _add_secoc_options(plant)
    plant.add_argument("--until-s", type=float, metavar="METRES", help="end the run at this s")
    plant.add_argument("--faults", metavar="SPEC", help="fault injection, e.g. drop=0.05")
    plant.add_argument("--wait-for-ecu-s", type=float, default=120.0)
    plant.add_argument("--ecu-report", help=argparse.SUPPRESS)
    plant.add_argument("--rt-priority", type=int, default=10,
                       help="real time: try SCHED_FIFO with this priority (0: do not)")
    plant.set_defaults(func=cmd_plant)

    ecu = sub.add_parser("ecu", help="the controller node")
    _add_bus_options(ecu)
    _add_recording_options(ecu)
    ecu.add_argument("--recording-id", help="Rerun recording id shared with the plant")
    ecu.add_argument("--trace", metavar="PATH", help="save the per-tick trace (npz)")
    ecu.add_argument("--plans", metavar="PATH", help="save every plan (json)")
    _add_log_option(ecu)
    _add_secoc_options(ecu)
    ecu.add_argument("--wait-for-plant-s", type=float, default=120.0)
    ecu.add_argument("--faults", metavar="SPEC", help="fault injection on the ECU's frames")
    ecu.add_argument("--report", metavar="PATH", help="save the ECU's own report (json)")
    ecu.add_argument("--rt-priority", type=int, default=10, metavar="N",
                     help="real time: the 1 kHz loop tries SCHED_FIFO with priority N, else "
                          "nice -5 (0: do not, normal priority)")
    _add_controller_options(ecu)
    ecu.set_defaults(func=cmd_ecu)

    record = sub.add_parser("record", help="log every frame on the bus (candump -L, BLF, ASC, "
                                           "TRC, CSV, MF4)")
    _add_bus_options(record)
    record.add_argument("--candump", metavar="PATH", help="candump -L format")
    _add_log_option(record)
    record.add_argument("--ready-file", help=argparse.SUPPRESS)
    record.set_defaults(func=cmd_record)

    rep = sub.add_parser("replay", help="drive the plant with a log's ECU_COMMAND frames and "
                                        "compare its states with the recorded ones")
    rep.add_argument("log", metavar="LOG", help="a bus log: .log (candump) .blf .asc .trc .csv "
                                                ".mf4")
    rep.add_argument("--scenario", required=True, help="the scenario of the recorded run "
                                                       "(built-in name or TOML file)")
    rep.add_argument("--mode", choices=("lockstep", "realtime"),
                     help="the recorded run's timing (default: what its PLANT_STATUS says)")
    rep.add_argument("--secoc-key-file", metavar="PATH",
                     help="check the commands' MACs with this key (default: not checked, the "
                          "run's key is usually gone)")
    rep.add_argument("--json", metavar="PATH", help="write the comparison (JSON)")
    rep.set_defaults(func=cmd_replay)

    scen = sub.add_parser("scenarios", help="list the built-in scenarios")
    scen.set_defaults(func=cmd_scenarios)

    vcan = sub.add_parser("vcan", help="create, remove or report vcan0")
    vcan.add_argument("action", choices=("up", "down", "status"))
    vcan.add_argument("--channel", default="vcan0")
    vcan.set_defaults(func=cmd_vcan)

    busload = sub.add_parser("busload", help="bus load computed from the DBC and cycle times")
    busload.add_argument("--bitrate", type=int, default=500_000, help="nominal bit rate")
    busload.add_argument("--data-bitrate", type=int, default=2_000_000,
                         help="CAN FD data-phase bit rate")
    busload.add_argument("--dbc", help="DBC file (default: dbc/moose_hil.dbc)")
    busload.set_defaults(func=cmd_busload)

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

    bench = sub.add_parser("bench", help="benchmark every real-time budget")
    bench.add_argument("--json", metavar="PATH", help="write the results (contract JSON)")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    bench.add_argument("--backend", default="fatrop", choices=("ipopt", "ipopt-tuned", "fatrop"),
                       help="planner back end measured against the Opti baseline")
    bench.set_defaults(func=cmd_bench)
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
