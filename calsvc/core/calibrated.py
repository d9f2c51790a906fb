"""The identified robot in physical terms: geometry, base, markers, compliance and cyclic joint errors.

:class:`CalibratedModel` is what ``calsvc predict``, ``calsvc compensate`` and the daemon's
compensation use: every term a calibration identified, whatever its level. For commanded
(encoder) joints q the real joint output is

    q_out_j = q_j + c_j tau_j(q) + sum_k ( a<k>c_j cos(k q_j) + a<k>s_j sin(k q_j) )

(compliance x gravity torque, cyclic transmission errors), and the instrument reads marker m at
``base @ chain.fk(q_out) @ markers[m]``: exactly what the fit predicted.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from calsvc.core.chain import SerialChain
from calsvc.core.compliance import CompliantErrorModel
from calsvc.core.cyclic import CyclicErrorModel, cyclic_error
from calsvc.core.identify import CalibrationResult
from calsvc.core.se3 import Array


@dataclass(frozen=True)
class CalibratedModel:
    chain: SerialChain
    """Calibrated geometry (joint offsets folded into the placements), base link -> tip."""
    base: Array
    """Robot base in the instrument (measurement) frame."""
    markers: Mapping[str, Array]
    """Tip -> marker transforms (4, 4)."""
    full_pose: bool = False
    """Whether the markers' orientations were identified (full-pose measurements)."""
    level: str = "geometric"
    compliance: Mapping[str, float] = field(default_factory=dict)
    """rad per N m of gravity torque, per joint name."""
    cyclic: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    """Per joint name, cyclic coefficients {"a1c", "a1s", "a2c", "a2s"} in rad."""
    torques: Callable[[Array], Array] | None = None
    """Gravity torques (P, N) at joints (P, N); needed when any compliance is non-zero."""

    def __post_init__(self) -> None:
        names = self.chain.joint_names
        unknown = sorted((set(self.compliance) | set(self.cyclic)) - set(names))
        if unknown:
            raise ValueError(f"joint terms name joints the chain lacks: {unknown}")
        if any(v != 0.0 for v in self.compliance.values()) and self.torques is None:
            raise ValueError("a model with joint compliance needs gravity torques")

    @property
    def has_joint_terms(self) -> bool:
        return any(v != 0.0 for v in self.compliance.values()) or any(
            v != 0.0 for c in self.cyclic.values() for v in c.values())

    def joint_error(self, q: Array) -> Array:
        """Joint output minus command (P, N) at commanded joints q (P, N)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        out = np.zeros_like(q)
        names = self.chain.joint_names
        if any(v != 0.0 for v in self.compliance.values()):
            assert self.torques is not None
            tau = np.asarray(self.torques(q), dtype=float)
            for joint, c in self.compliance.items():
                j = names.index(joint)
                out[:, j] += c * tau[:, j]
        for joint, coefficients in self.cyclic.items():
            j = names.index(joint)
            out[:, j] += cyclic_error(coefficients, q[:, j])
        return out

    def joint_output(self, q: Array) -> Array:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        result: Array = q + self.joint_error(q)
        return result

    def deflection(self) -> Callable[[Array], Array] | None:
        """``q -> joint_error(q)`` for :class:`calsvc.core.compensation.CompensationModel` (None if none)."""
        return self.joint_error if self.has_joint_terms else None

    def tip_poses(self, q: Array) -> Array:
        """Tip poses (P, 4, 4) in the robot base frame for commanded joints (P, N), every term applied."""
        result: Array = self.chain.fk(self.joint_output(q))
        return result

    def predict(self, q: Array, markers: Sequence[str]) -> Array:
        """Marker poses (P, 4, 4) in the instrument frame for commanded joints q (P, N), one marker per row."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if len(markers) != q.shape[0]:
            raise ValueError("one marker name per row of joints")
        unknown = sorted(set(markers) - set(self.markers))
        if unknown:
            raise ValueError(f"markers not in the model: {unknown}")
        tips = self.base @ self.tip_poses(q)
        out = np.empty_like(tips)
        names = np.array(markers, dtype=object)
        for m in set(markers):
            sel = names == m
            out[sel] = tips[sel] @ self.markers[m]
        return out


def from_result(result: CalibrationResult, level: str | None = None) -> CalibratedModel:
    """The physical model of a calibration, whatever its error model."""
    model, x = result.model, result.x
    compliance: dict[str, float] = {}
    cyclic: dict[str, dict[str, float]] = {}
    torques = None
    if isinstance(model, CompliantErrorModel):
        compliance = model.compliance(x)
        torques = model.torques if compliance else None
    if isinstance(model, CyclicErrorModel):
        cyclic = model.cyclic_terms(x)
    if level is None:
        level = "cyclic" if isinstance(model, CyclicErrorModel) else (
            "compliance" if isinstance(model, CompliantErrorModel) else "geometric")
    return CalibratedModel(chain=result.chain, base=result.base, markers=result.markers, full_pose=model.full_pose,
                           level=level, compliance=compliance, cyclic=cyclic, torques=torques)
