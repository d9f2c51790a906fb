"""The calibration parameterisation and its analytic Jacobian.

Predicted marker pose in the instrument ("measurement") frame::

    T = B0 exp6(d_base) * prod_j [ M_j exp6(d_j) Motion_j(q_j + q0_j) ] * tip * marker

- ``base.*``      6-dof error of the instrument->robot-base transform around its start B0;
- ``joint<j>.*``  6-dof placement error of each joint, ``M_j exp6(d_j)`` (FIGAROH / pinocchio's
  ``jointPlacements[j] * exp6(delta)``), whose component along the joint's own motion is written
  as the joint-zero offset ``q0`` (a rotation about a revolute axis is the same thing as an offset
  of the joint reading, so it is counted once);
- ``marker.<m>.*`` each marker's offset in the tip frame: x, y, z (and rx, ry, rz for full poses).

Every parameter is continuous at zero for any geometry (parallel axes included): there are no
DH singularities. Redundant parameters are removed by :mod:`calsvc.core.identifiability`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from calsvc.core import se3
from calsvc.core.chain import Joint, SerialChain
from calsvc.core.observations import Observations
from calsvc.core.se3 import Array

_AXES = "xyz"


def _perpendicular_basis(axis: Array) -> tuple[Array, Array, list[str]]:
    """Two unit vectors perpendicular to ``axis`` and their names (x/y/z when axis-aligned)."""
    k = int(np.argmax(np.abs(axis)))
    if abs(abs(axis[k]) - 1.0) < 1e-9:
        others = [i for i in range(3) if i != k]
        e = np.eye(3)
        return e[others[0]], e[others[1]], [_AXES[others[0]], _AXES[others[1]]]
    u = np.cross(axis, np.eye(3)[int(np.argmin(np.abs(axis)))])
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u), ["1", "2"]


@dataclass(frozen=True)
class JointBlock:
    """Maps a joint's 6 parameters to a 6-vector twist (v, w) and an offset."""

    names: list[str]
    basis: Array  # (6 twist components, 5 placement params)
    offset_twist: Array  # twist of a unit joint offset, (6,)


def _joint_block(chain: SerialChain, j: int) -> JointBlock:
    joint = chain.joints[j]
    u, w, labels = _perpendicular_basis(joint.axis)
    basis = np.zeros((6, 5))
    names: list[str] = []
    offset = np.zeros(6)
    if joint.kind == "revolute":
        basis[:3, :3] = np.eye(3)
        basis[3:, 3] = u
        basis[3:, 4] = w
        names = ["tx", "ty", "tz", f"r{labels[0]}", f"r{labels[1]}"]
        offset[3:] = joint.axis
    else:
        basis[:3, 0] = u
        basis[:3, 1] = w
        basis[3:, 2:] = np.eye(3)
        names = [f"t{labels[0]}", f"t{labels[1]}", "rx", "ry", "rz"]
        offset[:3] = joint.axis
    return JointBlock([f"{joint.name}.{n}" for n in names] + [f"{joint.name}.q0"], basis, offset)


