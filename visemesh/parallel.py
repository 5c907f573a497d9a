"""Work split over the machine's cores with threads (numpy releases the GIL in its kernels)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor


def thread_map(func, work: list) -> list:
    """[func(w) for w in work] on up to 2 threads (the cores this is sized for), in order."""
    workers = min(2, os.cpu_count() or 1, len(work))
    if workers <= 1:
        return [func(w) for w in work]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(func, work))
