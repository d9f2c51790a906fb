"""Multi-marker identification and occlusion on the ENSTA worlds (7 spheres on the tool)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from calsvc import robots
from calsvc.bus.messages import CampaignStart
from calsvc.campaign.engine import Devices, Runner
from calsvc.campaign.journal import Journal
from calsvc.campaign.plans import RandomPlan, expand
from calsvc.campaign.safety import Safety
from calsvc.config import CellConfig, parse_config
from calsvc.core import se3
from calsvc.core.frames import register
from calsvc.core.identify import calibrate
from calsvc.core.observations import Observations
from calsvc.daemon import Daemon
from calsvc.demo import free_port
from calsvc.demo_ensta import ensta_config, floor_fit, nominal_markers, truth_model
from calsvc.sim import World
from calsvc.sim.cells import idealised, preset
from calsvc.sim.plugins import SimInstrument, SimRobot

SPHERES = [f"m{i}" for i in range(1, 8)]


def observe(world: World, qs: np.ndarray) -> Observations:
    """What the cameras see: every sphere in line of sight, the hidden ones simply absent."""
    pose, q_rows, names, pos = [], [], [], []
    for i, q in enumerate(qs):
        world.move_joints(q)
        for m in SPHERES:
            if world.visible("optitrack", m):
                pose.append(i)
                q_rows.append(world.encoder_joints())
                names.append(m)
                pos.append(world.measure("optitrack", m)[0])
    return Observations(pose=np.array(pose), q=np.array(q_rows), marker=tuple(names), position=np.array(pos),
                        sigma=np.full(len(names), world.instruments["optitrack"].noise.sigma))


def random_poses(chain: Any, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi)
    return rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (n, chain.dof))


def test_multi_marker_identification_recovers_every_sphere_offset() -> None:
    # The multi-marker model on a cell with exactly what it models (no reducer errors, compliance,
    # warm-up or camera distortion): the offsets must come back to the noise's tens of micrometres.
    world = World(idealised(preset("ensta-ur10e", seed=11), keep=("repeatability", "encoder_resolution")))
    chain = robots.load("ur10e")
    cal = observe(world, random_poses(chain, 70, 1))
    fresh = observe(world, random_poses(chain, 30, 2))
    assert cal.rows < 70 * 7  # some spheres were hidden by the links
    nominal = {m: np.array(xyz) for m, xyz in nominal_markers("ensta-ur10e").items()}
    result = calibrate(chain, cal, fresh, marker0=nominal)
    # The offsets are known up to the frame of the last link (a rigid motion the kinematic parameters
    # absorb), so compare the constellation after registering it onto the true one.
    ident = np.array([result.markers[m][:3, 3] for m in SPHERES])
    true = np.array([world.markers[m][:3, 3] for m in SPHERES])
    nom = np.array([nominal[m] for m in SPHERES])
    t = register(ident, true)
    recovered = np.linalg.norm(ident @ t[:3, :3].T + t[:3, 3] - true, axis=1)
    t_nom = register(nom, true)
    nominal_error = np.linalg.norm(nom @ t_nom[:3, :3].T + t_nom[:3, 3] - true, axis=1)
    # 0.1 mm single-frame noise over ~60 sightings of each sphere: tens of micrometres.
    assert np.all(recovered < 60e-6), recovered
    assert np.mean(nominal_error) > 10 * np.mean(recovered)
    # Each sphere is predicted on fresh poses as well as the world's own model fitted to the same data.
    model = truth_model(world, "optitrack", SPHERES, full_pose=False)
    truth = model.predict(np.zeros(model.size), fresh)[:, :3, 3]
    floor = np.linalg.norm(model.predict(floor_fit(model, cal), fresh)[:, :3, 3] - truth, axis=1)
    err = np.linalg.norm(result.predict(fresh) - truth, axis=1)
    names = np.array(fresh.marker)
    for m in SPHERES:
        assert np.mean(err[names == m]) < 1.2 * np.mean(floor[names == m]) + 3e-6, m
        assert np.mean(err[names == m]) < 80e-6, m
        stats = result.per_marker[m]
        assert stats["validation_after"].mean < 0.25e-3 < stats["validation_before"].mean
    assert result.identifiability.rank == 45


def test_occluded_spheres_are_absent_never_wrong(tmp_path: Path) -> None:
    """Through the NatNet emulator and driver in a daemon: line of sight plus a sphere forced hidden."""
    config = parse_config(ensta_config("ensta-panda", tmp_path, f"tcp/127.0.0.1:{free_port()}", seed=4),
                          "test configuration")
    daemon = Daemon(config).start()
    try:
        cell = daemon.cells["ensta-panda"]
        assert cell.devices is not None, cell.error
        camera = cell.emulators[0]
        camera.occluded.add("m3")
        cid = cell.start_campaign(CampaignStart(calibration=[RandomPlan(count=14, seed=9)], validation=[],
                                                identify=False))
        assert cell.runner is not None
        cell.runner.join(60)
        journal = cell.journal
        obs = journal.observations(cid, "calibration")
        poses = [p for p in journal.poses(cid) if p.status == "measured"]
        world = cell.world
    finally:
        daemon.stop()
    assert obs is not None and len(poses) >= 10
    assert "m3" not in obs.marker
    names = np.array(obs.marker)
    hidden_by_links = 0
    for p in poses:
        world.move_joints(np.array(p.q))
        seen = {m for m in SPHERES if m != "m3" and world.visible("optitrack", m)}
        hidden_by_links += len(SPHERES) - 1 - len(seen)
        assert set(names[obs.pose == p.idx]) == seen, p.idx
    assert hidden_by_links > 0  # the line-of-sight model did hide some
    # Every sphere that is reported is where it is: within the camera noise and what the geometric truth
    # does not hold (reducers, compliance, warm-up, the camera's distortion: tenths of a millimetre); a
    # sphere reported for another would be off by their 40+ mm spacing.
    model = truth_model(world, "optitrack", obs.markers, full_pose=False)
    err = np.linalg.norm(model.predict(np.zeros(model.size), obs)[:, :3, 3] - obs.position, axis=1)
    assert np.max(err) < 1e-3


class FlickeringCamera(SimInstrument):
    """Sees sphere m2 only in every other measurement (a sphere at the edge of an occlusion)."""

    def __init__(self, world: World) -> None:
        super().__init__(SimInstrument.Config(instrument="optitrack"), world=world)
        self.calls = 0

    def measure(self, markers: Any = None) -> Any:
        self.calls += 1
        out = super().measure(markers)
        return [m for m in out if m.marker != "m2" or self.calls % 2]


def test_a_flickering_sphere_is_remeasured_then_left_out_of_the_pose(tmp_path: Path) -> None:
    world = World(preset("ensta-panda", seed=3))
    chain = robots.load("panda")
    markers = {m: list(xyz) for m, xyz in nominal_markers("ensta-panda").items()}
    config = CellConfig.model_validate({
        "robot": {"driver": "sim"}, "instruments": [{"driver": "sim"}], "model": {"robot": "panda"},
        "markers": markers, "measure": {"repeats": 3, "remeasure": 1},
        "sim": {"preset": "ensta-panda", "seed": 3}})
    safety = Safety.for_cell(chain, config)
    poses = list(expand(RandomPlan(count=3, seed=5), safety, "calibration"))
    robot, camera = SimRobot(SimRobot.Config(), world=world), FlickeringCamera(world)
    robot.connect()
    camera.connect()
    journal = Journal(tmp_path / "journal.sqlite")
    journal.create("c1", "ensta-panda", 5, CampaignStart(calibration=[], validation=[], identify=False).model_dump(),
                   poses, {"campaign": "c1"})
    from calsvc.io.models import load_model

    runner = Runner("ensta-panda", config, safety, Devices(robot, {"optitrack": camera}), journal, "c1",
                    lambda _topic, _msg: None, tmp_path / "results", load_model(robot="panda").urdf, world)
    t0 = time.monotonic()
    runner.start()
    runner.join(20)
    assert time.monotonic() - t0 < 20
    assert journal.counts("c1") == {"measured": 3}
    obs = journal.observations("c1", "calibration")
    assert obs is not None
    assert "m2" not in obs.marker and set(obs.marker) == set(SPHERES) - {"m2"}
    assert camera.calls == 3 * 2 * 3  # 3 poses x 2 rounds x 3 repeats: remeasured once, then kept without m2
    assert np.all(obs.sigma is not None)


def test_a_pose_with_only_flickering_spheres_is_skipped_not_averaged(tmp_path: Path) -> None:
    world = World(preset("ensta-panda", seed=3))
    chain = robots.load("panda")
    config = CellConfig.model_validate({
        "robot": {"driver": "sim"}, "instruments": [{"driver": "sim"}], "model": {"robot": "panda"},
        "markers": {"m2": list(nominal_markers("ensta-panda")["m2"])}, "measure": {"repeats": 2, "remeasure": 1},
        "sim": {"preset": "ensta-panda", "seed": 3}})
    safety = Safety.for_cell(chain, config)
    poses = list(expand(RandomPlan(count=2, seed=5), safety, "calibration"))
    robot, camera = SimRobot(SimRobot.Config(), world=world), FlickeringCamera(world)
    robot.connect()
    camera.connect()
    journal = Journal(tmp_path / "journal.sqlite")
    journal.create("c1", "ensta-panda", 5, CampaignStart(calibration=[], validation=[], identify=False).model_dump(),
                   poses, {"campaign": "c1"})
    from calsvc.io.models import load_model

    runner = Runner("ensta-panda", config, safety, Devices(robot, {"optitrack": camera}), journal, "c1",
                    lambda _topic, _msg: None, tmp_path / "results", load_model(robot="panda").urdf, world)
    runner.start()
    runner.join(20)
    rows = journal.poses("c1")
    assert [r.status for r in rows] == ["skipped", "skipped"]
    assert "m2 in 1 of 2 repeats" in rows[0].reason
    assert journal.observations("c1", "calibration") is None


def test_an_untracked_rigid_body_skips_the_pose_a_tracked_one_gives_full_poses(tmp_path: Path) -> None:
    config = parse_config(ensta_config("ensta-panda", tmp_path, f"tcp/127.0.0.1:{free_port()}", seed=4,
                                       full_pose=True), "test configuration")
    daemon = Daemon(config).start()
    try:
        cell = daemon.cells["ensta-panda"]
        assert cell.devices is not None, cell.error
        camera = cell.emulators[0]
        camera.scene.line_of_sight = False  # only the forced occlusions count here
        results = {}
        for hidden in (["m2", "m3", "m4", "m5", "m6"], ["m2", "m3", "m4", "m5"]):
            camera.occluded.clear()
            camera.occluded.update(hidden)
            cid = cell.start_campaign(CampaignStart(calibration=[RandomPlan(count=3, seed=9)], validation=[],
                                                    identify=False))
            assert cell.runner is not None
            cell.runner.join(60)
            results[len(hidden)] = (cell.journal.poses(cid), cell.journal.observations(cid, "calibration"))
        world = cell.world
    finally:
        daemon.stop()
    # Two spheres in sight: Motive cannot solve the body; nothing is journalled, the poses are skipped.
    poses, obs = results[5]
    assert [p.status for p in poses] == ["skipped"] * 3 and obs is None
    # Three in sight: tracked, a full pose per configuration, where the m1 frame truly is.
    poses, obs = results[4]
    assert [p.status for p in poses] == ["measured"] * 3
    assert obs is not None and obs.full_pose and set(obs.marker) == {"m1"}
    model = truth_model(world, "optitrack", ["m1"], full_pose=True)
    truth = model.predict(np.zeros(model.size), obs)
    assert np.max(np.linalg.norm(truth[:, :3, 3] - obs.position, axis=1)) < 1e-3  # as above
    assert obs.quaternion is not None
    measured = se3.quat_to_matrix(obs.quaternion)
    angles = np.linalg.norm(se3.log3(np.swapaxes(measured, -1, -2) @ truth[:, :3, :3]), axis=-1)
    assert np.max(angles) < 1e-3
