"""Gravity torques from the URDF inertials (calsvc.core.gravity) against pinocchio's generalized gravity; the
start-up-free helpers of the identify path (scalar exp6 / SE(3) right Jacobian, median) against their references."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np
import pinocchio as pin
import pytest

from calsvc import robots
from calsvc.core import se3
from calsvc.core.chain import SerialChain
from calsvc.core.gravity import GravityTorques
from calsvc.core.urdf import chain_to_urdf

RNG = np.random.default_rng(17)


def pinocchio_gravity(chain: SerialChain, urdf: str, q: np.ndarray, payload: float = 0.0,
                      payload_com: Sequence[float] = (0.0, 0.0, 0.0), gravity: Sequence[float] = (0, 0, -9.81)
                      ) -> np.ndarray:
    """The reference: pinocchio's computeGeneralizedGravity of the URDF (+ a payload sphere at the tip)."""
    model = pin.buildModelFromXML(urdf)
    model.gravity.linear = np.asarray(gravity, dtype=float)
    if payload > 0:
        frame = model.frames[model.getFrameId(chain.tip_frame)]
        placement = frame.placement * pin.SE3(np.eye(3), np.asarray(payload_com, dtype=float))
        model.appendBodyToJoint(frame.parentJoint, pin.Inertia.FromSphere(payload, 0.05), placement)
    data = model.createData()
    joints = [model.joints[model.getJointId(j.name)] for j in chain.joints]
    out = np.empty_like(q)
    full = pin.neutral(model)
    for i, row in enumerate(q):
        for joint, value in zip(joints, row, strict=True):
            if joint.nq == 2:  # a continuous joint: (cos, sin) in the configuration
                full[joint.idx_q : joint.idx_q + 2] = np.cos(value), np.sin(value)
            else:
                full[joint.idx_q] = value
        out[i] = pin.computeGeneralizedGravity(model, data, full)[[j.idx_v for j in joints]]
    return out


def random_inertials(urdf: str) -> str:
    """Every link's 1 kg at its origin replaced by a random mass at a random, rotated centre of mass."""
    def one(_: re.Match[str]) -> str:
        xyz = " ".join(f"{v:.6f}" for v in RNG.normal(0, 0.2, 3))
        rpy = " ".join(f"{v:.4f}" for v in RNG.uniform(-1, 1, 3))
        return f'<inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{RNG.uniform(0.5, 40):.4f}" />'
    out, n = re.subn(r'<inertial>\s*<mass value="1.0" />', one, urdf)
    assert n > 0
    return out


def joint_values(chain: SerialChain, n: int) -> np.ndarray:
    return chain.lower + RNG.random((n, chain.dof)) * (chain.upper - chain.lower)


@pytest.mark.parametrize("name", robots.available())
def test_gravity_torques_match_pinocchio_on_every_bundled_robot(name: str) -> None:
    chain = robots.load(name)
    q = joint_values(chain, 100)
    for urdf in (chain_to_urdf(chain), random_inertials(chain_to_urdf(chain))):
        for payload, com, g in ((0.0, (0, 0, 0), (0, 0, -9.81)), (25.0, (0.01, -0.02, 0.1), (0.4, -0.3, -9.8))):
            ours = GravityTorques(chain, urdf=urdf, payload=payload, payload_com=com, gravity=g)(q)
            ref = pinocchio_gravity(chain, urdf, q, payload, com, g)
            assert np.abs(ref).max() > 1.0  # not a trivially zero comparison
            np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9 * np.abs(ref).max())


BRANCHED = """<?xml version="1.0"?>
<robot name="branched">
  <link name="world"/>
  <link name="base"><inertial><origin xyz="0 0 0.1"/><mass value="50"/>
    <inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="world_base" type="fixed"><origin xyz="0.2 0.1 0.3" rpy="0.1 0 0.3"/>
    <parent link="world"/><child link="base"/></joint>
  <link name="l1"><inertial><origin xyz="0.05 0 0.2" rpy="0 0.4 0"/><mass value="8"/>
    <inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><origin xyz="0 0 0.4"/><parent link="base"/><child link="l1"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
  <link name="l1_cover"><inertial><origin xyz="0 0.1 0"/><mass value="2"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="l1_cover_fix" type="fixed"><origin xyz="0.1 0 0.1" rpy="0.3 0.2 0.1"/>
    <parent link="l1"/><child link="l1_cover"/></joint>
  <link name="l2"><inertial><origin xyz="0.3 0 0"/><mass value="6"/>
    <inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j2" type="revolute"><origin xyz="0 0 0.2" rpy="1.5707963 0 0"/><parent link="l1"/>
    <child link="l2"/><axis xyz="0.6 0 0.8"/><limit lower="-2" upper="2" effort="10" velocity="1"/></joint>
  <link name="slide"><inertial><origin xyz="0 0 0.05"/><mass value="3"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j3" type="prismatic"><origin xyz="0.5 0 0"/><parent link="l2"/><child link="slide"/>
    <axis xyz="1 0 0"/><limit lower="-0.2" upper="0.3" effort="10" velocity="1"/></joint>
  <link name="finger"><inertial><origin xyz="0 0.05 0"/><mass value="1.5"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="finger_joint" type="revolute"><origin xyz="0 0.1 0" rpy="0 0 0.5"/><parent link="l2"/>
    <child link="finger"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <link name="l4"><inertial><origin xyz="0 0 0.1"/><mass value="2.5"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j4" type="revolute"><origin xyz="0 0 0.1" rpy="0 -1.5707963 0"/><parent link="slide"/>
    <child link="l4"/><axis xyz="0 0 -1"/><limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
  <link name="tool"/>
  <joint name="tool_fix" type="fixed"><origin xyz="0 0 0.15" rpy="0 0 0.2"/><parent link="l4"/>
    <child link="tool"/></joint>
</robot>
"""


