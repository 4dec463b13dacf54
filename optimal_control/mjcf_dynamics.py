"""Planning dynamics derived from a compiled MuJoCo model: xdot = f(x, u), no hand-written ODE.

The state is x = (qpos, qvel) and the control u = ctrl, for models of hinge and slide joints
with joint-transmission actuators. The equations are MuJoCo's smooth dynamics with constraints
inactive:

    M(q) qacc = qfrc_actuator + qfrc_passive - c(q, qvel)

built from the ``MjModel`` fields (the compiler has resolved defaults, includes and geom
inertias). M is assembled from the body Jacobians (M = sum_b J_b' diag(m_b, I_b) J_b, plus
armature) and c by Newton-Euler on the same Jacobians (the velocity-product accelerations
come from CasADi's forward-mode derivative, ``jtimes``), then ``ca.solve`` (QR). For the
few-joint systems planned here a composite-inertia solve gives a smaller expression graph than
an articulated-body pass and is simpler to check; both are O(nv^3) or less at nv <= 10.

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

from dataclasses import dataclass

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
    """Rodrigues: rotation by ``angle`` about the unit ``axis`` (CasADi)."""
    import casadi as ca

    k = ca.DM([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return ca.DM.eye(3) + ca.sin(angle) * k + (1 - ca.cos(angle)) * (k @ k)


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
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)

    # kinematics, as mj_kinematics: body frames, each joint rotating or sliding in turn
    rot = [ca.SX.eye(3)] * model.nbody
    pos = [ca.SX.zeros(3)] * model.nbody
    dofs: list[list[int]] = [[] for _ in range(model.nbody)]  # ancestor dofs of each body
    axis_w, anchor_w = [None] * nv, [None] * nv
    for b in range(1, model.nbody):
        p = model.body_parentid[b]
        R = rot[p] @ ca.DM(_quat_mat(model.body_quat[b]))
        xpos = pos[p] + rot[p] @ ca.DM(model.body_pos[b])
        dofs[b] = list(dofs[p])
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            i, d = model.jnt_qposadr[j], model.jnt_dofadr[j]
            axis = model.jnt_axis[j]
            axis_w[d] = R @ ca.DM(axis)
            anchor_w[d] = xpos + R @ ca.DM(model.jnt_pos[j])
            dq = q[i] - model.qpos0[i]
            if model.jnt_type[j] == hinge:
                R = R @ _rotation(axis, dq)
                xpos = anchor_w[d] - R @ ca.DM(model.jnt_pos[j])
            else:
                xpos = xpos + axis_w[d] * dq
            dofs[b].append(d)
        rot[b], pos[b] = R, xpos

    # mass matrix and Newton-Euler bias from each body's centre-of-mass Jacobians
    gravity = np.zeros(3) if _flag(model, "GRAVITY") else np.asarray(model.opt.gravity)
    M = ca.SX(np.diag(model.dof_armature))
    bias = ca.SX.zeros(nv)
    for b in range(1, model.nbody):
        if model.body_mass[b] == 0 and not np.any(model.body_inertia[b]):
            continue
        R_i = rot[b] @ ca.DM(_quat_mat(model.body_iquat[b]))
        com = pos[b] + rot[b] @ ca.DM(model.body_ipos[b])
        Jp, Jr = ca.SX.zeros(3, nv), ca.SX.zeros(3, nv)
        for d in dofs[b]:
            if model.jnt_type[model.dof_jntid[d]] == hinge:
                Jp[:, d] = ca.cross(axis_w[d], com - anchor_w[d])
                Jr[:, d] = axis_w[d]
            else:
                Jp[:, d] = axis_w[d]
        inertia = R_i @ ca.diag(ca.DM(model.body_inertia[b])) @ R_i.T
        mass = float(model.body_mass[b])
        M += mass * (Jp.T @ Jp) + Jr.T @ inertia @ Jr
        v, w = Jp @ qd, Jr @ qd
        a_bias, alpha_bias = ca.jtimes(v, q, qd), ca.jtimes(w, q, qd)
        bias += Jp.T @ (mass * (a_bias - gravity)) + Jr.T @ (
            inertia @ alpha_bias + ca.cross(w, inertia @ w))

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

    qacc = ca.solve(M, tau - bias)
    return ca.Function(name, [x, u], [ca.vertcat(qd, qacc)], ["state", "control"], ["state_rate"])
