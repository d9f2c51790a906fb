"""World presets for the seed papers' cells (and the demo's). ``preset(name)`` -> WorldConfig.

Every magnitude, and where it comes from, is in docs/guides/realism.md (one table). In short:

- geometric errors (link placements, joint zeros) are sized so that the uncalibrated accuracy --
  the nominal model with a best-fit base and tool, as the papers measure it -- is what each paper
  reports for its robot (Motta 1.5 mm, ENSTA 77.7 / 12.3 mm, Scraggs ~2 mm mean);
- the rest is what a geometric calibration cannot absorb: joint compliance under gravity and
  payload, reducer cyclic errors at 1x / 2x per revolution and backlash (RV or harmonic-drive
  catalogue figures), thermal growth over a warm-up (the arm's material), repeatability jitter
  (the data sheet's ISO 9283 RP), encoder quantisation, and the instrument's random noise, scale
  error and smooth volume distortion (its data sheet);
- ``DATASHEETS`` holds the data-sheet repeatability and instrument accuracy: the floor no
  calibration beats, which tests compare the measured (verified) error with.

Compliance is in rad per N m of the simulator's gravity torque (unit link masses at the link
frames plus the payload), i.e. scaled so the deflection at the shoulder matches the arm's real one.
"""

from __future__ import annotations

from typing import Any

from calsvc.sim.world import WorldConfig

_MM = 1e-3
_MRAD = 1e-3

_SPHERES_UR = [[0.05, 0, 0.03], [-0.05, 0, 0.03], [0, 0.06, 0.04], [0, -0.06, 0.04],
               [0.04, 0.04, 0.08], [-0.04, -0.04, 0.08], [0, 0, 0.1]]
_SPHERES_PANDA = [[0.04, 0, 0.03], [-0.04, 0, 0.03], [0, 0.05, 0.04], [0, -0.05, 0.04],
                  [0.03, 0.03, 0.07], [-0.03, -0.03, 0.07], [0, 0, 0.09]]
# OptiTrack in the ENSTA room: 0.1 mm per frame (the +-0.2 mm of the slides at 2 sigma), and a
# fixed 0.1 mm RMS distortion of the calibrated volume (wand calibration residual) that frames
# averaging cannot remove.
_OPTITRACK = {"sigma": 0.1 * _MM, "angular_sigma": 0.3e-3, "max_range": 8.0,
              "distortion": 0.1 * _MM, "distortion_wavelength": 1.5}
# Leica AT960: MPE +-(15 um + 6 um/m), 1 sigma half of it; 3 ppm scale left after the tracker's
# own compensation; 5 um of smooth residual (its interferometer/ADM and angle encoders).
_AT960 = {"kind": "distance", "sigma": 7.5e-6, "per_metre": 3e-6, "max_range": 20.0,
          "scale_ppm": 3.0, "distortion": 5e-6, "distortion_wavelength": 2.0}

