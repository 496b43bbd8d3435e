"""How the controller's solves run: at the trigger, on a worker while the steps go on, or on a
worker against the deadline; on a thread or in a process of its own.

The replanning schedule (when a plan is triggered, for which start, when it becomes active) is
``ecu/schedule.py`` and is the same in every mode; only the time a solve takes, and so what a
slow solve does to the loop, differs (docs/bus.md, the two timing modes; docs/controller.md,
the replanning schedule):

- ``inline``: solved at the trigger in the caller's thread; the plan is used at its start ss
  whatever its measured time (deterministic; the in-process runner);
- ``overlapped``: solved on a worker while the steps go on, waited for at ss: the same plans
  become active at the same samples as ``inline`` (the problem is fixed at the trigger), but
  the solve hides behind the 2 m of steps before ss (lockstep over a bus);
- ``deadline``: solved on a worker; a plan not ready at ss is missed (real time).

A worker is a thread (CasADi releases the GIL inside IPOPT, but the planner's Python around each
solve then holds the 1 kHz loop for 0.2-0.4 ms at a time) or a process with its own planner
(one start, about 1 s, and the pickling of each problem and plan, tens of microseconds).
"""

from __future__ import annotations

import concurrent.futures
import enum
import logging
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .planner import MotionPlanner, Plan, PlannerParams, SolverSettings

log = logging.getLogger(__name__)

PLANNER_PROCESS_START_TIMEOUT_S = 300.0
"""How long the ECU waits for a planner process to build and warm up its planner."""
CLOSE_TIMEOUT_S = 10.0
"""How long ``SolveExecution.close`` waits for a planner process's last solve before it
terminates the process (a plan takes milliseconds; the longest measured, 402 iterations,
well under a second)."""
OVERLAPPED_WAIT_S = 60.0
"""``ExecutionSettings.overlapped_wait_s`` by default: far above any solve measured (the
longest, 402 iterations, well under a second; plain IPOPT at its iteration limit a few
seconds), so that it never changes a run's plans, only ends a wait that would not end."""

WORKERS = ("thread", "process")


class ExecutionMode(str, enum.Enum):
    """How a solve runs (module docstring)."""

    INLINE = "inline"
    OVERLAPPED = "overlapped"
    DEADLINE = "deadline"


@dataclass(frozen=True)
class ExecutionSettings:
    """How the controller's solves run: one named mode, where a worker solves, and when a
    trigger starts its plan."""

    mode: ExecutionMode = ExecutionMode.INLINE
    """``inline`` (at the trigger, in the caller's thread), ``overlapped`` (on a worker,
    waited for at the plan's start) or ``deadline`` (on a worker, missed when not ready at its
    start: real time). A string names a mode too."""
    worker: str = "thread"
    """``overlapped`` and ``deadline``: ``thread`` in this process, or ``process``: a separate
    process with its own planner, built from ``ControllerSettings.planner`` and ``solver``
    (the planner given to the Controller then only places the nodes)."""
    defer_trigger: bool = True
    """Start a plan (predict its start state, bound the problem, hand it to the solve) only in
    ``Controller.after_output``, which the caller makes once the command is out (the ECU: on the
    bus): a trigger then does not delay that tick's command. The same plans either way (a plan
    starts 2 m later); only the hand-over to braking near standstill, decided at a trigger,
    takes effect one step later. False: the trigger runs inside ``Controller.step``."""
    trigger_after_activation_step: bool = True
    """``deadline`` (real time), with ``defer_trigger``: a trigger due on the step that took a
    plan starts its plan after the next step's command instead, from the same sample. Taking a
    plan (its checks, 0.25-0.4 ms) and starting the next one (prediction, bounds, hand-over to
    the worker, 0.4-0.5 ms) fell on the same step at every plan, and that step's work then ran
    past the next state: its command and often the one after came late (docs/bus.md, timing
    validity). The plan is the same; its solve starts one step later. Without a deadline
    nothing changes."""
    overlapped_wait_s: float = OVERLAPPED_WAIT_S
    """``overlapped``: how long the controller waits at a plan's start for its solve, s. A
    solve still running then is given up as missed, as with a deadline (the previous plan
    stays in use, no plan is triggered while the worker is busy): a solve that never returns
    must not hold the ECU, and the plant it steps in lockstep, for good."""
    worker_nice: int = 0
    """Nice value of the planner's worker thread or process (the loop itself runs SCHED_FIFO
    or at a negative nice where permitted; a positive value here starves the planner whenever
    another process wants the CPU)."""

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "mode", ExecutionMode(self.mode))
        except ValueError:
            raise ValueError(f"execution mode {self.mode!r}: expected one of "
                             f"{', '.join(m.value for m in ExecutionMode)}") from None
        if self.worker not in WORKERS:
            raise ValueError(f"planner worker {self.worker!r}: expected 'thread' or 'process'")
        if not self.overlapped_wait_s > 0:
            raise ValueError(f"overlapped_wait_s {self.overlapped_wait_s!r}: expected a time "
                             "in seconds > 0")

    @property
    def uses_worker(self) -> bool:
        """Solves run on a worker (``overlapped``, ``deadline``)."""
        return self.mode is not ExecutionMode.INLINE

    @property
    def deadline(self) -> bool:
        """A plan not ready at its start is missed (real time); else plan timing is simulated."""
        return self.mode is ExecutionMode.DEADLINE

    @property
    def in_planner_process(self) -> bool:
        """Solves run in a planner process of their own."""
        return self.uses_worker and self.worker == "process"

    def describe(self) -> str:
        return "inline at the trigger" if not self.uses_worker else \
            f"{self.mode.value} on a worker {self.worker}"


