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
(one start, about 1 s), fed over a pipe by the caller's own thread: each problem pickled and
written by the caller, each plan read and unpickled by the caller, tens of microseconds each.
"""

from __future__ import annotations

import collections
import concurrent.futures
import enum
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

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
    plan, or on the step that detected the obstacle, starts its plan after the next step's
    command instead, from the same sample. Taking a plan (its checks, 0.25-0.4 ms) and starting
    the next one (prediction, bounds, hand-over to the worker, 0.4-0.5 ms) fell on the same
    step at every plan, and that step's work then ran past the next state: its command and
    often the one after came late (docs/bus.md, timing validity). The detection's step is the
    loop's first in the paper's scenarios, where every path runs for the first time. The plan
    is the same; its solve starts one step later. Without a deadline nothing changes."""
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
_PROCESS_LAST_PLAN: Plan | None = None
"""In a planner process: the last plan it solved, which the ECU names by its id as the next
warm start instead of sending it back (``_PlannerProcess.submit_solve``)."""


def other_planner(params: PlannerParams, solver: SolverSettings) -> MotionPlanner:
    """A planner for other parameters than the ECU started with (a lowered mu_hat,
    ``ControllerSettings.friction_estimate``), never compiled: the JIT of a new NLP takes
    50-90 s (fatrop, measured on 2 vCPUs), far beyond a run; without it one builds in about
    1 s."""
    return MotionPlanner(params, replace(solver, jit=False))


def _planner_process_init(nice: int, params: PlannerParams, solver: SolverSettings,
                          other_params: tuple[PlannerParams, ...] = ()) -> None:
    """A planner process: normal scheduling, its own planner, built and warmed up once, and
    one for each of ``other_params`` (``other_planner``). It dies with the ECU (which may be
    killed, or stop dead by fault injection) and leaves Ctrl-C to the ECU, which shuts it
    down."""
    global _PROCESS_PLANNER
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the pipe's end of file remains
        log.debug("no PR_SET_PDEATHSIG for the planner process", exc_info=True)
    if os.getppid() == 1:  # the ECU died before prctl took effect
        os._exit(1)
    _planner_thread_init(nice)
    _PROCESS_PLANNER = MotionPlanner(params, solver)
    _PROCESS_PLANNER.warm_up()
    for other in other_params:
        _PROCESS_OTHER_PLANNERS[other] = other_planner(other, solver)


def _planner_process_main(connection, nice: int, params: PlannerParams,
                          solver: SolverSettings,
                          other_params: tuple[PlannerParams, ...] = ()) -> None:
    """The planner process's only thread: build the planner, then answer each call that comes
    over ``connection`` in order, ``(ok, result or exception)``, until ``None`` or the ECU's
    end closes."""
    try:
        _planner_process_init(nice, params, solver, other_params)
        broken = None
    except Exception as exc:  # noqa: BLE001 - every call then fails with it
        log.exception("the planner process's start failed")
        broken = RuntimeError(f"the planner process's start failed: {exc!r}")
    while True:
        try:
            call = connection.recv()
        except (EOFError, OSError):
            return  # the ECU closed its end, or died
        if call is None:
            return
        fn, args = call
        if broken is not None:
            reply = (False, broken)
        else:
            try:
                reply = (True, fn(*args))
            except BaseException as exc:  # noqa: BLE001 - the ECU's future carries it
                reply = (False, exc)
        try:
            connection.send(reply)
        except (EOFError, OSError):
            return
        except Exception as exc:  # noqa: BLE001 - an exception that does not pickle
            connection.send((False, RuntimeError(f"planner process: {reply[1]!r} ({exc})")))


@dataclass(frozen=True)
class _LastPlan:
    """The planner process's own last plan, named by its id (``_PROCESS_LAST_PLAN``)."""

    plan_id: int


_ONE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
"""The planner process's environment beside the ECU's: no BLAS or OpenMP threads of its own."""


def _solve_in_process(start_s, start_state, kappa, emin, emax, previous):
    global _PROCESS_LAST_PLAN
    if isinstance(previous, _LastPlan):
        if _PROCESS_LAST_PLAN is None or _PROCESS_LAST_PLAN.plan_id != previous.plan_id:
            raise RuntimeError(f"the planner process has no plan {previous.plan_id} to start "
                               "from")
        previous = _PROCESS_LAST_PLAN
    plan = _PROCESS_PLANNER.solve(start_s, start_state, kappa, emin, emax,
                                  previous=previous).prepare_lookups()
    _PROCESS_LAST_PLAN = plan
    return plan


def _ready_in_process() -> bool:
    return _PROCESS_PLANNER is not None


_PROCESS_OTHER_PLANNERS: dict = {}
"""In a planner process: the planners it built for other parameters, by them."""


