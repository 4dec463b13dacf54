"""A minimal CasADi Opti solve of a System's OCP (multiple shooting, RK4): exact-enough
references for the tracking tests (no dataset or solver package needed)."""

import numpy as np


def solve_ocp(system, x0, goal_index, guess=None):
    """Solve the system's OCP from x0 toward goal ``goal_index``; returns Z (m,) or None."""
    import casadi as ca

    o = system.ocp
    N, nx, nu = o.n_knots, system.nx, system.nu
    f = system.dynamics_function()
    goal = o.goals[goal_index]
    opti = ca.Opti()
    X = opti.variable(nx, N)
    U = opti.variable(nu, N - 1)
    tf = opti.variable()
    h = tf / (N - 1)
    W = np.diag(o.control_weights)
    cost = o.time_weight * tf
    for k in range(N - 1):
        x, u = X[:, k], U[:, k]
        hs = h / o.substeps
        for _ in range(o.substeps):
            k1 = f(x, u)
            k2 = f(x + hs / 2 * k1, u)
            k3 = f(x + hs / 2 * k2, u)
            k4 = f(x + hs * k3, u)
            x = x + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        opti.subject_to(X[:, k + 1] == x)
        cost = cost + h * ca.mtimes([U[:, k].T, W, U[:, k]])
        opti.subject_to(opti.bounded(np.array(o.u_lower), U[:, k], np.array(o.u_upper)))
    for i in range(nx):
        if np.isfinite(o.x_lower[i]) or np.isfinite(o.x_upper[i]):
            opti.subject_to(opti.bounded(o.x_lower[i], X[i, :], o.x_upper[i]))
    opti.subject_to(X[:, 0] == np.asarray(x0))
    for i, t in enumerate(goal.target):
        if t is not None:
            opti.subject_to(X[i, -1] == t)
    opti.subject_to(opti.bounded(o.tf_bounds[0], tf, o.tf_bounds[1]))
    opti.minimize(cost)
    Xg, Ug, tg = o.initial_guess(np.asarray(x0), goal, guess or o.guesses[0], N)
    opti.set_initial(X, Xg.T)
    opti.set_initial(U, Ug.T)
    opti.set_initial(tf, tg)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": 500,
                                                  "sb": "yes"})
    try:
        sol = opti.solve()
    except RuntimeError:
        return None
    Xs = np.atleast_2d(sol.value(X)).reshape(nx, N).T
    Us = np.atleast_2d(sol.value(U)).reshape(nu, N - 1).T
    return system.pack(Xs, Us, float(sol.value(tf)))
