"""References for tracking: trajectory vectors Z sampled on the controller's time grid.

A trajectory vector holds N knot states at t_k = k tf / (N - 1), the N - 1 controls held over
each interval (zero-order, as in the OCP's transcription) and tf. On a controller period dt the
reference is

- states: cubic Hermite between knots, with the knot slopes from the planning model under the
  interval's control (``interpolation="hermite"``), or linear (``"linear"``);
- controls: the time average of the piecewise-constant OCP control over [t_j, t_j + dt] (the
  zero-order hold that best matches it when knots and control periods do not line up);
- after tf: the equilibrium (x_e, u_e) nearest to the final knot (see ``nearest_equilibrium``).

Everything is batched over rollouts: ``X (n, N, nx)``, ``U (n, N-1, nu)``, ``tf (n,)``.
"""

from __future__ import annotations

import numpy as np

from optimal_control.system import System

# a reference whose entries exceed this (in any unit) is not a trajectory but garbage
ABSURD = 1e6


def check_references(system: System, Z: np.ndarray, max_tf: float) -> np.ndarray:
    """Boolean (n,): which trajectory vectors are usable (finite, tf in (0, max_tf], sane)."""
    Z = np.atleast_2d(np.asarray(Z, dtype=float))
    finite = np.isfinite(Z).all(axis=1)
    tf = Z[:, -1]
    with np.errstate(invalid="ignore"):
        ok = finite & (tf > 0) & (tf <= max_tf) & (np.abs(Z) < ABSURD).all(axis=1)
    return ok


def align_angles(system: System, x0: np.ndarray, x_ref0: np.ndarray) -> np.ndarray:
    """Shift the angle entries of x0 by multiples of 2 pi to lie within pi of the reference's
    first state (the same physical state; the feedback error stays consistent with the
    continuous, unwrapped reference)."""
    x0 = np.array(x0, dtype=float, copy=True)
    for i in system.angle_states:
        d = x0[:, i] - x_ref0[:, i]
        with np.errstate(invalid="ignore"):
            x0[:, i] -= 2 * np.pi * np.round(d / (2 * np.pi))
    return x0


def nearest_equilibrium(model, x: np.ndarray, u: np.ndarray, u_lower, u_upper,
                        iterations: int = 4, control_cost: float = 1e-8):
    """The equilibrium (f(x_e, u_e) = 0) nearest to (x, u), batched: Gauss-Newton with a
    minimum-norm step, a squared move of a control costing ``control_cost`` x a state's, so that
    controls move before states (pendulum: u_e = sin(theta_f), omega_e = 0; vehicle: v_e = 0).
    Controls are clipped to their bounds; where no equilibrium exists the result is the
    least-squares point."""
    nx, nu = x.shape[1], u.shape[1]
    xe, ue = x.copy(), u.copy()
    w = np.concatenate([np.ones(nx), np.full(nu, 1.0 / np.sqrt(control_cost))])
    for _ in range(iterations):
        fval, A, B = model.continuous(xe, ue)
        J = np.concatenate([A, B], axis=2) * w[None, None, :]          # J W (n, nx, nx+nu)
        # minimum-norm step of J W dz' = -f, dz = W dz'
        dz = -np.einsum("nij,nj->ni", np.linalg.pinv(J, rcond=1e-9), fval) * w[None, :]
        xe = xe + dz[:, :nx]
        ue = np.clip(ue + dz[:, nx:], u_lower, u_upper)
    return xe, ue


def sample_reference(system: System, model, Z: np.ndarray, dt: float, n_steps: np.ndarray,
                     settle_state: np.ndarray, settle_control: np.ndarray,
                     interpolation: str = "hermite"):
    """Reference states (n, J+1, nx) at t_j = j dt and controls (n, J, nu) over [t_j, t_j+dt],
    J = max(n_steps); beyond tf both are the settle equilibrium."""
    X, U, tf = system.unpack(Z)
    n, N, nx = X.shape
    nu = U.shape[2]
    J = int(n_steps.max()) if n else 0
    t = np.arange(J + 1) * dt                                              # (J+1,)
    h = tf / (N - 1)                                                       # (n,)
    s = t[None, :] / h[:, None]                                            # (n, J+1)
    k = np.clip(np.floor(s).astype(np.int64), 0, N - 2)
    tau = np.clip(s - k, 0.0, 1.0)
    rows = np.arange(n)[:, None]
    x0, x1 = X[rows, k], X[rows, k + 1]                                    # (n, J+1, nx)
    if interpolation == "hermite":
        # slopes at both ends of each interval under that interval's control
        xa = X[:, :-1].reshape(-1, nx)
        xb = X[:, 1:].reshape(-1, nx)
        uu = U.reshape(-1, nu)
        fa = model.xdot(xa, uu).reshape(n, N - 1, nx)
        fb = model.xdot(xb, uu).reshape(n, N - 1, nx)
        m0, m1 = fa[rows, k] * h[:, None, None], fb[rows, k] * h[:, None, None]
        t1 = tau[..., None]
        t2, t3 = t1 * t1, t1 * t1 * t1
        xr = ((2 * t3 - 3 * t2 + 1) * x0 + (t3 - 2 * t2 + t1) * m0
              + (-2 * t3 + 3 * t2) * x1 + (t3 - t2) * m1)
    elif interpolation == "linear":
        xr = x0 + tau[..., None] * (x1 - x0)
    else:
        raise ValueError(f"interpolation must be 'hermite' or 'linear', got {interpolation!r}")
    after = t[None, :] > tf[:, None] + 1e-12
    xr = np.where(after[..., None], settle_state[:, None, :], xr)

    # controls: average of the piecewise-constant control over each period, via its integral
    C_knots = np.concatenate([np.zeros((n, 1, nu)), np.cumsum(U * h[:, None, None], axis=1)],
                             axis=1)                                      # (n, N, nu)

    def integral(tt):                                                      # tt (n, J+1)
        ss = tt / h[:, None]
        kk = np.clip(np.floor(ss).astype(np.int64), 0, N - 2)
        inside = C_knots[rows, kk] + (tt - kk * h[:, None])[..., None] * U[rows, kk]
        beyond = C_knots[:, -1][:, None, :] + np.maximum(tt - tf[:, None], 0)[..., None] \
            * settle_control[:, None, :]
        return np.where((tt > tf[:, None])[..., None], beyond, inside)

    Cj = integral(np.broadcast_to(t[None, :], (n, J + 1)))
    ur = (Cj[:, 1:] - Cj[:, :-1]) / dt
    return xr, ur


