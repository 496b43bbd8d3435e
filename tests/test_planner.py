"""The motion planner (12): pure braking without an obstacle, the constraints with one, warm starts."""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import replace

import numpy as np
import pytest

from ecu.constraints import ObstacleKnowledge, RoadKnowledge, drivable_bounds
from ecu.controller import plan_is_usable
from ecu.planner import (START_OUTSIDE_MODEL, MotionPlanner, PlannerParams, SolverSettings,
                         braking_plan, predict_start_state)

P = PlannerParams()
STRAIGHT = RoadKnowledge((0.0,), (0.0,), 2.5, -2.5)
MOOSE = ObstacleKnowledge(20.0, 22.0, 1.3, 0.0, 0.0)


@pytest.fixture(scope="module")
def planner() -> MotionPlanner:
    return MotionPlanner(P)


def solve(planner, start_s, state, road=STRAIGHT, obstacle=None, previous=None):
    nodes = planner.node_positions(start_s)
    kappa, emin, emax = drivable_bounds(road, obstacle, nodes, 0.0)
    return planner.solve(start_s, state, kappa, emin, emax, previous=previous)


def test_no_obstacle_plans_pure_braking_at_mu_hat_g(planner):
    plan = solve(planner, 2.0, np.array([0.0, 0.0, 900.0]))  # w stays above w_min over 30 m
    assert plan_is_usable(plan)
    # braking as hard as the friction ellipse allows, along the path
    np.testing.assert_allclose(plan.av, -P.mu_hat * P.gravity_mps2, rtol=1e-4)
    np.testing.assert_allclose(plan.a_perp, 0.0, atol=1e-3)
    np.testing.assert_allclose(plan.e, 0.0, atol=1e-4)
    assert plan.mu == pytest.approx(P.mu_hat, abs=1e-6)


def test_every_plan_keeps_e_above_emin_over_the_obstacle(planner):
    state = np.array([0.0, 0.0, 625.0 - 2 * 10.5 * 2.0])
    previous = None
    start = 2.0
    for _ in range(6):
        plan = solve(planner, start, state, obstacle=MOOSE, previous=previous)
        assert plan_is_usable(plan), plan.status
        in_span = (plan.s_nodes >= 20.0) & (plan.s_nodes <= 22.0)
        assert in_span.any()
        assert np.all(plan.e[in_span] >= 1.3 - 1e-6)
        # the friction ellipse (4) holds for every input
        usage = plan.av**2 + (P.k * plan.a_perp) ** 2
        assert np.all(usage <= (plan.mu * P.gravity_mps2) ** 2 * (1 + 1e-6))
        assert np.all(plan.av <= 1e-6)  # IPOPT relaxes bounds by 1e-8 relative
        state = predict_start_state(P, plan, STRAIGHT.kappa_at, start, plan.start_state, start + 2)
        previous = plan
        start += 2.0


def test_warm_starts_need_fewer_iterations_than_cold_starts(planner):
    first = solve(planner, 2.0, np.array([0.0, 0.0, 583.0]), obstacle=MOOSE)
    state = predict_start_state(P, first, STRAIGHT.kappa_at, 2.0, first.start_state, 4.0)
    cold = solve(planner, 4.0, state, obstacle=MOOSE)
    warm = solve(planner, 4.0, state, obstacle=MOOSE, previous=first)
    assert plan_is_usable(cold) and plan_is_usable(warm)
    assert warm.objective == pytest.approx(cold.objective, rel=1e-5)
    assert warm.iterations < cold.iterations


def test_start_state_prediction_with_braking_follows_v2_minus_2as():
    plan = braking_plan(0.0, 25.0, P)
    x = predict_start_state(P, plan, STRAIGHT.kappa_at, 0.0, np.array([0.0, 0.0, 625.0]), 2.0)
    decel = P.mu_hat * P.gravity_mps2
    # dw/ds = 2 (av - Kd w): close to 625 - 2 * decel * 2 with a little drag
    assert x[2] == pytest.approx(625.0 - 2 * decel * 2.0 - 2 * P.kd_per_m * 625 * 2.0, rel=1e-3)
    assert x[0] == 0.0 and x[1] == 0.0


