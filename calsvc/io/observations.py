"""The observation CSV contract: ``pose,q1,...,qN,marker,x,y,z[,qx,qy,qz,qw][,sigma]``.

Joints in radians (prismatic: metres) in chain order, or columns named by the robot's joint names
in any order; positions in metres in the instrument's frame, one row per marker per pose; other
units declared with :class:`calsvc.io.units.Units`.
Every problem is reported as ``InputError`` naming the file, the line and the fix.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calsvc.core.chain import SerialChain
from calsvc.core.observations import Observations
from calsvc.io.units import Units, joint_unit_problems, looks_like_mm, unit_message


class InputError(ValueError):
    """Bad user input; the message is one line naming the file, line and fix."""


def header(dof: int, full_pose: bool = False, sigma: bool = False, region: bool = False) -> list[str]:
    cols = ["pose", *[f"q{i + 1}" for i in range(dof)], "marker", "x", "y", "z"]
    if full_pose:
        cols += ["qx", "qy", "qz", "qw"]
    if sigma:
        cols.append("sigma")
    if region:
        cols.append("region")
    return cols


KNOWN_COLUMNS = ("pose", "marker", "x", "y", "z", "qx", "qy", "qz", "qw", "sigma", "region", "set")
"""Columns other than the joints that the observation file (and its readers) use."""


def joint_columns(head: list[str], dof: int | None, joint_names: Sequence[str] | None, path: Path,
                  what: str = "joint") -> list[str]:
    """The header's joint columns in chain order: q1..qN, or the URDF's joint names in any order."""
    numbered = [c for c in head if len(c) > 1 and c[0] == "q" and c[1:].isdigit()]
    named = [c for c in head if joint_names is not None and c in joint_names]
    if numbered and named:
        raise InputError(f"{path}:1: {what} columns mix q1..qN ({','.join(numbered)}) and joint names "
                         f"({','.join(named)}); use one or the other")
    if named:
        assert joint_names is not None
        missing = [n for n in joint_names if n not in named]
        if missing:
            raise InputError(f"{path}:1: joint column(s) {','.join(missing)} missing; by name the file needs every "
                             f"joint of the robot: {','.join(joint_names)}")
        return list(joint_names)
    n = len(numbered)
    if n == 0 or sorted(numbered, key=lambda c: int(c[1:])) != [f"q{i + 1}" for i in range(n)]:
        names = f" or the robot's joint names ({','.join(joint_names)})" if joint_names else ""
        raise InputError(f"{path}:1: {what} columns must be q1..qN{names}, found {','.join(numbered) or 'none'}")
    if dof is not None and n != dof:
        raise InputError(f"{path}:1: the file has {n} joint columns (q1..q{n}) but the robot has {dof} joints")
    return [f"q{i + 1}" for i in range(n)]


@dataclass(frozen=True)
class JointRows:
    """The rows of a joints file (``pose,<joints>,marker``), joints in radians / metres, chain order."""

    pose: np.ndarray
    q: np.ndarray
    marker: tuple[str, ...]
    joints: tuple[str, ...]
    """The file's joint columns in chain order: q1..qN or the robot's joint names."""


def read_csv(path: Path | str, dof: int | None = None, chain: SerialChain | None = None,
             units: Units | None = None, warn: Callable[[str], None] | None = None) -> Observations:
    """Observations from the CSV contract.

    With ``chain`` the joint columns may be the chain's joint names (any order) instead of
    q1..qN, prismatic joints count as lengths, and joint limits sharpen the degrees check.
    ``units`` declares mm / deg files (converted to m / rad); without it every value that looks
    like mm or deg is named in one ``InputError``. Unknown columns are passed to ``warn``.
    """
    path = Path(path)
    units = units or Units()
    head, rows = _table(path, "observation file", "pose,q1,...,qN,marker,x,y,z")
    for required in ("pose", "marker", "x", "y", "z"):
        if required not in head:
            raise InputError(
                f"{path}:1: missing column '{required}'; the header must be pose,q1,...,qN,marker,x,y,z"
            )
    joints = joint_columns(head, chain.dof if chain is not None else dof, None if chain is None else chain.joint_names,
                           path)
    n = len(joints)
    quat_cols = ["qx", "qy", "qz", "qw"]
    full = all(c in head for c in quat_cols)
    if any(c in head for c in quat_cols) and not full:
        raise InputError(f"{path}:1: full-pose rows need all of qx,qy,qz,qw")
    _warn_unknown(path, head, joints, warn)
    numeric = [*joints, "x", "y", "z"] + (quat_cols if full else []) + (["sigma"] if "sigma" in head else [])
    pose_ids, markers, arr = _rows(path, head, rows, numeric, "observation rows")
    q = arr[:, :n]
    pos = arr[:, n : n + 3]
    quat = arr[:, n + 3 : n + 7] if full else None
    sigma = arr[:, -1] if "sigma" in head else None
    problems: list[str] = []
    median = looks_like_mm(pos) if units.length is None else None
    if median is not None:
        problems.append(f"positions x,y,z look like millimetres (median distance {median:.1f})")
    q = _joints_in_si(path, q, joints, chain, units, problems)
    pos = pos * units.length_scale
    if sigma is not None:
        sigma = sigma * units.length_scale
    if quat is not None:
        norms = np.linalg.norm(quat, axis=1)
        bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
        if bad.size:
            raise InputError(f"{path}:{int(bad[0]) + 2}: quaternion qx,qy,qz,qw is not of unit length")
    if sigma is not None and np.any(sigma <= 0):
        raise InputError(f"{path}:{int(np.flatnonzero(sigma <= 0)[0]) + 2}: sigma must be positive")
    seen: set[tuple[int, str]] = set()
    for lineno, key in enumerate(zip(pose_ids, markers, strict=True), start=2):
        if key in seen:
            raise InputError(f"{path}:{lineno}: pose {key[0]} marker {key[1]} appears twice")
        seen.add(key)
    return Observations(
        pose=np.array(pose_ids), q=q, marker=tuple(markers), position=pos, quaternion=quat, sigma=sigma
    )


def read_joints_csv(path: Path | str, chain: SerialChain, units: Units | None = None,
                    markers: Sequence[str] | None = None, warn: Callable[[str], None] | None = None) -> JointRows:
    """The observation file without the measurement: ``pose,<joints>,marker`` (what ``calsvc predict``
    reads). Joint columns, ``units`` and the degrees / millimetres check are :func:`read_csv`'s; the
    measurement columns (x,y,z, qx..qw, sigma), when present, are ignored; ``markers``, when given,
    are the names a row may use."""
    path = Path(path)
    units = units or Units()
    head, rows = _table(path, "joint file", "pose,q1,...,qN,marker")
    for required in ("pose", "marker"):
        if required not in head:
            raise InputError(f"{path}:1: missing column '{required}'; the header must be pose,q1,...,qN,marker "
                             f"(or the robot's joint names: {','.join(chain.joint_names)})")
    joints = joint_columns(head, chain.dof, chain.joint_names, path)
    _warn_unknown(path, head, joints, warn)
    pose_ids, names, q = _rows(path, head, rows, joints, "rows", markers)
    return JointRows(np.array(pose_ids), _joints_in_si(path, q, joints, chain, units, []), tuple(names),
                     tuple(joints))


def _table(path: Path, what: str, expected: str) -> tuple[list[str], list[list[str]]]:
    """The header (stripped) and the rows of a CSV file; unreadable or empty files are InputError."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a CSV text file (byte 0x{exc.object[exc.start]:02x} at offset "
                         f"{exc.start} is not UTF-8)") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise InputError(f"{path}:1: empty file; expected a header '{expected}'")
    return [c.strip() for c in rows[0]], rows[1:]


