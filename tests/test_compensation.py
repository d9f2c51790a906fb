"""Compensation on the simulated cell: corrected joints and filtered targets reach the floor."""

from __future__ import annotations

import numpy as np
import pytest

from calsvc.core import se3
from calsvc.core.compensation import (
    CompensationModel,
    apply_region_offsets,
    corrected_joints,
    filtered_targets,
    offset_tcp,
    to_base,
)
from calsvc.core.identify import CalibrationResult, IdentifyOptions, calibrate
from calsvc.core.ik import solve_pose
from calsvc.core.observations import Observations
from calsvc.sim.cells import idealised, preset
from calsvc.sim.world import World
from tests.simdata import random_q

INSTRUMENT, MARKER = "at960", "smr1"


def _collect(world: World, q: np.ndarray) -> tuple[Observations, np.ndarray]:
    enc, pos, true = [], [], []
    for qi in q:
        world.move_joints(qi)
        enc.append(world.encoder_joints())
        pos.append(world.measure(INSTRUMENT, MARKER)[0])
        true.append(world.true_measurement(INSTRUMENT, MARKER)[:3, 3])
    return Observations.from_arrays(np.array(enc), np.array(pos), [MARKER]), np.array(true)


@pytest.fixture(scope="module")
def cell() -> tuple[World, CalibrationResult, float]:
    world = World(preset("irb120", seed=4))
    rng = np.random.default_rng(0)
    cal, _ = _collect(world, random_q(world.nominal, 80, rng, 0.15))
    val, val_true = _collect(world, random_q(world.nominal, 100, rng, 0.15))
    res = calibrate(world.nominal, cal, val, {MARKER: world.nominal_markers[MARKER][:3, 3]},
                    options=IdentifyOptions(default_sigma=10e-6))
    floor = float(np.sqrt(np.mean(np.sum((res.predict(val) - val_true) ** 2, axis=1))))
    return world, res, floor


def _model(world: World, res: CalibrationResult) -> CompensationModel:
    return CompensationModel(calibrated=res.chain, nominal=world.nominal, tool=res.markers[MARKER],
                             nominal_tool=world.nominal_markers[MARKER], base_in_measurement=res.base)


def _reach(world: World, q: np.ndarray) -> np.ndarray:
    out = []
    for qi in q:
        world.move_joints(qi)
        out.append(world.true_measurement(INSTRUMENT, MARKER)[:3, 3])
    return np.array(out)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def test_pose_ik_reaches_pose_targets() -> None:
    world = World(preset("kr240"))
    tool = world.nominal_markers["tcp"]
    q_true = np.radians([10.0, -60, 110, 30, 40, -20])
    target = world.nominal.fk(q_true) @ tool
    res = solve_pose(world.nominal, target, q_true + 0.2, tool)
    assert res.converged and res.position_error < 1e-8 and res.rotation_error < 1e-8
    assert np.allclose(world.nominal.fk(res.q) @ tool, target, atol=1e-8)


def test_corrected_joints_reach_desired_points_within_the_floor(cell: tuple[World, CalibrationResult, float]) -> None:
    world, res, floor = cell
    model = _model(world, res)
    rng = np.random.default_rng(7)
    q_goal = random_q(world.nominal, 25, rng, 0.2)
    desired = np.array([(res.base @ res.chain.fk(q) @ res.markers[MARKER])[:3, 3] for q in q_goal])
    targets = to_base(model, desired, "measurement")
    comp = corrected_joints(model, targets, seeds=q_goal + rng.normal(0, 0.05, q_goal.shape))
    assert comp.converged.all() and comp.residual.max() < 1e-7
    compensated = _rms(_reach(world, comp.q) - desired)
    # Uncompensated: the nominal model, with the base as registered before calibration.
    nominal = CompensationModel(calibrated=world.nominal, nominal=world.nominal,
                                tool=world.nominal_markers[MARKER], base_in_measurement=res.model.base(res.x_before))
    plain = corrected_joints(nominal, to_base(nominal, desired, "measurement"), seeds=comp.q)
    uncompensated = _rms(_reach(world, plain.q) - desired)
    assert compensated < 2.0 * floor + 10e-6
    assert uncompensated > 10 * compensated


