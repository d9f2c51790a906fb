"""Campaign plans: generators of joint targets, calibration and validation kept apart.

A plan is a list of specs (pydantic, discriminated by ``kind``); ``expand`` turns them into
:class:`PlannedPose` rows. Cartesian plans (Motta's cube regions, grids, random points in a box)
are solved by damped least-squares IK on the NOMINAL model for the first marker; a pose the IK
cannot reach, or that breaks the cell's limits or envelope, is kept with the reason it will be
skipped, so the journal shows every pose that was asked for.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from calsvc.campaign.safety import Safety
from calsvc.core.ik import solve_many
from calsvc.errors import LimitViolation

PoseSet = Literal["calibration", "validation"]


Seed = Annotated[int, Field(ge=0, le=2**63 - 1, description="a NumPy seed: 0 .. 2**63 - 1")]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class MottaPlan(_Spec):
    """Motta et al.: three central cubes of 3x3x3 poses and two external cubes of 9 (corners + centre)."""

    kind: Literal["motta"] = "motta"
    edge: float | None = Field(default=None, gt=0, description="cube edge (m); default 0.3 x the reach")
    centres: list[tuple[float, float, float]] | None = Field(
        default=None, min_length=5, max_length=5,
        description="five cube centres in the robot base frame, three central then two external "
        "(default: placed from the robot's reach)")
    seed: int = Field(default=0, ge=0, le=2**63 - 1, description="seeds the IK start configurations (wrist attitudes)")


class GridPlan(_Spec):
    kind: Literal["grid"] = "grid"
    min: tuple[float, float, float]
    max: tuple[float, float, float]
    counts: tuple[int, int, int] = (3, 3, 3)
    seed: Seed = 0

    @model_validator(mode="after")
    def _bounded(self) -> GridPlan:
        if min(self.counts) < 1 or max(self.counts) > 100 or int(np.prod(self.counts)) > 100000:
            raise ValueError("counts: each 1..100 and at most 100000 poses in all")
        return self


class RandomPlan(_Spec):
    """Random reachable poses: uniform in the cell's joint limits, or uniform points of a box via IK."""

    kind: Literal["random"] = "random"
    count: int = Field(gt=0, le=100000)
    seed: Seed = 0
    space: Literal["joint", "cartesian"] = "joint"
    box_min: tuple[float, float, float] | None = None
    box_max: tuple[float, float, float] | None = None
    regions: Literal["motta"] | None = Field(
        default=None, description="cartesian: sample inside the Motta cubes (default placement) instead of a box")


class JointsPlan(_Spec):
    kind: Literal["joints"] = "joints"
    poses: list[Annotated[list[float], Field(max_length=64)]] = Field(
        min_length=1, max_length=100000, description="joint targets in radians, chain order")

    @model_validator(mode="after")
    def _finite(self) -> JointsPlan:
        for i, row in enumerate(self.poses):
            if not all(np.isfinite(row)):
                raise ValueError(f"poses[{i}]: every joint value must be finite")
        return self


class FilePlan(_Spec):
    """A CSV of joint targets: header q1..qN, optional 'set' (calibration/validation) and 'region'."""

    kind: Literal["file"] = "file"
    path: str = Field(min_length=1, max_length=4096, pattern=r"^[^\x00]*$",
                      description="a file in STATE_DIR/plans")


PlanSpec = Annotated[MottaPlan | GridPlan | RandomPlan | JointsPlan | FilePlan, Field(discriminator="kind")]


@dataclass(frozen=True)
class PlannedPose:
    set: PoseSet
    region: str
    q: tuple[float, ...]
    reason: str | None = None
    """Why the pose will be skipped (unreachable, outside limits); None when it can be run."""


class PlanError(ValueError):
    pass


def _marker_offset(safety: Safety) -> np.ndarray:
    return next(iter(safety.markers.values())) if safety.markers else np.zeros(3)


