"""The replanning schedule alone (ecu/schedule.py: s and integer nanoseconds, no threads, no
clock), the execution modes alone (ecu/execution.py), and the ECU's reading of the DBC
(ecu/bus_contract.py)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bus_tools.can.codec import load_database
from ecu.bus_contract import PLAN_STATUS_NAMES, EcuSignals, plan_status_name
from ecu.execution import ExecutionMode, ExecutionSettings, SolveExecution
from ecu.planner import _PLAN_CACHES, MotionPlanner
from ecu.schedule import LATE_TOLERANCE_M, Outcome, ReplanSchedule

REPLAN_M = 2.0
SPEED_MPS = 25.0
STEP_M = SPEED_MPS * 1e-3  # 1 ms at 25 m/s
STEP_NS = 1_000_000


def drive(schedule: ReplanSchedule, s0: float, steps: int, ready=lambda slot, s: True):
    """Step the schedule along s = s0 + k STEP_M as the controller does: detect, activate,
    trigger. Returns the triggers (s, start) and the activations (s, outcome, start)."""
    triggers, activations = [], []
    for k in range(steps):
        s, time_ns = s0 + k * STEP_M, k * STEP_NS
        schedule.detect(s)
        pending = schedule.pending
        if pending is not None:
            activation = schedule.activation(s, ready(pending, s))
            if activation is not None:
                activations.append((s, activation.outcome, activation.slot.start_s_m))
        if schedule.trigger_due(s):
            start = schedule.next_start(s)
            schedule.schedule(start.start_s_m, s, time_ns, SPEED_MPS)
            triggers.append((s, start.start_s_m))
    return triggers, activations


# -- the schedule ------------------------------------------------------------------------------
def test_detection_happens_once_at_the_first_sample_with_an_obstacle():
    schedule = ReplanSchedule(REPLAN_M, 3.0)
    assert not schedule.detected and not schedule.trigger_due(5.0)
    assert schedule.detect(5.0)
    assert not schedule.detect(5.1)
    assert schedule.detected and schedule.next_trigger_s == 5.0


def test_the_first_plan_starts_2_m_after_detection_and_plans_are_triggered_every_2_m():
    s0 = 10.0
    triggers, activations = drive(ReplanSchedule(REPLAN_M, 3.0), s0, 1000)  # 25 m
    # the first trigger at detection, for ss = s0 + 2 (the 2 m between are straight braking)
    assert triggers[0] == (s0, s0 + REPLAN_M)
    starts = [start for _, start in triggers]
    np.testing.assert_allclose(np.diff(starts), REPLAN_M)
    assert len(triggers) == 13  # s0, s0 + 2, ..., s0 + 24
    for (s, start), (previous_s, previous_start) in zip(triggers[1:], triggers):
        # each plan is triggered where the previous one becomes active: ss - 2, within a step
        assert previous_start <= s < previous_start + STEP_M
        assert start == previous_start + REPLAN_M
    # each plan becomes active at the first sample at its start
    assert [outcome for _, outcome, _ in activations] == [Outcome.ON_TIME] * 12
    for s, _, start in activations:
        assert start <= s < start + STEP_M


def test_the_budget_is_the_time_to_drive_2_m_and_a_longer_solve_is_missed():
    schedule = ReplanSchedule(REPLAN_M, 3.0)
    schedule.detect(0.0)
    slot = schedule.schedule(schedule.next_start(0.0).start_s_m, 0.0, 123, SPEED_MPS)
    assert slot.budget_s == pytest.approx(0.08)
    assert slot.triggered_time_s == 123e-9
    assert not slot.missed(0.079, late=False)
    assert slot.missed(0.081, late=False)
    assert slot.missed(0.001, late=True)
    assert schedule.budget_s(0.0) == REPLAN_M / 0.1  # never divided by a standstill


def test_without_a_deadline_a_plan_is_waited_for_at_its_start():
    """Lockstep and in process: plan timing is simulated, a plan is active at ss whatever its
    solve takes."""
    schedule = ReplanSchedule(REPLAN_M, 3.0, deadline=False)
    triggers, activations = drive(schedule, 0.0, 200, ready=lambda slot, s: False)
    assert [outcome for _, outcome, _ in activations] == [Outcome.ON_TIME] * 2


def test_with_a_deadline_a_plan_not_ready_keeps_the_previous_one_then_is_missed():
    """Real time: not ready at ss, the previous plan stays (WAIT); still not ready at the next
    start, it is given up (MISSED), and the next trigger skips the start the car has passed."""
    schedule = ReplanSchedule(REPLAN_M, 3.0, deadline=True)
    schedule.detect(0.0)
    first = schedule.schedule(schedule.next_start(0.0).start_s_m, 0.0, 0, SPEED_MPS)
    assert schedule.activation(1.99, ready=False) is None  # before its start
    assert not schedule.due(1.99) and schedule.due(2.0)
    taken = schedule.activation(2.0, ready=True)
    assert taken.outcome is Outcome.ON_TIME and taken.slot == first and taken.taken
    second = schedule.schedule(schedule.next_start(2.0).start_s_m, 2.0, 80 * STEP_NS,
                               SPEED_MPS)
    assert second.start_s_m == 4.0
    for s in (4.0, 5.0, 5.99):
        waiting = schedule.activation(s, ready=False)
        assert waiting.outcome is Outcome.WAIT and not waiting.taken
        assert schedule.pending == second  # the previous plan stays in use
        assert not schedule.trigger_due(s)
    missed = schedule.activation(6.0, ready=False)
    assert missed.outcome is Outcome.MISSED and not missed.taken and schedule.pending is None
    # the solver is still busy with the late plan: no trigger until it is free
    assert not schedule.trigger_due(6.3, solver_busy=True)
    assert schedule.trigger_due(6.3, solver_busy=False)
    start = schedule.next_start(6.3)
    assert start.skipped_s_m == (6.0,) and start.start_s_m == 8.0


def test_with_a_deadline_a_plan_ready_after_its_start_is_late():
    schedule = ReplanSchedule(REPLAN_M, 3.0, deadline=True)
    schedule.detect(0.0)
    schedule.schedule(2.0, 0.0, 0, SPEED_MPS)
    assert schedule.activation(2.0 + LATE_TOLERANCE_M / 2, ready=True).outcome is Outcome.ON_TIME
    schedule.schedule(4.0, 2.0, 0, SPEED_MPS)
    assert schedule.activation(4.0, ready=False).outcome is Outcome.WAIT
    late = schedule.activation(4.5, ready=True)
    assert late.outcome is Outcome.LATE and late.taken


def test_near_standstill_the_schedule_hands_over_to_braking_for_good():
    schedule = ReplanSchedule(REPLAN_M, 3.0)
    schedule.detect(0.0)
    assert not schedule.hand_over(3.01)
    assert schedule.trigger_due(0.0)
    assert schedule.hand_over(2.99)
    assert schedule.handed_over
    assert schedule.hand_over(20.0)  # for good: a faster start does not undo it
    assert not any(schedule.trigger_due(s) for s in np.arange(0.0, 20.0, 0.5))


def test_robust_plans_from_detection_without_moving_the_trigger_grid():
    schedule = ReplanSchedule(REPLAN_M, 3.0)
    schedule.detect(7.0)
    slot = schedule.schedule_at_detection(7.0, 0, SPEED_MPS)
    assert slot.start_s_m == slot.triggered_s_m == 7.0
    assert schedule.activation(7.0, ready=True).outcome is Outcome.ON_TIME
    assert schedule.trigger_due(7.0) and schedule.next_start(7.0).start_s_m == 9.0


# -- the execution modes -----------------------------------------------------------------------
def test_the_execution_settings_name_one_mode():
    assert ExecutionSettings().mode is ExecutionMode.INLINE
    assert not ExecutionSettings().uses_worker and not ExecutionSettings().deadline
    overlapped = ExecutionSettings("overlapped", worker="process")
    assert overlapped.mode is ExecutionMode.OVERLAPPED and overlapped.in_planner_process
    assert not overlapped.deadline
    assert ExecutionSettings(ExecutionMode.DEADLINE).deadline
    assert not ExecutionSettings(worker="process").in_planner_process  # inline: no worker
    with pytest.raises(ValueError, match="execution mode"):
        ExecutionSettings("sometimes")
    with pytest.raises(ValueError, match="planner worker"):
        ExecutionSettings(worker="gpu")


@pytest.fixture(scope="module")
def planner():
    planner = MotionPlanner()
    planner.warm_up()
    return planner


def _problem(planner: MotionPlanner, start_s: float):
    n = planner.params.n_intervals
    nodes = planner.node_positions(start_s)
    emin = np.where((nodes >= 20.0) & (nodes <= 22.0), 1.3, -2.5)
    return start_s, np.array([0.0, 0.0, 24.0**2]), np.zeros(n + 1), emin, np.full(n + 1, 2.5)


def _same_plan(a, b) -> None:
    assert a.status == b.status and a.objective == b.objective and a.mu == b.mu
    for name in ("e", "sigma", "w", "av", "a_perp"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_a_plan_from_a_worker_arrives_with_the_lookups_the_1_ms_steps_read(planner, worker):
    """The worker makes a plan's cached lookups (``Plan.prepare_lookups``), so that the ECU's
    step that takes the plan does not: the same values as made on first use."""
    problem = _problem(planner, 4.0)
    inline = SolveExecution(ExecutionSettings(), planner, planner.params, planner.settings)
    expected = inline.solve(*problem, previous=None).result()
    assert not any(name in vars(expected) for name in _PLAN_CACHES)  # made on first use
    execution = SolveExecution(ExecutionSettings(ExecutionMode.DEADLINE, worker=worker),
                               planner, planner.params, planner.settings)
    try:
        plan = execution.solve(*problem, previous=None).result()
    finally:
        execution.close()
    _same_plan(plan, expected)
    assert len(_PLAN_CACHES) >= 4
    for name in _PLAN_CACHES:
        assert name in vars(plan), name
        assert getattr(plan, name) == getattr(expected, name), name


@pytest.mark.parametrize("mode", [ExecutionMode.OVERLAPPED, ExecutionMode.DEADLINE])
def test_a_solve_on_a_worker_gives_the_plan_solved_inline(planner, mode):
    problem = _problem(planner, 4.0)
    inline = SolveExecution(ExecutionSettings(), planner, planner.params, planner.settings)
    assert not inline.has_worker
    solve = inline.solve(*problem, previous=None)
    assert solve.ready()  # solved at the trigger
    expected = solve.result()
    worker = SolveExecution(ExecutionSettings(mode), planner, planner.params, planner.settings)
    try:
        assert worker.has_worker
        on_worker = worker.solve(*problem, previous=None)
        _same_plan(on_worker.result(), expected)
        # warm-started from the previous plan: the same again
        again_inline = inline.solve(*_problem(planner, 6.0), previous=expected).result()
        again = worker.solve(*_problem(planner, 6.0), previous=expected).result()
        _same_plan(again, again_inline)
        assert not worker.busy()
    finally:
        worker.close()


class _GatedPlanner:
    """Places the nodes as the planner does; every solve after the first ``free`` waits for
    ``gate``."""

    def __init__(self, planner: MotionPlanner, free: int = 0) -> None:
        self.planner = planner
        self.gate = threading.Event()
        self.free = free
        self.calls = 0

    @property
    def blocked(self) -> bool:
        """The next solve, or the one under way, waits for the gate."""
        return self.calls >= self.free and not self.gate.is_set()

    def node_positions(self, start_s_m: float) -> np.ndarray:
        return self.planner.node_positions(start_s_m)

    def solve(self, *args, **kwargs):
        self.calls += 1
        if self.calls > self.free:
            assert self.gate.wait(30.0)
        return self.planner.solve(*args, **kwargs)


def test_a_plan_not_ready_at_its_start_is_missed_with_a_deadline(planner):
    """Deadline: the solve runs on; the schedule keeps the previous plan while the car drives
    to the next start, then gives the plan up; the late plan still comes in (a warm start for
    the next) and the worker is busy until it does."""
    gated = _GatedPlanner(planner)
    execution = SolveExecution(ExecutionSettings(ExecutionMode.DEADLINE), gated,
                               planner.params, planner.settings)
    schedule = ReplanSchedule(REPLAN_M, 3.0, deadline=execution.settings.deadline)
    try:
        schedule.detect(2.0)
        start = schedule.next_start(2.0).start_s_m
        solve = execution.solve(*_problem(planner, start), previous=None)
        schedule.schedule(start, 2.0, 0, SPEED_MPS)
        assert not solve.ready() and execution.busy()
        assert schedule.activation(start, solve.ready()).outcome is Outcome.WAIT
        missed = schedule.activation(start + REPLAN_M, solve.ready())
        assert missed.outcome is Outcome.MISSED
        late = []
        done = threading.Event()
        solve.when_done(lambda plan: (late.append(plan), done.set()))
        assert not schedule.trigger_due(start + REPLAN_M, solver_busy=execution.busy())
        gated.gate.set()
        assert done.wait(30.0)
        assert late and late[0].start_s_m == start
        assert not execution.busy()
        assert schedule.trigger_due(start + REPLAN_M, solver_busy=execution.busy())
    finally:
        gated.gate.set()
        execution.close()


@pytest.mark.parametrize("execution", [
    ExecutionSettings(ExecutionMode.DEADLINE),
    ExecutionSettings(ExecutionMode.OVERLAPPED, overlapped_wait_s=0.2)],
    ids=lambda execution: execution.mode.value)
def test_the_controller_keeps_the_previous_plan_while_a_plan_is_late(planner, execution):
    """The controller on samples of a car at a constant 24 m/s: plan 1 is ready in time and
    active from its start; plan 2's solve does not return until the car is at 6.5 m. With a
    deadline it is given up at plan 3's start; overlapped (lockstep over a bus), where the
    controller waits at a plan's start, it is given up after ``overlapped_wait_s``, so that a
    solve that never returns cannot hold the ECU. Either way plan 1 stays in use while the car
    drives on, plan 2 is recorded as late, no plan is triggered while the worker is busy, and
    once it is free the next plan skips the start the car has passed."""
    from ecu.constraints import ObstacleKnowledge, RoadKnowledge
    from ecu.controller import Controller, ControllerSettings
    from ecu.follower import Measurement
    gated = _GatedPlanner(planner, free=1)
    controller = Controller(ControllerSettings(safety_net=False, execution=execution),
                            planner=gated)
    controller.set_road(RoadKnowledge((0.0,), (0.0,), 2.5, -2.5))
    controller.set_obstacle(ObstacleKnowledge(20.0, 22.0, 1.3, 0.0, 0.0))
    meas = Measurement(dpsi=0.0, vx=24.0, vy=0.0, r=0.0, delta=0.0, vx_dot=0.0, vy_dot=0.0,
                       alpha=(0.0,) * 4, fz=(4000.0,) * 4)
    active_while_late = set()
    try:
        for k in range(400):  # 9.6 m
            s = k * 0.024
            if s >= 6.5:
                gated.gate.set()
            controller.step(k * STEP_NS, s, 0.0, meas, 1e-3)
            controller.after_output()
            if not gated.blocked:  # a solver fast enough for its deadline
                while controller.solves.busy():
                    threading.Event().wait(0.001)
            if 4.0 <= s < 6.5:
                active_while_late.add(controller.active.plan_id)
    finally:
        gated.gate.set()
        controller.close()
    first, late, skipped, third = controller.records[:4]
    assert first.start_s_m == 2.0 and first.used
    assert active_while_late == {first.plan_id}  # the previous plan stays in use
    assert (late.start_s_m, late.status, late.missed, late.used) == (4.0, "late", True, False)
    assert (skipped.start_s_m, skipped.status) == (6.0, "skipped_solver_busy")
    assert third.start_s_m == 8.0 and third.used
    assert controller.active.start_s_m == 8.0


def test_the_overlapped_wait_is_a_time():
    with pytest.raises(ValueError, match="overlapped_wait_s 0: expected a time"):
        ExecutionSettings(ExecutionMode.OVERLAPPED, overlapped_wait_s=0)


# -- the DBC's ranges and value table in the ECU ---------------------------------------------
DB = load_database()


def test_the_ecu_clips_at_the_dbc_ranges():
    signals = EcuSignals(DB)
    command = DB.get_message_by_name("ECU_COMMAND")
    steer = command.get_signal_by_name("steer_rate")
    assert signals.range("ECU_COMMAND", "steer_rate") == (steer.minimum, steer.maximum)
    for message_name in ("ECU_COMMAND", "ECU_REFERENCE", "ECU_PLAN_DIAG", "ECU_STATUS"):
        message = DB.get_message_by_name(message_name)
        for signal in message.signals:
            low, high = signals.range(message_name, signal.name)
            assert (low, high) == (signal.minimum, signal.maximum)
            assert signals.clip(message_name, signal.name, high + 1.0) == high
            assert signals.clip(message_name, signal.name, low - 1.0) == low
            assert signals.clip(message_name, signal.name, (low + high) / 2) == (low + high) / 2
    assert signals.counter("ECU_PLAN_DIAG", "plan_id", 65536 + 7) == 7


def test_the_ecu_node_saturates_its_command_at_the_dbc_range(planner):
    """The node's command limits are the DBC's (a brake only brakes: at most 0 N m)."""
    from ecu.node import EcuNode
    node = EcuNode(SimpleNamespace(db=DB), planner=planner)  # the bus's DBC is all it reads
    command = DB.get_message_by_name("ECU_COMMAND")
    steer = command.get_signal_by_name("steer_rate")
    assert node.steer_rate_range == (steer.minimum, steer.maximum) == (-10.0, 10.0)
    for i, (low, high) in enumerate(node.brake_torque_ranges, start=1):
        torque = command.get_signal_by_name(f"brake_torque_{i}")
        assert (low, high) == (torque.minimum, min(torque.maximum, 0.0)) == (-10000.0, 0.0)


def test_a_plan_status_name_maps_to_the_dbc_value():
    signals = EcuSignals(DB)
    status = DB.get_message_by_name("ECU_PLAN_DIAG").get_signal_by_name("status")
    table = {str(name): value for value, name in status.choices.items()}
    for name in PLAN_STATUS_NAMES:
        assert signals.plan_status_codes[name] == table[name]
    record = SimpleNamespace(status="Maximum_Iterations_Exceeded", success=False)
    assert plan_status_name(record) == "max_iterations"
    assert signals.plan_status_code(record) == table["max_iterations"]
    skipped = SimpleNamespace(status="skipped_solver_busy", success=False)
    assert signals.plan_status_code(skipped) == table["late"]
    solved = SimpleNamespace(status="Solve_Succeeded", success=True)
    assert signals.plan_status_code(solved) == table["solved"]


def test_the_planner_process_has_one_thread_and_the_ecus_environment_is_unchanged(planner,
                                                                                  monkeypatch):
    """The planner process starts with one BLAS thread: numpy's and casadi's OpenBLAS make no
    server threads, which a real-time ECU's planner would otherwise have at its SCHED_FIFO."""
    import os
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    execution = SolveExecution(ExecutionSettings(ExecutionMode.DEADLINE, worker="process"),
                               planner, planner.params, planner.settings)
    try:
        pid = execution.planner_pid
        assert os.listdir(f"/proc/{pid}/task") == [str(pid)]
        plan = execution.solve(*_problem(planner, 4.0), previous=None).result()
        assert plan.success
        assert os.listdir(f"/proc/{pid}/task") == [str(pid)]
    finally:
        execution.close()
    assert os.environ["OPENBLAS_NUM_THREADS"] == "2" and "OMP_NUM_THREADS" not in os.environ


