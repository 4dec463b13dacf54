"""Planning dynamics derived from a compiled MuJoCo model: xdot = f(x, u), no hand-written ODE.

The state is x = (qpos, qvel) and the control u = ctrl, for models of hinge and slide joints
with joint-transmission actuators. The equations are MuJoCo's smooth dynamics with constraints
inactive:

    M(q) qacc = qfrc_actuator + qfrc_passive - c(q, qvel) - dV/dq

built from the ``MjModel`` fields (the compiler has resolved defaults, includes and geom
inertias). M comes from the composite-rigid-body algorithm over one frame per joint, c from the
Christoffel symbols of M (one CasADi Jacobian of M), V is the gravitational potential, and
qacc from a symbolic L'DL factorisation of M (MuJoCo's order: leaves first). Why not the
articulated-body algorithm or Newton-Euler: for the few-joint systems planned here these give
the smallest expressions (IPOPT's cost is evaluating them and their derivatives): composite
masses stay numbers, velocity terms that cancel in exact arithmetic cancel in the graph, and a
leaf's constant inertia stays a constant. On the cart-pole the derived f(x, u) has 30 CasADi
instructions, the hand-written closed form 33 (bench/derived_dynamics.py times IPOPT on both).

What it does not reproduce it refuses (``UnsupportedModel``, one message listing every feature
and where it is). Rules:

- Contacts: a pair of geoms that MuJoCo's collision filter would test (contype/conaffinity,
  not in one welded body, not parent and child, not excluded; or an explicit ``<pair>``) is
  refused unless the model disables contacts (``<option><flag contact="disable"/>``, or
  ``constraint``) or the caller passes ``contacts="ignore"`` (the system author states that
  those geoms never touch in the planning regime; MuJoCo still simulates them).
- Joint limits are not refused: ``joint_limit_bounds`` turns them into state bounds of the OCP
  (the range shrunk by the joint's margin, where MuJoCo's limit force starts), so a planned
  trajectory never reaches them.
- Control clamping: the model does not clamp ctrl to ``ctrlrange``; the OCP's control bounds
  must lie inside it (``System`` checks), so MuJoCo's clamp never acts on a planned control.
  Force ranges (actuator ``forcerange``, joint ``actuatorfrcrange``) are applied exactly, with
  min/max.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from optimal_control.errors import SystemDefinitionError

_CONTACTS = ("refuse", "ignore")


class UnsupportedModel(SystemDefinitionError):
    """The model has features the derived dynamics cannot reproduce; ``features`` lists them."""

    def __init__(self, model_name: str, features: list[str]):
        self.features = features
        super().__init__(f"MJCF model {model_name!r}: the derived planning dynamics cannot "
                         f"reproduce: {'; '.join(features)}")


@dataclass(frozen=True)
class MjcfDynamics:
    """``System(dynamics=MjcfDynamics(...))``: derive the planning model from the MJCF.
    ``dynamics="mjcf"`` (or leaving dynamics out) is ``MjcfDynamics()``.

    ``contacts``: ``"refuse"`` (default) refuses a model with geoms that can collide;
    ``"ignore"`` plans as if they never touch.
    """

    contacts: str = "refuse"

    def __post_init__(self):
        if self.contacts not in _CONTACTS:
            raise SystemDefinitionError(
                f"MjcfDynamics(contacts=...) must be one of {_CONTACTS}, got {self.contacts!r}")


def _name(model, objtype: str, i: int) -> str:
    import mujoco

    name = mujoco.mj_id2name(model, getattr(mujoco.mjtObj, f"mjOBJ_{objtype.upper()}"), int(i))
    return f"{objtype} {name!r}" if name else f"{objtype} #{int(i)}"


def _flag(model, bit: str) -> bool:
    import mujoco

    return bool(model.opt.disableflags & int(getattr(mujoco.mjtDisableBit, f"mjDSBL_{bit}")))


def contact_pairs(model) -> list[tuple[int, int]]:
    """Geom pairs MuJoCo's collision filter would test (ignoring distance): explicit
    ``<pair>``s, and geoms of different welded bodies, not parent and child (unless the
    ``filterparent`` flag is off), not excluded, whose contype/conaffinity bits match."""
    weld = model.body_weldid
    weld_parent = weld[model.body_parentid[weld]]
    filter_parent = not _flag(model, "FILTERPARENT")
    excluded = {tuple(sorted(divmod(int(s), 1 << 16))) for s in model.exclude_signature}
    pairs = [(int(a), int(b)) for a, b in zip(model.pair_geom1, model.pair_geom2, strict=True)]
    ct, ca_ = model.geom_contype, model.geom_conaffinity
    for g1 in range(model.ngeom):
        for g2 in range(g1 + 1, model.ngeom):
            if not (ct[g1] & ca_[g2] or ct[g2] & ca_[g1]):
                continue
            b1, b2 = model.geom_bodyid[g1], model.geom_bodyid[g2]
            w1, w2 = weld[b1], weld[b2]
            if w1 == w2:
                continue
            if filter_parent and w1 != 0 and w2 != 0 and (w1 == weld_parent[w2]
                                                          or w2 == weld_parent[w1]):
                continue
            if tuple(sorted((int(b1), int(b2)))) in excluded:
                continue
            pairs.append((g1, g2))
    return pairs


def unsupported_features(model, *, contacts: str = "refuse") -> list[str]:
    """Every feature of ``model`` the derived dynamics cannot reproduce, with where it is."""
    import mujoco

    out: list[str] = []
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    for j in range(model.njnt):
        if model.jnt_type[j] not in (hinge, slide):
            kind = mujoco.mjtJoint(model.jnt_type[j]).name[len("mjJNT_"):].lower()
            out.append(f"{kind} joint on {_name(model, 'body', model.jnt_bodyid[j])}")
    if model.nv == 0:
        out.append("no hinge or slide joint")
    if out:  # the per-dof checks below assume one dof per joint
        return out
    constraints_off = _flag(model, "CONSTRAINT")
    per_joint = (
        ("frictionloss", model.dof_frictionloss,
         constraints_off or _flag(model, "FRICTIONLOSS")),
        ("polynomial damping", np.abs(model.dof_dampingpoly).sum(axis=1), False),
        ("polynomial stiffness", np.abs(model.jnt_stiffnesspoly).sum(axis=1), False),
        ("spring yield (plasticity)", model.jnt_springyield, False),
    )
    for what, values, disabled in per_joint:
        for j in np.flatnonzero(np.asarray(values) != 0) if not disabled else ():
            out.append(f"{what} on {_name(model, 'joint', j)}")
    for b in np.flatnonzero(model.body_gravcomp != 0):
        out.append(f"gravcomp on {_name(model, 'body', b)}")
    if model.opt.density > 0 or model.opt.viscosity > 0:
        out.append(f"fluid forces (option density={model.opt.density:g}, "
                   f"viscosity={model.opt.viscosity:g})")
    for t in range(model.ntendon):
        out.append(f"{_name(model, 'tendon', t)}")
    if not (constraints_off or _flag(model, "EQUALITY")):
        for e in range(model.neq):
            out.append(f"{_name(model, 'equality', e)} constraint")
    if model.opt.disableactuator:
        out.append(f"disabled actuator groups (option actuatorgroupdisable, "
                   f"bits {model.opt.disableactuator})")
    joint_trn = int(mujoco.mjtTrn.mjTRN_JOINT)
    gains = (int(mujoco.mjtGain.mjGAIN_FIXED), int(mujoco.mjtGain.mjGAIN_AFFINE))
    biases = (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE))
    for a in range(model.nu):
        where = _name(model, "actuator", a)
        if model.actuator_trntype[a] != joint_trn:
            kind = mujoco.mjtTrn(model.actuator_trntype[a]).name[len("mjTRN_"):].lower()
            out.append(f"{kind} transmission of {where}")
        if model.actuator_dyntype[a] != int(mujoco.mjtDyn.mjDYN_NONE):
            kind = mujoco.mjtDyn(model.actuator_dyntype[a]).name[len("mjDYN_"):].lower()
            out.append(f"activation dynamics ({kind}) of {where}")
        if model.actuator_gaintype[a] not in gains:
            kind = mujoco.mjtGain(model.actuator_gaintype[a]).name[len("mjGAIN_"):].lower()
            out.append(f"{kind} gain of {where}")
        if model.actuator_biastype[a] not in biases:
            kind = mujoco.mjtBias(model.actuator_biastype[a]).name[len("mjBIAS_"):].lower()
            out.append(f"{kind} bias of {where}")
        if model.actuator_ctrlnum[a] != 1 or model.actuator_ctrladr[a] != a:
            out.append(f"{model.actuator_ctrlnum[a]} controls of {where}")
        for what in ("damping", "armature", "delay"):
            if np.any(getattr(model, f"actuator_{what}")[a] != 0):
                out.append(f"actuator {what} of {where}")
    if contacts == "refuse" and not (constraints_off or _flag(model, "CONTACT")):
        for g1, g2 in contact_pairs(model):
            out.append(f"possible contact between {_name(model, 'geom', g1)} and "
                       f"{_name(model, 'geom', g2)} (disable contacts in the MJCF or pass "
                       "contacts='ignore' if they never touch)")
    return out


def check_supported(model, *, contacts: str = "refuse") -> None:
    """Raise ``UnsupportedModel`` listing every unsupported feature (nothing when supported)."""
    features = unsupported_features(model, contacts=contacts)
    if features:
        raise UnsupportedModel(_model_name(model), features)


def _model_name(model) -> str:
    import mujoco

    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MODEL, 0) or "unnamed"


def joint_limit_bounds(model) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) per qpos from the limited joints' ranges shrunk by their margins (where
    MuJoCo's limit force starts); +-inf for unlimited joints or when limits are disabled."""
    lower, upper = np.full(model.nq, -np.inf), np.full(model.nq, np.inf)
    if _flag(model, "CONSTRAINT") or _flag(model, "LIMIT"):
        return lower, upper
    for j in np.flatnonzero(model.jnt_limited):
        i = model.jnt_qposadr[j]
        lower[i] = model.jnt_range[j, 0] + model.jnt_margin[j]
        upper[i] = model.jnt_range[j, 1] - model.jnt_margin[j]
    return lower, upper