def _samples(safety: Safety, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.maximum(safety.lower, -np.pi), np.minimum(safety.upper, np.pi)
    q = rng.uniform(lo, hi, (n, safety.chain.dof))
    tips = safety.chain.fk(q)
    off = _marker_offset(safety)
    pts = np.einsum("pij,j->pi", tips[:, :3, :3], off) + tips[:, :3, 3]
    return q, pts


def motta_regions(safety: Safety, edge: float | None = None,
                  centres: list[tuple[float, float, float]] | None = None) -> tuple[list[np.ndarray], float]:
    """The five cube centres (three central, two external) and the edge length."""
    _, pts = _samples(safety, 4000, np.random.default_rng(12345))
    radial = np.linalg.norm(pts[:, :2], axis=1)
    reach = float(np.percentile(radial, 90))
    z0 = float(np.median(pts[:, 2]))
    size = edge if edge is not None else 0.3 * reach
    if centres is not None:
        if len(centres) != 5:
            raise PlanError(f"motta: {len(centres)} centres given, the plan has five cubes")
        return [np.array(c, dtype=float) for c in centres], size

    def at(r: float, azimuth_deg: float, z: float) -> np.ndarray:
        a = np.radians(azimuth_deg)
        return np.array([r * np.cos(a), r * np.sin(a), z])

    # Central cubes side by side in front of the robot, the external ones out to the sides, one low
    # and one high: the spread of joint values the identification needs.
    central = [at(0.7 * reach, a, z0 + dz * reach) for a, dz in ((-40.0, -0.075), (0.0, 0.0), (40.0, 0.075))]
    external = [at(0.55 * reach, -90.0, z0 - 0.4 * reach), at(0.55 * reach, 90.0, z0 + 0.35 * reach)]
    return central + external, size


def _cube_points(centre: np.ndarray, edge: float, full: bool) -> np.ndarray:
    h = edge / 2
    if full:
        g = np.linspace(-h, h, 3)
        grid: np.ndarray = np.array([[x, y, z] for x in g for y in g for z in g]) + centre
        return grid
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    points: np.ndarray = np.vstack([corners, np.zeros(3)]) + centre
    return points


def _solve(safety: Safety, targets: np.ndarray, seed: int, region: str, pose_set: PoseSet,
           tol: float = 1e-6) -> list[PlannedPose]:
    rng = np.random.default_rng(seed)
    qs, pts = _samples(safety, 3000, rng)
    off = _marker_offset(safety)
    out = []
    for target in targets:
        near = np.argsort(np.linalg.norm(pts - target, axis=1))[:6]
        (res,) = solve_many(safety.chain, target[None, :], qs[near], off, safety.lower, safety.upper, tol)
        q = tuple(float(v) for v in res.q)
        if not res.converged:
            reason = (f"unreachable: no IK solution within limits for ({target[0]:.3f}, {target[1]:.3f}, "
                      f"{target[2]:.3f}) m (closest {res.error * 1e3:.1f} mm)")
            out.append(PlannedPose(pose_set, region, q, reason))
            continue
        out.append(PlannedPose(pose_set, region, q, _violation(safety, res.q)))
    return out


def _violation(safety: Safety, q: np.ndarray) -> str | None:
    try:
        safety.check(q)
    except LimitViolation as exc:
        return str(exc)
    return None


def expand(spec: MottaPlan | GridPlan | RandomPlan | JointsPlan | FilePlan, safety: Safety,
           pose_set: PoseSet) -> Iterator[PlannedPose]:
    """The poses of one plan spec, in order."""
    if isinstance(spec, MottaPlan):
        centres, edge = motta_regions(safety, spec.edge, spec.centres)
        for i, c in enumerate(centres):
            central = i < 3
            name = f"central-{i + 1}" if central else f"external-{i - 2}"
            yield from _solve(safety, _cube_points(c, edge, central), spec.seed + 101 * i, name, pose_set)
    elif isinstance(spec, GridPlan):
        axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(spec.min, spec.max, spec.counts, strict=True)]
        pts = np.array([[x, y, z] for x in axes[0] for y in axes[1] for z in axes[2]])
        yield from _solve(safety, pts, spec.seed, "grid", pose_set)
    elif isinstance(spec, RandomPlan):
        yield from _random(spec, safety, pose_set)
    elif isinstance(spec, JointsPlan):
        for row in spec.poses:
            q = np.array(row, dtype=float)
            if q.shape != (safety.chain.dof,):
                raise PlanError(f"joints plan: a pose has {q.size} values, the robot has {safety.chain.dof}")
            yield PlannedPose(pose_set, "joints", tuple(row), _violation(safety, q))
    else:
        yield from _from_file(Path(spec.path), safety, pose_set)


def _random(spec: RandomPlan, safety: Safety, pose_set: PoseSet) -> Iterator[PlannedPose]:
    rng = np.random.default_rng(spec.seed)
    if spec.space == "joint":
        made, tries = 0, 0
        while made < spec.count:
            tries += 1
            if tries > 200 * spec.count:
                raise PlanError(f"random plan: only {made} of {spec.count} samples fit the limits and envelope")
            q, _ = _samples(safety, 1, rng)
            if safety.ok(q[0]):
                made += 1
                yield PlannedPose(pose_set, "random", tuple(float(v) for v in q[0]))
        return
    if spec.regions == "motta":
        centres, edge = motta_regions(safety)
        which = rng.integers(0, len(centres), spec.count)
        pts = np.array([centres[k] + rng.uniform(-edge / 2, edge / 2, 3) for k in which])
    else:
        if spec.box_min is None or spec.box_max is None:
            raise PlanError("random plan: space = cartesian needs box_min and box_max (or regions = motta)")
        pts = rng.uniform(spec.box_min, spec.box_max, (spec.count, 3))
    yield from _solve(safety, pts, spec.seed + 7, "random", pose_set)


def _from_file(path: Path, safety: Safety, default_set: PoseSet) -> Iterator[PlannedPose]:
    try:
        rows = list(csv.DictReader(path.read_text().splitlines()))
    except OSError as exc:
        raise PlanError(f"{path}: cannot read the pose file: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise PlanError(f"{path}: not a text (UTF-8) CSV of joint targets") from None
    if not rows:
        raise PlanError(f"{path}: no poses (a header q1..qN and one row per pose are needed)")
    cols = [f"q{i + 1}" for i in range(safety.chain.dof)]
    for lineno, row in enumerate(rows, start=2):
        try:
            q = np.array([float(row[c]) for c in cols])
        except (KeyError, TypeError, ValueError):
            raise PlanError(f"{path}:{lineno}: need numeric columns {','.join(cols)} (radians)") from None
        pose_set = (row.get("set") or default_set).strip()
        if pose_set not in ("calibration", "validation"):
            raise PlanError(f"{path}:{lineno}: set must be calibration or validation, not {pose_set!r}")
        yield PlannedPose(pose_set, (row.get("region") or "file").strip(), tuple(float(v) for v in q),  # type: ignore[arg-type]
                          _violation(safety, q))
