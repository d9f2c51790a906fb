"""``calsvc design``: choose the poses to measure (D-optimal or O1-O5) and predict the accuracy.

Candidates: random joint vectors inside the limits, or a Cartesian grid inside ``--box`` reached
by IK (``--grid``), filtered by the box, obstacles from a YAML file and the instrument's range,
view cone and line of sight. Writes the chosen joint vectors as a CSV (``pose,q1..qN``).

Obstacle YAML (base frame, metres, radians)::

    obstacles:
      - box: {centre: [2.0, 0.0, 0.45], size: [0.6, 0.8, 0.9], rpy: [0, 0, 0]}
      - cylinder: {centre: [1.0, 1.2, 1.0], axis: [0, 0, 1], radius: 0.15, height: 2.0}

A fixture file with ``coupons`` (``deploy/cells/kr240-fixture.yaml``) works too: each coupon is
a box of ``coupon_size`` behind its face.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calsvc.cli.compensate import parse_vector
from calsvc.cli.identify import parse_markers, units_option
from calsvc.cli.main import UsageError, busy
from calsvc.io.observations import InputError

if TYPE_CHECKING:
    from calsvc.core import design

CRITERIA = ("D", "O1", "O2", "O3", "O4", "O5")
"""calsvc.core.design.CRITERIA (repeated so that --help does not import the core)."""


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("design", help="choose calibration poses (D-optimal / O1-O5) and predict the accuracy",
                       description=__doc__.split("\n\n", 1)[1].replace("``", "'") + "\nLengths are metres "
                       "(--units mm: --box, --instrument X,Y,Z and --range in mm), angles radians unless named DEG.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--robot", help="a bundled robot (see `calsvc robots`)")
    src.add_argument("--urdf", type=Path, help="the nominal robot URDF")
    src.add_argument("--table", type=Path, help="a YAML DH / modified-DH / Hayati link table")
    p.add_argument("--tip", help="the frame the markers hang from (required with --urdf)")
    p.add_argument("--marker", action="append", default=[], metavar="NAME=X,Y,Z",
                   help="a marker's nominal offset in the tip frame, metres (default: the tip origin)")
    p.add_argument("--poses", type=int, default=50, help="how many poses to choose")
    p.add_argument("--criterion", choices=list(CRITERIA), default="D", help="selection index")
    p.add_argument("--candidates", type=int, default=10_000, help="random joint candidates")
    p.add_argument("--box", metavar="X0,Y0,Z0,X1,Y1,Z1", help="workspace box for the markers, base frame (m)")
    p.add_argument("--units", help="m or mm: the unit of --box, --instrument X,Y,Z and --range (default: m; "
                                   "values that look like mm are refused)")
    p.add_argument("--grid", metavar="NX,NY,NZ", help="Cartesian grid in --box reached by IK instead of random joints")
    p.add_argument("--obstacles", type=Path, help="YAML file of boxes / cylinders (or a coupon fixture)")
    p.add_argument("--instrument", metavar="X,Y,Z[,R,P,Y]",
                   help="instrument pose in the base frame (m, rad); its +z is the view direction")
    p.add_argument("--range", metavar="MIN,MAX", help="instrument range (m)")
    p.add_argument("--fov", type=float, metavar="DEG", help="half-angle of the instrument's view cone")
    p.add_argument("--line-of-sight", action="store_true", help="require a clear line past links and obstacles")
    p.add_argument("--sigma", type=float, default=20e-6, help="instrument 1-sigma per axis (m) for predictions")
    p.add_argument("--seed", type=int, default=0, help="random seed of the candidates")
    p.add_argument("--out", type=Path, required=True, help="CSV of the chosen poses: pose,q1..qN (radians)")
    p.add_argument("--report", type=Path, help="also write the report as JSON")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run_design)


def _floats(value: Any, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected {n} numbers, got {value!r}") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: expected {n} numbers, got {value!r}")
    return arr


def load_obstacles(path: Path) -> list[design.Obstacle]:
    from calsvc.core import design, se3
    from calsvc.io.yamlfile import read_yaml_mapping

    data = read_yaml_mapping(path, "'obstacles' (or 'coupons')")
    out: list[design.Obstacle] = []
    for i, item in enumerate(data.get("obstacles") or []):
        where = f"{path}: obstacles[{i}]"
        if not isinstance(item, dict) or len(item) != 1:
            raise InputError(f"{where}: expected one of 'box: {{...}}' or 'cylinder: {{...}}'")
        kind, spec = next(iter(item.items()))
        if not isinstance(spec, dict):
            raise InputError(f"{where}: '{kind}' needs a mapping of its fields")
        try:
            if kind == "box":
                rot = se3.rpy_matrix(*_floats(spec.get("rpy", [0, 0, 0]), 3, f"{where}.rpy"))
                out.append(design.Box(_floats(spec["centre"], 3, f"{where}.centre"),
                                      _floats(spec["size"], 3, f"{where}.size"), rot))
            elif kind == "cylinder":
                axis = _floats(spec.get("axis", [0, 0, 1]), 3, f"{where}.axis")
                out.append(design.Cylinder(_floats(spec["centre"], 3, f"{where}.centre"), axis / np.linalg.norm(axis),
                                           float(spec["radius"]), float(spec["height"])))
            else:
                raise InputError(f"{where}: unknown obstacle '{kind}' (box or cylinder)")
        except KeyError as exc:
            raise InputError(f"{where}: '{kind}' needs '{exc.args[0]}'") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None
    coupons = data.get("coupons") or {}
    if coupons:
        size = _floats(data.get("coupon_size", [0.14, 0.13, 0.0127]), 3, f"{path}: coupon_size")
        for name, c in coupons.items():
            where = f"{path}: coupons.{name}"
            try:
                n = _floats(c["normal"], 3, f"{where}.normal")
                u = _floats(c["u"], 3, f"{where}.u")
                centre = _floats(c["centre"], 3, f"{where}.centre") - 0.5 * size[2] * n
            except (KeyError, TypeError) as exc:
                raise InputError(f"{where}: needs centre, normal and u ({exc})") from None
            out.append(design.Box(centre, size, np.column_stack([u, np.cross(n, u), n])))
    if not out:
        raise InputError(f"{path}: no obstacles found (expected 'obstacles' or 'coupons')")
    return out


def _instrument(args: argparse.Namespace, scale: float = 1.0) -> design.InstrumentView | None:
    from calsvc.core import design, se3

    if args.instrument is None:
        if args.range or args.fov is not None or args.line_of_sight:
            raise UsageError("--range, --fov and --line-of-sight need --instrument X,Y,Z[,R,P,Y]")
        return None
    parts = args.instrument.split(",")
    vec = parse_vector(args.instrument, 6 if len(parts) == 6 else 3, "--instrument")
    _check_metres(vec[:3], scale, "--instrument")
    pose = se3.transform(se3.rpy_matrix(*vec[3:]) if vec.size == 6 else np.eye(3), vec[:3] * scale)
    lo, hi = (0.0, float("inf"))
    if args.range:
        rng_values = parse_vector(args.range, 2, "--range")
        _check_metres(rng_values, scale, "--range")
        lo, hi = (float(v) * scale for v in rng_values)
    fov = float(np.pi) if args.fov is None else float(np.radians(args.fov))
    return design.InstrumentView(pose, lo, hi, fov, bool(args.line_of_sight))


def _check_metres(values: np.ndarray, scale: float, option: str) -> None:
    if scale == 1.0 and float(np.max(np.abs(values))) > 30.0:
        raise UsageError(f"{option}: values up to {float(np.max(np.abs(values))):g} look like millimetres; "
                         "give metres or add --units mm")


def run_design(args: argparse.Namespace) -> int:
    from calsvc.core import design
    from calsvc.io.models import load_model

    started = time.perf_counter()
    units = units_option(args.units)
    if units.angle is not None:
        raise UsageError("--units: design takes a length unit only (m or mm)")
    scale = units.length_scale
    source = load_model(robot=args.robot, urdf=args.urdf, tip=args.tip, table=args.table)
    chain = source.chain
    markers = parse_markers(args.marker) or {"tcp": np.zeros(3)}
    if args.poses < 1 or args.candidates < args.poses:
        raise UsageError("--poses must be at least 1 and at most --candidates")
    rng = np.random.default_rng(args.seed)
    box = None
    if args.box:
        b = parse_vector(args.box, 6, "--box")
        _check_metres(b, scale, "--box")
        b = b * scale
        if np.any(b[3:] <= b[:3]):
            raise UsageError("--box: the upper corner must exceed the lower corner on every axis")
        box = (b[:3], b[3:])
    if args.grid:
        if box is None:
            raise UsageError("--grid needs --box")
        shape = [int(v) for v in parse_vector(args.grid, 3, "--grid")]
        points = design.box_grid(box[0], box[1], shape)
        seeds = design.joint_candidates(chain, 3, rng, margin=0.2)
        q = design.grid_candidates(chain, points, seeds, next(iter(markers.values())))
    else:
        q = design.joint_candidates(chain, args.candidates, rng)
    obstacles = load_obstacles(args.obstacles) if args.obstacles else []
    instrument = _instrument(args, scale)
    ok = design.feasible(chain, q, list(markers.values()), box, obstacles, instrument)
    pool = q[ok]
    if len(pool) < args.poses:
        raise InputError(f"only {len(pool)} of {len(q)} candidates satisfy the constraints; {args.poses} poses "
                         "were asked for: loosen the box/obstacles/instrument limits or add candidates")
    reg = design.regressor(chain, pool, markers)
    rows_per_pose = reg.rows.shape[1]
    if args.poses * rows_per_pose < len(reg.names):
        raise UsageError(f"{args.poses} poses give {args.poses * rows_per_pose} equations for "
                         f"{len(reg.names)} identifiable parameters: ask for at least "
                         f"{-(-len(reg.names) // rows_per_pose) + 1} poses")
    extra = min(3 * args.poses, len(pool) - args.poses)
    with busy(f"choosing {args.poses} poses", quiet=getattr(args, "json", False)):
        sel = design.select(reg, args.poses, criterion=args.criterion, greedy_extra=extra)
    workspace = pool[rng.choice(len(pool), min(1000, len(pool)), replace=False)]
    eval_rows = design.regressor(chain, workspace, markers, names=reg.names).rows
    std = design.position_std(design.covariance(reg.rows[sel.chosen], args.sigma), eval_rows)
    counts = sorted({c for c in (args.poses // 2, args.poses, 2 * args.poses, 3 * args.poses, 4 * args.poses)
                     if c * rows_per_pose >= len(reg.names)})
    curve = design.accuracy_curve(reg, sel.greedy_order, counts, args.sigma, eval_rows)
    write_poses(args.out, pool[sel.chosen])
    report = {
        "robot": chain.name, "criterion": args.criterion, "poses": args.poses, "candidates": int(len(q)),
        "feasible": int(len(pool)), "identifiable": reg.names, "indices": sel.indices, "exchanges": sel.exchanges,
        "predicted": {"sigma": args.sigma, "rms": float(np.sqrt(np.mean(std**2))), "max": float(np.max(std))},
        "curve": [{"poses": c.poses, "rms": c.rms, "max": c.max} for c in curve],
        "seconds": time.perf_counter() - started, "out": str(args.out), "units": {"length": "m"},
    }
    if args.report:
        args.report.write_text(json.dumps(report, indent=2) + "\n")
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
        return 0
    idx = sel.indices
    print(f"{chain.name}: {args.poses} poses from {len(pool)} feasible of {len(q)} candidates, "
          f"{len(reg.names)} identifiable parameters, criterion {args.criterion} -> {args.out}")
    print("indices: " + "  ".join(f"{k} {idx[k]:.4g}" for k in ("logdet", "O1", "O2", "O3", "O4", "O5")))
    print(f"predicted position std over the workspace (sigma {args.sigma * 1e6:g} um): "
          f"RMS {report['predicted']['rms'] * 1e6:.1f} um, max {report['predicted']['max'] * 1e6:.1f} um")
    print("with more poses (greedy): " + ", ".join(f"{c.poses}: {c.rms * 1e6:.1f} um" for c in curve))
    return 0


def write_poses(path: Path, q: np.ndarray) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["pose", *[f"q{i + 1}" for i in range(q.shape[1])]])
        for i, row in enumerate(q):
            w.writerow([i, *(repr(float(v)) for v in row)])
