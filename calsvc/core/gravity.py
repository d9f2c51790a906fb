"""Static gravity torques of a chain's joints from a URDF's link inertials, batched over poses.

The torque that holds joint j against gravity at joint values q is

    revolute:   tau_j = -a_j . ((C_j - M_j o_j) x g)      (= sum over links of (a_j x (c - o_j)) . (-m g))
    prismatic:  tau_j = -M_j a_j . g

with ``a_j``, ``o_j`` the joint's axis and origin in the URDF's root frame, ``M_j`` the mass
and ``C_j`` the mass-weighted centre of mass of everything the joint carries (every link below it
in the URDF tree, and the payload), ``g`` the gravity vector in the root frame: the generalized
gravity ``dV/dq`` that pinocchio's ``computeGeneralizedGravity`` returns, without pinocchio
(``tests/test_gravity.py`` compares the two on every bundled robot). Only masses and centres of
mass matter for a static torque; inertia tensors do not.

Joints of the URDF that are not in the chain (a gripper's fingers, a branch) are held at zero, as
pinocchio's neutral configuration holds them. Pure numerics on an XML string: no file I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calsvc.core import se3
from calsvc.core.chain import SerialChain
from calsvc.core.se3 import Array
from calsvc.core.urdf import UrdfError, _tree, kinematic_joints, origin_matrix

MOVING = ("revolute", "continuous", "prismatic")
KNOWN = (*MOVING, "fixed", "floating", "planar")


@dataclass(frozen=True)
class _UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    origin: Array
    axis: Array


def _vector(text: str | None, default: Sequence[float], where: str) -> Array:
    try:
        values = [float(v) for v in (text.split() if text is not None else default)]
    except ValueError:
        values = []
    if len(values) != len(default) or not all(np.isfinite(values)):
        raise UrdfError(f"{where}: expected {len(default)} numbers, not {text!r}")
    return np.array(values)


def _read(xml: str) -> tuple[dict[str, tuple[float, Array]], list[_UrdfJoint]]:
    """Each link's (mass, centre of mass in its frame) and every kinematic joint."""
    tree = _tree(xml)
    links: dict[str, tuple[float, Array]] = {}
    for link in tree:
        if link.tag != "link":
            continue
        name = str(link.get("name", ""))
        inertial = link.find("inertial")
        mass, com = 0.0, np.zeros(3)
        if inertial is not None:
            m = inertial.find("mass")
            mass = float(_vector(m.get("value") if m is not None else None, (0.0,), f"link {name!r} mass")[0])
            origin = inertial.find("origin")
            if origin is not None:
                com = _vector(origin.get("xyz"), (0.0, 0.0, 0.0), f"link {name!r} inertial origin")
        links[name] = (mass, com)
    joints = []
    for el in kinematic_joints(tree):
        name = str(el.get("name", ""))
        kind = str(el.get("type", ""))
        if kind not in KNOWN:
            raise UrdfError(f"joint {name!r}: unknown type {kind!r}")
        parent, child = el.find("parent"), el.find("child")
        if parent is None or child is None:
            raise UrdfError(f"joint {name!r}: needs a parent and a child link")
        axis_el = el.find("axis")
        axis = _vector(axis_el.get("xyz") if axis_el is not None else None, (1.0, 0.0, 0.0), f"joint {name!r} axis")
        norm = float(np.linalg.norm(axis))
        if kind in MOVING and not norm > 0:
            raise UrdfError(f"joint {name!r}: zero axis")
        joints.append(_UrdfJoint(name, kind, str(parent.get("link", "")), str(child.get("link", "")),
                                 origin_matrix(el.find("origin")), axis / (norm if norm > 0 else 1.0)))
    return links, joints


