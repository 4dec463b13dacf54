"""Dataset generation and storage: determinism, resume after kill -9, checksums, CLI, Ray."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from optimal_control import load_dataset
from optimal_control.dataset import DatasetError
from optimal_control.generate import generate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N, SEED, SHARD = 48, 11, 8


def _gen(out, **kw):
    kw.setdefault("progress", False)
    return generate("pendulum", out, n=N, seed=SEED, shard_size=SHARD, **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _gen(tmp_path_factory.mktemp("ref") / "ds", workers=1)


def _shard_digests(ds):
    return [s["sha256"] for s in ds.manifest["shards"]]


def test_reference_is_complete(reference):
    ds = reference
    assert len(ds) == N and ds.P.shape == (N, 2) and ds.Z.shape == (N, 75)
    assert ds.converged.all()
    assert set(np.unique(ds.label)) <= {0, 1, 2}
    np.testing.assert_array_equal(ds.label, ds.system.classes(ds.Z))
    np.testing.assert_allclose(ds.tf, ds.Z[:, -1])
    assert ds.meta["start_status"].shape == (N, 3)
    assert ds.meta["start_time"].shape == (N, 3)
    m = ds.manifest
    assert m["settings_hash"] == ds.system.settings_hash() and m["seed"] == SEED
    assert m["counts"]["samples"] == N and len(m["shards"]) == N // SHARD
    assert not os.path.exists(os.path.join(ds.directory, ".work"))
    # the parameters are the system's own
    np.testing.assert_array_equal(ds.P, ds.system.parameters("train", N, SEED))


def test_same_seed_same_bytes_any_worker_count(reference, tmp_path):
    ds = _gen(tmp_path / "two", workers=2)
    assert _shard_digests(ds) == _shard_digests(reference)
    assert ds.manifest_hash == reference.manifest_hash
    np.testing.assert_array_equal(ds.Z, reference.Z)


def test_rerun_of_a_complete_dataset_is_a_no_op(reference):
    before = os.path.getmtime(os.path.join(reference.directory, "manifest.json"))
    ds = _gen(reference.directory)
    assert ds.manifest_hash == reference.manifest_hash
    assert os.path.getmtime(os.path.join(reference.directory, "manifest.json")) == before


def test_kill_9_three_times_then_resume_equals_uninterrupted(reference, tmp_path):
    out = tmp_path / "killed"
    code = (f"from optimal_control.generate import generate\n"
            f"generate('pendulum', {str(out)!r}, n={N}, seed={SEED}, shard_size={SHARD}, "
            f"workers=2, progress=False)\n")
    env = {**os.environ, "PYTHONPATH": ROOT}
    rng = random.Random(1234)

    def shards_written():
        return sum(len(f) for _, _, f in os.walk(out)) if out.exists() else 0

    kills = 0
    for _ in range(3):
        # kill at a random moment after the run has made new progress (whatever the machine's
        # speed), so every kill lands mid-run
        before = shards_written()
        proc = subprocess.Popen([sys.executable, "-c", code], env=env, start_new_session=True)
        deadline = time.monotonic() + 120
        while proc.poll() is None and shards_written() <= before and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.3))
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, mid-write or not
            kills += 1
        proc.wait()
    assert kills >= 2
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    ds = load_dataset(out)
    assert _shard_digests(ds) == _shard_digests(reference)
    np.testing.assert_array_equal(ds.Z, reference.Z)
    np.testing.assert_array_equal(ds.meta["index"], np.arange(N))


def test_corrupted_shard_is_named(reference, tmp_path):
    import shutil

    d = tmp_path / "bad"
    shutil.copytree(reference.directory, d)
    shard = d / "shard-00002.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="shard-00002.parquet is corrupted"):
        load_dataset(d)
    os.unlink(shard)
    with pytest.raises(DatasetError, match="shard-00002.parquet is missing"):
        load_dataset(d)


def test_settings_mismatch_is_an_error(reference, tmp_path):
    import shutil

    d = tmp_path / "other"
    shutil.copytree(reference.directory, d)
    m = json.loads((d / "manifest.json").read_text())
    m["settings_parts"]["ocp"] = "0" * 16
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"\(OCP settings changed\)"):
        load_dataset(d)


def _cli(argv):
    from eval.cli import main

    return main(argv)


def test_cli_info(reference, capsys):
    assert _cli(["dataset", "info", str(reference.directory), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["samples"] == N and info["converged"] == N
    assert abs(sum(info["class_shares"]) - 1) < 1e-9
    assert _cli(["dataset", "info", str(reference.directory)]) == 0
    assert "tf" in capsys.readouterr().out
    assert _cli(["dataset", "info", str(reference.directory), "--json", "--audit", "3"]) == 0
    audit = json.loads(capsys.readouterr().out)["audit"]
    assert audit["checked"] == 3 and audit["optimal"] == 3


def test_audit_finds_planted_dearer_samples_alike_on_one_and_two_workers(reference):
    import copy

    from optimal_control.solve import audit

    ds = copy.copy(reference)
    ds.meta = {**reference.meta, "cost": reference.meta["cost"].copy()}
    ds.meta["cost"][[2, 7]] *= 1.01  # stored solutions now look 1% dearer than a re-solve
    serial = audit(ds, np.arange(12), k=8)
    assert serial["cheaper"] == [2, 7] and serial["optimal"] == 10
    assert audit(ds, np.arange(12), k=8, workers=2, chunk=5) == serial


@pytest.mark.parametrize("argv,needle", [
    (["generate", "no-such-system", "--out", "{tmp}/x"], "unknown system"),
    (["generate", "pendulum", "--out", "{tmp}/x", "--n", "0"], "--n"),
    (["generate", "pendulum", "--out", "{tmp}/x", "--workers", "0"], "--workers"),
    (["generate", "pendulum", "--out", "{tmp}/x", "--address", "1.2.3.4:1"], "--address"),
    (["generate", "pendulum", "--out", "{ref}", "--n", "5"], "different dataset"),
    (["generate", "pendulum", "--out", "{tmp}/junk", "--n", "5"], "not a trajmoe dataset"),
    (["dataset", "info", "{tmp}/nowhere"], "does not exist"),
    (["dataset", "info", "{tmp}"], "not a complete trajmoe dataset"),
])
def test_cli_errors_exit_2(reference, tmp_path, capsys, argv, needle):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file.txt").write_text("x")
    argv = [a.format(tmp=tmp_path, ref=reference.directory) for a in argv]
    assert _cli(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_ray_backend_equals_local(reference, tmp_path):
    pytest.importorskip("ray")
    ds = _gen(tmp_path / "ray", workers=2, backend="ray")
    assert _shard_digests(ds) == _shard_digests(reference)
    assert ds.manifest["backend"] == "ray"


def test_cold_subset_then_fill_is_deterministic_and_converges(tmp_path):
    a = generate("pendulum", tmp_path / "a", split="validation", n=40, seed=2, shard_size=8,
                 cold_fraction=0.25, workers=1, progress=False)
    b = generate("pendulum", tmp_path / "b", split="validation", n=40, seed=2, shard_size=8,
                 cold_fraction=0.25, workers=2, progress=False)
    assert _shard_digests(a) == _shard_digests(b)
    assert a.converged.all()
    assert a.manifest["counts"]["cold_samples"] == 10
    assert a.manifest["phases"][:2] == ["cold", "fill"]
    tried = (a.meta["start_status"] != "not_tried").all(axis=1)
    assert tried.sum() == 10
    # filled samples came from a warm solve (or their own cold fallback)
    assert np.all((a.meta["source_neighbour"][~tried] >= 0) | (a.meta["start"][~tried] >= 0))
    info = a.info()
    assert info["cold_samples"] == 10 and info["best_from_fill"] > 0


def test_fill_in_waves_starts_each_warm_solve_from_nearer(tmp_path):
    kw = dict(split="validation", n=60, seed=4, shard_size=8, cold_fraction=0.1, max_sweeps=0,
              progress=False)
    waves = generate("pendulum", tmp_path / "w1", fill="waves", workers=1, **kw)
    assert _shard_digests(waves) == _shard_digests(
        generate("pendulum", tmp_path / "w2", fill="waves", workers=2, **kw))
    nearest = generate("pendulum", tmp_path / "n", workers=1, **kw)
    assert waves.converged.all() and waves.manifest["generator"]["fill"] == "waves"
    assert "fill" not in nearest.manifest["generator"]
    phases = waves.manifest["phases"]
    n_fill = phases.count("fill")
    assert n_fill >= 2 and len(waves.manifest["fill"]["waves"]) == n_fill
    phase, src = waves.meta["source_phase"], waves.meta["source_neighbour"]
    filled = np.flatnonzero(src >= 0)
    assert len(filled) > 0
    assert np.all(phase[src[filled]] < phase[filled])  # from a sample of an earlier wave

    def mean_distance(ds):
        lo, hi = (np.asarray(b) for b in (ds.system.sampling.lower, ds.system.sampling.upper))
        i = np.flatnonzero(ds.meta["source_neighbour"] >= 0)
        d = (ds.P[i] - ds.P[ds.meta["source_neighbour"][i]]) / (hi - lo)
        return np.linalg.norm(d, axis=1).mean()

    assert mean_distance(waves) < 0.8 * mean_distance(nearest)


def test_first_sweep_skips_the_fills_starts_and_finds_the_same(tmp_path, monkeypatch):
    from optimal_control import generate as gen_mod

    kw = dict(split="validation", n=48, seed=5, shard_size=8, cold_fraction=0.15, fill="waves",
              workers=1, progress=False)
    skip = generate("pendulum", tmp_path / "skip", **kw)
    monkeypatch.setattr(gen_mod._Plan, "fill_starts", lambda self, *a: {})
    every = generate("pendulum", tmp_path / "every", **kw)
    for key in ("z", "cost", "label", "source_phase", "source_neighbour"):
        np.testing.assert_array_equal(skip.meta[key] if key != "z" else skip.Z,
                                      every.meta[key] if key != "z" else every.Z)
    first = [m["sweeps"][0]["solves_this_session"] for m in (skip.manifest, every.manifest)]
    assert 0 < first[0] < first[1]


def test_per_class_limit_saves_solves_and_stays_optimal(tmp_path):
    from optimal_control.solve import audit

    kw = dict(split="validation", n=40, seed=3, shard_size=8, cold_fraction=0.25, workers=1,
              progress=False)
    one = generate("pendulum", tmp_path / "one", per_class=1, **kw)
    every = generate("pendulum", tmp_path / "all", per_class=0, **kw)
    assert one.manifest["generator"]["per_class"] == 1
    assert "per_class" not in every.manifest["generator"]
    assert one.manifest["counts"]["warm_solves"] < every.manifest["counts"]["warm_solves"]
    assert one.converged.all()
    assert audit(one, k=8)["fraction"] >= 0.95


def test_two_generators_on_one_directory_is_an_error(tmp_path):
    import fcntl

    work = tmp_path / "ds" / ".work"
    work.mkdir(parents=True)
    (work / "run.json").write_text(json.dumps({
        "system": "pendulum", "split": "train", "n": 5, "seed": 0,
        "settings_hash": "x", "generator": {}}))
    with open(work / "lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(DatasetError, match="another `trajmoe generate` is writing"):
            generate("pendulum", tmp_path / "ds", n=5, progress=False)


def test_recheck_cold_starts_the_named_classes_and_sweeps_on(tmp_path):
    # the pendulum's starts are guesses of its classes 0, 1, 2, in that order
    kw = dict(split="validation", n=120, seed=3, shard_size=20, cold_fraction=0.05,
              fill="waves", per_class=1, workers=1, progress=False)
    base = generate("pendulum", tmp_path / "base", **kw)
    rc = generate("pendulum", tmp_path / "rc", recheck=(1, 2), **kw)
    phases = rc.manifest["phases"]
    k = phases.index("recheck")
    assert phases[:k] == base.manifest["phases"]
    assert phases[k + 1:] == ["sweep"] * (len(phases) - k - 1)
    assert rc.manifest["generator"]["recheck"] == [1, 2]
    assert "recheck" not in base.manifest["generator"]
    # the state before the recheck is the run without it: its labels say who is rechecked
    subset = (base.meta["start_status"] != "not_tried").all(axis=1)
    rechecked = np.isin(base.meta["label"], (1, 2)) & ~subset
    tried = rc.meta["start_status"] != "not_tried"
    assert rechecked.any() and (~rechecked & ~subset).any()
    np.testing.assert_array_equal(tried[~subset], np.stack(
        [np.zeros_like(rechecked), rechecked, rechecked], axis=1)[~subset])
    info = rc.info()["recheck"]
    assert info["improved"] > 0 and len(phases) > k + 1  # the sweeps went on from there
    assert np.all(rc.meta["cost"] <= base.meta["cost"])
    assert (rc.meta["cost"] < base.meta["cost"]).sum() >= info["improved"]
    assert info["best_from_recheck"] == (rc.meta["source_phase"] == k).sum() > 0


def test_smooth_classes_are_swept_only_from_other_classes():
    from optimal_control.solve import sweep_pairs

    rng = np.random.default_rng(0)
    n = 200
    labels = rng.integers(0, 3, n)
    nbrs = np.stack([rng.permutation(np.delete(np.arange(n), i))[:8] for i in range(n)])
    state = {"changed": rng.random(n) < 0.7, "converged": rng.random(n) < 0.95}
    rows = np.arange(n)
    every = set(zip(*sweep_pairs(state, nbrs, rows, labels, 1), strict=True))
    some = set(zip(*sweep_pairs(state, nbrs, rows, labels, 1, smooth=(0,)), strict=True))
    dropped = every - some
    assert some <= every and dropped
    # exactly the same-class candidates of class-0 samples go
    assert dropped == {(i, j) for i, j in every if labels[i] == 0 and labels[j] == 0}


def test_a_run_stopped_in_its_recheck_resumes_to_the_same_data(tmp_path, monkeypatch):
    from optimal_control import solve as solve_mod

    class Stop(Exception):
        pass

    kw = dict(split="validation", n=120, seed=3, shard_size=20, cold_fraction=0.05,
              fill="waves", per_class=1, workers=1, recheck=(1, 2), progress=False)
    whole = generate("pendulum", tmp_path / "whole", **kw)
    real, done = solve_mod.run_task, []

    def stopping(task):
        if task.get("kind") == "recheck":
            if len(done) == 2:
                raise Stop  # the process dies with two of the recheck's shards written
            done.append(task["indices"][0])
        return real(task)

    monkeypatch.setattr(solve_mod, "run_task", stopping)
    try:
        generate("pendulum", tmp_path / "cut", **kw)
    except Stop:
        pass
    assert len(done) == 2 and not (tmp_path / "cut" / "manifest.json").exists()
    monkeypatch.setattr(solve_mod, "run_task", real)
    again = generate("pendulum", tmp_path / "cut", **kw)
    assert _shard_digests(again) == _shard_digests(whole)
    assert again.manifest["phases"] == whole.manifest["phases"]
    assert again.manifest["recheck"]["improved"] == whole.manifest["recheck"]["improved"]


def test_atomic_writers_rename_into_place_and_leave_nothing_on_failure(tmp_path):
    from optimal_control.files import (
        atomic_path,
        atomic_write_bytes,
        atomic_write_json,
        atomic_write_text,
    )

    atomic_write_json(tmp_path / "a" / "x.json", {"b": 1, "a": [2]})
    assert (tmp_path / "a" / "x.json").read_text() == '{\n "a": [\n  2\n ],\n "b": 1\n}\n'
    atomic_write_text(tmp_path / "t.md", "é\n")
    assert (tmp_path / "t.md").read_text(encoding="utf-8") == "é\n"
    atomic_write_bytes(tmp_path / "t.md", b"new")  # replaces
    assert (tmp_path / "t.md").read_bytes() == b"new"
    # the umask's permissions, not mkstemp's 0600
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "t.md").stat().st_mode & 0o777 == 0o666 & ~umask
    with atomic_path(tmp_path / "r.npz") as tmp:
        assert tmp.endswith("r.npz") and not os.path.exists(tmp)
        np.savez(tmp, x=np.arange(3))
    np.testing.assert_array_equal(np.load(tmp_path / "r.npz")["x"], np.arange(3))
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "torn.bin") as tmp:
        open(tmp, "wb").write(b"half")
        raise RuntimeError("killed")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "r.npz", "t.md", "x.json"]


def test_manifest_versions_keep_their_packages(reference):
    assert set(reference.manifest["versions"]) == {
        "python", "trajmoe", "casadi", "mujoco", "numpy", "scipy", "pyarrow", "scikit-learn"}


INF_HINGE = (
    "import dataclasses\n"
    "import casadi as ca\n"
    "from tests.minimal_system import make_system as _make\n"
    "def make_system():\n"
    "    return dataclasses.replace(_make(), name='infhinge', dynamics=lambda x, u: "
    "ca.vertcat(x[1], u[0] + ca.if_else(x[0] < -0.3, ca.inf, 0)), _cache={})\n")


def test_inf_warnings_are_counted_not_printed(tmp_path, capfd):
    """Dynamics that are +inf for q < -0.3: CasADi's "Inf detected" warnings (written by its
    C++ core to file descriptor 2) are counted beside the NaN ones, in the manifest and in
    ``dataset info``, and none reaches stderr."""
    from eval.cmd_data import format_info

    plugin = tmp_path / "infhinge.py"
    plugin.write_text(INF_HINGE)
    ds = generate(str(plugin), tmp_path / "ds", split="validation", n=6, max_sweeps=0,
                  jit=False, progress=False)
    err = capfd.readouterr().err
    assert "Inf detected" not in err and "NaN detected" not in err
    counts = ds.manifest["counts"]
    assert counts["inf_warnings"] > 0 and counts["nan_warnings"] == 0
    text = format_info(ds.info())
    assert f"Inf        {counts['inf_warnings']} CasADi 'Inf detected' warnings" in text
    assert "NaN  " not in text


def test_eval_warnings_are_counted_by_kind_and_other_lines_pass(capfd):
    import casadi as ca

    from optimal_control.solve import counted_eval_warnings

    x = ca.SX.sym("x")
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 3}
    inf = ca.nlpsol("inf", "ipopt", {"x": x, "f": (x - 1) ** 2, "g": 1 / x}, opts)
    nan = ca.nlpsol("nan", "ipopt", {"x": x, "f": ca.sqrt(x)}, opts)
    with counted_eval_warnings() as count:
        inf(x0=0.0, lbg=-10, ubg=10)
        nan(x0=-1.0)
        os.write(2, b"an unrelated line\n")
    assert count["inf"] > 0 and count["nan"] > 0
    err = capfd.readouterr().err
    assert "detected" not in err and "an unrelated line\n" in err
    # manifests made before Inf warnings were counted: no Inf line
    from eval.cmd_data import format_info

    assert "Inf " not in format_info({**_INFO, "nan_warnings": 3, "inf_warnings": None})


_INFO = {"directory": "d", "system": "s", "split": "train", "seed": 0, "settings_hash": "h",
         "manifest_hash": "c", "samples": 1, "converged": 1, "converged_fraction": 1.0,
         "failures_by_status": {}, "class_counts": [1], "class_shares": [1.0], "tf_mean": 1.0,
         "tf_std": 0.0, "tf_min": 1.0, "tf_max": 1.0, "cost_mean": 1.0, "sweeps": [],
         "best_from_sweep": 0, "wall_time_s": 1.0}


def test_a_different_dataset_is_refused_naming_what_differs(reference, tmp_path, capsys):
    # settings that differ, each with its value here and there; the automatic shard size
    # (which follows from n and the workers) is left out
    assert _cli(["generate", "pendulum", "--out", str(reference.directory), "--n", "5",
                 "--seed", str(SEED), "--max-sweeps", "2", "--per-class", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert (f"already holds a different dataset (pendulum train n={N} seed={SEED}): "
            f"n is 5 here, {N} there; max_sweeps is 2 here, 6 there; per_class is 1 here, "
            f"0 there; choose another --out") in err
    # an unfinished run of another request, likewise
    work = tmp_path / "ds" / ".work"
    work.mkdir(parents=True)
    (work / "run.json").write_text(json.dumps({**reference.manifest, "seed": SEED + 1}))
    with pytest.raises(DatasetError, match=rf"unfinished run of something else \(pendulum "
                       rf"train n={N} seed={SEED + 1}\): seed is {SEED} here, {SEED + 1} "
                       rf"there; rerun that command"):
        _gen(tmp_path / "ds")


def test_shard_size_gives_small_sets_every_worker():
    from optimal_control.generate import default_shard_size

    assert [default_shard_size(n, 2) for n in (1, 12, 20, 30)] == [1, 6, 10, 15]
    # large sets keep the size of n alone
    for n, workers in ((40, 2), (1281, 2), (1000, 16), (20000, 2), (120009, 64)):
        assert default_shard_size(n, workers) == default_shard_size(n) == int(
            min(500, max(16, -(-n // 24))))


def test_small_set_on_two_workers_same_data_and_kept_layout(tmp_path, monkeypatch):
    """n = 12 on 2 workers: two shards (one per worker), the same per-sample data as one shard
    on 1 worker; a rerun or a resume on another worker count keeps the recorded layout."""
    from optimal_control import solve as solve_mod

    kw = dict(split="validation", n=12, seed=2, cold_fraction=0.5, progress=False)
    two = generate("pendulum", tmp_path / "two", workers=2, **kw)
    one = generate("pendulum", tmp_path / "one", workers=1, **kw)
    assert [s["rows"] for s in two.manifest["shards"]] == [6, 6]
    assert [s["rows"] for s in one.manifest["shards"]] == [12]
    for key in ("z", "cost", "label", "source_phase", "source_neighbour", "n_warm"):
        np.testing.assert_array_equal(two.meta[key] if key != "z" else two.Z,
                                      one.meta[key] if key != "z" else one.Z)
    # complete: found again on the other worker count
    assert generate("pendulum", tmp_path / "two", workers=1, **kw).manifest_hash == \
        two.manifest_hash
    assert generate("pendulum", tmp_path / "one", workers=2, **kw).manifest_hash == \
        one.manifest_hash

    class Stop(Exception):
        pass

    real = solve_mod.run_task

    def stopping(task):
        if task.get("kind") == "sweep":
            raise Stop  # stopped after the cold starts and the fill, on 1 worker
        return real(task)

    monkeypatch.setattr(solve_mod, "run_task", stopping)
    with pytest.raises(Stop):
        generate("pendulum", tmp_path / "cut", workers=1, **kw)
    monkeypatch.setattr(solve_mod, "run_task", real)
    resumed = generate("pendulum", tmp_path / "cut", workers=2, **kw)
    assert resumed.manifest_hash == one.manifest_hash


def test_a_model_variant_is_a_spec_that_workers_rebuild(tmp_path, cli):
    """`NAME[mass_scale=...]` names a variant everywhere a system is asked for: worker
    processes rebuild it from the spec, and its dataset carries its own hash."""
    from optimal_control import get_system, load_dataset

    spec = "pendulum[mass_scale=1.5]"
    done = cli("generate", spec, "--split", "validation", "--n", "6", "--workers", "2",
               "--no-codegen", "--quiet", "--out", tmp_path / "heavy")
    assert done.returncode == 0, done.stderr
    heavy = load_dataset(tmp_path / "heavy")
    assert heavy.system.name == spec and heavy.converged.all()
    assert heavy.system.model().body_mass[1] == 1.5 * get_system("pendulum").model().body_mass[1]
    assert heavy.manifest["settings_hash"] != get_system("pendulum").settings_hash()
    bad = cli("generate", "pendulum[mass=2]", "--out", tmp_path / "bad")
    assert bad.returncode == 2 and "unknown model edit 'mass'" in bad.stderr
    assert not (tmp_path / "bad").exists()