def test_the_planner_process_needs_no_thread_in_the_ecu_and_keeps_its_last_plan(planner):
    """The ECU feeds its planner process over a pipe from its own thread: no thread of the
    ECU pickles beside its real-time loop (``ProcessPoolExecutor`` had two), and a warm start
    from the process's own last plan goes back as that plan's id, with the plan it gives the
    same to the bit as from the plan sent whole."""
    import copy
    import ecu.execution as execution_module
    threads_before = set(threading.enumerate())
    execution = SolveExecution(ExecutionSettings(ExecutionMode.DEADLINE, worker="process"),
                               planner, planner.params, planner.settings)
    sent = []
    submit = execution._executor.submit
    execution._executor.submit = lambda fn, *args: sent.append(args) or submit(fn, *args)
    try:
        first = execution.solve(*_problem(planner, 4.0), previous=None).result()
        assert set(threading.enumerate()) == threads_before
        by_id = execution.solve(*_problem(planner, 6.0), previous=first).result()
        whole = execution.solve(*_problem(planner, 6.0), previous=copy.deepcopy(first)).result()
    finally:
        execution.close()
    assert sent[1][-1] == execution_module._LastPlan(first.plan_id)
    assert type(sent[2][-1]) is type(first)  # a copy is not the process's own: sent whole
    assert first.success and by_id.success and by_id.plan_id != whole.plan_id
    _same_plan(by_id, whole)
    np.testing.assert_array_equal(by_id.primal, whole.primal)


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_a_worker_solves_with_the_planner_parameters_it_is_given(planner, worker):
    """``SolveExecution.use_planner_params`` (a lowered mu_hat, ``ControllerSettings.
    friction_estimate``): the next solves use them, in a thread with the planner given, in the
    planner process with the one it built at its start (``other_params``)."""
    from dataclasses import replace
    wet = replace(planner.params, mu_hat=0.5)
    execution = SolveExecution(ExecutionSettings(ExecutionMode.OVERLAPPED, worker=worker),
                               planner, planner.params, planner.settings,
                               other_params=(wet,) if worker == "process" else ())
    start_s, state, kappa, emin, emax = _problem(planner, 4.0)
    free = np.full_like(emin, -2.5)  # no obstacle: the plan brakes at mu = mu_hat
    try:
        dry_plan = execution.solve(start_s, state, kappa, free, emax, previous=None).result()
        execution.use_planner_params(wet, MotionPlanner(wet) if worker == "thread" else None)
        wet_plan = execution.solve(start_s, state, kappa, free, emax, previous=None).result()
    finally:
        execution.close()
    assert dry_plan.success and wet_plan.success
    assert dry_plan.mu == pytest.approx(1.07, abs=1e-3)
    assert wet_plan.mu == pytest.approx(0.5, abs=1e-3)
    assert wet_plan.av[0] == pytest.approx(-0.5 * 9.81, rel=0.02)


