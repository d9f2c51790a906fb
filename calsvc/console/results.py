"""A finished campaign's result files and its HTML report (``calsvc report``), for the results page.

The daemon writes a result directory (cell.urdf, robot.urdf, report.json, errors.csv) under its
state directory and names it in the campaign's info. The console reads it where that path is
reachable from the console's host (the same PC, or the state directory mounted at the same path);
elsewhere the page shows the statistics the daemon sends over the bus and says why the files are
missing. Reports are rendered once per campaign, in a worker thread, into the console's cache.
"""

from __future__ import annotations

import threading
from pathlib import Path

import anyio.to_thread

FILES = {"cell.urdf": "application/xml", "robot.urdf": "application/xml", "errors.csv": "text/csv",
         "report.json": "application/json", "verification.json": "application/json"}
INPUTS = ("report.json", "errors.csv", "verification.json")  # what the report is drawn from


class ReportError(Exception):
    pass


class Reports:
    def __init__(self, cache: Path) -> None:
        self.cache = cache
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    @staticmethod
    def reachable(result_dir: str | None) -> Path | None:
        if not result_dir:
            return None
        path = Path(result_dir)
        return path if (path / "report.json").is_file() else None

    def file(self, result_dir: str | None, name: str) -> Path | None:
        directory = self.reachable(result_dir)
        if directory is None or name not in FILES:
            return None
        path = directory / name
        return path if path.is_file() else None

    def _lock(self, key: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(key, threading.Lock())

    def render_blocking(self, cell: str, campaign: str, result_dir: str) -> Path:
        from calsvc.io.observations import InputError
        from calsvc.report.data import load_result
        from calsvc.report.html import render_report

        directory = self.reachable(result_dir)
        if directory is None:
            raise ReportError(f"the result directory {result_dir} is not reachable from the console's host")
        out = self.cache / cell / campaign / "report.html"
        with self._lock(f"{cell}/{campaign}"):
            newest = max((directory / n).stat().st_mtime for n in INPUTS if (directory / n).is_file())
            if out.is_file() and out.stat().st_mtime >= newest:
                return out
            try:
                render_report(load_result(directory), out)
            except (InputError, OSError, ValueError) as exc:
                raise ReportError(f"cannot render the report of {directory}: {exc}") from None
        return out

    async def render(self, cell: str, campaign: str, result_dir: str) -> Path:
        path: Path = await anyio.to_thread.run_sync(lambda: self.render_blocking(cell, campaign, result_dir))
        return path