class GravityTorques:
    """Gravity torques (N m) on a chain's joints from a URDF's link inertials, plus a payload.

    ``urdf`` gives the link masses and centres of mass (default: the chain's own plain URDF, 1 kg
    per link at its frame, as :func:`calsvc.core.urdf.chain_to_urdf` writes it); ``payload`` kg is
    added at ``payload_com`` in the tip frame (``payload_radius`` is kept for the record: a
    sphere's inertia does not change a static torque). ``gravity`` is in the robot base frame
    (the URDF's root link).
    """

    def __init__(
        self,
        chain: SerialChain,
        urdf: str | None = None,
        payload: float = 0.0,
        payload_com: Sequence[float] = (0.0, 0.0, 0.0),
        payload_radius: float = 0.05,
        gravity: Sequence[float] = (0.0, 0.0, -9.81),
    ) -> None:
        from calsvc.core.urdf import chain_to_urdf

        try:
            links, joints = _read(urdf if urdf is not None else chain_to_urdf(chain))
        except UrdfError as exc:
            raise ValueError(f"the gravity URDF: {exc}") from exc
        self.gravity = np.asarray(gravity, dtype=float)
        by_name = {j.name: j for j in joints}
        chain_index: dict[str, int] = {}
        for i, joint in enumerate(chain.joints):
            found = by_name.get(joint.name)
            if found is None:
                raise ValueError(f"the URDF has no joint {joint.name!r}")
            if found.kind not in MOVING:
                raise ValueError(f"joint {joint.name!r} is not a 1-dof joint in the URDF")
            chain_index[joint.name] = i
        children: dict[str, list[_UrdfJoint]] = {}
        for j in joints:
            children.setdefault(j.parent, []).append(j)
        child_links = {j.child for j in joints}
        roots = [n for n in links if n not in child_links] or [j.parent for j in joints if j.parent not in child_links]
        # Walk the tree from the root: every link's owner (the nearest chain joint above it, -1 for
        # the root body) and its pose in the owner's frame (non-chain joints at zero).
        owner_of: dict[str, tuple[int, Array]] = {}
        self.parent = np.full(chain.dof, -1)
        self.pre = np.tile(np.eye(4), (chain.dof, 1, 1))  # owner frame -> joint frame before its motion
        self.axis = np.zeros((chain.dof, 3))
        self.revolute = np.zeros(chain.dof, dtype=bool)
        seen_joint = np.zeros(chain.dof, dtype=bool)
        stack = [(roots[0], -1, np.eye(4))] if roots else []
        order: list[int] = []
        while stack:
            link, owner, pose = stack.pop()
            if link in owner_of:
                raise ValueError(f"the URDF's link {link!r} has more than one parent")
            owner_of[link] = (owner, pose)
            for j in children.get(link, []):
                at = pose @ j.origin
                k = chain_index.get(j.name)
                if k is None:
                    stack.append((j.child, owner, at))
                    continue
                self.parent[k], self.pre[k], self.axis[k] = owner, at, j.axis
                self.revolute[k] = j.kind != "prismatic"
                seen_joint[k] = True
                order.append(k)
                stack.append((j.child, k, np.eye(4)))
        if not seen_joint.all():
            missing = [chain.joints[i].name for i in np.flatnonzero(~seen_joint)]
            raise ValueError(f"joints {missing} are not below the URDF's root link {roots[0] if roots else ''!r}")
        self.order = order  # parents before children
        # Each owner's mass and first moment (sum m c) in its own frame.
        self.mass = np.zeros(chain.dof)
        self.moment = np.zeros((chain.dof, 3))
        for link, (owner, pose) in owner_of.items():
            mass, com = links.get(link, (0.0, np.zeros(3)))
            if owner >= 0 and mass != 0.0:
                self.mass[owner] += mass
                self.moment[owner] += mass * (pose[:3, :3] @ com + pose[:3, 3])
        if payload > 0:
            tip = chain.tip_frame
            hit = owner_of.get(tip)
            if hit is None and tip in by_name:  # a joint's frame: its child link's
                hit = owner_of.get(by_name[tip].child)
            if hit is None:
                raise ValueError(f"the URDF has no frame {tip!r} to hang the payload from")
            owner, pose = hit
            if owner < 0:
                raise ValueError(f"the payload frame {tip!r} is not below any chain joint")
            self.mass[owner] += payload
            self.moment[owner] += payload * (pose[:3, :3] @ np.asarray(payload_com, dtype=float) + pose[:3, 3])
        self.payload_radius = payload_radius

    def __call__(self, q: Array) -> Array:
        """Torques (P, N) for joint values (P, N) in chain order."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        n, dof = q.shape
        frames = np.empty((dof, n, 4, 4))
        origin = np.empty((dof, n, 3))
        axis = np.empty((dof, n, 3))
        for k in self.order:
            p = self.parent[k]
            t = np.broadcast_to(self.pre[k], (n, 4, 4)) if p < 0 else frames[p] @ self.pre[k]
            origin[k] = t[:, :3, 3]
            axis[k] = t[:, :3, :3] @ self.axis[k]
            frames[k] = t @ _motion(self.axis[k], self.revolute[k], q[:, k])
        # Mass and first moment carried by each joint: its own body plus its children's, in the root frame.
        mass = self.mass.copy()
        moment = np.einsum("kpij,kj->kpi", frames[:, :, :3, :3], self.moment) + mass[:, None, None] * frames[:, :, :3, 3]
        for k in reversed(self.order):
            p = self.parent[k]
            if p >= 0:
                mass[p] += mass[k]
                moment[p] += moment[k]
        g = self.gravity
        lever = moment - mass[:, None, None] * origin
        torque = np.where(self.revolute[:, None], -np.einsum("kpi,kpi->kp", axis, np.cross(lever, g)),
                          -mass[:, None] * (axis @ g))
        result: Array = torque.T.copy()
        return result


def _motion(axis: Array, revolute: bool, q: Array) -> Array:
    out = np.zeros((len(q), 4, 4))
    out[:, 3, 3] = 1.0
    if revolute:
        out[:, :3, :3] = se3.axis_rotation(axis, q)
    else:
        out[:, :3, :3] = np.eye(3)
        out[:, :3, 3] = q[:, None] * axis
    return out
