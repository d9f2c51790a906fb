"""Closed-form IK of arms with a spherical wrist, checked with pinocchio's forward kinematics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from calsvc import robots
from calsvc.core import closedform, ik, se3
from calsvc.core.chain import SerialChain
from calsvc.core.compensation import CompensationModel, corrected_joints
from calsvc.core.urdf import chain_to_urdf
from tests.simdata import Truth

TOOL = se3.transform(se3.exp3(np.array([0.2, -0.1, 0.3])), np.array([0.03, -0.02, 0.1]))


def _pin_tool(chain: SerialChain):  # type: ignore[no-untyped-def]
    model = pin.buildModelFromXML(chain_to_urdf(chain))
    data = model.createData()
    fid = model.getFrameId(chain.tip_frame)

    def pose(q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(model, data, q)
        out: np.ndarray = data.oMf[fid].homogeneous @ TOOL
        return out

    return pose


def _inside(chain: SerialChain, n: int, seed: int) -> np.ndarray:
    return chain.lower + (0.02 + 0.96 * np.random.default_rng(seed).random((n, 6))) * (chain.upper - chain.lower)


@pytest.mark.parametrize("name", ["irb120", "irb2000", "kr240_r2900"])
def test_every_closed_form_solution_reaches_the_pose_and_the_true_joints_are_among_them(name: str) -> None:
    chain = robots.load(name)
    structure = closedform.arm(chain, TOOL)
    assert structure is not None
    pose = _pin_tool(chain)
    q_true = _inside(chain, 60, 1)
    targets = np.array([pose(q) for q in q_true])
    solved = closedform.solutions(structure, targets)
    assert solved.shape == (60, 8, 6)
    for i, target in enumerate(targets):
        finite = [q for q in solved[i] if np.all(np.isfinite(q))]
        assert len(finite) >= 4
        for q in finite:
            reached = pose(q)
            assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-9
            assert np.linalg.norm(se3.log3(reached[:3, :3] @ target[:3, :3].T)) < 1e-9
        turns = np.abs(np.mod(np.array(finite) - q_true[i] + np.pi, 2 * np.pi) - np.pi)
        assert turns.max(axis=1).min() < 1e-6  # near a wrist singularity q4 and q6 are ill-conditioned


def test_nearest_within_keeps_the_limits_and_uses_the_extra_turns_of_a_wide_joint() -> None:
    chain = robots.load("irb120")  # joint 6: +-400 deg
    structure = closedform.arm(chain)
    assert structure is not None
    q_true = _inside(chain, 200, 2)
    solved = closedform.solutions(structure, ik.chain_kinematics(chain)(q_true)[0])
    mid = ik.spread_seeds(chain.lower, chain.upper, 1)[0]
    q, ok = closedform.nearest_within(solved, mid, chain.lower, chain.upper)
    assert ok.all() and chain.within_limits(q).all()
    # Nearest: no in-limit solution or 2 pi shift of one is nearer the middle.
    for i in range(0, 200, 20):
        for cand in solved[i]:
            if not np.all(np.isfinite(cand)):
                continue
            for turn in (-2, -1, 0, 1, 2):
                other = cand.copy()
                other[5] += 2 * np.pi * turn
                if chain.within_limits(other[None])[0]:
                    assert np.sum((q[i] - mid) ** 2) <= np.sum((other - mid) ** 2) + 1e-12
    # Joint 6's extra turns are used where the limits need them: a solution at +-pi shifted in.
    near_limit = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, -7.0]])
    shifted, inside = closedform.nearest_within(solved[:1, :1] * 0 + np.array([0, 0, 0, 0, 0, 3.0]), near_limit[0],
                                                chain.lower, chain.upper)
    assert inside.all() and np.isclose(shifted[0, 5], 3.0 - 2 * np.pi)


@pytest.mark.parametrize("name", ["ur10e", "panda"])
def test_arms_of_another_structure_have_no_closed_form(name: str) -> None:
    assert closedform.arm(robots.load(name)) is None


def test_a_calibrated_arm_starts_from_its_ideal_arm_and_every_unseeded_pose_converges() -> None:
    """A true robot (joint placement errors, joint offsets: not of the exact structure) compensated
    without seeds: every pose reached within 10 um / 1 urad by pinocchio on the same chain."""
    truth = Truth(robots.load("irb120"), seed=3)
    real = truth.chain
    assert closedform.arm(real, TOOL) is not None  # within the tolerances: its ideal arm
    pose = _pin_tool(real)
    q_true = _inside(real, 300, 4)
    targets = np.array([pose(q) for q in q_true])
    model = CompensationModel(calibrated=real, nominal=real, tool=TOOL)
    comp = corrected_joints(model, targets)
    assert comp.closed_form and comp.converged.all()
    assert real.within_limits(comp.q).all()
    for q, target in zip(comp.q, targets, strict=True):
        reached = pose(q)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 10e-6
        assert np.linalg.norm(se3.log3(reached[:3, :3] @ target[:3, :3].T)) < 1e-6
    # The configuration is the ideal arm's in-limit solution nearest the middle of the ranges:
    # joints 1-3 and 5 a few hundredths of a radian from it (this truth's errors are several times
    # a real robot's; near q5 = 0 joints 4 and 6 trade off), other configurations far away.
    structure = closedform.arm(real, TOOL)
    assert structure is not None
    mid = ik.spread_seeds(real.lower, real.upper, 1)[0]
    start, ok = closedform.nearest_within(closedform.solutions(structure, targets), mid, real.lower, real.upper)
    # (Near a limit the ideal arm's solution may fall just outside it: those start elsewhere.)
    assert ok.mean() > 0.95
    near = np.abs(comp.q - start)[:, [0, 1, 2, 4]].max(axis=1) < 0.1
    assert near[ok].mean() >= 0.98


def test_the_solution_near_a_seed_is_in_the_seeds_branch() -> None:
    chain = robots.load("kr240_r2900")
    structure = closedform.arm(chain, TOOL)
    assert structure is not None
    q_true = _inside(chain, 300, 5)
    targets = ik.chain_kinematics(chain, TOOL)(q_true)[0]
    seeds = q_true + np.random.default_rng(6).normal(0.0, 0.05, q_true.shape)
    near = closedform.solution_near(structure, targets, seeds)
    turns = np.abs(np.mod(near - q_true + np.pi, 2 * np.pi) - np.pi)
    # Near a singularity two roots are both near the seed (an elbow at 0.017 and 0.051 rad for a
    # seed at 0.081): the nearer is taken, not the one the pose came from.
    assert (turns.max(axis=1) < 1e-6).mean() > 0.98
    assert np.abs(np.mod(near - seeds + np.pi, 2 * np.pi) - np.pi).max() < 0.3
    # And (chosen joint by joint) it is the one of the full set nearest the seed.
    full = closedform.solutions(structure, targets)
    dist = np.sum((np.mod(full - seeds[:, None] + np.pi, 2 * np.pi) - np.pi) ** 2, axis=2)
    nearest = full[np.arange(300), np.argmin(np.where(np.isfinite(dist), dist, np.inf), axis=1)]
    assert (np.abs(np.mod(nearest - near + np.pi, 2 * np.pi) - np.pi).max(axis=1) < 1e-9).mean() > 0.98
