"""The application layer: what a user runs.

- ``cli``: the ``moose-hil`` entry point (the parser, ``main``); ``commands``: one module per
  subcommand; ``options``: the options and helpers the commands share; ``launcher``: ``moose-hil
  run``'s processes (the two nodes and the bus recorder) and the run's summary;
- ``closed_loop``: ECU and plant in one process, no bus; ``replay``: a bus log against the
  plant; ``bench``: the benchmarks;
- ``campaign``: ``moose-hil sweep`` (docs/campaign.md).

The top: it imports every layer below (``ecu``, ``plant``, ``bus_tools.record``, ``.can``,
``.host``), nothing imports it.
"""
