"""URDF in and out, on XML strings (no file I/O here).

Reading goes through pinocchio, so a chain is exactly what pinocchio computes for the URDF.
Writing either edits a source URDF in place (keeping meshes and inertias: a calibrated joint
origin is the old origin times its identified error) or generates a plain URDF for a chain that
came from a DH table.
"""

from __future__ import annotations

import io
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping

import numpy as np

from calsvc.core import se3
from calsvc.core.chain import Joint, SerialChain
from calsvc.core.se3 import Array


class UrdfError(ValueError):
    """The URDF cannot be read as a serial chain to the requested tip."""


def chain_from_urdf(xml: str, tip: str, name: str | None = None) -> SerialChain:
    import pinocchio as pin  # slow to import: only for reading a URDF

    try:
        model = pin.buildModelFromXML(xml)
    except Exception as exc:  # pinocchio raises plain RuntimeError/ValueError
        raise UrdfError(f"pinocchio cannot parse the URDF: {exc}") from exc
    if not model.existFrame(tip):
        frames = sorted({f.name for f in model.frames if f.name != "universe"})
        raise UrdfError(f"no frame {tip!r} in the URDF; frames are: {', '.join(frames)}")
    frame = model.frames[model.getFrameId(tip)]
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    path: list[int] = []
    j = int(frame.parentJoint)
    while j > 0:
        path.append(j)
        j = int(model.parents[j])
    path.reverse()
    if not path:
        raise UrdfError(f"frame {tip!r} is not below any moving joint")
    joints: list[Joint] = []
    parent_of_link = _parent_links(xml)
    for j in path:
        jm = model.joints[j]
        short = jm.shortname()
        subspace = np.asarray(data.joints[j].S).reshape(6, -1)
        if subspace.shape[1] != 1:
            raise UrdfError(f"joint {model.names[j]!r} ({short}) has more than one degree of freedom")
        prismatic = "JointModelP" in short
        axis = subspace[:3, 0] if prismatic else subspace[3:, 0]
        continuous = "RUB" in short
        iq, iv = jm.idx_q, jm.idx_v
        lower = -np.pi * 2 if continuous else float(model.lowerPositionLimit[iq])
        upper = np.pi * 2 if continuous else float(model.upperPositionLimit[iq])
        child = _child_link_of_joint(xml, model.names[j])
        joints.append(
            Joint(
                name=str(model.names[j]),
                placement=np.asarray(model.jointPlacements[j].homogeneous, dtype=float),
                axis=np.asarray(axis, dtype=float) / np.linalg.norm(axis),
                kind="prismatic" if prismatic else "revolute",
                lower=lower,
                upper=upper,
                velocity=float(model.velocityLimit[iv]) or 1.0,
                effort=float(model.effortLimit[iv]) or 100.0,
                parent_link=parent_of_link.get(child, ""),
                child_link=child,
            )
        )
    root = _root_link(xml)
    return SerialChain(
        name=name or model.name,
        joints=tuple(joints),
        tip=np.asarray(frame.placement.homogeneous, dtype=float),
        base_link=root,
        tip_frame=tip,
        tip_parent_link=tip if _has_link(xml, tip) else joints[-1].child_link,
    )