def _quat_mat(q) -> np.ndarray:
    import mujoco

    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, dtype=float))
    return out.reshape(3, 3)


def _rotation(axis: np.ndarray, angle):
    """Rotation by ``angle`` about the unit ``axis``, a a' + (I - a a') cos + [a]x sin, built
    entry by entry so that zero and unit terms vanish from the expression (CasADi)."""
    import casadi as ca

    c, s = ca.cos(angle), ca.sin(angle)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    aa = np.outer(axis, axis)
    out = ca.SX.zeros(3, 3)
    for i in range(3):
        for j in range(3):
            out[i, j] = aa[i, j] + (float(i == j) - aa[i, j]) * c + k[i, j] * s
    return out


def _cross(v):
    """The 3x3 matrix of v x (CasADi)."""
    import casadi as ca

    return ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]),
                      ca.horzcat(-v[1], v[0], 0))


@dataclass
class _Frame:
    """One dof's joint frame: origin on the joint's anchor, axes those of its body once the
    joint has moved; ``E`` (axes, columns) and ``r`` (origin) in the parent frame's coordinates,
    ``S`` the motion subspace (angular, linear). The bodies riding on the frame (fixed in it)
    are summed in ``mass``, ``moment`` (sum of m c) and ``inertia`` (about the origin)."""

    parent: int  # the parent dof's frame, -1 for the world
    E: object
    r: object
    S: np.ndarray
    mass: float = 0.0
    moment: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