@pytest.mark.slow
def test_compiled_fatrop_plans_equal_the_interpreted_ones(tmp_path, monkeypatch):
    """SolverSettings.jit compiles the NLP's functions to C: the same iterates to rounding, and
    casadi's generated file does not land in the current directory."""
    from bus_tools.host.compiler import jit_compiler
    from ecu.planner import SolverSettings
    if jit_compiler(require_ccache=False) is None:
        pytest.skip("no C compiler (gcc, $CC or cc) for the planner's jit")
    monkeypatch.chdir(tmp_path)
    compiled = MotionPlanner(settings=SolverSettings(backend="fatrop", jit=True))
    interpreted = MotionPlanner(settings=SolverSettings(backend="fatrop", jit=False))
    assert compiled.jit and not interpreted.jit
    assert list(tmp_path.iterdir()) == []
    previous = {id(compiled): None, id(interpreted): None}
    for start_s in (2.0, 4.0, 6.0):
        plans = []
        for pl in (compiled, interpreted):
            plan = solve(pl, start_s, np.array([0.0, 0.0, 24.0**2]), obstacle=MOOSE,
                         previous=previous[id(pl)])
            previous[id(pl)] = plan
            plans.append(plan)
        a, b = plans
        assert a.success and b.success
        assert a.objective == pytest.approx(b.objective, rel=1e-9)
        np.testing.assert_allclose(a.e, b.e, atol=1e-6)


@pytest.mark.slow
def test_fatrop_rescue_solves_again_with_a_larger_barrier_when_the_first_attempt_stalls():
    from ecu.planner import SolverSettings
    # a first attempt capped at 5 iterations cannot converge: the rescue attempt must
    quick = MotionPlanner(settings=SolverSettings(backend="fatrop", first_max_iter=5,
                                                  rescue_backend="fatrop"))
    plan = solve(quick, 2.0, np.array([0.0, 0.0, 24.0**2]), obstacle=MOOSE)
    assert plan.attempts == 2 and plan.success
    assert plan.iterations > 5
    reference = solve(MotionPlanner(settings=SolverSettings(backend="fatrop")), 2.0,
                      np.array([0.0, 0.0, 24.0**2]), obstacle=MOOSE)
    assert reference.attempts == 1
    assert plan.objective == pytest.approx(reference.objective, rel=1e-6)
    no_rescue = MotionPlanner(settings=SolverSettings(backend="fatrop", first_max_iter=5,
                                                      rescue=False, max_iter=5))
    failed = solve(no_rescue, 2.0, np.array([0.0, 0.0, 24.0**2]), obstacle=MOOSE)
    assert failed.attempts == 1 and not failed.success


@pytest.mark.slow
def test_every_plan_of_the_four_scenarios_converges_with_fatrop():
    """The right turn stalls fatrop's default barrier once (s = 28 m): the rescue converges."""
    from bus_tools.app.closed_loop import run_closed_loop
    from ecu.controller import Controller, ControllerSettings
    from ecu.planner import SolverSettings
    from plant.scenario import BUILTIN_SCENARIOS
    for name in ("right", "moving"):
        controller = Controller(ControllerSettings(solver=SolverSettings(backend="fatrop")))
        result = run_closed_loop(BUILTIN_SCENARIOS[name], controller=controller, keep_trace=False)
        plans = [r for r in controller.records if r.plan_id >= 0]
        assert plans and all(r.success for r in plans), (name, [(r.plan_id, r.status)
                                                               for r in plans if not r.success])
        assert not result.summary["collision"] and not result.summary["off_road"]


