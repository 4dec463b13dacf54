"""Rollouts logged to .rrd and read back with rr.chunk.RrdReader."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from references import solve_ocp  # noqa: E402

import tracking  # noqa: E402
from optimal_control.systems import pendulum, vehicle  # noqa: E402

rr = pytest.importorskip("rerun")


def _read(path):
    """{entity: {column: list of values}} and the file's blueprint stores."""
    reader = rr.chunk.RrdReader(path)
    out: dict = {}
    for chunk in reader.store().stream():
        batch = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out, reader.blueprints()


@pytest.fixture(scope="module")
def pend_results():
    s = pendulum.make_system()
    X0 = np.array([[0.3, 0.0], [0.3, 0.0], [0.3, 1e4]])
    Z = np.stack([solve_ocp(s, X0[0], 1)] * 3)
    Z[1, 3] = np.nan
    return s, tracking.Tracker(s).rollout_batch(X0, Z, record=True)


def test_pendulum_rrd_read_back(tmp_path, pend_results):
    s, res = pend_results
    path = tracking.log_rollouts(tmp_path / "p.rrd", s, res)
    assert os.path.exists(path) and not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
    ent, blueprints = _read(path)
    assert len(blueprints) == 1
    bp: dict = {}
    reader = rr.chunk.RrdReader(path)
    for chunk in reader.store(store=blueprints[0]).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:  # components, not the chunk's time columns
                bp.setdefault(name, []).extend(v for v in batch.column(name).to_pylist() if v)
    origins = {v[0] for v in bp["ViewBlueprint:space_origin"]}
    assert {"/rollouts/000/world", "/rollouts/000/plots/theta", "/summary"} <= origins
    # opens on the rollouts' timeline (on the default log_time every plot would be empty)
    assert [v[0] for v in bp["TimePanelBlueprint:timeline"]] == ["time"]
    base = "/rollouts/000"
    # the first 3D view looks at where the first rollout ends (where the time cursor opens)
    end = np.ravel(ent[f"{base}/world/tracked_point"]["Points3D:positions"][-1])
    targets = np.array([np.ravel(v) for v in bp["EyeControls3D:look_target"]])
    assert len(targets) == 2 and np.abs(targets - end).max(axis=1).min() < 1e-6
    n = int(res.steps[0]) + 1
    # 3D bodies: geometry (static) and poses over time
    assert "Capsules3D:lengths" in ent[f"{base}/world/pole/rod"]
    assert "Ellipsoids3D:half_sizes" in ent[f"{base}/world/pole/bob"]
    assert "Boxes3D:half_sizes" in ent[f"{base}/world/static/floor"]
    pose = ent[f"{base}/world/pole"]
    assert len(pose["time"]) == n and len(pose["Transform3D:quaternion"]) == n
    # reference vs actual, as paths and series
    assert f"{base}/world/reference_path" in ent and f"{base}/world/actual_path" in ent
    theta = ent[f"{base}/plots/theta/actual"]["Scalars:scalars"]
    np.testing.assert_allclose(np.ravel(theta), res.states[0, :n, 0])
    ref = ent[f"{base}/plots/theta/reference"]["Scalars:scalars"]
    np.testing.assert_allclose(np.ravel(ref), res.ref_states[0, :n, 0])
    torque = ent[f"{base}/plots/torque/applied"]["Scalars:scalars"]
    assert len(torque) == n - 1
    np.testing.assert_allclose(np.ravel(torque), res.controls[0, : n - 1, 0])
    err = ent[f"{base}/plots/tracking_error"]["Scalars:scalars"]
    np.testing.assert_allclose(np.ravel(err), res.tracking_error[0, :n])
    times = ent[f"{base}/plots/theta/actual"]["time"]
    assert times[1].total_seconds() == pytest.approx(0.02)
    # outcomes
    assert np.ravel(ent[f"{base}/success"]["Scalars:scalars"]).tolist() == [1.0]
    assert np.ravel(ent["/rollouts/001/success"]["Scalars:scalars"]).tolist() == [0.0]
    assert "invalid-reference" in ent["/rollouts/001/outcome"]["TextDocument:text"][0][0]
    assert "diverged" in ent["/rollouts/002/outcome"]["TextDocument:text"][0][0]
    summary = ent["/summary"]["TextDocument:text"][0][0]
    assert summary.count("\n| ") == 3 and "| 000 | True | ok |" in summary


def test_labels_subset_and_resimulation(tmp_path):
    s = vehicle.make_system()
    X0, Z = tracking.random_reference(s, 3, seed=1, tf=(2.0, 2.5))
    tr = tracking.Tracker(s, settle_time=0.5)
    res = tr.rollout_batch(X0, Z)                       # no time series: re-simulated
    path = tracking.log_rollouts(tmp_path / "v.rrd", s, res, ids=[2, 0],
                                 labels=["car-a", "m/car b"], tracker=tr)
    ent, _ = _read(path)
    assert "/rollouts/car-a/world/car" in ent and "/rollouts/m/car\\ b/world/car/chassis" in ent
    assert not any(e.startswith("/rollouts/0") for e in ent)
    rec = tr.rollout_batch(X0[[2]], Z[[2]], record=True)
    n = int(rec.steps[0]) + 1
    xs = np.ravel(ent["/rollouts/car-a/plots/x/actual"]["Scalars:scalars"])
    np.testing.assert_array_equal(xs, rec.states[0, :n, 0])
    tr_xy = np.array(ent["/rollouts/car-a/world/car"]["Transform3D:translation"])[:, 0]
    np.testing.assert_allclose(tr_xy[:, :2], rec.states[0, :n, :2], atol=1e-5)
