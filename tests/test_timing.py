"""Timing you can trust: each node's own measurements, the verdict, and real-time runs on a quiet
host (valid) and on one where two busy loops take both cores from nodes without real-time
priority (not valid, and `run` warns)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bus_tools.host import netns
from bus_tools.host.timing import (PlannerWatch, plan_starved, process_schedstat,
                                   thread_schedstat, verdict)

MOOSE = str(Path(sys.executable).with_name("moose-hil"))

CLEAN_PLANT = {"ticks": 3000, "tick_overruns": 3, "tick_overrun_us_max": 420.0,
               "late_commands": 12, "late_streak_max": 2, "plan_budget_ms_min": 80.0}
CLEAN_ECU = {"steps": 3000, "loop_overruns": 2, "response_us_max": 1500.0,
             "planner_starved_plans": 0, "planner_wait_ms_max": 3.0}


def test_lockstep_timing_is_simulated_and_valid():
    t = verdict("lockstep", None, None)
    assert t["valid"] is True and t["simulated"] is True and "simulated" in t["note"]


def test_a_run_within_every_limit_is_valid():
    t = verdict("realtime", CLEAN_PLANT, CLEAN_ECU)
    assert t["valid"] is True and t["reasons"] == [] and t["simulated"] is False
    assert t["limits"]["max_late_streak"] == 8  # a tenth of the 80 ms budget, in 1 ms ticks
    assert t["plant"] == CLEAN_PLANT and t["ecu"] == CLEAN_ECU


@pytest.mark.parametrize("plant, ecu, expected", [
    ({"late_commands": 151}, {}, "151 of 3000 commands were late (> 5%)"),
    ({"late_streak_max": 9}, {}, "9 commands in a row were late (> 8 ticks"),
    ({"tick_overrun_us_max": 8500.0}, {}, "the plant stalled: a tick ended 8.5 ms after"),
    ({}, {"planner_starved_plans": 1, "planner_wait_ms_max": 61.0},
     "1 plans missed their budget only because the planner waited for a CPU (worst wait 61.0"),
])
def test_each_limit_makes_the_run_invalid_and_says_why(plant, ecu, expected):
    t = verdict("realtime", {**CLEAN_PLANT, **plant}, {**CLEAN_ECU, **ecu})
    assert t["valid"] is False
    assert len(t["reasons"]) == 1 and t["reasons"][0].startswith(expected), t["reasons"]


def test_the_gap_limit_follows_the_plan_budget_and_late_reasons_name_the_nodes():
    slow = {**CLEAN_PLANT, "late_streak_max": 15, "plan_budget_ms_min": 200.0}
    assert verdict("realtime", slow, CLEAN_ECU)["valid"] is True  # 20 ticks at 200 ms
    fast = {**slow, "plan_budget_ms_min": 80.0}
    t = verdict("realtime", fast, {**CLEAN_ECU, "loop_overruns": 40})
    assert t["valid"] is False
    assert "the plant overran 3 ticks; the ECU handled 40 states more than a tick late" in \
        t["reasons"][0]


def test_a_node_missing_makes_the_verdict_incomplete_not_invalid():
    t = verdict("realtime", CLEAN_PLANT, None)
    assert t["valid"] is True and t["incomplete"] == "no timing from the ECU"


def test_a_miss_is_the_hosts_only_when_the_cpu_wait_explains_it():
    assert plan_starved(True, 100.0, 80.0, 30.0)        # 70 ms of its own: the host's miss
    assert not plan_starved(True, 100.0, 80.0, 10.0)    # 90 ms of its own: the controller's
    assert not plan_starved(False, 100.0, 80.0, 90.0)   # not missed
    assert not plan_starved(True, 100.0, 80.0, None)    # not measured
    assert plan_starved(True, math.nan, 80.0, 85.0)     # never ready (> 2 budgets), waited more
    assert not plan_starved(True, math.nan, 80.0, 20.0)


@pytest.mark.slow
def test_schedstat_counts_cpu_time_and_finds_the_planner_process():
    before = thread_schedstat()
    if before is None:
        pytest.skip("no /proc/.../schedstat on this kernel (CONFIG_SCHED_INFO)")
    # spin for 50 ms of this thread's CPU time (not wall time: a busy host may give a thread
    # only part of a CPU); schedstat counts the same time on the CPU
    cpu_start = time.thread_time()
    while time.thread_time() - cpu_start < 0.05:
        pass
    after = thread_schedstat()
    assert after[0] - before[0] >= 45e6
    assert process_schedstat(os.getpid())[0] >= after[0]
    child = subprocess.Popen([sys.executable, "-c",
                              "import sys, time\n"
                              "while time.process_time() < float(sys.argv[1]): pass\n"
                              "time.sleep(30)",
                              "0.2", "moose-hil-planner-probe"])
    try:
        deadline = time.monotonic() + 10
        watch = PlannerWatch(child.pid)
        # the child spins until it has had 0.2 s of CPU, however long a busy host takes
        while process_schedstat(child.pid)[0] < 0.2e9 and time.monotonic() < deadline + 20:
            time.sleep(0.02)
        cpu, waited = watch.interval()
        assert cpu > 50.0 and waited >= 0.0
    finally:
        child.kill()
        child.wait()


def test_a_task_that_ends_takes_nothing_from_the_planner_watchs_interval(tmp_path,
                                                                        monkeypatch):
    """An interval sums the changes of the tasks still there: a thread that ends between two
    reads no longer subtracts its whole time (waits of -0.03 ms were reported)."""
    import bus_tools.host.timing as timing
    main, other = tmp_path / "main", tmp_path / "other"
    main.write_text("1000000 100000 1\n")
    other.write_text("5000000 7000000 3\n")
    monkeypatch.setattr(timing, "_task_schedstat_paths", lambda pid: [str(main), str(other)])
    watch = PlannerWatch(12345)
    main.write_text("3000000 400000 2\n")
    other.write_text("")  # an ended task's read is empty
    assert watch.interval() == pytest.approx((2.0, 0.3))
    main.write_text("4000000 400000 3\n")
    assert watch.interval() == pytest.approx((1.0, 0.0))
    watch.close()


def test_the_planner_watch_keeps_its_files_open_drops_an_ended_thread_and_closes():
    """The watch reads each task's schedstat through a file it opened once (the ECU's 1 kHz
    loop reads it once per plan); a thread that ends is dropped, the others still count."""
    if thread_schedstat() is None:
        pytest.skip("no /proc/.../schedstat on this kernel (CONFIG_SCHED_INFO)")
    child = subprocess.Popen([sys.executable, "-c",
                              "import sys, threading, time\n"
                              "t = threading.Thread(target=time.sleep, args=(1.0,))\n"
                              "t.start(); print('ready', flush=True); t.join()\n"
                              "start = time.process_time()\n"
                              "while time.process_time() - start < 0.1: pass\n"
                              "sys.stdin.readline()"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        fds_before = len(os.listdir("/proc/self/fd"))
        watch = PlannerWatch(child.pid)
        assert len(os.listdir("/proc/self/fd")) == fds_before + 2  # the main thread, the other
        deadline = time.monotonic() + 30
        while (process_schedstat(child.pid) or (0,))[0] < 0.1e9 and \
                time.monotonic() < deadline:
            time.sleep(0.02)  # the sleeping thread has ended, the main thread spins 0.1 s
        assert len(os.listdir(f"/proc/{child.pid}/task")) == 1
        cpu, waited = watch.interval()
        assert cpu > 50.0 and waited >= 0.0
        assert len(os.listdir("/proc/self/fd")) == fds_before + 1  # the ended thread's: closed
        watch.close()
        assert len(os.listdir("/proc/self/fd")) == fds_before
    finally:
        child.kill()
        child.wait()


# -- real-time runs ----------------------------------------------------------------------------
needs_netns = pytest.mark.skipif(not netns.can_unshare(),
                                 reason="no private network namespace (needs root and unshare -n)")


def realtime_run(tmp_path: Path, name: str, *extra: str) -> tuple[dict, str]:
    summary = tmp_path / f"{name}.json"
    proc = subprocess.run(netns.private_netns_command(
        [MOOSE, "run", "--interface", "udp_multicast", "--scenario", "moving", "--mode",
         "realtime", "--until-s", "10", "--summary", str(summary), *extra]),
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return json.loads(summary.read_text()), proc.stdout + proc.stderr


@needs_netns
@pytest.mark.slow
def test_in_real_time_the_perception_frames_follow_the_command_of_their_tick(tmp_path):
    """The plant sends a tick's ENV frames after the ECU_COMMAND that answers its state (or
    after the cut-off when that command is late), so that they never shorten the ECU's window
    to answer (docs/bus.md, timing validity). Its clock starts from the answer to its first
    state (``PlantSettings.first_answer_wait_ms``): before, the ECU's first answer came after
    the next state in nearly every run. The log holds the frames in the order they came."""
    from bus_tools.can.codec import load_database
    from bus_tools.can.framelog import read_log
    log = tmp_path / "bus.log"
    summary, _ = realtime_run(tmp_path, "perception", "--candump", str(log))
    db = load_database()
    names = {m.frame_id: m.name for m in db.messages}
    state_ticks, answered, env_after_answer, order = set(), set(), [], []
    for frame in read_log(log):
        name = names.get(frame.arbitration_id)
        if name not in ("PLANT_STATE", "ECU_COMMAND", "ENV_OBSTACLE"):
            continue
        signals = db.get_message_by_name(name).decode(frame.data, decode_choices=False)
        if name == "PLANT_STATE":
            state_ticks.add(int(signals["tick"]))
            order.append(("state", int(signals["tick"]), frame.timestamp))
        elif name == "ECU_COMMAND":
            answered.add(int(signals["tick_answered"]))
            order.append(("command", int(signals["tick_answered"]), frame.timestamp))
        else:
            tick = int(signals["measured_tick"])
            env_after_answer.append((tick, tick in state_ticks, tick in answered))
    # the run's ticks (the plant announces the obstacle before its clock starts too)
    run_env = [(after_state, after_answer) for tick, after_state, after_answer
               in env_after_answer if tick > 0]
    assert len(run_env) >= 15, run_env
    assert all(after_state for after_state, _ in run_env)  # before: ahead of their state
    # after the answer but where the answer was late (a busy host: a loose bound)
    late_fraction = summary["bus"]["late_commands"] / summary["ticks"]
    followed = sum(after_answer for _, after_answer in run_env)
    assert followed >= len(run_env) * (0.9 - 5 * late_fraction), (followed, late_fraction)
    # the first answer, then the next state a tick after it (not a tick after the first state)
    first_answer = next(t for kind, tick, t in order if (kind, tick) == ("command", 0))
    second_state = next(t for kind, tick, t in order if (kind, tick) == ("state", 1))
    assert second_state - first_answer > 0.8e-3, order[:6]


def _machine_busy_s() -> float:
    """CPU seconds the whole machine has spent busy (every process, the host's steal too)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n")[0].split()[1:9]]
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _children_cpu_s() -> float:
    import resource
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


QUIET_OTHERS_CORES = 0.1
"""A quiet host: everything but the run itself used at most a tenth of a core meanwhile."""


@needs_netns
@pytest.mark.slow
def test_a_quiet_realtime_run_is_valid(tmp_path):
    # "Quiet" is measured, not assumed: the CPU the rest of the machine used during the run
    # (machine busy time minus the run's own processes). An attempt on a busy host does not
    # count. The virtual machines this runs on also lose a virtual CPU to their host for up to
    # 100 ms now and then, unseen by the guest (a SCHED_FIFO loop alone on an idle guest sees
    # it; a SCHED_FIFO loop alone wakes more than 0.5 ms late on up to 1 % of its ticks), and
    # the verdict rightly flags such a run: one of five quiet attempts must be valid (quiet
    # runs here were valid 3 times in 5); a verdict that is never valid fails all five.
    quiet_attempts, busy_hosts = [], []
    for attempt in range(8):
        log = tmp_path / f"quiet{attempt}.blf"
        machine, ours, wall = _machine_busy_s(), _children_cpu_s(), time.monotonic()
        summary, output = realtime_run(tmp_path, f"quiet{attempt}", "--log", str(log))
        others = (_machine_busy_s() - machine) - (_children_cpu_s() - ours)
        others_cores = others / (time.monotonic() - wall)
        timing = summary["timing"]
        assert timing["simulated"] is False and "plant" in timing and "ecu" in timing
        assert timing["plant"]["ticks"] == summary["ticks"] > 300
        assert timing["ecu"]["steps"] >= summary["ticks"] - 5
        assert timing["ecu"]["plans_measured"] == summary["plans"]["count"] > 0
        if others_cores > QUIET_OTHERS_CORES:
            busy_hosts.append(round(others_cores, 2))
            continue
        quiet_attempts.append(timing["reasons"])
        if timing["valid"]:
            assert timing["reasons"] == []
            assert "cannot be trusted" not in output and "timing valid" in output
            # a valid real-time run's log replays closely (bus_tools.app.replay)
            report = tmp_path / "replay.json"
            replayed = subprocess.run([MOOSE, "replay", str(log), "--scenario", "moving",
                                       "--json", str(report)], capture_output=True, text=True,
                                      timeout=300)
            assert replayed.returncode in (0, 3), replayed.stderr
            report = json.loads(report.read_text())
            assert report["mode"] == "realtime"
            assert report["ticks_compared"] == summary["ticks"]
            assert report["max_abs_diff"].get("s", 0.0) < 0.01
            assert report["max_abs_diff"].get("vx", 0.0) < 0.01
            return
        if len(quiet_attempts) == 5:
            pytest.fail(f"five quiet real-time runs all judged not valid: {quiet_attempts}")
    if not quiet_attempts:
        pytest.skip(f"the host was never quiet: other processes used {busy_hosts} cores "
                    "during the attempts")
    pytest.fail(f"no quiet real-time run was valid: {quiet_attempts} (busy: {busy_hosts})")


@needs_netns
@pytest.mark.slow
def test_two_busy_loops_and_no_realtime_priority_make_the_run_not_valid(tmp_path):
    spin = [sys.executable, "-c", "while True: pass"]
    loops = [subprocess.Popen(spin) for _ in range(2)]  # one per core of a 2-core machine
    try:
        summary, output = realtime_run(tmp_path, "loaded", "--rt-priority", "0")
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()
    timing = summary["timing"]
    assert timing["valid"] is False and timing["reasons"], timing
    assert timing["plant"]["scheduling"] == "normal" and timing["ecu"]["scheduling"] == "normal"
    assert timing["plant"]["late_commands"] > 0 and timing["plant"]["tick_overruns"] > 0
    assert "warning: the real-time timing of this run cannot be trusted" in output
    assert "timing NOT VALID" in output
    for reason in timing["reasons"]:
        assert reason in output
