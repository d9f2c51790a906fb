"""Per-pose position errors of a calibration: ``DIR/errors.csv``, written, read, or recomputed.

``report.json`` carries only statistics; the report's histograms, per-pose bars, workspace map
and 3-D pose plot need one error per observation. ``write_errors_csv`` writes them next to the
other result files when the observations are at hand (identification, campaign). For a result
directory without the file, ``recompute_errors`` predicts the "after" positions with the complete
model (``model.json``: geometry, compliance, cyclic joint errors) or, without one, from
``cell.urdf`` (pinocchio forward kinematics of the ``marker_<name>`` frames in ``measurement``)
and, when the nominal model is known, refits the "before" frame (base and
markers on the nominal kinematics, as ``calibrate`` defines it).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calsvc.core.chain import SerialChain
from calsvc.core.identify import CalibrationResult, IdentifyOptions, calibrate
from calsvc.core.observations import Observations
from calsvc.core.stats import position_errors

ERRORS_CSV = "errors.csv"
COLUMNS = ["set", "pose", "marker", "region", "error_before", "error_after", "x", "y", "z"]
"""Required columns; ``outlier`` (1: the pose was flagged and left out of the fit and the statistics)
and, for full-pose observations, ``angle_before``/``angle_after`` (orientation error, rad) follow."""
EXTRA_COLUMNS = ["outlier", "angle_before", "angle_after"]

Regions = Mapping[str, Mapping[int, str]]
"""Region label per pose id, per set ("calibration" / "validation")."""


class ErrorsFileError(ValueError):
    """errors.csv is unreadable or not in the expected layout."""


@dataclass(frozen=True)
class PoseErrors:
    """One row per observation (marker per pose); errors and positions in metres.

    ``before`` is NaN where the nominal model was not available to recompute it.
    """

    set: tuple[str, ...]
    pose: np.ndarray
    marker: tuple[str, ...]
    region: tuple[str, ...]
    before: np.ndarray
    after: np.ndarray
    position: np.ndarray
    """Measured positions in the instrument frame."""
    outlier: np.ndarray | None = None
    """Per row: the pose was flagged as an outlier (None: not known)."""

    @property
    def rows(self) -> int:
        return len(self.set)

    @property
    def sets(self) -> list[str]:
        return sorted(set(self.set), key=self.set.index)

    @property
    def has_before(self) -> bool:
        return bool(np.any(np.isfinite(self.before)))

    def select(self, pose_set: str) -> PoseErrors:
        mask = np.array([s == pose_set for s in self.set], dtype=bool)
        pick = np.flatnonzero(mask)
        return PoseErrors(
            set=tuple(self.set[i] for i in pick), pose=self.pose[mask], marker=tuple(self.marker[i] for i in pick),
            region=tuple(self.region[i] for i in pick), before=self.before[mask], after=self.after[mask],
            position=self.position[mask], outlier=None if self.outlier is None else self.outlier[mask],
        )

    def per_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pose ids, mean error before, mean error after) with the markers of one pose averaged."""
        ids = np.unique(self.pose)
        before = np.array([np.mean(self.before[self.pose == p]) for p in ids])
        after = np.array([np.mean(self.after[self.pose == p]) for p in ids])
        return ids, before, after


def _rows_of(pose_set: str, obs: Observations, before: np.ndarray, after: np.ndarray,
             regions: Mapping[int, str]) -> list[list[Any]]:
    return [
        [pose_set, int(obs.pose[i]), obs.marker[i], regions.get(int(obs.pose[i]), ""), repr(float(before[i])),
         repr(float(after[i])), *(repr(float(v)) for v in obs.position[i])]
        for i in range(obs.rows)
    ]


def _angle_errors(predicted: np.ndarray, obs: Observations) -> np.ndarray:
    from calsvc.core import se3

    if obs.quaternion is None:
        return np.full(obs.rows, math.nan)
    rm = se3.quat_to_matrix(obs.quaternion)
    angle: np.ndarray = np.linalg.norm(se3.log3(np.swapaxes(rm, -1, -2) @ predicted[:, :3, :3]), axis=-1)
    return angle


