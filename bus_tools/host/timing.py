"""Timing you can trust: what each node measures of its own real-time behaviour, and the verdict.

A real-time run is a faithful emulation only while the host keeps up with it. Each node measures
its own timing while it runs (cheaply: counters in the loops, the kernel's scheduler statistics
``/proc/.../schedstat`` once per plan), and the run summary gets

    "timing": {"valid": bool, "reasons": [...], "plant": {...}, "ecu": {...}, "limits": {...}}

``valid`` is false when the host, not the controller, may have changed the outcome: when what
the plant integrated, or what the planner delivered, differs from an ideal host's by more than
limits that come from the 1 ms tick and the plan budgets (the time to drive 2 m, 80 ms at 25 m/s):

- Commands in time: a command that misses its tick leaves the previous one held one tick more.
  The zero-order hold already delays a command by half a tick on average; late commands may add
  at most a tenth of that: at most 5 % of the ticks late (``MAX_LATE_FRACTION``).
- No long gaps: a stall holds the command, or freezes the plant's clock, for its whole length
  while the planner runs on the wall clock. Allowed: a tenth of the shortest plan budget of the
  run (``GAP_SHARE_OF_BUDGET``; 8 ms, 8 ticks at 25 m/s), for the longest run of late commands
  and for the plant's worst overrun.
- The planner gets the CPU: a plan that missed its budget although its solve would have fitted
  once the time it waited for a CPU is taken out (the kernel's run-queue delay of the planner
  process, ``/proc/PID/task/*/schedstat``) missed because of the host. Allowed: none. A plan that
  misses with its CPU time above the budget is the controller's miss (``plans.missed``), not a
  timing failure.

What each node measures says which one fell behind: the plant's tick overruns (a tick whose work
ends after the next tick's deadline, so its state goes out late; count and worst), the ECU's loop
overruns (a state handled more than one tick after it reached the ECU's socket; count and
worst), the planner's CPU waits; the reasons name them.

On this project's 2-core virtual machines the host itself preempts a virtual CPU for 1-5 ms
every second or so, now and then for 100 ms (measured with a SCHED_FIFO loop alone on an idle
guest); the limits above pass the former and flag the latter, which engages the plant's
fallback.

In lockstep, timing is simulated (the plant waits for every command, a plan's solve time is
compared with its budget, never raced against the car): ``{"valid": true, "simulated": true}``,
nothing measured.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from pathlib import Path

from ..core.tick import TICK_US

log = logging.getLogger(__name__)

MAX_LATE_FRACTION = 0.05
"""Late commands: at most this share of the ticks (a tenth of the zero-order hold's own
half-tick mean delay)."""
GAP_SHARE_OF_BUDGET = 0.1
"""The longest run of late commands and the plant's worst overrun: at most this share of the
shortest plan budget."""


def limits(plan_budget_ms: float) -> dict:
    gap_us = GAP_SHARE_OF_BUDGET * plan_budget_ms * 1e3
    return {"tick_us": TICK_US, "plan_budget_ms_min": plan_budget_ms,
            "max_late_fraction": MAX_LATE_FRACTION, "max_gap_us": gap_us, "max_late_streak": max(int(gap_us // TICK_US), 1),
            "max_starved_plans": 0}


# -- the kernel's scheduler statistics -------------------------------------------------------
def _schedstat_fields(content: str | bytes) -> tuple[int, int]:
    """(ns on a CPU, ns waiting on a run queue) from a ``schedstat`` file's content; raises
    ValueError or IndexError on anything else (an ended task's empty read)."""
    fields = content.split()
    return int(fields[0]), int(fields[1])


def _schedstat(path: str | Path) -> tuple[int, int] | None:
    """(ns on a CPU, ns waiting on a run queue) of one task, or None where not available."""
    try:
        return _schedstat_fields(Path(path).read_text())
    except (OSError, ValueError, IndexError):
        return None


def _task_schedstat_paths(pid: int) -> list[str] | None:
    """The ``schedstat`` file of every thread of process ``pid``, None if it has none."""
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    return [f"/proc/{pid}/task/{tid}/schedstat" for tid in tasks]


def thread_schedstat() -> tuple[int, int] | None:
    """(ns on a CPU, ns runnable but waiting) of the calling thread since it started."""
    return _schedstat(f"/proc/self/task/{threading.get_native_id()}/schedstat")


def process_schedstat(pid: int) -> tuple[int, int] | None:
    """The same, summed over every thread of process ``pid``."""
    paths = _task_schedstat_paths(pid)
    if paths is None:
        return None
    run = wait = 0
    found = False
    for path in paths:
        stat = _schedstat(path)
        if stat is not None:
            run, wait, found = run + stat[0], wait + stat[1], True
    return (run, wait) if found else None


class PlannerWatch:
    """The run-queue delay and CPU time of the planner process between two plan records.

    The 1 kHz loop reads it once per plan, so it keeps each task's ``schedstat`` open and
    reads it with one ``pread``: opening and reading the files by path took 0.9 ms at the
    median (1.4 ms at most) inside a real-time ECU, where every system call gave the GIL to
    the process pool's threads then sending the plan to the planner (the ECU has none now:
    ``ecu.execution``), and made the next two commands late at every plan. The tasks are
    those of the planner process when the watch starts (after its planner is built: its solves
    run in its main thread); a task that ends is dropped, and the others' changes still
    count."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        # each task's file, with its (cpu ns, waited ns) at the previous read: an interval is
        # the sum of the changes of the tasks still there, so that a task that ends takes
        # nothing away from it (its whole time dropped out of a sum of totals)
        self._fds: dict[int, tuple[int, int] | None] = {}
        for path in _task_schedstat_paths(pid) or ():
            try:
                self._fds[os.open(path, os.O_RDONLY)] = None
            except OSError:
                continue
        self._read()

    def _read(self) -> tuple[int, int] | None:
        """The change since the previous read, in ns, of the tasks still there; None if none
        is."""
        run = wait = 0
        found = False
        for fd, last in list(self._fds.items()):
            try:
                fields = _schedstat_fields(os.pread(fd, 128, 0))
            except (OSError, ValueError, IndexError):  # the task ended
                del self._fds[fd]
                os.close(fd)
                continue
            self._fds[fd] = fields
            found = True
            if last is not None:
                run, wait = run + fields[0] - last[0], wait + fields[1] - last[1]
        return (run, wait) if found else None

    def interval(self) -> tuple[float, float] | None:
        """(cpu ms, waited ms) since the previous call (or since start), None if unreadable."""
        change = self._read()
        return None if change is None else (change[0] * 1e-6, change[1] * 1e-6)

    def close(self) -> None:
        """Close the files it holds."""
        for fd in self._fds:
            os.close(fd)
        self._fds = {}


def plan_starved(missed: bool, solve_ms: float, budget_ms: float, wait_ms: float | None) -> bool:
    """A missed plan that would have met its budget without the time it waited for a CPU. A
    plan never reported ready (solve_ms NaN) took at least twice its budget."""
    if not missed or wait_ms is None or not math.isfinite(budget_ms):
        return False
    elapsed = solve_ms if math.isfinite(solve_ms) else 2.0 * budget_ms
    return elapsed - wait_ms <= budget_ms


# -- the verdict -----------------------------------------------------------------------------
def verdict(mode: str, plant: dict | None, ecu: dict | None) -> dict:
    """``timing`` of the run summary from the nodes' own measurements (either may be missing:
    a node run alone, or one that died)."""
    if mode != "realtime":
        return {"valid": True, "simulated": True,
                "note": "lockstep: timing is simulated (the plant waits for every command; a "
                        "plan's solve time is compared with its budget), nothing to trust or "
                        "distrust"}
    budget = float((plant or {}).get("plan_budget_ms_min") or 80.0)
    lim = limits(budget)
    reasons = []
    plant, ecu = plant or {}, ecu or {}
    culprits = []
    if plant.get("tick_overruns"):
        culprits.append(f"the plant overran {plant['tick_overruns']} ticks")
    if ecu.get("loop_overruns"):
        culprits.append(f"the ECU handled {ecu['loop_overruns']} states more than a tick late")
    why = f" ({'; '.join(culprits)})" if culprits else ""
    if plant:
        ticks = max(int(plant.get("ticks", 0)), 1)
        worst = float(plant.get("tick_overrun_us_max", 0.0))
        if worst > lim["max_gap_us"]:
            reasons.append(f"the plant stalled: a tick ended {worst / 1e3:.1f} ms after the next "
                           f"deadline (> {lim['max_gap_us'] / 1e3:.1f} ms, a tenth of the "
                           f"shortest plan budget, {budget:.0f} ms)")
        late = int(plant.get("late_commands", 0))
        if late > MAX_LATE_FRACTION * ticks:
            reasons.append(f"{late} of {ticks} commands were late (> {MAX_LATE_FRACTION:.0%})"
                           + why)
        streak = int(plant.get("late_streak_max", 0))
        if streak > lim["max_late_streak"]:
            reasons.append(f"{streak} commands in a row were late (> {lim['max_late_streak']} "
                           f"ticks of held command){why}")
    if ecu:
        starved = int(ecu.get("planner_starved_plans", 0))
        if starved:
            reasons.append(f"{starved} plans missed their budget only because the planner "
                           f"waited for a CPU (worst wait {ecu.get('planner_wait_ms_max', 0):.1f}"
                           " ms)")
    out = {"valid": not reasons, "simulated": False, "reasons": reasons, "limits": lim}
    if plant:
        out["plant"] = plant
    if ecu:
        out["ecu"] = ecu
    if not plant or not ecu:
        out["incomplete"] = f"no timing from the {'plant' if not plant else 'ECU'}"
    return out