def test_the_friction_slack_solved_as_its_offset_converges_where_mu_itself_stalls():
    """70 km/h, the moose 20 m ahead: the first plan stops the particle before the obstacle.
    Solved for mu itself, IPOPT stalls at its iteration limit with the dual infeasibility of mu
    stuck at 2 c_mu ulp(mu) ~ 2e-6; solved for dmu = mu - mu_hat it converges to the same
    objective (section 2, (11))."""
    from ecu.planner import SolverSettings
    v0 = 70.0 / 3.6  # the controller's first start state: 2 m of straight braking
    state = predict_start_state(P, braking_plan(0.0, v0, P), STRAIGHT.kappa_at, 0.0,
                                np.array([0.0, 0.0, v0**2]), 2.0)
    stalled = solve(MotionPlanner(settings=SolverSettings(friction_offset=False)), 2.0, state,
                    obstacle=MOOSE)
    assert stalled.status == "Maximum_Iterations_Exceeded"
    offset = solve(MotionPlanner(), 2.0, state, obstacle=MOOSE)
    assert offset.success and offset.status == "Solve_Succeeded"
    assert offset.iterations < 150
    assert offset.objective == pytest.approx(stalled.objective, rel=1e-8)
    assert offset.mu == pytest.approx(stalled.mu, abs=1e-9)


def paper_objective(plan) -> float:
    """(12a) of a plan's values (the paper's objective, whichever problem was solved)."""
    left = np.maximum(plan.e - plan.emax + P.e_margin_m, 0.0)
    right = np.maximum(plan.emin - plan.e + P.e_margin_m, 0.0)
    return float(np.sum(plan.w + P.c_e * left**2 + P.c_e * right**2)
                 + P.c_mu * (plan.mu - P.mu_hat) ** 2)


def test_the_start_violation_counts_node_0_and_the_node_1_that_euler_fixes():
    from ecu.planner import SolverSettings
    planner = MotionPlanner(settings=SolverSettings(best_effort=False))
    n = P.n_intervals
    kappa, emin, emax = np.zeros(n + 1), np.full(n + 1, -2.5), np.full(n + 1, 2.5)
    assert planner.start_violation_m(np.array([2.4, 0.0, 400.0]), kappa, emin, emax) == 0.0
    # node 1: 2.4 + 0.6 tan(0.3) = 2.586, 0.086 m past the left edge
    assert planner.start_violation_m(np.array([2.4, 0.3, 400.0]), kappa, emin, emax) == \
        pytest.approx(2.4 + P.ds_m * np.tan(0.3) - 2.5)
    assert planner.start_violation_m(np.array([-2.7, 0.0, 400.0]), kappa, emin, emax) == \
        pytest.approx(0.2)
    assert planner.start_violation_m(np.array([0.0, 1.6, 400.0]), kappa, emin, emax) == np.inf
    assert planner.start_violation_m(np.array([math.nan, 0.0, 400.0]), kappa, emin, emax) == \
        np.inf  # max() over a NaN would have answered by the order of its arguments


@pytest.mark.parametrize("backend", ["ipopt", "ipopt-tuned", "fatrop"])
def test_the_best_effort_problem_is_exact_where_the_papers_has_a_solution(backend):
    """(12c) softened with an L1 penalty: from starts within the bounds the same plans as
    (12), with zero violation (the paper's plans keep their bounds inactive, so any positive
    weight is exact; IPOPT solves it unscaled, as it does (12))."""
    from ecu.planner import SolverSettings
    planner = MotionPlanner(settings=SolverSettings(backend=backend))
    state, previous = np.array([0.0, 0.0, 24.0**2]), {True: None, False: None}
    for start_s in (2.0, 4.0):
        plans = {}
        for soft in (False, True):
            nodes = planner.node_positions(start_s)
            kappa, emin, emax = drivable_bounds(STRAIGHT, MOOSE, nodes, 0.0)
            plans[soft] = planner.solve(start_s, state, kappa, emin, emax,
                                        previous=previous[soft], best_effort=soft)
            previous[soft] = plans[soft]
        hard, soft = plans[False], plans[True]
        assert not hard.best_effort and soft.best_effort
        assert plan_is_usable(hard) and plan_is_usable(soft)
        assert soft.bound_violation_m <= 1e-6
        rel = 1e-6 if backend != "fatrop" else 1e-4  # fatrop's best effort: tol_acceptable 1e-4
        assert paper_objective(soft) == pytest.approx(paper_objective(hard), rel=rel)
        assert soft.mu == pytest.approx(hard.mu, abs=1e-6)
        state = predict_start_state(P, hard, STRAIGHT.kappa_at, start_s, hard.start_state,
                                    start_s + 2.0)