@dataclass
class ErrorModel:
    """Parameter vector <-> predicted measurements for one chain, a set of markers and a base start."""

    UNITS: ClassVar[dict[str, str]] = {"length": "m", "angle": "rad"}
    """Unit of each parameter kind (:meth:`kinds`)."""

    chain: SerialChain
    markers: Sequence[str]
    base0: Array = field(default_factory=lambda: np.eye(4))
    marker0: Mapping[str, Array] = field(default_factory=dict)
    full_pose: bool = False

    def __post_init__(self) -> None:
        self.blocks = [_joint_block(self.chain, j) for j in range(self.chain.dof)]
        names = [f"base.{c}" for c in ("tx", "ty", "tz", "rx", "ry", "rz")]
        for b in self.blocks:
            names += b.names
        self.marker_slices: dict[str, slice] = {}
        per_marker = ("x", "y", "z", "rx", "ry", "rz") if self.full_pose else ("x", "y", "z")
        for m in self.markers:
            start = len(names)
            names += [f"marker.{m}.{c}" for c in per_marker]
            self.marker_slices[m] = slice(start, len(names))
        self.names = names
        self._selection_cache: dict[int, tuple[tuple[str, ...], dict[str, np.ndarray]]] = {}
        self.marker_start: dict[str, Array] = {}
        for m in self.markers:
            start_value = np.asarray(self.marker0.get(m, np.zeros(3)), dtype=float)
            if start_value.shape == (3,):
                start_value = se3.transform(translation=start_value)
            self.marker_start[m] = start_value

    @property
    def size(self) -> int:
        return len(self.names)

    def kinds(self) -> list[str]:
        """'length' or 'angle' per parameter (for units in reports)."""
        out = []
        for n in self.names:
            leaf = n.rsplit(".", 1)[1]
            is_len = leaf.startswith("t") or leaf in ("x", "y", "z")
            if leaf == "q0":
                is_len = any(n.startswith(f"{j.name}.") and j.kind == "prismatic" for j in self.chain.joints)
            out.append("length" if is_len else "angle")
        return out

    def prior_groups(self) -> list[str]:
        """The prior group of each parameter (:mod:`calsvc.core.priors`)."""
        kinds = self.kinds()
        prismatic = {j.name for j in self.chain.joints if j.kind == "prismatic"}
        out = []
        for n, kind in zip(self.names, kinds, strict=True):
            head, leaf = n.rsplit(".", 1)
            if n.startswith("base."):
                out.append("base-lengths" if kind == "length" else "base-angles")
            elif n.startswith("marker."):
                out.append("marker-lengths" if kind == "length" else "marker-angles")
            elif leaf == "q0":
                out.append("prismatic-offsets" if head in prismatic else "joint-offsets")
            elif kind in ("length", "angle"):
                out.append("lengths" if kind == "length" else "angles")
            else:
                out.append(kind)
        return out

    def terms_key(self, q: Array) -> bytes:
        """Bytes that identify the model's joint-output terms at joint values q (P, N): none for the
        geometric model; a compliant one's gravity torques (:mod:`calsvc.core.compliance`). Part of
        the cache key of :func:`calsvc.core.identify.structural_rank`."""
        return b""

    # --- unpacking ----------------------------------------------------------------------------
    def joint_twist(self, x: Array, j: int) -> tuple[Array, float]:
        start = 6 + 6 * j
        block = self.blocks[j]
        twist: Array = block.basis @ x[start : start + 5]
        return twist, float(x[start + 5])

    def base(self, x: Array) -> Array:
        result: Array = self.base0 @ se3.exp6(x[:6])
        return result

    def marker_pose(self, x: Array, m: str) -> Array:
        s = self.marker_slices[m]
        d = x[s]
        if self.full_pose:
            out: Array = self.marker_start[m] @ se3.exp6(d)
            return out
        t = self.marker_start[m].copy()
        t[:3, 3] = t[:3, 3] + d
        return t

    def calibrated_chain(self, x: Array) -> SerialChain:
        """The chain with identified placements; joint offsets folded into the placements."""
        placements = []
        for j, joint in enumerate(self.chain.joints):
            twist, q0 = self.joint_twist(x, j)
            placements.append(joint.placement @ se3.exp6(twist) @ joint.motion(np.array([q0]))[0])
        return self.chain.with_placements(np.array(placements))

    def joint_corrections(self, x: Array) -> dict[str, Array]:
        """Per joint name, the transform that right-multiplies its nominal placement."""
        out = {}
        for j, joint in enumerate(self.chain.joints):
            twist, q0 = self.joint_twist(x, j)
            out[joint.name] = se3.exp6(twist) @ joint.motion(np.array([q0]))[0]
        return out

    # --- prediction and Jacobian -------------------------------------------------------------
    def predict(self, x: Array, obs: Observations) -> Array:
        """Predicted marker poses (R, 4, 4) in the measurement frame."""
        poses, _ = self._evaluate(x, obs, jacobian=False)
        return poses

    def residuals(self, x: Array, obs: Observations, angular_weight: float = 0.0) -> Array:
        poses, _ = self._evaluate(x, obs, jacobian=False)
        return self._residual(poses, obs, angular_weight)

    def _residual(self, poses: Array, obs: Observations, angular_weight: float) -> Array:
        r = poses[:, :3, 3] - obs.position
        if obs.quaternion is None or angular_weight == 0.0:
            result: Array = r.reshape(-1)
            return result
        rm = se3.quat_to_matrix(obs.quaternion)
        er = se3.log3(np.swapaxes(rm, -1, -2) @ poses[:, :3, :3])
        stacked: Array = np.concatenate([r, angular_weight * er], axis=1).reshape(-1)
        return stacked

    def residuals_and_jacobian(
        self, x: Array, obs: Observations, angular_weight: float = 0.0, joints: bool = True
    ) -> tuple[Array, Array]:
        """Residuals and Jacobian; ``joints=False`` leaves the joint columns zero (base/marker fits)."""
        poses, jac = self._evaluate(x, obs, jacobian=True, joints=joints)
        return self._residual(poses, obs, angular_weight), self._stack_jacobian(poses, jac, obs, angular_weight)

    def _stack_jacobian(self, poses: Array, jac: Array, obs: Observations, angular_weight: float) -> Array:
        # jac: (R, 6, n) with rows (dp, dw_world) per observation ((R, 3, n) for position-only models).
        if obs.quaternion is None or angular_weight == 0.0:
            flat: Array = (jac if jac.shape[1] == 3 else jac[:, :3, :]).reshape(-1, self.size)
            return flat
        rm = se3.quat_to_matrix(obs.quaternion)
        er = se3.log3(np.swapaxes(rm, -1, -2) @ poses[:, :3, :3])
        # d log(Rm^T R) = Jr^-1(e) R^T dw_world
        left = se3.right_jacobian_inv_so3(er) @ np.swapaxes(poses[:, :3, :3], -1, -2)
        rot = angular_weight * (left @ jac[:, 3:, :])
        stacked: Array = np.concatenate([jac[:, :3, :], rot], axis=1).reshape(-1, self.size)
        return stacked

    def _selections(self, obs: Observations) -> dict[str, np.ndarray]:
        """Rows of each marker (cached per observation set: the evaluations repeat it many times)."""
        key = id(obs.marker)
        cached = self._selection_cache.get(key)
        if cached is not None and cached[0] is obs.marker:
            return cached[1]
        names = np.array(obs.marker, dtype=object)
        unknown = sorted(set(obs.marker) - set(self.markers))
        if unknown:
            raise ValueError(f"observations name markers the model lacks: {unknown}")
        selections = {m: np.flatnonzero(names == m) for m in self.markers if m in set(obs.marker)}
        if len(self._selection_cache) > 8:
            self._selection_cache.clear()
        self._selection_cache[key] = (obs.marker, selections)
        return selections

    def _evaluate(self, x: Array, obs: Observations, jacobian: bool, joints: bool = True) -> tuple[Array, Array]:
        """Marker poses (R, 4, 4) and the Jacobian (R, 3 or 6, n) of positions (and world rotations).

        Stacked transforms are kept as (3, 4, R) arrays -- the top three rows of each 4 x 4, the
        row index last -- so that every elementwise step runs over R contiguous values instead of
        numpy's slow inner loops of length 3 or 4 over (R, 4, 4) arrays.
        """
        x = np.asarray(x, dtype=float)
        rows = obs.rows
        q = obs.q
        chain = self.chain
        base = self.base(x)
        # Frames at which each parameter block's local twist acts: (3, 4) while still constant, then (3, 4, R).
        t: Array = base[:3]
        joint_frames: list[Array] = []
        joint_jr: list[Array] = []
        for j, joint in enumerate(chain.joints):
            twist, q0 = self.joint_twist(x, j)
            step = joint.placement @ se3.exp6(twist)
            t = (np.vstack([t, _BOTTOM]) @ step)[:3] if t.ndim == 2 else _times(t, step)
            joint_frames.append(t)
            if jacobian:
                joint_jr.append(se3.right_jacobian_se3(twist))
            if t.ndim == 2:
                t = _times_motion(np.broadcast_to(t[:, :, None], (3, 4, rows)), joint, q[:, j] + q0)
            else:  # in place unless the Jacobian needs the frame kept
                t = _times_motion(t, joint, q[:, j] + q0, copy=jacobian)
        tip = _times(t, chain.tip)
        selections = self._selections(obs)
        if len(selections) == 1:
            ((m, sel),) = selections.items()
            marker = _times(tip, self.marker_pose(x, m))
        else:
            marker = np.empty((3, 4, rows))
            for m, sel in selections.items():
                marker[:, :, sel] = _times(tip[:, :, sel], self.marker_pose(x, m))
        poses = np.empty((rows, 4, 4))
        poses[:, :3, :] = marker.transpose(2, 0, 1)
        poses[:, 3, :] = _BOTTOM
        if not jacobian:
            return poses, np.empty(0)
        full = self.full_pose
        # Position-only models need only the 3 position rows: half the memory of (R, 6, n).
        jac = np.zeros((rows, 6 if full else 3, self.size))
        p = marker[:, 3]  # (3, R)
        _put(jac, slice(0, 6), _twist_effect(base[:3, :3], base[:3, 3], p, se3.right_jacobian_se3(x[:6]), full))
        for j in range(chain.dof if joints else 0):
            block = self.blocks[j]
            start = 6 + 6 * j
            # The offset acts about/along the axis right after exp6(twist): the same frame, since a
            # joint's motion leaves its own axis where it is.
            effect = np.column_stack([joint_jr[j] @ block.basis, block.offset_twist])
            frame = joint_frames[j]
            _put(jac, slice(start, start + 6), _twist_effect(frame[:, :3], frame[:, 3], p, effect, full))
        for m, sel in selections.items():
            s = self.marker_slices[m]
            tip_m = tip if len(selections) == 1 else tip[:, :, sel]
            if full:
                frame = _times(tip_m, self.marker_pose(x, m))
                block6 = _twist_effect(frame[:, :3], frame[:, 3], p[:, sel], se3.right_jacobian_se3(x[s]), True)
                jac[sel, :, s] = block6.transpose(2, 0, 1)
            else:
                # d position / d offset = the tip rotation times the marker's start rotation.
                rot = np.matmul(self.marker_start[m][:3, :3].T, tip_m[:, :3])  # (3, 3, |sel|)
                jac[sel, :3, s] = rot.transpose(2, 0, 1)
        return poses, jac


