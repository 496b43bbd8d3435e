"""The plant node: the vehicle and its world on the bus.

Each tick k (1 ms): the perception frames when due (ENV_OBSTACLE and one ENV_ROAD segment every
20 ms), then PLANT_STATE(k); then the command that answers k is applied (zero-order hold) and
the world integrates k -> k + 1. In real time the perception frames of tick k follow its
command (or the end of its window) instead, so that they never delay an answer.

- lockstep: the plant waits for the ECU_COMMAND answering tick k before integrating it;
  deterministic, as fast as the two processes allow.
- realtime: the plant ticks on absolute 1 ms deadlines of the monotonic clock and never waits;
  a command answering k that has not arrived by the deadline of k + 1 is late (counted), and
  the last valid command is held.

Fallback (documented contract): when no valid command arrives for ``fallback_after_ms`` of
simulated time (real time), or the ECU stops answering in lockstep, the plant engages its own
emergency braking: steering rate 0 (the wheel is held where it is) and each wheel braked with
``FALLBACK_BRAKE_SHARE`` of mux_i Fz_i Re (its current load), straight-line braking below the
locking limit. It finishes the run and writes its summary either way.

Before the scenario clock starts, the plant announces itself (PLANT_STATUS waiting_for_ecu)
with the road and the obstacle, and waits for the ECU's ECU_STATUS ready.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from bus_tools.can.bus import describe, open_bus
from bus_tools.core.summary import PlansSummary, RunSummary
from bus_tools.core.tick import PERCEPTION_PERIOD_TICKS, STATUS_PERIOD_TICKS
from bus_tools.core.trace import PLANT_FIELDS, RX_MESSAGES, Trace, vehicle_values
from bus_tools.errors import NodeError
from bus_tools.can.node_bus import NodeBus

from .scenario import Scenario
from .world import World

log = logging.getLogger(__name__)

FALLBACK_BRAKE_SHARE = 0.8
INTEGRATION_MARGIN_NS = 150_000
"""Real time: a tick takes commands up to its next deadline minus this (time to integrate)."""
_MUX = (1.1959, 1.1959, 1.2027, 1.2027)


@dataclass(frozen=True)
class PlantSettings:
    """How the plant node runs."""

    mode: str = "lockstep"
    """``lockstep`` or ``realtime``."""
    until_s_m: float | None = None
    """End the run early when the car reaches this distance."""
    wait_for_ecu_s: float = 120.0
    """Give up when no ECU announces itself within this time."""
    lockstep_wait_ms: float = 3000.0
    """Lockstep: wall time to wait for the answer to one tick before counting a timeout."""
    fallback_after_ms: float = 50.0
    """Real time: no valid command for this much simulated time engages the fallback."""
    first_answer_wait_ms: float = 2000.0
    """Real time: how long the plant waits for the ECU's answer to its first state. The clock
    then starts from that answer (or from the end of the wait), the next state due a tick
    after it, as if the ECU had been running before: its first step runs each of its paths
    for the first time, and its answer came too late for the first tick in nearly every run,
    so the car braked a millisecond later than in lockstep (docs/bus.md, the two timing
    modes). 0: the clock runs from the first state."""
    announce_period_ms: float = 100.0
    """Period of PLANT_STATUS and the environment frames before the run starts."""
    max_ticks: int = 60_000
    """Safety limit on the run's length (60 s simulated)."""
    realtime_priority: int = 10
    """Real time: try SCHED_FIFO with this priority, else nice -5 (0: do not try)."""
    lockstep_busy_poll_us: float = 0.0
    """Lockstep: poll the bus for the ECU's answer for up to this long before blocking (0:
    block at once). Faster on a VM, where a blocking wait's sleep and wake-up cost more than the
    exchange; it takes a core while it polls: leave it at 0 when more nodes than cores run
    (NodeBus.busy_poll_ns)."""
    lockstep_resend_ms: float = 0.0
    """Lockstep: resend the state frame of a tick not answered within this wall time (0: never;
    the launcher sets 50 ms when faults can lose frames)."""
    stop_at_s_m: float | None = None
    """Fault injection: the plant stops dead here (no summary, no goodbye), as if it crashed."""


