"""The host layer: what the machine under the nodes offers, with no CAN codec and no model.

- ``vcan``: SocketCAN's vcan0 (up, down, status); ``netns``: private network namespaces
  (udp_multicast on their ``lo``); ``vm``: the QEMU virtual machine with a real vcan0;
- ``realtime``: SCHED_FIFO / nice for the 1 kHz loops; ``timing``: what a real-time run
  measures of its own scheduling, and whether its timing can be trusted;
- ``compiler``: C compilation of generated code, one driver for the planner's JIT and the
  plant's code generation.

Imports nothing of the project but ``bus_tools.errors``.
"""