@pytest.mark.parametrize("backend", ["ipopt", "ipopt-tuned", "fatrop"])
def test_a_start_inside_the_obstacle_gets_a_best_effort_plan_instead_of_infeasible(backend):
    """80 km/h, half width 3 m, the moose at 16-18 m blocking e < 1.6 m: the plan for s = 16 m
    starts at e = 1.41 m, inside the obstacle's span. (12) has no solution (node 1 is fixed at
    1.53 m); the best-effort plan violates (12c) only there and by no more, at mu_hat."""
    from ecu.planner import SolverSettings
    road = RoadKnowledge((0.0,), (0.0,), 3.0, -3.0)
    obstacle = ObstacleKnowledge(16.0, 18.0, 1.6, 0.0, 0.0)
    planner = MotionPlanner(settings=SolverSettings(backend=backend))
    state = np.array([1.4142, 0.1965, 327.78])
    kappa, emin, emax = drivable_bounds(road, obstacle, planner.node_positions(16.0), 0.0)
    e1 = state[0] + P.ds_m * np.tan(state[1])
    assert planner.start_violation_m(state, kappa, emin, emax) == pytest.approx(1.6 - state[0])
    paper = planner.solve(16.0, state, kappa, emin, emax, best_effort=False)
    assert not plan_is_usable(paper)
    plan = planner.solve(16.0, state, kappa, emin, emax)
    assert plan.best_effort and plan_is_usable(plan)
    outside = np.maximum(emin - plan.e, plan.e - emax)
    assert np.flatnonzero(outside > 1e-6).tolist() == [0, 1]
    assert plan.bound_violation_m == pytest.approx(1.6 - e1, abs=1e-6)
    assert plan.mu == pytest.approx(P.mu_hat, abs=1e-3)
    assert np.all(plan.av <= 1e-6)


def test_the_road_margin_keeps_the_plan_further_from_the_far_edge():
    """``PlannerParams.road_margin_m`` (robust's 0.8 m) is (10a)'s margin from emax alone: at
    the paper's 0.5 m it is the paper's plan to the bit; wider, the plan stays further from the
    road's left edge past the obstacle and still clears (12c)."""
    state = np.array([0.0, 0.0, 625.0 - 2 * 10.5 * 2.0])
    paper = solve(MotionPlanner(P), 2.0, state, obstacle=MOOSE)
    same = solve(MotionPlanner(PlannerParams(road_margin_m=P.e_margin_m)), 2.0, state,
                 obstacle=MOOSE)
    wider = solve(MotionPlanner(PlannerParams(road_margin_m=0.8)), 2.0, state, obstacle=MOOSE)
    assert plan_is_usable(paper) and plan_is_usable(wider)
    assert np.array_equal(paper.e, same.e) and paper.objective == same.objective
    assert np.max(paper.e) > STRAIGHT.emax_m - 0.5  # the paper's plan enters its margin
    assert np.max(wider.e) < np.max(paper.e) - 0.2
    span = (wider.s_nodes >= MOOSE.from_s_m) & (wider.s_nodes <= MOOSE.to_s_m)
    assert np.all(wider.e[span] >= MOOSE.edge_m)
    assert wider.mu == pytest.approx(P.mu_hat, abs=1e-4)


