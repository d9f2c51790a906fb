"""BLAS is limited to one thread inside identification, and restored afterwards."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from calsvc import robots
from calsvc.core.identify import calibrate
from calsvc.core.threads import single_blas_thread
from tests.simdata import Truth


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


def test_calibrate_runs_with_one_blas_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    import calsvc.core.identify as identify

    seen: list[list[int]] = []
    real = identify.analyse

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(_blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(identify, "analyse", spy)
    truth = Truth(robots.load("irb120"), seed=1)
    calibrate(truth.nominal, truth.observe(30, sigma=20e-6), marker0={"smr": np.array([0.03, -0.02, 0.08])})
    assert seen and all(n == 1 for threads in seen for n in threads)
