"""The sweep on Dask (docs/campaign.md).

The default is an embedded ``distributed.LocalCluster`` on 127.0.0.1, one single-threaded
worker process per core; ``scheduler`` (or ``DASK_SCHEDULER_ADDRESS``) runs the same spec
unchanged on an existing cluster. Each run is a task keyed by its ``run_key``, a pure function
of its case, so its outcome does not depend on where or when it ran. A worker that dies takes
its tasks with it and the scheduler runs them again elsewhere (``allowed-failures``); a run
that kills every worker it lands on ends as a row with that error. A run still going after the
spec's ``time_limit_s`` is cancelled and its worker restarted (the only way to stop a solve
that never returns): the run is a row with that error, and the worker's other runs go on.

With ``[search]`` each cell of the other axes (and each controller) bisects its axis: first
``low`` and ``high`` together, then the middle of the safe and the unsafe value, snapped to
``resolution`` steps from ``low``, until they are one step apart; the critical value is the
highest safe value found. Each probe is a run and a row like any other.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from bus_tools.errors import MooseHilError
from bus_tools.host.allocator import TRIM_THRESHOLD_ENV
from .results import TIME_LIMIT_NAME, ResultStore, timed_out, write_failures, write_summary
from .runner import BUS_RUN_KILL_GRACE_S, outcome, run_case, run_watched, runs_under_way
from .spec import Case, SweepSpec, grid_cases, make_case

log = logging.getLogger(__name__)

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
CONNECT_TIMEOUT_S = 10.0
FLUSH_EVERY_S = 10.0
LOCAL_WORKER_CONFIG = {
    # without the nanny's MALLOC_TRIM_THRESHOLD_ (None unsets a variable of that list): it made
    # a run 1.3-1.4x slower (bus_tools.host.allocator)
    f"distributed.nanny.pre-spawn-environ.{TRIM_THRESHOLD_ENV}": None,
    # no statistical profiler: it samples the run's thread every 10 ms, which took about 8 % of
    # the runs' time with two workers on two cores
    "distributed.worker.profile.enabled": False,
}
"""The Dask settings of the local cluster's workers (docs/campaign.md, the engine's speed)."""
TASK_KEY_PREFIX = "moose-hil-run-"
"""A run's Dask task key: this and its ``run_key``."""
WATCH_EVERY_S = 1.0
"""How often the engine asks the workers how long their runs have been going."""
WAIT_POLL_S = 0.02
"""The engine's wait for the next finished run, between two looks at the time limit."""
BUS_LIMIT_GRACE_S = BUS_RUN_KILL_GRACE_S + 10.0
"""A bus run stops itself at its time limit (runner); the engine restarts its worker only if
it is still going this much later."""
SEARCH_STEPS_PER_CELL = 1000
"""Run positions of a search: cell * 1000 + probe (a bisection takes about log2 of its span
in resolution steps, far fewer)."""


class SweepError(MooseHilError):
    """The sweep cannot run (a scheduler out of reach, an output directory in the way)."""


@dataclass
class Progress:
    """What the progress bar shows; handed to ``on_progress`` after every finished run."""

    done: int
    total: int
    """Runs known so far (a search adds probes as it goes: an estimate until it ends)."""
    safe: int
    unsafe: int
    errors: int
    elapsed_s: float
    dashboard: str | None = None

    @property
    def eta_s(self) -> float | None:
        if self.done == 0 or self.done >= self.total:
            return None
        return self.elapsed_s / self.done * (self.total - self.done)


@dataclass
class SweepOutcome:
    rows: list[dict]
    summary: dict
    out_dir: Path
    reused: int
    """Rows taken from an earlier, interrupted sweep (``resume``)."""
    boundaries: list[dict] = field(default_factory=list)


