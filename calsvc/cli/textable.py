"""Plain-text tables in rich's default look (heavy head, light body), without importing rich.

``calsvc identify`` prints two small tables; rich costs about 0.05 s to import and as much to lay
them out, a noticeable share of a command that otherwise takes a few tenths of a second.
:func:`render` draws the same characters as ``rich.table.Table`` with its defaults (box
``HEAVY_HEAD``, one space of padding, the title centred above); ``tests/test_cli_startup.py``
compares the two.
"""

from __future__ import annotations

from collections.abc import Sequence


def render(title: str, columns: Sequence[tuple[str, str]], rows: Sequence[Sequence[str]]) -> str:
    """The table as text: ``columns`` are (header, "left" or "right"), ``rows`` their cells."""
    widths = [max([len(head), *(len(r[i]) for r in rows)]) for i, (head, _) in enumerate(columns)]

    def rule(left: str, mid: str, right: str, fill: str) -> str:
        return left + mid.join(fill * (w + 2) for w in widths) + right

    def cells(values: Sequence[str], sep: str) -> str:
        parts = [f" {v.rjust(w) if just == 'right' else v.ljust(w)} "
                 for v, w, (_, just) in zip(values, widths, columns, strict=True)]
        return sep + sep.join(parts) + sep

    top = rule("┏", "┳", "┓", "━")
    lines = [" " * max((len(top) - len(title)) // 2, 0) + title, top, cells([h for h, _ in columns], "┃"),
             rule("┡", "╇", "┩", "━")]
    lines += [cells(r, "│") for r in rows]
    lines.append(rule("└", "┴", "┘", "─"))
    return "\n".join(lines)
