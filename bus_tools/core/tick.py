"""The tick: the 1 kHz period of the plant's integration and of the state/command exchange.

One constant for every layer. It is the cycle time of ``PLANT_STATE`` and ``ECU_COMMAND`` in
the DBC (``GenMsgCycleTime`` 1 ms); the other periods are the DBC's cycle times of their frames
in ticks. A test checks every value here against the DBC (docs/bus.md, "The tick, the trace and the run summary").
"""

TICK_NS = 1_000_000
"""The tick period in integer nanoseconds (times are passed as integer nanoseconds)."""
TICK_S = TICK_NS * 1e-9
"""The tick period in seconds."""
TICK_US = TICK_NS * 1e-3
"""The tick period in microseconds (timing limits and latencies are in microseconds)."""

PERCEPTION_PERIOD_TICKS = 20
"""The obstacle is observed every 20 ms: ``ENV_OBSTACLE``'s cycle."""
REFERENCE_PERIOD_TICKS = 10
"""The ECU sends its reference every 10 ms: ``ECU_REFERENCE``'s cycle."""
STATUS_PERIOD_TICKS = 100
"""Both nodes send their status every 100 ms: ``ECU_STATUS``'s and ``PLANT_STATUS``'s cycle."""
