"""Process set-up and teardown of the short batch commands (``identify``, ``sphere-fit``).

Such a command runs for a fraction of a second, most of it numpy's start-up and small dense
numerics, so three things the process does by default cost it noticeably and buy it nothing:

- OpenBLAS starting a thread pool: its numerics run on one BLAS thread anyway
  (:func:`calsvc.core.threads.single_blas_thread`), so ``OPENBLAS_NUM_THREADS=1`` is set before
  numpy loads (about 0.05 s on this 2-core machine; a user's own setting wins);
- glibc returning freed heap memory to the kernel at once: the fits' megabyte-sized temporaries
  then fault their pages in again, hundreds of times (:func:`keep_freed_memory`);
- tearing down the interpreter at exit (every module, numpy's arrays; about 0.04 s): the command's
  files are written and closed and no thread or atexit handler of its own is left, so it ends
  with :func:`os._exit` once its output is flushed (:func:`finish`).

The last two only when the command is the process itself (``calsvc.cli.main.main`` without
``argv``); called from Python (tests, other code) nothing but the BLAS default changes.
"""

from __future__ import annotations

import os
import sys

COMMANDS = frozenset({"identify", "sphere-fit"})

HEAP_PAD = 64 << 20
"""Bytes of freed memory the process keeps at the top of its heap (glibc ``M_TOP_PAD``)."""

HEAP_LIMIT = 32 << 20
"""Allocations up to this size come from the heap, not from fresh ``mmap`` pages (glibc
``M_MMAP_THRESHOLD``; 32 MB is the largest its own dynamic threshold reaches). Setting the pad
turns that dynamic threshold off, so it is set explicitly."""


def prepare(command: str | None, as_process: bool) -> None:
    """Before the command's modules (and numpy) are imported."""
    if command not in COMMANDS:
        return
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if as_process:
        keep_freed_memory()


def keep_freed_memory(pad: int = HEAP_PAD, limit: int = HEAP_LIMIT) -> bool:
    """Ask glibc to serve allocations up to ``limit`` from the heap and to keep ``pad`` bytes of freed
    memory at its top instead of returning it (a 1000-pose ``identify``: a third of the page faults,
    about 20 % less CPU in the fits, the same peak resident size). False where the C library has no
    ``mallopt`` (not glibc): nothing changed."""
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(-2, pad)) and bool(mallopt(-3, limit))  # M_TOP_PAD, M_MMAP_THRESHOLD


def finish(code: int) -> None:
    """Flush the output and end the process with ``code`` (141 if the reader went away)."""
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # `| head`: as calsvc.cli.main reports it
        os._exit(141)
    if "logging" in sys.modules:
        sys.modules["logging"].shutdown()
    os._exit(code)