def _warn_unknown(path: Path, head: list[str], joints: list[str], warn: Callable[[str], None] | None) -> None:
    unknown = [c for c in head if c not in joints and c not in KNOWN_COLUMNS]
    if unknown and warn is not None:
        warn(f"{path}: ignoring unknown column(s) {', '.join(repr(c) for c in unknown)}")


def _rows(path: Path, head: list[str], rows: list[list[str]], numeric: list[str], what: str,
          markers: Sequence[str] | None = None) -> tuple[list[int], list[str], np.ndarray]:
    """(pose ids, marker names, the ``numeric`` columns as an (R, len(numeric)) array) of the data rows;
    each bad field is an InputError naming its line and column."""
    idx = {c: head.index(c) for c in head}
    cols = [idx[c] for c in numeric]
    pose_ids: list[int] = []
    names: list[str] = []
    values: list[list[float]] = []
    for lineno, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(head):
            raise InputError(f"{path}:{lineno}: {len(row)} fields, the header has {len(head)}")
        raw_pose = row[idx["pose"]].strip()
        try:
            pose_ids.append(int(raw_pose))
        except ValueError:
            raise InputError(f"{path}:{lineno}: pose '{raw_pose}' is not an integer id") from None
        marker = row[idx["marker"]].strip()
        if not marker:
            raise InputError(f"{path}:{lineno}: empty marker name")
        if markers is not None and marker not in markers:
            raise InputError(f"{path}:{lineno}: marker '{marker}' is not in the model ({', '.join(markers)})")
        names.append(marker)
        try:
            vals = [float(row[i]) for i in cols]  # float() ignores surrounding blanks
        except ValueError:
            vals = []
        if len(vals) != len(cols) or not all(map(math.isfinite, vals)):
            for col in numeric:  # name the first bad field
                raw = row[idx[col]].strip()
                try:
                    v = float(raw)
                except ValueError:
                    raise InputError(f"{path}:{lineno}: column '{col}' is '{raw}', not a number") from None
                if not math.isfinite(v):
                    raise InputError(f"{path}:{lineno}: column '{col}' is {raw}; every value must be finite")
        values.append(vals)
    if not values:
        raise InputError(f"{path}: no {what} after the header")
    return pose_ids, names, np.array(values)


