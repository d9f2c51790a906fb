"""Compensation with every model term: in a world with gravity deflection and reducer cyclic errors,
joint targets from the complete model land closer than those from the geometric part alone."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from calsvc.cli.main import main
from calsvc.io.observations import write_csv
from calsvc.sim.world import World
from tests.simdata import random_q
from tests.worlddata import GEOMETRY, QUIET, collect, world_config

SIGMA = 10e-6
PAYLOAD = 30.0


def _identify(cal_csv: Path, out: Path, level: str) -> None:
    assert main(["identify", "--robot", "irb2000", "--observations", str(cal_csv), "--marker", "tcp=0,0,0.05",
                 "--sigma", str(SIGMA), "--payload", str(PAYLOAD), "--model", level, "--out", str(out),
                 "--json"]) == 0


def test_joint_targets_from_every_term_land_closer(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    world = World(world_config("motta", seed=8, noise=SIGMA, payload=PAYLOAD, **{
        **QUIET, **GEOMETRY, "compliance": 2e-6, "cyclic_1x": 2e-4, "cyclic_2x": 2e-4}))
    cal, _ = collect(world, 80, 1)
    write_csv(tmp_path / "cal.csv", cal)
    _identify(tmp_path / "cal.csv", tmp_path / "full", "cyclic")
    _identify(tmp_path / "cal.csv", tmp_path / "geo", "geometric")
    # Targets: where the real tool is at random poses (instrument frame), those poses as seeds.
    q = random_q(world.nominal, 15, np.random.default_rng(9), 0.15)
    targets = []
    for qi in q:
        world.move_joints(qi)
        targets.append(world.true_measurement("romer", "tcp")[:3, 3])
    with (tmp_path / "targets.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z", *[f"q{i + 1}" for i in range(6)]])
        for i, (t, qi) in enumerate(zip(targets, q, strict=True)):
            w.writerow([i, *t, *qi])
    reached = {}
    for name in ("full", "geo"):
        out = tmp_path / f"{name}.csv"
        assert main(["compensate", "--model", str(tmp_path / name), "--targets", str(tmp_path / "targets.csv"),
                     "--frame", "measurement", "--out", str(out)]) == 0
        rows = list(csv.DictReader(out.read_text().splitlines()))
        assert all(r["converged"] == "1" for r in rows)
        errors = []
        for r, t in zip(rows, targets, strict=True):
            cmd = np.array([float(r[f"q{i + 1}"]) for i in range(6)])
            assert world.nominal.within_limits(cmd)
            world.move_joints(cmd)
            errors.append(np.linalg.norm(world.true_measurement("romer", "tcp")[:3, 3] - t))
        reached[name] = float(np.sqrt(np.mean(np.square(errors))))
    capsys.readouterr()
    # The geometric model leaves the deflection and the cyclic errors (~0.5 mm here); every term: ~10 um.
    assert reached["full"] < 0.1 * reached["geo"], reached
    assert reached["full"] < 3 * SIGMA, reached


def test_the_daemons_compensation_uses_the_complete_model(tmp_path: Path) -> None:
    """The daemon's compensate handler, on a calibration loaded with its model.json, commands joints
    that undo the deflection and cyclic errors; without model.json it cannot."""
    from types import SimpleNamespace

    from calsvc.bus.messages import CompensateRequest
    from calsvc.campaign.cell import Calibration
    from calsvc.core.urdf import chain_from_urdf
    from calsvc.daemon import Daemon
    from calsvc.io.modelfile import read_model_file

    world = World(world_config("motta", seed=8, noise=SIGMA, payload=PAYLOAD, **{
        **QUIET, **GEOMETRY, "compliance": 2e-6, "cyclic_1x": 2e-4, "cyclic_2x": 2e-4}))
    cal, _ = collect(world, 80, 1)
    write_csv(tmp_path / "cal.csv", cal)
    out = tmp_path / "full"
    _identify(tmp_path / "cal.csv", out, "cyclic")
    model = read_model_file(out)
    chain = chain_from_urdf((out / "robot.urdf").read_text(), "tool0")
    markers = {m: t[:3, 3] for m, t in model.markers.items()}
    nominal = world.nominal
    safety = SimpleNamespace(chain=nominal, markers={"tcp": np.array([0.0, 0.0, 0.05])}, lower=nominal.lower,
                             upper=nominal.upper, ok=lambda q: bool(nominal.within_limits(np.asarray(q))))
    q = random_q(nominal, 8, np.random.default_rng(4), 0.15)
    targets = []
    for qi in q:
        world.move_joints(qi)
        targets.append(world.true_measurement("romer", "tcp")[:3, 3])
    errors = {}
    for name, full in (("full", model), ("geometry", None)):
        calibration = Calibration("c1", out, chain, model.base, markers, {}, full)
        cell = SimpleNamespace(name="t", calibration=calibration, safety=safety, devices=None)
        reached = []
        for t, qi in zip(targets, q, strict=True):  # each from its own configuration
            request = CompensateRequest(positions=[tuple(t)], frame="measurement", seed=list(qi))
            reply = Daemon._compensate(None, cell, request)  # type: ignore[arg-type]
            assert reply.calibrated and reply.reachable == [True]
            world.move_joints(np.array(reply.joints[0]))
            reached.append(world.true_measurement("romer", "tcp")[:3, 3])
        errors[name] = float(np.sqrt(np.mean(np.sum((np.array(reached) - np.array(targets)) ** 2, axis=1))))
    assert errors["full"] < 0.1 * errors["geometry"] and errors["full"] < 3 * SIGMA, errors
