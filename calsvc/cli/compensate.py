"""``calsvc compensate``: corrected joint targets or filtered Cartesian targets from a calibrated model.

Input: a ``calsvc identify`` result directory (robot.urdf + report.json) and a CSV of desired tool
targets. Output: a CSV with ``id``, the joint targets ``q1..qN``, the Cartesian target to send
(``x,y,z[,qx,qy,qz,qw]``), the predicted remaining position error ``residual`` (m) and
``converged``. All targets are solved at once (:mod:`calsvc.core.ik`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calsvc.cli.main import UsageError
from calsvc.io.observations import InputError
from calsvc.io.units import UNITS_HELP

if TYPE_CHECKING:
    from calsvc.core.chain import SerialChain
    from calsvc.core.compensation import CompensationModel

DESCRIPTION = """Corrected joint targets (--mode joints) or filtered Cartesian targets (--mode filtered) that make the
real robot, as identified, reach the desired tool positions / poses.

Targets CSV, one target per row:
  x,y,z           desired tool position, metres (or --units mm), in --frame
  qx,qy,qz,qw     optional desired orientation (unit quaternion); without it orientation is free
  id              optional target name, copied to the output
  q1..qN          optional joint seed per target (or columns named by the robot's joint names):
                  the configuration to stay in, radians (prismatic: metres), or --units deg.
                  Without seeds the solver picks a configuration and says so: for poses on an
                  arm with a spherical wrist the closed-form one nearest the middle of the
                  joint ranges, else starting from that middle.
Output CSV: id,q1..qN,x,y,z[,qx,qy,qz,qw],residual,converged (metres, radians).
The predicted accuracy printed is the identified model's own error on its validation poses
(report.json), not just the IK residual.
"""

def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("compensate", help="corrected joint / filtered Cartesian targets from a calibrated model",
                       description=DESCRIPTION)
    p.add_argument("--model", type=Path, required=True, help="a `calsvc identify --out` result directory")
    p.add_argument("--targets", type=Path, required=True, help="CSV: x,y,z[,qx,qy,qz,qw][,id][,q1..qN seeds]")
    p.add_argument("--units", help=UNITS_HELP)
    p.add_argument("--out", type=Path, required=True, help="output CSV")
    p.add_argument("--mode", choices=["joints", "filtered"], default="joints",
                   help="joints: IK on the calibrated model; filtered: poses for a controller using its nominal "
                        "model")
    p.add_argument("--frame", choices=["base", "measurement"], default="base",
                   help="frame of the targets: the robot base or the instrument")
    p.add_argument("--marker", help="the identified marker that is the tool point (default: the only one)")
    p.add_argument("--tcp", metavar="X,Y,Z", help="tool point in the tip frame (m) instead of a marker")
    p.add_argument("--nominal-robot", help="the controller's nominal model (default: the identify source)")
    p.add_argument("--controller-tcp", metavar="X,Y,Z",
                   help="with --mode filtered: the TCP the controller uses, tip frame (m); default: the identified one")
    p.add_argument("--json", action="store_true", help="print the summary (counts, residuals, accuracy) as JSON")
    p.set_defaults(func=run_compensate)


def parse_vector(text: str, n: int, option: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{option} {text!r}: expected {n} comma-separated numbers")
    return np.array(values)


def read_numeric_table(path: Path, required: list[str], text_columns: tuple[str, ...] = (),
                       numeric: Callable[[str], bool] | None = None) -> tuple[list[str], dict[str, Any]]:
    """Header and columns of a CSV: numeric columns as float arrays (finite), text columns (and, given
    ``numeric``, every column it rejects) as lists of stripped strings. Blank lines are skipped;
    every problem names the file, line and column."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a CSV text file (not UTF-8)") from None
    lines = text.splitlines()
    if not lines:
        raise InputError(f"{path}:1: empty file; expected a header with {','.join(required)}")
    head = [c.strip() for c in next(csv.reader(lines[:1]), [])]
    missing = [c for c in required if c not in head]
    if missing:
        raise InputError(f"{path}:1: missing column(s) {','.join(missing)}; need {','.join(required)}")
    fast = _plain_table(lines, text, head, text_columns, numeric)
    if fast is not None:
        return head, fast
    # Without quotes a CSV line is its comma-separated fields: str.split is ~4x csv.reader.
    rows = [line.split(",") for line in lines] if '"' not in text else list(csv.reader(lines))
    body: list[list[str]] = []
    linenos: list[int] = []
    width = len(head)
    for lineno, row in enumerate(rows[1:], start=2):
        # (A row of the right width with a first field is not blank: the common case, checked first.)
        if not (len(row) == width and row[0].strip()) and (not row or all(not c.strip() for c in row)):
            continue
        if len(row) != width:
            raise InputError(f"{path}:{lineno}: {len(row)} fields, the header has {width}")
        body.append(row)
        linenos.append(lineno)
    if not body:
        raise InputError(f"{path}: no rows after the header")
    columns: dict[str, Any] = {}
    for k, col in enumerate(head):
        cells = [row[k] for row in body]
        if col in text_columns or (numeric is not None and not numeric(col)):
            columns[col] = [c.strip() for c in cells]
            continue
        try:
            values = np.fromiter(map(float, cells), dtype=float, count=len(cells))
        except ValueError:
            cells = [c.strip() for c in cells]
            values = np.array([_number(c) for c in cells])
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raw = cells[int(bad[0])]
            what = "not a number" if np.isnan(_number(raw)) and raw.lower() != "nan" else "values must be finite"
            raise InputError(f"{path}:{linenos[int(bad[0])]}: column '{col}' is '{raw}', {what}")
        columns[col] = values
    return head, columns