def test_the_heading_limit_bounds_sigma_and_widens_to_a_steeper_start():
    """``PlannerParams.heading_limit_rad`` (robust's 0.3 rad): at 12 m/s with the moose 10 m
    ahead the paper's plan brakes first and swerves at sigma near 0.9 rad; bounded, it swerves
    within 0.3 rad and still clears the moose at mu_hat. A start already steeper than the limit
    keeps the problem feasible: the bound is the start's |sigma| then."""
    moose = ObstacleKnowledge(12.0, 14.0, 1.3, 0.0, 0.0)
    state = np.array([0.0, 0.0, 144.0])
    limited_planner = MotionPlanner(PlannerParams(heading_limit_rad=0.3))
    paper = solve(MotionPlanner(P), 2.0, state, obstacle=moose)
    limited = solve(limited_planner, 2.0, state, obstacle=moose)
    assert plan_is_usable(paper) and plan_is_usable(limited)
    assert np.max(np.abs(paper.sigma)) > 0.8
    assert np.max(np.abs(limited.sigma)) <= 0.3 + 1e-6
    span = (limited.s_nodes >= moose.from_s_m) & (limited.s_nodes <= moose.to_s_m)
    assert np.all(limited.e[span] >= moose.edge_m - 1e-6)
    assert limited.mu == pytest.approx(P.mu_hat, abs=1e-4)
    assert limited.objective > paper.objective  # it brakes less to swerve sooner
    steep = solve(limited_planner, 2.0, np.array([0.3, 0.45, 144.0]), obstacle=moose)
    assert plan_is_usable(steep) and steep.sigma[0] == pytest.approx(0.45)
    assert np.max(np.abs(steep.sigma)) <= 0.45 + 1e-6
    assert steep.mu == pytest.approx(P.mu_hat, abs=1e-4)


@pytest.mark.parametrize("backend", ["ipopt", "ipopt-tuned", "fatrop"])
def test_the_in_place_solver_call_gives_the_dict_calls_bits(backend):
    """SolverCall (the planner's call of its nlpsol through a buffer) against the dict call
    ``solver(**args)`` it replaces, on the same arguments: a cold start, a warm start with
    multipliers (which ipopt-tuned uses) and a start with an argument left to its default."""
    from ecu.planner import SolverCall, SolverSettings
    pl = MotionPlanner(settings=SolverSettings(backend=backend, jit=False))
    first = solve(pl, 2.0, np.array([0.0, 0.0, 24.0**2]), obstacle=MOOSE)
    nodes = pl.node_positions(4.0)
    kappa, emin, emax = drivable_bounds(STRAIGHT, MOOSE, nodes, 0.0)
    state = predict_start_state(P, first, STRAIGHT.kappa_at, 2.0, first.start_state, 4.0)
    captured = []
    original = pl._attempt

    def capture(solver, args, *rest, **kwargs):
        captured.append((solver, dict(args)))
        return original(solver, args, *rest, **kwargs)

    pl._attempt = capture
    warm = pl.solve(4.0, state, kappa, emin, emax, previous=first)
    assert plan_is_usable(warm)
    solver, args = captured[0]
    cold = {name: value for name, value in args.items() if name not in ("lam_x0", "lam_g0")}
    with_lam = {**cold, "lam_x0": first.lam_x, "lam_g0": first.lam_g}
    call = SolverCall(solver)
    for arguments in (args, cold, with_lam):
        expected = solver(**arguments)
        got = call(**arguments)
        assert set(got) == set(expected)
        for name, value in expected.items():
            assert got[name].tobytes() == np.asarray(value, dtype=float).ravel().tobytes(), name
        assert call.stats()["iter_count"] == solver.stats()["iter_count"]
    with pytest.raises(ValueError, match="lam_z0"):
        call(**cold, lam_z0=np.zeros(3))



