"""``calsvc predict DIR --joints Q.csv --out P.csv``: what the instrument will read, from the complete model.

Q.csv has the observation CSV's columns without the measurement: ``pose,q1,...,qN,marker`` (joints
in radians, chain order; other columns, e.g. a measurement, are ignored). P.csv repeats them and
adds the predicted marker position ``x,y,z`` (metres, instrument frame) and, for a model of
full-pose markers, its orientation ``qx,qy,qz,qw`` — with every term of DIR/model.json
(geometry, joint compliance under gravity and payload, cyclic joint errors).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from calsvc.core import se3
from calsvc.io.modelfile import read_model_file
from calsvc.io.observations import InputError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("predict", help="predicted marker positions for joint values, with every model term")
    p.add_argument("model", type=Path, metavar="DIR", help="a `calsvc identify --out` result directory")
    p.add_argument("--joints", type=Path, required=True, help="CSV: pose,q1..qN,marker (radians)")
    p.add_argument("--out", type=Path, required=True, help="output CSV: the input columns + x,y,z[,qx,qy,qz,qw]")
    p.set_defaults(func=run_predict)


def read_joints_csv(path: Path, dof: int, markers: list[str]) -> tuple[list[int], np.ndarray, list[str]]:
    """(pose ids, joints (R, N), marker names) of a Q.csv; errors name the file, line and column."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the joint file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a CSV text file (not UTF-8)") from None
    rows = list(csv.reader(text.splitlines()))
    joints = [f"q{i + 1}" for i in range(dof)]
    if not rows or not any(c.strip() for c in rows[0]):
        raise InputError(f"{path}:1: empty file; expected a header 'pose,{','.join(joints)},marker'")
    head = [c.strip() for c in rows[0]]
    found = [c for c in head if len(c) > 1 and c[0] == "q" and c[1:].isdigit()]
    if found and found != joints:
        raise InputError(f"{path}:1: the file has joint columns {','.join(found)}; the model has {dof} joints "
                         f"({','.join(joints)})")
    for col in ("pose", *joints, "marker"):
        if col not in head:
            raise InputError(f"{path}:1: missing column '{col}'; the header must hold pose,{','.join(joints)},marker")
    idx = {c: head.index(c) for c in head}
    poses: list[int] = []
    names: list[str] = []
    values: list[list[float]] = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(head):
            raise InputError(f"{path}:{lineno}: {len(row)} fields, the header has {len(head)}")
        raw_pose = row[idx["pose"]].strip()
        try:
            poses.append(int(raw_pose))
        except ValueError:
            raise InputError(f"{path}:{lineno}: pose '{raw_pose}' is not an integer id") from None
        marker = row[idx["marker"]].strip()
        if marker not in markers:
            raise InputError(f"{path}:{lineno}: marker '{marker}' is not in the model ({', '.join(markers)})")
        names.append(marker)
        q = []
        for col in joints:
            raw = row[idx[col]].strip()
            try:
                v = float(raw)
            except ValueError:
                raise InputError(f"{path}:{lineno}: column '{col}' is '{raw}', not a number") from None
            if not math.isfinite(v):
                raise InputError(f"{path}:{lineno}: column '{col}' is {raw}; joint values must be finite")
            if abs(v) > 4 * math.pi:
                raise InputError(f"{path}:{lineno}: column '{col}' is {raw}: looks like degrees; the file must "
                                 "hold radians")
            q.append(v)
        values.append(q)
    if not values:
        raise InputError(f"{path}: no rows after the header")
    return poses, np.array(values), names


def run_predict(args: argparse.Namespace) -> int:
    model = read_model_file(args.model)
    poses, q, names = read_joints_csv(args.joints, model.chain.dof, sorted(model.markers))
    predicted = model.predict(q, names)
    full = model.full_pose
    outside = int(np.sum(~model.chain.within_limits(q)))
    with args.out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["pose", *[f"q{i + 1}" for i in range(model.chain.dof)], "marker", "x", "y", "z",
                    *(["qx", "qy", "qz", "qw"] if full else [])])
        for i, pose in enumerate(poses):
            row: list[object] = [pose, *(repr(float(v)) for v in q[i]), names[i],
                                 *(repr(float(v)) for v in predicted[i, :3, 3])]
            if full:
                row += [repr(float(v)) for v in se3.matrix_to_quat(predicted[i, :3, :3])]
            w.writerow(row)
    terms = ["geometry"] + (["compliance"] if any(model.compliance.values()) else []) + (
        ["cyclic joint errors"] if any(v for c in model.cyclic.values() for v in c.values()) else [])
    print(f"{len(poses)} rows -> {args.out} (model level {model.level}: {', '.join(terms)})"
          + (f"; {outside} rows outside the joint limits" if outside else ""))
    return 0
