"""Observations: joint readings paired with what the instrument measured, one row per marker per pose."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calsvc.core.se3 import Array


def distinct(values: np.ndarray) -> np.ndarray:
    """The sorted distinct values of an integer array: ``np.unique`` without its masked-array
    check, which imports ``numpy.ma`` (0.02 s of a command's start-up)."""
    s = np.sort(np.asarray(values).reshape(-1))
    if s.size < 2:
        return s
    out: np.ndarray = s[np.concatenate(([True], s[1:] != s[:-1]))]
    return out


@dataclass(frozen=True)
class Observations:
    """Rows of (pose id, joint vector, marker name, measured position [, orientation]).

    Positions are metres in the instrument frame; quaternions (x, y, z, w) are present for every
    row or for none. ``sigma`` is each row's 1-sigma position uncertainty (metres), if known.
    """

    pose: np.ndarray
    q: Array
    marker: tuple[str, ...]
    position: Array
    quaternion: Array | None = None
    sigma: Array | None = None

    def __post_init__(self) -> None:
        n = len(self.marker)
        if self.q.shape[0] != n or self.position.shape != (n, 3) or self.pose.shape != (n,):
            raise ValueError("observation arrays disagree in length")
        if self.quaternion is not None and self.quaternion.shape != (n, 4):
            raise ValueError("quaternions must be (rows, 4)")

    @property
    def rows(self) -> int:
        return len(self.marker)

    @property
    def full_pose(self) -> bool:
        return self.quaternion is not None

    @property
    def markers(self) -> list[str]:
        return sorted(set(self.marker), key=self.marker.index)

    @property
    def n_poses(self) -> int:
        return len(distinct(self.pose))

    def subset(self, mask: np.ndarray) -> Observations:
        mask = np.asarray(mask)
        return Observations(
            pose=self.pose[mask], q=self.q[mask], marker=tuple(np.asarray(self.marker, dtype=object)[mask]),
            position=self.position[mask],
            quaternion=None if self.quaternion is None else self.quaternion[mask],
            sigma=None if self.sigma is None else self.sigma[mask],
        )

    @staticmethod
    def from_arrays(
        q: Array, positions: Array, markers: Sequence[str] | None = None, quaternions: Array | None = None,
        sigma: float | Array | None = None,
    ) -> Observations:
        """Observations for P poses x M markers given q (P, N) and positions (P, M, 3) or (P, 3)."""
        q = np.asarray(q, dtype=float)
        pos = np.asarray(positions, dtype=float)
        if pos.ndim == 2:
            pos = pos[:, None, :]
        n_pose, n_marker = pos.shape[:2]
        names = list(markers) if markers is not None else [f"m{i + 1}" for i in range(n_marker)]
        pose = np.repeat(np.arange(n_pose), n_marker)
        quats = None
        if quaternions is not None:
            quats = np.asarray(quaternions, dtype=float).reshape(n_pose * n_marker, 4)
        sig = None if sigma is None else np.broadcast_to(np.asarray(sigma, dtype=float), (n_pose * n_marker,))
        return Observations(
            pose=pose, q=np.repeat(q, n_marker, axis=0), marker=tuple(names * n_pose),
            position=pos.reshape(-1, 3), quaternion=quats, sigma=None if sig is None else np.array(sig),
        )
