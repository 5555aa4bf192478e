"""BLAS thread control: the fits run their dense algebra on a known number of threads."""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def blas_threads(n: int = 1):
    """Limit numpy's BLAS to ``n`` threads inside the block (``threadpoolctl``, which finds every
    BLAS build loaded, whatever its symbol names).

    The fits here multiply tall, narrow matrices; on a small machine shared with other work,
    OpenBLAS's spinning threads make those products many times slower than one thread
    (figures in benchmarks/README.md).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=n, user_api="blas"):
        yield
