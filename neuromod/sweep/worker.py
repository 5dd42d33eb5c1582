"""What a worker process does: one thread each (the pool is the parallelism), gone when the
sweep process dies, and one full run (:func:`_run_task`) into its directory or into a scratch
directory whose files travel back as a tar."""

from __future__ import annotations

import io
import os
import shutil
import socket
import tarfile
import tempfile
import threading
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuromod.scenario import Scenario
from neuromod.sweep.common import _one_line

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""Set to 1 in the workers: every run is single-threaded, the pool is the parallelism."""


def _single_threaded() -> None:
    """One torch thread per run: the pool is the parallelism (and small nets run fastest so).
    BLAS reads its thread count when numpy loads: the pool's workers inherit
    ``THREAD_VARS=1`` (:func:`_thread_env`), Ray sets ``OMP_NUM_THREADS`` to a task's CPUs."""
    import torch

    torch.set_num_threads(1)


def _worker_init(parent_pid: int) -> None:
    """A pool worker: single-threaded, and gone within a second when the sweep process dies
    (even by SIGKILL), so a resumed sweep never races an orphan writing a run directory."""
    os.environ.update(dict.fromkeys(THREAD_VARS, "1"))  # for what the worker starts itself
    _single_threaded()

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(70)

    threading.Thread(target=watch, name="neuromod-parent-watch", daemon=True).start()


@contextmanager
def _thread_env() -> Iterator[None]:
    """Workers spawned inside inherit one-thread BLAS settings (read when numpy loads)."""
    before = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update(dict.fromkeys(THREAD_VARS, "1"))
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass(frozen=True)
class _RunTask:
    name: str
    scenario: Scenario
    run_dir: str | None
    """Where the run writes (None: a scratch directory whose files are returned)."""
    report: bool | None


def _run_task(task: _RunTask) -> dict[str, Any]:
    """Run one combination (in a worker): ``{"status", "error", "wall_s", ...}``."""
    _single_threaded()
    from neuromod.runner import run

    scratch = task.run_dir is None
    run_dir = Path(tempfile.mkdtemp(prefix="neuromod-run-")) if scratch else Path(task.run_dir)
    out: dict[str, Any] = {"name": task.name, "worker": _worker_id(), "error": None}
    t0 = time.perf_counter()
    try:
        if not scratch and run_dir.exists():
            shutil.rmtree(run_dir)  # what an unfinished attempt left
        result = run(task.scenario, run_dir, report=task.report)
        out["status"] = "complete"
        out["report_error"] = result.report_error
    except Exception as e:
        _write_error(run_dir, traceback.format_exc())
        out["status"] = "failed"
        out["error"] = _one_line(e)
    out["wall_s"] = round(time.perf_counter() - t0, 3)
    if scratch:
        out["files"] = _pack(run_dir)
        shutil.rmtree(run_dir, ignore_errors=True)
    return out


def _write_error(run_dir: Path, text: str) -> None:
    """``run_dir/error.txt`` with the traceback, where the directory can be had."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.txt").write_text(text)
    except OSError:
        pass  # sweep.json still has the error's first line


def _pack(directory: Path) -> bytes:
    """A directory as an uncompressed tar (the run's files, to travel back to the driver)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(directory, arcname=".")
    return buf.getvalue()


def _unpack(data: bytes, directory: Path) -> None:
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        try:
            tar.extractall(directory, filter="data")
        except TypeError:  # Python < 3.11.4 has no filters; the tar is our own worker's
            tar.extractall(directory)
