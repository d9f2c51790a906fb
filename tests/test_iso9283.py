"""ISO 9283 formulas against cases computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from calsvc.core import se3
from calsvc.core.iso9283 import (
    cube_corners,
    distance_characteristics,
    multidirectional_variation,
    pose_characteristics,
    standard_poses,
)


def test_pose_accuracy_and_repeatability_by_hand() -> None:
    # Four attained points around the barycentre (1, 2, 3) + (0.3, 0, 0.4) ... offset from a command at (1, 2, 3).
    command = np.array([1.0, 2.0, 3.0])
    bary = command + np.array([0.3, 0.0, 0.4])  # AP = |(0.3, 0, 0.4)| = 0.5
    attained = bary + np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 2.0, 0], [0, -2.0, 0]])
    pc = pose_characteristics(command, attained)
    assert pc.ap == pytest.approx(0.5)
    assert pc.ap_xyz == pytest.approx((0.3, 0.0, 0.4))
    # l_j = 1, 1, 2, 2: mean 1.5; sample std sqrt(4 * 0.25 / 3) = sqrt(1/3); RP = 1.5 + 3 sqrt(1/3).
    assert pc.l_mean == pytest.approx(1.5)
    assert pc.s_l == pytest.approx(np.sqrt(1 / 3))
    assert pc.rp == pytest.approx(1.5 + 3 * np.sqrt(1 / 3))
    assert pc.n == 4 and pc.ap_abc is None


def test_orientation_accuracy_and_repeatability() -> None:
    rc = se3.rpy_matrix(0.1, -0.2, 0.3)
    devs = np.array([[1e-3, 0, 0], [3e-3, 0, 0], [2e-3, 1e-3, 0], [2e-3, -1e-3, 0]])
    rs = np.array([se3.exp3(d) @ rc for d in devs])
    pc = pose_characteristics(np.zeros(3), np.zeros((4, 3)), rc, rs)
    assert pc.ap_abc == pytest.approx((2e-3, 0.0, 0.0), abs=1e-12)
    # a: 1, 3, 2, 2 mrad -> sample std sqrt(2/3) mrad; b: 0, 0, 1, -1 -> sqrt(2/3) mrad.
    assert pc.rp_abc == pytest.approx((3 * np.sqrt(2 / 3) * 1e-3, 3 * np.sqrt(2 / 3) * 1e-3, 0.0), abs=1e-12)
    assert pc.rp == 0.0 and pc.ap == 0.0


def test_distance_accuracy_and_repeatability_by_hand() -> None:
    c1, c2 = np.zeros(3), np.array([3.0, 4.0, 0.0])  # D_c = 5
    a1 = np.zeros((3, 3))
    a2 = np.array([[3.0, 4.0, 0.0], [6.0, 8.0, 0.0], [0.0, 0.0, 7.0]])  # D_j = 5, 10, 7
    dc = distance_characteristics(c1, c2, a1, a2)
    assert dc.commanded == pytest.approx(5.0)
    assert dc.mean == pytest.approx(22 / 3)
    assert dc.ad == pytest.approx(22 / 3 - 5)
    # per axis: mean(x1 - x2) - (xc1 - xc2) = -3 + 3 = 0; y: -4 + 4 = 0; z: -7/3 - 0.
    assert dc.ad_xyz == pytest.approx((0.0, 0.0, -7 / 3))
    d = np.array([5.0, 10.0, 7.0])
    assert dc.rd == pytest.approx(3 * np.std(d, ddof=1))


def test_standard_poses_on_the_diagonal_plane() -> None:
    p = standard_poses(np.array([1.0, 0.0, 0.5]), 0.4)
    assert p.shape == (5, 3)
    assert p[0] == pytest.approx([1.0, 0.0, 0.5])
    diagonal = np.sqrt(0.4**2 + 0.4**2 + 0.4**2)  # C1 -> C7 of the plane C1 C2 C7 C8
    corner1 = np.array([0.8, -0.2, 0.3])
    assert np.linalg.norm(p[1] - corner1) == pytest.approx(0.1 * diagonal)
    # All five on the plane through C1, C2, C7: its normal is (0, 1, -1)/sqrt(2).
    normal = np.array([0.0, 1.0, -1.0]) / np.sqrt(2)
    assert (p - p[0]) @ normal == pytest.approx(np.zeros(5), abs=1e-12)
    assert cube_corners(np.zeros(3), 2.0).min(axis=0) == pytest.approx([-1, -1, -1])
    with pytest.raises(ValueError):
        standard_poses(np.zeros(3), 0.0)


def test_multidirectional_variation() -> None:
    g = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0]])
    assert multidirectional_variation(g) == pytest.approx(np.sqrt(5))
    with pytest.raises(ValueError):
        multidirectional_variation(g[:1])


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError):
        pose_characteristics(np.zeros(3), np.zeros((0, 3)))
    with pytest.raises(ValueError):
        distance_characteristics(np.zeros(3), np.ones(3), np.zeros((2, 3)), np.zeros((3, 3)))
