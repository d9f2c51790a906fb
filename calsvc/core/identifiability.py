"""Which parameters the data can identify: pivoted QR of the column-scaled regressor.

Columns are scaled to unit norm (so metres and radians mix sanely), then taken one by one in the
*gauge order* below: a column is kept when it adds a direction the kept ones do not span (its
component orthogonal to them is at least ``tol``), else dropped and expressed as a combination of
the kept ones (what absorbed it). Where directions are exchangeable the order decides which
parameter carries them, so the choice has a physical meaning:

1. the instrument -> base transform (``base.*``): the base absorbs the first joint's placement
   and the rotation about the first axis (``joint1.q0``);
2. the markers (``marker.*``): a point marker's position around the last axis carries what would
   otherwise be the last joint's offset, its position along the axis the last placement's shift;
3. the joints from the base to the tip, each as ``t*, r*, q0``: among exchangeable joint
   parameters (e.g. shifts along parallel axes) the one nearer the base is kept;
4. anything a richer model adds (e.g. compliance).

The joint parameters left out stay at their nominal values: a calibrated URDF stays usable with
another tool and another instrument.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calsvc.core.se3 import Array


@dataclass(frozen=True)
class Dropped:
    name: str
    absorbed_by: list[tuple[str, float]]
    reason: str


@dataclass(frozen=True)
class Identifiability:
    names: list[str]
    kept: list[int]
    dropped: list[Dropped]
    condition: float
    diagonal: Array
    """Per candidate, the norm of its unit column orthogonal to the kept ones before it."""

    @property
    def kept_names(self) -> list[str]:
        return [self.names[i] for i in self.kept]

    @property
    def rank(self) -> int:
        return len(self.kept)


def column_scale(jac: Array) -> Array:
    norms = np.linalg.norm(jac, axis=0)
    result: Array = np.where(norms > 0, norms, 1.0)
    return result


_CHUNK = 8192
"""Rows per block of the blocked QR in :func:`analyse`."""


def gauge_rank(name: str) -> int:
    """Position of a parameter's class in the gauge order (module docstring)."""
    if name.startswith("base."):
        return 0
    if name.startswith("marker."):
        return 1
    leaf = name.rsplit(".", 1)[-1]
    if leaf.startswith(("t", "r")) or leaf == "q0":
        return 2
    return 3


def analyse(
    jac: Array, names: list[str], tol: float = 1e-6, candidates: list[int] | None = None
) -> Identifiability:
    """Choose a maximal well-determined parameter subset of ``jac``'s columns (restricted to candidates)."""
    cand = list(range(jac.shape[1])) if candidates is None else list(candidates)
    # Column norms and, for a tall matrix, the small R factor, block by block (R of [R; next rows]):
    # a large data set's Jacobian (hundreds of MB) is never copied whole.
    rows = jac.shape[0]
    every = cand == list(range(jac.shape[1]))
    norms = np.sqrt(sum(np.einsum("ij,ij->j", block, block) for block in
                        (jac[b:b + _CHUNK] if every else jac[b:b + _CHUNK, cand]
                         for b in range(0, max(rows, 1), _CHUNK))))
    zero = norms <= 1e-12 * max(float(norms.max(initial=0.0)), 1e-300)
    factor = np.where(zero, 0.0, 1.0 / np.where(norms > 0, norms, 1.0))
    if rows > len(cand):
        # Inner products are all the greedy step needs: the small R factor of a QR has the same ones.
        scaled = np.zeros((0, len(cand)))
        for b in range(0, rows, _CHUNK):
            block = (jac[b:b + _CHUNK] if every else jac[b:b + _CHUNK, cand]) * factor
            scaled = np.asarray(np.linalg.qr(np.vstack([scaled, block]) if len(scaled) else block, mode="r"),
                                dtype=float)
    else:
        scaled = jac[:, cand] * factor
    order = sorted(range(len(cand)), key=lambda i: gauge_rank(names[cand[i]]))  # stable: chain order kept
    basis_q = np.zeros((scaled.shape[0], 0))
    kept_local: list[int] = []
    residual_norm = np.zeros(len(cand))
    for i in order:
        if zero[i]:
            continue
        v = scaled[:, i]
        for _ in range(2):  # Gram-Schmidt, twice for stability
            v = v - basis_q @ (basis_q.T @ v)
        residual_norm[i] = float(np.linalg.norm(v))
        if residual_norm[i] > tol:
            basis_q = np.column_stack([basis_q, v / residual_norm[i]])
            kept_local.append(i)
    kept_local.sort()
    rank = len(kept_local)
    kept = [cand[i] for i in kept_local]
    dropped: list[Dropped] = []
    basis = scaled[:, kept_local]
    rest = [i for i in range(len(cand)) if i not in set(kept_local)]
    coefs = np.linalg.lstsq(basis, scaled[:, rest], rcond=None)[0] if rest and rank else np.zeros((rank, len(rest)))
    for col, i in enumerate(rest):
        name = names[cand[i]]
        if zero[i] or not rank:
            dropped.append(Dropped(name, [], "has no effect on the measurements"))
            continue
        coef = coefs[:, col]
        largest = np.argsort(-np.abs(coef))
        absorbed = [(names[kept[k]], float(coef[k])) for k in largest[:3] if abs(coef[k]) > 1e-3]
        dropped.append(Dropped(name, absorbed, "a combination of kept parameters"))
    if rank:
        s = np.linalg.svd(basis, compute_uv=False)
        condition = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    else:
        condition = float("inf")
    return Identifiability(list(names), kept, dropped, condition, residual_norm)
