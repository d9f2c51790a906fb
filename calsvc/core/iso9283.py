"""ISO 9283 (manipulating industrial robots, performance criteria): pose and distance characteristics.

Pure formulas; positions in metres, angles in radians, everything in the robot base frame.

- Test poses (§6.8): a cube in the workspace, the diagonal plane C1-C2-C7-C8, P1 its centre and
  P2..P5 on the plane's diagonals at 10 % of the diagonal length L from the corners C1, C2, C7, C8.
- Pose accuracy (§7.2.1): ``AP = |mean attained position - command|`` (and per axis
  APx, APy, APz); orientation ``APa, APb, APc = mean attained angle - commanded angle``.
- Pose repeatability (§7.2.2): ``RP = l_mean + 3 S_l`` with ``l_j`` the distance of attained
  position j from the barycentre and ``S_l`` the sample (n - 1) standard deviation of ``l_j``;
  orientation ``RPa = +-3 S_a`` (likewise b, c).
- Multi-directional pose accuracy variation (§7.2.3): ``vAP = max |G_h - G_k|``, the largest
  distance between the barycentres reached from the different approach directions.
- Distance accuracy (§7.3.1): ``AD = D_mean - D_c`` with ``D_j = |P1_j - P2_j|`` between two
  attained poses and ``D_c`` the commanded distance (per axis ``ADx = mean(x1_j - x2_j) - (xc1 - xc2)``).
- Distance repeatability (§7.3.2): ``RD = +-3 S_D`` (sample standard deviation of ``D_j``).

Orientation angles: the standard's a, b, c are rotations about the base x, y, z axes. The
deviations here are the components of the rotation vector ``log(R_j R_c^T)`` (base frame), which
equal the a, b, c differences to first order (the deviations of a robot are milliradians).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from calsvc.core import se3
from calsvc.core.se3 import Array

CYCLES = 30
"""The standard's number of cycles for pose characteristics."""


@dataclass(frozen=True)
class PoseCharacteristics:
    """AP/RP of one test pose over n cycles (m, rad)."""

    ap: float
    ap_xyz: tuple[float, float, float]
    rp: float
    l_mean: float
    s_l: float
    n: int
    ap_abc: tuple[float, float, float] | None = None
    rp_abc: tuple[float, float, float] | None = None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class DistanceCharacteristics:
    """AD/RD between two test poses over n cycles (m)."""

    ad: float
    ad_xyz: tuple[float, float, float]
    rd: float
    commanded: float
    mean: float
    n: int

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _triple(v: Array) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _sample_std(values: Array) -> Array:
    """Sample (n - 1) standard deviation along axis 0; 0 for a single cycle."""
    v = np.asarray(values, dtype=float)
    if v.shape[0] < 2:
        return np.zeros(v.shape[1:]) if v.ndim > 1 else np.zeros(())
    return np.asarray(np.std(v, axis=0, ddof=1))


def standard_poses(centre: Array, edge: float) -> Array:
    """P1..P5 (5, 3) of a cube of ``edge`` around ``centre`` (edges parallel to the base axes).

    The measuring plane holds C1 = (-, -, -), C2 = (+, -, -), C7 = (+, +, +), C8 = (-, +, +)
    (half-edge signs on x, y, z); P2..P5 lie 0.1 L from C1, C2, C7, C8 towards P1.
    """
    c = np.asarray(centre, dtype=float).reshape(3)
    if not edge > 0:
        raise ValueError("the cube edge must be positive")
    h = edge / 2
    corners = c + h * np.array([[-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1]], dtype=float)
    diagonal = float(np.linalg.norm(corners[2] - corners[0]))
    inward = (c - corners) / np.linalg.norm(c - corners, axis=1)[:, None]
    points = corners + 0.1 * diagonal * inward
    result: Array = np.vstack([c, points])
    return result


def cube_corners(centre: Array, edge: float) -> Array:
    """The eight corners (8, 3) of the test cube."""
    h = edge / 2
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    result: Array = np.asarray(centre, dtype=float).reshape(3) + h * signs
    return result


def pose_characteristics(command: Array, attained: Array, command_rotation: Array | None = None,
                         attained_rotations: Array | None = None) -> PoseCharacteristics:
    """AP and RP of one pose: ``command`` (3,), ``attained`` (n, 3); rotations (3, 3) and (n, 3, 3) optional."""
    c = np.asarray(command, dtype=float).reshape(3)
    p = np.asarray(attained, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError("attained positions must be an (n, 3) array with n >= 1")
    bary = p.mean(axis=0)
    dev = bary - c
    lengths = np.linalg.norm(p - bary, axis=1)
    l_mean = float(lengths.mean())
    s_l = float(_sample_std(lengths))
    ap_abc = rp_abc = None
    if command_rotation is not None and attained_rotations is not None:
        rc = np.asarray(command_rotation, dtype=float)
        rs = np.asarray(attained_rotations, dtype=float)
        if rs.shape != (p.shape[0], 3, 3):
            raise ValueError("attained rotations must be (n, 3, 3), one per attained position")
        angles = np.array([se3.log3(r @ rc.T) for r in rs])
        ap_abc = _triple(angles.mean(axis=0))
        rp_abc = _triple(3.0 * _sample_std(angles))
    return PoseCharacteristics(float(np.linalg.norm(dev)), _triple(dev), l_mean + 3.0 * s_l, l_mean, s_l,
                               int(p.shape[0]), ap_abc, rp_abc)


def distance_characteristics(command_1: Array, command_2: Array, attained_1: Array,
                             attained_2: Array) -> DistanceCharacteristics:
    """AD and RD between two poses; ``attained_k`` (n, 3), cycle j of both poses paired."""
    c1, c2 = np.asarray(command_1, dtype=float).reshape(3), np.asarray(command_2, dtype=float).reshape(3)
    a1, a2 = np.asarray(attained_1, dtype=float), np.asarray(attained_2, dtype=float)
    if a1.shape != a2.shape or a1.ndim != 2 or a1.shape[1] != 3 or a1.shape[0] < 1:
        raise ValueError("distance characteristics need two (n, 3) arrays of the same cycles")
    d = np.linalg.norm(a1 - a2, axis=1)
    dc = float(np.linalg.norm(c1 - c2))
    d_mean = float(d.mean())
    axes = (a1 - a2).mean(axis=0) - (c1 - c2)
    return DistanceCharacteristics(d_mean - dc, _triple(axes), 3.0 * float(_sample_std(d)), dc, d_mean,
                                   int(a1.shape[0]))


def multidirectional_variation(barycentres: Array) -> float:
    """vAP: the largest distance between the barycentres reached from different approach directions."""
    g = np.asarray(barycentres, dtype=float)
    if g.ndim != 2 or g.shape[1] != 3 or g.shape[0] < 2:
        raise ValueError("vAP needs the barycentres (h, 3) of at least two approach directions")
    diff = g[:, None, :] - g[None, :, :]
    return float(np.max(np.linalg.norm(diff, axis=-1)))