PRESETS: dict[str, dict[str, Any]] = {
    # Motta: IRB2000 on an S3 (RV reducers, steel/cast arm), ITG ROMER arm 0.087 mm (2 sigma),
    # 0.125 mm controller resolution; a 10 kg tool (compliance).
    "motta": {
        "robot": "irb2000",
        "errors": {"translation": 0.35 * _MM, "rotation": 0.35 * _MRAD, "joint_offset": 0.5 * _MRAD,
                   "compliance": 1.5e-6, "encoder_resolution": 2e-5, "repeatability": 1.5e-5,
                   "cyclic_1x": 0.05 * _MRAD, "cyclic_2x": 0.03 * _MRAD, "backlash": 0.04 * _MRAD,
                   "thermal_expansion": 11.7e-6, "warmup_kelvin": 3.0, "warmup_time": 1800.0},
        "payload": 10.0,
        "controller_errors": {"translation": 0.05 * _MM, "rotation": 0.0, "joint_offset": 0.0},
        "instruments": {"romer": {"pose": {"xyz": [1.3, -0.9, 0.4], "rpy": [0, 0, 2.2]},
                                  "noise": {"sigma": 0.0435 * _MM, "max_range": 3.0,
                                            "distortion": 0.02 * _MM, "distortion_wavelength": 1.0}}},
        "markers": {"tcp": {"xyz": [0.0, 0.0, 0.05], "error": 0.5 * _MM}},
    },
    # IRB120 paper: IRB120 (aluminium, harmonic-drive-class small reducers) with a Leica AT960,
    # SMR on the flange; 0.01 mm repeatability.
    "irb120": {
        "robot": "irb120",
        "errors": {"translation": 0.15 * _MM, "rotation": 0.4 * _MRAD, "joint_offset": 0.6 * _MRAD,
                   "compliance": 2e-6, "encoder_resolution": 1e-5, "repeatability": 2e-6,
                   "cyclic_1x": 0.03 * _MRAD, "cyclic_2x": 0.02 * _MRAD, "backlash": 0.01 * _MRAD,
                   "thermal_expansion": 23e-6, "warmup_kelvin": 2.0, "warmup_time": 1800.0},
        "payload": 0.5,
        "instruments": {"at960": {"pose": {"xyz": [2.0, 0.5, 0.3], "rpy": [0, 0, 3.0]}, "noise": _AT960}},
        "markers": {"smr1": {"xyz": [0.02, 0.0, 0.06], "error": 0.3 * _MM}},
    },
    # ENSTA: UR10e (harmonic drives, aluminium tubes) with OptiTrack, a 7-sphere body on the tool.
    # The slides' 77.7 mm initial error is a generic nominal model without the robot's own
    # kinematic calibration: centimetre-scale link and degree-scale joint-zero differences.
    "ensta-ur10e": {
        "robot": "ur10e",
        "errors": {"translation": 18.0 * _MM, "rotation": 18.0 * _MRAD, "joint_offset": 36.0 * _MRAD,
                   "compliance": 5e-6, "encoder_resolution": 0.0, "repeatability": 1e-5,
                   "cyclic_1x": 0.15 * _MRAD, "cyclic_2x": 0.1 * _MRAD, "backlash": 0.03 * _MRAD,
                   "thermal_expansion": 23e-6, "warmup_kelvin": 4.0, "warmup_time": 1800.0},
        "payload": 0.5,
        "instruments": {"optitrack": {"pose": {"xyz": [0.5, -2.5, 1.8], "rpy": [-2.4, 0, 0.2]},
                                      "noise": _OPTITRACK}},
        "markers": {f"m{i}": {"xyz": xyz, "error": 0.5 * _MM} for i, xyz in enumerate(_SPHERES_UR, start=1)},
    },
    # ENSTA: Franka Panda (harmonic drives, aluminium), same camera system, 12.3 mm initial error.
    "ensta-panda": {
        "robot": "panda",
        "errors": {"translation": 3.2 * _MM, "rotation": 6.5 * _MRAD, "joint_offset": 6.5 * _MRAD,
                   "compliance": 1e-5, "encoder_resolution": 0.0, "repeatability": 3.5e-5,
                   "cyclic_1x": 0.15 * _MRAD, "cyclic_2x": 0.1 * _MRAD, "backlash": 0.03 * _MRAD,
                   "thermal_expansion": 23e-6, "warmup_kelvin": 3.0, "warmup_time": 1800.0},
        "payload": 0.5,
        "instruments": {"optitrack": {"pose": {"xyz": [0.3, -2.0, 1.5], "rpy": [-2.4, 0, 0.2]},
                                      "noise": _OPTITRACK}},
        "markers": {f"m{i}": {"xyz": xyz, "error": 0.5 * _MM} for i, xyz in enumerate(_SPHERES_PANDA, start=1)},
    },
    # Scraggs: KR 240 R2900 ultra (RV reducers, cast arm) with an AT960-LR, drilling end
    # effector (TCP 400 mm out, 150 kg).
    "kr240": {
        "robot": "kr240_r2900",
        "errors": {"translation": 0.5 * _MM, "rotation": 0.35 * _MRAD, "joint_offset": 0.4 * _MRAD,
                   "compliance": 5e-8, "encoder_resolution": 5e-6, "repeatability": 5e-6,
                   "cyclic_1x": 0.04 * _MRAD, "cyclic_2x": 0.02 * _MRAD, "backlash": 0.015 * _MRAD,
                   "thermal_expansion": 11.7e-6, "warmup_kelvin": 3.0, "warmup_time": 2400.0},
        "payload": 150.0,
        "instruments": {"at960": {"pose": {"xyz": [4.5, -2.0, 0.2], "rpy": [0, 0, 2.6]}, "noise": _AT960}},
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


UNMODELLED = ("compliance", "cyclic_1x", "cyclic_2x", "backlash", "thermal_expansion", "repeatability",
              "encoder_resolution")
"""Error terms no geometric model holds (the instrument's scale and distortion are the others)."""


def idealised(config: WorldConfig, keep: tuple[str, ...] = ()) -> WorldConfig:
    """The cell with only its geometric errors and random instrument noise (plus the terms in ``keep``).

    For testing one model on a world that has exactly what it models (e.g. a compliance
    identification with ``keep=("compliance",)``); the presets themselves stay realistic.
    """
    unknown = set(keep) - set(UNMODELLED) - {"scale_ppm", "distortion"}
    if unknown:
        raise KeyError(f"not an unmodelled term: {', '.join(sorted(unknown))}")
    out = config.model_copy(deep=True)
    for name in UNMODELLED:
        if name not in keep:
            setattr(out.errors, name, 0.0)
    for spec in out.instruments.values():
        if "scale_ppm" not in keep:
            spec.noise.scale_ppm = 0.0
        if "distortion" not in keep:
            spec.noise.distortion = 0.0
    return out