def _plain_table(lines: list[str], text: str, head: list[str], text_columns: tuple[str, ...],
                 numeric: Callable[[str], bool] | None) -> dict[str, Any] | None:
    """The columns of the common table, read by numpy's C parser (a third of the time): no quotes,
    no blank line, text only in the first column, every number finite. None for anything else:
    the field-by-field reading then finds and names the problem (or reads what this does not)."""
    if '"' in text or len(lines) < 2 or not all(line.strip() for line in lines[1:]):
        return None
    texts = [k for k, col in enumerate(head) if col in text_columns or (numeric is not None and not numeric(col))]
    if texts not in ([], [0]) or len(head) == len(texts):
        return None
    if not all(line.count(",") == len(head) - 1 for line in lines[1:]):  # a row of another width
        return None
    numbers = list(range(len(texts), len(head)))
    try:
        data = np.loadtxt(lines[1:], delimiter=",", usecols=numbers, comments=None, ndmin=2, dtype=float)
    except ValueError:
        return None
    if data.shape != (len(lines) - 1, len(numbers)) or not np.isfinite(data).all():
        return None
    columns: dict[str, Any] = {head[k]: data[:, i].copy() for i, k in enumerate(numbers)}
    if texts:
        columns[head[0]] = [line.split(",", 1)[0].strip() for line in lines[1:]]
    return columns


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return float("nan")


def read_numeric_csv(path: Path, required: list[str], text_columns: tuple[str, ...] = ()) -> tuple[
        list[str], list[dict[str, Any]]]:
    """Header and rows of a CSV; numeric columns as floats (finite), text columns as stripped strings."""
    head, columns = read_numeric_table(path, required, text_columns)
    n = len(next(iter(columns.values())))
    lists = {c: (v if c in text_columns else v.tolist()) for c, v in columns.items()}
    return head, [{c: lists[c][i] for c in head} for i in range(n)]


def _nominal(report: dict[str, Any], tip: str, override: str | None) -> SerialChain:
    from calsvc import robots
    from calsvc.core.urdf import UrdfError, chain_from_urdf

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
    from calsvc.core import se3
    from calsvc.core.compensation import CompensationModel
    from calsvc.core.urdf import UrdfError, chain_from_urdf
    from calsvc.io.modelfile import FILENAME as MODEL_FILE
    from calsvc.io.modelfile import read_model_file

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