def _joint_frames(model, q) -> list[_Frame]:
    """One frame per dof, in dof order (parents first), with the MuJoCo kinematics: a body's
    frame is placed by body_pos/body_quat in its parent's, then each of its joints in turn
    rotates it about (hinge) or slides it along (slide) its axis through jnt_pos, by
    q - qpos0. Each body is held as (frame, origin, axes) in its last joint's frame."""
    import casadi as ca
    import mujoco

    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    frames: list[_Frame] = []
    # per body: (frame index, body origin, body axes) in that frame's coordinates
    place = [(-1, np.zeros(3), np.eye(3))] + [None] * (model.nbody - 1)
    for b in range(1, model.nbody):
        frame, origin, axes = place[model.body_parentid[b]]
        origin = origin + axes @ model.body_pos[b]
        axes = axes @ _quat_mat(model.body_quat[b])
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            i, axis, anchor = model.jnt_qposadr[j], model.jnt_axis[j], model.jnt_pos[j]
            dq = q[i] - model.qpos0[i]
            r = ca.SX(origin + axes @ anchor)
            if model.jnt_type[j] == hinge:
                E, S = ca.SX(axes) @ _rotation(axis, dq), np.concatenate([axis, np.zeros(3)])
            else:
                E, S = ca.SX(axes), np.concatenate([np.zeros(3), axis])
                r = r + ca.SX(axes @ axis) * dq
            assert model.jnt_dofadr[j] == len(frames)  # one dof per joint, in tree order
            frames.append(_Frame(frame, E, r, S))
            frame, origin, axes = len(frames) - 1, -np.asarray(anchor, dtype=float), np.eye(3)
        place[b] = (frame, origin, axes)
        if frame >= 0:  # bodies welded to the world do not move
            f, m = frames[frame], float(model.body_mass[b])
            com = origin + axes @ model.body_ipos[b]
            R = axes @ _quat_mat(model.body_iquat[b])
            f.mass += m
            f.moment = f.moment + m * com
            f.inertia = f.inertia + R @ np.diag(model.body_inertia[b]) @ R.T + m * (
                com @ com * np.eye(3) - np.outer(com, com))
    return frames


