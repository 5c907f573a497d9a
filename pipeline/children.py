"""Worker processes that never outlive the run that started them.

A run killed with SIGKILL runs no cleanup, so its pool workers (and multiprocessing's resource
tracker, which waits for them) would go on rendering for nobody. Each worker asks the kernel to
kill it when its parent dies (Linux's PR_SET_PDEATHSIG); where that is not available it watches
its parent from a thread instead.
"""

from __future__ import annotations

import ctypes
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor

PR_SET_PDEATHSIG = 1
_POLL_S = 0.5


def die_with_parent() -> None:
    """Initializer of a worker process: end it when the process that started it ends."""
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl")
    except (OSError, AttributeError):
        threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(_POLL_S)
    os._exit(1)


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of spawned processes (no fork of a threaded process) that die with this one."""
    import multiprocessing

    return ProcessPoolExecutor(
        max_workers=max(1, workers),
        mp_context=multiprocessing.get_context("spawn"),
        initializer=die_with_parent,
    )
