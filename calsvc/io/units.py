"""Units of the numbers in a user's file: lengths in m or mm, angles in rad or deg.

Files hold metres and radians unless ``--units`` says otherwise (``--units mm``, ``--units deg``,
``--units mm,deg``, or ``--units length=mm,angle=deg``). A prismatic joint's value is a length.
Without ``--units`` a file whose numbers look like millimetres or degrees is refused with every
such problem named in one message, never silently taken.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
UNITS_HELP = ("units of the input files: m or mm for lengths (positions, prismatic joints), rad or deg for "
              "angles (revolute joints), e.g. 'mm,deg' or 'length=mm,angle=deg' (default: m,rad; a file "
              "that looks like mm or deg is refused, naming what looks wrong)")


@dataclass(frozen=True)
class Units:
    """Declared units; ``None`` means the default (m / rad) with detection of mm / deg files."""

    length: str | None = None
    angle: str | None = None

    @property
    def length_scale(self) -> float:
        """Factor taking the file's lengths to metres."""
        return LENGTH_UNITS[self.length or "m"]

    @property
    def angle_scale(self) -> float:
        """Factor taking the file's angles to radians."""
        return ANGLE_UNITS[self.angle or "rad"]

    def joint_scale(self, prismatic: Sequence[bool]) -> np.ndarray:
        """Per joint, the factor to metres (prismatic) or radians (revolute)."""
        return np.array([self.length_scale if p else self.angle_scale for p in prismatic])


def parse_units(text: str | None) -> Units:
    """``m``, ``mm``, ``rad``, ``deg``, comma-separated, optionally as ``length=..``/``angle=..``."""
    if text is None:
        return Units()
    length: str | None = None
    angle: str | None = None
    for raw in text.split(","):
        token = raw.strip().lower()
        key, sep, value = token.partition("=")
        unit = value if sep else key
        kind = key if sep else ("length" if unit in LENGTH_UNITS else "angle" if unit in ANGLE_UNITS else "")
        ok = (kind == "length" and unit in LENGTH_UNITS) or (kind == "angle" and unit in ANGLE_UNITS)
        if not ok:
            raise ValueError(f"--units {text!r}: '{raw.strip()}' is not one of m, mm (length) or rad, deg (angle), "
                             "e.g. --units mm,deg")
        if kind == "length":
            length = unit
        else:
            angle = unit
    return Units(length, angle)


def looks_like_mm(positions: np.ndarray) -> float | None:
    """The median distance from the origin when positions in 'metres' are more like millimetres."""
    if positions.size == 0:
        return None
    from calsvc.core.stats import median as median_of

    median = median_of(np.linalg.norm(positions.reshape(-1, 3), axis=1))
    return median if median > 30.0 else None


def joint_unit_problems(q: np.ndarray, names: Sequence[str], prismatic: Sequence[bool],
                        lower: Sequence[float] | None = None, upper: Sequence[float] | None = None,
                        units: Units = Units()) -> list[str]:
    """Joint columns whose values look like degrees (revolute) or millimetres (prismatic).

    A revolute value beyond 1.1 x the joint's limit (a reading cannot be beyond it; 4 pi without
    limits) cannot be radians; a prismatic value beyond 10 x its stroke (or 30 m without limits)
    cannot be metres.
    """
    if q.size == 0:
        return []
    peak = np.max(np.abs(q), axis=0)
    deg: list[str] = []
    mm: list[str] = []
    for j, name in enumerate(names):
        reach = None if lower is None or upper is None else max(abs(lower[j]), abs(upper[j]))
        if prismatic[j]:
            if units.length is None and peak[j] > (30.0 if reach is None else max(10.0 * reach, 2.0)):
                mm.append(f"{name} up to {peak[j]:.4g}")
        elif units.angle is None and peak[j] > (4 * math.pi if reach is None else 1.1 * reach + 0.05):
            deg.append(f"{name} up to {peak[j]:.4g}")
    out = []
    if deg:
        beyond = "" if lower is None else ", beyond the joint limits in radians"
        out.append("revolute joint values look like degrees (" + ", ".join(deg) + beyond + ")")
    if mm:
        out.append("prismatic joint values look like millimetres (" + ", ".join(mm) + ")")
    return out


def unit_message(problems: Sequence[str]) -> str:
    """One line naming every unit problem and the fix."""
    return ("; ".join(problems) + ": the file must hold metres and radians, or say what it holds with "
            "--units (e.g. --units mm,deg)")
