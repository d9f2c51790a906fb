"""``calsvc compensate``: corrected joint targets or filtered Cartesian targets from a calibrated model.

Input: a ``calsvc identify`` result directory (robot.urdf + report.json) and a CSV of desired tool
targets with columns ``x,y,z`` (metres) and optionally ``qx,qy,qz,qw`` (orientation), ``id``, and
``q1..qN`` (a joint seed per target, radians: the configuration to stay in). Output: a CSV with
``id``, the joint targets ``q1..qN``, the Cartesian target to send (``x,y,z[,qx,qy,qz,qw]``), the
predicted remaining position error ``residual`` (m) and ``converged``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from calsvc import robots
from calsvc.cli.main import UsageError
from calsvc.core import se3
from calsvc.core.chain import SerialChain
from calsvc.core.compensation import CompensationModel, corrected_joints, filtered_targets, to_base
from calsvc.core.urdf import UrdfError, chain_from_urdf
from calsvc.io.modelfile import FILENAME as MODEL_FILE
from calsvc.io.modelfile import read_model_file
from calsvc.io.observations import InputError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("compensate", help="corrected joint / filtered Cartesian targets from a calibrated model")
    p.add_argument("--model", type=Path, required=True, help="a `calsvc identify --out` result directory")
    p.add_argument("--targets", type=Path, required=True, help="CSV: x,y,z[,qx,qy,qz,qw][,id][,q1..qN seeds]")
    p.add_argument("--out", type=Path, required=True, help="output CSV")
    p.add_argument("--mode", choices=["joints", "filtered"], default="joints",
                   help="joints: IK on the calibrated model; filtered: poses for a controller using its nominal "
                        "model (default: joints)")
    p.add_argument("--frame", choices=["base", "measurement"], default="base",
                   help="frame of the targets: the robot base or the instrument (default: base)")
    p.add_argument("--marker", help="the identified marker that is the tool point (default: the only one)")
    p.add_argument("--tcp", metavar="X,Y,Z", help="tool point in the tip frame (m) instead of a marker")
    p.add_argument("--nominal-robot", help="the controller's nominal model (default: the identify source)")
    p.add_argument("--controller-tcp", metavar="X,Y,Z",
                   help="with --mode filtered: the TCP the controller uses, tip frame (m); default: the identified one")
    p.set_defaults(func=run_compensate)


def parse_vector(text: str, n: int, option: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{option} {text!r}: expected {n} comma-separated numbers")
    return np.array(values)


def read_numeric_csv(path: Path, required: list[str], text_columns: tuple[str, ...] = ()) -> tuple[
        list[str], list[dict[str, Any]]]:
    """Header and rows of a CSV; numeric columns as floats (finite), text columns as stripped strings."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    rows = list(csv.reader(lines))
    if not rows:
        raise InputError(f"{path}:1: empty file; expected a header with {','.join(required)}")
    head = [c.strip() for c in rows[0]]
    missing = [c for c in required if c not in head]
    if missing:
        raise InputError(f"{path}:1: missing column(s) {','.join(missing)}; need {','.join(required)}")
    out: list[dict[str, Any]] = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(head):
            raise InputError(f"{path}:{lineno}: {len(row)} fields, the header has {len(head)}")
        rec: dict[str, Any] = {}
        for col, raw in zip(head, row, strict=True):
            raw = raw.strip()
            if col in text_columns:
                rec[col] = raw
                continue
            try:
                value = float(raw)
            except ValueError:
                raise InputError(f"{path}:{lineno}: column '{col}' is '{raw}', not a number") from None
            if not math.isfinite(value):
                raise InputError(f"{path}:{lineno}: column '{col}' is {raw}; values must be finite")
            rec[col] = value
        out.append(rec)
    if not out:
        raise InputError(f"{path}: no rows after the header")
    return head, out


def _nominal(report: dict[str, Any], tip: str, override: str | None) -> SerialChain:
    if override is not None:
        try:
            return robots.load(override)
        except KeyError as exc:
            raise InputError(str(exc.args[0])) from exc
    source = str(report.get("model_source", ""))
    if source.startswith("bundled:"):
        return robots.load(source.split(":", 1)[1])
    path = Path(source)
    if source and path.exists():
        if path.suffix in (".yaml", ".yml"):
            from calsvc.robots.tables import TableError, load_table

            try:
                return load_table(path).chain()
            except TableError as exc:
                raise InputError(str(exc)) from exc
        try:
            return chain_from_urdf(path.read_text(), tip)
        except UrdfError as exc:
            raise InputError(f"{path}: {exc}") from exc
    raise InputError(f"the model's source {source!r} is not available: give --nominal-robot NAME")