def write_errors_csv(directory: Path | str, result: CalibrationResult, calibration: Observations,
                     validation: Observations | None = None, regions: Regions | None = None) -> Path:
    """Write ``directory/errors.csv``: one row per observation with its error before and after, whether
    its pose was flagged as an outlier and, for full poses, the orientation errors."""
    sets = {"calibration": (calibration, result.outliers)} | (
        {"validation": (validation, result.validation_outliers)} if validation is not None else {})
    rows: list[list[Any]] = []
    for label, (obs, flags) in sets.items():
        before = position_errors(result.predict_before(obs), obs.position)
        after = position_errors(result.predict(obs), obs.position)
        outlier = flags if flags.shape == (obs.rows,) else np.zeros(obs.rows, dtype=bool)
        a_before = _angle_errors(result.model.predict(result.x_before, obs), obs)
        a_after = _angle_errors(result.model.predict(result.x, obs), obs)
        for row, flag, ab, aa in zip(_rows_of(label, obs, before, after, (regions or {}).get(label, {})),
                                     outlier, a_before, a_after, strict=True):
            rows.append([*row, int(flag), "" if math.isnan(ab) else repr(float(ab)),
                         "" if math.isnan(aa) else repr(float(aa))])
    path = Path(directory) / ERRORS_CSV
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS + EXTRA_COLUMNS)
        writer.writerows(rows)
    return path


def read_errors_csv(path: Path | str) -> PoseErrors:
    path = Path(path)
    try:
        rows = list(csv.DictReader(path.read_text().splitlines()))
    except OSError as exc:
        raise ErrorsFileError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if not rows:
        raise ErrorsFileError(f"{path}: no rows")
    missing = [c for c in COLUMNS if c not in rows[0]]
    if missing:
        raise ErrorsFileError(f"{path}:1: missing columns {', '.join(missing)}")
    try:
        numbers = np.array([[float(r[c]) for c in ("error_before", "error_after", "x", "y", "z")] for r in rows])
        poses = np.array([int(r["pose"]) for r in rows])
        outlier = np.array([int(r["outlier"] or 0) == 1 for r in rows]) if "outlier" in rows[0] else None
    except (TypeError, ValueError) as exc:
        raise ErrorsFileError(f"{path}: a numeric column holds a non-number ({exc})") from None
    return PoseErrors(
        set=tuple(r["set"] for r in rows), pose=poses, marker=tuple(r["marker"] for r in rows),
        region=tuple(r["region"] for r in rows), before=numbers[:, 0], after=numbers[:, 1],
        position=numbers[:, 2:5], outlier=outlier,
    )


def read_regions(path: Path | str) -> dict[int, str]:
    """The optional ``region`` column of an observation CSV, by pose id (empty if there is none)."""
    lines = Path(path).read_text().splitlines()
    if not lines or "region" not in next(csv.reader(lines[:1]), []):
        return {}  # no region column: the rows need not be parsed
    rows = list(csv.DictReader(lines))
    if not rows or "region" not in rows[0]:
        return {}
    out: dict[int, str] = {}
    for r in rows:
        try:
            out[int(r["pose"])] = (r["region"] or "").strip()
        except (KeyError, TypeError, ValueError):
            continue
    return out


