"""Cyclic joint errors: the transmission error of a reducer, once and twice per revolution.

A strain-wave or cycloidal reducer's output lags or leads its input by a periodic error of the
joint angle; the encoder sits on the motor side, so the joint's real output is

    q_out_j = q_j + sum_k ( a<k>c_j cos(k q_j) + a<k>s_j sin(k q_j) ),   k in harmonics (1, 2)

(``a sin(k q + phi)`` written linearly: ``a<k>c = a sin(phi)``, ``a<k>s = a cos(phi)``; radians).
:class:`CyclicErrorModel` is the compliant model (:mod:`calsvc.core.compliance`) with these four
parameters per revolute joint appended, ``<joint>.a1c, .a1s, .a2c, .a2s``. Like compliance they
act on the joint output, so each column is the joint's ``q0`` column times its basis function
evaluated at the commanded angle: the Jacobian stays analytic and exact.

Only revolute joints get cyclic terms (a prismatic joint has no revolution).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from calsvc.core.chain import SerialChain
from calsvc.core.compliance import CompliantErrorModel
from calsvc.core.identify import CalibrationResult, IdentifyOptions, calibrate
from calsvc.core.observations import Observations
from calsvc.core.se3 import Array

HARMONIC_LEAVES = ("c", "s")


def cyclic_names(joint: str, harmonics: tuple[int, ...] = (1, 2)) -> list[str]:
    """Parameter names of one joint's cyclic terms: ``<joint>.a1c``, ``<joint>.a1s``, ..."""
    return [f"{joint}.a{k}{leaf}" for k in harmonics for leaf in HARMONIC_LEAVES]


def harmonic_basis(q: Array, k: int, leaf: str) -> Array:
    """cos(k q) or sin(k q)."""
    result: Array = np.cos(k * q) if leaf == "c" else np.sin(k * q)
    return result


@dataclass
class CyclicErrorModel(CompliantErrorModel):
    """:class:`CompliantErrorModel` plus cyclic joint errors (``<joint>.a<k>c/s``, rad) per revolute joint.

    ``compliant=()`` and ``torques=None`` give a cyclic model without compliance.
    """

    cyclic: tuple[str, ...] | None = None
    """Joint names with cyclic terms; default every revolute joint."""
    harmonics: tuple[int, ...] = (1, 2)

    def __post_init__(self) -> None:
        super().__post_init__()
        wanted = self.cyclic
        if wanted is None:
            wanted = tuple(j.name for j in self.chain.joints if j.kind == "revolute")
        known = self.chain.joint_names
        bad = [n for n in wanted if n not in known or self.chain.joints[known.index(n)].kind != "revolute"]
        if bad:
            raise ValueError(f"cyclic joints must be revolute joints of the chain: {bad}")
        if not self.harmonics or any(k < 1 for k in self.harmonics):
            raise ValueError(f"harmonics must be positive integers, not {self.harmonics}")
        self.cyclic_columns: list[tuple[int, int, int, str]] = []
        """(column, joint index, harmonic, 'c' or 's')"""
        for name in wanted:
            j = known.index(name)
            for k in self.harmonics:
                for leaf in HARMONIC_LEAVES:
                    self.cyclic_columns.append((len(self.names), j, k, leaf))
                    self.names.append(f"{name}.a{k}{leaf}")

    def joint_terms(self, q: Array) -> list[tuple[int, int, Array]]:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        terms = super().joint_terms(q)
        terms += [(c, j, harmonic_basis(q[:, j], k, leaf)) for c, j, k, leaf in self.cyclic_columns]
        return terms

    def prior_groups(self) -> list[str]:
        groups = super().prior_groups()
        for c, _, _, _ in self.cyclic_columns:
            groups[c] = "cyclic"
        return groups

    def cyclic_terms(self, x: Array) -> dict[str, dict[str, float]]:
        """Per joint name, its cyclic coefficients {"a1c": rad, "a1s": rad, ...}."""
        out: dict[str, dict[str, float]] = {}
        for c, j, k, leaf in self.cyclic_columns:
            out.setdefault(self.chain.joints[j].name, {})[f"a{k}{leaf}"] = float(x[c])
        return out


def cyclic_error(coefficients: Mapping[str, float], q: Array) -> Array:
    """One joint's cyclic error (rad) at angles q from its coefficients {"a1c": .., "a2s": ..}."""
    q = np.asarray(q, dtype=float)
    out = np.zeros_like(q)
    for key, value in coefficients.items():
        if len(key) < 3 or key[0] != "a" or key[-1] not in HARMONIC_LEAVES or not key[1:-1].isdigit():
            raise ValueError(f"cyclic coefficient {key!r}: expected a<k>c or a<k>s")
        out += float(value) * harmonic_basis(q, int(key[1:-1]), key[-1])
    return out


def calibrate_cyclic(
    chain: SerialChain,
    observations: Observations,
    torques: Callable[[Array], Array] | None = None,
    validation: Observations | None = None,
    marker0: Mapping[str, Array] | None = None,
    base0: Array | None = None,
    options: IdentifyOptions | None = None,
    compliant: tuple[str, ...] | None = None,
    cyclic: tuple[str, ...] | None = None,
) -> CalibrationResult:
    """Identify geometry, base, markers, joint compliances (given torques) and cyclic joint errors."""
    markers = observations.markers
    starts = dict(marker0 or {})
    comp = compliant if torques is not None else ()

    def factory(b0: Array) -> CyclicErrorModel:
        return CyclicErrorModel(chain, markers, base0=b0, marker0=starts, full_pose=observations.full_pose,
                                torques=torques, compliant=comp, cyclic=cyclic)

    return calibrate(chain, observations, validation, marker0=starts, base0=base0, options=options,
                     model_factory=factory)