_BOTTOM = np.array([0.0, 0.0, 0.0, 1.0])


def _put(jac: Array, cols: slice, block: Array) -> None:
    """Write a (rows, k, R) block into the (R, rows, n) Jacobian's columns."""
    jac[:, :, cols] = block.transpose(2, 0, 1)


def _times(t: Array, m: Array) -> Array:
    """Stacked transforms (3, 4, R) times one (4, 4): three (4, 4) x (4, R) products."""
    out: Array = np.matmul(m.T, t)
    return out


def _times_motion(t: Array, joint: Joint, angle: Array, copy: bool = True) -> Array:
    """``t @ joint.motion(angle)`` for stacked t (3, 4, R) (in place unless ``copy``).

    A revolute joint about +-x, +-y or +-z (nearly every URDF) only mixes two rotation columns;
    any other axis uses Rodrigues' formula as (3, 3) x (3, R) products.
    """
    out = np.array(t) if copy else t
    if joint.kind != "revolute":
        out[:, 3] += angle * np.tensordot(joint.axis, t[:, :3], axes=([0], [1]))
        return out
    aligned = _aligned_axis(joint.axis)
    if aligned is not None:
        # Rotation by sign * angle about e_k moves e_i to c e_i + s e_j, e_j to c e_j - s e_i.
        i, j, sign = aligned
        s, c = sign * np.sin(angle), np.cos(angle)
        a, b = t[:, i], t[:, j]
        new_i, new_j = c * a + s * b, c * b - s * a
        out[:, i], out[:, j] = new_i, new_j
        return out
    k, kk = joint._skews
    s3, c3 = np.sin(angle), np.cos(angle)
    rot = t[:, :3]
    out[:, :3] = rot + s3 * np.matmul(k.T, rot) + (1.0 - c3) * np.matmul(kk.T, rot)
    return out