class CellModel:
    """Forward kinematics of ``cell.urdf``: marker frames in ``measurement`` for q1..qN."""

    def __init__(self, urdf_xml: str) -> None:
        import pinocchio as pin

        self._pin = pin
        try:
            self.model = pin.buildModelFromXML(urdf_xml)
        except Exception as exc:  # pinocchio raises plain RuntimeError/ValueError
            raise ErrorsFileError(f"cell.urdf: pinocchio cannot parse it: {exc}") from exc
        self.data = self.model.createData()

    def _frame(self, marker: str) -> int:
        name = f"marker_{marker}"
        if not self.model.existFrame(name):
            raise ErrorsFileError(f"cell.urdf has no frame {name!r} for marker {marker!r}")
        return int(self.model.getFrameId(name))

    def _q_indices(self, frame: int) -> list[int]:
        """Configuration indices of the joints from the root to ``frame``, in chain order."""
        path: list[int] = []
        j = int(self.model.frames[frame].parentJoint)
        while j > 0:
            path.append(j)
            j = int(self.model.parents[j])
        return [int(self.model.joints[j].idx_q) for j in reversed(path)]

    def predict(self, obs: Observations) -> np.ndarray:
        pin = self._pin
        out = np.empty((obs.rows, 3))
        q = pin.neutral(self.model)
        for marker in obs.markers:
            frame = self._frame(marker)
            idx = self._q_indices(frame)
            if len(idx) != obs.q.shape[1]:
                raise ErrorsFileError(
                    f"cell.urdf: marker_{marker} hangs from {len(idx)} joints, the observations have {obs.q.shape[1]}")
            for i in np.flatnonzero(np.array([m == marker for m in obs.marker])):
                q[idx] = obs.q[i]
                pin.framesForwardKinematics(self.model, self.data, q)
                out[i] = self.data.oMf[frame].translation
        return out


def _marker_starts(report: Mapping[str, Any], full_pose: bool) -> dict[str, np.ndarray]:
    from calsvc.core import se3

    starts: dict[str, np.ndarray] = {}
    for name, pose in (report.get("markers") or {}).items():
        xyz = np.array(pose["xyz"], dtype=float)
        if full_pose:
            starts[name] = se3.transform(se3.quat_to_matrix(np.array(pose["quaternion"], dtype=float)), xyz)
        else:
            starts[name] = xyz
    return starts


def _after_model(directory: Path) -> Callable[[Observations], np.ndarray]:
    """Marker positions predicted after calibration: ``model.json`` holds every term of the identified model
    (compliance, cyclic joint errors), ``cell.urdf`` only its geometry, so it is used when there is no model.json."""
    from calsvc.io.modelfile import FILENAME, read_model_file

    if (directory / FILENAME).is_file():
        model = read_model_file(directory)  # an unreadable model.json is an InputError naming the field
        return lambda obs: model.predict(obs.q, list(obs.marker))[:, :3, 3]
    try:
        cell = CellModel((directory / "cell.urdf").read_text())
    except OSError as exc:
        raise ErrorsFileError(f"{directory / 'cell.urdf'}: cannot read: {exc.strerror or exc}") from exc
    return cell.predict


def recompute_errors(directory: Path | str, report: Mapping[str, Any], sets: Mapping[str, Observations],
                     regions: Regions | None = None, nominal: SerialChain | None = None) -> PoseErrors:
    """Per-observation errors after calibration from the complete model (``model.json``, else ``cell.urdf``)
    and, with ``nominal``, before it from a refit of the base and marker frames."""
    directory = Path(directory)
    predict_after = _after_model(directory)
    before_pred: dict[str, np.ndarray] = {}
    if nominal is not None and "calibration" in sets:
        cal = sets["calibration"]
        opts = IdentifyOptions(free=("base.", "marker."), check_data=False)
        frames_only = calibrate(nominal, cal, sets.get("validation"), marker0=_marker_starts(report, cal.full_pose),
                                options=opts)
        before_pred = {label: frames_only.predict_before(obs) for label, obs in sets.items()}
    columns: list[list[Any]] = []
    for label, obs in sets.items():
        after = position_errors(predict_after(obs), obs.position)
        before = (position_errors(before_pred[label], obs.position) if label in before_pred
                  else np.full(obs.rows, math.nan))
        columns += _rows_of(label, obs, before, after, (regions or {}).get(label, {}))
    return PoseErrors(
        set=tuple(r[0] for r in columns), pose=np.array([r[1] for r in columns], dtype=int),
        marker=tuple(r[2] for r in columns), region=tuple(r[3] for r in columns),
        before=np.array([float(r[4]) for r in columns]), after=np.array([float(r[5]) for r in columns]),
        position=np.array([[float(v) for v in r[6:9]] for r in columns]).reshape(-1, 3),
    )
