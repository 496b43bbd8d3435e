"""``moose-hil bench``: every real-time budget, measured side by side on this machine.

- planner: every plan of the four paper scenarios (closed loop, in process), replayed through the
  chosen back end and through the baseline (casadi Opti + IPOPT, ``ecu.planner_opti``) in this
  process, on the same problems, each warm-started from its own previous plan; the speed-up is
  the ratio of the medians; objectives are compared plan by plan; the time per iteration
  beside the iterations (which of the two a plan's time is short of);
- follower: one step, over the samples of a closed-loop run;
- plant: one 1 ms tick, over a closed-loop run;
- loop: the lockstep real-time factor of a whole scenario between two processes (blocking,
  with both nodes busy polling, ``--busy-poll-us``, and with ``--controller aeb``, which
  solves nothing: the exchange's own ceiling), and the moving scenario in real time (latency
  tick -> command, tick jitter, late commands), both over udp_multicast in a private network
  namespace here (vcan0 where it is up);
- in process: the four scenarios' real-time factor, each scenario's, and what their solves
  alone allow (simulated time over the solves' time: the factor with ticks that cost
  nothing), against plain IPOPT in this process (docs/performance.md).

Each figure is a distribution over repetitions with the first (warm-up) repetition excluded.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ecu.planner import MotionPlanner, SolverSettings

from ..core.tick import TICK_S


def machine_description() -> str:
    cpu = platform.processor() or "unknown cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}")


def collect_problems() -> list[dict]:
    """Every plan problem of the four scenarios, in order, from closed-loop runs."""
    from bus_tools.app.closed_loop import run_closed_loop
    from ecu.controller import Controller
    from plant.scenario import BUILTIN_SCENARIOS

    problems: list[dict] = []

    class Recording(MotionPlanner):
        def solve(self, start_s_m, start_state, kappa, emin, emax, previous=None):
            plan = super().solve(start_s_m, start_state, kappa, emin, emax, previous)
            problems.append({"scenario": scenario_name, "start_s": start_s_m,
                             "state": np.array(start_state), "kappa": np.array(kappa),
                             "emin": np.array(emin), "emax": np.array(emax)})
            return plan

    planner = Recording()
    for scenario_name, scenario in BUILTIN_SCENARIOS.items():
        planner._next_id = 1
        run_closed_loop(scenario, controller=Controller(planner=planner), keep_trace=False)
    return problems


def _shift(arrays: dict, old_start: float, new_start: float, ds: float, n: int) -> dict:
    old = old_start + ds * np.arange(n + 1)
    new = new_start + ds * np.arange(n + 1)
    out = {k: np.interp(new, old, arrays[k]) for k in ("e", "sigma", "w")}
    out.update({k: np.interp(new[:-1], old[:-1], arrays[k]) for k in ("av", "a_perp")})
    out["mu"] = arrays["mu"]
    return out


def replay_planner(problems: list[dict], planner: MotionPlanner) -> list[dict]:
    """Solve ``problems`` in order, each warm-started as the controller does: from the last
    plan it would use (``controller.plan_is_usable``), within one scenario."""
    from ecu.controller import plan_is_usable
    results, previous, scenario = [], None, None
    for prob in problems:
        if prob["scenario"] != scenario:
            previous, scenario = None, prob["scenario"]
        plan = planner.solve(prob["start_s"], prob["state"], prob["kappa"], prob["emin"],
                             prob["emax"], previous=previous)
        # not "feasible to 1e-6" alone: plain IPOPT ends two of the right turn's plans at
        # Infeasible_Problem_Detected on a feasible iterate whose objective is 2.6e3 and
        # 6.3e3 times the optimum (mu far above mu_hat), which the controller never uses
        usable = plan_is_usable(plan)
        previous = plan if usable else previous
        results.append({"solve_ms": plan.solve_s * 1e3, "iterations": plan.iterations,
                        "objective": plan.objective, "usable": usable,
                        "attempts": plan.attempts})
    return results


def replay_baseline(problems: list[dict]) -> list[dict]:
    from ecu.planner_opti import OptiPlanner, OptiSolution
    baseline = OptiPlanner()
    p = baseline.params
    results, previous, scenario, prev_start = [], None, None, 0.0
    for prob in problems:
        if prob["scenario"] != scenario:
            previous, scenario = None, prob["scenario"]
        guess = None
        if previous is not None:
            shifted = _shift(vars(previous), prev_start, prob["start_s"], p.ds_m, p.n_intervals)
            guess = OptiSolution(previous.objective, 0, 0.0, "", True, **shifted)
        sol = baseline.solve(prob["state"], prob["kappa"], prob["emin"], prob["emax"], guess)
        if sol.success:
            previous, prev_start = sol, prob["start_s"]
        results.append({"solve_ms": sol.solve_s * 1e3, "iterations": sol.iterations,
                        "objective": sol.objective, "usable": sol.success})
    return results


def _dist(values) -> tuple[float, float, float]:
    arr = np.asarray(values, dtype=float)
    return float(np.median(arr)), float(np.percentile(arr, 99)), float(arr.max())


def bench_planner(backend: str, repetitions: int) -> dict:
    problems = collect_problems()
    planner = MotionPlanner(settings=SolverSettings(backend=backend))
    planner.warm_up()
    runs = [replay_planner(problems, planner) for _ in range(repetitions + 1)][1:]
    base_runs = [replay_baseline(problems) for _ in range(max(repetitions, 1) + 1)][1:]
    solve = [r["solve_ms"] for run in runs for r in run]
    base_solve = [r["solve_ms"] for run in base_runs for r in run]
    med, p99, mx = _dist(solve)
    base_med = float(np.median(base_solve))
    rel = []
    for ours, theirs in zip(runs[0], base_runs[0]):
        if ours["usable"] and theirs["usable"]:
            rel.append(abs(ours["objective"] - theirs["objective"]) / abs(theirs["objective"]))
    # a plan misses when its solve takes longer than driving the 2 m before its start
    budgets_ms = [2.0 / max(float(np.sqrt(max(prob["state"][2], 1.0))), 0.1) * 1e3
                  for prob in problems]
    budget_missed = int(max(sum(1 for r, b in zip(run, budgets_ms) if r["solve_ms"] > b)
                            for run in runs))
    return {
        "baseline": "casadi Opti (MX) + IPOPT defaults (MUMPS), warm primal start",
        "backend": backend, "plans": len(problems), "jit": planner.jit,
        "solve_ms_median": med, "solve_ms_p99": p99, "solve_ms_max": mx,
        "baseline_solve_ms_median": base_med,
        "baseline_solve_ms_max": float(max(base_solve)),
        "speedup_vs_baseline": base_med / med if med > 0 else 0.0,
        "missed": budget_missed,
        "baseline_missed": int(sum(1 for r, b in zip(base_runs[0], budgets_ms)
                                   if r["solve_ms"] > b)),
        "iterations_median": float(np.median([r["iterations"] for r in runs[0]])),
        # the planner's time is iterations times their cost: which of the two misses the target
        "ms_per_iteration_median": float(np.median([r["solve_ms"] / r["iterations"]
                                                    for run in runs for r in run
                                                    if r["iterations"] > 0])),
        "baseline_iterations_median": float(np.median([r["iterations"] for r in base_runs[0]])),
        "objective_rel_diff_median": float(np.median(rel)) if rel else float("nan"),
        "objective_rel_diff_max": float(max(rel)) if rel else float("nan"),
        "plans_compared": len(rel),
        "plans_over_1e-6": int(sum(1 for r in rel if r > 1e-6)),
        "unusable": int(sum(1 for r in runs[0] if not r["usable"])),
        "rescued": int(sum(1 for r in runs[0] if r.get("attempts", 1) > 1)),
        "repetitions": repetitions,
    }


def bench_follower_and_plant(repetitions: int) -> tuple[dict, dict]:
    from ecu.follower import FollowerParams, FollowerState, Measurement, follower_step, prepare
    from plant.model import PlantModel
    from plant.scenario import BUILTIN_SCENARIOS
    from plant.world import World
    from bus_tools.app.closed_loop import run_closed_loop

    result = run_closed_loop(BUILTIN_SCENARIOS["moving"])
    cols = result.trace.columns()
    n = len(cols["tick"])
    # follower: replay the samples with their references
    params = FollowerParams()
    prepare(params)  # its compiled function, built now (else the first steps run on floats)
    follower_times = []
    cols = {k: v.tolist() for k, v in cols.items()}  # Python floats, as the ECU decodes them
    samples = []
    for i in range(n):
        meas = Measurement(dpsi=cols["dpsi"][i], vx=cols["vx"][i], vy=cols["vy"][i],
                           r=cols["r"][i], delta=cols["delta"][i], vx_dot=cols["vx_dot"][i],
                           vy_dot=cols["vy_dot"][i],
                           alpha=tuple(cols[f"alpha_{j}"][i] for j in range(1, 5)),
                           fz=tuple(cols[f"Fz_{j}"][i] for j in range(1, 5)))
        samples.append((meas, cols["av_ref"][i], cols["a_perp_ref"][i], cols["sigma_ref"][i]))
    for rep in range(repetitions + 1):
        state = FollowerState()
        times = []
        for meas, av, ap, sg in samples:
            t0 = time.perf_counter_ns()
            follower_step(params, state, meas, av, ap, sg, TICK_S)
            times.append(time.perf_counter_ns() - t0)
        if rep:
            follower_times += times
    # plant: integrate the same run's inputs tick by tick
    plant_times = []
    inputs = np.column_stack([cols["steer_rate"], cols["T_1"], cols["T_2"], cols["T_3"],
                              cols["T_4"]])
    for rep in range(repetitions + 1):
        world = World(BUILTIN_SCENARIOS["moving"], PlantModel())
        times = []
        for i in range(n):
            world.apply(inputs[i, 0], inputs[i, 1:])
            t0 = time.perf_counter_ns()
            world.advance()
            times.append(time.perf_counter_ns() - t0)
        if rep:
            plant_times += times
    f = np.asarray(follower_times) * 1e-3
    p = np.asarray(plant_times) * 1e-3
    return ({"step_us_median": float(np.median(f)), "step_us_p99": float(np.percentile(f, 99)),
             "samples": int(f.size)},
            {"tick_us_median": float(np.median(p)), "tick_us_p99": float(np.percentile(p, 99)),
             "ticks": int(p.size)})


LOCKSTEP_BUSY_POLL_US = 2000.0
"""The lockstep loop's second measurement: both nodes poll up to this long before blocking."""