@dataclass
class PlantResult:
    run_summary: RunSummary
    trace: Trace = field(default_factory=lambda: Trace(PLANT_FIELDS))
    plan_diagnostics: list = field(default_factory=list)
    ecu_reference_rows: list = field(default_factory=list)

    @property
    def summary(self) -> dict:
        """The run summary's JSON object (``bus_tools.core.summary``)."""
        return self.run_summary.to_dict()

    def columns(self) -> dict[str, np.ndarray]:
        return self.trace.columns()


def state_signals(s) -> dict:
    """The PLANT_STATE signals of a ``VehicleSample`` (what the plant sends each tick)."""
    return {
        "tick": s.tick, "s": s.s, "e": s.e, "dpsi": s.dpsi, "vx": s.vx, "vy": s.vy,
        "r": s.r, "delta": s.delta, "vx_dot": s.vx_dot, "vy_dot": s.vy_dot,
        "omega_1": s.omega[0], "omega_2": s.omega[1], "omega_3": s.omega[2],
        "omega_4": s.omega[3], "alpha_1": s.alpha[0], "alpha_2": s.alpha[1],
        "alpha_3": s.alpha[2], "alpha_4": s.alpha[3], "Fz_1": s.fz[0], "Fz_2": s.fz[1],
        "Fz_3": s.fz[2], "Fz_4": s.fz[3]}


def fallback_torques(world: World) -> list[float]:
    """The fallback's brake torques now: each wheel FALLBACK_BRAKE_SHARE of mux_i Fz_i Re."""
    fz = world.sample().fz
    return [-FALLBACK_BRAKE_SHARE * _MUX[i] * fz[i] * world.model.params.wheel_radius_m
            for i in range(4)]


def apply_command(world: World, command: dict | None, fallback: bool) -> None:
    """What the plant applies for the coming tick: the fallback, else the latest valid command
    (zero-order hold), else nothing."""
    if fallback:
        world.apply(0.0, fallback_torques(world))
    elif command is None:
        world.apply(0.0, (0.0, 0.0, 0.0, 0.0))
    else:
        world.apply(command["steer_rate"], (command["brake_torque_1"], command["brake_torque_2"],
                                            command["brake_torque_3"], command["brake_torque_4"]))


