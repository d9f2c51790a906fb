"""BLAS threads: one per call for the small dense problems of identification.

On a busy few-core machine threaded OpenBLAS makes the tall-skinny products and QR of
identification several times slower (``benchmarks/identify.py --threads``). ``single_blas_thread``
limits BLAS to one thread for the duration of a call (threadpoolctl; a no-op without it).
"""

from __future__ import annotations

import functools
import sys
import threading
from collections.abc import Callable
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])

_controller: Any = None
_modules_seen = -1
_state = threading.local()


def single_blas_thread(func: F) -> F:
    """Decorator: run ``func`` with BLAS limited to one thread (restored afterwards).

    The thread pools are looked up again only after new modules were imported (an extension
    module may bring its own BLAS; a lookup costs ~1 ms), and a call made inside another limited
    call runs as it is."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        global _controller, _modules_seen
        if getattr(_state, "limited", False):
            return func(*args, **kwargs)
        if _controller is None or _modules_seen != len(sys.modules):
            try:
                from threadpoolctl import ThreadpoolController
            except ImportError:  # pragma: no cover - threadpoolctl is a dependency
                return func(*args, **kwargs)
            _controller = ThreadpoolController()
            _modules_seen = len(sys.modules)
        with _controller.limit(limits=1, user_api="blas"):
            _state.limited = True
            try:
                return func(*args, **kwargs)
            finally:
                _state.limited = False

    return cast(F, wrapper)