def load_compensation_model(directory: Path, marker: str | None = None, tcp: np.ndarray | None = None,
                            nominal_robot: str | None = None, need_nominal: bool = True) -> CompensationModel:
    """A CompensationModel from a ``calsvc identify`` result directory (what the daemon can reuse too)."""
    try:
        report = json.loads((directory / "report.json").read_text())
        robot_xml = (directory / "robot.urdf").read_text()
    except OSError as exc:
        raise InputError(f"{directory}: not a calsvc identify result ({exc.strerror or exc})") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"{directory / 'report.json'}: not JSON: {exc}") from exc
    tip = str(report.get("tip", ""))
    try:
        calibrated = chain_from_urdf(robot_xml, tip)
    except UrdfError as exc:
        raise InputError(f"{directory / 'robot.urdf'}: {exc}") from exc
    markers = report.get("markers", {})
    if tcp is not None:
        tool = se3.transform(translation=tcp)
    else:
        if marker is None:
            if len(markers) != 1:
                raise UsageError(f"the model has markers {sorted(markers)}: choose one with --marker or give --tcp")
            marker = next(iter(markers))
        if marker not in markers:
            raise UsageError(f"--marker {marker!r}: the model has {sorted(markers)}")
        m = markers[marker]
        tool = se3.transform(se3.quat_to_matrix(np.array(m["quaternion"])), np.array(m["xyz"]))
    base = report.get("base_in_measurement", {"xyz": [0, 0, 0], "quaternion": [0, 0, 0, 1]})
    base_t = se3.transform(se3.quat_to_matrix(np.array(base["quaternion"])), np.array(base["xyz"]))
    nominal = _nominal(report, tip, nominal_robot) if need_nominal else calibrated
    if nominal.dof != calibrated.dof:
        raise InputError(f"the nominal model has {nominal.dof} joints, the calibrated one {calibrated.dof}")
    # Joint compliance and cyclic joint errors (model.json): the command is corrected for them too.
    deflection = read_model_file(directory).deflection() if (directory / MODEL_FILE).exists() else None
    return CompensationModel(calibrated=calibrated, nominal=nominal, tool=tool, base_in_measurement=base_t,
                             deflection=deflection)


def run_compensate(args: argparse.Namespace) -> int:
    tcp = parse_vector(args.tcp, 3, "--tcp") if args.tcp else None
    model = load_compensation_model(args.model, args.marker, tcp, args.nominal_robot,
                                    need_nominal=args.mode == "filtered")
    if args.controller_tcp:
        controller_tcp = se3.transform(model.tool[:3, :3], parse_vector(args.controller_tcp, 3, "--controller-tcp"))
        model = dataclasses.replace(model, nominal_tool=controller_tcp)
    head, rows = read_numeric_csv(args.targets, ["x", "y", "z"], text_columns=("id",))
    quat_cols = ["qx", "qy", "qz", "qw"]
    full = all(c in head for c in quat_cols)
    if any(c in head for c in quat_cols) and not full:
        raise InputError(f"{args.targets}:1: orientations need all of qx,qy,qz,qw")
    dof = model.calibrated.dof
    joint_cols = [f"q{i + 1}" for i in range(dof)]
    has_seeds = all(c in head for c in joint_cols)
    pos = np.array([[r["x"], r["y"], r["z"]] for r in rows])
    if float(np.median(np.linalg.norm(pos, axis=1))) > 30.0:
        raise InputError(f"{args.targets}: positions look like millimetres; the file must hold metres")
    targets: np.ndarray
    if full:
        quats = np.array([[r[c] for c in quat_cols] for r in rows])
        bad = np.flatnonzero(np.abs(np.linalg.norm(quats, axis=1) - 1.0) > 1e-3)
        if bad.size:
            raise InputError(f"{args.targets}:{int(bad[0]) + 2}: quaternion qx,qy,qz,qw is not of unit length")
        targets = np.tile(np.eye(4), (len(rows), 1, 1))
        targets[:, :3, :3] = se3.quat_to_matrix(quats)
        targets[:, :3, 3] = pos
    else:
        targets = pos
    targets = to_base(model, targets, args.frame)
    seeds = np.array([[r[c] for c in joint_cols] for r in rows]) if has_seeds else _default_seeds(model.calibrated)
    result = (corrected_joints(model, targets, seeds) if args.mode == "joints"
              else filtered_targets(model, targets, seeds))
    ids = [str(r.get("id", i)) for i, r in enumerate(rows)]
    write_targets(args.out, ids, result.q, result.targets, result.residual, result.converged)
    failed = int(np.sum(~result.converged))
    print(f"{len(rows)} targets -> {args.out} ({args.mode}, {args.frame} frame); "
          f"max predicted residual {float(result.residual.max()) * 1e6:.2f} um"
          + (f"; {failed} did not converge (see the converged column)" if failed else ""))
    return 1 if failed == len(rows) else 0


def _default_seeds(chain: SerialChain) -> np.ndarray:
    lo, hi = np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi)
    mid = 0.5 * (lo + hi)
    span = hi - lo
    return np.array([mid, mid + 0.25 * span, mid - 0.25 * span])


def write_targets(path: Path, ids: list[str], q: np.ndarray, targets: np.ndarray, residual: np.ndarray,
                  converged: np.ndarray) -> None:
    full = targets.ndim == 3
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", *[f"q{i + 1}" for i in range(q.shape[1])], "x", "y", "z",
                    *(["qx", "qy", "qz", "qw"] if full else []), "residual", "converged"])
        for i, ident in enumerate(ids):
            xyz = targets[i][:3, 3] if full else targets[i]
            row: list[object] = [ident, *(repr(float(v)) for v in q[i]), *(repr(float(v)) for v in xyz)]
            if full:
                row += [repr(float(v)) for v in se3.matrix_to_quat(targets[i][:3, :3])]
            row += [repr(float(residual[i])), int(bool(converged[i]))]
            w.writerow(row)
