"""World presets for the seed papers' cells (and the demo's). ``preset(name)`` -> WorldConfig.

Error magnitudes are chosen so the uncalibrated accuracy is what each paper reports for its robot;
instrument noise is each instrument's data sheet (1 sigma = half the stated accuracy/MPE).
"""

from __future__ import annotations

from typing import Any

from calsvc.sim.world import WorldConfig

_MM = 1e-3

PRESETS: dict[str, dict[str, Any]] = {
    # Motta: IRB2000 on an S3, ITG ROMER arm 0.087 mm (2 sigma), 0.125 mm controller resolution.
    "motta": {
        "robot": "irb2000",
        "errors": {"translation": 0.35 * _MM, "rotation": 0.35e-3, "joint_offset": 0.5e-3,
                   "compliance": 1e-6, "encoder_resolution": 2e-5, "repeatability": 1e-5},
        "controller_errors": {"translation": 0.05 * _MM, "rotation": 0.0, "joint_offset": 0.0},
        "instruments": {"romer": {"pose": {"xyz": [1.3, -0.9, 0.4], "rpy": [0, 0, 2.2]},
                                  "noise": {"sigma": 0.0435 * _MM, "max_range": 3.0}}},
        "markers": {"tcp": {"xyz": [0.0, 0.0, 0.05], "error": 0.5 * _MM}},
    },
    # IRB120 paper: IRB120 with a Leica AT960 (MPE 15 um + 6 um/m), SMR on the flange.
    "irb120": {
        "robot": "irb120",
        "errors": {"translation": 0.15 * _MM, "rotation": 0.4e-3, "joint_offset": 0.6e-3,
                   "encoder_resolution": 1e-5, "repeatability": 1e-5},
        "instruments": {"at960": {"pose": {"xyz": [2.0, 0.5, 0.3], "rpy": [0, 0, 3.0]},
                                  "noise": {"kind": "distance", "sigma": 7.5e-6, "per_metre": 3e-6,
                                            "max_range": 20.0}}},
        "markers": {"smr1": {"xyz": [0.02, 0.0, 0.06], "error": 0.3 * _MM}},
    },
    # ENSTA: UR10e with OptiTrack (+-0.2 mm), a 7-sphere measurement body on the tool.
    "ensta-ur10e": {
        "robot": "ur10e",
        "errors": {"translation": 1.0 * _MM, "rotation": 1.0e-3, "joint_offset": 2e-3},
        "instruments": {"optitrack": {"pose": {"xyz": [0.5, -2.5, 1.8], "rpy": [-2.4, 0, 0.2]},
                                      "noise": {"sigma": 0.1 * _MM, "angular_sigma": 0.3e-3,
                                                "max_range": 8.0}}},
        "markers": {f"m{i}": {"xyz": xyz, "error": 0.5 * _MM} for i, xyz in enumerate(
            [[0.05, 0, 0.03], [-0.05, 0, 0.03], [0, 0.06, 0.04], [0, -0.06, 0.04],
             [0.04, 0.04, 0.08], [-0.04, -0.04, 0.08], [0, 0, 0.1]], start=1)},
    },
    "ensta-panda": {
        "robot": "panda",
        "errors": {"translation": 0.5 * _MM, "rotation": 1.0e-3, "joint_offset": 1e-3},
        "instruments": {"optitrack": {"pose": {"xyz": [0.3, -2.0, 1.5], "rpy": [-2.4, 0, 0.2]},
                                      "noise": {"sigma": 0.1 * _MM, "angular_sigma": 0.3e-3,
                                                "max_range": 8.0}}},
        "markers": {f"m{i}": {"xyz": xyz, "error": 0.5 * _MM} for i, xyz in enumerate(
            [[0.04, 0, 0.03], [-0.04, 0, 0.03], [0, 0.05, 0.04], [0, -0.05, 0.04],
             [0.03, 0.03, 0.07], [-0.03, -0.03, 0.07], [0, 0, 0.09]], start=1)},
    },
    # Scraggs: KR 240 R2900 ultra with an AT960-LR, drilling end effector (TCP 400 mm out).
    "kr240": {
        "robot": "kr240_r2900",
        "errors": {"translation": 0.5 * _MM, "rotation": 0.35e-3, "joint_offset": 0.4e-3,
                   "compliance": 5e-8, "encoder_resolution": 5e-6, "repeatability": 1e-5},
        "payload": 150.0,
        "instruments": {"at960": {"pose": {"xyz": [4.5, -2.0, 0.2], "rpy": [0, 0, 2.6]},
                                  "noise": {"kind": "distance", "sigma": 7.5e-6, "per_metre": 3e-6,
                                            "max_range": 20.0}}},
        "markers": {"tcp": {"xyz": [0.0, 0.0, 0.4], "error": 0.5 * _MM}},
    },
}


def names() -> list[str]:
    return sorted(PRESETS)


def preset(name: str, **overrides: Any) -> WorldConfig:
    """The WorldConfig of a named cell; keyword overrides replace top-level fields (e.g. seed)."""
    if name not in PRESETS:
        raise KeyError(f"no cell preset {name!r}; presets: {', '.join(names())}")
    data = dict(PRESETS[name])
    data.update(overrides)
    return WorldConfig.model_validate(data)


DATASHEETS: dict[str, dict[str, Any]] = {
    # Pose repeatability (ISO 9283 RP, m) of the robot and the instrument's stated accuracy (m) --
    # the floor no calibration can beat. Sources in docs/guides/realism.md.
    "motta": {"repeatability": 0.1 * _MM, "instrument": 0.087 * _MM},
    "irb120": {"repeatability": 0.01 * _MM, "instrument": 0.027 * _MM},
    "ensta-ur10e": {"repeatability": 0.05 * _MM, "instrument": 0.2 * _MM},
    "ensta-panda": {"repeatability": 0.1 * _MM, "instrument": 0.2 * _MM},
    "kr240": {"repeatability": 0.06 * _MM, "instrument": 0.042 * _MM},
}


def datasheet(name: str) -> dict[str, Any]:
    """The data-sheet repeatability and instrument accuracy of a preset's cell (m)."""
    if name not in DATASHEETS:
        raise KeyError(f"no data sheet for cell preset {name!r}; presets: {', '.join(names())}")
    return dict(DATASHEETS[name])
