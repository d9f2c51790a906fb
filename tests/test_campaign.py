"""Plans, IK, safety and the campaign engine (in-process, sim devices, scripted faults)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calsvc import robots
from calsvc.campaign.engine import Devices, Runner
from calsvc.campaign.journal import Journal
from calsvc.campaign.plans import FilePlan, GridPlan, JointsPlan, MottaPlan, PlanError, RandomPlan, expand
from calsvc.campaign.safety import Safety
from calsvc.config import CellConfig
from calsvc.core.ik import point_jacobian, solve_position
from calsvc.errors import DeviceTimeout, LimitViolation
from calsvc.sim import World
from calsvc.sim.cells import preset
from calsvc.sim.plugins import SimInstrument, SimRobot

CHAIN = robots.load("irb2000")
MARKER = [0.0, 0.0, 0.05]


def cell_config(**extra: Any) -> CellConfig:
    data = {"robot": {"driver": "sim"}, "instruments": [{"driver": "sim"}], "model": {"robot": "irb2000"},
            "markers": {"tcp": MARKER}, "retries": {"device": 2, "delay": 0.0},
            "sim": {"preset": "motta", "seed": 1}}
    data.update(extra)
    return CellConfig.model_validate(data)


SAFETY = Safety.for_cell(CHAIN, cell_config())


# --- IK -------------------------------------------------------------------------------------------
def test_point_jacobian_matches_finite_differences() -> None:
    q = np.array([0.3, -0.2, 0.4, 0.5, -0.6, 0.7])
    off = np.array(MARKER)
    p, jac = point_jacobian(CHAIN, q, off)
    eps = 1e-7
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        p2, _ = point_jacobian(CHAIN, q + dq, off)
        assert np.allclose((p2 - p) / eps, jac[:, j], atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-0.8, 0.8), min_size=6, max_size=6))
def test_ik_reaches_fk_of_a_reachable_pose_within_limits(qs: list[float]) -> None:
    q_true = np.clip(np.array(qs), CHAIN.lower, CHAIN.upper)
    target = CHAIN.fk(q_true)[:3, :3] @ np.array(MARKER) + CHAIN.fk(q_true)[:3, 3]
    seed = q_true + 0.15
    res = solve_position(CHAIN, target, seed, np.array(MARKER))
    assert res.converged and res.error < 1e-7
    assert bool(CHAIN.within_limits(res.q))


def test_ik_reports_an_unreachable_target() -> None:
    res = solve_position(CHAIN, np.array([5.0, 0.0, 1.0]), np.zeros(6))
    assert not res.converged and res.error > 2.0 and bool(CHAIN.within_limits(res.q))


# --- plans ----------------------------------------------------------------------------------------
def test_motta_plan_is_three_cubes_of_27_and_two_of_9() -> None:
    poses = list(expand(MottaPlan(), SAFETY, "calibration"))
    regions = [p.region for p in poses]
    assert len(poses) == 99
    assert [regions.count(f"central-{i}") for i in (1, 2, 3)] == [27, 27, 27]
    assert [regions.count(f"external-{i}") for i in (1, 2)] == [9, 9]
    assert all(p.reason is None and p.set == "calibration" for p in poses)
    pts = np.array([SAFETY.points(np.array(p.q))[1] for p in poses])
    cube = pts[:27]
    spacing = np.unique(np.round(cube - cube.min(axis=0), 4))
    assert len(spacing) == 3  # a 3x3x3 grid: three distinct offsets on every axis


def test_random_plans_respect_limits_and_envelope_and_are_reproducible() -> None:
    env = {"envelope": {"min": [-1.5, -1.5, 0.5], "max": [1.5, 1.5, 2.0]},
           "joint_limits_deg": {"1": [-90, 90]}}
    safety = Safety.for_cell(CHAIN, cell_config(safety=env))
    a = list(expand(RandomPlan(count=40, seed=3), safety, "validation"))
    b = list(expand(RandomPlan(count=40, seed=3), safety, "validation"))
    assert a == b and len(a) == 40
    for p in a:
        q = np.array(p.q)
        assert -np.pi / 2 <= q[0] <= np.pi / 2
        assert safety.envelope is not None and safety.envelope.contains(safety.points(q))
    grid = list(expand(GridPlan(min=(0.8, -0.3, 0.9), max=(1.2, 0.3, 1.3), counts=(2, 2, 2)), safety, "calibration"))
    assert len(grid) == 8 and all(p.reason is None for p in grid)


def test_unreachable_and_unsafe_poses_carry_their_reason() -> None:
    far = list(expand(GridPlan(min=(4.0, 0, 1.0), max=(4.0, 0, 1.0), counts=(1, 1, 1)), SAFETY, "calibration"))
    assert far[0].reason is not None and far[0].reason.startswith("unreachable")
    out = list(expand(JointsPlan(poses=[[0, 0, 3.0, 0, 0, 0]]), SAFETY, "calibration"))
    assert "joint limits" in str(out[0].reason)
    with pytest.raises(PlanError):
        list(expand(JointsPlan(poses=[[0.0, 0.0]]), SAFETY, "calibration"))


def test_pose_file_plan(tmp_path: Path) -> None:
    path = tmp_path / "poses.csv"
    path.write_text("q1,q2,q3,q4,q5,q6,set\n0,0.1,0.1,0,0.3,0,calibration\n0.2,0.1,0.1,0,0.3,0,validation\n")
    poses = list(expand(FilePlan(path=str(path)), SAFETY, "calibration"))
    assert [p.set for p in poses] == ["calibration", "validation"] and poses[1].q[0] == 0.2
    path.write_text("q1,q2\n0,0\n")
    with pytest.raises(PlanError, match="poses.csv:2"):
        list(expand(FilePlan(path=str(path)), SAFETY, "calibration"))


def test_safety_never_clamps() -> None:
    with pytest.raises(LimitViolation):
        SAFETY.check(np.array([0, 0, 2.0, 0, 0, 0]))
    with pytest.raises(LimitViolation):
        SAFETY.check(np.array([0.0] * 5))


# --- the engine -----------------------------------------------------------------------------------
class FlakyRobot(SimRobot):
    """A sim robot whose moves time out while ``failing`` is set; records every target it was sent."""

    def __init__(self, world: World) -> None:
        super().__init__(SimRobot.Config(), world=world)
        self.failing = False
        self.sent: list[list[float]] = []

    def move_joints(self, q: np.ndarray) -> None:
        self.sent.append([float(v) for v in q])
        if self.failing:
            raise DeviceTimeout("no reply from the controller")
        super().move_joints(q)


class NoisyInstrument(SimInstrument):
    """Adds one wild reading every ``wild_every`` measurements (spread far above the stated sigma)."""

    def __init__(self, world: World, wild_every: int) -> None:
        super().__init__(SimInstrument.Config(instrument="romer"), world=world)
        self.calls = 0
        self.wild_every = wild_every

    def measure(self, markers: Any = None) -> Any:
        self.calls += 1
        out = super().measure(markers)
        if self.wild_every and self.calls % self.wild_every == 0:
            from dataclasses import replace

            out = [replace(m, position=(m.position[0] + 0.002, m.position[1], m.position[2])) for m in out]
        return out


def make_runner(tmp_path: Path, poses: Any, robot: Any = None, instrument: Any = None, identify: bool = False,
                **extra: Any) -> tuple[Runner, Journal, list[tuple[str, Any]]]:
    from calsvc.bus.messages import CampaignStart
    from calsvc.io.models import load_model

    world = World(preset("motta", seed=1))
    robot = robot(world) if callable(robot) else SimRobot(SimRobot.Config(), world=world)
    instrument = instrument(world) if callable(instrument) else SimInstrument(
        SimInstrument.Config(instrument="romer"), world=world)
    robot.connect()
    instrument.connect()
    config = cell_config(**extra)
    journal = Journal(tmp_path / "journal.sqlite")
    request = CampaignStart(calibration=[], validation=[], identify=identify)
    journal.create("c1", "motta", 5, request.model_dump(), poses, {"campaign": "c1"})
    emitted: list[tuple[str, Any]] = []
    runner = Runner("motta", config, Safety.for_cell(CHAIN, config), Devices(robot, {"romer": instrument}), journal,
                    "c1", lambda topic, msg: emitted.append((topic, msg)), tmp_path / "results",
                    load_model(robot="irb2000").urdf, world)
    return runner, journal, emitted


def wait_for(predicate: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_device_fault_is_retried_then_pauses_then_resumes_at_that_pose(tmp_path: Path) -> None:
    poses = list(expand(RandomPlan(count=6, seed=2), SAFETY, "calibration"))
    holder: dict[str, FlakyRobot] = {}

    def robot(world: World) -> FlakyRobot:
        holder["r"] = FlakyRobot(world)
        return holder["r"]

    runner, journal, emitted = make_runner(tmp_path, poses, robot=robot)
    flaky = holder["r"]
    flaky.failing = True
    runner.start()
    wait_for(lambda: runner.status == "paused")
    assert len(flaky.sent) == 3  # one attempt + two retries, then pause
    assert "DeviceTimeout" in runner.reason and "after 3 attempts" in runner.reason
    assert journal.campaign("c1").status == "paused"  # type: ignore[union-attr]
    assert journal.counts("c1") == {"pending": 6}
    # The status changes first, then the progress message goes out (under the same lock): wait for it.
    wait_for(lambda: any(topic == "progress" and msg.status == "paused" and "DeviceTimeout" in msg.reason
                         for topic, msg in list(emitted)))
    flaky.failing = False
    runner.resume()
    runner.join(10)
    assert journal.campaign("c1").status == "done"  # type: ignore[union-attr]
    assert journal.counts("c1") == {"measured": 6}
    assert flaky.sent[3] == flaky.sent[0]  # resumed at the very pose that failed


def test_spread_above_the_stated_sigma_is_remeasured_then_skipped(tmp_path: Path) -> None:
    poses = list(expand(RandomPlan(count=3, seed=4), SAFETY, "calibration"))
    # Every 2nd reading is 2 mm off: each round of 3 repeats has one wild reading -> always rejected.
    runner, journal, _ = make_runner(tmp_path, poses, instrument=lambda w: NoisyInstrument(w, 2),
                                     measure={"repeats": 3, "remeasure": 1})
    runner.start()
    runner.join(10)
    rows = journal.poses("c1")
    assert [r.status for r in rows] == ["skipped"] * 3
    assert "spread" in rows[0].reason and "2 rounds" in rows[0].reason


def test_an_occasional_wild_reading_is_remeasured_and_accepted(tmp_path: Path) -> None:
    poses = list(expand(RandomPlan(count=4, seed=4), SAFETY, "calibration"))
    runner, journal, _ = make_runner(tmp_path, poses, instrument=lambda w: NoisyInstrument(w, 4),
                                     measure={"repeats": 2, "remeasure": 3})
    runner.start()
    runner.join(10)
    assert journal.counts("c1") == {"measured": 4}
    obs = journal.observations("c1", "calibration")
    assert obs is not None and obs.rows == 4


def test_pause_abort_and_shutdown_checkpoint(tmp_path: Path) -> None:
    poses = list(expand(RandomPlan(count=30, seed=6), SAFETY, "calibration"))
    runner, journal, _ = make_runner(tmp_path, poses, measure={"settle_delay": 0.02})
    runner.start()
    wait_for(lambda: journal.counts("c1").get("measured", 0) >= 3)
    runner.pause()
    time.sleep(0.1)
    frozen = journal.counts("c1")["measured"]
    time.sleep(0.15)
    assert journal.counts("c1")["measured"] == frozen and journal.campaign("c1").status == "paused"  # type: ignore[union-attr]
    runner.resume()
    wait_for(lambda: journal.counts("c1")["measured"] >= frozen + 2)
    runner.shutdown()
    runner.join(5)
    assert not runner.alive and journal.campaign("c1").status == "running"  # resumable  # type: ignore[union-attr]
    left = journal.counts("c1")["pending"]
    assert 0 < left < 30
    # A runner on the same journal picks up where the first stopped; abort ends it.
    from calsvc.io.models import load_model

    config = cell_config(measure={"settle_delay": 0.02})
    again = Runner("motta", config, Safety.for_cell(CHAIN, config), runner.devices, journal, "c1",
                   lambda *_: None, tmp_path / "results", load_model(robot="irb2000").urdf, runner.world)
    again.start()
    wait_for(lambda: journal.counts("c1").get("pending", 0) < left)
    again.abort("operator abort")
    again.join(5)
    row = journal.campaign("c1")
    assert row is not None and row.status == "aborted" and row.reason == "operator abort"
    assert journal.documents("c1")[-1][1] == "stop"


def test_identification_after_the_poses_writes_the_result_dir(tmp_path: Path) -> None:
    poses = list(expand(MottaPlan(), SAFETY, "calibration")) + list(
        expand(RandomPlan(count=20, seed=8), SAFETY, "validation"))
    runner, journal, emitted = make_runner(tmp_path, poses, identify=True, measure={"repeats": 1})
    runner.start()
    runner.join(30)
    row = journal.campaign("c1")
    assert row is not None and row.status == "done", row.reason
    out = Path(str(row.result_dir))
    files = {p.name for p in out.iterdir()}
    # A compliant level (chosen by cross-validation on this realistic cell) adds its gravity URDF.
    assert {"cell.urdf", "robot.urdf", "report.json", "errors.csv", "model.json"} <= files
    assert files <= {"cell.urdf", "robot.urdf", "report.json", "errors.csv", "model.json", "nominal.urdf"}
    # The realistic Motta cell keeps what no geometric model holds (compliance, reducer errors, warm-up).
    stats = row.summary["statistics"]["validation"] if row.summary else None
    assert stats is not None and stats["after"]["mean"] < 0.25 * stats["before"]["mean"]
    last = [m for t, m in emitted if t == "progress"][-1]
    assert last.status == "done" and last.after is not None and last.live_error is not None
    assert last.live_error.mean > 0.5e-3  # the nominal model's error, live


def test_halt_stops_a_move_under_way_and_resume_reruns_that_pose(tmp_path: Path) -> None:
    poses = list(expand(RandomPlan(count=3, seed=12), SAFETY, "calibration"))
    runner, journal, _ = make_runner(tmp_path, poses)
    world = runner.world
    world.config.time_scale = 1.0  # real speed: a move takes seconds
    runner.start()
    wait_for(world.moving)
    t0 = time.monotonic()
    runner.halt("emergency stop requested")
    wait_for(lambda: world.stopped)
    assert time.monotonic() - t0 < 0.5
    wait_for(lambda: runner.status == "paused")
    assert runner.reason == "emergency stop requested" and journal.counts("c1") == {"pending": 3}
    world.config.time_scale = 0.0
    runner.resume()
    runner.join(10)
    assert journal.counts("c1") == {"measured": 3}


class OutputEncoders:
    """A JointSensor double: output-side encoders reading the world's true joint angles."""

    joint_indices = (1, 2)

    def __init__(self, world: World) -> None:
        self.world = world
        self.readings: list[np.ndarray] = []

    def read_joints(self) -> np.ndarray:
        q = self.world.true_joints()[list(self.joint_indices)]
        self.readings.append(q)
        return q

    def measure(self, markers: Any = None) -> list[Any]:
        from calsvc.errors import NotSupported

        raise NotSupported("joint encoders measure no markers")


