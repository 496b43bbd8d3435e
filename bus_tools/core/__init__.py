"""The lowest layer: the run's data contracts, shared by the nodes, the in-process loop, the
recording and the figures (the tick period, the per-tick trace, the run summary).

Imports nothing of the project and nothing beyond numpy, so that ``ecu``, ``plant`` and every
layer of ``bus_tools`` may use it (the import rule: README, "Layout").
"""
