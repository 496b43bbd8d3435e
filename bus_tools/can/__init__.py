"""The CAN layer: the bus contract at run time, per tick, and its offline analysis.

- ``codec``: the DBC layout (``dbc/moose_hil.dbc``), packing and parsing, the E2E CRC and
  counter; ``secoc``: the SecOC-style MAC and freshness of ECU_COMMAND;
- ``bus``: opening and describing a python-can bus; ``node_bus``: a node's bus (codec, faults,
  frame log); ``faults``: fault injection on a node's frames;
- ``framelog``: bus logs in python-can's formats, written and read; ``busload``: the bus load
  computed from the DBC.

Imports ``bus_tools.errors`` and ``bus_tools.host`` (vcan, netns), nothing above.
"""