def test_joint_sensor_readings_become_the_observation_joints(tmp_path: Path) -> None:
    poses = list(expand(RandomPlan(count=4, seed=3), SAFETY, "calibration"))
    runner, journal, _ = make_runner(tmp_path, poses)
    encoders = OutputEncoders(runner.world)
    runner.devices.instruments["encoders"] = encoders
    again = Runner("motta", runner.config, runner.safety, runner.devices, journal, "c1", lambda *_: None,
                   tmp_path / "results", runner.source_urdf, runner.world)
    again.start()
    again.join(10)
    assert journal.counts("c1") == {"measured": 4}
    obs = journal.observations("c1", "calibration", "romer")
    assert obs is not None and obs.rows == 4
    events = [body for _, kind, body in journal.documents("c1", "event")]
    for row, event, sensed in zip(obs.q, events, encoders.readings, strict=True):
        controller = np.array(event["q_controller"])
        assert np.allclose(row[[1, 2]], sensed) and np.allclose(row[[0, 3, 4, 5]], controller[[0, 3, 4, 5]])
        # The world has gravity deflection: the sensed joints differ from the controller's.
        assert np.max(np.abs(row[[1, 2]] - controller[[1, 2]])) > 1e-6


def test_a_robot_in_another_world_than_the_instrument_fails_with_the_reason(tmp_path: Path) -> None:
    """A plugin author's mistake: the robot moves one simulated world, the tracker measures another whose
    robot never moves (points within ~20 um). Identification must refuse it, not report `done`."""
    poses = list(expand(RandomPlan(count=40, seed=3), SAFETY, "calibration"))
    other = World(preset("motta", seed=2))
    runner, journal, _ = make_runner(tmp_path, poses, identify=True, measure={"repeats": 1},
                                     robot=lambda _w: SimRobot(SimRobot.Config(), world=other))
    runner.start()
    runner.join(30)
    row = journal.campaign("c1")
    assert row is not None and row.status == "failed"
    assert "identification:" in row.reason and "not measuring this robot's markers" in row.reason