def predicted_accuracy(directory: Path) -> dict[str, Any] | None:
    """The identified model's position error after calibration, on validation poses if there were any."""
    try:
        stats = json.loads((directory / "report.json").read_text()).get("statistics", {})
    except (OSError, json.JSONDecodeError):
        return None
    for label in ("validation", "calibration"):
        after = stats.get(label, {}).get("after")
        if after:
            return {"set": label, "rms": after.get("rms"), "max": after.get("max"), "mean": after.get("mean"),
                    "poses_or_rows": after.get("count")}
    return None


def run_compensate(args: argparse.Namespace) -> int:
    from calsvc.cli.identify import units_option, warn
    from calsvc.core import se3
    from calsvc.core.compensation import corrected_joints, filtered_targets, to_base
    from calsvc.io.observations import joint_columns
    from calsvc.io.units import joint_unit_problems, looks_like_mm, unit_message

    units = units_option(args.units)
    tcp = parse_vector(args.tcp, 3, "--tcp") if args.tcp else None
    model = load_compensation_model(args.model, args.marker, tcp, args.nominal_robot,
                                    need_nominal=args.mode == "filtered")
    if args.controller_tcp:
        controller_tcp = se3.transform(model.tool[:3, :3], parse_vector(args.controller_tcp, 3, "--controller-tcp"))
        model = dataclasses.replace(model, nominal_tool=controller_tcp)
    chain = model.calibrated
    quat_cols = ["qx", "qy", "qz", "qw"]

    def is_numeric(col: str) -> bool:
        return col in ("x", "y", "z", *quat_cols, *chain.joint_names) or (col[:1] == "q" and col[1:].isdigit())

    head, cols = read_numeric_table(args.targets, ["x", "y", "z"], text_columns=("id",), numeric=is_numeric)
    count = len(cols["x"])
    full = all(c in head for c in quat_cols)
    if any(c in head for c in quat_cols) and not full:
        raise InputError(f"{args.targets}:1: orientations need all of qx,qy,qz,qw")
    seeded = any(c in chain.joint_names or (len(c) > 1 and c[0] == "q" and c[1:].isdigit()) for c in head)
    joint_cols = joint_columns(head, chain.dof, chain.joint_names, args.targets, "seed") if seeded else []
    unknown = [c for c in head if c not in ("x", "y", "z", "id", *quat_cols, *joint_cols)]
    if unknown:
        warn("compensate")(f"{args.targets}: ignoring unknown column(s) {', '.join(repr(c) for c in unknown)}")
    pos = np.column_stack([cols["x"], cols["y"], cols["z"]])
    seeds_in = np.column_stack([cols[c] for c in joint_cols]) if seeded else np.zeros((count, 0))
    prismatic = [j.kind == "prismatic" for j in chain.joints]
    problems = []
    median = looks_like_mm(pos) if units.length is None else None
    if median is not None:
        problems.append(f"positions x,y,z look like millimetres (median distance {median:.1f})")
    if seeded:
        problems += joint_unit_problems(seeds_in, joint_cols, prismatic, list(chain.lower), list(chain.upper), units)
    if problems:
        raise InputError(f"{args.targets}: " + unit_message(problems))
    pos = pos * units.length_scale
    targets: np.ndarray
    if full:
        quats = np.column_stack([cols[c] for c in quat_cols])
        bad = np.flatnonzero(np.abs(np.linalg.norm(quats, axis=1) - 1.0) > 1e-3)
        if bad.size:
            raise InputError(f"{args.targets}:{int(bad[0]) + 2}: quaternion qx,qy,qz,qw is not of unit length")
        targets = np.tile(np.eye(4), (count, 1, 1))
        targets[:, :3, :3] = se3.quat_to_matrix(quats)
        targets[:, :3, 3] = pos
    else:
        targets = pos
    targets = to_base(model, targets, args.frame)
    seeds = seeds_in * units.joint_scale(prismatic) if seeded else None
    result = (corrected_joints(model, targets, seeds) if args.mode == "joints"
              else filtered_targets(model, targets, seeds))
    ids = cols["id"] if "id" in cols else [str(i) for i in range(count)]
    write_targets(args.out, ids, result.q, result.targets, result.residual, result.converged)
    failed = int(np.sum(~result.converged))
    start = chain if args.mode == "joints" else model.nominal
    other = 0 if result.seed_index is None else int(np.sum(result.seed_index[result.converged] > 0))
    notes: list[str] = []
    if not seeded:
        mid = np.degrees(0.5 * (np.maximum(start.lower, -np.pi) + np.minimum(start.upper, np.pi)))
        how = ("of the nominal arm's closed-form solutions, the one nearest the middle of the joint ranges"
               if result.closed_form else "starting from the middle of the joint ranges")
        notes.append(f"no seed columns (q1..qN or the joint names): the solver picks the configuration, {how} "
                     f"(q = {', '.join(f'{v:.0f}' for v in mid)} deg)"
                     + (f"; {other} targets were reached only from another start configuration, so the "
                        "configuration may change between targets" if other else "")
                     + ": give seed columns to choose it")
    elif other:
        notes.append(f"{other} targets were not reached from their own seed and were solved from another "
                     "start configuration (check their joints)")
    accuracy = predicted_accuracy(args.model)
    conv = result.converged
    summary: dict[str, Any] = {
        "targets": count, "out": str(args.out), "mode": args.mode, "frame": args.frame,
        "converged": int(np.sum(conv)), "failed": failed, "seeded": seeded,
        "other_configuration": other,
        "residual": {"max": float(result.residual[conv].max()) if conv.any() else None,
                     "rms": float(np.sqrt(np.mean(result.residual[conv] ** 2))) if conv.any() else None},
        "predicted_accuracy": accuracy, "warnings": notes, "units": {"length": "m", "angle": "rad"},
    }
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
    else:
        for note in notes:
            warn("compensate")(note)
        line = (f"{count} targets -> {args.out} ({args.mode}, {args.frame} frame); "
                f"max IK residual {float(result.residual[conv].max()) * 1e6 if conv.any() else float('nan'):.2f} um"
                + (f"; {failed} did not converge (see the converged column)" if failed else ""))
        print(line)
        if accuracy is not None and accuracy.get("rms") is not None:
            print(f"predicted accuracy: {accuracy['rms'] * 1e3:.4f} mm RMS, {accuracy['max'] * 1e3:.4f} mm max "
                  f"(the identified model's error on its {accuracy['set']} poses)")
    return 1 if failed == count else 0


