"""The model levels of :mod:`calsvc.core.selection`, by name (kept light: the CLI's --help reads them)."""

from __future__ import annotations

LEVELS: tuple[str, ...] = ("nominal", "frame", "offsets", "geometric", "compliance", "cyclic")
DESCRIPTIONS: dict[str, str] = {
    "nominal": "nominal kinematics, base fitted",
    "frame": "+ marker offsets",
    "offsets": "+ joint offsets",
    "geometric": "full geometric",
    "compliance": "+ joint compliance",
    "cyclic": "+ cyclic joint errors (1x, 2x)",
}
GEOMETRIC_LEVELS = ("nominal", "frame", "offsets", "geometric")
