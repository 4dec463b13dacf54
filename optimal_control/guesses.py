"""Cold starts from the planning model: ``OCP(initial_guess="rollout")``.

A straight line from x0 to the goal is a poor start where the optimum swings away first (a
swing-up pumps energy before it rises): IPOPT then reports the problem infeasible. A rollout
guess is dynamically consistent instead: a seeded cross-entropy search over smooth control
sequences (piecewise linear through ``CONTROL_POINTS`` values within the plan's bounds) and tf,
each rolled out through the planning model with the OCP's own RK4 steps, keeps the sequence
whose final state lies nearest the goal (state-bound violations penalised). The NLP then only
has to close the remaining gap. Each name in ``OCP.guesses`` is one search with its own seed.
"""

from __future__ import annotations

import hashlib

import numpy as np

from optimal_control.system import System, rk4

CONTROL_POINTS = 8
POPULATION = 256
ELITE = 16
ITERATIONS = 20
BOUND_WEIGHT = 10.0  # per unit of squared state-bound violation, summed over the knots
COST_WEIGHT = 0.05  # per unit of the OCP's cost: of two sequences that end as near, the cheaper


class RolloutGuess:
    """``guess(x0, goal, name) -> (X (N, nx), U (N-1, nu), tf)`` for ``system``; the batched
    rollout function is built once per instance."""

    def __init__(self, system: System):
        import casadi as ca

        self.system = system
        o = system.ocp
        nx, nu, N = system.nx, system.nu, o.n_knots
        f = system.dynamics_function()
        x0 = ca.SX.sym("x0", nx)
        U = ca.SX.sym("U", nu, N - 1)
        tf = ca.SX.sym("tf")
        h = tf / (N - 1) / o.substeps
        x, X = x0, [x0]
        for k in range(N - 1):
            x = rk4(f, x, U[:, k], h, o.substeps)
            X.append(x)
        self._batch = ca.Function("rollout", [x0, U, tf], [ca.horzcat(*X)]).map(POPULATION)
        self.lo, self.hi = o.plan_bounds()
        self.x_lo = np.asarray(o.x_lower, float)
        self.x_hi = np.asarray(o.x_upper, float)

    def __call__(self, x0, goal: int, name: str):
        s, o = self.system, self.system.ocp
        nx, nu, N, P = s.nx, s.nu, o.n_knots, POPULATION
        x0 = np.asarray(x0, dtype=float)
        target = o.goals[goal].target
        fixed = np.array([t is not None for t in target])
        goal_x = np.array([0.0 if t is None else float(t) for t in target])
        digest = hashlib.sha256(np.round(x0, 12).tobytes() + name.encode()).digest()
        rng = np.random.default_rng(np.random.SeedSequence([goal, *digest[:8]]))
        t_lo, t_hi = o.tf_bounds
        R = np.asarray(o.control_weights, float)
        mu = np.tile((self.lo + self.hi) / 2, (CONTROL_POINTS, 1))
        sd = np.tile((self.hi - self.lo) / 2, (CONTROL_POINTS, 1))
        log_mu, log_sd = np.log(np.sqrt(t_lo * t_hi)), 0.5
        points = np.linspace(0.0, 1.0, CONTROL_POINTS)
        mids = (np.arange(N - 1) + 0.5) / (N - 1)
        weights = np.stack([np.interp(mids, points, np.eye(CONTROL_POINTS)[j])
                            for j in range(CONTROL_POINTS)])  # (points, N-1)
        best = (np.inf, None, None, None)
        for _ in range(ITERATIONS):
            C = np.clip(mu + sd * rng.standard_normal((P, CONTROL_POINTS, nu)), self.lo, self.hi)
            T = np.clip(np.exp(log_mu + log_sd * rng.standard_normal(P)), t_lo, t_hi)
            U = np.einsum("pkj,kn->pnj", C, weights)  # (P, N-1, nu)
            X0 = np.repeat(x0[:, None], P, axis=1)
            Xs = np.asarray(self._batch(X0, np.hstack([u.T for u in U]), T))
            Xs = Xs.reshape(nx, P, N).transpose(1, 2, 0)  # (P, N, nx)
            cost = o.time_weight * T + T / (N - 1) * np.einsum("pnj,j,pnj->p", U, R, U)
            with np.errstate(invalid="ignore", over="ignore"):  # diverged rollouts: inf
                gap = np.where(fixed, Xs[:, -1] - goal_x, 0.0)
                over = np.maximum(Xs - self.x_hi, 0.0) + np.maximum(self.x_lo - Xs, 0.0)
                score = (np.sum(gap ** 2, axis=1) + COST_WEIGHT * cost
                         + BOUND_WEIGHT * np.sum(over ** 2, axis=(1, 2)))
            score[~np.isfinite(score)] = np.inf
            elite = np.argsort(score)[:ELITE]
            if score[elite[0]] < best[0]:
                b = elite[0]
                best = (score[b], Xs[b], U[b], float(T[b]))
            finite = elite[np.isfinite(score[elite])]
            if len(finite) < 2:
                continue
            mu, sd = C[finite].mean(0), C[finite].std(0) + 1e-3
            log_T = np.log(T[finite])
            log_mu, log_sd = log_T.mean(), log_T.std() + 1e-3
        if best[1] is None:  # every rollout diverged: a rest guess at x0
            return np.tile(x0, (N, 1)), np.zeros((N - 1, nu)), float(np.sqrt(t_lo * t_hi))
        _, X, U, tf = best
        return X, U, tf
