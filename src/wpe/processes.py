"""Worker processes on this machine (collection, evaluation): how many, spawned, never outliving the parent."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor

MAX_AUTO_WORKERS = 8  # each holds its own models and simulators: ~1 GB for the demo's


def resolve_workers(workers: int | None, device: str = "auto") -> int:
    """``workers``, or for None (auto) that of an evaluation on ``device``: on a CPU one
    single-threaded worker per thread of torch's pool, up to MAX_AUTO_WORKERS; on a GPU one, which
    keeps the device busy by itself."""
    if workers is not None:
        return workers
    import torch

    from wpe.torch_utils import resolve_device

    if resolve_device(device).type != "cpu":
        return 1
    return max(1, min(torch.get_num_threads(), MAX_AUTO_WORKERS))


def _exit_with_parent(parent_pid: int, interval_s: float = 0.5) -> None:
    """Worker initializer: a daemon thread ends this process once its parent is gone.

    A parent killed by SIGKILL (or SIGTERM, which Python does not turn into an exception)
    runs no cleanup, and the pool's workers would live on holding their simulators."""

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(interval_s)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


@contextlib.contextmanager
def worker_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes (forking a process that holds an EGL context or
    torch's thread pool is not safe). A worker that dies raises BrokenProcessPool in the parent
    instead of hanging it; an error or Ctrl-C in the block ends the workers at once rather than
    waiting for work nobody will collect."""
    pool = ProcessPoolExecutor(
        workers, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent, initargs=(os.getpid(),)
    )
    try:
        yield pool
    except BaseException:
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