def _two_process_run(scenario: str, mode: str, backend: str, *extra: str) -> dict:
    from bus_tools.host.netns import can_unshare, in_private_netns, private_netns_command
    from bus_tools.host.vcan import socketcan_available, vcan_ready
    with tempfile.TemporaryDirectory() as tmp:
        summary = Path(tmp) / "summary.json"
        moose = [sys.executable, "-m", "bus_tools.app.cli", "run", "--scenario", scenario, "--mode",
                 mode, "--summary", str(summary), "--planner-backend", backend, *extra]
        if socketcan_available() and vcan_ready("vcan0"):
            cmd = moose
        elif in_private_netns():
            cmd = [*moose, "--interface", "udp_multicast"]
        elif can_unshare():
            cmd = private_netns_command([*moose, "--interface", "udp_multicast"])
        else:
            return {"error": "no vcan0 and no private network namespace (needs root)"}
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0 or not summary.exists():
            return {"error": f"run failed ({proc.returncode}): {proc.stderr[-500:]}"}
        return json.loads(summary.read_text())


def bench_loop(backend: str, repetitions: int) -> dict:
    lockstep = [_two_process_run("straight", "lockstep", backend) for _ in range(repetitions)]
    polling = [_two_process_run("straight", "lockstep", backend, "--busy-poll-us",
                                repr(LOCKSTEP_BUSY_POLL_US)) for _ in range(repetitions)]
    # the exchange's own ceiling: lockstep with nothing solved (aeb only brakes)
    exchange = [_two_process_run("straight", "lockstep", backend, "--controller", "aeb")
                for _ in range(repetitions)]
    realtime = [_two_process_run("moving", "realtime", backend) for _ in range(repetitions)]
    # the other three scenarios once each in real time: does any plan miss its 2 m?
    others = {name: _two_process_run(name, "realtime", backend)
              for name in ("straight", "left", "right")}
    errors = [r["error"] for r in lockstep + polling + exchange + realtime
              + list(others.values()) if "error" in r]
    if errors:
        return {"realtime_factor_lockstep": 0.0, "realtime_factor_lockstep_worst": 0.0,
                "realtime_factor_lockstep_busy_poll": 0.0,
                "realtime_factor_lockstep_busy_poll_worst": 0.0,
                "realtime_factor_lockstep_no_solves": 0.0,
                "realtime_factor_lockstep_no_solves_worst": 0.0,
                "latency_us_p50": 0.0, "latency_us_p99": 0.0, "latency_us_p99_worst": 0.0,
                "late_commands": -1, "late_fraction": 1.0, "late_fraction_worst": 1.0,
                "ticks": 0, "error": errors[0]}
    rt_bus = [r["bus"] for r in realtime]
    late_fractions = [b["late_commands"] / max(r["ticks"], 1) for b, r in zip(rt_bus, realtime)]
    return {
        "realtime_factor_lockstep": float(statistics.median(r["realtime_factor"]
                                                            for r in lockstep)),
        "realtime_factor_lockstep_worst": float(min(r["realtime_factor"] for r in lockstep)),
        "realtime_factor_lockstep_busy_poll": float(statistics.median(r["realtime_factor"]
                                                                      for r in polling)),
        "realtime_factor_lockstep_busy_poll_worst": float(min(r["realtime_factor"]
                                                              for r in polling)),
        "realtime_factor_lockstep_no_solves": float(statistics.median(r["realtime_factor"]
                                                                      for r in exchange)),
        "realtime_factor_lockstep_no_solves_worst": float(min(r["realtime_factor"]
                                                              for r in exchange)),
        "latency_us_p50": float(statistics.median(b["latency_us_p50"] for b in rt_bus)),
        "latency_us_p99": float(statistics.median(b["latency_us_p99"] for b in rt_bus)),
        "latency_us_p99_worst": float(max(b["latency_us_p99"] for b in rt_bus)),
        "late_commands": int(statistics.median(b["late_commands"] for b in rt_bus)),
        "late_fraction": float(statistics.median(late_fractions)),
        "late_fraction_worst": float(max(late_fractions)),
        "timing_valid": [bool(r.get("timing", {}).get("valid")) for r in realtime],
        "ticks": int(statistics.median(r["ticks"] for r in realtime)),
        "tick_jitter_us_p99": float(statistics.median(b.get("tick_jitter_us_p99", 0.0)
                                                      for b in rt_bus)),
        "missed_plans_realtime": int(statistics.median(r["plans"]["missed"] for r in realtime)),
        "missed_plans_realtime_max": int(max(r["plans"]["missed"] for r in realtime)),
        "missed_plans_realtime_by_scenario": {
            "moving": [int(r["plans"]["missed"]) for r in realtime],
            **{name: [int(r["plans"]["missed"])] for name, r in others.items()}},
        "plans_realtime_by_scenario": {
            "moving": [int(r["plans"]["count"]) for r in realtime],
            **{name: [int(r["plans"]["count"])] for name, r in others.items()}},
        "realtime_safe": all(not r["collision"] and not r["off_road"]
                             for r in [*realtime, *others.values()]),
        "interface": realtime[0]["interface"],
        "repetitions": repetitions,
    }


