"""The complete model file, ``DIR/model.json``: every identified term, not only the geometry.

``cell.urdf`` / ``robot.urdf`` carry the geometric part (what ROS and other tools read); a joint
that deflects under gravity or carries a reducer's cyclic error cannot be written into a URDF.
``model.json`` holds all of it, in the instrument (``measurement``) frame, SI units::

    {
      "format": "calsvc-model", "version": 1,
      "robot": "irb2000", "level": "cyclic", "tip": "tool0", "base_link": "base_link",
      "full_pose": false,
      "base_in_measurement": {"xyz": [x, y, z], "quaternion": [qx, qy, qz, qw]},
      "joints": [{"name": "joint1", "kind": "revolute", "axis": [0, 0, 1],
                  "origin": {"xyz": [...], "quaternion": [...]},     # calibrated placement
                  "lower": -3.14, "upper": 3.14, "velocity": 2.0, "effort": 100.0}, ...],
      "tip_origin": {"xyz": [...], "quaternion": [...]},             # last joint -> tip frame
      "markers": {"smr": {"xyz": [...], "quaternion": [...]}},       # tip frame -> marker
      "compliance": {"joint2": 1.0e-6, ...},                          # rad per N m
      "cyclic": {"joint1": {"a1c": 1e-4, "a1s": -2e-5, "a2c": 0, "a2s": 3e-5}, ...},   # rad
      "gravity": {"urdf": "nominal.urdf", "payload": 30.0, "payload_com": [0, 0, 0.1],
                  "vector": [0, 0, -9.81]}                            # or null without compliance
    }

Commanded joints q give joint outputs ``q + c tau(q) + sum_k a<k>c cos(kq) + a<k>s sin(kq)``
(``tau``: the static gravity torques (:mod:`calsvc.core.gravity`) of ``gravity.urdf``, a file beside model.json, plus the
payload, gravity in the robot base frame) and marker poses
``base_in_measurement @ fk(joint outputs) @ tip_origin @ marker``, where ``fk`` chains each joint's
origin and its motion about/along its axis.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calsvc.core import se3
from calsvc.core.calibrated import CalibratedModel
from calsvc.core.chain import Joint, SerialChain
from calsvc.core.compliance import GravityTorques
from calsvc.io.observations import InputError

FORMAT = "calsvc-model"
VERSION = 1
FILENAME = "model.json"
GRAVITY_URDF = "nominal.urdf"


@dataclass(frozen=True)
class GravitySpec:
    """How the gravity torques of a compliant model are computed (what model.json records)."""

    urdf: str
    """URDF text giving the link inertias."""
    payload: float = 0.0
    payload_com: Sequence[float] = (0.0, 0.0, 0.0)
    vector: Sequence[float] = (0.0, 0.0, -9.81)

    def torques(self, chain: SerialChain) -> GravityTorques:
        return GravityTorques(chain, urdf=self.urdf, payload=self.payload, payload_com=self.payload_com,
                              gravity=self.vector)


def _pose(t: np.ndarray) -> dict[str, list[float]]:
    return {"xyz": [float(v) for v in t[:3, 3]], "quaternion": [float(v) for v in se3.matrix_to_quat(t[:3, :3])]}


def model_document(model: CalibratedModel, robot: str, gravity: GravitySpec | None) -> dict[str, Any]:
    """The model.json document of a calibrated model (``gravity.urdf`` is written as GRAVITY_URDF)."""
    chain = model.chain
    has_compliance = any(v != 0.0 for v in model.compliance.values())
    return {
        "format": FORMAT, "version": VERSION, "robot": robot, "level": model.level,
        "tip": chain.tip_frame, "base_link": chain.base_link, "full_pose": model.full_pose,
        "base_in_measurement": _pose(model.base),
        "joints": [{"name": j.name, "kind": j.kind, "axis": [float(v) for v in j.axis], "origin": _pose(j.placement),
                    "lower": float(j.lower), "upper": float(j.upper), "velocity": float(j.velocity),
                    "effort": float(j.effort)} for j in chain.joints],
        "tip_origin": _pose(chain.tip),
        "markers": {m: _pose(t) for m, t in model.markers.items()},
        "compliance": {k: float(v) for k, v in model.compliance.items()},
        "cyclic": {k: {h: float(v) for h, v in c.items()} for k, c in model.cyclic.items()},
        "gravity": None if gravity is None or not has_compliance else {
            "urdf": GRAVITY_URDF, "payload": float(gravity.payload),
            "payload_com": [float(v) for v in gravity.payload_com], "vector": [float(v) for v in gravity.vector]},
        "units": {"length": "m", "angle": "rad", "compliance": "rad/(N m)", "payload": "kg"},
    }


def dumps(doc: Mapping[str, Any]) -> str:
    """JSON text of a model document, each vector on one line."""
    text = json.dumps(doc, indent=2)
    return re.sub(r"\[\s*(-?[0-9][^\[\]{}]*?)\s*\]",
                  lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text) + "\n"


def write_model_file(directory: Path, model: CalibratedModel, robot: str, gravity: GravitySpec | None) -> None:
    """DIR/model.json (and DIR/nominal.urdf for the gravity torques of a compliant model)."""
    doc = model_document(model, robot, gravity)
    (directory / FILENAME).write_text(dumps(doc))
    if doc["gravity"] is not None:
        assert gravity is not None
        (directory / GRAVITY_URDF).write_text(gravity.urdf)


class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, where: str, what: str) -> InputError:
        return InputError(f"{self.path}: {where}: {what}")

    def vector(self, value: Any, n: int, where: str) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(where, f"expected {n} numbers") from None
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise self.fail(where, f"expected {n} finite numbers")
        return arr

    def pose(self, value: Any, where: str) -> np.ndarray:
        if not isinstance(value, Mapping) or "xyz" not in value or "quaternion" not in value:
            raise self.fail(where, "expected {\"xyz\": [x, y, z], \"quaternion\": [qx, qy, qz, qw]}")
        quat = self.vector(value["quaternion"], 4, f"{where}.quaternion")
        if abs(np.linalg.norm(quat) - 1.0) > 1e-6:
            raise self.fail(f"{where}.quaternion", "not of unit length")
        return se3.transform(se3.quat_to_matrix(quat), self.vector(value["xyz"], 3, f"{where}.xyz"))

    def number(self, value: Any, where: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise self.fail(where, f"expected a finite number, not {value!r}")
        return float(value)


def read_model_file(directory: Path) -> CalibratedModel:
    """The CalibratedModel of DIR/model.json; every problem an InputError naming the file and field."""
    path = Path(directory) / FILENAME
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{directory}: no {FILENAME} (written by `calsvc identify` since the model levels)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not JSON: {exc}") from None
    r = _Reader(path)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise r.fail("format", f"expected \"{FORMAT}\"")
    if doc.get("version") != VERSION:
        raise r.fail("version", f"{doc.get('version')!r} is not a version this calsvc reads ({VERSION})")
    for key in ("joints", "markers", "base_in_measurement", "tip_origin"):
        if key not in doc:
            raise r.fail(key, "missing")
    joints = []
    if not isinstance(doc["joints"], list) or not doc["joints"]:
        raise r.fail("joints", "expected a non-empty list")
    for i, j in enumerate(doc["joints"]):
        where = f"joints[{i}]"
        if not isinstance(j, Mapping) or not isinstance(j.get("name"), str):
            raise r.fail(where, "expected an object with a name")
        kind = j.get("kind")
        if kind not in ("revolute", "prismatic"):
            raise r.fail(f"{where}.kind", f"{kind!r} is not revolute or prismatic")
        axis = r.vector(j.get("axis"), 3, f"{where}.axis")
        if abs(np.linalg.norm(axis) - 1.0) > 1e-6:
            raise r.fail(f"{where}.axis", "not a unit vector")
        joints.append(Joint(name=j["name"], placement=r.pose(j.get("origin"), f"{where}.origin"), axis=axis,
                            kind=kind, lower=r.number(j.get("lower", -np.pi), f"{where}.lower"),
                            upper=r.number(j.get("upper", np.pi), f"{where}.upper"),
                            velocity=r.number(j.get("velocity", 1.0), f"{where}.velocity"),
                            effort=r.number(j.get("effort", 100.0), f"{where}.effort")))
    chain = SerialChain(name=str(doc.get("robot", "robot")), joints=tuple(joints),
                        tip=r.pose(doc["tip_origin"], "tip_origin"), base_link=str(doc.get("base_link", "base_link")),
                        tip_frame=str(doc.get("tip", "tool0")))
    names = chain.joint_names
    if not isinstance(doc["markers"], Mapping) or not doc["markers"]:
        raise r.fail("markers", "expected at least one marker")
    markers = {str(m): r.pose(p, f"markers.{m}") for m, p in doc["markers"].items()}
    compliance = {}
    for k, v in (doc.get("compliance") or {}).items():
        if k not in names:
            raise r.fail(f"compliance.{k}", f"not a joint of the model ({', '.join(names)})")
        compliance[k] = r.number(v, f"compliance.{k}")
    cyclic: dict[str, dict[str, float]] = {}
    for k, c in (doc.get("cyclic") or {}).items():
        if k not in names:
            raise r.fail(f"cyclic.{k}", f"not a joint of the model ({', '.join(names)})")
        if not isinstance(c, Mapping):
            raise r.fail(f"cyclic.{k}", "expected {\"a1c\": rad, ...}")
        for h, v in c.items():
            if not (len(h) >= 3 and h[0] == "a" and h[1:-1].isdigit() and h[-1] in "cs"):
                raise r.fail(f"cyclic.{k}.{h}", "expected a coefficient named a<k>c or a<k>s")
            cyclic.setdefault(k, {})[h] = r.number(v, f"cyclic.{k}.{h}")
    torques = None
    gravity = doc.get("gravity")
    if any(v != 0.0 for v in compliance.values()):
        if not isinstance(gravity, Mapping):
            raise r.fail("gravity", "a model with compliance needs its gravity model")
        urdf_path = path.parent / str(gravity.get("urdf", GRAVITY_URDF))
        try:
            urdf = urdf_path.read_text()
        except OSError as exc:
            raise InputError(f"{urdf_path}: cannot read the gravity URDF: {exc.strerror or exc}") from exc
        spec = GravitySpec(urdf, r.number(gravity.get("payload", 0.0), "gravity.payload"),
                           tuple(r.vector(gravity.get("payload_com", [0, 0, 0]), 3, "gravity.payload_com")),
                           tuple(r.vector(gravity.get("vector", [0, 0, -9.81]), 3, "gravity.vector")))
        try:
            torques = spec.torques(chain)
        except (ValueError, RuntimeError) as exc:
            raise InputError(f"{urdf_path}: {exc}") from exc
    return CalibratedModel(chain=chain, base=r.pose(doc["base_in_measurement"], "base_in_measurement"),
                           markers=markers, full_pose=bool(doc.get("full_pose", False)),
                           level=str(doc.get("level", "geometric")), compliance=compliance, cyclic=cyclic,
                           torques=torques)


def model_files(result: Any, level: str, robot: str, gravity: GravitySpec | None) -> dict[str, str]:
    """The extra files of a result directory: model.json (and the gravity URDF of a compliant model)."""
    from calsvc.core.calibrated import from_result

    doc = model_document(from_result(result, level), robot, gravity)
    out = {FILENAME: dumps(doc)}
    if doc["gravity"] is not None and gravity is not None:
        out[GRAVITY_URDF] = gravity.urdf
    return out
