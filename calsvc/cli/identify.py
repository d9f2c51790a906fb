"""``calsvc identify`` and ``calsvc sphere-fit``.

Heavy modules (the identification core, scipy, pinocchio) are imported when a command runs, so
``--help`` is quick.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from calsvc.cli import levels
from calsvc.cli.main import UsageError, status_line
from calsvc.io.units import UNITS_HELP, Units, parse_units

IDENTIFY_DESCRIPTION = """\
Identify a robot's real kinematics from measurements.

Observation CSV, one row per marker per pose:
  pose,q1,...,qN,marker,x,y,z[,qx,qy,qz,qw][,sigma][,region]
  pose     integer pose id
  q1..qN   joint readings in chain order (or columns named by the robot's joint names, any order):
           radians for revolute joints, metres for prismatic ones
  marker   marker name (one row per marker seen in that pose)
  x,y,z    measured position in the instrument frame, metres
  qx..qw   measured orientation (unit quaternion) for full-pose instruments
  sigma    the row's 1-sigma position uncertainty, metres (else --sigma)
  region   optional label (e.g. a Motta cube), carried into the error report; --region fits only some
Other units: --units mm,deg. Unknown columns are ignored with a warning.

Parameter groups for --fix / --free: base, markers, joints, joint-offsets (every <joint>.q0),
joint-translations (<joint>.t*), joint-rotations (<joint>.r*), a joint's name (all its parameters),
a marker's name, or parameter names / glob patterns as listed in report.json (e.g. 'joint_2.*').
"""

GROUPS = ("base", "markers", "joints", "joint-offsets", "joint-translations", "joint-rotations")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("identify", help="identify a calibrated model from an observation CSV",
                       description=IDENTIFY_DESCRIPTION)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--robot", help="a bundled robot (see `calsvc robots`)")
    src.add_argument("--urdf", type=Path, help="the nominal robot URDF")
    src.add_argument("--table", type=Path, help="a YAML DH / modified-DH / Hayati link table")
    p.add_argument("--tip", help="the frame the markers hang from (required with --urdf)")
    p.add_argument("--observations", type=Path, required=True, help="calibration CSV (columns above)")
    p.add_argument("--validation", type=Path, help="held-out CSV for verification (same columns)")
    p.add_argument("--units", help=UNITS_HELP)
    p.add_argument("--region", metavar="NAME[,NAME...]",
                   help="fit (and validate on) only the poses of these regions (the files' region column), "
                        "e.g. one Motta cube of a campaign export")
    p.add_argument("--marker", action="append", default=[], metavar="NAME=X,Y,Z",
                   help="a marker's nominal offset in the tip frame, metres (default: the tip origin)")
    p.add_argument("--base", metavar="X,Y,Z,QX,QY,QZ,QW",
                   help="a known robot base pose in the instrument frame (metres, unit quaternion), held fixed "
                        "(default: registered from the data and identified)")
    p.add_argument("--fix", action="append", default=[], metavar="LIST",
                   help="comma-separated parameters or groups held at their nominal value (groups above)")
    p.add_argument("--free", action="append", default=[], metavar="LIST",
                   help="comma-separated robot parameters or groups that alone may be identified; the base and "
                        "markers are still fitted unless --base / --fix (default: all)")
    p.add_argument("--out", type=Path, required=True, help="result directory (cell.urdf, robot.urdf, report.json)")
    p.add_argument("--loss", choices=["linear", "soft_l1", "huber"], default="linear",
                   help="robust loss against outliers")
    p.add_argument("--sigma", type=float, default=50e-6,
                   help="position 1-sigma in metres for rows without a sigma column")
    p.add_argument("--angular-sigma", type=float, default=0.5e-3, metavar="RAD",
                   help="orientation 1-sigma in radians for full-pose rows (default 5e-4)")
    p.add_argument("--prior", action="append", default=[], metavar="NAME=SIGMA",
                   help="prior 1-sigma of a parameter group (lengths, angles, joint-offsets, markers, base) or of "
                        "a parameter / prefix (joint2.q0, joint6.), with a unit (mm, um, mrad, deg, ...) or 'free'; "
                        "repeatable. Defaults: lengths=1mm angles=2mrad joint-offsets=5mrad base=free")
    p.add_argument("--marker-tolerance", default="5mm", metavar="LENGTH",
                   help="how far a marker may be from its stated offset: its prior 1-sigma (default 5mm; "
                        "metres without a unit)")
    p.add_argument("--no-priors", action="store_true",
                   help="maximum likelihood: no prior at all (parameters may drift along directions the data "
                        "hardly see)")
    p.add_argument("--outlier-sigma", type=float, default=5.0, metavar="K",
                   help="a pose is an outlier when a marker is off by more than K x the typical error (default 5)")
    p.add_argument("--keep-outliers", action="store_true",
                   help="flag outlier poses but keep them in the fit and the statistics")
    p.add_argument("--max-iterations", type=int, default=100, help="Levenberg-Marquardt iteration limit")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    cm = p.add_argument_group("the controller's own model (Motta 3.3; docs/identify.md)")
    cm.add_argument("--controller-model", action="store_true",
                    help="x,y,z are the TCP the controller reports (robot base frame), not a measurement: fit only "
                         "the nominal table's link dimensions (and the tool's x,y,z) and name those that differ "
                         "beyond the resolution noise; writes OUT/controller-model.json")
    cm.add_argument("--resolution", default="0.125mm", metavar="LENGTH",
                    help="the controller's TCP position resolution (default 0.125mm, the ABB S3's)")
    cm.add_argument("--k-sigma", type=float, default=3.0, metavar="K",
                    help="a difference beyond K standard errors is real (default 3)")
    levels.add_options(p)
    p.set_defaults(func=run_identify)

    s = sub.add_parser("sphere-fit", help="centre of a flange/SMR from points measured over reorientations",
                       description="Fit a sphere to points measured while the robot turns about one point "
                                   "(a flange or an SMR on the tool).\n\nCSV: columns x,y,z, one point per "
                                   "row, metres (or --units mm); other columns are ignored with a warning.")
    s.add_argument("points", type=Path, help="CSV with columns x,y,z")
    s.add_argument("--units", help="m or mm (default: m; a file that looks like mm is refused)")
    s.add_argument("--json", action="store_true", help="print centre, radius, rms and points as JSON")
    s.set_defaults(func=run_sphere_fit)


def warn(command: str) -> Any:
    def emit(message: str) -> None:
        print(f"calsvc {command}: warning: {message}", file=sys.stderr)
    return emit


def units_option(text: str | None) -> Units:
    try:
        return parse_units(text)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def parse_markers(specs: list[str]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for spec in specs:
        name, sep, xyz = spec.partition("=")
        try:
            values = [float(v) for v in xyz.split(",")]
        except ValueError:
            values = []
        if not sep or not name or len(values) != 3 or not all(math.isfinite(v) for v in values):
            raise UsageError(f"--marker {spec!r}: expected NAME=X,Y,Z in metres, e.g. smr1=0,0,0.05")
        out[name] = np.array(values)
    return out


def parse_base(text: str) -> np.ndarray:
    """--base X,Y,Z,QX,QY,QZ,QW as a 4x4 transform (the quaternion is normalised if within 1e-3 of unit)."""
    from calsvc.core import se3

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 7 or not all(math.isfinite(v) for v in values):
        raise UsageError(f"--base {text!r}: expected X,Y,Z,QX,QY,QZ,QW (metres, unit quaternion)")
    quat = np.array(values[3:])
    if abs(float(np.linalg.norm(quat)) - 1.0) > 1e-3:
        raise UsageError(f"--base {text!r}: the quaternion QX,QY,QZ,QW is not of unit length")
    return se3.transform(se3.quat_to_matrix(quat / np.linalg.norm(quat)), np.array(values[:3]))


def expand_parameters(specs: Sequence[str], names: Sequence[str], joints: Sequence[str],
                      markers: Sequence[str], option: str) -> tuple[str, ...]:
    """Exact parameter names for comma-separated groups, names or glob patterns (see GROUPS)."""
    out: list[str] = []
    for spec in specs:
        for item in (s.strip() for s in spec.split(",")):
            if not item:
                continue
            if item == "base":
                pattern = ["base.*"]
            elif item == "markers":
                pattern = ["marker.*"]
            elif item == "joints":
                pattern = [f"{j}.*" for j in joints]
            elif item == "joint-offsets":
                pattern = [f"{j}.q0" for j in joints]
            elif item == "joint-translations":
                pattern = [f"{j}.t*" for j in joints]
            elif item == "joint-rotations":
                pattern = [f"{j}.r*" for j in joints]
            elif item in joints:
                pattern = [f"{item}.*"]
            elif item in markers:
                pattern = [f"marker.{item}.*"]
            else:
                pattern = [item]
            hits = [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in pattern)]
            if not hits:
                raise UsageError(f"{option} {item!r}: no such parameter or group; groups are {', '.join(GROUPS)}, "
                                 f"a joint ({', '.join(joints)}), a marker, or names like {names[6]}")
            out += [n for n in hits if n not in out]
    return tuple(out)


def parse_priors(specs: list[str], marker_tolerance: str, none: bool) -> Any:
    """The priors the identify flags describe (a calsvc.core.priors.Priors; None: maximum likelihood)."""
    from calsvc.core.priors import PriorError, Priors, apply_spec, parse_value

    if none:
        if specs:
            raise UsageError("--no-priors and --prior exclude each other")
        return None
    try:
        try:
            tolerance = float(marker_tolerance)
        except ValueError:
            tolerance, kind = parse_value(marker_tolerance)
            if kind == "angle":
                raise PriorError(f"{marker_tolerance!r} is an angle; a marker tolerance is a length") from None
        if not tolerance > 0:
            raise PriorError(f"{marker_tolerance!r}: must be positive")
        priors = Priors().with_group("marker-lengths", tolerance)
        for spec in specs:
            priors = apply_spec(priors, spec)
    except PriorError as exc:
        raise UsageError(f"--prior/--marker-tolerance: {exc}") from None
    return priors


def select_regions(spec: str, cal: Any, cal_path: Path, val: Any, val_path: Path | None) -> tuple[Any, Any]:
    """The calibration (and validation) rows of the ``--region`` names; an unknown name or a file
    without a region column is an InputError naming the file and the regions it has."""
    from calsvc.io.observations import InputError
    from calsvc.report.errors import read_regions

    wanted = [n.strip() for n in spec.split(",") if n.strip()]
    if not wanted:
        raise UsageError(f"--region {spec!r}: expected NAME[,NAME...]")

    def pick(obs: Any, path: Path, required: bool) -> Any:
        labels = read_regions(path)
        if not labels:
            raise InputError(f"{path}:1: --region needs a 'region' column; this file has none")
        have = sorted({v for v in labels.values() if v})
        missing = [n for n in wanted if n not in have]
        if missing and required:
            raise InputError(f"{path}: no region {', '.join(repr(n) for n in missing)}; its regions: "
                             f"{', '.join(have) or 'none (the column is empty)'}")
        mask = np.array([labels.get(int(i), "") in wanted for i in obs.pose], dtype=bool)
        return obs.subset(mask) if mask.any() else None

    chosen = pick(cal, cal_path, True)
    held = pick(val, val_path, False) if val is not None and val_path is not None else None
    if val is not None and held is None:
        warn("identify")(f"{val_path}: no validation rows in region(s) {', '.join(wanted)}; validating on none")
    return chosen, held


def run_identify(args: argparse.Namespace) -> int:
    from calsvc.core.errormodel import ErrorModel
    from calsvc.core.identify import IdentifyOptions, InsufficientData
    from calsvc.core.priors import PriorError
    from calsvc.io.models import load_model
    from calsvc.io.observations import InputError, read_csv
    from calsvc.io.results import write_result_dir
    from calsvc.report.errors import read_regions

    if not (math.isfinite(args.sigma) and args.sigma > 0):
        raise UsageError(f"--sigma {args.sigma:g}: must be a positive number of metres, e.g. 5e-5")
    if not args.angular_sigma > 0 or not args.outlier_sigma > 0:
        raise UsageError("--angular-sigma and --outlier-sigma must be positive")
    priors = parse_priors(args.prior, args.marker_tolerance, args.no_priors)
    if args.max_iterations < 1:
        raise UsageError(f"--max-iterations {args.max_iterations}: must be at least 1")
    units = units_option(args.units)
    base0 = parse_base(args.base) if args.base else None
    markers = parse_markers(args.marker)
    source = load_model(robot=args.robot, urdf=args.urdf, tip=args.tip, table=args.table)
    if args.controller_model:
        from calsvc.cli import controller_model

        if not args.k_sigma > 0:
            raise UsageError(f"--k-sigma {args.k_sigma:g}: must be positive")
        return controller_model.run(args, source, units, markers)
    chain = source.chain
    cal = read_csv(args.observations, chain=chain, units=units, warn=warn("identify"))
    val = read_csv(args.validation, chain=chain, units=units, warn=warn("identify")) if args.validation else None
    if args.region is not None:
        cal, val = select_regions(args.region, cal, args.observations, val, args.validation)
    unknown = set(markers) - set(cal.markers)
    if unknown:
        raise UsageError(f"--marker names {sorted(unknown)} that {args.observations} does not contain")
    if val is not None and set(val.markers) - set(cal.markers):
        raise InputError(f"{args.validation}: markers {sorted(set(val.markers) - set(cal.markers))} "
                         f"are not in {args.observations}")
    names = ErrorModel(chain, cal.markers, full_pose=cal.full_pose).names
    fixed = expand_parameters(args.fix, names, chain.joint_names, cal.markers, "--fix")
    free = expand_parameters(args.free, names, chain.joint_names, cal.markers, "--free") if args.free else None
    if free is not None:
        # --free limits the robot's parameters; the base (unless --base) and the markers are still
        # fitted unless --fix names them.
        free = (*free, *[n for n in names if n.startswith(("base.", "marker.")) and n not in free])
    options = IdentifyOptions(loss=args.loss, default_sigma=args.sigma, max_iterations=args.max_iterations,
                              fit_base=base0 is None, fixed=fixed, free=free, angular_sigma=args.angular_sigma,
                              priors=priors, outlier_sigma=args.outlier_sigma,
                              refit_without_outliers=not args.keep_outliers)
    try:
        with status_line(f"identifying {chain.name} from {cal.n_poses} poses", quiet=args.json):
            fitted = levels.identify_level(args, source, cal, val, markers, options, base0=base0)
    except PriorError as exc:
        raise UsageError(f"--prior: {exc}") from None
    except InsufficientData as exc:
        raise InputError(f"{args.observations}: {exc}") from exc
    except ValueError as exc:  # too few usable points for the frames (e.g. registration): the data's fault
        raise InputError(f"{args.observations}: cannot identify from these observations: {exc}") from None
    regions = {"calibration": read_regions(args.observations)}
    if args.validation:
        regions["validation"] = read_regions(args.validation)
    result = fitted.result
    extra: dict[str, Any] = {"model_source": source.origin,
                             "options": {"units": {"length": units.length or "m", "angle": units.angle or "rad"},
                                         "base_fixed": base0 is not None, "fixed": list(fixed),
                                         "free": None if free is None else list(free),
                                         "max_iterations": args.max_iterations, "loss": args.loss,
                                         "sigma": args.sigma}}
    extra |= fitted.report_extra(chain.name)
    out = write_result_dir(result, source.urdf, args.out, extra=extra, observations=(cal, val), regions=regions,
                           files=fitted.files(chain.name))
    report = result.report() | extra
    if args.json:
        json.dump(report | {"results": str(out)}, sys.stdout, indent=2)
        print()
        return 0
    if fitted.selection is not None:
        levels.print_selection(fitted.selection)
    print_summary(report, out)
    return 0


def print_summary(report: dict, out: Path) -> None:  # type: ignore[type-arg]
    from calsvc.cli.textable import render

    rows = []
    for label, phases in report["statistics"].items():
        for phase in ("before", "after"):
            st = phases[phase]
            rows.append([label, phase, *(f"{st[k] * 1e3:.4f}" for k in ("mean", "rms", "max", "std")), str(st["count"])])
    orientation = report.get("orientation_statistics") or {}
    for label, phases in orientation.items():
        for phase in ("before", "after"):
            st = phases[phase]
            rows.append([f"{label} (mrad)", phase, *(f"{st[k] * 1e3:.4f}" for k in ("mean", "rms", "max", "std")),
                         str(st["count"])])
    columns = [(col, "left" if col in ("set", "") else "right") for col in ("set", "", "mean", "RMS", "max", "std", "n")]
    print(render(f"{report['robot']}: position error (mm)", columns, rows))
    held = len(report.get("held_at_nominal") or [])
    print(
        f"{report['identifiable']} of {report['candidates']} parameters identifiable"
        + (f", {report['identifiable'] - held} determined by the data ({held} held at nominal)" if held else "")
        + f", condition number {report['condition_number']:.3g}; results in {out}"
    )
    noise = report.get("noise")
    if noise:
        line = f"noise: stated {noise['stated_sigma'] * 1e6:.3g} um, residuals {noise['sigma'] * 1e6:.3g} um"
        if noise.get("angular_sigma") is not None:
            line += (f"; angular stated {noise['stated_angular_sigma'] * 1e3:.3g} mrad, "
                     f"residuals {noise['angular_sigma'] * 1e3:.3g} mrad")
        print(line)
    tty = sys.stdout.isatty()
    for w in report["warnings"]:
        print(("\033[33mwarning:\033[0m " if tty else "warning: ") + w)


def read_points(path: Path, units: Units, command: str) -> np.ndarray:
    """x,y,z points (metres) from a CSV; other columns named in a warning; mm refused unless declared."""
    import csv

    from calsvc.io.observations import InputError
    from calsvc.io.units import looks_like_mm, unit_message

    try:
        rows = list(csv.reader(path.read_text().splitlines()))
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a CSV text file (not UTF-8)") from None
    if not rows:
        raise InputError(f"{path}:1: empty file; expected a header x,y,z")
    head = [c.strip() for c in rows[0]]
    missing = [c for c in ("x", "y", "z") if c not in head]
    if missing:
        raise InputError(f"{path}:1: missing column(s) {','.join(missing)}; need x,y,z")
    extra = [c for c in head if c not in ("x", "y", "z", "id", "pose")]
    if extra:
        warn(command)(f"{path}: ignoring unknown column(s) {', '.join(repr(c) for c in extra)}")
    idx = [head.index(c) for c in ("x", "y", "z")]
    pts = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            values = [float(row[i]) for i in idx]
        except (IndexError, ValueError):
            raise InputError(f"{path}:{lineno}: need numeric columns x,y,z") from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"{path}:{lineno}: x,y,z must be finite")
        pts.append(values)
    arr = np.array(pts, dtype=float).reshape(-1, 3)
    median = looks_like_mm(arr) if units.length is None else None
    if median is not None:
        raise InputError(f"{path}: " + unit_message([f"points x,y,z look like millimetres (median distance "
                                                     f"{median:.1f})"]))
    return arr * units.length_scale


def run_sphere_fit(args: argparse.Namespace) -> int:
    from calsvc.core.frames import fit_sphere
    from calsvc.io.observations import InputError

    units = units_option(args.units)
    if units.angle is not None:
        raise UsageError("--units: sphere-fit reads lengths only (m or mm)")
    pts = read_points(args.points, units, "sphere-fit")
    try:
        sphere = fit_sphere(pts)
    except ValueError as exc:
        raise InputError(f"{args.points}: {exc}") from exc
    result = {"centre": sphere.centre.tolist(), "radius": sphere.radius, "rms": sphere.rms, "points": len(pts),
              "units": "m"}
    if args.json:
        print(json.dumps(result))
    else:
        c = sphere.centre
        print(f"centre {c[0]:.6f} {c[1]:.6f} {c[2]:.6f} m, radius {sphere.radius:.6f} m, "
              f"rms {sphere.rms * 1e6:.1f} um over {len(pts)} points")
    return 0