def _use_params_in_process(params: PlannerParams) -> bool:
    """Solve the next problems with ``params`` (``SolveExecution.use_planner_params``); the
    last plan is forgotten (its friction slack is an offset from the old mu_hat)."""
    global _PROCESS_PLANNER, _PROCESS_LAST_PLAN
    planner = _PROCESS_PLANNER
    if planner.params != params:
        _PROCESS_OTHER_PLANNERS.setdefault(planner.params, planner)
        planner = _PROCESS_OTHER_PLANNERS.get(params)
        if planner is None:
            planner = _PROCESS_OTHER_PLANNERS[params] = other_planner(params,
                                                                      _PROCESS_PLANNER.settings)
        _PROCESS_PLANNER = planner
    _PROCESS_LAST_PLAN = None
    return True


def _log_failure(future: "_PipeFuture") -> None:
    try:
        future.result()
    except Exception as exc:  # noqa: BLE001 - nobody else waits for this call
        log.warning("the planner process could not take new planner parameters: %r", exc)


class _PipeFuture:
    """A call in the planner process, with the methods of ``concurrent.futures.Future`` that
    ``Solve`` and ``SolveExecution`` use. No thread completes it: the caller's own ``done``,
    ``result`` and ``add_done_callback`` read the pipe (``_PlannerProcess``)."""

    def __init__(self, process: "_PlannerProcess") -> None:
        self._process = process
        self._finished = False
        self._succeeded = False
        self._value: object = None
        self._callbacks: list[Callable[["_PipeFuture"], None]] = []

    def done(self) -> bool:
        if not self._finished:
            self._process.receive_ready()
        return self._finished

    def result(self, timeout: float | None = None):
        """The call's result, waiting up to ``timeout`` s (None: for good) for its reply."""
        if not self._finished:
            self._process.receive_until(self, timeout)
            if not self._finished:
                raise concurrent.futures.TimeoutError()
        if self._succeeded:
            return self._value
        raise self._value

    def add_done_callback(self, fn: Callable[["_PipeFuture"], None]) -> None:
        """Call ``fn`` with this future once done: now, or when a later read finds its reply."""
        if self._finished:
            fn(self)
        else:
            self._callbacks.append(fn)

    def _finish(self, succeeded: bool, value: object) -> None:
        self._finished, self._succeeded, self._value = True, succeeded, value
        callbacks, self._callbacks = self._callbacks, []
        for fn in callbacks:
            try:
                fn(self)
            except Exception:  # noqa: BLE001 - as concurrent.futures does
                log.exception("a planner callback failed")