def _tree(xml: str) -> ET.Element:
    """The parsed document, comments kept; its namespace prefixes (e.g. ``xacro``) are registered so
    that writing it back keeps them instead of inventing ``ns0``."""
    try:
        for _, (prefix, uri) in ET.iterparse(io.StringIO(xml), events=("start-ns",)):
            if prefix and not re.match(r"ns\d+$", prefix):
                ET.register_namespace(prefix, uri)
        return ET.fromstring(xml, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
    except ET.ParseError as exc:
        raise UrdfError(f"the URDF is not well-formed XML: {exc}") from exc


def kinematic_joints(tree: ET.Element) -> list[ET.Element]:
    """The robot's ``<joint>`` elements: children of ``<robot>`` (not a ``<transmission>``'s joint)."""
    return [el for el in tree if el.tag == "joint"]


def _has_link(xml: str, name: str) -> bool:
    return any(link.tag == "link" and link.get("name") == name for link in _tree(xml))


def _child_link_of_joint(xml: str, joint: str) -> str:
    for el in kinematic_joints(_tree(xml)):
        if el.get("name") == joint:
            child = el.find("child")
            return "" if child is None else str(child.get("link", ""))
    return ""


def _parent_links(xml: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for el in kinematic_joints(_tree(xml)):
        parent, child = el.find("parent"), el.find("child")
        if parent is not None and child is not None:
            out[str(child.get("link"))] = str(parent.get("link"))
    return out


def _root_link(xml: str) -> str:
    tree = _tree(xml)
    children = {c.get("link") for j in kinematic_joints(tree) for c in j.iter("child")}
    roots = [str(link.get("name")) for link in tree if link.tag == "link" and link.get("name") not in children]
    return roots[0] if roots else ""


def _origin(t: Array) -> ET.Element:
    roll, pitch, yaw = se3.matrix_rpy(t[:3, :3])
    el = ET.Element("origin")
    el.set("xyz", " ".join(f"{v:.12g}" for v in t[:3, 3]))
    el.set("rpy", " ".join(f"{v:.12g}" for v in (roll, pitch, yaw)))
    return el


def origin_matrix(el: ET.Element | None) -> Array:
    if el is None:
        return np.eye(4)
    xyz = [float(v) for v in el.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in el.get("rpy", "0 0 0").split()]
    return se3.transform(se3.rpy_matrix(*rpy), np.array(xyz))


def chain_to_urdf(chain: SerialChain, robot_name: str | None = None) -> str:
    """A plain URDF (no geometry) of a chain: base link, one link per joint, a fixed tip link."""
    robot = ET.Element("robot", name=robot_name or chain.name)
    ET.SubElement(robot, "link", name=chain.base_link)
    parent = chain.base_link
    for joint in chain.joints:
        child = joint.child_link or f"{joint.name}_link"
        link = ET.SubElement(robot, "link", name=child)
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "mass", value="1.0")
        ET.SubElement(inertial, "inertia", ixx="0.01", iyy="0.01", izz="0.01", ixy="0", ixz="0", iyz="0")
        el = ET.SubElement(robot, "joint", name=joint.name, type=joint.kind)
        el.append(_origin(joint.placement))
        ET.SubElement(el, "parent", link=parent)
        ET.SubElement(el, "child", link=child)
        ET.SubElement(el, "axis", xyz=" ".join(f"{v:.12g}" for v in joint.axis))
        ET.SubElement(
            el, "limit", lower=f"{joint.lower:.12g}", upper=f"{joint.upper:.12g}",
            velocity=f"{joint.velocity:.12g}", effort=f"{joint.effort:.12g}",
        )
        parent = child
    if chain.tip_frame != parent:
        ET.SubElement(robot, "link", name=chain.tip_frame)
        el = ET.SubElement(robot, "joint", name=f"{parent}-{chain.tip_frame}", type="fixed")
        el.append(_origin(chain.tip))
        ET.SubElement(el, "parent", link=parent)
        ET.SubElement(el, "child", link=chain.tip_frame)
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def rewrite_joint_origins(xml: str, corrections: Mapping[str, Array]) -> ET.Element:
    """Parse ``xml`` and right-multiply each named joint's origin by its correction transform.

    Only kinematic joints (children of ``<robot>``) are edited; a ``<transmission>``'s ``<joint>``
    of the same name, comments' neighbours and other namespaces' elements are left as they are.
    """
    tree = _tree(xml)
    found = set()
    for el in kinematic_joints(tree):
        name = el.get("name")
        if name is not None and name in corrections:
            old = el.find("origin")
            new = origin_matrix(old) @ np.asarray(corrections[name])
            if old is not None:
                el.remove(old)
            el.insert(0, _origin(new))
            found.add(name)
    missing = set(corrections) - found
    if missing:
        raise UrdfError(f"joints not in the URDF: {', '.join(sorted(missing))}")
    return tree


def cell_urdf(
    robot: ET.Element, base_in_measurement: Array, base_link: str, tip_link: str, markers: Mapping[str, Array]
) -> str:
    """Wrap a robot URDF tree: root link ``measurement``, fixed joint to the base, marker links."""
    for el in list(robot):
        if el.tag in {"link", "joint"} and el.get("name") in {"measurement", "measurement_to_base"}:
            raise UrdfError("the robot URDF already has a 'measurement' link or joint")
    robot.insert(0, ET.Element("link", name="measurement"))
    joint = ET.Element("joint", name="measurement_to_base", type="fixed")
    joint.append(_origin(np.asarray(base_in_measurement)))
    ET.SubElement(joint, "parent", link="measurement")
    ET.SubElement(joint, "child", link=base_link)
    robot.insert(1, joint)
    for name, offset in markers.items():
        link = f"marker_{name}"
        robot.append(ET.Element("link", name=link))
        el = ET.Element("joint", name=f"{tip_link}-{link}", type="fixed")
        offset = np.asarray(offset, dtype=float)
        el.append(_origin(offset if offset.shape == (4, 4) else se3.transform(translation=offset)))
        ET.SubElement(el, "parent", link=tip_link)
        ET.SubElement(el, "child", link=link)
        robot.append(el)
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def to_string(tree: ET.Element) -> str:
    ET.indent(tree)
    return '<?xml version="1.0"?>\n' + ET.tostring(tree, encoding="unicode") + "\n"
