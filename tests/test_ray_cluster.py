"""`trajmoe generate --backend ray --address ...` against a real two-node cluster (`ray start`).

Both nodes run on this machine, each with one CPU and its own ports and temp directory. The
second node is killed (SIGKILL to every process it started) while it runs a task; the run must
still finish with a dataset byte-identical to a local run of the same command.

Every Ray process is stopped by its process group, never with `ray stop`: that kills every Ray
process on the machine, other users' too.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'trajmoe[distributed]')")
import psutil  # noqa: E402  (a dependency of ray[default])

pytestmark = pytest.mark.slow

N = 160  # 10 shards of 16 samples; about 15 s of solving on one CPU
# Manifest fields that describe one run rather than the dataset: wall time, the back-end and
# worker count, the machine, the creation time, the timings of each session (`session_s`,
# `solves_this_session` of the fill and sweep summaries) and the checksums of the timing files
# (solve times measured in that run).
RUN_SPECIFIC = ("wall_time_s", "backend", "workers", "host", "created")
SESSION_SPECIFIC = ("session_s", "solves_this_session")


def _free_ports(k: int) -> list[int]:
    socks = [socket.socket() for _ in range(k)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _node_group(args: list[str], env: dict, temp_dir: str) -> int:
    """Run `ray start ARGS` in a new session; return its process group (the node's processes)."""
    ports = _free_ports(14)
    # the `ray` command of this interpreter (a venv's, not whichever is first on PATH). Ray
    # registers a node given 127.0.0.1 under the machine's own address, but the head's port
    # answers on the loopback address too, which is the one the test connects to.
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", *args,
           "--node-ip-address=127.0.0.1", "--num-cpus=1", f"--temp-dir={temp_dir}",
           "--disable-usage-stats",
           f"--node-manager-port={ports[0]}", f"--object-manager-port={ports[1]}",
           f"--dashboard-agent-listen-port={ports[2]}", f"--dashboard-agent-grpc-port={ports[3]}",
           f"--metrics-export-port={ports[4]}", f"--runtime-env-agent-port={ports[5]}",
           f"--worker-port-list={','.join(map(str, ports[6:]))}"]
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    out, _ = proc.communicate(timeout=120)
    if proc.returncode != 0:
        _kill_node(proc.pid)
        raise RuntimeError(f"ray start failed ({proc.returncode}):\n{out[-3000:]}")
    return proc.pid


def _node_procs(pgid: int) -> list[psutil.Process]:
    """The processes `ray start` left in group ``pgid`` and their children (Ray's workers run in
    process groups of their own, as children of the node's raylet)."""
    procs = {}
    for p in psutil.process_iter():
        try:
            if os.getpgid(p.pid) == pgid:
                procs[p.pid] = p
                procs.update((c.pid, c) for c in p.children(recursive=True))
        except (ProcessLookupError, psutil.Error):
            pass
    return list(procs.values())


def _kill_node(pgid: int) -> None:
    procs = _node_procs(pgid)
    for p in procs:
        try:
            p.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(procs, timeout=20)


def _running_task(pgid: int) -> bool:
    """A worker of the node is executing `run_task` (Ray titles it `ray::run_task`)."""
    for p in _node_procs(pgid):
        try:
            if p.name().startswith("ray::run_task"):
                return True
        except psutil.Error:
            pass
    return False


@contextlib.contextmanager
def two_nodes():
    """A head and a second node on this machine; yields (address, env, second node's group)."""
    temp = tempfile.mkdtemp(prefix="trajmoe-ray-", dir="/tmp")  # short: Unix socket paths
    token = Path(temp, "token")
    token.write_text(secrets.token_hex(32))  # Ray 2.61 requires token authentication
    env = dict(os.environ, RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0",
               MUJOCO_GL="disable")
    groups = []
    try:
        port, client_port = _free_ports(2)
        groups.append(_node_group(["--head", f"--port={port}", "--include-dashboard=false",
                                   f"--ray-client-server-port={client_port}"],
                                  env, os.path.join(temp, "head")))
        address = f"127.0.0.1:{port}"
        groups.append(_node_group([f"--address={address}"], env, os.path.join(temp, "node2")))
        yield address, env, groups[1]
    finally:
        for g in reversed(groups):
            _kill_node(g)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture
def cluster():
    with two_nodes() as c:
        yield c


def _generate(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "eval.cli", "generate", "pendulum", "--n", str(N), "--out",
            str(out), "--quiet", *extra]


def _dataset_view(d: Path) -> tuple[dict, dict]:
    """(the bytes of every data shard, the manifest without its run-specific fields)."""
    manifest = json.loads((d / "manifest.json").read_text())
    for key in RUN_SPECIFIC:
        manifest.pop(key)
    for summary in [manifest["fill"] or {}, *manifest["sweeps"]]:
        for key in SESSION_SPECIFIC:
            summary.pop(key, None)
    for entry in manifest["shards"]:
        entry.pop("timing_sha256")
    shards = {p.name: p.read_bytes() for p in sorted(d.glob("shard-*.parquet"))}
    return shards, manifest


def test_generate_survives_a_killed_node(cluster, tmp_path):
    address, env, node2 = cluster
    local = subprocess.run(_generate(tmp_path / "local"), env=env, capture_output=True,
                           text=True, timeout=300)
    assert local.returncode == 0, local.stderr[-3000:]

    out = tmp_path / "ray"
    cmd = _generate(out, "--backend", "ray", "--address", address)
    run = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        # kill the second node once the run is under way and that node is solving a shard (the
        # driver is attached to the head: Ray prefers it among the nodes of one host)
        # (what the loop saw is kept: asked again, the task may have ended in between)
        deadline, busy = time.time() + 120, False
        while time.time() < deadline and run.poll() is None:
            started = any((out / ".work" / "phase-00").glob("shard-*.parquet"))
            busy = started and _running_task(node2)
            if busy:
                break
            time.sleep(0.05)
        assert busy, ("the run ended before the second node could be killed"
                      if run.poll() is not None else "the second node never ran a task")
        _kill_node(node2)
        _, stderr = run.communicate(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    # Ray re-runs the tasks lost with the node (max_retries): one command finishes the run
    assert run.returncode == 0, stderr[-3000:]
    assert not (out / ".work").exists()
    ray_shards, ray_manifest = _dataset_view(out)
    local_shards, local_manifest = _dataset_view(tmp_path / "local")
    assert ray_shards.keys() == local_shards.keys()
    for name in ray_shards:
        assert ray_shards[name] == local_shards[name], f"{name} differs from the local run"
    assert ray_manifest == local_manifest
    assert json.loads((out / "manifest.json").read_text())["backend"] == "ray"
