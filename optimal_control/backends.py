"""Parallel back-ends: local processes, or a Ray cluster (the ``distributed`` extra).

A back-end maps a pure, picklable function over a lazy stream of self-contained tasks and yields
results as they complete (in any order; callers must not depend on it). At most ``in_flight``
tasks are pending at once so that big task payloads never pile up in memory.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from optimal_control.errors import TrajmoeError


class BackendError(TrajmoeError):
    """A back-end cannot start (Ray missing, cluster unreachable, bad worker count)."""


def _project_root() -> str:
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class LocalBackend:
    """``workers`` processes (spawned: CasADi/IPOPT objects never cross a fork); 1 runs inline."""

    name = "local"

    def __init__(self, workers: int = 1):
        if workers < 1:
            raise BackendError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self._pool = None

    def __enter__(self):
        if self.workers > 1:
            root = _project_root()
            pp = os.environ.get("PYTHONPATH", "")
            if root not in pp.split(os.pathsep):
                os.environ["PYTHONPATH"] = root + (os.pathsep + pp if pp else "")
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def imap_unordered(self, fn: Callable, tasks: Iterable, in_flight: int | None = None
                       ) -> Iterator:
        if self._pool is None:
            for t in tasks:
                yield fn(t)
            return
        limit = in_flight or 2 * self.workers
        it = iter(tasks)
        pending = set()
        for t in it:
            pending.add(self._pool.submit(fn, t))
            if len(pending) >= limit:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()
            for t in it:
                pending.add(self._pool.submit(fn, t))
                if len(pending) >= limit:
                    break


class RayBackend:
    """Tasks as Ray remote functions. ``address=None`` starts a local Ray instance with
    ``workers`` CPUs (loopback, no dashboard); otherwise connects to ``address`` (e.g.
    ``127.0.0.1:6379`` or ``ray://host:10001``) and uses the cluster's CPUs."""

    name = "ray"
    RETRIES = 3

    def __init__(self, workers: int | None = None, address: str | None = None):
        try:
            import ray  # noqa: F401
        except ImportError:
            raise BackendError(
                "--backend ray needs Ray: pip install 'trajmoe[distributed]' "
                "(or pip install 'ray[default]')"
            ) from None
        self.workers = workers
        self.address = address
        self._started = False

    def __enter__(self):
        import ray

        root = _project_root()
        env = {"env_vars": {"PYTHONPATH": root}}
        if not ray.is_initialized():
            try:
                if self.address:
                    ray.init(address=self.address, runtime_env=env, log_to_driver=False,
                             logging_level="error")
                else:
                    ray.init(num_cpus=self.workers or os.cpu_count(), include_dashboard=False,
                             runtime_env=env, log_to_driver=False, logging_level="error",
                             _node_ip_address="127.0.0.1")
            except Exception as exc:
                raise BackendError(f"cannot start/connect Ray (address {self.address!r}): "
                                   f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
                                   ) from None
            self._started = True
        if not self.workers:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        return self

    def __exit__(self, *exc):
        import ray

        if self._started:
            ray.shutdown()
            self._started = False

    def imap_unordered(self, fn: Callable, tasks: Iterable, in_flight: int | None = None
                       ) -> Iterator:
        import ray

        # a task lost with its node (or its worker) is re-run elsewhere, up to RETRIES times
        remote = ray.remote(num_cpus=1, max_retries=self.RETRIES)(fn)
        limit = in_flight or 2 * self.workers
        it = iter(tasks)
        pending = []
        for t in it:
            pending.append(remote.remote(t))
            if len(pending) >= limit:
                break
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError:
                    raise  # the task's own exception (also an instance of its class)
                except ray.exceptions.RayError as exc:
                    raise BackendError(
                        f"the Ray cluster lost a task {self.RETRIES + 1} times "
                        f"({type(exc).__name__}); finished work is kept: rerun the same command "
                        "to resume") from None
                yield result
            for t in it:
                pending.append(remote.remote(t))
                if len(pending) >= limit:
                    break


def make_backend(name: str, workers: int = 1, address: str | None = None):
    if name == "local":
        if address:
            raise BackendError("--address is only for --backend ray")
        return LocalBackend(workers)
    if name == "ray":
        return RayBackend(workers, address)
    raise BackendError(f"unknown backend {name!r} (choose local or ray)")
