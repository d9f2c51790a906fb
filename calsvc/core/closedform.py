"""Closed-form inverse kinematics of the common industrial arm: every configuration at once.

Most six-axis industrial robots (ABB IRB, KUKA KR, Fanuc, Yaskawa, ...) have a base axis
perpendicular to a shoulder axis, an elbow axis parallel to the shoulder, and a spherical wrist
(the last three axes through one point). For such a chain the wrist centre fixes the first three
joints and the orientation the last three, each by a one-angle equation: up to 8 solutions per
tool pose (shoulder front/back, elbow up/down, wrist flip). They are computed here from the
chain's geometry at zero joint values, as rotations about its axes (the product of exponentials
with Paden-Kahan subproblems), so no Denavit-Hartenberg convention or per-robot table is
assumed. :func:`solutions` is exact for a chain of exactly that structure (a nominal model); a
calibrated chain departs from it by its errors, so its answers (for the ideal arm nearest it) are
starts for :mod:`calsvc.core.ik`'s iterations, a few steps from a solution.

Everything is vectorised over the targets: 10,000 poses take milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calsvc.core import se3
from calsvc.core.chain import SerialChain
from calsvc.core.se3 import Array

ANGLE_TOLERANCE = 0.01
"""rad: how far the axes may be from perpendicular / parallel for the structure (a calibrated
chain departs from its nominal one by about a milliradian)."""

WRIST_TOLERANCE = 0.002
"""m: how far the wrist axes may pass from one point."""


@dataclass(frozen=True)
class Arm:
    """The ideal arm nearest a chain: its axes (directions a, points c) at zero joint values, base
    frame, made exactly perpendicular / parallel / concurrent, and the tool pose."""

    a: Array
    """(6, 3) axis directions"""
    c: Array
    """(6, 3) a point on each axis (axes 4-6: the wrist centre)"""
    wrist: Array
    """(3,) wrist centre at zero joint values"""
    tool0: Array
    """(4, 4) tool pose at zero joint values"""


def arm(chain: SerialChain, tool: Array | None = None) -> Arm | None:
    """The ideal arm nearest ``chain`` with ``tool`` (tip -> tool), or None for another structure.

    A nominal chain of the structure is its own ideal arm (its solutions are exact); a calibrated
    one is within :data:`ANGLE_TOLERANCE` and :data:`WRIST_TOLERANCE` of its ideal arm, whose
    solutions are then a fraction of a millimetre from its own."""
    if chain.dof != 6 or not chain.revolute.all():
        return None
    frames, tip = chain.frames(np.zeros((1, 6)))
    a = np.array([frames[0, j, :3, :3] @ joint.axis for j, joint in enumerate(chain.joints)])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    c = frames[0, :, :3, 3].copy()
    if not (abs(a[0] @ a[1]) < ANGLE_TOLERANCE and np.linalg.norm(np.cross(a[1], a[2])) < ANGLE_TOLERANCE
            and abs(a[3] @ a[4]) < ANGLE_TOLERANCE and abs(a[4] @ a[5]) < ANGLE_TOLERANCE):
        return None
    wrist = _closest_point(c[3:], a[3:])  # well posed: axes 4 and 5 are perpendicular
    if not all(np.linalg.norm(np.cross(wrist - c[j], a[j])) < WRIST_TOLERANCE for j in (3, 4, 5)):
        return None
    # Snap: shoulder perpendicular to the base axis, elbow parallel to the shoulder, wrist axes
    # through one point, the middle one perpendicular to its neighbours.
    a[1] = _unit(a[1] - (a[1] @ a[0]) * a[0])
    a[2] = a[1] if a[2] @ a[1] > 0 else -a[1]
    a[4] = _unit(a[4] - (a[4] @ a[3]) * a[3])
    a[5] = _unit(a[5] - (a[5] @ a[4]) * a[4])
    c[3:] = wrist
    return Arm(a, c, wrist, tip[0] @ (np.eye(4) if tool is None else np.asarray(tool, dtype=float)))


def _unit(v: Array) -> Array:
    out: Array = v / np.linalg.norm(v)
    return out


def solutions(structure: Arm, targets: Array, slack: float = 0.0) -> Array:
    """All 8 joint solutions (P, 8, 6) for tool poses (P, 4, 4), NaN where a branch has none.

    Branch k: bit 0 the shoulder (base turned by about pi), bit 1 the elbow, bit 2 the wrist flip.
    Angles are in (-pi, pi]; the caller chooses among them and their 2 pi multiples. ``slack``:
    a target up to that fraction beyond the arm's reach (or inside its innermost reach) gets the
    stretched (folded) arm instead of NaN, the start to take for a real arm slightly unlike its
    ideal one."""
    p = _Problem(structure, np.asarray(targets, dtype=float), slack)
    out = np.empty((8, 6, p.n))  # component-major: contiguous rows of P, returned as a (P, 8, 6) view
    for i1, q1 in enumerate(p.shoulder()):
        for i3, (q2, q3, t6, tx) in enumerate(p.arm(q1)):
            for iw, (q4, q5, q6) in enumerate(p.wrist(t6, tx)):
                out[i1 + 2 * i3 + 4 * iw] = (q1, q2, q3, q4, q5, q6)
    result: Array = out.transpose(2, 0, 1)
    return result


def solution_near(structure: Arm, targets: Array, reference: Array, slack: float = 0.0) -> Array:
    """The solution (P, 6) in the branch nearest ``reference`` (P, 6) (a seed: joint by joint, the
    shoulder, then the elbow, then the wrist root nearer it, modulo 2 pi), NaN where it has none:
    a quarter of the work of :func:`solutions`."""
    p = _Problem(structure, np.asarray(targets, dtype=float), slack)
    ref = np.asarray(reference, dtype=float)
    q1 = _nearer(*p.shoulder(), ref[:, 0])
    (q2a, q3a, t6a, txa), (q2b, q3b, t6b, txb) = p.arm(q1)
    pick = _nearer_mask(q3a, q3b, ref[:, 2])
    q2, q3 = np.where(pick, q2a, q2b), np.where(pick, q3a, q3b)
    t6, tx = np.where(pick, t6a, t6b), np.where(pick, txa, txb)
    (q4a, q5a, q6a), (q4b, q5b, q6b) = p.wrist(t6, tx)
    da = _turns(q4a - ref[:, 3]) ** 2 + _turns(q5a - ref[:, 4]) ** 2 + _turns(q6a - ref[:, 5]) ** 2
    db = _turns(q4b - ref[:, 3]) ** 2 + _turns(q5b - ref[:, 4]) ** 2 + _turns(q6b - ref[:, 5]) ** 2
    first = ~(db < da)  # ties and NaN in b: the first
    return np.stack([q1, q2, q3, np.where(first, q4a, q4b), np.where(first, q5a, q5b), np.where(first, q6a, q6b)],
                    axis=1)


class _Problem:
    """One batch of targets for the closed form: the wrist centres and the two vectors the wrist
    must turn (the wrist has to make (R1 R2 R3)^-1 R_target R_tool0^-1; only its action on a6 and
    on a direction x perpendicular to a6 is needed). Vectors are component-major, (3, P)."""

    def __init__(self, s: Arm, t: Array, slack: float) -> None:
        self.s, self.slack, self.n = s, slack, t.shape[0]
        # The wrist centre is fixed in the last link, so it sits at target @ tool0^-1 @ wrist.
        self.w = (t @ (se3.inverse(s.tool0) @ np.append(s.wrist, 1.0)))[:, :3].T
        self.x = _unit(np.cross(s.a[5], s.a[4]))
        m = t[:, :3, :3] @ s.tool0[:3, :3].T
        self.m6, self.mx = (m @ s.a[5]).T, (m @ self.x).T

    def shoulder(self) -> tuple[Array, Array]:
        """Both q1: turning back by q1 brings the wrist centre to its zero-pose height along axis 2
        (rotations about axes 2 and 3 keep that component)."""
        s = self.s
        q_a, q_b = _angles_back(s.a[0], self.w - s.c[0][:, None], s.a[1], (s.wrist - s.c[0]) @ s.a[1], self.slack)
        return _wrap(q_a), _wrap(q_b)

    def arm(self, q1: Array) -> list[tuple[Array, Array, Array, Array]]:
        """For both elbow roots at this q1: (q2, q3, and the wrist's a6 and x targets)."""
        s = self.s
        a, c = s.a, s.c[:, :, None]
        back1 = _Turn(a[0], -q1)
        w1 = c[0] + back1(self.w - c[0])
        out = []
        # Joint 3: the distance from axis 2 to the wrist centre, set by the elbow alone.
        for q3 in (_wrap(q) for q in _elbow(s, w1, self.slack)):
            p3 = c[2] + _Turn(a[2], q3)(np.broadcast_to((s.wrist - s.c[2])[:, None], w1.shape))
            q2, (cos2, sin2) = _turn_between(a[1], p3 - c[1], w1 - c[1])
            t6, tx = self.m6, self.mx
            for turn in (back1, _Turn(a[1], cos_sin=(cos2, -sin2)), _Turn(a[2], -q3)):
                t6, tx = turn(t6), turn(tx)
            out.append((q2, q3, t6, tx))
        return out

    def wrist(self, t6: Array, tx: Array) -> list[tuple[Array, Array, Array]]:
        return _wrist(self.s.a[3], self.s.a[4], self.s.a[5], self.x, t6, tx)


def _turns(d: Array) -> Array:
    """Angle differences folded into [-pi, pi)."""
    out: Array = np.mod(d + np.pi, 2 * np.pi) - np.pi
    return out


def _nearer_mask(a: Array, b: Array, ref: Array) -> np.ndarray:
    """Where a (not NaN) is at least as near ref as b (modulo 2 pi), or b is NaN."""
    da, db = np.abs(_turns(a - ref)), np.abs(_turns(b - ref))
    mask: np.ndarray = ~(db < da)
    return mask


def _nearer(a: Array, b: Array, ref: Array) -> Array:
    out: Array = np.where(_nearer_mask(a, b, ref), a, b)
    return out


def nearest_within(solved: Array, reference: Array, lower: Array, upper: Array) -> tuple[Array, np.ndarray]:
    """Per target the solution (with joints shifted by 2 pi multiples) within the limits that is
    nearest ``reference`` ((N,), or (P, N): one per target) in joint space, and whether there was
    one (P,)."""
    ordered = ordered_within(solved, reference, lower, upper)
    return ordered[:, 0], np.all(np.isfinite(ordered[:, 0]), axis=1)


def ordered_within(solved: Array, reference: Array, lower: Array, upper: Array) -> Array:
    """The solutions (P, K, N) within the limits (joints shifted by 2 pi multiples where that brings
    them in), nearest ``reference`` ((N,) or (P, N)) first; NaN rows after the last."""
    sv = np.asarray(solved, dtype=float).transpose(1, 2, 0)  # (K, N, P): a free view of solutions' layout
    ref = np.asarray(reference, dtype=float)
    ref = ref[:, None] if ref.ndim == 1 else ref.T  # (N, 1) or (N, P)
    lo, hi = lower[:, None], upper[:, None]
    shifted = _shift_into(sv, ref, lo, hi)
    inside = np.all((shifted >= lo) & (shifted <= hi), axis=1)  # (K, P)
    dist = np.where(inside, np.sum((shifted - ref) ** 2, axis=1), np.inf)
    order = np.argsort(dist, axis=0, kind="stable")
    out = np.take_along_axis(shifted, order[:, None, :], axis=0)
    missing = ~np.isfinite(np.take_along_axis(dist, order, axis=0))  # (K, P)
    out = np.where(missing[:, None, :], np.nan, out)
    result: Array = out.transpose(2, 0, 1)
    return result


def _shift_into(q: Array, reference: Array, lower: Array, upper: Array) -> Array:
    """Joint angles (K, N, P) of joints with more than (-pi, pi] of range moved by multiples of 2 pi
    to the value nearest ``reference`` ((N, 1) or (N, P)) inside ``lower``/``upper`` ((N, 1))
    where there is one."""
    out = q.copy()
    wide = np.flatnonzero((lower[:, 0] < -np.pi) | (upper[:, 0] > np.pi))
    if wide.size == 0:
        return out
    lo, hi, ref = lower[wide], upper[wide], reference[wide]
    near = q[:, wide] + 2 * np.pi * np.round((ref - q[:, wide]) / (2 * np.pi))
    for step in (-1.0, 1.0):  # the nearest may be just outside while a neighbour turn is inside
        other = near + step * 2 * np.pi
        near = np.where(((near < lo) | (near > hi)) & (other >= lo) & (other <= hi), other, near)
    out[:, wide] = near
    return out


def _closest_point(points: Array, directions: Array) -> Array:
    """The point nearest (least squares) to the lines through ``points`` along ``directions``."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for p, d in zip(points, directions, strict=True):
        m = np.eye(3) - np.outer(d, d)
        a += m
        b += m @ p
    result: Array = np.asarray(np.linalg.solve(a, b), dtype=float)
    return result


class _Turn:
    """Rotation about a unit axis by angles (P,) (or by the angles of cosines and sines), applied
    to vectors (3, P) (Rodrigues)."""

    def __init__(self, axis: Array, angle: Array | None = None, cos_sin: tuple[Array, Array] | None = None) -> None:
        self.axis, self.k = axis, se3.skew(axis)
        if cos_sin is None:
            angle = np.asarray(angle, dtype=float)
            cos_sin = (np.cos(angle), np.sin(angle))
        self.cos: Array = cos_sin[0]
        self.sin: Array = cos_sin[1]

    def __call__(self, v: Array) -> Array:
        out: Array = v * self.cos + (self.k @ v) * self.sin + self.axis[:, None] * ((self.axis @ v) * (1.0 - self.cos))
        return out


def _solve_cos_sin(a: Array, b: Array, d: Array, slack: float = 0.0) -> tuple[Array, Array]:
    """Both q with a cos q + b sin q = d (NaN where |d| > hypot(a, b) (1 + slack))."""
    r = np.hypot(a, b)
    phi = np.arctan2(b, a)
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = np.arccos(np.where(np.abs(d) <= r * (1 + 1e-12 + slack), np.clip(d / r, -1.0, 1.0), np.nan))
    return phi + delta, phi - delta


def _angles_back(axis: Array, v: Array, direction: Array, d: float, slack: float = 0.0) -> tuple[Array, Array]:
    """Both angles q for which v (3, P) turned about ``axis`` by -q has component d along
    ``direction`` (perpendicular to the axis)."""
    # (R(-q) v).e = cos q (v.e) - sin q ((axis x v).e) for e perpendicular to the axis.
    return _solve_cos_sin(direction @ v, -(direction @ (se3.skew(axis) @ v)), np.full(v.shape[1], d), slack)


def _elbow(s: Arm, w1: Array, slack: float = 0.0) -> tuple[Array, Array]:
    """Both elbow angles giving the wrist centre its distance to the shoulder axis (subproblem 3)."""
    a3 = s.a[2]
    u = s.wrist - s.c[2]  # forearm, zero pose
    e = s.c[2] - s.c[1]  # shoulder axis -> elbow axis
    u_p, e_p = u - (u @ a3) * a3, e - (e @ a3) * a3
    target = w1 - s.c[1][:, None]
    target_p = target - a3[:, None] * (a3 @ target)
    # |e_p + R(q3) u_p|^2 = |target_p|^2 with e_p.R(q3)u_p = cos q3 (e_p.u_p) + sin q3 (e_p.(a3 x u_p))
    d = 0.5 * (np.sum(target_p**2, axis=0) - e_p @ e_p - u_p @ u_p)
    n = w1.shape[1]
    return _solve_cos_sin(np.full(n, e_p @ u_p), np.full(n, e_p @ np.cross(a3, u_p)), d, slack)


def _turn_between(axis: Array, u: Array, v: Array) -> tuple[Array, tuple[Array, Array]]:
    """The angle (P,) turning u onto v (3, P) about ``axis`` (subproblem 1: their projections),
    with its cosine and sine."""
    # |u_p||v_p| sin = axis.(u x v), |u_p||v_p| cos = u.v - (axis.u)(axis.v)
    (ux, uy, uz), (vx, vy, vz) = u, v
    sin = axis[0] * (uy * vz - uz * vy) + axis[1] * (uz * vx - ux * vz) + axis[2] * (ux * vy - uy * vx)
    cos = ux * vx + uy * vy + uz * vz - (axis @ u) * (axis @ v)
    norm = np.hypot(sin, cos)
    norm[norm == 0] = 1.0
    return np.arctan2(sin, cos), (cos / norm, sin / norm)


def _wrist(a4: Array, a5: Array, a6: Array, x: Array, t6: Array, tx: Array) -> list[tuple[Array, Array, Array]]:
    """Both (q4, q5, q6) with R(a4, q4) R(a5, q5) R(a6, q6) taking a6 to t6 and x to tx (3, P):
    a4 and a6 perpendicular to a5, x perpendicular to a6."""
    # R(a4,q4) R(a5,q5) a6 = t6 (subproblem 2): z = R(a5,q5) a6 = R(a4,-q4) t6 has z.a5 = a6.a5
    # and z.a4 = t6.a4, and unit length.
    cross = np.cross(a4, a5)
    c45 = a4 @ a5
    alpha, beta = np.linalg.solve(np.array([[1.0, c45], [c45, 1.0]]),
                                  np.stack([a4 @ t6, np.full(t6.shape[1], a6 @ a5)]))
    base = a4[:, None] * alpha + a5[:, None] * beta
    gamma = np.sqrt(np.clip(1.0 - np.sum(base**2, axis=0), 0.0, None)) / np.linalg.norm(cross)
    out = []
    for sign in (1.0, -1.0):
        z = base + cross[:, None] * (sign * gamma)
        q5, (cos5, sin5) = _turn_between(a5, np.broadcast_to(a6[:, None], z.shape), z)
        q4, (cos4, sin4) = _turn_between(a4, z, t6)
        # q6: what is left about a6, read on x.
        left = _Turn(a5, cos_sin=(cos5, -sin5))(_Turn(a4, cos_sin=(cos4, -sin4))(tx))
        q6, _ = _turn_between(a6, np.broadcast_to(x[:, None], left.shape), left)
        out.append((q4, q5, q6))
    return out


def _wrap(q: Array) -> Array:
    out: Array = np.mod(q + np.pi, 2 * np.pi) - np.pi
    return out