def _crba(frames: list[_Frame], nv: int):
    """The joint-space mass matrix by the composite-rigid-body algorithm. A composite inertia
    is carried as (mass, first moment, inertia about the origin): moved to the parent frame,
    its mass stays a number, which keeps sin^2 + cos^2 out of the expressions."""
    import casadi as ca

    mass = [f.mass for f in frames]
    moment = [ca.SX(f.moment) for f in frames]
    inertia = [ca.SX(f.inertia) for f in frames]
    for k in reversed(range(nv)):
        p = frames[k].parent
        if p >= 0:
            E, r = frames[k].E, frames[k].r
            h = E @ moment[k]
            rx, hx = _cross(r), _cross(h)
            inertia[p] += E @ inertia[k] @ E.T - rx @ hx - hx @ rx - mass[k] * (rx @ rx)
            moment[p] += h + mass[k] * r
            mass[p] += mass[k]

    def apply(k, S):  # composite spatial inertia of frame k times the motion S
        w, v = ca.DM(S[:3]), ca.DM(S[3:])
        return (inertia[k] @ w + ca.cross(moment[k], v), mass[k] * v - ca.cross(moment[k], w))

    M = ca.SX.zeros(nv, nv)
    for k in range(nv):
        n, f = apply(k, frames[k].S)
        M[k, k] = _dot(frames[k].S, n, f)
        j = k
        while frames[j].parent >= 0:  # the force moved to each ancestor's frame
            E, r = frames[j].E, frames[j].r
            f = E @ f
            n = E @ n + ca.cross(r, f)
            j = frames[j].parent
            M[k, j] = M[j, k] = _dot(frames[j].S, n, f)
    return M


def _dot(S, n, f):
    import casadi as ca

    return ca.dot(ca.DM(S[:3]), n) + ca.dot(ca.DM(S[3:]), f)


def _potential(frames: list[_Frame], gravity):
    """Gravitational potential -sum m g . com over the moving bodies (world frame poses)."""
    import casadi as ca

    R, p = [None] * len(frames), [None] * len(frames)
    V = 0
    g = ca.DM(np.asarray(gravity, dtype=float))
    for k, f in enumerate(frames):
        if f.parent < 0:
            R[k], p[k] = f.E, f.r
        else:
            R[k], p[k] = R[f.parent] @ f.E, p[f.parent] + R[f.parent] @ f.r
        if f.mass:
            V -= ca.dot(g, f.mass * p[k] + R[k] @ ca.DM(f.moment))
    return V


def _coriolis(M, q, qd):
    """c_i = sum_jk Gamma_ijk qd_j qd_k by the Christoffel symbols of M, collected per
    monomial qd_j qd_k (j <= k) from one Jacobian of M's entries, so that terms equal in
    exact arithmetic cancel in the expression (the velocity terms of a cart under a pole)."""
    import casadi as ca

    n = M.shape[0]
    index = {(i, j): r for r, (i, j) in enumerate((i, j) for i in range(n) for j in range(i, n))}
    dM = ca.jacobian(ca.vertcat(*[M[i, j] for (i, j) in index]), q)

    def d(i, j, k):  # dM_ij / dq_k
        return dM[index[min(i, j), max(i, j)], k]

    c = ca.SX.zeros(n)
    for i in range(n):
        for j in range(n):
            for k in range(j, n):
                coef = (d(i, j, k) + d(i, k, j) - d(j, k, i) if j < k
                        else d(i, j, j) - d(j, j, i) / 2)
                if not coef.is_zero():
                    c[i] += coef * qd[j] * qd[k]
    return c