def _aligned_axis(axis: Array) -> tuple[int, int, float] | None:
    """(i, j, sign) when ``axis`` is sign * e_k with (i, j, k) cyclic, else None."""
    k = int(np.argmax(np.abs(axis)))
    if abs(abs(axis[k]) - 1.0) > 1e-15 or np.count_nonzero(axis) != 1:
        return None
    return (k + 1) % 3, (k + 2) % 3, float(np.sign(axis[k]))


def _twist_effect(rot: Array, origin: Array, points: Array, effect: Array, full: bool) -> Array:
    """d(point, world rotation)/d(params) for local twists ``effect @ params`` at frames (``rot``
    (3, 3) or (3, 3, R), ``origin`` (3,) or (3, R)) moving ``points`` (3, R): (6, k, R) (the point
    rows only, (3, k, R), unless ``full``).

    A local twist (v, w) at a frame (R, t) moves a point p by R v + (R w) x (p - t) and turns the
    world frame by R w.
    """
    k = effect.shape[1]
    both_effect = np.concatenate([effect[:3], effect[3:]], axis=1)  # (3, 2k)
    if rot.ndim == 2:  # one frame for every row
        both = (rot @ both_effect)[:, :, None]
        lever = points - origin[:, None]
    else:
        # One product for both halves: columns [0, k) move the point, [k, 2k) turn the frame.
        both = np.matmul(both_effect.T, rot)  # (3, 2k, R)
        lever = points - origin
    move, turn = both[:, :k], both[:, k:]
    lx, ly, lz = lever
    tx, ty, tz = turn
    out = np.empty((6 if full else 3, k, points.shape[1]))
    # move + turn x lever, written out: np.cross on these small stacked arrays costs more than the rest.
    out[0] = move[0] + ty * lz - tz * ly
    out[1] = move[1] + tz * lx - tx * lz
    out[2] = move[2] + tx * ly - ty * lx
    if full:
        out[3:] = turn
    return out
