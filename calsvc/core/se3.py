"""Batched rigid-body helpers on 4x4 homogeneous matrices.

Twists are ordered (v, w): three translations then three rotations, as in pinocchio's Motion.
All functions accept stacks (..., 4, 4) / (..., 6) where it makes sense.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def skew(w: Array) -> Array:
    """[w]x for w of shape (..., 3)."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def transform(rotation: Array | None = None, translation: Array | None = None) -> Array:
    out = np.eye(4)
    if rotation is not None:
        out[:3, :3] = rotation
    if translation is not None:
        out[:3, 3] = translation
    return out


def inverse(t: Array) -> Array:
    r = t[..., :3, :3]
    p = t[..., :3, 3]
    out = np.zeros(t.shape)
    rt = np.swapaxes(r, -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, p)
    out[..., 3, 3] = 1.0
    return out


def exp3(w: Array) -> Array:
    """Rotation matrices from rotation vectors (..., 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), k.shape)
    result: Array = eye + a * k + b * (k @ k)
    return result


def log3(r: Array) -> Array:
    """Rotation vectors of rotation matrices (..., 3, 3); accurate near identity and near pi."""
    r = np.asarray(r, dtype=float)
    tr = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(tr)
    vee = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = np.sin(theta)
    small = theta < 1e-6
    factor = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    out = factor[..., None] * vee
    near_pi = theta > np.pi - 1e-4
    if np.any(near_pi):
        rp = r[near_pi]
        axes = []
        for m in rp:
            b = (m + np.eye(3)) / 2.0
            i = int(np.argmax(np.diag(b)))
            axis = b[:, i] / np.sqrt(max(b[i, i], 1e-300))
            if np.dot(np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]), axis) < 0:
                axis = -axis
            axes.append(axis)
        out[near_pi] = np.asarray(axes) * theta[near_pi][:, None]
    result: Array = out
    return result


def exp6(xi: Array) -> Array:
    """Homogeneous transforms from twists (..., 6) ordered (v, w)."""
    xi = np.asarray(xi, dtype=float)
    if xi.shape == (6,):  # the common single-twist case: scalar arithmetic, no stacked products
        return _exp6_single(xi)
    v = xi[..., :3]
    w = xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    eye = np.broadcast_to(np.eye(3), k.shape)
    kk = k @ k
    v_mat = eye + b * k + c * kk
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = exp3(w)
    out[..., :3, 3] = np.einsum("...ij,...j->...i", v_mat, v)
    out[..., 3, 3] = 1.0
    return out


def log6(t: Array) -> Array:
    """Twists (v, w) of transforms (..., 4, 4)."""
    t = np.asarray(t, dtype=float)
    w = log3(t[..., :3, :3])
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = skew(w)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    half = safe / 2.0
    coef = np.where(small, 1.0 / 12.0, (1.0 - half * np.cos(half) / np.sin(half)) / safe**2)
    eye = np.broadcast_to(np.eye(3), k.shape)
    v_inv = eye - 0.5 * k + coef * (k @ k)
    v = np.einsum("...ij,...j->...i", v_inv, t[..., :3, 3])
    result: Array = np.concatenate([v, w], axis=-1)
    return result


def _coefficients(t2: float) -> tuple[float, float, float, float, float]:
    """sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3, (t^2/2 + cos t - 1)/t^4, (t - sin t - t^3/6)/t^5 of
    t = sqrt(t2): Taylor series below t = 0.1 (where the closed forms cancel), else closed forms."""
    if t2 < 1e-2:
        return (1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0)),
                0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0)),
                1.0 / 6.0 - t2 / 120.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0)),
                1.0 / 24.0 - t2 / 720.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0)),
                -1.0 / 120.0 + t2 / 5040.0 * (1.0 - t2 / 72.0 * (1.0 - t2 / 110.0)))
    t = math.sqrt(t2)
    s, c = math.sin(t), math.cos(t)
    t4 = t2 * t2
    return s / t, (1.0 - c) / t2, (t - s) / (t2 * t), (t2 / 2.0 + c - 1.0) / t4, (t - s - t2 * t / 6.0) / (t4 * t)


def _exp6_single(xi: Array) -> Array:
    """exp6 of one twist (v, w): R = I + a K + b K^2, translation (I + b K + c K^2) v."""
    vx, vy, vz, wx, wy, wz = xi.tolist()
    t2 = wx * wx + wy * wy + wz * wz
    a, b, c, _, _ = _coefficients(t2)
    # K^2 = w w^T - t2 I
    xx, yy, zz, xy, xz, yz = wx * wx - t2, wy * wy - t2, wz * wz - t2, wx * wy, wx * wz, wy * wz
    kv = (wy * vz - wz * vy, wz * vx - wx * vz, wx * vy - wy * vx)
    wv = wx * vx + wy * vy + wz * vz
    kkv = (wx * wv - t2 * vx, wy * wv - t2 * vy, wz * wv - t2 * vz)
    out: Array = np.array([
        [1.0 + b * xx, b * xy - a * wz, b * xz + a * wy, vx + b * kv[0] + c * kkv[0]],
        [b * xy + a * wz, 1.0 + b * yy, b * yz - a * wx, vy + b * kv[1] + c * kkv[1]],
        [b * xz - a * wy, b * yz + a * wx, 1.0 + b * zz, vz + b * kv[2] + c * kkv[2]],
        [0.0, 0.0, 0.0, 1.0],
    ])
    return out


def right_jacobian_se3(xi: Array) -> Array:
    """Jr(xi) with exp(xi + d) ~= exp(xi) exp(Jr(xi) d), for a single twist (6,) ordered (v, w).

    Jr(xi) = Jl(-xi) = [[Jl3(w'), Q(v', w')], [0, Jl3(w')]] at (v', w') = -xi, with
    Jl3 = I + b K + c K^2 and Q Barfoot's (State Estimation for Robotics, eq. 7.86), its products
    of skew matrices reduced by [a]x[b]x = b a^T - (a.b) I to
    Q = [v/2 + d2 (2 (w.v) w - |w|^2 v) - c (w.v) w]x + c (v w^T + w v^T) - e (w.v) w w^T
        + (w.v) (e |w|^2 - 2 c) I,   e = d2 + 3 d3
    (scalar arithmetic: a few microseconds). Checked against the series sum_k (-ad xi)^k / (k+1)!
    and pinocchio's ``Jexp6`` in the tests.
    """
    vx, vy, vz, wx, wy, wz = (-np.asarray(xi, dtype=float)).tolist()
    t2 = wx * wx + wy * wy + wz * wz
    _, b, c, d2, d3 = _coefficients(t2)
    wv = wx * vx + wy * vy + wz * vz
    e = d2 + 3.0 * d3
    f = 2.0 * d2 * wv - c * wv
    sx, sy, sz = 0.5 * vx + f * wx - d2 * t2 * vx, 0.5 * vy + f * wy - d2 * t2 * vy, 0.5 * vz + f * wz - d2 * t2 * vz
    g, h = e * wv, wv * (e * t2 - 2.0 * c)
    qxx, qyy, qzz = (2.0 * c * vx * wx - g * wx * wx + h, 2.0 * c * vy * wy - g * wy * wy + h,
                     2.0 * c * vz * wz - g * wz * wz + h)
    sxy, sxz, syz = (c * (vx * wy + wx * vy) - g * wx * wy, c * (vx * wz + wx * vz) - g * wx * wz,
                     c * (vy * wz + wy * vz) - g * wy * wz)
    xx, yy, zz, xy, xz, yz = wx * wx - t2, wy * wy - t2, wz * wz - t2, wx * wy, wx * wz, wy * wz
    j00, j01, j02 = 1.0 + c * xx, c * xy - b * wz, c * xz + b * wy
    j10, j11, j12 = c * xy + b * wz, 1.0 + c * yy, c * yz - b * wx
    j20, j21, j22 = c * xz - b * wy, c * yz + b * wx, 1.0 + c * zz
    out: Array = np.array([
        [j00, j01, j02, qxx, sxy - sz, sxz + sy],
        [j10, j11, j12, sxy + sz, qyy, syz - sx],
        [j20, j21, j22, sxz - sy, syz + sx, qzz],
        [0.0, 0.0, 0.0, j00, j01, j02],
        [0.0, 0.0, 0.0, j10, j11, j12],
        [0.0, 0.0, 0.0, j20, j21, j22],
    ])
    return out


def right_jacobian_inv_so3(w: Array) -> Array:
    """Jr^-1 of SO(3) for rotation vectors (..., 3): d log(R exp(e)) = Jr^-1(log R) e."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = skew(w)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    coef = np.where(
        small, 1.0 / 12.0, 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe))
    )
    eye = np.broadcast_to(np.eye(3), k.shape)
    result: Array = eye + 0.5 * k + coef * (k @ k)
    return result