def _solve_spd(M, b):
    """x = M^-1 b for the symbolic mass matrix by M = L' D L (L unit lower triangular),
    factored from the last dof up as MuJoCo's mj_factorM: no fill-in on a kinematic tree and
    one division per dof, where a leaf's constant inertia becomes a constant."""
    import casadi as ca

    n = M.shape[0]
    A = [[M[i, j] for j in range(n)] for i in range(n)]
    D = [None] * n
    for k in reversed(range(n)):
        D[k] = A[k][k]
        for i in range(k):
            A[k][i] = A[k][i] / D[k]  # L[k, i]
        for i in range(k):
            for j in range(i + 1):
                A[i][j] = A[i][j] - A[k][i] * A[k][j] * D[k]
    y = [b[i] for i in range(n)]
    for i in reversed(range(n)):  # L' y = b
        for k in range(i + 1, n):
            y[i] = y[i] - A[k][i] * y[k]
    x = [None] * n
    for i in range(n):  # L x = y / D
        x[i] = y[i] / D[i]
        for k in range(i):
            x[i] = x[i] - A[i][k] * x[k]
    return ca.vertcat(*x)


def dynamics_from_mjcf(model, *, contacts: str = "refuse", name: str = "mjcf_f"):
    """The CasADi Function ``f(x, u) -> xdot`` of a compiled ``mujoco.MjModel``: x = (qpos,
    qvel) (nq = nv, hinge and slide joints), u = ctrl. Refuses (``UnsupportedModel``) what it
    cannot reproduce; see the module docstring for the rules."""
    import casadi as ca
    import mujoco

    check_supported(model, contacts=contacts)
    nq, nv = model.nq, model.nv
    x, u = ca.SX.sym("state", nq + nv), ca.SX.sym("control", model.nu)
    q, qd = x[:nq], x[nq:]

    # Lagrange: M(q) qacc + c(q, qd) + dV/dq = tau
    frames = _joint_frames(model, q)
    gravity = np.zeros(3) if _flag(model, "GRAVITY") else np.asarray(model.opt.gravity)
    M = _crba(frames, nv) + ca.diag(ca.DM(model.dof_armature))
    bias = _coriolis(M, q, qd) + ca.gradient(_potential(frames, gravity), q)

    # passive forces
    tau = ca.SX.zeros(nv)
    for j in range(model.njnt):
        i, d = model.jnt_qposadr[j], model.jnt_dofadr[j]
        if not _flag(model, "SPRING"):
            tau[d] -= model.jnt_stiffness[j] * (q[i] - model.qpos_spring[i])
        if not _flag(model, "DAMPER"):
            tau[d] -= model.dof_damping[d] * qd[d]

    # actuators on joints: force = gain * ctrl + bias, clamped to forcerange; qfrc = gear force
    if not _flag(model, "ACTUATION"):
        affine = int(mujoco.mjtGain.mjGAIN_AFFINE), int(mujoco.mjtBias.mjBIAS_AFFINE)
        qfrc_act = ca.SX.zeros(nv)
        for a in range(model.nu):
            j = model.actuator_trnid[a, 0]
            i, d = model.jnt_qposadr[j], model.jnt_dofadr[j]
            gear = float(model.actuator_gear[a, 0])
            length, velocity = gear * q[i], gear * qd[d]
            g, bp = model.actuator_gainprm[a], model.actuator_biasprm[a]
            gain = g[0] + (g[1] * length + g[2] * velocity
                           if model.actuator_gaintype[a] == affine[0] else 0)
            force = gain * u[a]
            if model.actuator_biastype[a] == affine[1]:
                force += bp[0] + bp[1] * length + bp[2] * velocity
            if model.actuator_forcelimited[a]:
                lo, hi = model.actuator_forcerange[a]
                force = ca.fmin(ca.fmax(force, lo), hi)
            qfrc_act[d] += gear * force
        for j in np.flatnonzero(model.jnt_actfrclimited):
            d = model.jnt_dofadr[j]
            lo, hi = model.jnt_actfrcrange[j]
            qfrc_act[d] = ca.fmin(ca.fmax(qfrc_act[d], lo), hi)
        tau += qfrc_act

    qacc = _solve_spd(M, tau - bias)
    return ca.Function(name, [x, u], [ca.vertcat(qd, qacc)], ["state", "control"], ["state_rate"],
                       {"cse": True})
