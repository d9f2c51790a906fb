"""FIGAROH 1.0.2 as a peer on the same data: its BaseCalibration, full_params, one position marker.

FIGAROH is configured through a unified YAML file and a CSV (x1,y1,z1 + one column per joint);
we write both into a temporary directory from the same observations calsvc fits, let FIGAROH
choose its own identifiable parameters (its QR on the base regressor) and solve with its LM, then
predict the held-out poses with its ``calc_updated_fkm``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from figaroh.calibration.base_calibration import BaseCalibration
from figaroh.calibration.calibration_tools import calc_updated_fkm
from figaroh.tools.robot import Robot

from calsvc.core.chain import SerialChain
from calsvc.core.observations import Observations
from calsvc.core.urdf import chain_to_urdf


class _PositionCalibration(BaseCalibration):  # type: ignore[misc]
    def cost_function(self, var: np.ndarray) -> np.ndarray:
        estimated = calc_updated_fkm(self.model, self.data, var, self.q_measured, self.calib_config)
        return np.asarray(self.PEE_measured - estimated)


def _config(chain: SerialChain, csv: Path, n: int) -> dict[str, Any]:
    return {
        "robot": {"name": chain.name, "properties": {"joints": {"active_joints": chain.joint_names}}},
        "tasks": {
            "calibration": {
                "enabled": True,
                "type": "kinematic_calibration",
                "parameters": {"calibration_level": "full_params", "outlier_threshold": 1.0},
                "kinematics": {"base_frame": "universe", "tool_frame": chain.tip_frame},
                "measurements": {
                    "markers": [{"name": "smr", "reference_joint": chain.joints[-1].name,
                                 "measurable_dof": [True, True, True, False, False, False]}],
                    "poses": {"base_pose": [0.0] * 6, "tool_pose": [0.0] * 6},
                },
                "data": {"source_file": str(csv), "number_of_samples": n},
            }
        },
    }


def _write_csv(path: Path, chain: SerialChain, obs: Observations) -> None:
    cols = ["x1", "y1", "z1", *chain.joint_names]
    rows = [",".join(cols)]
    for p, q in zip(obs.position, obs.q, strict=True):
        rows.append(",".join(repr(float(v)) for v in (*p, *q)))
    path.write_text("\n".join(rows) + "\n")


class Prepared:
    """FIGAROH's input files for one data set; :meth:`solve` is what is timed (its set-up from those
    files, its identifiability, its LM), :meth:`heldout` scores the last solution."""

    def __init__(self, chain: SerialChain, cal: Observations) -> None:
        self._tmp = tempfile.TemporaryDirectory()
        d = Path(self._tmp.name)
        urdf = d / "robot.urdf"
        urdf.write_text(chain_to_urdf(chain))
        csv = d / "calibration.csv"
        _write_csv(csv, chain, cal)
        self.config = d / "config.yaml"
        self.config.write_text(yaml.safe_dump(_config(chain, csv, cal.rows)))
        self.robot = Robot(str(urdf), package_dirs=str(d))
        logging.getLogger("figaroh").setLevel(logging.ERROR)
        self.calib: Any = None

    def solve(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            calib = _PositionCalibration(self.robot, str(self.config))
            # Unknown instrument->base transform and unknown marker offset, as in calsvc's fit.
            calib.calib_config["known_baseframe"] = False
            calib.calib_config["known_tipframe"] = False
            calib.initialize()
            calib.solve(enable_logging=False)  # FIGAROH as shipped: LM with its outlier loop
        self.calib = calib

    def heldout(self, fresh: Observations, truth: Any) -> float:
        n = fresh.rows
        cfg = dict(self.calib.calib_config)
        cfg["NbSample"] = n
        pee = calc_updated_fkm(self.calib.model, self.calib.data, self.calib.var_, fresh.q, cfg)
        predicted = np.asarray(pee).reshape(3, n).T
        err = predicted - truth.true_positions(fresh)
        return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))

    def close(self) -> None:
        self._tmp.cleanup()


def fit(chain: SerialChain, cal: Observations, fresh: Observations, truth: Any) -> dict[str, float]:
    """One cold solve (kept for callers that want FIGAROH's first-run time)."""
    prepared = Prepared(chain, cal)
    try:
        t0 = time.perf_counter()
        prepared.solve()
        seconds = time.perf_counter() - t0
        return {"seconds": seconds, "heldout": prepared.heldout(fresh, truth),
                "params": float(len(prepared.calib.calib_config["param_name"]))}
    finally:
        prepared.close()
