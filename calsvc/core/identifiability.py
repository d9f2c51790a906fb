"""Which parameters the data can identify: pivoted QR of the column-scaled regressor.

Columns are scaled to unit norm (so metres and radians mix sanely), then a QR factorisation with
column pivoting orders them by how much new information each adds. The numerical rank is where
the diagonal of R drops below ``tol`` times its first entry; the columns before it are kept, the
rest dropped, and each dropped column is expressed as a combination of the kept ones (what
absorbed it). Exact ties (e.g. ``joint1.q0`` and ``base.rz``) go to the earlier parameter, so base
and joint parameters are preferred over marker parameters in the report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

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

    @property
    def kept_names(self) -> list[str]:
        return [self.names[i] for i in self.kept]

    @property
    def rank(self) -> int:
        return len(self.kept)


_CHUNK = 8192
"""Rows per block of the blocked QR in :func:`analyse`."""


def column_scale(jac: Array) -> Array:
    norms = np.linalg.norm(jac, axis=0)
    result: Array = np.where(norms > 0, norms, 1.0)
    return result


def analyse(
    jac: Array, names: list[str], tol: float = 1e-6, candidates: list[int] | None = None
) -> Identifiability:
    """Choose a maximal well-determined parameter subset of ``jac``'s columns (restricted to candidates)."""
    cand = list(range(jac.shape[1])) if candidates is None else list(candidates)
    norms = np.sqrt(np.einsum("ij,ij->j", jac[:, cand], jac[:, cand])) if jac.shape[0] <= _CHUNK else \
        np.sqrt(sum(np.einsum("ij,ij->j", jac[b:b + _CHUNK, cand], jac[b:b + _CHUNK, cand])
                    for b in range(0, jac.shape[0], _CHUNK)))
    zero = norms <= 1e-12 * max(float(norms.max(initial=0.0)), 1e-300)
    # A tiny priority bias breaks exact ties in favour of earlier columns.
    bias = 1.0 + 1e-7 * (len(cand) - np.arange(len(cand))) / max(len(cand), 1)
    factor = np.where(zero, 0.0, bias / np.where(norms > 0, norms, 1.0))
    if jac.shape[0] > 2 * len(cand):
        # Column pivoting sees only column norms after orthogonal updates: the small R factor of
        # an unpivoted QR has the same ones, and is much cheaper to pivot than the tall matrix.
        # Built block by block (R of [R; next rows]), so a large data set is never copied whole.
        scaled = np.zeros((0, len(cand)))
        for b in range(0, jac.shape[0], _CHUNK):
            block = np.vstack([scaled, jac[b:b + _CHUNK, cand] * factor])
            scaled = np.asarray(np.linalg.qr(block, mode="r"), dtype=float)
    else:
        scaled = jac[:, cand] * factor
    _, r, perm = scipy.linalg.qr(scaled, mode="economic", pivoting=True)
    diag = np.abs(np.diag(r))
    rank = int(np.sum(diag > tol * diag[0])) if diag.size and diag[0] > 0 else 0
    kept_local = sorted(int(i) for i in perm[:rank])
    kept = [cand[i] for i in kept_local]
    dropped: list[Dropped] = []
    basis = scaled[:, kept_local]
    rest = sorted(int(i) for i in perm[rank:])
    coefs = np.linalg.lstsq(basis, scaled[:, rest], rcond=None)[0] if rest and rank else np.zeros((rank, len(rest)))
    for col, i in enumerate(rest):
        name = names[cand[i]]
        if zero[i] or not rank:
            dropped.append(Dropped(name, [], "has no effect on the measurements"))
            continue
        coef = coefs[:, col]
        order = np.argsort(-np.abs(coef))
        absorbed = [(names[kept[k]], float(coef[k])) for k in order[:3] if abs(coef[k]) > 1e-3]
        dropped.append(Dropped(name, absorbed, "a combination of kept parameters"))
    if rank:
        s = np.linalg.svd(basis, compute_uv=False)
        condition = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    else:
        condition = float("inf")
    return Identifiability(list(names), kept, dropped, condition, diag)
