"""The YAML link-table format (DH / modified DH / Hayati rows), validated with pydantic.

The schema (:mod:`calsvc.robots.schema`) is imported when a table is validated; the bundled
tables, which the test-suite validates, are turned into chains without it (:func:`load_trusted`),
so a command on a bundled robot does not pay pydantic's start-up, nor PyYAML's (about 0.04 s):
the bundled files keep to a small subset of YAML (``key: scalar``, flow mappings and lists, a
block list of flow mappings, comments) that :func:`read_flat_yaml` reads; a file outside that
subset is read by PyYAML (``tests/test_robot_tables.py`` checks both readers agree on every
bundled table).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calsvc.core import se3
from calsvc.core.chain import SerialChain
from calsvc.core.dh import LinkRow, chain_from_table

if TYPE_CHECKING:
    from calsvc.robots.schema import RobotTable

_DEFAULT_UNITS = {"length": "m", "angle": "rad"}


class TableError(ValueError):
    """A link table file is malformed; the message names the file and the field."""


def __getattr__(name: str) -> Any:
    """The schema classes (RobotTable, Row, Units, Placement), importing pydantic on first use."""
    if name in ("RobotTable", "Row", "Units", "Placement"):
        from calsvc.robots import schema

        return getattr(schema, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _scales(units: Mapping[str, str] | None) -> tuple[float, float]:
    u = {**_DEFAULT_UNITS, **(units or {})}
    return (1e-3 if u["length"] == "mm" else 1.0), (np.pi / 180.0 if u["angle"] == "deg" else 1.0)


def rows_from(data: Mapping[str, Any]) -> list[LinkRow]:
    """Link rows in metres and radians from a table's data (validated, or a bundled table)."""
    ls, an = _scales(data.get("units"))
    out = []
    for r in data["links"]:
        kind = r.get("type", "revolute")
        joint_scale = an if kind == "revolute" else ls
        out.append(LinkRow(
            convention=r["convention"], a=r.get("a", 0.0) * ls, d=r.get("d", 0.0) * ls,
            alpha=r.get("alpha", 0.0) * an, beta=r.get("beta", 0.0) * an, offset=r.get("offset", 0.0) * an,
            lower=r["lower"] * joint_scale, upper=r["upper"] * joint_scale,
            velocity=r.get("velocity", 1.0) * joint_scale, kind=kind,
        ))
    return out


def placement_from(p: Mapping[str, Any] | None, units: Mapping[str, str] | None) -> np.ndarray:
    """A base/tool placement (xyz, rpy in the table's units) as a 4 x 4 transform."""
    ls, an = _scales(units)
    p = p or {}
    xyz, rpy = p.get("xyz", (0.0, 0.0, 0.0)), p.get("rpy", (0.0, 0.0, 0.0))
    return se3.transform(se3.rpy_matrix(*(float(v) * an for v in rpy)), np.array(xyz, dtype=float) * ls)


def chain_from(data: Mapping[str, Any]) -> SerialChain:
    """The chain of a table's data."""
    units = data.get("units")
    return chain_from_table(data["name"], rows_from(data), base=placement_from(data.get("base"), units),
                            tool=placement_from(data.get("tool"), units))


def _read(path: Path) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise TableError(f"{path}: cannot read the link table: {exc}") from exc


_INT = re.compile(r"[-+]?(0|[1-9][0-9]*)")
_FLOAT = re.compile(r"[-+]?[0-9]+\.[0-9]*([eE][-+][0-9]+)?")
_WORD = re.compile(r"[A-Za-z][A-Za-z0-9 _.-]*")
_SPECIAL = {"true", "false", "yes", "no", "on", "off", "null", "y", "n"}


class _Unsupported(Exception):
    """Outside the subset :func:`read_flat_yaml` reads."""


def _scalar(text: str) -> Any:
    t = text.strip()
    if _INT.fullmatch(t):
        return int(t)
    if _FLOAT.fullmatch(t):
        return float(t)
    if _WORD.fullmatch(t) and t.lower() not in _SPECIAL and not t.endswith((" ", ":")):
        return t
    raise _Unsupported(t)


def _split(body: str) -> list[str]:
    """Comma-separated items of a flow collection's body, brackets nested."""
    items, depth, start = [], 0, 0
    for i, ch in enumerate(body):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(body[start:i])
            start = i + 1
    items.append(body[start:])
    return [i.strip() for i in items if i.strip()]


def _value(text: str) -> Any:
    t = text.strip()
    if t.startswith("{") and t.endswith("}"):
        out: dict[str, Any] = {}
        for item in _split(t[1:-1]):
            key, sep, val = item.partition(":")
            if not sep or not _WORD.fullmatch(key.strip()) or key.strip() in out:
                raise _Unsupported(item)
            out[key.strip()] = _value(val)
        return out
    if t.startswith("[") and t.endswith("]"):
        return [_value(v) for v in _split(t[1:-1])]
    return _scalar(t)


def read_flat_yaml(text: str) -> dict[str, Any] | None:
    """The bundled tables' YAML subset as PyYAML reads it; None for anything outside it.

    Top-level ``key: value`` lines (a scalar: int, decimal float or plain word; or a flow
    mapping / list of them), ``key:`` followed by ``  - {flow mapping}`` items, ``#`` comments.
    """
    out: dict[str, Any] = {}
    current: list[Any] | None = None
    try:
        for raw in text.splitlines():
            line = re.sub(r"(^|\s)#.*$", "", raw).rstrip()
            if any(c in line for c in "'\"\t&*!|>%@`"):
                return None
            if not line.strip():
                continue
            if line.startswith("  - ") and current is not None:
                current.append(_value(line[4:]))
                continue
            if line[0].isspace():
                return None
            key, sep, val = line.partition(":")
            if not sep or not _WORD.fullmatch(key) or key in out or (val and not val.startswith(" ")):
                return None
            if val.strip():
                out[key], current = _value(val), None
            else:
                out[key] = current = []
    except _Unsupported:
        return None
    if any(v == [] for v in out.values()):
        return None  # an empty value is null in YAML, not an empty list
    return out


def load_table(path: Path) -> RobotTable:
    """A link table file, validated (every problem names the file and the field)."""
    from pydantic import ValidationError

    from calsvc.robots.schema import RobotTable

    data = _read(path)
    try:
        return RobotTable.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise TableError(f"{path}: field {where}: {first['msg']}") from exc


def load_trusted(path: Path) -> SerialChain:
    """The chain of a bundled table, without validation (the test-suite validates every bundled table)."""
    try:
        data = read_flat_yaml(path.read_text())
    except OSError as exc:
        raise TableError(f"{path}: cannot read the link table: {exc}") from exc
    return chain_from(data if data is not None else _read(path))
