"""The ECU node: the controller on the bus. It knows only what the bus tells it.

Loop: announce itself (ECU_STATUS ready) until the plant starts; learn the road (ENV_ROAD) and
the obstacle (ENV_OBSTACLE); answer every PLANT_STATE with an ECU_COMMAND that echoes the tick;
publish the plan diagnostics (ECU_PLAN_DIAG) per plan and the reference (ECU_REFERENCE) at
100 Hz. The mode comes from the plant's PLANT_STATUS; it picks how the planner's solves run
(``EcuSettings.execution_for``, ``ecu/execution.py``): in lockstep overlapped on a worker and
waited for at each plan's start (deterministic: the plant waits), in real time against the
deadline in a planner process (docs/bus.md, the node loops).

Every value the ECU sends saturates at its signal's range in the DBC, and the plan status is
coded by the DBC's value table (``EcuSignals``): the bus contract is read, not copied.

Safe state: when no valid PLANT_STATE arrives for ``state_timeout_ms`` the ECU stops commanding
(no ECU_COMMAND at all) and reports ``safe_state`` in ECU_STATUS. It does not keep sending the
last command: a stale command from an ECU that lost its inputs must not keep steering; silence
lets the plant's own command timeout engage its documented fallback.
"""

from __future__ import annotations

import gc
import logging
import sys
import math
import os
import time
from dataclasses import dataclass, field, replace

import numpy as np

from bus_tools.can.bus import open_bus
from bus_tools.core.tick import (REFERENCE_PERIOD_TICKS, STATUS_PERIOD_TICKS, TICK_NS, TICK_S,
                                 TICK_US)
from bus_tools.core.trace import ECU_FIELDS, Trace, controller_values
from bus_tools.errors import NodeError
from bus_tools.can.node_bus import NodeBus

from .bus_contract import EcuSignals
from .constraints import ObstacleKnowledge, RoadKnowledge
from .controller import Controller, ControllerSettings
from .execution import ExecutionMode, ExecutionSettings
from .follower import Measurement, prepare as prepare_follower
from .planner import MotionPlanner

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EcuSettings:
    """How the ECU node runs."""

    controller: ControllerSettings = ControllerSettings()
    """Planner, follower and solver settings (their ``execution`` is the bus mode's:
    ``lockstep_execution`` or ``realtime_execution``)."""
    state_timeout_ms: float = 100.0
    """Real time: no valid PLANT_STATE for this long (wall time, counted from the ECU's last
    answer) while running: safe state."""
    lockstep_state_timeout_ms: float = 2000.0
    """Lockstep: the same, more lenient (nothing runs on the wall clock; a slow machine or VM
    only slows the exchange down)."""
    wait_for_plant_s: float = 120.0
    """Give up when no plant starts within this time."""
    plant_gone_s: float = 2.0
    """In safe state, exit when the plant has said nothing for this long."""
    announce_period_ms: float = 100.0
    """ECU_STATUS period while waiting for the plant."""
    reference_period_ticks: int = REFERENCE_PERIOD_TICKS
    """ECU_REFERENCE every this many state frames (100 Hz)."""
    status_period_ticks: int = STATUS_PERIOD_TICKS
    """ECU_STATUS every this many state frames while running."""
    stop_at_s_m: float | None = None
    """Fault injection: the ECU stops dead when a state frame reports s beyond this."""
    realtime_backend: str | None = None
    """Real time: the NLP back end to plan with, if not the one the ECU was started with (the
    CLI's ``--planner-backend auto`` gives fatrop here, plain IPOPT in lockstep)."""
    realtime_priority: int = 10
    """Real time: the 1 kHz loop tries SCHED_FIFO with this priority, else nice -5 (0: do not
    try; the loop stays at normal priority)."""
    lockstep_busy_poll_us: float = 0.0
    """Lockstep: poll the bus for the next state for up to this long before blocking (0: block
    at once); as the plant's setting of that name."""
    lockstep_execution: ExecutionSettings = ExecutionSettings(ExecutionMode.OVERLAPPED)
    """Lockstep: how the solves run. ``overlapped`` (the default): each plan is solved on a
    worker thread while the ticks before its start go on, and waited for at its start (the
    same plans at the same ticks as ``inline``, where the ticks stop while it is solved)."""
    realtime_execution: ExecutionSettings = ExecutionSettings(ExecutionMode.DEADLINE,
                                                              worker="process")
    """Real time: how the solves run. ``deadline``, in a planner ``process`` (its own GIL: the
    1 kHz loop never waits for the planner's Python) or a ``thread``."""

    def execution_for(self, mode: str) -> ExecutionSettings:
        """How the solves run in the bus mode ``mode`` (PLANT_STATUS.mode): real time or, for
        anything else, lockstep."""
        return self.realtime_execution if mode == "realtime" else self.lockstep_execution


