"""`calsvc demo --json`: the README's main job, on the abb-s3 and romer serial emulators."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from calsvc.demo import JSON_KEYS

REPO = Path(__file__).resolve().parents[1]


def test_demo_json_before_after_verified(tmp_path: Path) -> None:
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "calsvc.cli.main", "demo", "--json", "--state-dir", str(tmp_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert time.monotonic() - t0 < 120
    assert result["devices"].startswith("abb-s3 + romer emulators")
    assert set(result) == JSON_KEYS  # the same keys as the ENSTA cells (tests/test_ensta_demo.py)
    for key in ("before", "after", "verified"):
        assert set(result[key]) == {"mean", "rms", "max", "std", "n"}
    # Uncalibrated: the paper's 1.5 mm mean within +-30 %.
    assert abs(result["before"]["mean"] * 1e3 - result["paper"]["before_mm"]) < 0.3 * result["paper"]["before_mm"]
    # Measured after calibration (compensated moves to 30 fresh targets in the cubes through the emulators):
    verified = result["verified"]
    assert verified["n"] == 30 and verified["mean"] < 0.2 * result["before"]["mean"]
    assert result["verification"]["nominal_moves"]["mean"] > 5 * verified["mean"]
    # ... within 2 x the floor: the IRB2000's repeatability (+) the ROMER's accuracy (data sheets).
    assert verified["mean"] < 2 * result["floor"]["value"]
    assert result["poses"]["measured"] >= 140 + 60
    results = Path(result["results"])
    assert results.parent.parent == tmp_path / "results"
    report = json.loads((results / "report.json").read_text())
    assert report["statistics"]["validation"]["after"]["mean"] == result["after"]["mean"]
    assert report["statistics"]["verification"]["after"]["mean"] == verified["mean"]
    for warning in report["warnings"]:  # e.g. the condition number: printed, not only written to report.json
        assert warning in out.stderr
