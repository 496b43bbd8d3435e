"""``moose-hil replay``: the plant driven open loop by the ECU_COMMAND frames of a bus log.

The plant's world is integrated tick by tick with the commands the log recorded, applied by the
plant's own rules (``plant.node``: zero-order hold, a command answering a tick not yet sent or
older than the one held is refused, the fallback when commands stop), and each replayed
PLANT_STATE is packed by the plant's own packer and compared with the recorded one, bit for bit
(bytes 3.. of the frame: every signal; the CRC and the alive counter are left out).

Which tick a recorded command acts on:

- lockstep (deterministic): the command answering tick k acts on tick k, provided the log has it
  before the first state of a later tick (the plant waited for it); no such command: the plant
  timed out and engaged its fallback at k. A lockstep recording replays to the bit.
- realtime: the plant takes commands until its deadline of k + 1 minus the integration margin,
  or until the one answering k. The deadlines are estimated from the log's own timestamps (the
  earliest state frame against its tick, from tick 1 on: the clock starts from the answer to
  the first state, ``PlantSettings.first_answer_wait_ms``). Where that leaves it open (a
  command logged near a cut-off; a plant behind its clock, which reads nothing more once past
  its cut-off), every reading up to ``AMBIGUITY_S`` past the cut-off is tried and the one that
  reproduces the next recorded state is taken (``ambiguous_ticks_resolved``). Successive
  commands differ by hundredths of a N m, so a wrong reading can still reproduce the next
  state's bits and show only later: a real-time recording replays closely, not always to the
  bit, and the report says where it first differs.

A log without PLANT_STATE frames (a recording of a real ECU's commands alone) is replayed by
``tick_answered`` as in lockstep; there is nothing to compare, the report gives the judged run.

SecOC: the run's key is usually gone (``moose-hil run`` makes one per run), so by default the
trailer is not checked; with a key (``secoc``) the MACs and freshness are checked as the plant
did. The E2E CRC and alive counters are always checked.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import can

from plant.node import INTEGRATION_MARGIN_NS, PlantSettings, apply_command, state_signals
from plant.scenario import Scenario
from plant.world import World

from bus_tools.can.codec import CodecError, Packer, Parser, load_database
from bus_tools.can.framelog import read_log

log = logging.getLogger(__name__)

_COMPARED_FROM_BYTE = 3  # bytes 0-1 CRC, byte 2 alive counter


@dataclass
class _Command:
    order: int          # position in the log
    timestamp: float
    signals: dict


@dataclass
class _State:
    order: int
    timestamp: float
    data: bytes
    signals: dict


AMBIGUITY_S = 250e-6
"""Real time: a command logged up to this long after a tick's estimated cut-off may still have
been taken by that tick (the estimate's error, the plant's wake-up)."""


@dataclass
class _Window:
    """The commands taken so far (the first ``i``), the one held, and what the last take did."""

    commands: list
    i: int = 0
    held: dict | None = None
    held_tick: int = -1
    new: bool = False
    applied: int = 0
    refused: int = 0

    def take(self, k: int, stop) -> "_Window":
        """The plant's handling of the commands for tick k, up to the first with
        ``stop(index, command)`` (a new window; this one is left as it is)."""
        out = _Window(self.commands, self.i, self.held, self.held_tick)
        while out.i < len(self.commands):
            cmd = self.commands[out.i]
            if stop(out.i, cmd):
                break
            out.i += 1
            answered = int(cmd.signals["tick_answered"])
            if answered > k or answered <= out.held_tick:
                out.refused += 1  # a tick not sent yet, or older than the one held
                continue
            out.held, out.held_tick, out.new = cmd.signals, answered, True
            out.applied += 1
            if answered == k:
                break  # the answer to this tick: the plant integrates now
        return out


def _snapshot(world: World):
    return (world.x.copy(), world.y.copy(), world.u.copy(), world.tick, copy.copy(world.judge),
            world.end_reason)


def _restore(world: World, saved) -> None:
    world.x, world.y, world.u, world.tick, world.judge, world.end_reason = saved


@dataclass
class ReplayReport:
    """The comparison (``as_dict`` is the JSON of ``--json``)."""

    log: str
    scenario: str
    mode: str
    frames: int
    commands: int
    recorded_states: int
    ticks_replayed: int = 0
    ticks_compared: int = 0
    ticks_identical: int = 0
    first_diverging_tick: int | None = None
    first_diverging_signals: list[str] = field(default_factory=list)
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    commands_applied: int = 0
    commands_refused: int = 0
    ticks_without_new_command: int = 0
    ambiguous_ticks_resolved: int = 0
    fallback_tick: int | None = None
    log_rejected: dict[str, int] = field(default_factory=dict)
    ended: str = ""
    judged: dict = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        """Every recorded state replayed to the bit (and there was something to compare)."""
        return (self.recorded_states > 0 and self.first_diverging_tick is None
                and self.ticks_compared == self.recorded_states and not self.ended.startswith(
                    "diverged"))

    def as_dict(self) -> dict:
        out = {name: getattr(self, name) for name in self.__dataclass_fields__}
        out["identical"] = self.identical
        return out


def _read(frames: Iterable[can.Message], db, secoc, restore_fd: bool
          ) -> tuple[list[_Command], dict[int, _State], str | None, int, dict]:
    """Accepted commands (the plant's parser, in log order), the first valid state of each tick,
    the mode the plant announced."""
    by_id = {m.frame_id: m for m in db.messages}
    plant_side = Parser(db, "PLANT", secoc=secoc)    # checks what the ECU sent, as the plant did
    monitor = Parser(db, "ECU", secoc=False, max_delta_counter=254)  # the plant's own frames
    commands: list[_Command] = []
    states: dict[int, _State] = {}
    mode = None
    count = 0
    for order, msg in enumerate(frames):
        count += 1
        spec = by_id.get(msg.arbitration_id)
        if spec is None:
            continue
        if restore_fd and spec.is_fd:
            msg.is_fd = True  # python-can's CSV carries no FD flag: the DBC says it is one
        if "PLANT" in spec.senders:
            decoded = monitor.parse(msg, 0)
            if decoded is None:
                continue
            if decoded.name == "PLANT_STATE":
                tick = int(decoded.signals["tick"])
                if tick not in states:
                    states[tick] = _State(order, float(msg.timestamp), bytes(msg.data),
                                          decoded.signals)
            elif decoded.name == "PLANT_STATUS" and mode is None:
                mode = str(decoded.signals["mode"])
            continue
        decoded = plant_side.parse(msg, 0)
        if decoded is not None and decoded.name == "ECU_COMMAND":
            commands.append(_Command(order, float(msg.timestamp), decoded.signals))
    rejected = {**plant_side.rejected_by_reason}
    return commands, states, mode, count, {k: v for k, v in rejected.items() if v}


def replay(log_path: str | Path, scenario: Scenario, mode: str | None = None,
           secoc=False, settings: PlantSettings = PlantSettings()) -> ReplayReport:
    """Replay ``log_path`` on ``scenario``; ``mode`` overrides the one the log's PLANT_STATUS
    announced. ``secoc``: a ``SecocConfig`` to check the commands' MACs, or False."""
    db = load_database()
    commands, states, logged_mode, frames, rejected = _read(
        read_log(log_path), db, secoc, restore_fd=Path(log_path).suffix.lower() == ".csv")
    mode = mode or logged_mode or "lockstep"
    report = ReplayReport(log=str(log_path), scenario=scenario.name, mode=mode, frames=frames,
                          commands=len(commands), recorded_states=len(states),
                          log_rejected=rejected)
    if not commands and not states:
        report.ended = "nothing to replay: no ECU_COMMAND and no PLANT_STATE in the log"
        return report
    world = World(scenario)
    world.model.prepare()
    packer = Packer(db, "PLANT", secoc=False)
    message = db.get_message_by_name("PLANT_STATE")
    tick_s = world.dt_s
    last_tick = max(states) if states else max(int(c.signals["tick_answered"]) for c in commands)
    # state order -> the first state after a given tick (lockstep windows)
    state_order_after: dict[int, int] = {}
    next_order = math.inf
    for tick in range(last_tick + 1, -1, -1):
        if tick in states:
            next_order = min(next_order, states[tick].order)
        state_order_after[tick - 1] = next_order
    # the clock from tick 1 on: in real time it starts from the answer to the first state
    # (PlantSettings.first_answer_wait_ms), so tick 0's cut-off falls after that answer
    start_s = min((st.timestamp - t * tick_s for t, st in states.items() if t > 0),
                  default=None)
    if start_s is None:
        start_s = min((st.timestamp for st in states.values()), default=None)
    cutoff_s = tick_s - INTEGRATION_MARGIN_NS * 1e-9
    fallback_ticks = int(settings.fallback_after_ms * 1e-3 / tick_s)
    window = _Window(commands)

    def pack_state() -> bytes:
        return bytes(packer.pack("PLANT_STATE", state_signals(world.sample())).data)

    def matches_next(k: int, taken: _Window) -> bool:
        """Integrate tick k with what ``taken`` holds; True if the state of k + 1 is the
        recorded one (the world is put back either way)."""
        saved = _snapshot(world)
        try:
            apply_command(world, taken.held, False)
            world.advance()
            return pack_state()[_COMPARED_FROM_BYTE:] == \
                states[k + 1].data[_COMPARED_FROM_BYTE:]
        except (CodecError, FloatingPointError):
            return False
        finally:
            _restore(world, saved)

    fallback = False
    for k in range(last_tick + 1):
        if world.finished():
            report.ended = (f"diverged: the replayed run ended at tick {k} "
                            f"({world.end_reason}), the log goes on to tick {last_tick}")
            break
        recorded = states.get(k)
        if recorded is not None:
            try:
                ours = pack_state()
            except CodecError as exc:
                report.ended = f"diverged: the replayed state of tick {k} cannot be sent ({exc})"
                report.first_diverging_tick = (k if report.first_diverging_tick is None
                                               else report.first_diverging_tick)
                break
            report.ticks_compared += 1
            if ours[_COMPARED_FROM_BYTE:] == recorded.data[_COMPARED_FROM_BYTE:]:
                report.ticks_identical += 1
            else:
                replayed = message.decode(ours, decode_choices=False)
                differing = []
                for name, value in recorded.signals.items():
                    diff = abs(float(replayed[name]) - float(value))
                    if diff > 0:
                        differing.append(name)
                        report.max_abs_diff[name] = max(report.max_abs_diff.get(name, 0.0), diff)
                if report.first_diverging_tick is None:
                    report.first_diverging_tick = k
                    report.first_diverging_signals = differing
        if not fallback:
            if not states:  # commands alone: each acts on the tick it answers
                taken = window.take(k, lambda n, cmd: int(cmd.signals["tick_answered"]) > k)
            elif mode != "realtime":  # logged after a later tick's state: not for this one
                taken = window.take(k, lambda n, cmd: cmd.order > state_order_after[k])
            else:
                cut = start_s + k * tick_s + cutoff_s
                taken = window.take(k, lambda n, cmd: cmd.timestamp >= cut)
                if k + 1 in states and not matches_next(k, taken):
                    # the timestamps leave it open (a plant behind its clock reads nothing
                    # after its cut-off, even what was waiting): every reading from "nothing
                    # new" to "up to AMBIGUITY_S after the cut-off", nearest first, and the one
                    # that gives the next recorded state
                    last = window.i
                    while last < len(commands) and commands[last].timestamp < cut + AMBIGUITY_S:
                        last += 1
                    for stop in sorted(range(window.i, last + 1), key=lambda n: abs(n - taken.i)):
                        other = window.take(k, lambda n, cmd, stop=stop: n >= stop)
                        if other.i != taken.i and matches_next(k, other):
                            taken = other
                            report.ambiguous_ticks_resolved += 1
                            break
            window = taken
            report.commands_applied += taken.applied
            report.commands_refused += taken.refused
            if not taken.new:
                report.ticks_without_new_command += 1
            if states and mode != "realtime" and window.held_tick != k and k < last_tick:
                fallback = True  # lockstep: the plant waited for this answer and timed out
            elif (mode == "realtime" or not states) and k - window.held_tick > fallback_ticks \
                    and k > fallback_ticks:
                fallback = True
            if fallback:
                report.fallback_tick = k
        apply_command(world, window.held, fallback)
        world.advance()
        report.ticks_replayed += 1
    else:
        report.ended = f"end of the log (tick {last_tick})"
    report.judged = world.judge.result()
    report.judged["end_reason"] = world.end_reason
    report.max_abs_diff = dict(sorted(report.max_abs_diff.items(),
                                      key=lambda item: -item[1]))
    return report
