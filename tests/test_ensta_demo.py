"""The ENSTA demo end to end: a daemon, the UR and NatNet emulators over their real protocols, zenoh."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from calsvc import demo_ensta
from calsvc.demo import JSON_KEYS, DemoError, comparison

REPO = Path(__file__).resolve().parents[1]
SPHERES = [f"m{i}" for i in range(1, 8)]


KEYS = JSON_KEYS  # the same keys as the motta demo (tests/test_demo.py)
STATS = {"mean", "rms", "max", "std", "n"}


def test_ur10e_cell_through_the_ur_and_natnet_protocols(tmp_path: Path) -> None:
    out = demo_ensta.run("ensta-ur10e", seed=1, calibration=30, validation=12, state_dir=tmp_path, as_json=True,
                         verify=10)
    assert set(out) == KEYS and all(set(out[k]) == STATS for k in ("before", "after", "verified"))
    assert out["devices"].startswith("ur emulator")
    # Uncalibrated: the slides' 77.7 mm within +-30 %.
    assert abs(out["before"]["mean"] * 1e3 - out["paper"]["before_mm"]) < 0.3 * out["paper"]["before_mm"]
    # Measured after calibration: compensated moves to fresh targets, through the UR and NatNet protocols.
    verified = out["verified"]
    assert verified["n"] >= 5 and verified["mean"] < 0.02 * out["before"]["mean"]
    assert out["verification"]["nominal_moves"]["mean"] > 20 * verified["mean"]
    # ... within 3 x the floor (UR10e repeatability (+) OptiTrack accuracy, data sheets).
    assert verified["mean"] < 3 * out["floor"]["value"]
    d = out["details"]
    ours, floor = d["ours"], d["floor"]
    # The geometric floor: the world's geometric model fitted from the truth does no better than ours,
    # and neither reaches the camera noise: the cell has errors no geometric model holds.
    assert ours["validation"]["mean"] < 1.3 * floor["floor_fit"]["mean"]
    assert floor["floor_fit"]["mean"] > 2 * floor["expected_noise_mean"]
    assert floor["ours_vs_truth"]["mean"] < 2.0 * floor["floor_fit_vs_truth"]["mean"] + 5e-6
    # The slides' parameter count: 18 kinematic + 6 base + 7 x 3 sphere offsets less redundancies; on
    # this realistic cell the level chosen by cross-validation may add joint compliances (<joint>.c) and
    # reducer cyclic terms (<joint>.a1c ... a2s) on top.
    report = json.loads((Path(out["results"]) / "report.json").read_text())
    geometric = [p["name"] for p in report["parameters"] if not re.search(r"\.(c|a[12][cs])$", p["name"])]
    assert len(geometric) == 45, report.get("model_level")
    assert 45 <= ours["parameters"] <= 45 + 6 * 5
    assert d["pose_selection"]["method"].startswith("D-optimal") and d["pose_selection"]["pool"] >= 30
    assert set(d["per_marker"]) == set(SPHERES)
    for m in SPHERES:
        assert d["per_marker"][m]["after"] < 0.02 * d["per_marker"][m]["before"]
    assert d["spheres_per_pose"]["calibration"]["max"] == 7
    assert ours["configurations"]["planned"] == 30
    assert report["statistics"]["validation"]["after"]["mean"] == out["after"]["mean"]
    assert report["statistics"]["verification"]["after"]["mean"] == verified["mean"]
    text = demo_ensta.table(d) + comparison(out)
    assert "77.7" in text and "97.4%" in text and "floor" in text and "after, measured" in text


def test_panda_full_pose_cli_json(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "calsvc.cli.main", "demo", "--cell", "ensta-panda", "--full-pose", "--json",
           "--poses", "30", "--validation", "10", "--seed", "1", "--state-dir", str(tmp_path)]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert set(out) == KEYS and out["cell"] == "ensta-panda"
    d = out["details"]
    assert d["mode"].startswith("full pose") and out["devices"].startswith("sim robot driver")
    assert set(d["per_marker"]) == {demo_ensta.BODY}
    assert abs(out["before"]["mean"] * 1e3 - out["paper"]["before_mm"]) < 0.3 * out["paper"]["before_mm"]
    assert out["verified"]["mean"] < 0.05 * out["before"]["mean"]
    assert out["verified"]["mean"] < 3 * out["floor"]["value"]
    assert d["ours"]["validation"]["mean"] < 1.5 * d["floor"]["floor_fit"]["mean"]
    # Orientation is identified too: the calibrated frame agrees with the camera within a little more
    # than what the geometric truth itself leaves (noise + unmodelled errors).
    assert d["orientation_mrad"]["final_mean"] < 1.5 * d["orientation_mrad"]["truth_mean"] + 0.05
    report = json.loads((Path(out["results"]) / "report.json").read_text())
    assert any(p["name"].startswith(f"marker.{demo_ensta.BODY}.r") for p in report["parameters"])


def test_bad_requests_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(DemoError, match="no ENSTA cell"):
        demo_ensta.run("ensta-kr240", state_dir=tmp_path)
    with pytest.raises(DemoError, match="at least 1"):
        demo_ensta.run("ensta-panda", calibration=0, state_dir=tmp_path)
    done = subprocess.run([sys.executable, "-m", "calsvc.cli.main", "demo", "--full-pose"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "ENSTA" in done.stderr
