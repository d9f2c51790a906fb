"""BLAS threads: one per call for the small dense problems of identification.

On a busy few-core machine threaded OpenBLAS makes the tall-skinny products and QR of
identification several times slower (``benchmarks/identify.py --threads``). ``single_blas_thread``
limits BLAS to one thread for the duration of a call (threadpoolctl; a no-op without it).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])


def single_blas_thread(func: F) -> F:
    """Decorator: run ``func`` with BLAS limited to one thread (restored afterwards)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - threadpoolctl is a dependency
            return func(*args, **kwargs)
        with threadpool_limits(limits=1, user_api="blas"):
            return func(*args, **kwargs)

    return cast(F, wrapper)
