"""Rollouts to Rerun ``.rrd`` files (rerun-sdk 0.41), opened with ``rerun FILE.rrd``.

Entity tree, one subtree per rollout (``<id>`` = the rollout's index, or a label you pass):

    summary                                   TextDocument: one row per rollout (static)
    rollouts/<id>/outcome                     TextDocument: success, reason, error, x0, x_f, tf
    rollouts/<id>/success                     Scalars (static): 1.0 success / 0.0 failure
    rollouts/<id>/final_error                 Scalars (static): the system's success error
    rollouts/<id>/world/<body>                Transform3D over time (the body's world pose)
    rollouts/<id>/world/<body>/<geom>         Boxes3D / Ellipsoids3D / Capsules3D / Cylinders3D
    rollouts/<id>/world/static/<geom>         world geoms (floor planes as thin boxes)
    rollouts/<id>/world/reference_path        LineStrips3D: the tracked point along the reference
    rollouts/<id>/world/actual_path           LineStrips3D: the tracked point as simulated
    rollouts/<id>/world/tracked_point         Points3D over time
    rollouts/<id>/plots/<state>/{actual,reference}      Scalars over time
    rollouts/<id>/plots/<control>/{applied,reference}   Scalars over time
    rollouts/<id>/plots/tracking_error        Scalars over time: ||x - x_ref||_2

The timeline is ``time`` (a duration, seconds from the rollout's start, at the control rate).
The tracked point is the centre of mass of the heaviest body. Bulk data goes through
``send_columns``; a blueprint (3D view of the first rollout, paths of all, state/control/error
plots of the first, the outcome texts, on the ``time`` timeline, the cameras framed on the paths)
is the file's default layout.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from optimal_control.files import atomic_path
from optimal_control.system import System
from tracking.rollout import RolloutResults

TIMELINE = "time"


def _time(seconds) -> np.ndarray:
    """Seconds as exact nanosecond durations (a float would round 4.1 s to 4.099999999 s)."""
    return np.round(np.asarray(seconds, dtype=float) * 1e9).astype(np.int64).astype(
        "timedelta64[ns]")


def _quat_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _quat_rotate(q_wxyz, v):
    w, x, y, z = q_wxyz
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return R @ np.asarray(v, dtype=float)


def _name(model, objtype, i, prefix):
    import mujoco

    n = mujoco.mj_id2name(model, objtype, i)
    return n if n else f"{prefix}{i}"


def _rgba(model, g):
    return (np.clip(model.geom_rgba[g], 0, 1) * 255).astype(np.uint8)


def geom_archetype(model, g):
    """The Rerun archetype of MuJoCo geom g in its body's frame, or None (meshes, hfields)."""
    import mujoco
    import rerun as rr

    t = int(model.geom_type[g])
    size, pos, quat = model.geom_size[g], model.geom_pos[g], model.geom_quat[g]
    q = rr.Quaternion(xyzw=_quat_xyzw(quat))
    col = [_rgba(model, g)]
    T = type("T", (), {k: int(getattr(mujoco.mjtGeom, k)) for k in (
        "mjGEOM_BOX", "mjGEOM_PLANE", "mjGEOM_SPHERE", "mjGEOM_ELLIPSOID", "mjGEOM_CAPSULE",
        "mjGEOM_CYLINDER")})
    if t == T.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], centers=[pos], quaternions=[q], colors=col,
                          fill_mode="solid")
    if t == T.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else 10.0
        hy = size[1] if size[1] > 0 else 10.0
        return rr.Boxes3D(half_sizes=[[hx, hy, 1e-3]], centers=[pos], quaternions=[q],
                          colors=col, fill_mode="solid")
    if t == T.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[pos], quaternions=[q],
                               colors=col, fill_mode="solid")
    if t == T.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], centers=[pos], quaternions=[q], colors=col,
                               fill_mode="solid")
    if t in (T.mjGEOM_CAPSULE, T.mjGEOM_CYLINDER):
        # MuJoCo: centred on pos along local z, half-length size[1]; Rerun: from the origin
        # along +z for ``length``
        start = pos - _quat_rotate(quat, [0.0, 0.0, size[1]])
        kind = rr.Capsules3D if t == T.mjGEOM_CAPSULE else rr.Cylinders3D
        if kind is rr.Capsules3D:
            return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[start],
                                 quaternions=[q], colors=col, fill_mode="solid")
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[pos],
                              quaternions=[q], colors=col, fill_mode="solid")
    return None