def shift_reference(system: System, Z: np.ndarray, elapsed, x_now: np.ndarray) -> np.ndarray:
    """The rest of each trajectory vector after ``elapsed`` (n,) seconds, from the state
    ``x_now`` (n, nx): N knots over [elapsed, tf] (states interpolated linearly, each interval's
    control the one in force at its middle), tf - elapsed the new final time. A warm start of
    a re-solve from where the rollout is."""
    X, U, tf = system.unpack(np.atleast_2d(Z))
    n, N, _ = X.shape
    elapsed = np.broadcast_to(np.asarray(elapsed, dtype=float), (n,))
    rest = tf - elapsed
    h = tf / (N - 1)
    rows = np.arange(n)[:, None]
    t = elapsed[:, None] + rest[:, None] * np.linspace(0.0, 1.0, N)[None, :]
    s = t / h[:, None]
    k = np.clip(np.floor(s).astype(np.int64), 0, N - 2)
    tau = np.clip(s - k, 0.0, 1.0)[..., None]
    Xs = X[rows, k] + tau * (X[rows, k + 1] - X[rows, k])
    Xs[:, 0] = x_now
    mid = elapsed[:, None] + rest[:, None] * (np.arange(N - 1) + 0.5)[None, :] / (N - 1)
    km = np.clip(np.floor(mid / h[:, None]).astype(np.int64), 0, N - 2)
    return system.pack(Xs, U[rows, km], rest)


# -- references from the planning model (for tests and benchmarks) -------------------------------
def integrate_reference(system: System, x0: np.ndarray, U: np.ndarray, tf, substeps: int = 8):
    """Trajectory vectors of the planning model: knots from x0 (n, nx) under the piecewise-
    constant controls U (n, N-1, nu) over [0, tf] (RK4, ``substeps`` per interval)."""
    from tracking.lqr import PlanningModel

    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    U = np.asarray(U, dtype=float).reshape(x0.shape[0], system.n_knots - 1, system.nu)
    tf = np.broadcast_to(np.asarray(tf, dtype=float), (x0.shape[0],))
    N = system.n_knots
    h = tf / (N - 1) / substeps
    model = PlanningModel(system, 1.0)
    X = np.empty((x0.shape[0], N, system.nx))
    X[:, 0] = x = x0
    for k in range(N - 1):
        u = U[:, k]
        for _ in range(substeps):
            k1 = model.xdot(x, u)
            k2 = model.xdot(x + h[:, None] / 2 * k1, u)
            k3 = model.xdot(x + h[:, None] / 2 * k2, u)
            k4 = model.xdot(x + h[:, None] * k3, u)
            x = x + h[:, None] / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X[:, k + 1] = x
    return system.pack(X, U, tf)


def random_reference(system: System, n: int, seed: int = 0, tf=(3.0, 6.0), amplitude=0.5):
    """n feasible references of the planning model: seeded initial states from the system's
    validation box, smooth random controls (a few sines, ``amplitude`` x the bounds) and tf
    uniform in ``tf``. Returns (X0 (n, nx), Z (n, m))."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    x0 = lo + rng.random((n, system.nx)) * (hi - lo)
    T = rng.uniform(tf[0], tf[1], n)
    N = system.n_knots
    s = (np.arange(N - 1) + 0.5) / (N - 1)
    ulo, uhi = np.asarray(system.ocp.u_lower), np.asarray(system.ocp.u_upper)
    mid, half = (ulo + uhi) / 2, (uhi - ulo) / 2
    U = np.zeros((n, N - 1, system.nu))
    for f in range(1, 4):
        a = rng.normal(size=(n, 1, system.nu)) / f
        ph = rng.uniform(0, 2 * np.pi, (n, 1, system.nu))
        U += a * np.sin(2 * np.pi * f * s[None, :, None] + ph)
    U = mid + amplitude * half * np.tanh(U)
    return x0, integrate_reference(system, x0, U, T)