# -- search -----------------------------------------------------------------------------------
@dataclass
class _Bisection:
    """The boundary search of one cell and controller."""

    cell_id: int
    cell: dict[str, float]
    controller: str
    low: float
    high: float
    resolution: float
    safe_value: float | None = None
    unsafe_value: float | None = None
    probed: dict[float, bool] = field(default_factory=dict)
    steps: int = 0
    done: bool = False

    def first_probes(self) -> list[float]:
        return [self.low, self.high]

    def record(self, value: float, safe: bool) -> list[float]:
        """A probe's result; returns the next probes (empty when waiting or done)."""
        self.probed[value] = safe
        if self.low not in self.probed or self.high not in self.probed:
            return []
        if not self.probed[self.low]:
            self.done = True  # unsafe even at the lowest value
            return []
        if self.probed[self.high]:
            self.safe_value, self.done = self.high, True
            return []
        safe_values = [v for v, ok in self.probed.items() if ok]
        unsafe_values = [v for v, ok in self.probed.items() if not ok]
        # the bracket: the highest safe value below the lowest unsafe one
        self.unsafe_value = min(unsafe_values)
        self.safe_value = max(v for v in safe_values if v < self.unsafe_value)
        steps_apart = round((self.unsafe_value - self.safe_value) / self.resolution)
        if steps_apart <= 1:
            self.done = True
            return []
        mid_steps = round((self.safe_value - self.low) / self.resolution) + steps_apart // 2
        return [float(f"{self.low + mid_steps * self.resolution:.12g}")]

    @property
    def critical(self) -> float | None:
        return self.safe_value if self.done else None

    def estimate_total(self) -> int:
        if self.done:
            return len(self.probed)
        span = (self.high - self.low) / self.resolution
        return 2 + max(1, math.ceil(math.log2(max(span, 1.0))))


# -- the engine -------------------------------------------------------------------------------
def dask_client(scheduler: str | None, workers: int | None):
    """A Dask client: on ``scheduler``, else on a new local cluster (closed with the client)."""
    from distributed import Client, LocalCluster
    address = scheduler or os.environ.get(SCHEDULER_ENV)
    if address:
        try:
            return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s"), None
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"the Dask scheduler at {address!r} is not reachable within "
                             f"{CONNECT_TIMEOUT_S:g} s: {exc}") from exc
    import dask
    n = workers or os.cpu_count() or 1
    with dask.config.set(LOCAL_WORKER_CONFIG):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address="127.0.0.1:0",
                               silence_logs=logging.ERROR,
                               # each worker imports the models and builds the plant model and the
                               # paper's planner at its start (runner.dask_setup)
                               preload=["bus_tools.app.campaign.runner"],
                               # numerical libraries single-threaded: one run per core
                               env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                                    "MKL_NUM_THREADS": "1"})
    return Client(cluster), cluster


def _end_worker_process() -> None:
    """Run on a worker without a nanny whose run is past its time limit: its process ends (its
    task thread cannot be stopped; a nanny would have restarted it)."""
    os._exit(1)


def _stop_overdue(client, under_way: dict[str, tuple[Case, object]]
                  ) -> dict[str, tuple[str, float]]:
    """Cancel every run of ``under_way`` (run key -> case and future) past its time limit and
    restart its worker (end it, without a nanny); returns run key -> the error and the wall
    time of each run stopped."""
    answers = client.run(runs_under_way, on_error="return")
    stopped: dict[str, tuple[str, float]] = {}
    for address, running in answers.items():
        if isinstance(running, BaseException):  # a worker going away: nothing to stop there
            continue
        overdue = {}
        for key, elapsed_s in running.items():
            if key not in under_way:  # a cancelled run still going: already stopped
                continue
            case = under_way[key][0]
            limit_s = case.time_limit_s + (BUS_LIMIT_GRACE_S if case.mode == "bus" else 0.0)
            if elapsed_s > limit_s:
                overdue[key] = (case, elapsed_s)
        if not overdue:
            continue
        for key in overdue:
            under_way[key][1].cancel()
        log.warning("run(s) %s on %s past the time limit: restarting the worker",
                    ", ".join(overdue), address)
        how = "by restarting its worker"
        try:
            client.restart_workers([address])
        except Exception as exc:  # noqa: BLE001 - no nanny: the worker's process ends instead
            log.warning("the worker %s cannot be restarted (%s): ending its process", address,
                        exc)
            client.run(_end_worker_process, workers=[address], on_error="return")
            how = "by ending its worker (it had no nanny to restart it)"
        for key, (case, elapsed_s) in overdue.items():
            stopped[key] = (f"TimeoutError: the run took more than {TIME_LIMIT_NAME} = "
                            f"{case.time_limit_s:g} s ({elapsed_s:.1f} s) and was stopped "
                            f"{how}", elapsed_s)
    return stopped