def test_a_planner_process_that_dies_fails_its_solves_with_its_exit_code(planner):
    import os
    import signal
    execution = SolveExecution(ExecutionSettings(ExecutionMode.DEADLINE, worker="process"),
                               planner, planner.params, planner.settings)
    try:
        os.kill(execution.planner_pid, signal.SIGKILL)
        execution._executor.process.join(timeout=30.0)
        solve = execution.solve(*_problem(planner, 4.0), previous=None)
        with pytest.raises(RuntimeError, match=r"planner process ended \(exit code -9\)"):
            solve.result()
        assert solve.ready() and not execution.busy()
        later = execution.solve(*_problem(planner, 6.0), previous=None)
        assert later.ready()
        with pytest.raises(RuntimeError, match="planner process ended"):
            later.result()
    finally:
        started = time.monotonic()
        execution.close()
        assert time.monotonic() - started < 30.0


def test_closing_terminates_a_planner_process_whose_solve_never_returns(planner):
    """fatrop 1.1.8 once looped for good inside a solve (docs/controller.md, the solver back
    ends): ``close`` must not wait for it. A sleep an hour long stands in for that solve."""
    execution = SolveExecution(ExecutionSettings(ExecutionMode.DEADLINE, worker="process"),
                               planner, planner.params, planner.settings)
    process = execution._executor.process
    assert process.is_alive() and process.pid == execution.planner_pid
    execution._last_future = execution._executor.submit(time.sleep, 3600.0)
    assert execution.busy()
    started = time.monotonic()
    execution.close(timeout_s=1.0)
    assert time.monotonic() - started < 60.0
    assert not process.is_alive()


