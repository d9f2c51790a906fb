"""A simulated cell's sim drivers measure the cell's own world; unknown worlds and instruments are refused.

The trap this guards: ``robot = {driver = "sim"}`` without ``world =`` used to drive a separate
"default" IRB2000 world, so the instrument measured a marker that never moved and a KR240 plan was
checked against IRB2000 limits, and the campaign still ended "done".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calsvc.campaign.cell import CellRuntime
from calsvc.campaign.journal import Journal
from calsvc.config import ConfigError, parse_config
from calsvc.errors import NotSupported
from calsvc.plugins import registry
from calsvc.sim import World, worlds
from calsvc.sim.cells import preset
from calsvc.sim.plugins import SimInstrument, SimRobot
from calsvc.sim.world import UnknownName

KR240 = {"robot": {"driver": "sim"}, "instruments": [{"driver": "sim"}], "model": {"robot": "kr240_r2900"},
         "markers": {"tcp": [0.0, 0.0, 0.4]}, "sim": {"preset": "kr240", "seed": 4}}


def config(cells: dict[str, Any]) -> Any:
    return parse_config({"cells": cells}, "cell.toml")


def refused(cells: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as exc:
        config(cells)
    return str(exc.value)


def test_sim_devices_without_world_are_bound_to_their_cells_world(tmp_path: Path) -> None:
    cfg = config({"drill": KR240})
    cell = cfg.cells["drill"]
    assert cell.robot["world"] == "drill"
    assert cell.instruments[0] == {"driver": "sim", "world": "drill", "instrument": "at960"}
    runtime = CellRuntime("drill", cell, Journal(tmp_path / "j.sqlite"), tmp_path, lambda *a: None, registry())
    try:
        runtime.open()
        assert runtime.devices is not None, runtime.error
        robot, tracker = runtime.devices.robot, runtime.devices.instruments["sim"]
        assert robot.world is runtime.world and tracker.world is runtime.world
        assert runtime.world.nominal.name == robot.world.nominal.name  # the KR240, not an IRB2000
        before = tracker.measure(["tcp"])[0].position
        q = np.array([0.3, -1.2, 1.0, 0.2, 0.5, -0.4])
        robot.move_joints(q)
        after = tracker.measure(["tcp"])[0].position
        truth = runtime.world.true_measurement("at960", "tcp")[:3, 3]
        assert np.linalg.norm(np.subtract(after, before)) > 0.1  # the marker moved with the robot
        assert np.allclose(after, truth, atol=10 * tracker.measure(["tcp"])[0].uncertainty)
    finally:
        runtime.close()
        worlds.remove("drill")


def test_an_unknown_world_is_refused_with_the_known_ones() -> None:
    cell = KR240 | {"robot": {"driver": "sim", "world": "default"}}
    assert refused({"drill": cell}) == "cell.toml: cells.drill.robot.world: no simulated world 'default' (known: drill)"


def test_a_sim_device_without_any_world_is_refused() -> None:
    cell = {k: v for k, v in KR240.items() if k != "sim"}
    msg = refused({"drill": cell})
    assert msg.startswith("cell.toml: cells.drill.robot: a sim robot needs a simulated world: add [cells.drill.sim]")


def test_a_world_of_another_robot_than_the_model_is_refused() -> None:
    msg = refused({"drill": KR240 | {"sim": {"preset": "motta"}}})
    assert "world 'drill' simulates robot irb2000, but the cell's model is kr240_r2900" in msg


def test_an_instrument_the_world_lacks_is_refused_naming_the_world_instruments() -> None:
    msg = refused({"drill": KR240 | {"instruments": [{"driver": "sim", "instrument": "tracker"}]}})
    assert "cells.drill.instruments[0].instrument: world 'drill' has no instrument 'tracker' (instruments: at960;" in msg


def test_a_placed_instrument_can_be_measured_with(tmp_path: Path) -> None:
    tracker = {"pose": {"xyz": [3.0, 1.0, 0.5], "rpy": [0, 0, -2.5]},
               "noise": {"kind": "distance", "sigma": 5e-6, "per_metre": 2e-6, "max_range": 30.0},
               "line_of_sight": True}
    cell = KR240 | {"instruments": [{"driver": "sim", "instrument": "tracker"}],
                    "sim": {"preset": "kr240", "instruments": {"tracker": tracker}}}
    cfg = config({"drill": cell})
    wc = cfg.cells["drill"].sim.world_config()  # type: ignore[union-attr]
    assert sorted(wc.instruments) == ["at960", "tracker"] and wc.instruments["tracker"].line_of_sight
    world = World(wc)
    inst = SimInstrument(SimInstrument.Config(instrument="tracker"), world=world)
    assert inst.line_of_sight
    inst.connect()
    (m,) = inst.measure(["tcp"])
    truth = world.true_measurement("tracker", "tcp")[:3, 3]
    assert m.uncertainty == pytest.approx(5e-6 + 2e-6 * float(np.linalg.norm(truth)))
    assert np.linalg.norm(np.subtract(m.position, truth)) < 8 * m.uncertainty
    # two instruments now: a sim instrument must name one
    msg = refused({"drill": cell | {"instruments": [{"driver": "sim"}]}})
    assert "world 'drill' has instruments at960, tracker: name one" in msg


def test_a_bad_placed_instrument_names_its_field() -> None:
    cell = KR240 | {"sim": {"preset": "kr240", "instruments": {"tracker": {"noise": {"sigma": -1}}}}}
    assert refused({"drill": cell}).startswith("cell.toml: cells.drill.sim.instruments.tracker.noise.sigma: ")


def test_two_cells_cannot_share_a_world_name() -> None:
    other = KR240 | {"sim": {"preset": "kr240", "world": "drill"}}
    assert "'drill' is already the world of cells.drill" in refused({"drill": KR240, "other": other})


def test_worlds_get_refuses_unknown_names_and_the_world_names_unknown_devices() -> None:
    with pytest.raises(LookupError, match=r"no simulated world 'nowhere' \(known: "):
        worlds.get("nowhere")
    with pytest.raises(LookupError, match="set world = NAME"):
        SimRobot(SimRobot.Config())
    world = World(preset("motta"))
    with pytest.raises(UnknownName, match=r"no instrument 'laser' in this world \(instruments: romer\)"):
        world.measure("laser", "tcp")
    with pytest.raises(UnknownName, match=r"no marker 'smr' in this world \(markers: tcp\)"):
        world.in_range("romer", "smr")
    inst = SimInstrument(SimInstrument.Config(), world=world)
    inst.connect()
    assert inst.instrument == "romer"
    with pytest.raises(NotSupported, match="no marker 'smr'"):
        inst.measure(["smr"])


def test_a_world_an_emulator_refuses_faults_the_cell_with_the_reason(tmp_path: Path) -> None:
    cell = {"robot": {"driver": "sim"}, "instruments": [{"driver": "romer", "port": "${emulator:romer}"}],
            "model": {"robot": "irb120"}, "sim": {"preset": "irb120", "emulators": {"romer": {}}}}
    cfg = config({"small": cell})
    runtime = CellRuntime("small", cfg.cells["small"], Journal(tmp_path / "j.sqlite"), tmp_path, lambda *a: None,
                          registry())
    try:
        runtime.open()
        assert runtime.devices is None
        assert runtime.state() == ("fault", "simulation: ValueError: the world has no instrument 'romer' (it has at960)")
    finally:
        runtime.close()
        worlds.remove("small")


def test_the_daemon_says_a_cell_is_out_of_service_and_why(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import logging
    import socket

    from calsvc.daemon import Daemon

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    cell = {"robot": {"driver": "sim"}, "instruments": [{"driver": "romer", "port": "${emulator:romer}"}],
            "model": {"robot": "irb120"}, "sim": {"preset": "irb120", "emulators": {"romer": {}}}}
    cfg = parse_config({"service": {"state_dir": str(tmp_path), "zenoh": {"listen": [endpoint]}},
                        "cells": {"small": cell}}, "cell.toml")
    with caplog.at_level(logging.INFO, logger="calsvc"):
        daemon = Daemon(cfg).start()
        try:
            assert "small: fault (simulation: ValueError: the world has no instrument 'romer'" in daemon.status_line()
        finally:
            daemon.stop()
            worlds.remove("small")
    assert any(r.levelno == logging.ERROR and "cell small is out of service: simulation: ValueError: the world has "
               "no instrument 'romer' (it has at960)" in r.getMessage() for r in caplog.records), caplog.text