# -- the worker: a thread or a process ---------------------------------------------------------
def _planner_thread_init(nice: int) -> None:
    """The planner's worker thread: normal scheduling (it inherits the loop's real-time policy
    otherwise), so the 1 kHz loop always preempts a solve; a late plan is covered by the
    previous one, a late command by nothing."""
    from bus_tools.host.realtime import normal_priority
    normal_priority(nice)


class _DaemonThreadExecutor(concurrent.futures.Executor):
    """One daemon thread that runs the calls submitted, in order. ``ThreadPoolExecutor``'s
    threads are joined at the interpreter's exit, so that a solve that never returns would
    keep the ECU from exiting; a daemon thread is left behind instead."""

    def __init__(self, name: str, initializer: Callable[..., None], initargs: tuple) -> None:
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._work, args=(initializer, initargs),
                                        name=name, daemon=True)
        self._thread.start()

    def _work(self, initializer: Callable[..., None], initargs: tuple) -> None:
        try:
            initializer(*initargs)
            broken = None
        except Exception as exc:  # noqa: BLE001 - every call then fails with it
            log.exception("the planner thread's start failed")
            broken = exc
        while (call := self._calls.get()) is not None:
            future, fn, args, kwargs = call
            if not future.set_running_or_notify_cancel():
                continue
            if broken is not None:
                future.set_exception(RuntimeError(f"the planner thread's start failed: "
                                                  f"{broken}"))
                continue
            try:
                future.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # noqa: BLE001 - the caller's future carries it
                future.set_exception(exc)

    def submit(self, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._calls.put((future, fn, args, kwargs))
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if cancel_futures:
            try:
                while (call := self._calls.get_nowait()) is not None:
                    call[0].cancel()
            except queue.Empty:
                pass
        self._calls.put(None)
        if wait:
            self._thread.join()


_PROCESS_PLANNER: MotionPlanner | None = None
"""In a planner process (and only there): its planner, built by ``_planner_process_init``."""


def _planner_process_init(nice: int, params: PlannerParams, solver: SolverSettings) -> None:
    """A planner process: normal scheduling, its own planner, built and warmed up once. It
    dies with the ECU (which may be killed, or stop dead by fault injection) and leaves Ctrl-C
    to the ECU, which shuts it down."""
    global _PROCESS_PLANNER
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the pool's own EOF handling remains
        log.debug("no PR_SET_PDEATHSIG for the planner process", exc_info=True)
    if os.getppid() == 1:  # the ECU died before prctl took effect
        os._exit(1)
    _planner_thread_init(nice)
    _PROCESS_PLANNER = MotionPlanner(params, solver)
    _PROCESS_PLANNER.warm_up()


_ONE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
"""The planner process's environment beside the ECU's: no BLAS or OpenMP threads of its own."""


def _solve_in_process(start_s, start_state, kappa, emin, emax, previous):
    return _PROCESS_PLANNER.solve(start_s, start_state, kappa, emin, emax,
                                  previous=previous).prepare_lookups()


def _ready_in_process() -> bool:
    return _PROCESS_PLANNER is not None


# -- one solve -----------------------------------------------------------------------------------
class Solve:
    """A plan being solved, or solved: ``ready``, ``result`` (waits), ``when_done``."""

    def __init__(self, plan: Plan | None = None,
                 future: concurrent.futures.Future | None = None) -> None:
        self._plan = plan
        self._future = future

    def ready(self) -> bool:
        return self._future is None or self._future.done()

    def result(self) -> Plan:
        """The plan, waiting for the worker if it still solves."""
        return self._plan if self._future is None else self._future.result()

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the solve; whether it is done."""
        if self._future is None:
            return True
        done, _ = concurrent.futures.wait([self._future], timeout=timeout_s)
        return bool(done)

    def when_done(self, callback: Callable[[Plan], None]) -> None:
        """Call ``callback`` with the plan once solved (a failed solve is only logged)."""
        if self._future is None:
            callback(self._plan)
            return

        def done(future: concurrent.futures.Future) -> None:
            try:
                plan = future.result()
            except Exception:  # noqa: BLE001 - a failed late plan is only logged
                log.exception("late plan failed")
                return
            callback(plan)

        self._future.add_done_callback(done)


class SolveExecution:
    """Runs the planner's solves as ``ExecutionSettings`` says. The worker (if any) is started
    here, before the loop's clock starts, and stopped by ``close``."""

    def __init__(self, settings: ExecutionSettings, planner: MotionPlanner,
                 params: PlannerParams, solver: SolverSettings) -> None:
        self.settings = settings
        self.planner = planner
        self._executor: concurrent.futures.Executor | None = None
        self._solve_fn = self._solve_on_worker_thread
        self._last_future: concurrent.futures.Future | None = None
        if settings.in_planner_process:
            import multiprocessing
            # spawn, not fork: the node may run threads (the recorder's) that fork would copy
            # in whatever state they are
            self._executor = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=multiprocessing.get_context("spawn"),
                initializer=_planner_process_init,
                initargs=(settings.worker_nice, params, solver))
            self._solve_fn = _solve_in_process
            # start it and wait for its planner now, not at the first trigger
            # with one BLAS thread from its start (it inherits this environment): the planner
            # pins casadi's OpenBLAS to one thread anyway (bus_tools.host.blas), and numpy's
            # server thread, made at import while the process still had the real-time loop's
            # SCHED_FIFO, woke now and then at that priority beside the nodes' loops
            saved = {name: os.environ.get(name) for name in _ONE_THREAD_ENV}
            os.environ.update(_ONE_THREAD_ENV)
            try:
                started = self._executor.submit(_ready_in_process)
                ready = started.result(timeout=PLANNER_PROCESS_START_TIMEOUT_S)
            finally:
                for name, value in saved.items():
                    if value is None:
                        os.environ.pop(name, None)
                    else:
                        os.environ[name] = value
            if not ready:
                raise RuntimeError("the planner process did not build its planner")
        elif settings.uses_worker:
            self._executor = _DaemonThreadExecutor("planner", _planner_thread_init,
                                                   (settings.worker_nice,))
            self._executor.submit(lambda: None).result()  # the thread exists before the clock

    def _solve_on_worker_thread(self, start_s, start_state, kappa, emin, emax, previous):
        return self.planner.solve(start_s, start_state, kappa, emin, emax,
                                  previous).prepare_lookups()

    @property
    def has_worker(self) -> bool:
        """A worker thread or process solves."""
        return self._executor is not None

    def busy(self) -> bool:
        """The worker still solves the last plan handed to it (a late plan, with a deadline)."""
        return self._last_future is not None and not self._last_future.done()

    def solve(self, start_s: float, start_state: np.ndarray, kappa: np.ndarray,
              emin: np.ndarray, emax: np.ndarray, previous: Plan | None) -> Solve:
        """Solve (12) as the mode says: now, or handed to the worker."""
        if self._executor is None:
            return self.solve_inline(start_s, start_state, kappa, emin, emax, previous)
        future = self._executor.submit(self._solve_fn, start_s, start_state, kappa, emin, emax,
                                       previous)
        self._last_future = future
        return Solve(future=future)

    def solve_inline(self, start_s: float, start_state: np.ndarray, kappa: np.ndarray,
                     emin: np.ndarray, emax: np.ndarray, previous: Plan | None) -> Solve:
        """Solve now, in the caller's thread, whatever the mode."""
        return Solve(plan=self.planner.solve(start_s, start_state, kappa, emin, emax,
                                             previous=previous))

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Stop the worker. A solve still running is waited for up to ``timeout_s``, so that a
        solve that never returns (fatrop 1.1.8 once looped for good: docs/controller.md, the
        solver back ends) cannot hold the ECU at exit: a planner process still solving after
        that is terminated; a worker thread, which cannot be stopped, is left behind (a daemon
        thread: it does not hold the exit either)."""
        if self._executor is None:
            return
        if self._last_future is not None:
            try:
                self._last_future.result(timeout=timeout_s)
            except concurrent.futures.TimeoutError:
                if self.settings.in_planner_process:
                    log.warning("the planner process still solves after %.1f s: terminated",
                                timeout_s)
                    self._terminate_planner_process()
                else:
                    log.warning("the planner thread still solves after %.1f s: left behind",
                                timeout_s)
                    self._executor.shutdown(wait=False, cancel_futures=True)
                    return
            except Exception:  # noqa: BLE001 - its outcome no longer matters, only the exit
                log.debug("the last solve failed while closing", exc_info=True)
        self._executor.shutdown(wait=True, cancel_futures=True)

    def _terminate_planner_process(self) -> None:
        terminate = getattr(self._executor, "terminate_workers", None)  # Python >= 3.14
        if terminate is not None:
            terminate()
            return
        for process in list(getattr(self._executor, "_processes", {}).values()):
            process.terminate()
            process.join(timeout=5.0)
