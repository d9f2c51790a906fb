"""``calsvc identify`` and ``calsvc sphere-fit``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from calsvc.cli import levels
from calsvc.cli.main import UsageError, busy
from calsvc.core.frames import fit_sphere
from calsvc.core.identify import IdentifyOptions, InsufficientData
from calsvc.io.models import load_model
from calsvc.io.observations import InputError, read_csv
from calsvc.io.results import write_result_dir
from calsvc.report.errors import read_regions


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("identify", help="identify a calibrated model from an observation CSV")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--robot", help="a bundled robot (see `calsvc robots`)")
    src.add_argument("--urdf", type=Path, help="the nominal robot URDF")
    src.add_argument("--table", type=Path, help="a YAML DH / modified-DH / Hayati link table")
    p.add_argument("--tip", help="the frame the markers hang from (required with --urdf)")
    p.add_argument("--observations", type=Path, required=True, help="calibration CSV")
    p.add_argument("--validation", type=Path, help="held-out CSV for verification")
    p.add_argument("--marker", action="append", default=[], metavar="NAME=X,Y,Z",
                   help="a marker's nominal offset in the tip frame, metres (default: the tip origin)")
    p.add_argument("--out", type=Path, required=True, help="result directory (cell.urdf, robot.urdf, report.json)")
    p.add_argument("--loss", choices=["linear", "soft_l1", "huber"], default="linear",
                   help="robust loss against outliers (default: linear)")
    p.add_argument("--sigma", type=float, default=50e-6,
                   help="position 1-sigma in metres for rows without a sigma column (default 5e-5)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    levels.add_options(p)
    p.set_defaults(func=run_identify)

    s = sub.add_parser("sphere-fit", help="centre of a flange/SMR from points measured over reorientations")
    s.add_argument("points", type=Path, help="CSV with columns x,y,z (metres), one point per row")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=run_sphere_fit)


def parse_markers(specs: list[str]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for spec in specs:
        name, sep, xyz = spec.partition("=")
        try:
            values = [float(v) for v in xyz.split(",")]
        except ValueError:
            values = []
        if not sep or not name or len(values) != 3:
            raise UsageError(f"--marker {spec!r}: expected NAME=X,Y,Z in metres, e.g. smr1=0,0,0.05")
        out[name] = np.array(values)
    return out


def run_identify(args: argparse.Namespace) -> int:
    source = load_model(robot=args.robot, urdf=args.urdf, tip=args.tip, table=args.table)
    markers = parse_markers(args.marker)
    cal = read_csv(args.observations, source.chain.dof)
    val = read_csv(args.validation, source.chain.dof) if args.validation else None
    unknown = set(markers) - set(cal.markers)
    if unknown:
        raise UsageError(f"--marker names {sorted(unknown)} that {args.observations} does not contain")
    if val is not None and set(val.markers) - set(cal.markers):
        raise InputError(f"{args.validation}: markers {sorted(set(val.markers) - set(cal.markers))} "
                         f"are not in {args.observations}")
    options = IdentifyOptions(loss=args.loss, default_sigma=args.sigma)
    try:
        with busy(f"identifying {source.chain.name} from {cal.n_poses} poses", quiet=args.json):
            fitted = levels.identify_level(args, source, cal, val, markers, options)
    except InsufficientData as exc:
        raise InputError(f"{args.observations}: {exc}") from exc
    regions = {"calibration": read_regions(args.observations)}
    if args.validation:
        regions["validation"] = read_regions(args.validation)
    result = fitted.result
    extra = {"model_source": source.origin} | fitted.report_extra(source.chain.name)
    out = write_result_dir(result, source.urdf, args.out, extra=extra, observations=(cal, val), regions=regions,
                           files=fitted.files(source.chain.name))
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
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"{report['robot']}: position error (mm)")
    for col in ("set", "", "mean", "RMS", "max", "std", "n"):
        table.add_column(col, justify="right" if col not in ("set", "") else "left")
    for label, phases in report["statistics"].items():
        for phase in ("before", "after"):
            st = phases[phase]
            table.add_row(label, phase, *(f"{st[k] * 1e3:.4f}" for k in ("mean", "rms", "max", "std")),
                          str(st["count"]))
    console.print(table)
    console.print(
        f"{report['identifiable']} of {report['candidates']} parameters identifiable, "
        f"condition number {report['condition_number']:.3g}; results in {out}"
    )
    for w in report["warnings"]:
        console.print(f"[yellow]warning:[/] {w}")


def run_sphere_fit(args: argparse.Namespace) -> int:
    import csv

    try:
        rows = list(csv.DictReader(args.points.read_text().splitlines()))
    except OSError as exc:
        raise InputError(f"{args.points}: cannot read: {exc.strerror or exc}") from exc
    pts = []
    for lineno, row in enumerate(rows, start=2):
        try:
            pts.append([float(row["x"]), float(row["y"]), float(row["z"])])
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{args.points}:{lineno}: need numeric columns x,y,z") from None
    try:
        sphere = fit_sphere(np.array(pts))
    except ValueError as exc:
        raise InputError(f"{args.points}: {exc}") from exc
    result = {"centre": sphere.centre.tolist(), "radius": sphere.radius, "rms": sphere.rms, "points": len(pts)}
    if args.json:
        print(json.dumps(result))
    else:
        c = sphere.centre
        print(f"centre {c[0]:.6f} {c[1]:.6f} {c[2]:.6f} m, radius {sphere.radius:.6f} m, "
              f"rms {sphere.rms * 1e6:.1f} um over {len(pts)} points")
    return 0
