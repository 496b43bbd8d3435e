"""The campaign: ``moose-hil sweep`` maps where a controller stays safe (docs/campaign.md).

- ``spec``: the sweep file (a contract), validated in full, expanded into cases;
- ``runner``: one case, one closed-loop run, one result row (never an exception);
- ``engine``: the cases on Dask (an embedded local cluster or an existing scheduler), the
  boundary search, batches written atomically, resume;
- ``results``: the parquet table, ``summary.json`` and ``failures/``;
- ``envelope``: the picture.

This is the application layer: it imports ``ecu`` and ``plant``, nothing imports it but the CLI
and the bench.
"""
