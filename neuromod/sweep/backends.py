"""Backends (``docs/scaling.md``): ``local``, a ``ProcessPoolExecutor`` ("spawn") with one worker
per core, each single-threaded (torch, BLAS); ``ray``, one Ray task per run with
``num_cpus=1``: the run is written to the worker's scratch directory and its files come back
to the driver through Ray's object store, so a cluster needs no shared filesystem.
``sequential`` (Python only) runs everything in this process, for benchmarks and debugging.
A run's numbers do not depend on the backend."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from neuromod.sweep.common import SweepError
from neuromod.sweep.worker import _thread_env, _worker_init

BACKENDS = ("local", "ray", "sequential")
INSTALL_RAY = "pip install 'neuromod[distributed]'"


def cpu_count() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


Outcome = tuple[int, Any, BaseException | None]
"""(index of the task, its result or None, the exception that lost it or None)."""


class SequentialBackend:
    """Every task in this process, one after another (benchmarks, debugging)."""

    name = "sequential"
    ships_files = False

    def __init__(self) -> None:
        self.parallelism = 1

    def imap(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        import torch

        threads = torch.get_num_threads()
        try:
            for i, t in enumerate(tasks):
                try:
                    yield i, fn(t), None
                except Exception as e:
                    yield i, None, e
        finally:
            torch.set_num_threads(threads)

    def close(self) -> None:
        pass


class LocalBackend:
    """A process pool ("spawn": fresh interpreters), one single-threaded worker per core."""

    name = "local"
    ships_files = False

    def __init__(self, workers: int | None = None) -> None:
        self.parallelism = int(workers or cpu_count())

    def imap(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        if not tasks:
            return
        n = min(self.parallelism, len(tasks))
        with _thread_env():  # the workers start as the tasks are submitted
            ex = ProcessPoolExecutor(
                n,
                mp_context=mp.get_context("spawn"),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
            futures = {ex.submit(fn, t): i for i, t in enumerate(tasks)}
        done = False
        try:
            for f in as_completed(futures):
                try:
                    yield futures[f], f.result(), None
                except Exception as e:  # a worker that died (BrokenProcessPool), an unpicklable
                    yield futures[f], None, e
            done = True
        finally:
            if done:
                ex.shutdown(wait=True)
            else:  # interrupted: stop the runs in flight rather than wait for them
                procs = list((getattr(ex, "_processes", None) or {}).values())
                ex.shutdown(wait=False, cancel_futures=True)
                for p in procs:
                    p.terminate()

    def close(self) -> None:
        pass


def import_ray() -> Any:
    """``ray``, or :class:`SweepError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise SweepError(
            [f"--backend ray: Ray is not installed (install it with: {INSTALL_RAY})"]
        ) from None
    return ray


class RayBackend:
    """One Ray task per unit of work (``num_cpus=1``), on a local instance started here or on
    the cluster at ``address``; results (a run's files) come back through the object store."""

    name = "ray"
    ships_files = True

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        ray = self.ray = import_ray()
        self.started = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
            if address:
                try:
                    ray.init(address=address, **kw)
                except (ConnectionError, TimeoutError, ValueError, RuntimeError) as e:
                    raise SweepError([f"--address: cannot connect to {address!r} ({e})"]) from None
            else:
                ray.init(num_cpus=int(workers or cpu_count()), include_dashboard=False, **kw)
            self.started = True
        self.parallelism = max(1, int(ray.cluster_resources().get("CPU", 1)))

    def imap(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        ray = self.ray
        remote = ray.remote(num_cpus=1, max_retries=1)(fn)
        refs = {remote.remote(t): i for i, t in enumerate(tasks)}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for r in ready:
                    try:
                        yield refs[r], ray.get(r), None
                    except Exception as e:  # RayTaskError, WorkerCrashedError, ...
                        yield refs[r], None, e
        finally:
            for r in pending:
                ray.cancel(r, force=True)

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


Backend = SequentialBackend | LocalBackend | RayBackend


def check_backend(
    backend: str | Backend = "local", workers: int | None = None, address: str | None = None
) -> None:
    """SweepError if the backend cannot be had (a bad name or option, Ray not installed);
    starts nothing."""
    if not isinstance(backend, str):
        return
    if backend not in BACKENDS:
        raise SweepError(
            [f"--backend: {backend!r} is not allowed (allowed: {', '.join(BACKENDS[:2])})"]
        )
    if address and backend != "ray":
        raise SweepError(["--address: only with --backend ray"])
    if workers is not None and workers < 1:
        raise SweepError([f"--workers: {workers} is not allowed (allowed: >= 1)"])
    if backend == "ray":
        import_ray()


def make_backend(
    backend: str | Backend = "local", workers: int | None = None, address: str | None = None
) -> Backend:
    """A backend by name (``local``, ``ray``, ``sequential``), or the one given."""
    if not isinstance(backend, str):
        return backend
    check_backend(backend, workers, address)
    if backend == "ray":
        return RayBackend(address, workers)
    if backend == "sequential":
        return SequentialBackend()
    return LocalBackend(workers)