def _joints_in_si(path: Path, q: np.ndarray, joints: list[str], chain: SerialChain | None, units: Units,
                  problems: list[str]) -> np.ndarray:
    """Joint values in radians / metres; values that look like degrees / millimetres (and the other
    ``problems`` found) are one InputError unless ``units`` declares them."""
    prismatic = [False] * len(joints) if chain is None else [j.kind == "prismatic" for j in chain.joints]
    problems = problems + joint_unit_problems(q, joints, prismatic, None if chain is None else list(chain.lower),
                                              None if chain is None else list(chain.upper), units)
    if problems:
        raise InputError(f"{path}: " + unit_message(problems))
    return np.asarray(q * units.joint_scale(prismatic))


def write_csv(path: Path | str, obs: Observations, regions: Mapping[int, str] | None = None) -> None:
    """The observation CSV contract; with ``regions`` (pose id -> label, e.g. the Motta cubes) a
    ``region`` column (empty for a pose without a label)."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header(obs.q.shape[1], obs.full_pose, obs.sigma is not None, regions is not None))
        for i in range(obs.rows):
            row: list[object] = [int(obs.pose[i]), *(repr(float(v)) for v in obs.q[i]), obs.marker[i]]
            row += [repr(float(v)) for v in obs.position[i]]
            if obs.quaternion is not None:
                row += [repr(float(v)) for v in obs.quaternion[i]]
            if obs.sigma is not None:
                row.append(repr(float(obs.sigma[i])))
            if regions is not None:
                row.append(regions.get(int(obs.pose[i]), ""))
            writer.writerow(row)
