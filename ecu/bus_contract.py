"""What the ECU takes from the bus contract (``dbc/moose_hil.dbc``, docs/bus.md, the messages)
for the frames it sends: each signal's range, at which the ECU saturates a value rather than send
one the codec must refuse, and the plan status codes of ECU_PLAN_DIAG's value table.

Read from the DBC as cantools loads it (``bus_tools.can.codec.load_database``):
``signal.minimum`` and ``signal.maximum`` in physical units (after scale and offset),
``signal.choices`` for the value table. Nothing here is a copy of a DBC number.
"""

from __future__ import annotations

from cantools.database.can import Database

ECU_NODE = "ECU"
"""The DBC's node name of the ECU."""

PLAN_DIAG = "ECU_PLAN_DIAG"
PLAN_STATUS_SIGNAL = "status"

PLAN_STATUS_NAMES = ("solved", "failed", "late", "handover_braking", "max_iterations",
                     "infeasible")
"""The plan statuses the ECU reports (``plan_status_name``); each must be in the DBC's value
table of ECU_PLAN_DIAG.status."""


def plan_status_name(record) -> str:
    """The ECU_PLAN_DIAG status of a ``PlanRecord``: ``late`` (missed its start, or skipped
    while the solver was busy), ``solved``, or why the solve failed."""
    if record.status in ("late", "skipped_solver_busy"):
        return "late"
    if record.success:
        return "solved"
    if "Maximum_Iterations" in record.status:
        return "max_iterations"
    if "Infeasible" in record.status:
        return "infeasible"
    return "failed"


class EcuSignals:
    """The ranges of the signals the ECU sends and the plan status codes, from the DBC."""

    def __init__(self, db: Database) -> None:
        self._ranges: dict[str, dict[str, tuple[float, float]]] = {}
        for message in db.messages:
            if ECU_NODE not in message.senders:
                continue
            self._ranges[message.name] = {
                signal.name: (float(signal.minimum), float(signal.maximum))
                for signal in message.signals
                if signal.minimum is not None and signal.maximum is not None}
        status = db.get_message_by_name(PLAN_DIAG).get_signal_by_name(PLAN_STATUS_SIGNAL)
        table = {str(name): int(value) for value, name in (status.choices or {}).items()}
        missing = [name for name in PLAN_STATUS_NAMES if name not in table]
        if missing:
            raise ValueError(f"{PLAN_DIAG}.{PLAN_STATUS_SIGNAL}: the DBC's value table lacks "
                             f"{', '.join(missing)}; expected {', '.join(PLAN_STATUS_NAMES)}")
        self.plan_status_codes: dict[str, int] = {name: table[name] for name in PLAN_STATUS_NAMES}
        """The DBC's number of each status name the ECU reports."""

    def range(self, message: str, signal: str) -> tuple[float, float]:
        """[minimum, maximum] of a signal the ECU sends, in its physical unit."""
        return self._ranges[message][signal]

    def clip(self, message: str, signal: str, value: float) -> float:
        """``value`` saturated at the signal's DBC range (NaN stays NaN)."""
        low, high = self._ranges[message][signal]
        return min(max(value, low), high)

    def counter(self, message: str, signal: str, value: int) -> int:
        """A count sent modulo the signal's range (an integer signal from 0: it wraps)."""
        low, high = self._ranges[message][signal]
        return (value - int(low)) % (int(high) - int(low) + 1) + int(low)

    def plan_status_code(self, record) -> int:
        """The DBC value of the record's ECU_PLAN_DIAG status (``plan_status_name``)."""
        return self.plan_status_codes[plan_status_name(record)]

