"""The benchmark baseline: the NLP (12) as a straightforward implementation would write it,
with ``casadi.Opti`` (MX) and IPOPT at its defaults, warm-started from the previous primal
solution only. Used by ``moose-hil bench`` to measure the speed-up of the project's planner on
the same problems; not used to drive the car.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .planner import PlannerParams, particle_rhs


@dataclass
class OptiSolution:
    objective: float
    iterations: int
    solve_s: float
    status: str
    success: bool
    e: np.ndarray
    sigma: np.ndarray
    w: np.ndarray
    av: np.ndarray
    a_perp: np.ndarray
    mu: float


class OptiPlanner:
    def __init__(self, params: PlannerParams = PlannerParams()) -> None:
        p = self.params = params
        n = p.n_intervals
        opti = self.opti = ca.Opti()
        self.X = opti.variable(3, n + 1)
        self.U = opti.variable(2, n)
        self.mu = opti.variable()
        self.x_start = opti.parameter(3)
        self.kappa = opti.parameter(n + 1)
        self.emin = opti.parameter(n + 1)
        self.emax = opti.parameter(n + 1)
        X, U, mu, g = self.X, self.U, self.mu, p.gravity_mps2
        objective = 0
        for i in range(n + 1):
            objective += X[2, i] + p.c_e * ca.fmax(X[0, i] - self.emax[i] + p.e_margin_m, 0) ** 2 \
                + p.c_e * ca.fmax(self.emin[i] - X[0, i] + p.e_margin_m, 0) ** 2
        objective += p.c_mu * (mu - p.mu_hat) ** 2
        opti.minimize(objective)
        opti.subject_to(X[:, 0] == self.x_start)
        for i in range(n):
            de, dsig, dw = particle_rhs(p, X[:, i], U[:, i], self.kappa[i])
            opti.subject_to(X[:, i + 1] == X[:, i] + p.ds_m * ca.vertcat(de, dsig, dw))
            root = ca.sqrt(ca.fmax((mu * g) ** 2 - (p.k * U[1, i]) ** 2, 1e-9))
            opti.subject_to(U[0, i] <= root)
            opti.subject_to(U[0, i] >= -root)
            opti.subject_to(opti.bounded(-mu * g, U[0, i], 0))
            opti.subject_to(opti.bounded(-mu * g, p.k * U[1, i], mu * g))
        for i in range(n + 1):
            opti.subject_to(opti.bounded(self.emin[i], X[0, i], self.emax[i]))
            opti.subject_to(X[2, i] >= p.w_min_m2ps2)
            opti.subject_to(opti.bounded(p.sigma_min_rad, X[1, i], p.sigma_max_rad))
        opti.solver("ipopt", {"print_time": False, "error_on_fail": False},
                    {"print_level": 0, "sb": "yes"})

    def solve(self, start_state, kappa, emin, emax, previous: OptiSolution | None = None
              ) -> OptiSolution:
        opti, p = self.opti, self.params
        state = np.array(start_state, dtype=float)
        state[2] = max(state[2], p.w_min_m2ps2)
        opti.set_value(self.x_start, state)
        opti.set_value(self.kappa, kappa)
        opti.set_value(self.emin, emin)
        opti.set_value(self.emax, emax)
        if previous is None:
            guess = np.zeros((3, p.n_intervals + 1))
            guess[0] = 0.5 * (np.asarray(emin) + np.asarray(emax))
            guess[2] = state[2]
            guess[:, 0] = state
            opti.set_initial(self.X, guess)
            opti.set_initial(self.U, 0)
            opti.set_initial(self.mu, p.mu_hat)
        else:
            opti.set_initial(self.X, np.vstack([previous.e, previous.sigma, previous.w]))
            opti.set_initial(self.U, np.vstack([previous.av, previous.a_perp]))
            opti.set_initial(self.mu, previous.mu)
        t0 = time.perf_counter()
        try:
            value = opti.solve_limited().value
        except RuntimeError:  # Opti raises on statuses such as Search_Direction_Becomes_Too_Small
            value = opti.debug.value
        solve_s = time.perf_counter() - t0
        stats = opti.stats()
        x = np.asarray(value(self.X))
        u = np.asarray(value(self.U))
        status = str(stats.get("return_status"))
        success = bool(stats.get("success")) or status in ("Search_Direction_Becomes_Too_Small",
                                                             "Solved_To_Acceptable_Level")
        return OptiSolution(float(value(opti.f)), int(stats.get("iter_count", -1)), solve_s,
                            status, success, x[0], x[1], x[2], u[0], u[1], float(value(self.mu)))
