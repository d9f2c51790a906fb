"""``calsvc robots``: the bundled nominal models; ``calsvc urdf``: a bundled model as URDF."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from calsvc.cli.main import UsageError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("robots", help="list the bundled robot models",
                       description="The bundled nominal models: name, manufacturer, axes and joint limits "
                                   "(degrees for revolute joints, metres for prismatic ones; --json: radians "
                                   "and metres).")
    p.add_argument("--json", action="store_true", help="print the models as JSON (SI units)")
    p.set_defaults(func=run_robots)
    u = sub.add_parser("urdf", help="print a bundled robot (or a YAML table) as URDF")
    u.add_argument("robot", help="bundled name or a path to a YAML link table")
    u.set_defaults(func=run_urdf)


def run_robots(args: argparse.Namespace) -> int:
    import math

    from calsvc import robots

    listing: list[dict[str, Any]] = []
    for name in robots.available():
        t = robots.table(name)
        chain = t.chain()
        listing.append({
            "name": name, "manufacturer": t.manufacturer, "axes": chain.dof, "base_link": chain.base_link,
            "tip": chain.tip_frame,
            "joints": [{"name": j.name, "kind": j.kind, "lower": j.lower, "upper": j.upper,
                        "unit": "m" if j.kind == "prismatic" else "rad"} for j in chain.joints],
        })
    if args.json:
        json.dump(listing, sys.stdout, indent=2)
        print()
        return 0
    for item in listing:
        limits = ", ".join(
            f"[{j['lower']:.3g}, {j['upper']:.3g}] m" if j["kind"] == "prismatic"
            else f"[{math.degrees(j['lower']):.0f}, {math.degrees(j['upper']):.0f}]" for j in item["joints"])
        print(f"{item['name']:12s} {item['manufacturer']} {item['axes']} axes, limits (deg) {limits}")
    return 0


def run_urdf(args: argparse.Namespace) -> int:
    from pathlib import Path

    from calsvc import robots
    from calsvc.core.urdf import chain_to_urdf
    from calsvc.robots.tables import TableError, load_table

    path = Path(args.robot)
    try:
        chain = load_table(path).chain() if path.suffix in (".yaml", ".yml") else robots.load(args.robot)
    except (KeyError, TableError) as exc:
        raise UsageError(str(exc)) from exc
    print(chain_to_urdf(chain), end="")
    return 0