def bench_in_process(backend: str, repetitions: int) -> dict:
    """The in-process closed loop's real-time factor (simulated over wall time) on the paper's
    four scenarios, with ``backend`` and, as the baseline in this process, plain IPOPT; one
    planner and plant model per back end, built before the first run (as a campaign worker
    does), and a warm-up run of each scenario excluded."""
    from dataclasses import replace
    from bus_tools.app.closed_loop import run_closed_loop
    from ecu.controller import Controller, ControllerSettings
    from ecu.follower import prepare
    from plant.model import PlantModel
    from plant.scenario import BUILTIN_SCENARIOS
    model = PlantModel()
    model.prepare()
    out: dict = {"scenarios": list(BUILTIN_SCENARIOS), "repetitions": repetitions}
    for label, name in (("", backend), ("baseline_", "ipopt")):
        settings = replace(ControllerSettings(), solver=SolverSettings(backend=name))
        prepare(settings.follower)
        planner = MotionPlanner(settings.planner, settings.solver)
        tick_us, solve_share = [], []
        by_scenario: dict[str, list[float]] = {name: [] for name in BUILTIN_SCENARIOS}
        solves_allow: dict[str, list[float]] = {name: [] for name in BUILTIN_SCENARIOS}
        for rep in range(repetitions + 1):
            for scenario_name, scenario in BUILTIN_SCENARIOS.items():
                result = run_closed_loop(scenario, settings, keep_trace=False, model=model,
                                         controller=Controller(settings, planner=planner))
                if rep:
                    summary = result.summary
                    by_scenario[scenario_name].append(summary["sim_time_s"]
                                                      / summary["wall_time_s"])
                    solve_s = sum(r.solve_ms for r in result.controller.records
                                  if r.solve_ms == r.solve_ms) * 1e-3
                    # the factor with ticks that cost nothing: what the solves alone allow
                    solves_allow[scenario_name].append(summary["sim_time_s"] / solve_s
                                                       if solve_s > 0 else math.inf)
                    tick_us.append((summary["wall_time_s"] - solve_s) / result.world.tick * 1e6)
                    solve_share.append(solve_s / summary["wall_time_s"])
        factors = [factor for runs in by_scenario.values() for factor in runs]
        out.update({f"{label}backend": name,
                    f"{label}realtime_factor_by_scenario":
                        {k: float(statistics.median(v)) for k, v in by_scenario.items()},
                    f"{label}realtime_factor_worst_by_scenario":
                        {k: float(min(v)) for k, v in by_scenario.items()},
                    f"{label}solves_allow_by_scenario":
                        {k: float(statistics.median(v)) for k, v in solves_allow.items()},
                    f"{label}realtime_factor": float(statistics.median(factors)),
                    f"{label}realtime_factor_worst": float(min(factors)),
                    f"{label}tick_us_without_solves": float(statistics.median(tick_us)),
                    f"{label}tick_us_without_solves_worst": float(max(tick_us)),
                    # what limits the factor: the planner's share of the wall time
                    f"{label}solve_share": float(statistics.median(solve_share)),
                    f"{label}solve_share_worst": float(max(solve_share))})
    out["ratio_vs_baseline"] = out["realtime_factor"] / out["baseline_realtime_factor"]
    return out