def body_poses(system: System, model, states: np.ndarray, controls: np.ndarray):
    """World poses of every body along a state series: xpos (T, nbody, 3), xquat (T, nbody, 4)
    and xipos (T, nbody, 3), from MuJoCo's kinematics of the mapped qpos."""
    import mujoco

    T = states.shape[0]
    u = np.zeros((T, system.nu))
    if controls is not None and len(controls):
        m = min(T, controls.shape[0])
        u[:m] = controls[:m]
        u[m:] = controls[m - 1]
    u = np.where(np.isfinite(u), u, 0.0)
    qpos, _ = system.mujoco.to_mujoco(states, u)
    qpos = np.asarray(qpos, dtype=float).reshape(T, model.nq)
    # one batch simulation per frame: kinematics of all frames in one call
    import mujoco.batch

    b = mujoco.batch.Batch(model, T, nthread=1)
    b.bind("qpos")[:] = qpos
    fields = [b.bind("xpos"), b.bind("xquat"), b.bind("xipos")]
    b.forward(stage=mujoco.mjtStage.mjSTAGE_POS)
    xpos, xquat, xipos = (np.array(f) for f in fields)
    return xpos, xquat, xipos


# the "paths" view lists its entities (blueprint filters support only a trailing /** wildcard)
MAX_PATHS_IN_VIEW = 500


# the cameras look along this direction (from behind, -y, and above)
VIEW_DIRECTION = np.array([-0.35, -1.0, 0.8]) / np.linalg.norm([-0.35, -1.0, 0.8])


def _eye(points, min_distance: float):
    """A camera on ``points``' bounding box, from ``VIEW_DIRECTION``."""
    import rerun.blueprint as rrb

    lo, hi = points.min(axis=0), points.max(axis=0)
    target = (lo + hi) / 2
    distance = max(1.1 * float(np.linalg.norm(hi - lo)), min_distance)
    return rrb.EyeControls3D(position=target + distance * VIEW_DIRECTION, look_target=target,
                             eye_up=[0.0, 0.0, 1.0])


def body_extent(model, b: int) -> float:
    """Radius of body b's geoms about the body's origin (m; 0 without geoms)."""
    g = np.flatnonzero(model.geom_bodyid == b)
    return float((np.linalg.norm(model.geom_pos[g], axis=1) + model.geom_rbound[g]).max()) \
        if len(g) else 0.0


def cameras(model, tracked: int, paths: Sequence[np.ndarray]):
    """Cameras of the two 3D views: on the end of the first path (the time cursor opens at the
    end), 10 body sizes away, and on every path's bounding box (not the floor's: that one is
    often far larger and leaves the vehicle a speck); None without a path."""
    paths = [q for q in paths if len(q)]
    if not paths:
        return None
    near = 10 * max(body_extent(model, tracked), 0.05)
    return {"rollout": _eye(paths[0][-1:], near), "paths": _eye(np.concatenate(paths), near)}


def blueprint(system: System, labels: Sequence[str], eyes: dict | None = None):
    """The default layout: 3D view and plots of the first rollout, the paths of all (up to
    ``MAX_PATHS_IN_VIEW``), the outcome texts; the timeline ``time``. ``eyes``: the cameras of
    the two 3D views (``cameras``; default: the viewer's)."""
    import rerun.blueprint as rrb

    if not labels:
        return rrb.Blueprint(rrb.TextDocumentView(origin="/summary", name="summary"))
    eyes = eyes or {}
    first = labels[0]
    base = f"/rollouts/{first}"
    plots = [rrb.TimeSeriesView(origin=f"{base}/plots/{name}", name=name)
             for name in list(system.state_names) + list(system.control_names)]
    plots.append(rrb.TimeSeriesView(origin=f"{base}/plots/tracking_error",
                                    name="tracking error"))
    # every rollout's paths, over the fixed world geoms (floor, obstacles) of the first one
    paths = [f"+ {base}/world/static/**"] + [
        f"+ /rollouts/{lab}/world/{what}" for lab in labels[:MAX_PATHS_IN_VIEW]
        for what in ("reference_path", "actual_path", "tracked_point")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin=f"{base}/world", name=f"rollout {first}",
                                  eye_controls=eyes.get("rollout")),
                rrb.Spatial3DView(origin="/rollouts", name="paths (blue: reference)",
                                  contents=paths, eye_controls=eyes.get("paths")),
            ),
            rrb.Grid(*plots),
            rrb.Tabs(
                rrb.TextDocumentView(origin=f"{base}/outcome", name="outcome"),
                rrb.TextDocumentView(origin="/summary", name="summary"),
            ),
            column_shares=[2, 3, 1.5],
        ),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=False,
    )