def axis_rotation(axis: Array, angles: Array) -> Array:
    """Rotation matrices (P, 3, 3) about a fixed unit axis for angles (P,)."""
    return exp3(np.asarray(angles, dtype=float)[:, None] * np.asarray(axis, dtype=float)[None, :])


def rpy_matrix(roll: float, pitch: float, yaw: float) -> Array:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_rpy(r: Array) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_matrix` (URDF roll, pitch, yaw)."""
    pitch = float(np.arctan2(-r[2, 0], np.hypot(r[0, 0], r[1, 0])))
    if abs(np.cos(pitch)) < 1e-9:
        roll = float(np.arctan2(-r[1, 2], r[1, 1]))
        yaw = 0.0
    else:
        roll = float(np.arctan2(r[2, 1], r[2, 2]))
        yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrices from quaternions (..., 4) ordered (x, y, z, w)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(r: Array) -> Array:
    """Quaternions (x, y, z, w), w >= 0, from rotation matrices (..., 3, 3)."""
    r = np.asarray(r, dtype=float)
    m = r.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    # Shepperd's method: divide by the largest of 4w^2, 4x^2, 4y^2, 4z^2 (every branch at once).
    case = np.where(tr > 0, 0, np.where((m00 > m11) & (m00 > m22), 1, np.where(m11 > m22, 2, 3)))
    big = np.stack([tr, m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11])
    s = np.sqrt(np.maximum(big[case, np.arange(len(m))] + 1.0, 1e-300)) * 2
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    q = np.choose(case[None, :], [
        np.stack([d21 / s, d02 / s, d10 / s, 0.25 * s]),
        np.stack([0.25 * s, s01 / s, s02 / s, d21 / s]),
        np.stack([s01 / s, 0.25 * s, s12 / s, d02 / s]),
        np.stack([s02 / s, s12 / s, 0.25 * s, d10 / s]),
    ])
    out = np.where(q[3] < 0, -q, q).T
    result: Array = out.reshape(r.shape[:-2] + (4,))
    return result