def bench_sweep(repetitions: int, quick: bool) -> dict:
    """Sweep throughput on the paper's neighbourhood (the straight road, the paper's controller,
    speeds, obstacle distances and edges around 90 km/h, 20 m and 1.3 m: 18 runs): runs per
    second one after another in this process, then on the embedded local cluster with one
    worker per core (from the first submission to the last result, the cluster's start, its
    shutdown and the outputs apart; each worker builds its planner and plant model in its first
    run, as the sequential loop did in its warm-up); and the in-process closed loop's real-time
    factor (simulated over wall time)."""
    import os
    import tempfile
    from bus_tools.app.campaign.engine import run_sweep
    from bus_tools.app.campaign.runner import run_case
    from bus_tools.app.campaign.spec import grid_cases, parse_spec
    from .campaign import runner
    axes = ({"initial_speed_kmh": [90.0], "obstacle.from_s_m": [18.0, 22.0]} if quick else
            {"initial_speed_kmh": [85.0, 90.0, 95.0], "obstacle.from_s_m": [19.0, 20.0, 21.0],
             "obstacle.edge_m": [1.2, 1.3]})
    spec = parse_spec({"name": "bench", "base": "straight", "axes": axes})
    cases = grid_cases(spec)
    sequential, factors, cluster, after_start, starts = [], [], [], [], []
    workers = os.cpu_count() or 1
    for _ in range(repetitions):
        # as a new worker: the plant model and the planner built before the first run
        runner._PLANNERS.clear()
        runner._MODEL = None
        runner.dask_setup()
        started = time.perf_counter()
        rows = [run_case(case) for case in cases]
        sequential.append(len(cases) / (time.perf_counter() - started))
        factors += [row["sim_time_s"] / row["wall_time_s"] for row in rows
                    if row.get("sim_time_s")]
        with tempfile.TemporaryDirectory(prefix="moose-hil-bench-sweep-") as tmp:
            outcome = run_sweep(spec, Path(tmp) / "out", workers=workers)
        cluster.append(outcome.summary["runs_per_s"])
        after_start.append(outcome.summary["runs_per_s_after_start"])
        starts.append(outcome.summary["cluster_start_s"])
    seq = statistics.median(sequential)
    return {
        "runs": len(cases), "repetitions": repetitions, "workers": workers,
        "runs_per_s_sequential": seq, "runs_per_s_sequential_worst": min(sequential),
        "runs_per_s_cluster": statistics.median(cluster),
        "runs_per_s_cluster_worst": min(cluster),
        "runs_per_s_cluster_after_start": statistics.median(after_start),
        "cluster_start_s": statistics.median(starts),
        "speedup_vs_sequential": statistics.median(after_start) / seq,
        "speedup_vs_sequential_worst": min(after_start) / seq,
        "realtime_factor_in_process": statistics.median(factors) if factors else 0.0,
        "realtime_factor_in_process_worst": min(factors) if factors else 0.0,
    }