def test_cell_priors_reach_the_identification(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown prior group"):
        cell_config(priors={"wheels": "1mm"})
    poses = list(expand(MottaPlan(), SAFETY, "calibration"))
    runner, journal, _ = make_runner(tmp_path, poses, identify=True, measure={"repeats": 1},
                                     priors={"joint-offsets": "1mrad", "joint6.": "0.2mm"})
    runner.start()
    runner.join(30)
    row = journal.campaign("c1")
    assert row is not None and row.status == "done", row.reason
    import json

    report = json.loads((Path(str(row.result_dir)) / "report.json").read_text())
    assert report["priors"]["groups"]["joint-offsets"] == pytest.approx(1e-3)
    q0 = [p for p in report["parameters"] if p["name"].endswith(".q0")]
    assert q0 and all(p["prior_std"] == pytest.approx(1e-3) and p["std"] <= 1e-3 for p in q0)


def test_status_read_while_identifying_never_pairs_the_runner_done_with_a_row_without_its_result(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The status RPC reads the journal row, then asks the live runner. A row read while the campaign was
    identifying, answered after the runner wrote ``done`` (it is still alive, loading the calibration),
    must not come out as ``done`` without the result dir and statistics (`calsvc demo --faults` saw that)."""
    import dataclasses
    import socket
    import threading

    from calsvc.bus.messages import CampaignStart
    from calsvc.campaign.cell import CellRuntime
    from calsvc.config import parse_config
    from calsvc.daemon import Daemon

    finishing, release = threading.Event(), threading.Event()
    original = CellRuntime._finished

    def held(self: CellRuntime, runner: Runner) -> None:  # the runner stays alive, its status done
        finishing.set()
        release.wait(60)
        original(self, runner)

    monkeypatch.setattr(CellRuntime, "_finished", held)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    cell = {"robot": {"driver": "sim", "world": "t-race"},
            "instruments": [{"driver": "sim", "world": "t-race", "instrument": "romer"}],
            "model": {"robot": "irb2000", "level": "geometric"}, "markers": {"tcp": MARKER},
            "measure": {"repeats": 1}, "sim": {"preset": "motta", "seed": 1, "world": "t-race"}}
    d = Daemon(parse_config({"service": {"state_dir": str(tmp_path), "zenoh": {"listen": [endpoint]}},
                             "cells": {"motta": cell}})).start()
    try:
        runtime = d.cells["motta"]
        cid = runtime.start_campaign(CampaignStart(calibration=[MottaPlan()],
                                                   validation=[RandomPlan(count=10, seed=3)]))
        assert finishing.wait(120), "the campaign did not finish"
        runner = runtime.runner
        assert runner is not None and runner.alive and runner.status == "done", runner and runner.reason
        row = runtime.campaign_row(cid)
        assert row.result_dir is not None
        # What a status request read from the journal while identification was under way.
        stale = dataclasses.replace(row, status="identifying", reason="", result_dir=None, summary=None)
        info = runtime.info(stale)
        assert info.status == "done"
        assert info.result_dir == row.result_dir and info.statistics and "validation" in info.statistics
    finally:
        release.set()
        d.stop()
