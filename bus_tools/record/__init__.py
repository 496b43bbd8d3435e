"""The output layer: what a run leaves to look at.

- ``recording``: the Rerun streams (signals, the scene, the blueprint), merging the nodes'
  parts and reading a recording back; ``node_recording``: a node's side of it;
- ``figures``: the paper's figures of a run; ``figures_io``: from a run's trace files;
- ``screenshot``: PNG screenshots of a recording in a headless viewer;
- ``plans_io``: the ECU's plans saved and loaded (JSON).

Imports ``ecu`` and ``plant`` (their trace fields, plans, scenarios) and the layers below them,
never ``bus_tools.app``.
"""
