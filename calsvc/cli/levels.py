"""``calsvc identify --model LEVEL|auto``: the model level, the payload, the cross-validation table.

Kept apart from :mod:`calsvc.cli.identify` so that command only wires the options in.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from calsvc.cli.main import UsageError
from calsvc.core.levels import DESCRIPTIONS, LEVELS

if TYPE_CHECKING:  # the core is imported when identify runs, so --help stays quick
    from calsvc.core.calibrated import CalibratedModel
    from calsvc.core.identify import CalibrationResult, IdentifyOptions
    from calsvc.core.observations import Observations
    from calsvc.core.selection import Selection
    from calsvc.io.modelfile import GravitySpec
    from calsvc.io.models import ModelSource


def add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", choices=["auto", *LEVELS], default="auto",
                   help="model level: " + "; ".join(f"{lv} = {DESCRIPTIONS[lv]}" for lv in LEVELS)
                   + "; auto (default): chosen by cross-validation")
    p.add_argument("--folds", type=int, default=5, help="cross-validation folds for --model auto (default 5)")
    p.add_argument("--payload", type=float, default=0.0, metavar="KG",
                   help="payload mass at the tip (kg) for the gravity torques of the compliance levels")
    p.add_argument("--payload-com", metavar="X,Y,Z", default="0,0,0",
                   help="payload centre of mass in the tip frame (m), default 0,0,0")


def _vector(text: str, option: str) -> tuple[float, float, float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not all(np.isfinite(values)):
        raise UsageError(f"{option} {text!r}: expected X,Y,Z in metres")
    return values[0], values[1], values[2]


@dataclass
class LevelFit:
    result: CalibrationResult
    selection: Selection | None
    gravity: GravitySpec | None
    level: str

    @property
    def calibrated(self) -> CalibratedModel:
        from calsvc.core.calibrated import from_result

        return from_result(self.result, self.level)

    def report_extra(self, robot: str) -> dict[str, Any]:
        extra: dict[str, Any] = {"model_level": self.level}
        if self.selection is not None:
            extra["model_selection"] = self.selection.report()
        extra["model_file"] = "model.json"
        return extra

    def files(self, robot: str) -> dict[str, str]:
        """Extra result files: model.json (and the gravity URDF of a compliant model)."""
        from calsvc.io.modelfile import model_files

        return model_files(self.result, self.level, robot, self.gravity)


def identify_level(args: argparse.Namespace, source: ModelSource, cal: Observations, val: Observations | None,
                   markers: Mapping[str, np.ndarray], options: IdentifyOptions,
                   base0: np.ndarray | None = None) -> LevelFit:
    """Fit the requested level, or choose one by cross-validation (``--model auto``)."""
    from calsvc.core.selection import identify
    from calsvc.io.modelfile import GravitySpec

    if args.payload < 0 or not np.isfinite(args.payload):
        raise UsageError(f"--payload {args.payload}: expected a mass in kg >= 0")
    if args.folds < 2:
        raise UsageError(f"--folds {args.folds}: cross-validation needs at least 2 folds")
    com = _vector(args.payload_com, "--payload-com")
    gravity: GravitySpec | None = GravitySpec(source.urdf, args.payload, com)
    torques = None
    try:
        assert gravity is not None
        torques = gravity.torques(source.chain)
    except (ValueError, RuntimeError) as exc:
        if args.model in ("compliance", "cyclic") and args.payload > 0:
            raise UsageError(f"no gravity model for the compliance level: {exc}") from None
        gravity = None
    result, selection = identify(args.model, source.chain, cal, val, marker0=markers, base0=base0, options=options,
                                 torques=torques, folds=args.folds)
    return LevelFit(result, selection, gravity, selection.chosen if selection is not None else args.model)


def print_selection(selection: Selection) -> None:
    from calsvc.cli.textable import render

    heads = ("level", "parameters", "CV RMS", "± s.e.", "vs best ± paired s.e.", "fit RMS", "")
    columns = [(col, "left" if col in ("level", "") else "right") for col in heads]
    finite = [s.cv_rms for s in selection.scores if np.isfinite(s.cv_rms)]
    best = min(finite) if finite else float("nan")
    rows = []
    for s in selection.scores:
        cv = f"{s.cv_rms * 1e3:.4f}" if np.isfinite(s.cv_rms) else "-"
        se = f"{s.cv_se * 1e3:.4f}" if np.isfinite(s.cv_se) else "-"
        paired = (f"+{(s.cv_rms - best) * 1e3:.4f} ± {s.paired_se * 1e3:.4f}"
                  if np.isfinite(s.cv_rms) and np.isfinite(s.paired_se) else "-")
        fit = f"{s.fit_rms * 1e3:.4f}" if np.isfinite(s.fit_rms) else "-"
        mark = "chosen" if s.level == selection.chosen else (s.note[:40] if s.note else "")
        rows.append([s.level, str(s.parameters) if s.result is not None else "-", cv, se, paired, fit, mark])
    print(render(f"model levels: {selection.folds}-fold cross-validation by pose (mm)", columns, rows))