def run_bench(args) -> int:
    backend = getattr(args, "backend", None) or "fatrop"
    reps = 1 if args.quick else 3
    started = time.perf_counter()
    results = {"machine": machine_description()}
    results["planner"] = bench_planner(backend, reps)
    results["follower"], results["plant"] = bench_follower_and_plant(reps)
    results["loop"] = bench_loop(backend, 1 if args.quick else 3)
    results["in_process"] = bench_in_process(backend, 1 if args.quick else 3)
    results["sweep"] = bench_sweep(1 if args.quick else 2, args.quick)
    results["loop"]["realtime_factor_in_process"] = results["in_process"]["realtime_factor"]
    results["loop"]["realtime_factor_in_process_worst"] = \
        results["in_process"]["realtime_factor_worst"]
    results["wall_time_s"] = time.perf_counter() - started
    print(format_bench(results))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=2) + "\n")
    return 0


def format_bench(r: dict) -> str:
    pl, fo, pt, lo = r["planner"], r["follower"], r["plant"], r["loop"]
    lines = [
        f"machine: {r['machine']}",
        "",
        f"{'budget':38s} {'median':>10s} {'p99':>10s} {'max':>10s} {'target':>14s}",
        f"{'planner ' + pl['backend'] + (' (jit)' if pl.get('jit') else '') + ' [ms/plan]':38s} "
        f"{pl['solve_ms_median']:10.2f} "
        f"{pl['solve_ms_p99']:10.2f} {pl['solve_ms_max']:10.2f} {'<=5 / max<=20':>14s}",
        f"{'baseline Opti+IPOPT [ms/plan]':38s} {pl['baseline_solve_ms_median']:10.2f} "
        f"{'':10s} {pl['baseline_solve_ms_max']:10.2f}",
        f"{'speed-up vs baseline (medians)':38s} {pl['speedup_vs_baseline']:10.2f}x"
        f"{'':21s} {'>=5x':>14s}",
        f"{'objective rel. diff (median / max)':38s} {pl['objective_rel_diff_median']:10.1e} "
        f"{'':10s} {pl['objective_rel_diff_max']:10.1e} {'<=1e-6':>14s}",
        f"{'  plans over 1e-6 (of those compared)':38s} {pl.get('plans_over_1e-6', 0):10d} "
        f"{pl.get('plans_compared', 0):10d}",
        f"{'iterations (ours / baseline, median)':38s} {pl['iterations_median']:10.0f} "
        f"{pl['baseline_iterations_median']:10.0f}",
        f"{'  ours: time per iteration [ms]':38s} {pl.get('ms_per_iteration_median', 0.0):10.3f}",
        f"{'follower step [us]':38s} {fo['step_us_median']:10.1f} {fo['step_us_p99']:10.1f}"
        f"{'':11s} {'p99<=50':>14s}",
        f"{'plant tick [us]':38s} {pt['tick_us_median']:10.1f} {pt['tick_us_p99']:10.1f}"
        f"{'':11s} {'p99<=100':>14s}",
    ]
    if "error" in lo:
        lines.append(f"loop: not measured: {lo['error']}")
    else:
        lines += [
            f"{'lockstep real-time factor (2 procs)':38s} {lo['realtime_factor_lockstep']:10.2f}x"
            f" {'worst':>9s} {lo.get('realtime_factor_lockstep_worst', 0.0):9.2f}x {'>=5x':>14s}",
            f"{'  the same, --busy-poll-us 2000':38s} "
            f"{lo.get('realtime_factor_lockstep_busy_poll', 0.0):10.2f}x {'worst':>9s} "
            f"{lo.get('realtime_factor_lockstep_busy_poll_worst', 0.0):9.2f}x {'>=5x':>14s}",
            f"{'  the same, aeb (nothing solved)':38s} "
            f"{lo.get('realtime_factor_lockstep_no_solves', 0.0):10.2f}x {'worst':>9s} "
            f"{lo.get('realtime_factor_lockstep_no_solves_worst', 0.0):9.2f}x",
            f"{'real time latency tick->cmd [us]':38s} {lo['latency_us_p50']:10.0f} "
            f"{lo['latency_us_p99']:10.0f}{'':11s} {'p99<=500':>14s}",
            f"{'  p99, worst repetition [us]':38s} {lo.get('latency_us_p99_worst', 0.0):10.0f}",
            f"{'real time late commands':38s} {lo['late_commands']:10d} of {lo['ticks']} "
            f"({100 * lo['late_commands'] / max(lo['ticks'], 1):.2f} %){'':3s} {'<=0.1 %':>10s}",
            f"{'  late, worst repetition':38s} {100 * lo.get('late_fraction_worst', 0.0):9.2f} %"
            f"{'':4s} timing valid: {lo.get('timing_valid')}",
            f"{'real time missed plans (moving)':38s} {lo['missed_plans_realtime']:10d}"
            f"{'':21s} {'0':>14s}",
        ]
        for name, missed in lo.get("missed_plans_realtime_by_scenario", {}).items():
            plans = lo.get("plans_realtime_by_scenario", {}).get(name, [])
            lines.append(f"{'  missed plans, ' + name + ' (per run)':38s} "
                         f"{', '.join(f'{m} of {n}' for m, n in zip(missed, plans)):>10s}")
    ip = r.get("in_process")
    if ip:
        lines += [
            f"{'in-process loop, paper scenarios [x rt]':38s} {ip['realtime_factor']:10.2f} "
            f"{'worst':>10s} {ip['realtime_factor_worst']:10.2f} {'>=10x':>14s}",
            f"{'  baseline ' + ip['baseline_backend'] + ' [x rt]':38s} "
            f"{ip['baseline_realtime_factor']:10.2f} {'worst':>10s} "
            f"{ip['baseline_realtime_factor_worst']:10.2f}",
            f"{'  tick without solves [us]':38s} {ip['tick_us_without_solves']:10.1f} "
            f"{'worst':>10s} {ip['tick_us_without_solves_worst']:10.1f} {'<50':>14s}",
            f"{'  share of the wall time in solves':38s} {100 * ip['solve_share']:9.0f}% "
            f"{'worst':>10s} {100 * ip['solve_share_worst']:9.0f}%",
        ]
        for key, title in (("realtime_factor_by_scenario", "  by scenario [x rt]"),
                           ("realtime_factor_worst_by_scenario", "  by scenario, worst [x rt]"),
                           ("solves_allow_by_scenario", "  the solves alone allow [x rt]")):
            values = ip.get(key)
            if values:
                lines.append(f"{title:38s} " + ", ".join(f"{name} {value:.2f}"
                                                         for name, value in values.items()))
    sw = r.get("sweep")
    if sw:
        lines += [
            f"{'sweep, sequential [runs/s]':38s} {sw['runs_per_s_sequential']:10.2f} "
            f"{'worst':>10s} {sw['runs_per_s_sequential_worst']:10.2f}",
            f"{'sweep, local cluster ' + str(sw['workers']) + ' workers [runs/s]':38s} "
            f"{sw['runs_per_s_cluster_after_start']:10.2f} {'with start':>10s} "
            f"{sw['runs_per_s_cluster']:10.2f}",
            f"{'  speed-up vs sequential (worst)':38s} {sw['speedup_vs_sequential']:10.2f}x"
            f" {sw['speedup_vs_sequential_worst']:9.2f}x{'':10s} {'>=1.8x':>14s}",
            f"{'  sweep runs in process [x real time]':38s} "
            f"{sw['realtime_factor_in_process']:10.2f} {'worst':>10s} "
            f"{sw['realtime_factor_in_process_worst']:10.2f} {'>=10x':>14s}",
        ]
    return "\n".join(lines)
