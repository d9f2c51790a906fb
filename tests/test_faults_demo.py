"""``calsvc demo --faults SPEC``: the documented example spec end to end (the daemon in a subprocess,
SIGKILLed once; corrupted and lossy serial links; outliers; interrupted measurements; a protective stop).
The campaign completes, the calibration is as good as without faults, and no move left the limits."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from calsvc.cli.main import main

SPEC = ("serial.corrupt=0.01,serial.drop=0.005,tracker.beam_break=0.02,instrument.outliers=0.02,"
        "robot.protective_stop=pose:40,daemon.kill=random,seed=2")


def test_demo_with_the_documented_faults(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--faults", SPEC, "--validation", "20", "--state-dir", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kills"] == 1
    assert out["measured"] + out["skipped"] == 99 + 20 and out["measured"] >= 110
    assert any("protective stop" in p for p in out["pauses"]), out["pauses"]
    assert out["faults_fired"] == ["fault at move 40: robot_protective_stop for 0 s"]  # once, across the kill
    assert out["outliers_injected"] > 0 and out["remeasured"] > 0  # outliers caught by the spread check
    serial = out["summary_of_last_daemon"]["serial"]
    assert all(d["corrupted"] > 0 and d["dropped"] > 0 for link in serial.values() for d in link.values())
    assert out["moves_received"] >= 110 and out["moves_outside_limits"] == 0
    assert out["before"]["mean"] > 1e-3 and out["after"]["mean"] < 0.25 * out["before"]["mean"]


def test_demo_rejects_a_bad_fault_spec(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--faults", "robot.protective_stop=soon"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "robot.protective_stop=soon" in err and "pose:N" in err