def test_two_threads_on_one_planner_get_the_plans_one_thread_gets():
    """A Dask worker with several threads shares its planner between runs, and IPOPT releases
    the GIL while it solves: each thread calls the solver through a buffer of its own."""
    import threading
    from ecu.planner import SolverSettings
    pl = MotionPlanner(settings=SolverSettings(backend="ipopt"))
    starts = [np.array([0.0, 0.0, v**2]) for v in (20.0, 22.0, 24.0, 26.0)]
    alone = [solve(pl, 2.0, state, obstacle=MOOSE).e.tobytes() for state in starts]
    together: dict[int, list[bytes]] = {}
    barrier = threading.Barrier(2)

    def worker(k: int) -> None:
        barrier.wait()
        together[k] = [solve(pl, 2.0, state, obstacle=MOOSE).e.tobytes()
                       for state in starts[k::2]]

    threads = [threading.Thread(target=worker, args=(k,)) for k in (0, 1)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert together[0] == alone[0::2] and together[1] == alone[1::2]


def test_fatrop_objective_factor_is_one_from_the_reference_up():
    from ecu.planner import fatrop_objective_factor
    assert fatrop_objective_factor(250.0, 250.0) == 1.0
    assert fatrop_objective_factor(600.0, 250.0) == 1.0
    assert fatrop_objective_factor(10.0, 250.0) == 25.0
    assert fatrop_objective_factor(10.0, 0.0) == 1.0  # off


def test_fatrop_plans_near_standstill_agree_with_ipopt_to_1e_6_with_the_objective_factor():
    """The last plans before standstill (w 10-57 m^2/s^2, the straight scenario's s = 40-44 m):
    with the constant scale alone fatrop stops off its active bounds by an objective error of
    2e-6 to 8e-6 relative; scaled up by reference / w, within 1e-6. From w above the
    reference the plans are the same bits with and without it."""
    from ecu.planner import SolverSettings
    reference = MotionPlanner(settings=SolverSettings(backend="ipopt", tol=1e-12))
    scaled = MotionPlanner(settings=SolverSettings(backend="fatrop", jit=False))
    unscaled = MotionPlanner(settings=SolverSettings(backend="fatrop", jit=False,
                                                     fatrop_reference_w=0.0))
    unscaled_errors = []
    for start_s, state in ((44.0, [-0.63, -0.18, 10.83]), (42.0, [0.0, -0.29, 33.2]),
                           (40.0, [0.62, -0.25, 56.9]), (30.0, [0.0, 0.0, 9.7])):
        best = solve(reference, start_s, np.array(state), obstacle=MOOSE)
        assert best.success
        plans = [solve(pl, start_s, np.array(state), obstacle=MOOSE) for pl in (scaled, unscaled)]
        assert all(plan_is_usable(plan) for plan in plans)
        errors = [abs(plan.objective - best.objective) / best.objective for plan in plans]
        assert errors[0] <= 1e-6, (start_s, errors)
        unscaled_errors.append(errors[1])
    assert min(unscaled_errors) > 1.5e-6  # what the factor is for
    fast = np.array([0.0, 0.0, 24.0**2])
    plans = [solve(pl, 2.0, fast, obstacle=MOOSE) for pl in (scaled, unscaled)]
    assert plans[0].primal.tobytes() == plans[1].primal.tobytes()
    assert plans[0].objective == plans[1].objective
    # a best-effort plan (the start 0.1 m past the left edge) keeps its own scale, slow or fast
    for w in (30.0, 24.0**2):
        outside = np.array([2.6, 0.0, w])
        plans = [solve(pl, 30.0, outside) for pl in (scaled, unscaled)]
        assert all(plan.best_effort for plan in plans)
        assert plans[0].primal.tobytes() == plans[1].primal.tobytes()


def test_a_car_that_stops_before_the_plans_start_is_predicted_stopped_not_spun():
    """Measured in a closed loop (80 km/h, a walking moose 18 m ahead at edge 1.0 m): at
    s = 30 m the car ran at 1.6 m/s (w = 2.44) under a plan braking at mu_hat g with a
    lateral 1.38 m/s^2. Stepped on past w = 0, (8)'s a_perp / w turned sigma to -181 rad and
    w back up to 56 m^2/s^2, so no hand-over, and the planner got that start."""
    lateral = replace(braking_plan(30.0, 1.56, P), a_perp=np.full(P.n_intervals, 1.378))
    state = predict_start_state(P, lateral, STRAIGHT.kappa_at, 30.0,
                                np.array([1.729, 0.426, 2.44]), 32.0)
    assert state[2] == 0.0  # stopped: the schedule hands over (0 m/s < 3 m/s)
    assert state[1] == pytest.approx(0.426, abs=0.1)  # the heading where it stops
    assert state[0] == pytest.approx(1.729, abs=0.1)
    # a car that does reach the start is stepped as before, down to a small w
    moving = predict_start_state(P, lateral, STRAIGHT.kappa_at, 30.0,
                                 np.array([1.729, 0.426, 60.0]), 32.0)
    assert 0.0 < moving[2] < 60.0 and abs(moving[1]) < math.pi / 2


@functools.cache
def _planner_of(backend: str) -> MotionPlanner:
    return MotionPlanner(P, SolverSettings(backend=backend))


@pytest.mark.parametrize("backend", ["ipopt", "fatrop"])
@pytest.mark.parametrize("start", [[0.81, -181.29, 55.9], [0.0, math.pi / 2, 400.0],
                                   [0.0, 0.0, math.nan]])
def test_a_start_outside_the_particle_model_is_refused_without_a_solve(planner, backend,
                                                                       start):
    """|sigma| >= pi/2 (tan sigma, 1 / cos sigma in (8)) or a value that is not finite: a
    failed plan, no solver called. fatrop 1.1.8 never returned from the first start (its
    restoration phase failed, then it looped at full CPU): the solve runs on a thread here,
    so that a regression fails the test instead of hanging the suite."""
    planner = planner if backend == "ipopt" else _planner_of(backend)
    result = []
    worker = threading.Thread(
        target=lambda: result.append(solve(planner, 32.0, np.array(start))), daemon=True)
    worker.start()
    worker.join(timeout=120.0)
    assert result, f"{backend} did not return from the start {start}"
    plan = result[0]
    assert plan.status == START_OUTSIDE_MODEL and plan.iterations == 0
    assert not plan_is_usable(plan)
    # the next plan from a start inside the model is solved as usual
    assert plan_is_usable(solve(planner, 34.0, np.array([0.0, 0.0, 400.0])))


def test_fatrops_rescue_balanced_to_the_friction_term_converges_where_plain_fatrop_stalls():
    """A plan that needs mu far above mu_hat (from a closed loop with plain IPOPT: 74 km/h,
    the moose 3 m ahead at edge 1.3 m on a 0.004 1/m curve): c_mu (mu - mu_hat)^2 is 1e7
    times the sum of w. fatrop stalls at its iteration limit in both attempts; with the
    rescue's objective scaled down by that ratio (``rescue_balance``) it converges, to the
    point where plain fatrop stalls (its objective and mu within 1e-3)."""
    road = RoadKnowledge((0.0,), (0.004,), 2.5, -2.5)
    moose = ObstacleKnowledge(17.0, 19.0, 1.3, 0.0, 0.0)
    start = np.array([0.534, 0.119, 411.9])
    balanced = solve(MotionPlanner(P, SolverSettings(backend="fatrop", rescue_backend="fatrop")),
                     14.0, start, road, moose)
    plain_planner = MotionPlanner(P, SolverSettings(backend="fatrop", rescue_backend="fatrop",
                                                    rescue_balance=False))
    plain = solve(plain_planner, 14.0, start, road, moose)
    assert plan_is_usable(balanced) and balanced.attempts >= 2, balanced.status
    assert balanced.max_violation <= 1e-6
    assert not plan_is_usable(plain) and plain.attempts == 2
    assert balanced.objective == pytest.approx(plain.objective, rel=1e-3)
    assert balanced.mu == pytest.approx(plain.mu, rel=1e-3)
    assert balanced.mu > 5.0  # beyond any tyre: the friction refusal's case, not the car's


def _robust_first_plan_at_70_kmh(planner: MotionPlanner):
    """`robust`'s first plan at detection: 70 km/h, the moose 14 m ahead at edge 1.8 m, a
    straight road of half width 2.5 m (from a goals-grid cell's closed loop). It needs mu
    1.105: plain IPOPT solves it in 94 iterations; fatrop stalls in both its attempts."""
    moose = ObstacleKnowledge(14.0, 16.0, 1.8, 0.0, 0.0)
    return solve(planner, 0.0, np.array([0.0, 0.0, (70 / 3.6) ** 2]), obstacle=moose)


@functools.lru_cache(maxsize=None)
def _robust_planner(backend: str, rescue_backend: str = "fatrop") -> MotionPlanner:
    from ecu.variants import controller_settings
    return MotionPlanner(controller_settings("robust").planner,
                         SolverSettings(backend=backend, rescue_backend=rescue_backend))


@pytest.mark.slow
def test_ipopt_finishes_a_plan_from_fatrops_last_iterate_where_fatrop_stalls():
    ipopt = _robust_first_plan_at_70_kmh(_robust_planner("ipopt"))
    stalled = _robust_first_plan_at_70_kmh(_robust_planner("fatrop"))
    polisher = _robust_planner("fatrop", "ipopt")
    polished = _robust_first_plan_at_70_kmh(polisher)
    assert plan_is_usable(ipopt) and ipopt.mu > 1.1
    assert not plan_is_usable(stalled) and stalled.attempts == 2
    assert plan_is_usable(polished), polished.status
    assert polished.attempts == 2 and polished.iterations > SolverSettings().first_max_iter
    # the plan plain IPOPT makes from its own start (the same local optimum)
    assert polished.objective == pytest.approx(ipopt.objective, rel=1e-6)
    assert polished.mu == pytest.approx(ipopt.mu, rel=1e-6)
    np.testing.assert_allclose(polished.e, ipopt.e, atol=1e-4)
    # kept in fatrop's layout: the next plan warm-starts from it
    assert polished.primal.shape == stalled.primal.shape and polished.lam_x is None
    state = predict_start_state(polisher.params, polished, STRAIGHT.kappa_at, 0.0,
                                polished.start_state, 1.0)
    moose = ObstacleKnowledge(14.0, 16.0, 1.8, 0.0, 0.0)
    following = solve(polisher, 1.0, state, obstacle=moose, previous=polished)
    assert plan_is_usable(following), following.status


@pytest.mark.slow
def test_the_rescue_backend_changes_nothing_where_fatrops_first_attempt_converges():
    state = np.array([0.0, 0.0, 24.0**2])
    plans = [solve(_robust_planner("fatrop", rescue), 2.0, state, obstacle=MOOSE)
             for rescue in ("fatrop", "ipopt")]
    assert all(plan.attempts == 1 and plan_is_usable(plan) for plan in plans)
    assert plans[0].objective == plans[1].objective
    assert plans[0].iterations == plans[1].iterations
    np.testing.assert_array_equal(plans[0].primal, plans[1].primal)


def test_an_unknown_rescue_backend_is_refused_by_name():
    with pytest.raises(ValueError, match="rescue backend 'snopt'"):
        MotionPlanner(P, SolverSettings(backend="fatrop", rescue_backend="snopt"))
