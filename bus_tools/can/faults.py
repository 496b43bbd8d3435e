"""Fault injection on a node's outgoing frames: ``--faults SPEC`` (a contract).

SPEC is comma-separated ``key=value``:

    drop=P          each frame is lost with probability P
    delay_ms=D      every frame leaves D ms late
    jitter_ms=J     every frame leaves a further uniform 0..J ms late; a node's frames keep
                    their order (a CAN controller's transmit queue is FIFO), so a frame waits at
                    least for the one before it
    corrupt=P       with probability P one random payload byte is flipped (bit-inverted)
    duplicate=P     with probability P the frame is sent twice
    seed=N          the random generator's seed (default 1): runs are repeatable
    stop=NODE@S     NODE (ecu or plant) stops dead when the car passes S metres (as if it
                    crashed: no goodbye frames), e.g. stop=ecu@25

Each node applies the spec to the frames it sends (so every frame on the bus is exposed once)
and counts how many frames each fault touched. The clock comes in from the caller.
"""

from __future__ import annotations

import heapq
import itertools
import random
from dataclasses import dataclass, field

import can

from bus_tools.errors import MooseHilError

_PROBABILITIES = ("drop", "corrupt", "duplicate")
_DURATIONS = ("delay_ms", "jitter_ms")
KNOWN_KEYS = (*_PROBABILITIES, *_DURATIONS, "seed", "stop")


class FaultSpecError(MooseHilError):
    """A --faults SPEC that cannot be parsed; the message names the key and what was expected."""


@dataclass(frozen=True)
class FaultSpec:
    drop: float = 0.0
    """Probability that a frame is lost."""
    delay_ms: float = 0.0
    """Constant extra latency of every frame."""
    jitter_ms: float = 0.0
    """Uniform random extra latency 0..jitter_ms of every frame."""
    corrupt: float = 0.0
    """Probability that one payload byte is flipped."""
    duplicate: float = 0.0
    """Probability that a frame is sent twice."""
    seed: int = 1
    """Seed of the fault generator."""
    stop_node: str | None = None
    """``ecu`` or ``plant``: the node that stops dead at ``stop_at_s_m``."""
    stop_at_s_m: float | None = None
    """Where the stopped node stops."""
    text: str = ""
    """The spec as given."""

    @property
    def any_frame_faults(self) -> bool:
        return any((self.drop, self.delay_ms, self.jitter_ms, self.corrupt, self.duplicate))

    def as_dict(self) -> dict:
        out = {k: getattr(self, k) for k in (*_PROBABILITIES, *_DURATIONS, "seed")}
        if self.stop_node:
            out["stop"] = f"{self.stop_node}@{self.stop_at_s_m:g}"
        out["spec"] = self.text
        return out


def parse_faults(text: str | None) -> FaultSpec:
    if not text:
        return FaultSpec()
    values: dict = {"text": text}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise FaultSpecError(f"--faults: {item!r} is not key=value (keys: "
                                 f"{', '.join(KNOWN_KEYS)})")
        key, raw = (part.strip() for part in item.split("=", 1))
        if key not in KNOWN_KEYS:
            raise FaultSpecError(f"--faults: unknown key {key!r}: expected one of "
                                 f"{', '.join(KNOWN_KEYS)}")
        if key == "stop":
            node, _, where = raw.partition("@")
            if node not in ("ecu", "plant") or not where:
                raise FaultSpecError(f"--faults: stop={raw!r}: expected NODE@METRES with NODE "
                                     "ecu or plant, e.g. stop=ecu@25")
            try:
                values["stop_at_s_m"] = float(where)
            except ValueError:
                raise FaultSpecError(f"--faults: stop={raw!r}: {where!r} is not a distance in "
                                     "metres") from None
            values["stop_node"] = node
            continue
        try:
            number = int(raw) if key == "seed" else float(raw)
        except ValueError:
            raise FaultSpecError(f"--faults: {key}={raw!r}: expected a number") from None
        if key in _PROBABILITIES and not 0.0 <= number <= 1.0:
            raise FaultSpecError(f"--faults: {key}={raw}: expected a probability in [0, 1]")
        if key in _DURATIONS and not 0.0 <= number <= 1000.0:
            raise FaultSpecError(f"--faults: {key}={raw}: expected milliseconds in [0, 1000]")
        values[key] = number
    return FaultSpec(**values)


@dataclass
class FaultInjector:
    """Applies a ``FaultSpec`` to outgoing frames; ``release(now_ns)`` returns what is due."""

    spec: FaultSpec
    salt: int = 0
    """Mixed into the seed so that the two nodes do not draw the same sequence."""
    counts: dict = field(default_factory=lambda: {"drop": 0, "delay": 0, "jitter": 0,
                                                  "corrupt": 0, "duplicate": 0, "frames": 0})
    _queue: list = field(default_factory=list)
    _order: itertools.count = field(default_factory=itertools.count)

    def __post_init__(self) -> None:
        self._last_due_ns = 0
        self._rng = random.Random(self.spec.seed * 1_000_003 + self.salt)

    def submit(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        """Frames to send now (possibly none, possibly two); delayed ones wait in a queue."""
        spec, rng = self.spec, self._rng
        self.counts["frames"] += 1
        if spec.drop and rng.random() < spec.drop:
            self.counts["drop"] += 1
            return self.release(now_ns)
        if spec.corrupt and rng.random() < spec.corrupt and len(msg.data):
            data = bytearray(msg.data)
            i = rng.randrange(len(data))
            data[i] ^= 0xFF
            msg = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                              is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, data=data)
            self.counts["corrupt"] += 1
        copies = 1
        if spec.duplicate and rng.random() < spec.duplicate:
            copies = 2
            self.counts["duplicate"] += 1
        delay_ns = int(spec.delay_ms * 1e6)
        if spec.delay_ms:
            self.counts["delay"] += 1
        if spec.jitter_ms:
            delay_ns += int(rng.uniform(0.0, spec.jitter_ms) * 1e6)
            self.counts["jitter"] += 1
        if delay_ns <= 0 and not self._queue:
            return [msg] * copies
        due = max(now_ns + delay_ns, self._last_due_ns)
        self._last_due_ns = due
        for _ in range(copies):
            heapq.heappush(self._queue, (due, next(self._order), msg))
        return self.release(now_ns)

    def release(self, now_ns: int) -> list[can.Message]:
        due = []
        while self._queue and self._queue[0][0] <= now_ns:
            due.append(heapq.heappop(self._queue)[2])
        return due

    def next_due_ns(self) -> int | None:
        return self._queue[0][0] if self._queue else None
