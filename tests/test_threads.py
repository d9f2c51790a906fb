"""BLAS is limited to one thread inside identification, and restored afterwards."""

from __future__ import annotations

from threadpoolctl import threadpool_info

from calsvc.core.identify import calibrate
from calsvc.core.threads import single_blas_thread


def _blas_threads() -> list[int]:
    return [int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]


def test_single_blas_thread_inside_and_restored_after() -> None:
    before = _blas_threads()
    seen: list[list[int]] = []

    @single_blas_thread
    def probe(x: int) -> int:
        seen.append(_blas_threads())
        return x + 1

    assert probe(1) == 2
    assert seen and all(n == 1 for n in seen[0])
    assert _blas_threads() == before
    assert calibrate.__wrapped__ is not None  # type: ignore[attr-defined]  # identification is wrapped
