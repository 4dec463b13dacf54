"""The planning model discretised at the control period, and the batched TVLQR backward pass.

MuJoCo's ``mjd_transitionFD`` refuses the RK4 integrator (the pendulum's), so the controller
linearises the system's CasADi model instead: x+ = F(x, u), RK4 with ``substeps`` steps over
one control period under a zero-order hold of u. That works for every System.
"""

from __future__ import annotations

import numpy as np

from optimal_control.system import System, rk4


class PlanningModel:
    """Numeric, batched evaluations of a System's CasADi dynamics.

    - ``xdot(x (M, nx), u (M, nu)) -> (M, nx)``
    - ``continuous(x, u) -> (f, A_c, B_c)`` with the Jacobians of f
    - ``discrete(x, u) -> (x_next, A, B)`` of the RK4 discretisation over ``dt``
    """

    def __init__(self, system: System, dt: float, substeps: int = 2, threads: int = 1):
        import casadi as ca

        self.system, self.dt, self.substeps = system, float(dt), int(substeps)
        self.threads = max(1, int(threads))
        f = system.dynamics_function()
        x = ca.SX.sym("state", system.nx)
        u = ca.SX.sym("u", system.nu)
        h = self.dt / self.substeps
        xn = rk4(f, x, u, h, self.substeps)
        fx = f(x, u)
        d = ca.densify
        self._funs = {
            "f": ca.Function("f", [x, u], [d(fx)]),
            "fc": ca.Function("fc", [x, u], [d(fx), d(ca.jacobian(fx, x)), d(ca.jacobian(fx, u))]),
            "fd": ca.Function("fd", [x, u], [d(xn), d(ca.jacobian(xn, x)), d(ca.jacobian(xn, u))]),
        }
        self._buffers: dict = {}

    # evaluations go through fixed-size maps (built once) and CasADi's zero-copy buffers
    BLOCK = 4096

    def _buffer(self, name, block):
        key = (name, block)
        if key not in self._buffers:
            fun = self._funs[name]
            fm = fun.map(block, "thread", self.threads) if self.threads > 1 and block > 64 \
                else fun.map(block, "serial")
            nx, nu = self.system.nx, self.system.nu
            args = [np.zeros((block, nx)), np.zeros((block, nu))]
            # a dense (r, c) output block is column-major: rows of (block, c, r) in C order
            res = [np.zeros((block,) + shape[::-1]) for shape in self._shapes(name)]
            buf, trigger = fm.buffer()
            for i, a in enumerate(args):
                buf.set_arg(i, memoryview(a))
            for i, r in enumerate(res):
                buf.set_res(i, memoryview(r))
            self._buffers[key] = (fm, buf, trigger, args, res)
        return self._buffers[key]

    def _call(self, name, x, u):
        x = np.atleast_2d(np.asarray(x, dtype=float))
        u = np.atleast_2d(np.asarray(u, dtype=float))
        M = x.shape[0]
        shapes = self._shapes(name)
        out = [np.empty((M,) + shape) for shape in shapes]
        start = 0
        while start < M:
            block = self.BLOCK if M - start >= self.BLOCK else min(self.BLOCK, _pow2(M - start))
            stop = min(M, start + block)
            _, _, trigger, args, res = self._buffer(name, block)
            m = stop - start
            args[0][:m] = x[start:stop]
            args[1][:m] = u[start:stop]
            if m < block:
                args[0][m:] = 0.0
                args[1][m:] = 0.0
            trigger()
            for o, r, shape in zip(out, res, shapes, strict=True):
                o[start:stop] = r[:m].transpose(0, 2, 1) if len(shape) == 2 else r[:m]
            start = stop
        return out

    def _shapes(self, name):
        nx, nu = self.system.nx, self.system.nu
        if name == "f":
            return [(nx,)]
        return [(nx,), (nx, nx), (nx, nu)]

    def xdot(self, x, u):
        return self._call("f", x, u)[0]

    def continuous(self, x, u):
        return tuple(self._call("fc", x, u))

    def discrete(self, x, u):
        return tuple(self._call("fd", x, u))


def _pow2(m: int) -> int:
    return 1 << max(0, int(m - 1).bit_length())


def riccati(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, Qf: np.ndarray,
            n_steps: np.ndarray) -> np.ndarray:
    """Finite-horizon discrete Riccati backward pass, batched over rollouts.

    A (n, J, nx, nx), B (n, J, nx, nu); rollout i uses steps 0 .. n_steps[i]-1 and the terminal
    cost Qf at step n_steps[i]. Returns the gains K (n, J, nu, nx) of u = u_ref - K (x - x_ref)
    (zero beyond a rollout's horizon).
    """
    n, J, nx, nu = B.shape[0], B.shape[1], B.shape[2], B.shape[3]
    K = np.zeros((n, J, nu, nx))
    P = np.broadcast_to(Qf, (n, nx, nx)).copy()
    for j in range(J - 1, -1, -1):
        a, b = A[:, j], B[:, j]
        bt_p = np.matmul(b.transpose(0, 2, 1), P)                       # (n, nu, nx)
        S = R[None] + np.matmul(bt_p, b)
        k = np.linalg.solve(S, np.matmul(bt_p, a))                     # (n, nu, nx)
        Pn = Q[None] + np.matmul(np.matmul(a.transpose(0, 2, 1), P), a - np.matmul(b, k))
        Pn = 0.5 * (Pn + Pn.transpose(0, 2, 1))
        live = j < n_steps
        K[live, j] = k[live]
        P = np.where(live[:, None, None], Pn, Qf[None])
    return K