def log_rollouts(path: str | os.PathLike, system: System, results: RolloutResults,
                 ids: Sequence[int] | None = None, labels: Sequence[str] | None = None,
                 tracker=None, model=None, application_id: str = "trajmoe",
                 recording_id: str | None = None, workers: int = 2) -> str:
    """Write rollouts to an ``.rrd`` file; returns the path.

    Args:
        path: the ``.rrd`` file (written atomically: a temp file, then renamed).
        system: the System the rollouts ran on.
        results: from ``Tracker.rollout_batch``. Without time series (``record=False``) the
            selected rollouts are re-simulated with ``tracker`` (default: a Tracker with the
            results' settings) — identical, since rollouts are deterministic.
        ids: which rollouts (default all).
        labels: entity names of the selected rollouts (default their indices, zero-padded);
            a "/" nests them (``"snn/0042"`` logs under ``rollouts/snn/0042/``).
        model: the MjModel for the geometry (default ``system.model()``).
        recording_id: default derived from the file name (same inputs, same recording id).
    """
    import rerun as rr

    ids = np.arange(len(results)) if ids is None else np.asarray(ids, dtype=np.int64)
    sel = results.select(ids)
    if not sel.recorded and len(sel):
        if tracker is None:
            from tracking.rollout import Tracker

            st = results.settings
            tracker = Tracker(system, control_rate=1.0 / results.control_period,
                              settle_time=st.get("settle_time", 2.0), Q=st.get("Q"),
                              R=st.get("R"), Qf=st.get("Qf"),
                              interpolation=st.get("interpolation", "hermite"),
                              substeps=st.get("substeps", 2),
                              divergence_limit=st.get("divergence_limit", 1e3),
                              max_tf=st.get("max_tf"), model=model)
        sel = tracker.rollout_batch(sel.x0, sel.Z, workers=workers, record=True)
    model = system.model() if model is None else model
    width = max(3, len(str(int(ids.max())))) if len(ids) else 3
    if labels is None:
        labels = [f"{int(i):0{width}d}" for i in ids]
    # a "/" in a label nests (e.g. "snn/0042": rollouts/snn/0042/...); parts are escaped
    labels = ["/".join(rr.escape_entity_path_part(p) for p in str(s).split("/") if p)
              for s in labels]
    if len(labels) != len(ids):
        raise ValueError(f"{len(labels)} labels for {len(ids)} rollouts")
    if len(set(labels)) != len(labels):
        raise ValueError("rollout labels must be unique")

    path = os.fspath(path)
    rec = rr.RecordingStream(application_id,
                             recording_id=recording_id or f"trajmoe-{os.path.basename(path)}")
    tracked = tracked_body(model)
    poses = [_rollout_poses(system, model, sel, i) for i in range(len(sel))]
    eyes = cameras(model, tracked, [p[2][:, tracked] for p in poses[:MAX_PATHS_IN_VIEW] if p])
    with atomic_path(path) as tmp:
        rec.save(tmp, default_blueprint=blueprint(system, labels, eyes))
        try:
            _log_all(rec, system, model, sel, labels, poses, tracked)
            rec.flush()
        finally:
            rec.disconnect()
    return path


def tracked_body(model) -> int:
    """The body whose centre of mass the paths follow: the heaviest."""
    return int(np.argmax(model.body_mass[1:]) + 1) if model.nbody > 1 else 0


def _rollout_poses(system, model, res: RolloutResults, i: int):
    """(xpos, xquat, xipos) along rollout i's simulated states and the bodies' centres of mass
    along its reference (None without one); None when nothing was simulated."""
    n_act = int(np.isfinite(res.states[i]).all(axis=1).sum())
    if n_act == 0:
        return None
    xpos, xquat, xipos = body_poses(system, model, res.states[i, :n_act],
                                    res.controls[i, : max(n_act - 1, 0)])
    n_ref = int(np.isfinite(res.ref_states[i]).all(axis=1).sum())
    ripos = body_poses(system, model, res.ref_states[i, :n_ref],
                       res.ref_controls[i, : max(n_ref - 1, 0)])[2] if n_ref else None
    return xpos, xquat, xipos, ripos


