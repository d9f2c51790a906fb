"""Position-error statistics, as the seed papers report them (metres)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from calsvc.core.se3 import Array


@dataclass(frozen=True)
class ErrorStats:
    mean: float
    rms: float
    max: float
    std: float
    count: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def scaled(self, factor: float) -> dict[str, float]:
        return {k: (v * factor if k != "count" else v) for k, v in asdict(self).items()}


def position_errors(predicted: Array, measured: Array) -> Array:
    result: Array = np.linalg.norm(np.asarray(predicted) - np.asarray(measured), axis=-1)
    return result


def error_stats(errors: Array) -> ErrorStats:
    e = np.asarray(errors, dtype=float).reshape(-1)
    if e.size == 0:
        return ErrorStats(float("nan"), float("nan"), float("nan"), float("nan"), 0)
    return ErrorStats(float(e.mean()), float(np.sqrt(np.mean(e**2))), float(e.max()), float(e.std()), int(e.size))


def median(values: Array) -> float:
    """``np.median`` of the flattened values, bit for bit (nan with a nan, or when empty), without
    its NaN check's import of ``numpy.ma`` (0.02 s of a command's start-up)."""
    v = np.asarray(values, dtype=float).reshape(-1)
    n = v.size
    if n == 0 or np.isnan(v).any():
        return float("nan")
    if n % 2:
        return float(np.partition(v, n // 2)[n // 2])
    part = np.partition(v, [n // 2 - 1, n // 2])
    return float(np.mean(part[n // 2 - 1 : n // 2 + 1]))


def robust_sigma(values: Array) -> float:
    """1.4826 x median absolute deviation: a standard deviation that outliers do not inflate."""
    v = np.asarray(values, dtype=float).reshape(-1)
    return float(1.4826 * median(np.abs(v - median(v))))
