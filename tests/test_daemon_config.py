"""The daemon's TOML configuration: validation messages, zenoh pass-through, relative paths."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from calsvc.config import ConfigError, ZenohConfig, load_config, parse_config


def cell(**extra: Any) -> dict[str, Any]:
    data: dict[str, Any] = {"robot": {"driver": "sim"}, "instruments": [{"driver": "sim"}],
                            "model": {"robot": "irb2000"}}
    data.update(extra)
    return data


def error(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as exc:
        parse_config(data, "calsvc.toml")
    message = str(exc.value)
    assert "\n" not in message and message.startswith("calsvc.toml: ")
    return message.removeprefix("calsvc.toml: ")


def test_messages_name_the_field() -> None:
    assert error({"cells": {}}).startswith("cells: ")
    assert error({"cells": {"a": cell(model={})}}) == "cells.a.model: give exactly one of robot = NAME or urdf = PATH"
    assert error({"cells": {"a": cell(model={"urdf": "x.urdf"})}}) == "cells.a.model: tip is required with urdf"
    assert error({"cells": {"a": cell(model={"robot": "irb9999"})}}).startswith("cells.a.model: ")
    assert error({"cells": {"a": cell(instruments=[])}}).startswith("cells.a.instruments: ")
    assert error({"cells": {"a b": cell()}}).startswith("cells.a b: a cell name may hold")
    assert error({"cells": {"a": cell(robot={"port": "x"})}}) == "cells.a.robot.driver: field required"
    msg = error({"cells": {"a": cell(robot={"driver": "sim", "port": "${emulator:abb-s3}"})}})
    assert msg.startswith("cells.a.robot.port: ")
    msg = error({"cells": {"a": cell(safety={"envelope": {"min": [0, 0, 1], "max": [1, 1, 0]}})}})
    assert msg == "cells.a.safety.envelope: every min must be below its max"
    msg = error({"cells": {"a": cell(safety={"joint_limits_deg": {"elbow": [0, 1]}})}})
    assert msg.startswith("cells.a.safety.joint_limits_deg.elbow: no joint 'elbow'")
    msg = error({"cells": {"a": cell(sim={"preset": "mars"})}})
    assert msg.startswith("cells.a.sim.preset: no preset 'mars'")
    msg = error({"cells": {"a": cell(sim={"emulators": {"teleporter": {}}})}})
    assert msg.startswith("cells.a.sim.emulators.teleporter: no emulator plugin 'teleporter'")
    assert error({"service": {"zenoh": {"mode": "hub"}}, "cells": {"a": cell()}}).startswith("service.zenoh.mode: ")


def test_zenoh_settings_pass_through() -> None:
    z = ZenohConfig(mode="client", listen=[], connect=["tls/router.example:7447"],
                    overrides={"transport/auth/usrpwd/user": "cell1", "transport/auth/usrpwd/password": "pw",
                               "transport/link/tls/root_ca_certificate": "/etc/calsvc/ca.pem"})
    conf = z.to_zenoh()
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/router.example:7447"]
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "cell1"
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == "/etc/calsvc/ca.pem"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    local = ZenohConfig().client()
    assert local.connect == ["tcp/127.0.0.1:7447"] and local.listen == [] and local.mode == "peer"


def test_relative_paths_are_relative_to_the_file(tmp_path: Path) -> None:
    from calsvc import robots
    from calsvc.core.urdf import chain_to_urdf

    (tmp_path / "cell").mkdir()
    (tmp_path / "cell" / "robot.urdf").write_text(chain_to_urdf(robots.load("irb120")))
    path = tmp_path / "calsvc.toml"
    path.write_text('[service]\nstate_dir = "state"\n[cells.c]\nrobot = {driver = "sim"}\n'
                    'instruments = [{driver = "sim", instrument = "at960"}]\n'
                    'model = {urdf = "cell/robot.urdf", tip = "tool0"}\n'
                    "[cells.c.safety.joint_limits_deg]\n1 = [-90, 90]\n[cells.c.sim]\npreset = \"irb120\"\n")
    config = load_config(path)
    assert config.service.state_dir == tmp_path / "state"
    assert config.cells["c"].model.urdf == tmp_path / "cell" / "robot.urdf"
    with pytest.raises(ConfigError, match=r"nope.toml: cannot read the configuration"):
        load_config(tmp_path / "nope.toml")


def test_a_sim_instrument_without_instrument_is_bound_or_refused_at_load(tmp_path: Path) -> None:
    """Issue 16: it was a KeyError: 'default' in the daemon log when a campaign started. Now (issue 18)
    the world's only instrument is the default, and a world with several makes naming one a load error."""
    path = tmp_path / "calsvc.toml"
    path.write_text('[cells.c]\nrobot = {driver = "sim"}\ninstruments = [{driver = "sim"}]\n'
                    'model = {robot = "irb120"}\n[cells.c.sim]\npreset = "irb120"\n')
    assert load_config(path).cells["c"].instruments[0] == {"driver": "sim", "world": "c", "instrument": "at960"}
    path.write_text(path.read_text() + '[cells.c.sim.instruments.laser]\npose = {xyz = [2.0, 0.0, 0.5]}\n')
    with pytest.raises(ConfigError, match=r"calsvc.toml: cells.c.instruments\[0\].instrument: world 'c' has "
                       r"instruments at960, laser: name one"):
        load_config(path)


def test_client_zenoh_config_errors_are_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    bad = tmp_path / "bad.json5"
    bad.write_text("garbage{")
    unreachable = tmp_path / "client.json5"
    unreachable.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9"] } }')
    for path, message in ((bad, "not a usable zenoh configuration"), (unreachable, "cannot open the zenoh session")):
        done = subprocess.run([sys.executable, "-m", "calsvc.cli.main", "status", "--zenoh-config", str(path),
                               "--timeout", "1"], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "Traceback" not in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and message in done.stderr