def run_sweep(spec: SweepSpec, out_dir: Path, *, workers: int | None = None,
              scheduler: str | None = None, resume: bool = False,
              on_progress: Callable[[Progress], None] | None = None,
              batch_size: int = 32,
              task: Callable[[Case], dict] = run_case) -> SweepOutcome:
    """Run ``spec`` into ``out_dir``; see the module docstring. ``task`` runs one case into
    its row (what the workers call; tests give it runs that never end)."""
    out_dir = Path(out_dir)
    store = ResultStore(out_dir)
    if store.has_results() and not resume:
        raise SweepError(f"{str(out_dir)!r} already holds sweep results: expected --resume to "
                         "go on with them, or another --out")
    if resume:
        store.load()
        # a run stopped at its time limit is run again, perhaps under a longer one
        for key in [key for key, row in store.rows.items() if timed_out(row)]:
            del store.rows[key]
    reused = len(store.rows)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    client, cluster = dask_client(scheduler, workers)
    cluster_start_s = time.perf_counter() - started
    dashboard = getattr(client, "dashboard_link", None)
    cases: dict[str, Case] = {}
    order: list[str] = []
    bisections: list[_Bisection] = []
    interrupted = False
    try:
        from distributed import as_completed
        futures = as_completed()
        tally = {"safe": 0, "unsafe": 0, "errors": 0, "done": 0}
        last_flush = time.monotonic()
        next_watch = time.monotonic() + WATCH_EVERY_S
        under_way: dict[str, tuple[Case, object]] = {}  # run key -> its case and future

        def count(row: dict) -> None:
            tally["done"] += 1
            if row["error"] is not None:
                tally["errors"] += 1
            elif row["safe"]:
                tally["safe"] += 1
            else:
                tally["unsafe"] += 1

        def submit(case: Case) -> dict | None:
            """Queue a run; a run already in the store is reused (returned at once)."""
            key = case.run_key
            if key in cases:
                return None
            cases[key] = case
            order.append(key)
            if key in store.rows:
                row = store.rows[key]
                count(row)
                return row
            future = client.submit(run_watched, task, case, key=f"{TASK_KEY_PREFIX}{key}")
            under_way[key] = (case, future)
            futures.add(future)
            return None

        def total() -> int:
            if spec.search is None:
                return len(order)
            return sum(b.estimate_total() for b in bisections)

        def progress() -> None:
            if on_progress is not None:
                on_progress(Progress(tally["done"], max(total(), tally["done"]), tally["safe"],
                                     tally["unsafe"], tally["errors"],
                                     time.perf_counter() - started, dashboard))

        ready: list[tuple[Case, dict]] = []
        if spec.search is None:
            for case in grid_cases(spec):
                row = submit(case)
                if row is not None:
                    ready.append((case, row))
        else:
            s = spec.search
            for cell in spec.cells():
                for controller in spec.controllers:
                    bisections.append(_Bisection(len(bisections), cell, controller, s.low,
                                                 s.high, s.resolution))
        index_of = {}

        def probe(bisection: _Bisection, value: float) -> None:
            # the position follows the bisection and its step, not the order results came
            # back in: the same rows in the same order on any number of workers
            index = bisection.cell_id * SEARCH_STEPS_PER_CELL + bisection.steps
            case = make_case(spec, index, {**bisection.cell, spec.search.axis: value},
                             bisection.controller, bisection.cell_id, bisection.steps)
            bisection.steps += 1
            index_of[case.run_key] = (bisection, value)
            row = submit(case)
            if row is not None:
                ready.append((case, row))

        def advance(case: Case, row: dict) -> None:
            if spec.search is None:
                return
            bisection, value = index_of[case.run_key]
            for next_value in bisection.record(value, bool(row["safe"]) and row["error"] is None):
                probe(bisection, next_value)

        for bisection in bisections:
            for value in bisection.first_probes():
                probe(bisection, value)

        def finish(case: Case, row: dict) -> None:
            nonlocal last_flush
            store.add(row)
            count(row)
            advance(case, row)
            if store.unflushed >= batch_size or \
                    time.monotonic() - last_flush > FLUSH_EVERY_S:
                store.flush()
                last_flush = time.monotonic()
            progress()

        runs_started = time.perf_counter()
        progress()
        while ready or under_way:
            while ready:
                case, row = ready.pop(0)
                advance(case, row)
            if not under_way:
                break
            if not futures.has_ready():
                if time.monotonic() >= next_watch:
                    for key, (error, elapsed_s) in _stop_overdue(client, under_way).items():
                        case, _ = under_way.pop(key)
                        finish(case, {**outcome(case, None, error=error),
                                      "wall_time_s": elapsed_s})
                    next_watch = time.monotonic() + WATCH_EVERY_S
                time.sleep(WAIT_POLL_S)
                continue
            future = next(futures)
            key = future.key.removeprefix(TASK_KEY_PREFIX)
            if key not in under_way:  # stopped at its time limit: its row is written
                future.release()
                continue
            if future.status not in ("finished", "error", "cancelled"):
                # lost with its worker and run again elsewhere: it stays under way (its time
                # limit watched) and comes back when that ends
                futures.add(future)
                continue
            case, _ = under_way.pop(key)
            if future.status == "finished":
                row = future.result()
            else:  # the worker died on it more often than allowed, or it was cancelled
                row = outcome(case, None, error=f"{type(future.exception()).__name__}: "
                                                f"{future.exception()}")
            future.release()
            finish(case, row)
        runs_s = time.perf_counter() - runs_started
    except KeyboardInterrupt:
        interrupted = True
    finally:
        store.flush()  # whatever finished is kept, even on an interrupt or an error
        client.close()
        if cluster is not None:
            cluster.close()
    if interrupted:
        raise KeyboardInterrupt
    table = store.finish(order)
    rows = table.to_pylist()
    boundaries = [{**b.cell, "controller": b.controller, "search_axis": spec.search.axis,
                   "critical": b.critical, "probes": len(b.probed)} for b in bisections] \
        if spec.search else []
    failures = write_failures(out_dir, cases, rows)
    wall = time.perf_counter() - started
    summary = write_summary(out_dir, spec, rows, {
        "runs": len(rows), "reused_from_earlier": reused, "wall_time_s": wall,
        "runs_per_s": (len(rows) - reused) / wall if wall > 0 else None,
        "cluster_start_s": cluster_start_s,
        "runs_s": runs_s,
        "runs_per_s_after_start": (len(rows) - reused) / runs_s if runs_s > 0 else None,
        "workers": workers if not scheduler else None,
        "scheduler": scheduler or os.environ.get(SCHEDULER_ENV) or "local",
        "failures": failures, "boundaries": boundaries})
    from .envelope import write_envelope
    try:
        write_envelope(out_dir / "envelope.png", spec, rows, boundaries)
    except Exception:  # noqa: BLE001 - the table and summary are written; say why, go on
        log.exception("the envelope picture could not be drawn")
    return SweepOutcome(rows, summary, out_dir, reused, boundaries)