def write_targets(path: Path, ids: list[str], q: np.ndarray, targets: np.ndarray, residual: np.ndarray,
                  converged: np.ndarray) -> None:
    """The output CSV, one formatted line per target; numbers with 12 significant digits (1e-11 rad,
    1e-12 m: far below any controller's resolution, as in the URDFs calsvc writes)."""
    import io

    from calsvc.core import se3

    full = targets.ndim == 3
    xyz = targets[:, :3, 3] if full else targets
    parts = [q, xyz] + ([se3.matrix_to_quat(targets[:, :3, :3])] if full else []) + [residual[:, None]]
    numbers = np.hstack(parts).tolist()
    header = ["id", *[f"q{i + 1}" for i in range(q.shape[1])], "x", "y", "z",
              *(["qx", "qy", "qz", "qw"] if full else []), "residual", "converged"]
    quoted = io.StringIO()
    csv.writer(quoted, lineterminator="\n").writerows([[i] for i in ids])  # ids with commas or quotes
    fields = quoted.getvalue().split("\n")
    fmt = "%s," + ",".join(["%.12g"] * len(numbers[0])) + ",%d\r\n" if numbers else ""
    values: list[Any] = []
    for ident, row, ok in zip(fields, numbers, converged, strict=False):
        values.append(ident)
        values.extend(row)
        values.append(bool(ok))
    with path.open("w", newline="") as fh:
        fh.write(",".join(header) + "\r\n")
        fh.write((fmt * len(numbers)) % tuple(values))  # one formatting call for the whole table