def test_a_planner_thread_whose_solve_never_returns_holds_neither_close_nor_the_exit(tmp_path):
    """A worker thread cannot be stopped: ``close`` leaves it behind after its timeout, and
    the ECU's process still exits (ThreadPoolExecutor's threads were joined at exit, so such
    a solve kept the process alive for good). In a process of its own, which must end."""
    import subprocess
    import sys
    script = tmp_path / "stuck.py"
    script.write_text(
        "import threading, time\n"
        "from types import SimpleNamespace\n"
        "from ecu.execution import ExecutionMode, ExecutionSettings, SolveExecution\n"
        "planner = SimpleNamespace(solve=lambda *args: time.sleep(3600))\n"
        "execution = SolveExecution(ExecutionSettings(ExecutionMode.OVERLAPPED), planner,\n"
        "                           None, None)\n"
        "solve = execution.solve(0.0, None, None, None, None, None)\n"
        "assert not solve.wait(0.2) and execution.busy()\n"
        "later = execution.solve(2.0, None, None, None, None, None)  # queued behind it\n"
        "started = time.monotonic()\n"
        "execution.close(timeout_s=0.5)\n"
        "assert time.monotonic() - started < 30.0\n"
        "assert later._future.cancelled()\n"
        "print('closed', [t.daemon for t in threading.enumerate() if t.name == 'planner'])\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "closed [True]"
    assert "the planner thread still solves after 0.5 s: left behind" in done.stderr


def test_the_planner_thread_runs_calls_in_order_and_reports_their_errors():
    from ecu.execution import _DaemonThreadExecutor
    started = []
    executor = _DaemonThreadExecutor("planner-test", started.append, ("up",))
    try:
        futures = [executor.submit(lambda k=k: (started.append(k), k * k)[1]) for k in range(5)]
        assert [f.result(timeout=10) for f in futures] == [0, 1, 4, 9, 16]
        assert started == ["up", 0, 1, 2, 3, 4]
        with pytest.raises(ZeroDivisionError):
            executor.submit(lambda: 1 / 0).result(timeout=10)
    finally:
        executor.shutdown(wait=True)
    assert not executor._thread.is_alive()
    broken = _DaemonThreadExecutor("planner-test", lambda: 1 / 0, ())
    try:
        with pytest.raises(RuntimeError, match="the planner thread's start failed"):
            broken.submit(lambda: 1).result(timeout=10)
    finally:
        broken.shutdown(wait=True)
