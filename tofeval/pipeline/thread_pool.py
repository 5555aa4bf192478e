"""The small thread pools that the pipeline's GIL-free numba kernels run in.

A pool is created when first asked for and kept for the next frames, one per process and
size: a worker forked from a process that had used a pool inherits the pool object but not its
threads, and would wait for ever on work submitted to it, so pools are keyed by process id too.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

_POOLS: dict[tuple[int, str, int], ThreadPoolExecutor] = {}


def pool(n_threads: int, name: str) -> ThreadPoolExecutor:
    """The pool of ``n_threads`` threads named ``name`` of this process."""
    key = (os.getpid(), name, int(n_threads))
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(int(n_threads), thread_name_prefix=name)
    return _POOLS[key]


__all__ = ["pool"]