def _percentile(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else 0.0


class PlantNode:
    def __init__(self, node_bus: NodeBus, scenario: Scenario, settings: PlantSettings,
                 bus_config: dict | None = None, recorder=None) -> None:
        if settings.mode not in ("lockstep", "realtime"):
            raise NodeError(f"unknown mode {settings.mode!r}: expected lockstep or realtime")
        self.nb = node_bus
        self.scenario = scenario
        self.settings = settings
        self.bus_config = bus_config or {}
        self.recorder = recorder
        self.world = World(scenario)
        self.world.model.prepare()
        self.trace = Trace(PLANT_FIELDS)
        self.plan_diagnostics: list[dict] = []
        self.reference_rows: list[tuple] = []
        self.latencies_us: list[float] = []
        self.jitter_us: list[float] = []
        self.command_timeouts = 0
        self.scheduling = "normal"
        self.duplicate_answers = 0
        self.state_resends = 0
        self.late_commands = 0
        self.late_streak = 0
        self.late_streak_max = 0
        self.tick_overruns = 0
        self.tick_overrun_ns_max = 0
        self._loop_schedstat: tuple | None = None
        self.fallback: dict | None = None
        self.ecu_state = "unknown"
        self._sent_ns: dict[int, int] = {}
        self._last_command: dict | None = None
        self._last_command_tick = -1
        self._road_index = 0
        self._command_for_tick: int | None = None
        self._latency_of_last = math.nan
        self._last_jitter_us = math.nan

    # -- frames out ----------------------------------------------------------------------------
    def _send_status(self, run_state: str) -> None:
        self.nb.send("PLANT_STATUS", {"run_state": run_state, "fallback": int(bool(self.fallback)),
                                      "mode": self.settings.mode, "tick": self.world.tick})

    def _send_road_segment(self) -> None:
        segments = self.scenario.curvature
        i = self._road_index % len(segments)
        self._road_index += 1
        self.nb.send("ENV_ROAD", {
            "segment_index": i, "segment_count": len(segments),
            "from_s": max(segments[i].from_s_m, 0.0), "kappa": segments[i].kappa_per_m,
            "emax_m": self.scenario.road_half_width_m, "emin_m": -self.scenario.road_half_width_m,
            "end_s": self.scenario.end_s_m})

    def _send_obstacle(self) -> None:
        obs = self.world.observe_obstacle()
        if obs is None:
            self.nb.send("ENV_OBSTACLE", {"measured_tick": self.world.tick, "from_s": 0.0,
                                          "to_s": 0.0, "edge": 0.0, "speed_mps": 0.0,
                                          "present": 0})
            return
        self.nb.send("ENV_OBSTACLE", {"measured_tick": obs.measured_tick, "from_s": obs.from_s_m,
                                      "to_s": obs.to_s_m, "edge": max(obs.edge_m, -10.0),
                                      "speed_mps": obs.speed_mps, "present": 1})

    def _send_environment(self) -> None:
        self._send_obstacle()
        self._send_road_segment()

    def _send_state(self) -> None:
        s = self.world.sample()
        self.nb.send("PLANT_STATE", state_signals(s))
        self._sent_ns[s.tick] = time.monotonic_ns()
        self._sent_ns.pop(s.tick - 5000, None)

    # -- frames in -----------------------------------------------------------------------------
    def _handle(self, decoded) -> None:
        name, sig = decoded.name, decoded.signals
        if name == "ECU_COMMAND":
            tick = int(sig["tick_answered"])
            if tick == self._last_command_tick and self.settings.lockstep_resend_ms:
                self.duplicate_answers += 1  # the answer to a resent state: already applied
                return
            if tick > self.world.tick or tick <= self._last_command_tick:
                # answers a tick not sent yet, or older than what is held: replay or confusion
                self.nb.parser.count_rejection("stale_tick")
                return
            self._last_command = sig
            self._last_command_tick = tick
            sent = self._sent_ns.get(tick)
            if sent is not None:
                self._latency_of_last = (decoded.timestamp_ns - sent) * 1e-3
                self.latencies_us.append(self._latency_of_last)
        elif name == "ECU_PLAN_DIAG":
            self.plan_diagnostics.append(dict(sig))
        elif name == "ECU_REFERENCE":
            self.reference_rows.append((self.world.tick, sig["theta_s"], sig["av"],
                                        sig["a_perp"], sig["sigma"], sig["lambda"],
                                        sig["Mz_des"]))
        elif name == "ECU_STATUS":
            self.ecu_state = str(sig["state"])

    # -- actuation -----------------------------------------------------------------------------
    def _engage_fallback(self, reason: str) -> None:
        if self.fallback is None:
            self.fallback = {"engaged": True, "tick": self.world.tick,
                             "time_s": self.world.time_s,
                             "s_m": float(self.world.sample().s), "reason": reason}
            log.warning("fallback engaged at tick %d (s = %.2f m): %s", self.world.tick,
                        self.fallback["s_m"], reason)

    def _apply_command(self) -> None:
        apply_command(self.world, self._last_command, self.fallback is not None)

    def _record_tick(self) -> None:
        s = self.world.sample()
        u = self.world.u
        obs = self.world.observe_obstacle()
        accepted = self.nb.parser.accepted
        self.trace.append((
            s.tick, self.world.time_s, *vehicle_values(s), u[0], u[1], u[2], u[3], u[4],
            obs.edge_m if obs else math.nan,
            self._latency_of_last if self._last_command_tick == s.tick else math.nan,
            s.tick - self._last_command_tick, self._last_jitter_us,
            self.nb.frames_received, self.nb.parser.rejected,
            *(accepted.get(name, 0) for name in RX_MESSAGES)))
        if self.recorder is not None:
            self.recorder.on_plant_tick(self)

    # -- phases --------------------------------------------------------------------------------
    def _wait_for_ecu(self) -> None:
        st = self.settings
        start = time.monotonic_ns()
        next_announce = start
        while True:
            now = time.monotonic_ns()
            if now >= next_announce:
                self._send_status("waiting_for_ecu")
                for _ in range(len(self.scenario.curvature)):
                    self._send_road_segment()
                self._send_obstacle()
                next_announce = now + int(st.announce_period_ms * 1e6)
            if now - start > st.wait_for_ecu_s * 1e9:
                raise NodeError(f"no ECU announced itself within {st.wait_for_ecu_s:g} s on "
                                f"{describe(self.bus_config)}: expected ECU_STATUS frames from "
                                "a `moose-hil ecu` node")
            for decoded in self.nb.recv_until(min(next_announce, now + 20_000_000)):
                self._handle(decoded)
                if decoded.name == "ECU_STATUS" and self.ecu_state in ("ready", "running"):
                    # the ECU must have the road before the clock starts: send it once more
                    self._send_status("running")
                    for _ in range(len(self.scenario.curvature)):
                        self._send_road_segment()
                    return

    def _check_stop(self) -> None:
        stop = self.settings.stop_at_s_m
        if stop is not None and self.world.sample().s >= stop:
            log.error("fault injection: the plant stops dead at s = %.2f m", stop)
            os._exit(70)

    def _lockstep_tick(self) -> None:
        world = self.world
        self._check_stop()
        if world.tick % PERCEPTION_PERIOD_TICKS == 0:
            self._send_environment()
        if world.tick % STATUS_PERIOD_TICKS == 0:
            self._send_status("running")
        self._send_state()
        if self.fallback is None:
            start = time.monotonic_ns()
            deadline = start + int(self.settings.lockstep_wait_ms * 1e6)
            resend_ns = int(self.settings.lockstep_resend_ms * 1e6)
            answered = False
            while not answered and time.monotonic_ns() < deadline:
                slice_end = min(deadline, time.monotonic_ns() + resend_ns) if resend_ns else \
                    deadline
                for decoded in self.nb.recv_until(slice_end):
                    self._handle(decoded)
                    if self._last_command_tick == world.tick:
                        answered = True
                        break
                if not answered and resend_ns and time.monotonic_ns() < deadline:
                    self.state_resends += 1  # the state or its answer was lost: ask again
                    self._send_state()
            if not answered:
                self.command_timeouts += 1
                self._engage_fallback(f"no ECU_COMMAND answered tick {world.tick} within "
                                      f"{self.settings.lockstep_wait_ms:g} ms (lockstep)")
        self._apply_command()
        self._record_tick()
        world.advance()

    def _realtime_loop(self) -> None:
        world = self.world
        tick_ns = world.tick_ns
        start = time.monotonic_ns()
        fallback_ticks = int(self.settings.fallback_after_ms * 1e6 / tick_ns)
        first_answer_wait_ns = int(self.settings.first_answer_wait_ms * 1e6)
        while not world.finished(self.settings.until_s_m) and world.tick < self.settings.max_ticks:
            k = world.tick
            self._check_stop()
            deadline = start + k * tick_ns
            now = time.monotonic_ns()
            if now < deadline:  # absolute deadlines: no drift however long a tick took
                for decoded in self.nb.recv_until(deadline):
                    self._handle(decoded)
            self._last_jitter_us = (time.monotonic_ns() - deadline) * 1e-3
            self.jitter_us.append(self._last_jitter_us)
            if k % STATUS_PERIOD_TICKS == 0:
                self._send_status("running")
            self._send_state()
            # take what arrived meanwhile, up to the next deadline minus the integration time
            window_end = deadline + tick_ns - INTEGRATION_MARGIN_NS
            first_wait = k == 0 and first_answer_wait_ns > 0
            if first_wait:
                window_end = max(window_end, time.monotonic_ns() + first_answer_wait_ns)
            for decoded in self.nb.recv_until(window_end):
                self._handle(decoded)
                if self._last_command_tick == k:
                    break
            if first_wait:
                # the clock starts from the first answer: the next state is due a tick after
                # it (PlantSettings.first_answer_wait_ms)
                start = deadline = time.monotonic_ns()
            if k % PERCEPTION_PERIOD_TICKS == 0:
                # after this tick's command (or its window), not before the state: sent first,
                # the obstacle and road frames took their time from the ECU's window to answer,
                # and 16 of 71 late commands fell on these ticks. The ECU knows the observation
                # from its next step, 1 ms later than in lockstep (docs/bus.md, timing validity)
                self._send_environment()
            if k > 0 and self._last_command_tick < k:
                self.late_commands += 1
                self.late_streak += 1
                self.late_streak_max = max(self.late_streak_max, self.late_streak)
            else:
                self.late_streak = 0
            if self.fallback is None and k - self._last_command_tick > fallback_ticks and k > \
                    fallback_ticks:
                self.command_timeouts += 1
                self._engage_fallback(f"no valid ECU_COMMAND for {k - self._last_command_tick} "
                                      f"ticks (> {self.settings.fallback_after_ms:g} ms)")
            self._apply_command()
            self._record_tick()
            world.advance()
            # an overrun: this tick's work ended after the next tick's deadline
            over = time.monotonic_ns() - deadline - tick_ns
            if over > 0:
                self.tick_overruns += 1
                self.tick_overrun_ns_max = max(self.tick_overrun_ns_max, over)

    def timing(self) -> dict:
        """What the plant measured of its own real-time behaviour (bus_tools.host.timing)."""
        jitter = self.jitter_us
        out = {"ticks": self.world.tick, "tick_overruns": self.tick_overruns,
               "tick_overrun_us_max": self.tick_overrun_ns_max * 1e-3,
               "tick_late_us_p99": _percentile(jitter, 99),
               "tick_late_us_max": float(max(jitter)) if jitter else 0.0,
               "late_commands": self.late_commands, "late_streak_max": self.late_streak_max,
               "plan_budget_ms_min": self._plan_budget_ms_min(),
               "scheduling": self.scheduling}
        if self._loop_schedstat is not None:
            from bus_tools.host.timing import thread_schedstat
            now = thread_schedstat()
            if now is not None:
                out["run_queue_wait_ms"] = (now[1] - self._loop_schedstat[1]) * 1e-6
        return out

    def _plan_budget_ms_min(self) -> float:
        """The shortest plan budget the ECU reported (ECU_PLAN_DIAG), else the time to drive
        the 2 m replanning distance at the initial speed."""
        budgets = [float(p["budget_ms"]) for p in self.plan_diagnostics
                   if float(p.get("budget_ms", 0.0)) > 0.0]
        if budgets:
            return min(budgets)
        return 2000.0 / max(self.scenario.initial_speed_mps, 0.1)

    def _try_realtime_priority(self) -> None:
        if self.settings.realtime_priority <= 0:
            return
        from bus_tools.host.realtime import raise_priority
        self.scheduling = raise_priority(self.settings.realtime_priority)
        log.info("plant loop scheduling: %s", self.scheduling)

    def run(self) -> PlantResult:
        wall_start = time.perf_counter()
        status = "aborted"
        error: str | None = None
        try:
            self._wait_for_ecu()
            log.info("run started (%s): the scenario clock runs", self.settings.mode)
            run_start = time.perf_counter()
            if self.settings.mode == "realtime":
                self.nb.defer_log()  # a --log is written after the run, not inside a tick
                self._try_realtime_priority()
                # no cyclic garbage collection inside the 1 ms loop: a full collection pauses
                # for milliseconds; the run's few thousand objects are collected afterwards
                gc.collect()
                gc.disable()
                from bus_tools.host.timing import thread_schedstat
                self._loop_schedstat = thread_schedstat()
                try:
                    self._realtime_loop()
                finally:
                    gc.enable()
            else:
                self.nb.busy_poll_ns = int(self.settings.lockstep_busy_poll_us * 1e3)
                while not self.world.finished(self.settings.until_s_m) and \
                        self.world.tick < self.settings.max_ticks:
                    self._lockstep_tick()
            status = "finished"
            run_wall = time.perf_counter() - run_start
        except KeyboardInterrupt:
            error = "interrupted"
            run_wall = time.perf_counter() - wall_start
            raise
        except Exception as exc:
            error = str(exc)
            run_wall = time.perf_counter() - wall_start
            raise
        finally:
            try:
                for _ in range(3):
                    self._send_status(status)
            except Exception:  # noqa: BLE001 - the bus may be the thing that failed
                log.debug("could not send the final PLANT_STATUS", exc_info=True)
            self.result = PlantResult(self._summary(status, error, time.perf_counter() - wall_start,
                                                    run_wall),
                                      self.trace, self.plan_diagnostics,
                                      self.reference_rows)
        return self.result

    def _summary(self, status: str, error: str | None, wall_s: float, run_wall_s: float
                 ) -> RunSummary:
        plans = self.plan_diagnostics
        lat = self.latencies_us
        bus = {**self.nb.stats(), "command_timeouts": self.command_timeouts,
               "late_commands": self.late_commands,
               "latency_us_p50": _percentile(lat, 50), "latency_us_p99": _percentile(lat, 99),
               "latency_samples": len(lat), "state_resends": self.state_resends,
               "duplicate_answers": self.duplicate_answers}
        if self.jitter_us:
            bus["tick_jitter_us_p50"] = _percentile(self.jitter_us, 50)
            bus["tick_jitter_us_p99"] = _percentile(self.jitter_us, 99)
        from bus_tools.host.timing import verdict
        return RunSummary(
            scenario=self.scenario.name, mode=self.settings.mode,
            interface=str(self.bus_config.get("interface", "?")),
            channel=str(self.bus_config.get("channel", "?")),
            outcome=self.world.judge.outcome(),
            plans=PlansSummary.of(
                (p["solve_ms"] for p in plans if str(p["status"]) != "late"), count=len(plans),
                missed=sum(1 for p in plans if int(p["missed"])),
                failed=sum(1 for p in plans if str(p["status"]) not in ("solved", "late"))),
            bus=bus, ticks=self.world.tick,
            sim_time_s=self.world.time_s, wall_time_s=wall_s,
            realtime_factor=self.world.time_s / run_wall_s if run_wall_s > 0 else 0.0,
            fallback_engaged=self.fallback is not None, fallback=self.fallback,
            end_reason=self.world.end_reason or ("max_ticks" if status == "finished" else
                                                 (error or status)),
            status=status, ecu_state=self.ecu_state, scheduling=self.scheduling,
            timing=verdict(self.settings.mode, self.timing(), None), error=error or None)


def run_plant(bus_config: dict, scenario: Scenario, settings: PlantSettings, recorder=None
              ) -> PlantResult:
    with NodeBus(open_bus(bus_config), "PLANT") as node_bus:
        return PlantNode(node_bus, scenario, settings, bus_config, recorder=recorder).run()