def _log_all(rec, system, model, res: RolloutResults, labels, poses, tracked):
    import mujoco
    import rerun as rr

    rows = ["| rollout | success | reason | final error | tf |", "|---|---|---|---|---|"]
    for i, lab in enumerate(labels):
        rows.append(f"| {lab} | {bool(res.success[i])} | {res.reason[i]} | "
                    f"{res.error[i]:.4g} | {res.tf[i]:.3f} |")
    rec.log("summary", rr.TextDocument("\n".join(rows), media_type="text/markdown"),
            static=True)

    bodies = list(range(1, model.nbody))
    body_names = [rr.escape_entity_path_part(_name(model, mujoco.mjtObj.mjOBJ_BODY, b, "body"))
                  for b in range(model.nbody)]
    geoms_of = {b: [] for b in range(model.nbody)}
    for g in range(model.ngeom):
        geoms_of[int(model.geom_bodyid[g])].append(g)

    for i, lab in enumerate(labels):
        base = f"rollouts/{lab}"
        ok, reason = bool(res.success[i]), str(res.reason[i])
        fs = ", ".join(f"{n}={v:.4g}" for n, v in zip(system.state_names, res.final_state[i],
                                                       strict=True))
        x0 = ", ".join(f"{n}={v:.4g}" for n, v in zip(system.state_names, res.x0[i],
                                                       strict=True))
        text = (f"## rollout {lab}: {'SUCCESS' if ok else 'FAILURE'} ({reason})\n\n"
                f"- system: {system.name}\n- final error: {res.error[i]:.4g} "
                f"(tolerance {system.success_tolerance})\n- x0: {x0}\n- final state: {fs}\n"
                f"- tf (reference): {res.tf[i]:.4g} s; simulated {res.steps[i]} of "
                f"{res.horizon[i]} control periods of {res.control_period:.4g} s\n")
        if res.replans is not None and res.replans[i] >= 0:  # a replanning rollout
            text += (f"- re-solved {res.replans[i]} times from the simulated state "
                     f"({1e3 * res.plan_seconds[i]:.4g} ms of planning)\n")
        rec.log(f"{base}/outcome", rr.TextDocument(text, media_type="text/markdown"),
                static=True)
        rec.log(f"{base}/success", rr.Scalars(1.0 if ok else 0.0), static=True)
        rec.log(f"{base}/final_error", rr.Scalars(float(res.error[i])
                                                  if np.isfinite(res.error[i]) else -1.0),
                static=True)

        # geometry (static, in each body's frame) and world geoms
        for b in range(model.nbody):
            for g in geoms_of[b]:
                arch = geom_archetype(model, g)
                if arch is None:
                    continue
                gname = rr.escape_entity_path_part(_name(model, mujoco.mjtObj.mjOBJ_GEOM, g,
                                                         "geom"))
                where = f"{base}/world/static/{gname}" if b == 0 \
                    else f"{base}/world/{body_names[b]}/{gname}"
                rec.log(where, arch, static=True)

        if poses[i] is None:
            continue
        xpos, xquat, xipos, ripos = poses[i]
        n_act, n_ref = len(xpos), 0 if ripos is None else len(ripos)
        t = res.time[:n_act]
        xs = res.states[i, :n_act]
        times = [rr.TimeColumn(TIMELINE, duration=_time(t))]
        for b in bodies:
            rec.send_columns(
                f"{base}/world/{body_names[b]}", indexes=times,
                columns=rr.Transform3D.columns(translation=xpos[:, b],
                                               quaternion=_quat_xyzw(xquat[:, b])))
        rec.send_columns(f"{base}/world/tracked_point", indexes=times,
                         columns=rr.Points3D.columns(positions=xipos[:, tracked]))
        rec.log(f"{base}/world/actual_path",
                rr.LineStrips3D([xipos[:, tracked]], colors=[[40, 200, 60] if ok
                                                             else [230, 60, 40]]),
                static=True)
        if n_ref:
            rec.log(f"{base}/world/reference_path",
                    rr.LineStrips3D([ripos[:, tracked]], colors=[[90, 140, 255]]), static=True)

        # time series
        ref_times = [rr.TimeColumn(TIMELINE, duration=_time(res.time[:n_ref]))]
        for k, name in enumerate(system.state_names):
            p = f"{base}/plots/{rr.escape_entity_path_part(name)}"
            rec.send_columns(f"{p}/actual", indexes=times,
                             columns=rr.Scalars.columns(scalars=xs[:, k]))
            if n_ref:
                rec.send_columns(f"{p}/reference", indexes=ref_times,
                                 columns=rr.Scalars.columns(scalars=res.ref_states[i, :n_ref, k]))
        n_u = int(np.isfinite(res.controls[i]).all(axis=1).sum())
        n_ur = int(np.isfinite(res.ref_controls[i]).all(axis=1).sum())
        for k, name in enumerate(system.control_names):
            p = f"{base}/plots/{rr.escape_entity_path_part(name)}"
            if n_u:
                rec.send_columns(f"{p}/applied",
                                 indexes=[rr.TimeColumn(TIMELINE, duration=_time(res.time[:n_u]))],
                                 columns=rr.Scalars.columns(scalars=res.controls[i, :n_u, k]))
            if n_ur:
                rec.send_columns(f"{p}/reference",
                                 indexes=[rr.TimeColumn(TIMELINE, duration=_time(res.time[:n_ur]))],
                                 columns=rr.Scalars.columns(
                                     scalars=res.ref_controls[i, :n_ur, k]))
        rec.send_columns(f"{base}/plots/tracking_error", indexes=times,
                         columns=rr.Scalars.columns(scalars=res.tracking_error[i, :n_act]))
