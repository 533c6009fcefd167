"""Work spread over threads. The image stage's compiled kernels release the GIL (numba's ``nogil``), so the
blobs of an image, or the images of a calibration, fitted on several threads use several cores; what is
left in Python (the records) still takes turns."""

from __future__ import annotations

import functools
import operator
import os
from concurrent.futures import ThreadPoolExecutor


def thread_count(threads) -> int:
    """``threads`` as a count: a positive integer (numpy's too) as it is, 0 one per CPU core this process
    may use."""
    try:
        n = operator.index(threads) if not isinstance(threads, bool) else -1
    except TypeError:
        n = -1
    if n < 0:
        raise ValueError(f"threads must be an integer >= 0 (0: one per CPU core), got {threads!r}")
    if n:
        return n
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def thread_map(f, items, threads=1) -> list:
    """``[f(x) for x in items]``, in order, on `thread_count` threads. The callers never nest it: a task that
    waited on the same pool could wait for ever."""
    n = thread_count(threads)
    items = list(items)
    if n == 1 or len(items) < 2:
        return [f(x) for x in items]
    # A task a few items long: one per item, the pool's hand-offs cost as much as a small blob's fit.
    size = -(-len(items) // (CHUNKS_PER_THREAD * n))
    chunks = [items[i:i + size] for i in range(0, len(items), size)]
    return [y for ys in _pool(n).map(lambda chunk: [f(x) for x in chunk], chunks) for y in ys]


CHUNKS_PER_THREAD = 4  # (uneven items, a clutter blob's fit 50 times a dot's, still spread over the threads)


@functools.lru_cache(maxsize=None)
def _pool(n) -> ThreadPoolExecutor:
    """One pool of ``n`` threads for the process (starting threads for every image would cost more than a
    small image's blobs)."""
    return ThreadPoolExecutor(n, thread_name_prefix="circlepose")
