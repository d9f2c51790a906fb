"""A corpus of broken inputs (tests/corpus/): configuration files, observation files, pose files and
zenoh payloads. Each gets ONE clear line naming the file and the field (or an error reply naming the
field); the daemon stays up and still runs a campaign afterwards."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from calsvc.bus import keys
from calsvc.bus.messages import CampaignInfo, CampaignStart, CellState
from calsvc.bus.rpc import RpcError, call, call_raw
from calsvc.campaign.plans import FilePlan, JointsPlan
from calsvc.cli.main import main
from calsvc.config import ZenohConfig, parse_config
from calsvc.daemon import Daemon
from calsvc.faults.scenarios import free_endpoint

CORPUS = Path(__file__).resolve().parent / "corpus"


def expectations(kind: str) -> list[tuple[Path, str]]:
    table = json.loads((CORPUS / kind / "expected.json").read_text())
    files = sorted(p.name for p in (CORPUS / kind).iterdir() if p.name != "expected.json")
    assert files == sorted(table), f"corpus/{kind}: every file needs an expectation"
    return [(CORPUS / kind / name, table[name]) for name in files]


@pytest.mark.parametrize(("path", "expected"), expectations("configs"), ids=lambda v: getattr(v, "name", ""))
def test_broken_config_one_line_naming_file_and_field(path: Path, expected: str,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"calsvc serve: error: {path}: ") and expected in err, err


@pytest.mark.parametrize(("path", "expected"), expectations("observations"), ids=lambda v: getattr(v, "name", ""))
def test_broken_observation_file_one_line_naming_file_and_line(path: Path, expected: str, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["identify", "--robot", "irb2000", "--observations", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"calsvc identify: error: {path}") and expected in err, err
    assert not (tmp_path / "out" / "report.json").exists()


# --- against a running daemon -------------------------------------------------------------------
@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Any:
    endpoint = free_endpoint()
    cell = {"robot": {"driver": "sim", "world": "bad-inputs"},
            "instruments": [{"driver": "sim", "world": "bad-inputs", "instrument": "romer"}],
            "model": {"robot": "irb2000"}, "markers": {"tcp": [0.0, 0.0, 0.05]},
            "sim": {"preset": "motta", "world": "bad-inputs"}}
    config = parse_config({"service": {"state_dir": str(tmp_path_factory.mktemp("state")),
                                       "zenoh": {"listen": [endpoint]}}, "cells": {"motta": cell}})
    d = Daemon(config).start()
    session = zenoh.open(ZenohConfig(listen=[], connect=[endpoint]).to_zenoh())
    yield d, session
    session.close()  # type: ignore[no-untyped-call]
    d.stop()


def test_broken_zenoh_payloads_get_error_replies_and_the_daemon_stays_up(daemon: Any) -> None:
    d, session = daemon
    payloads = json.loads((CORPUS / "zenoh" / "payloads.json").read_text())
    assert len(payloads) >= 30
    for item in payloads:
        raw = bytes.fromhex(item["payload_hex"]) if "payload_hex" in item else item["payload"].encode()
        with pytest.raises(RpcError) as err:
            call_raw(session, keys.key("motta", item["key"]), raw, timeout=10)
        assert err.value.code == item["code"], (item, err.value)
        assert item["contains"] in err.value.message and "\n" not in err.value.message, (item, err.value)
    state = call(session, keys.key("motta", keys.STATUS), None, CellState)
    assert state.state == "idle" and all(dev.state == "connected" for dev in state.devices)
    assert d.journal.campaigns("motta") == []  # nothing was started by any of them


@pytest.mark.parametrize(("path", "expected"), expectations("poses"), ids=lambda v: getattr(v, "name", ""))
def test_broken_pose_files_are_refused_naming_the_file(daemon: Any, path: Path, expected: str) -> None:
    d, session = daemon
    plans = d.config.service.state_dir / "plans"  # where a daemon takes pose files from
    plans.mkdir(exist_ok=True)
    target = plans / path.name
    target.write_bytes(path.read_bytes())
    request = CampaignStart(calibration=[FilePlan(path=str(target))], validation=[])
    with pytest.raises(RpcError) as err:
        call(session, keys.key("motta", keys.CAMPAIGN_START), request, CampaignInfo, timeout=10)
    message = err.value.message
    assert err.value.code == "invalid" and path.name in message and expected in message and "\n" not in message, message


def test_non_finite_targets_are_refused_and_never_sent(daemon: Any) -> None:
    """A request may carry NaN or inf (JSON allows them in Python's reading): the request is refused with
    the offending pose named, and nothing reaches the robot."""
    d, session = daemon
    world = d.cells["motta"].world
    moves: list[list[float]] = []
    original = world.move_joints

    def recording(q: Any) -> float:
        moves.append([float(v) for v in q])
        duration: float = original(q)
        return duration

    world.move_joints = recording
    good = [[0.0, 0.2, 0.2, 0.0, 0.5, 0.0], [0.3, 0.1, 0.1, 0.0, 0.4, 0.0]]
    try:
        for bad in ([float("nan")] + [0.0] * 5, [0.0, float("inf"), 0, 0, 0, 0]):
            body = json.dumps({"calibration": [{"kind": "joints", "poses": [good[0], bad, good[1]]}],
                               "validation": [], "identify": False})
            with pytest.raises(RpcError) as err:
                call_raw(session, keys.key("motta", keys.CAMPAIGN_START), body, 10)
            assert "poses.1" in str(err.value) and "finite" in str(err.value)
        time.sleep(0.2)
    finally:
        world.move_joints = original
    assert moves == []
    assert JointsPlan(poses=good).poses == good