def test_a_tree_with_fixed_links_a_branch_a_prismatic_and_an_unaligned_axis_matches_pinocchio() -> None:
    from calsvc.core.urdf import chain_from_urdf

    chain = chain_from_urdf(BRANCHED, "tool")
    assert chain.joint_names == ["j1", "j2", "j3", "j4"]
    q = joint_values(chain, 60)
    for payload in (0.0, 7.0):
        ours = GravityTorques(chain, urdf=BRANCHED, payload=payload, payload_com=(0.02, 0.0, 0.05))(q)
        ref = pinocchio_gravity(chain, BRANCHED, q, payload, (0.02, 0.0, 0.05))
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    # A continuous joint (pinocchio: a unit-circle pair in the configuration) is a revolute one here.
    continuous = BRANCHED.replace('<joint name="j4" type="revolute">', '<joint name="j4" type="continuous">')
    assert continuous != BRANCHED
    ours = GravityTorques(chain, urdf=continuous, payload=3.0)(q)
    np.testing.assert_allclose(ours, pinocchio_gravity(chain, continuous, q, 3.0), rtol=0, atol=1e-9 * np.abs(ours).max())


def test_gravity_errors_name_the_joint_or_frame() -> None:
    chain = robots.load("irb120")
    urdf = chain_to_urdf(chain)
    with pytest.raises(ValueError, match="no joint 'joint3'"):
        GravityTorques(chain, urdf=urdf.replace('name="joint3"', 'name="elbow"'))
    with pytest.raises(ValueError, match="'joint2' is not a 1-dof joint"):
        GravityTorques(chain, urdf=re.sub(r'(name="joint2") type="revolute"', r'\1 type="fixed"', urdf))
    with pytest.raises(ValueError, match="no frame 'tool0'"):
        GravityTorques(chain, urdf=urdf.replace('"tool0"', '"flange"'), payload=5.0)


def ad_series_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Jr(xi) = sum_k (-ad xi)^k / (k+1)!: converges for every twist; exact to rounding for these sizes."""
    ad = np.zeros((6, 6))
    ad[:3, :3] = ad[3:, 3:] = se3.skew(xi[3:])
    ad[:3, 3:] = se3.skew(xi[:3])
    out, term = np.zeros((6, 6)), np.eye(6)
    for k in range(60):
        out += term / math.factorial(k + 1)
        term = term @ -ad
    return out


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 1e-3, 0.05, 0.0999, 0.1001, 0.5, 1.5, 3.0])
def test_single_twist_exp6_and_right_jacobian(scale: float) -> None:
    for _ in range(30):
        xi = np.r_[RNG.normal(0, 1, 3), RNG.normal(0, scale, 3)]
        np.testing.assert_allclose(se3.exp6(xi), pin.exp6(pin.Motion(xi)).homogeneous, rtol=0, atol=1e-12)
        # the stacked closed form cancels at small angles (1e-11 near |w| = 1e-5); the single one does not
        np.testing.assert_allclose(se3.exp6(xi), se3.exp6(xi[None])[0], rtol=0, atol=1e-9)
        jr = se3.right_jacobian_se3(xi)
        np.testing.assert_allclose(jr, ad_series_right_jacobian(xi), rtol=0, atol=1e-12)
        if scale == 0.0 or scale >= 0.3:  # pinocchio's Jexp6 loses up to 1e-5 near |w| = 1e-3
            np.testing.assert_allclose(jr, pin.Jexp6(pin.Motion(xi)), rtol=0, atol=1e-11)


def test_median_is_numpys_bit_for_bit() -> None:
    from calsvc.core.stats import median

    for n in range(1, 30):
        v = RNG.normal(size=n) * 10.0 ** RNG.integers(-6, 6)
        assert median(v) == float(np.median(v))
    assert np.isnan(median(np.array([1.0, np.nan, 2.0]))) and np.isnan(median(np.array([])))
