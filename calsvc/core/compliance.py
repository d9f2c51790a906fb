"""Joint compliance identified with the geometry (level-3 calibration).

Each compliant joint j deflects under the gravity torque it carries: the joint output is
``q_j + c_j tau_j(q)`` where ``c_j`` (rad per N m) is the joint's compliance and ``tau_j`` the
gravity torque (:mod:`calsvc.core.gravity`: link inertials from the URDF plus a payload at the tip). The
compliant model is :class:`CompliantErrorModel`, the geometric :class:`ErrorModel` with one
more parameter ``<joint>.c`` per compliant joint: it evaluates the geometric model at the
deflected joint values, and since a joint's ``q0`` column is the derivative with respect to
that joint's angle, the compliance column is that column times ``tau_j`` (per row). Torques are
taken at the commanded (encoder) values: the deflection's own effect on the torque is second
order.

:func:`calibrate_compliant` runs the same steps as :func:`calsvc.core.identify.calibrate`
(registration, identifiability, before/after fits, standard errors, statistics) on it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from calsvc.core.chain import SerialChain
from calsvc.core.errormodel import ErrorModel
from calsvc.core.gravity import GravityTorques
from calsvc.core.identify import CalibrationResult, IdentifyOptions, calibrate
from calsvc.core.observations import Observations
from calsvc.core.se3 import Array

COMPLIANCE_UNIT = "rad/(N m)"

__all__ = ["COMPLIANCE_UNIT", "CompliantErrorModel", "GravityTorques", "calibrate_compliant", "deflection_function"]


@dataclass
class CompliantErrorModel(ErrorModel):
    """:class:`ErrorModel` plus one compliance parameter ``<joint>.c`` per compliant joint (appended)."""

    UNITS: ClassVar[dict[str, str]] = {**ErrorModel.UNITS, "compliance": COMPLIANCE_UNIT}

    torques: Callable[[Array], Array] | None = None
    compliant: tuple[str, ...] | None = None
    """Joint names with a compliance parameter; default every revolute joint."""
    _tau_key: bytes = field(default=b"", repr=False)
    _tau: Array = field(default_factory=lambda: np.empty(0), repr=False)
    _terms_key: bytes = field(default=b"", repr=False)
    _terms_cache: list[tuple[int, int, Array]] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        wanted = self.compliant
        if wanted is None:
            wanted = tuple(j.name for j in self.chain.joints if j.kind == "revolute")
        if self.torques is None and wanted:
            raise ValueError("a compliant model needs gravity torques (GravityTorques(chain, ...))")
        known = self.chain.joint_names
        unknown = [n for n in wanted if n not in known]
        if unknown:
            raise ValueError(f"compliant joints not in the chain: {unknown}")
        self.geometric_size = len(self.names)
        self.compliant_joints = [known.index(n) for n in wanted]
        self.compliance_columns: dict[int, int] = {}
        for j in self.compliant_joints:
            self.compliance_columns[j] = len(self.names)
            self.names.append(f"{known[j]}.c")

    def kinds(self) -> list[str]:
        base = super().kinds()
        columns = set(self.compliance_columns.values())
        return [("compliance" if i in columns else k) for i, k in enumerate(base)]

    def compliance(self, x: Array) -> dict[str, float]:
        return {self.chain.joints[j].name: float(x[c]) for j, c in self.compliance_columns.items()}

    def gravity(self, q: Array) -> Array:
        """Gravity torques (P, N), cached for the last joint array seen."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        key = q.tobytes()
        if key != self._tau_key:
            assert self.torques is not None
            self._tau, self._tau_key = np.asarray(self.torques(q), dtype=float), key
        return self._tau

    def deflection(self, x: Array, q: Array) -> Array:
        """Joint deflections (P, N) c_j tau_j(q) at joint values q (P, N)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        out = np.zeros_like(q)
        if not self.compliance_columns:
            return out
        tau = self.gravity(q)
        for j, c in self.compliance_columns.items():
            out[:, j] = x[c] * tau[:, j]
        return out

    def joint_terms(self, q: Array) -> list[tuple[int, int, Array]]:
        """The model's joint-output terms at commanded joints q (P, N): (column, joint, basis (P,)).

        The joint output is ``q_j + sum x[column] * basis`` over the terms of joint j; subclasses
        add their own terms (:mod:`calsvc.core.cyclic`).
        """
        if not self.compliance_columns:
            return []
        tau = self.gravity(q)
        return [(c, j, tau[:, j]) for j, c in self.compliance_columns.items()]

    def terms_key(self, q: Array) -> bytes:
        return b"".join(np.array([c, j], dtype=float).tobytes() + np.asarray(basis, dtype=float).tobytes()
                        for c, j, basis in self.joint_terms(q))

    def joint_error(self, x: Array, q: Array) -> Array:
        """Joint output minus command (P, N) at commanded joints q (P, N): every joint-output term."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        out = np.zeros_like(q)
        for c, j, basis in self.joint_terms(q):
            out[:, j] += x[c] * basis
        return out

    def _terms(self, q: Array) -> list[tuple[int, int, Array]]:
        """:meth:`joint_terms` of the last joint array seen (the fits evaluate the same poses many times)."""
        key = q.tobytes() + str(q.shape).encode()
        if key != self._terms_key:
            self._terms_cache, self._terms_key = self.joint_terms(q), key
        return self._terms_cache

    def _evaluate(self, x: Array, obs: Observations, jacobian: bool, joints: bool = True) -> tuple[Array, Array]:
        x = np.asarray(x, dtype=float)
        terms = self._terms(np.asarray(obs.q, dtype=float))
        delta = np.zeros_like(obs.q)
        for c, j, basis in terms:
            delta[:, j] += x[c] * basis
        deflected = dataclasses.replace(obs, q=obs.q + delta)
        poses, jac = super()._evaluate(x, deflected, jacobian, joints)
        if jacobian and joints:
            # A joint's q0 column is the derivative with respect to its output angle.
            for c, j, basis in terms:
                jac[:, :, c] = jac[:, :, 6 + 6 * j + 5] * basis[:, None]
        return poses, jac


def calibrate_compliant(
    chain: SerialChain,
    observations: Observations,
    torques: Callable[[Array], Array],
    validation: Observations | None = None,
    marker0: Mapping[str, Array] | None = None,
    base0: Array | None = None,
    options: IdentifyOptions | None = None,
    compliant: tuple[str, ...] | None = None,
) -> CalibrationResult:
    """Identify geometry, base, markers and joint compliances together (the result's model is compliant)."""
    markers = observations.markers
    starts = dict(marker0 or {})

    def factory(b0: Array) -> CompliantErrorModel:
        return CompliantErrorModel(chain, markers, base0=b0, marker0=starts, full_pose=observations.full_pose,
                                   torques=torques, compliant=compliant)

    return calibrate(chain, observations, validation, marker0=starts, base0=base0, options=options,
                     model_factory=factory)


def deflection_function(result: CalibrationResult) -> Callable[[Array], Array] | None:
    """Joint output errors q (P, N) -> (P, N) of a compliant (or cyclic) calibration (None for a geometric one).

    Pass it as :class:`calsvc.core.compensation.CompensationModel`'s ``deflection``.
    """
    model = result.model
    if not isinstance(model, CompliantErrorModel):
        return None
    x = result.x.copy()

    def deflection(q: Array) -> Array:
        return model.joint_error(x, q)

    return deflection
