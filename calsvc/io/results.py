"""The calibrated-model directory contract: cell.urdf, robot.urdf, report.json (and errors.csv).

Written to a temporary sibling directory and renamed into place, so a failure leaves nothing.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from calsvc.core.identify import CalibrationResult
from calsvc.core.observations import Observations
from calsvc.core.urdf import cell_urdf, rewrite_joint_origins, to_string


def calibrated_urdfs(result: CalibrationResult, source_urdf: str) -> tuple[str, str]:
    """(robot.urdf, cell.urdf) texts for a calibration of the chain ``source_urdf`` describes."""
    corrections = result.model.joint_corrections(result.x)
    robot_tree = rewrite_joint_origins(source_urdf, corrections)
    robot_xml = to_string(robot_tree)
    chain = result.model.chain
    cell_tree = ET.fromstring(robot_xml)
    cell_xml = cell_urdf(cell_tree, result.base, chain.base_link, chain.tip_parent_link,
                         _markers_in_tip_link(result))
    return robot_xml, cell_xml


def _markers_in_tip_link(result: CalibrationResult) -> dict[str, Any]:
    """Marker offsets move from the tip frame to the tip's link (they differ if the tip is a sub-frame)."""
    chain = result.model.chain
    markers = result.markers
    if chain.tip_parent_link == chain.tip_frame:
        return {m: (t if result.model.full_pose else t[:3, 3]) for m, t in markers.items()}
    return {m: chain.tip @ t for m, t in markers.items()}


def write_result_dir(result: CalibrationResult, source_urdf: str, out: Path | str,
                     extra: dict[str, Any] | None = None,
                     observations: tuple[Observations, Observations | None] | None = None,
                     regions: Mapping[str, Mapping[int, str]] | None = None,
                     files: Mapping[str, str] | None = None) -> Path:
    """Write DIR/{robot.urdf, cell.urdf, report.json} and, given the observations, DIR/errors.csv
    (every observation's error before and after, with its pose's region label, for reports);
    ``files`` are more files (name -> text) written with them, e.g. model.json."""
    from calsvc.report.errors import write_errors_csv

    out = Path(out)
    robot_xml, cell_xml = calibrated_urdfs(result, source_urdf)
    report = result.report() | (extra or {})
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        (tmp / "robot.urdf").write_text(robot_xml)
        (tmp / "cell.urdf").write_text(cell_xml)
        (tmp / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        for name, text in (files or {}).items():
            (tmp / name).write_text(text)
        if observations is not None:
            write_errors_csv(tmp, result, *observations, regions=regions)
        if out.exists():
            backup = out.with_name(f".{out.name}.old")
            shutil.rmtree(backup, ignore_errors=True)
            os.replace(out, backup)
            os.replace(tmp, out)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