class _PlannerProcess:
    """The planner process, fed over a pipe by the caller's own thread: the ECU has no threads
    for it. ``ProcessPoolExecutor``'s manager and feeder threads pickled each problem beside
    the real-time loop, and held the GIL against it in the steps after every trigger
    (docs/bus.md, timing validity). Here a call is pickled and written by ``submit``, in the
    caller's thread (the ECU: after the step's command, ``Controller.after_output``); its reply
    is read and unpickled by the first ``done`` or ``result`` that finds it. Calls are answered
    in order."""

    def __init__(self, nice: int, params: PlannerParams, solver: SolverSettings,
                 other_params: tuple[PlannerParams, ...] = ()) -> None:
        import multiprocessing
        import select
        # spawn, not fork: the node may run threads (the recorder's) that fork would copy in
        # whatever state they are
        context = multiprocessing.get_context("spawn")
        self._connection, child_end = context.Pipe()
        self.process = context.Process(target=_planner_process_main, name="moose-hil-planner",
                                       args=(child_end, nice, params, solver, other_params),
                                       daemon=True)
        # with one BLAS thread from its start (it inherits this environment): the planner pins
        # casadi's OpenBLAS to one thread anyway (bus_tools.host.blas), and numpy's server
        # thread, made at import while the process still had the real-time loop's SCHED_FIFO,
        # woke now and then at that priority beside the nodes' loops
        saved = {name: os.environ.get(name) for name in _ONE_THREAD_ENV}
        os.environ.update(_ONE_THREAD_ENV)
        try:
            self.process.start()
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
        child_end.close()
        self._poll = select.poll()  # one system call a look, not a selector built each time
        self._poll.register(self._connection.fileno(), select.POLLIN)
        self._pending: collections.deque[_PipeFuture] = collections.deque()
        self._last_received: Plan | None = None
        self._broken: BaseException | None = None

    @property
    def pid(self) -> int:
        return self.process.pid

    def submit(self, fn: Callable, /, *args) -> _PipeFuture:
        """Call ``fn(*args)`` in the planner process (``fn`` a module's function)."""
        future = _PipeFuture(self)
        if self._broken is not None:
            future._finish(False, self._broken)
            return future
        try:
            self._connection.send((fn, args))
        except (OSError, EOFError) as exc:
            self._break(exc)
            future._finish(False, self._broken)
            return future
        self._pending.append(future)
        return future

    def submit_solve(self, start_s, start_state, kappa, emin, emax,
                     previous: Plan | None) -> _PipeFuture:
        """A solve of (12). A previous plan that is the process's own last one is named by its
        id, not pickled again (17 kB, about 0.1 ms of the caller's thread at each trigger)."""
        if previous is not None and previous is self._last_received and not self._pending:
            previous = _LastPlan(previous.plan_id)
        return self.submit(_solve_in_process, start_s, start_state, kappa, emin, emax,
                           previous)

    def receive_ready(self) -> None:
        """Read every reply already in the pipe, without waiting."""
        while self._pending and self._poll.poll(0):
            self._receive()

    def receive_until(self, future: _PipeFuture, timeout_s: float | None) -> None:
        """Read replies until ``future`` has its own, or ``timeout_s`` has passed."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not future._finished and self._pending:
            remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            if not self._connection.poll(remaining):
                return
            self._receive()

    def _receive(self) -> None:
        try:
            succeeded, value = self._connection.recv()
        except (EOFError, OSError) as exc:
            self._break(exc)
            return
        if succeeded and isinstance(value, Plan):
            self._last_received = value
        self._pending.popleft()._finish(succeeded, value)

    def _break(self, cause: BaseException) -> None:
        """The process is gone: every call waiting, and every later one, fails."""
        self.process.join(timeout=1.0)
        self._broken = RuntimeError(f"the planner process ended (exit code "
                                    f"{self.process.exitcode}): {cause!r}")
        while self._pending:
            self._pending.popleft()._finish(False, self._broken)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """End the process once it has answered the call it is in; ``wait``: until it has
        ended (terminated after ``CLOSE_TIMEOUT_S``). Calls not answered are cancelled."""
        while self._pending:
            self._pending.popleft()._finish(False, concurrent.futures.CancelledError())
        try:
            self._connection.send(None)
        except (OSError, EOFError):
            pass
        if wait:
            self.process.join(timeout=CLOSE_TIMEOUT_S)
            if self.process.is_alive():
                self.terminate()
        self._connection.close()

    def terminate(self) -> None:
        self.process.terminate()
        self.process.join(timeout=5.0)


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
        try:
            self._future.result(timeout=timeout_s)
        except concurrent.futures.TimeoutError:
            return False
        except Exception:  # noqa: BLE001 - a failed solve is done too; result() raises it
            pass
        return True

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
                 params: PlannerParams, solver: SolverSettings,
                 other_params: tuple[PlannerParams, ...] = ()) -> None:
        """``other_params``: planner parameters a planner process may be asked for later
        (``use_planner_params``), built at its start (``other_planner``)."""
        self.settings = settings
        self.planner = planner
        self._executor: _DaemonThreadExecutor | _PlannerProcess | None = None
        self._last_future: concurrent.futures.Future | _PipeFuture | None = None
        if settings.in_planner_process:
            # started, and its planner built, now, not at the first trigger
            self._executor = _PlannerProcess(settings.worker_nice, params, solver,
                                             tuple(other_params))
            try:
                ready = self._executor.submit(_ready_in_process).result(
                    timeout=PLANNER_PROCESS_START_TIMEOUT_S)
            except concurrent.futures.TimeoutError:
                self._executor.terminate()
                raise RuntimeError(f"the planner process did not build its planner within "
                                   f"{PLANNER_PROCESS_START_TIMEOUT_S:.0f} s") from None
            except BaseException:
                self._executor.terminate()
                raise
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
        if isinstance(self._executor, _PlannerProcess):
            future = self._executor.submit_solve(start_s, start_state, kappa, emin, emax,
                                                 previous)
        else:
            future = self._executor.submit(self._solve_on_worker_thread, start_s, start_state,
                                           kappa, emin, emax, previous)
        self._last_future = future
        return Solve(future=future)

    def use_planner_params(self, params: PlannerParams, planner: MotionPlanner | None) -> None:
        """Solve the next problems with ``params`` (a lowered mu_hat: ``ControllerSettings.
        friction_estimate``): with ``planner`` in this process, or with the planner process's
        own for them, which it builds (about 0.3 s, once for each) before its next solve."""
        if isinstance(self._executor, _PlannerProcess):
            future = self._executor.submit(_use_params_in_process, params)
            future.add_done_callback(_log_failure)
        else:
            self.planner = planner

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
                    self._executor.terminate()
                else:
                    log.warning("the planner thread still solves after %.1f s: left behind",
                                timeout_s)
                    self._executor.shutdown(wait=False, cancel_futures=True)
                    return
            except Exception:  # noqa: BLE001 - its outcome no longer matters, only the exit
                log.debug("the last solve failed while closing", exc_info=True)
        self._executor.shutdown(wait=True, cancel_futures=True)

    @property
    def planner_pid(self) -> int | None:
        """The planner process's id (``worker`` ``process``), else None."""
        return self._executor.pid if isinstance(self._executor, _PlannerProcess) else None
