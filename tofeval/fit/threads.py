"""BLAS thread control: the fits run their dense algebra on a known number of threads."""

from __future__ import annotations

import contextlib
import functools
import types

import numpy as np


@contextlib.contextmanager
def blas_threads(n: int = 1):
    """Limit numpy's BLAS to ``n`` threads inside the block.

    The fits here multiply tall, narrow matrices; on a small machine shared with other work,
    OpenBLAS's spinning threads make those products many times slower than one thread
    (figures in benchmarks/README.md).
    Uses ``threadpoolctl`` when installed, else OpenBLAS's own setter through ctypes; does
    nothing when neither is available.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=n, user_api="blas"):
            yield
        return
    libs = _openblas_libs()
    before = [int(lib.get()) for lib in libs]
    for lib in libs:
        lib.set(int(n))
    try:
        yield
    finally:
        for lib, b in zip(libs, before, strict=True):
            lib.set(b)


@functools.cache
def _openblas_libs() -> tuple:
    """The OpenBLAS builds that numpy and scipy wheels bundle (numpy.libs, scipy.libs)."""
    import ctypes
    import glob
    import os

    site = os.path.dirname(os.path.dirname(np.__file__))
    out = []
    for sub in ("numpy.libs", "scipy.libs"):
        for path in glob.glob(os.path.join(site, sub, "libscipy_openblas*.so*")):
            try:
                so = ctypes.CDLL(path)
            except OSError:
                continue
            for suffix in ("64_", "_64_", ""):
                get = getattr(so, f"scipy_openblas_get_num_threads{suffix}", None)
                setter = getattr(so, f"scipy_openblas_set_num_threads{suffix}", None)
                if get is not None and setter is not None:
                    setter.argtypes = [ctypes.c_int]
                    out.append(types.SimpleNamespace(get=get, set=setter))
                    break
    return tuple(out)