def test_filtered_targets_make_the_nominal_controller_hit_the_point(
    cell: tuple[World, CalibrationResult, float],
) -> None:
    world, res, floor = cell
    model = _model(world, res)
    rng = np.random.default_rng(8)
    q_goal = random_q(world.nominal, 12, rng, 0.2)
    desired_m = np.array([res.base @ res.chain.fk(q) @ res.markers[MARKER] for q in q_goal])
    desired = to_base(model, desired_m, "measurement")
    out = filtered_targets(model, desired, seeds=q_goal)
    assert out.converged.all() and out.residual.max() < 1e-6
    # The controller solves the filtered targets with its nominal model; the real robot goes there.
    sent_q = [solve_pose(world.nominal, t, q, model.controller_tool).q for t, q in zip(out.targets, q_goal, strict=True)]
    reached = _reach(world, np.array(sent_q))
    filtered = _rms(reached - desired_m[:, :3, 3])
    naive_q = [solve_pose(world.nominal, t, q, model.controller_tool).q for t, q in zip(desired, q_goal, strict=True)]
    naive = _rms(_reach(world, np.array(naive_q)) - desired_m[:, :3, 3])
    assert filtered < 2.0 * floor + 10e-6
    assert naive > 10 * filtered
    # Position-only targets work the same way.
    pos = filtered_targets(model, desired[:, :3, 3], seeds=q_goal)
    assert pos.residual.max() < 1e-6


def test_region_offset_as_target_shift_equals_tcp_redefinition() -> None:
    world = World(preset("kr240"))
    tcp = world.nominal_markers["tcp"]
    target = world.nominal.fk(np.radians([0.0, -50, 130, 0, -80, 0])) @ tcp
    offset = np.array([0.8e-3, -1.2e-3, 0.0])
    seed = np.radians([0.0, -50, 130, 0, -80, 0])
    a = solve_pose(world.nominal, target, seed, offset_tcp(tcp, offset)).q
    b = solve_pose(world.nominal, apply_region_offsets(target[None], offset[None])[0], seed, tcp).q
    flange_a, flange_b = world.nominal.fk(a), world.nominal.fk(b)
    assert np.allclose(flange_a, flange_b, atol=1e-8)
    assert np.allclose(apply_region_offsets(np.zeros((1, 3)), offset[None]), -offset[None])


def test_to_base_round_trip() -> None:
    world = World(preset("irb120"))
    base = se3.transform(se3.rpy_matrix(0.1, -0.2, 2.0), np.array([1.0, 2.0, 0.3]))
    model = CompensationModel(world.nominal, world.nominal, base_in_measurement=base)
    pts = np.array([[0.3, 0.1, 0.5]])
    assert np.allclose(to_base(model, (base[:3, :3] @ pts.T).T + base[:3, 3], "measurement"), pts)
    pose = np.eye(4)[None]
    assert np.allclose(to_base(model, base @ pose, "measurement"), pose)
    with pytest.raises(ValueError):
        to_base(model, pts, "tool")


def test_compliant_calibration_compensates_the_gravity_deflection() -> None:
    from calsvc.core.compliance import GravityTorques, calibrate_compliant, deflection_function

    # Deflection compensation on a cell whose only non-geometric error is compliance.
    world = World(idealised(preset("kr240", seed=1), keep=("compliance", "repeatability", "encoder_resolution")))
    rng = np.random.default_rng(2)
    enc, pos = [], []
    for qi in random_q(world.nominal, 100, rng, 0.15):
        world.move_joints(qi)
        enc.append(world.encoder_joints())
        pos.append(world.measure("at960", "tcp")[0])
    obs = Observations.from_arrays(np.array(enc), np.array(pos), ["tcp"])
    res = calibrate_compliant(world.nominal, obs, GravityTorques(world.nominal, payload=150.0),
                              marker0={"tcp": world.nominal_markers["tcp"][:3, 3]},
                              options=IdentifyOptions(default_sigma=15e-6))
    deflection = deflection_function(res)
    assert deflection is not None
    q_goal = random_q(world.nominal, 10, rng, 0.2)
    desired = np.array([(res.base @ res.chain.fk(q) @ res.markers["tcp"])[:3, 3] for q in q_goal])

    def error(model: CompensationModel) -> float:
        comp = corrected_joints(model, to_base(model, desired, "measurement"), seeds=q_goal)
        reached = []
        for q in comp.q:
            world.move_joints(q)
            reached.append(world.true_measurement("at960", "tcp")[:3, 3])
        return _rms(np.array(reached) - desired)

    rigid = CompensationModel(res.chain, world.nominal, res.markers["tcp"], base_in_measurement=res.base)
    compliant = CompensationModel(res.chain, world.nominal, res.markers["tcp"], base_in_measurement=res.base,
                                  deflection=deflection)
    with_c, without_c = error(compliant), error(rigid)
    assert with_c < 0.1e-3
    assert without_c > 3 * with_c
