"""What the OS offers for timing, used where permitted and skipped gracefully where not.

``raise_priority``: the calling thread (a node's 1 kHz loop) to SCHED_FIFO, else to a negative
nice value. ``normal_priority``: the calling thread back to SCHED_OTHER at a given nice value
(the planner's worker thread: threads inherit their creator's policy on Linux, and a solve must
never preempt the loop that sends the commands).
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def raise_priority(fifo_priority: int = 10, nice: int = -5) -> str:
    """Returns what was done: ``SCHED_FIFO n``, ``nice n`` or ``unchanged (reason)``."""
    tid = threading.get_native_id()
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo_priority))
        return f"SCHED_FIFO {fifo_priority}"
    except (PermissionError, OSError, AttributeError) as exc:
        fifo_error = exc
    try:
        os.setpriority(os.PRIO_PROCESS, tid, nice)
        return f"nice {nice}"
    except (PermissionError, OSError, AttributeError) as exc:
        log.info("no real-time scheduling (%s; %s): normal priority", fifo_error, exc)
        return f"unchanged ({exc})"


def normal_priority(nice: int = 0) -> None:
    tid = threading.get_native_id()
    try:
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (PermissionError, OSError, AttributeError) as exc:
        log.debug("could not set the nice value of thread %d: %s", tid, exc)