@dataclass
class EcuResult:
    """What the ECU node leaves behind."""

    trace: Trace = field(default_factory=lambda: Trace(ECU_FIELDS))
    records: list = field(default_factory=list)
    plans: list = field(default_factory=list)
    first_plan: object = None
    bus: dict = field(default_factory=dict)
    end_reason: str = ""
    safe_state: bool = False
    mode: str = "unknown"

    def columns(self) -> dict[str, np.ndarray]:
        return self.trace.columns()


def _finite(value: float, default: float = 0.0) -> float:
    return value if isinstance(value, (int, float)) and math.isfinite(value) else default


def _clip(value: float, low: float, high: float) -> float:
    return min(max(value, low), high)


class EcuNode:
    """The ECU's loop over an open ``NodeBus``."""

    def __init__(self, node_bus: NodeBus, settings: EcuSettings = EcuSettings(),
                 planner: MotionPlanner | None = None, recorder=None) -> None:
        self.nb = node_bus
        self.settings = settings
        self.planner = planner or MotionPlanner(settings.controller.planner,
                                                settings.controller.solver)
        self.planner.warm_up()
        # the follower's compiled function now, not on a thread during the first ticks
        prepare_follower(settings.controller.follower)
        self.planner_backend = self.planner.settings.backend
        """The NLP back end that plans (real time may switch it: ``realtime_backend``)."""
        self.controller: Controller | None = None
        self.result = EcuResult()
        self.recorder = recorder
        self.signals = EcuSignals(node_bus.db)
        """The ranges the ECU saturates its values at and the plan status codes, from the DBC."""
        self.steer_rate_range = self.signals.range("ECU_COMMAND", "steer_rate")
        """ECU_COMMAND.steer_rate is sent saturated at this (the DBC's range)."""
        self.brake_torque_ranges = [
            (low, min(high, 0.0)) for low, high in
            (self.signals.range("ECU_COMMAND", f"brake_torque_{i}") for i in (1, 2, 3, 4))]
        """ECU_COMMAND.brake_torque_1..4 are sent saturated at these: the DBC's ranges, up to
        0 N m (a brake only brakes, whatever margin the DBC leaves above 0)."""
        self._road_segments: dict[int, tuple[float, float, float, float]] = {}
        self._road_count: int | None = None
        self._obstacle: ObstacleKnowledge | None = None
        self._road: RoadKnowledge | None = None
        self._last_tick: int | None = None
        self._states_seen = 0
        self._records_sent = 0
        self.scheduling = "normal"
        # real time: what the ECU measures of its own timing (bus_tools.host.timing)
        self._response_us: list[float] = []
        self._planner_watch = None
        self._plan_waits: list[tuple[float, float]] = []  # (cpu ms, waited ms) per plan
        self._planner_starved = 0
        self._loop_schedstat: tuple | None = None

    # -- knowledge from the bus ----------------------------------------------------------------
    def _on_road(self, sig: dict) -> None:
        self._road_count = int(sig["segment_count"])
        self._road_segments[int(sig["segment_index"])] = (
            sig["from_s"], sig["kappa"], sig["emax_m"], sig["emin_m"])
        if self._road is None and len(self._road_segments) >= self._road_count:
            segments = [self._road_segments[i] for i in range(self._road_count)]
            self._road = RoadKnowledge(tuple(s[0] for s in segments),
                                       tuple(s[1] for s in segments),
                                       segments[0][2], segments[0][3])
            log.info("road known: %d segments", self._road_count)
            if self.controller is not None:
                self.controller.set_road(self._road)

    def _on_obstacle(self, sig: dict) -> None:
        if int(sig["present"]):
            self._obstacle = ObstacleKnowledge(sig["from_s"], sig["to_s"], sig["edge"],
                                               sig["speed_mps"], sig["measured_tick"] * TICK_S)
        else:
            self._obstacle = None
        if self.controller is not None:
            self.controller.set_obstacle(self._obstacle)

    def _ensure_controller(self, mode: str) -> None:
        if self.controller is not None:
            return
        realtime = mode == "realtime"
        execution = self.settings.execution_for(mode)
        solver = self.planner.settings
        backend = self.settings.realtime_backend
        if realtime and backend and backend != solver.backend:
            log.info("real time: planning with %s instead of %s", backend, solver.backend)
            solver = replace(solver, backend=backend)
            if not execution.in_planner_process:  # a planner process builds its own
                self.planner = MotionPlanner(self.planner.params, solver)
                self.planner.warm_up()
        self.planner_backend = solver.backend
        if realtime:
            self.nb.defer_log()  # a --log is written after the run, not inside a tick
            from bus_tools.host.realtime import raise_priority
            if self.settings.realtime_priority > 0:
                self.scheduling = raise_priority(self.settings.realtime_priority)
            log.info("ECU loop scheduling: %s", self.scheduling)
            # no cyclic garbage collection pauses in the 1 kHz loop (re-enabled at the end)
            gc.collect()
            gc.disable()
            # when the planner thread holds the GIL in its Python parts, the loop waits at most
            # this long for it (the default 5 ms would make a command late)
            sys.setswitchinterval(0.0002)
        else:
            self.nb.busy_poll_ns = int(self.settings.lockstep_busy_poll_us * 1e3)
        settings = replace(self.settings.controller, execution=execution,
                           planner=self.planner.params, solver=solver)
        self.controller = Controller(settings, planner=self.planner)
        self.result.mode = mode
        if realtime:
            from bus_tools.host.timing import PlannerWatch, thread_schedstat
            self._loop_schedstat = thread_schedstat()
            planner_pid = self.controller.solves.planner_pid
            if planner_pid is not None:
                self._planner_watch = PlannerWatch(planner_pid)
            else:
                log.info("no planner process: the planner's CPU waits are not measured")
        if self._road is not None:
            self.controller.set_road(self._road)
        self.controller.set_obstacle(self._obstacle)
        log.info("controller ready, mode %s (planner %s)", mode, execution.describe())

    # -- the state frame -----------------------------------------------------------------------
    def _on_state(self, sig: dict) -> None:
        tick = int(sig["tick"])
        if self.controller is None:
            self._ensure_controller("lockstep")
        controller = self.controller
        dt_s = TICK_S if self._last_tick is None else max(tick - self._last_tick, 1) * TICK_S
        self._last_tick = tick
        meas = Measurement(dpsi=sig["dpsi"], vx=sig["vx"], vy=sig["vy"], r=sig["r"],
                           delta=sig["delta"], vx_dot=sig["vx_dot"], vy_dot=sig["vy_dot"],
                           alpha=(sig["alpha_1"], sig["alpha_2"], sig["alpha_3"], sig["alpha_4"]),
                           fz=(sig["Fz_1"], sig["Fz_2"], sig["Fz_3"], sig["Fz_4"]),
                           omega=(sig["omega_1"], sig["omega_2"], sig["omega_3"],
                                  sig["omega_4"]))
        if self._road is None:
            # no road yet: brake straight (the controller needs the road to plan)
            controller.set_road(RoadKnowledge((0.0,), (0.0,), 2.5, -2.5))
        out = controller.step(tick * TICK_NS, sig["s"], sig["e"], meas, dt_s)
        steer = _clip(out.steer_rate_radps, *self.steer_rate_range)
        torques = [_clip(t, low, high)
                   for t, (low, high) in zip(out.brake_torque_nm, self.brake_torque_ranges)]
        self.nb.send("ECU_COMMAND", {"tick_answered": tick, "steer_rate": steer,
                                     "brake_torque_1": torques[0], "brake_torque_2": torques[1],
                                     "brake_torque_3": torques[2], "brake_torque_4": torques[3]})
        # the plans activated by this state are reported before a new one starts: its
        # hand-over to the planner (prediction, bounds, the pipe) comes last in the step
        # (docs/bus.md, timing validity)
        self._send_new_plan_diagnostics()
        controller.after_output()  # a plan triggered by this state starts now, after the answer
        self._states_seen += 1
        av, a_perp, sigma = controller.last_reference
        plan_id = controller.active.plan_id if controller.active is not None else -1
        self.result.trace.append((tick, tick * TICK_S, sig["s"], steer, *torques,
                                  *controller_values(controller.last_reference, out, plan_id)))
        if self._states_seen % self.settings.reference_period_ticks == 0:
            clip = self.signals.clip
            self.nb.send("ECU_REFERENCE", {
                "theta_s": clip("ECU_REFERENCE", "theta_s", out.theta_s),
                "av": clip("ECU_REFERENCE", "av", av),
                "a_perp": clip("ECU_REFERENCE", "a_perp", a_perp),
                "sigma": clip("ECU_REFERENCE", "sigma", sigma),
                "lambda": clip("ECU_REFERENCE", "lambda", out.lambda_),
                "Mz_des": clip("ECU_REFERENCE", "Mz_des", out.mz_des)})
        if self._states_seen % self.settings.status_period_ticks == 0:
            self._send_status("running")
        if self.recorder is not None:
            self.recorder.on_ecu_step(self)

    def _send_new_plan_diagnostics(self) -> None:
        records = self.controller.records
        if self._planner_watch is not None and self._records_sent < len(records):
            # the planner solved exactly this plan since the previous record (bus_tools.host.timing)
            interval = self._planner_watch.interval()
            if interval is not None:
                from bus_tools.host.timing import plan_starved
                record = next((r for r in reversed(records[self._records_sent:])
                               if math.isfinite(r.budget_ms)), records[-1])
                self._plan_waits.append(interval)
                if plan_starved(record.missed, record.solve_ms, record.budget_ms, interval[1]):
                    self._planner_starved += 1
                    log.warning("plan %d missed its budget (%.1f ms) waiting %.1f ms for a CPU",
                                record.plan_id, record.budget_ms, interval[1])
        while self._records_sent < len(records):
            record = records[self._records_sent]
            self._records_sent += 1
            self.nb.send("ECU_PLAN_DIAG", self._plan_diagnostics(record))

    def _plan_diagnostics(self, record) -> dict:
        """The ECU_PLAN_DIAG signals of one plan record, each within its DBC range."""
        clip, counter = self.signals.clip, self.signals.counter
        diag = "ECU_PLAN_DIAG"
        solve_ms = _finite(record.solve_ms)
        budget_ms = _finite(record.budget_ms)
        return {
            "plan_id": counter(diag, "plan_id", max(record.plan_id, 0)),
            "objective": clip(diag, "objective", _finite(record.objective)),
            "start_s": clip(diag, "start_s", record.start_s_m),
            "solve_ms": clip(diag, "solve_ms", solve_ms),
            "iterations": counter(diag, "iterations", max(record.iterations, 0)),
            "status": self.signals.plan_status_code(record), "missed": int(record.missed),
            "mu": clip(diag, "mu", _finite(record.mu)),
            "budget_ms": clip(diag, "budget_ms", budget_ms),
            "slack_ms": clip(diag, "slack_ms", budget_ms - solve_ms)}

    def timing(self) -> dict | None:
        """What the ECU measured of its own real-time behaviour (None in lockstep)."""
        if self.result.mode != "realtime":
            return None
        from bus_tools.host.timing import thread_schedstat
        response = self._response_us
        waits = self._plan_waits
        out = {"steps": len(response),
               "loop_overruns": sum(1 for r in response if r > TICK_US),
               "response_us_p99": float(np.percentile(response, 99)) if response else 0.0,
               "response_us_max": float(max(response)) if response else 0.0,
               "scheduling": self.scheduling,
               "plans_measured": len(waits) if self._planner_watch is not None else None,
               "planner_starved_plans": self._planner_starved,
               "planner_wait_ms_max": max((w for _, w in waits), default=0.0),
               "planner_wait_ms_total": sum(w for _, w in waits),
               "planner_cpu_ms_total": sum(c for c, _ in waits)}
        if self._loop_schedstat is not None:
            now = thread_schedstat()
            if now is not None:
                out["run_queue_wait_ms"] = (now[1] - self._loop_schedstat[1]) * 1e-6
        return out

    def _send_status(self, state: str, error: str = "none") -> None:
        self.nb.send("ECU_STATUS", {"state": state, "plans_done": self.signals.counter(
            "ECU_STATUS", "plans_done", len(self.controller.records)) if self.controller else 0,
            "last_error_code": error})

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> EcuResult:
        st = self.settings
        start = time.monotonic_ns()
        next_announce = start
        running = False
        last_state_ns = None
        last_any_ns = start
        state_timeout_ms = st.lockstep_state_timeout_ms
        try:
            while True:
                now = time.monotonic_ns()
                if not running:
                    if now >= next_announce:
                        # ready only once the controller exists: the plant starts its clock on
                        # "ready", and building the controller then would make the first
                        # commands late
                        # (``booting`` until a PLANT_STATUS has told the mode)
                        self._send_status("booting" if self.controller is None else "ready")
                        next_announce = now + int(st.announce_period_ms * 1e6)
                    if now - start > st.wait_for_plant_s * 1e9:
                        raise NodeError(f"no plant started within {st.wait_for_plant_s:g} s on "
                                        "the bus: expected PLANT_STATE frames from a "
                                        "`moose-hil plant` node")
                    timeout = max((next_announce - now) * 1e-9, 0.0)
                else:
                    timeout = state_timeout_ms * 1e-3
                decoded = self.nb.recv(min(timeout, 0.05) if not running else timeout)
                now = time.monotonic_ns()
                if decoded is None:
                    if running and last_state_ns is not None and not self.result.safe_state and \
                            now - last_state_ns > state_timeout_ms * 1e6:
                        log.warning("no valid PLANT_STATE for %.0f ms: safe state (commands "
                                    "stopped)", (now - last_state_ns) * 1e-6)
                        self.result.safe_state = True
                        self._send_status("safe_state", "state_timeout")
                    if self.result.safe_state and now - last_any_ns > st.plant_gone_s * 1e9:
                        self.result.end_reason = "plant silent"
                        return self.result
                    continue
                last_any_ns = now
                name, sig = decoded.name, decoded.signals
                if name == "PLANT_STATE":
                    if self.result.safe_state:
                        continue  # stays safe: a lost plant does not get control back mid-run
                    running = True
                    if st.stop_at_s_m is not None and sig["s"] >= st.stop_at_s_m:
                        log.error("fault injection: the ECU stops dead at s = %.2f m",
                                  st.stop_at_s_m)
                        os._exit(70)
                    self._on_state(sig)
                    # counted from our answer: our own solve time is not the plant's silence
                    last_state_ns = time.monotonic_ns()
                    if self.result.mode == "realtime":  # the state's arrival -> handled
                        response = (time.time() - self.nb.last_rx_timestamp) * 1e6
                        if 0.0 <= response < 1e6:  # a clock the interface shares with ours
                            self._response_us.append(response)
                elif name == "ENV_ROAD":
                    self._on_road(sig)
                elif name == "ENV_OBSTACLE":
                    self._on_obstacle(sig)
                elif name == "PLANT_STATUS":
                    run_state = str(sig["run_state"])
                    self._ensure_controller(str(sig["mode"]))
                    state_timeout_ms = (st.state_timeout_ms if self.result.mode == "realtime"
                                        else st.lockstep_state_timeout_ms)
                    if run_state in ("finished", "aborted"):
                        self.result.end_reason = f"plant {run_state}"
                        return self.result
        finally:
            gc.enable()
            if self._planner_watch is not None:
                self._planner_watch.close()
            if self.controller is not None:
                self.controller.close()
                self.result.records = list(self.controller.records)
                self.result.plans = list(self.controller.plans)
                self.result.first_plan = self.controller.first_plan
            self.result.bus = self.nb.stats()
            try:
                if self.controller is not None:
                    self._send_status("stopped")
            except Exception:  # noqa: BLE001 - the bus may be gone already
                log.debug("could not send the final ECU_STATUS", exc_info=True)


def run_ecu(bus_config: dict, settings: EcuSettings = EcuSettings(), recorder=None) -> EcuResult:
    """Open the bus, run the ECU until the plant finishes, close the bus."""
    planner = MotionPlanner(settings.controller.planner, settings.controller.solver)
    node_bus = NodeBus(open_bus(bus_config), "ECU")
    try:
        return EcuNode(node_bus, settings, planner=planner, recorder=recorder).run()
    finally:
        node_bus.close()
