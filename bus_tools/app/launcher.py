"""``moose-hil run``'s processes: the ECU and the plant (plus the bus recorder) as
``moose-hil ecu`` / ``plant`` / ``record`` children of one run, their parts in a private
temporary directory, joined into one summary (and recording, figures) at the end.
"""

from __future__ import annotations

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

from ..core.summary import RunSummary
from .options import CliError, busy_poll_us, kmh_at_obstacle, write_json

log = logging.getLogger("moose_hil")


def self_command() -> list[str]:
    return [sys.executable, "-m", "bus_tools.app.cli"]


def call_forwarding_interrupt(argv: list[str]) -> int:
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


def launch(args, config: dict) -> int:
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
                [*self_command(), *debug, "record", *bus_args, *log_args,
                 "--ready-file", str(ready)], env=env)
            _wait_for_file(ready, procs["recorder"], 30.0)
        rt_args = ["--rt-priority", str(args.rt_priority),
                   "--busy-poll-us", repr(busy_poll_us(args))]
        ecu_cmd = [*self_command(), *debug, "ecu", *bus_args, *secoc_args, *rt_args,
                   "--trace", str(ecu_trace),
                   "--plans", str(plans_file), "--planner-backend", args.planner_backend,
                   "--planner-rescue", args.planner_rescue,
                   "--report", str(ecu_report), *rec_args_ecu]
        if args.faults:
            ecu_cmd += ["--faults", args.faults]
        if args.predictive_obstacle:
            ecu_cmd.append("--predictive-obstacle")
        if args.wheel_slip_limit:
            ecu_cmd.append("--wheel-slip-limit")
        if args.friction_estimate:
            ecu_cmd.append("--friction-estimate")
        ecu_cmd += ["--controller", args.controller]
        if args.mu_hat is not None:
            ecu_cmd += ["--mu-hat", repr(args.mu_hat)]
        if args.friction_excess is not None:
            ecu_cmd += ["--friction-excess", args.friction_excess]
        procs["ecu"] = subprocess.Popen(ecu_cmd, env=env)
        plant_cmd = [*self_command(), *debug, "plant", *bus_args, *secoc_args, *rt_args,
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
    run = RunSummary.from_dict(json.loads(summary_part.read_text()))
    run.wall_time_s = wall
    run.processes = {"plant_exit": plant_rc, "ecu_exit": ecu_rc}
    if interrupted:
        run.interrupted = True
    ecu = json.loads(ecu_report.read_text()) if ecu_report.exists() else None
    if ecu is not None:
        run.ecu = {"end_reason": ecu.get("end_reason"), "safe_state": ecu.get("safe_state"),
                   "controller": ecu.get("controller"), "mu_hat": ecu.get("mu_hat"),
                   "friction_excess": ecu.get("friction_excess"),
                   "wheel_slip_limit": ecu.get("wheel_slip_limit"),
                   "planner_backend": ecu.get("planner_backend"),
                   "frames_sent": ecu.get("frames_sent"), "rejected": ecu.get("rejected"),
                   "rejected_by_reason": ecu.get("rejected_by_reason")}
        run.safety = ecu.get("safety")  # the ECU's safety net, as in process
        run.friction_estimate = ecu.get("friction_estimate")
        if run.faults is not None and "faults_applied" in ecu:
            run.faults["ecu"] = ecu["faults_applied"]
    from bus_tools.host.timing import verdict
    run.timing = verdict(run.mode or args.mode, (run.timing or {}).get("plant"),
                         ecu.get("timing") if ecu is not None else None)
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
            run.recording = str(args.rrd)
    if args.figures:
        from bus_tools.record.figures_io import write_run_figures
        paths = write_run_figures(Path(args.figures), plant_trace, ecu_trace, plans,
                                  args.scenario)
        run.figures = [str(p) for p in paths]
    if args.candump:
        run.candump = args.candump
    if args.log:
        run.logs = list(args.log)
    summary = run.to_dict()
    if args.summary:
        write_json(args.summary, summary)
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


def _print_summary(s: dict) -> None:
    bus = s.get("bus", {})
    plans = s.get("plans", {})
    print(f"scenario {s['scenario']} ({s['mode']}, {s['interface']}:{s['channel']}): "
          f"{s.get('end_reason', '')}")
    print(f"  speed at the obstacle {kmh_at_obstacle(s)}, clearance "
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
